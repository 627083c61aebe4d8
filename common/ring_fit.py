"""Continuous fit of every finger's joint angles to its ring-marker rays (after the discrete
hypothesis search): Levenberg-Marquardt, all five fingers in one batch.

The discrete search samples each feature's ray (2 mm steps), solves IK per sample and scores
the samples with a fingertip term that is nearly flat within a few pixels; a coordinate search
then moves in 0.06 rad steps. On exact features that leaves errors of 0.05-0.2 rad, and the
posture prior then decides between hypotheses the image cannot tell apart at that scale. This
fit minimises, per finger,

    sum_cameras |ring pixel offset from its feature's ray|^2 / sigma_px^2 + prior Mahalanobis^2

from the search's result, so a ring seen by two cameras is put on both rays (the 3-D point).
Index..little keep the natural coupling DIP = k PIP (the ring marker fixes three DOF; the
error-model IK uses the same coupling); the thumb moves all four DOF, and the direction its
ring leaves free stays near the search's choice (Marquardt's damping scales with the rings'
curvature).

Features are associated by proximity: per finger and camera the candidate feature (class
probability >= min_prob) whose ray passes nearest the current ring, within `gate_px`, so the
fit polishes the search's choice and does not jump to another feature; a finger whose ring
misses a camera's candidate may take the features near its triangulated ring instead. Pure
math on arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.hand_model import HandModel
from common.kernel_loader import compiled_loops
from common.kinematics import POINT_RING, chain_points


@dataclass(frozen=True)
class RingRays:
    """Every seen camera's fingertip features as rays in the root frame, padded to (C, T)."""

    origin_root_m: np.ndarray  # (C, 3) camera centres
    dirs_root: np.ndarray  # (C, T, 3) unit rays (padding: any unit vector)
    probs: np.ndarray  # (C, T, 5) class probabilities (padding: 0)
    focal_px: np.ndarray  # (C,) fx, to express ray offsets in pixels

    @staticmethod
    def build(origins_root_m: list[np.ndarray], dirs_root: list[np.ndarray], probs: list[np.ndarray],
              focal_px: list[float]) -> RingRays:
        C = len(origins_root_m)
        T = max((len(d) for d in dirs_root), default=0)
        dirs = np.zeros((C, T, 3))
        dirs[..., 2] = 1.0
        pr = np.zeros((C, T, 5))
        for c in range(C):  # a handful of cameras
            n = len(dirs_root[c])
            dirs[c, :n] = dirs_root[c]
            pr[c, :n] = probs[c]
        return RingRays(np.asarray(origins_root_m, float).reshape(C, 3), dirs, pr,
                        np.asarray(focal_px, float).reshape(C))


@dataclass(frozen=True)
class RingFitConfig:
    # Ring-centre accuracy the fit assumes. Rendered features (type2 finger median on the
    # default sequence): 0.045 rad at 0.5 px, 0.039 at 1, 0.034 at 2, 0.035 at 3. Exact features
    # need ~0.001 px: at 0.01 px the prior still held a nearly straight finger's PIP 0.076 rad
    # off (its ring moves with PIP squared there).
    sigma_px: float = 2.0
    gate_px: float = 8.0  # a feature farther than this from the searched ring is not its ring
    iterations: int = 2  # from the search's result (exact features: 6, from further)
    damping: float = 1e-3  # Marquardt's lambda to start with, relative to the curvature
    min_prob: float = 0.15


class RingFit:
    """The batched Levenberg-Marquardt fit of five fingers' angles to their ring rays."""

    def __init__(self, hand: HandModel, config: RingFitConfig | None = None, kernel: str = "auto"):
        """`kernel`: "auto" fits by the compiled loop (common/ring_fit_kernel.py) when numba is
        there; "numpy" by this class's arrays (the reference the loop is tested against)."""
        self.hand = hand
        self.config = config or RingFitConfig()
        self._kernel = compiled_loops(kernel, "ring_fit_kernel")
        k = hand.dip_over_pip
        # Parameter directions in angle space, (5 fingers, 4 params, 4 angles): the thumb moves
        # every joint; the others abduction, MCP and PIP with DIP = k PIP (4th direction unused).
        D = np.zeros((5, 4, 4))
        D[0] = np.eye(4)
        D[1:, 0, 0] = D[1:, 1, 1] = D[1:, 2, 2] = 1.0
        D[1:, 2, 3] = k
        self._dirs = D
        self._free = np.ones((5, 4), bool)
        self._free[1:, 3] = False
        self._lim = hand.limits_rad  # (5, 4, 2)
        self._dirs_t = np.ascontiguousarray(np.swapaxes(D, 1, 2))  # (5, 4 angles, 4 params)
        B = hand.base2root
        self._B0, self._B1, self._B2, self._origin = B[:, :3, 0], B[:, :3, 1], B[:, :3, 2], B[:, :3, 3]
        self._levers = np.column_stack([hand.link_lengths_m[:, :2], hand.ring_offsets_m])  # (5, 3)
        self._link_mix = np.array([[1, 0, 0, 0], [0, 1, 1, 1], [0, 0, 1, 1], [0, 0, 0, 1]], float)
        self._tail_sum = np.tril(np.ones((3, 3)))  # (x @ tail_sum)[j] = sum_{i >= j} x[i]
        self._kernel_consts = tuple(np.ascontiguousarray(a) for a in (
            D, self._free, self._lim[..., 0], self._lim[..., 1])) + (float(k),) + tuple(
            np.ascontiguousarray(a, float)
            for a in (self._B0, self._B1, self._B2, self._origin, self._levers))

    def rings(self, angles: np.ndarray) -> np.ndarray:
        """(5, V, 4) angles -> (5, V, 3) ring points in the root frame (by chain_points)."""
        h = self.hand
        pts = chain_points(angles, h.base2root[:, None], h.link_lengths_m[:, None],
                           h.ring_offsets_m[:, None])
        return pts[..., POINT_RING, :]

    def ring_and_jacobian(self, angles: np.ndarray, jacobian: bool = True
                          ) -> tuple[np.ndarray, np.ndarray | None]:
        """Ring points (5, 3) of angles (5, 4) and their derivatives (5, 3, 4 params), in closed
        form (kinematics.chain_points: three parallel flexion axes after the abduction)."""
        link = angles @ self._link_mix  # (5, 4): abduction, then the link angles in the finger plane
        c, s = np.cos(link), np.sin(link)
        ca, sa = c[:, 0:1], s[:, 0:1]
        # Per link j: sum over links i >= j of lever_i * (cos, sin) of link i, (2, 5, 3).
        tail = (self._levers * np.stack([c[:, 1:], s[:, 1:]])) @ self._tail_sum
        u, w = tail[0, :, 0], -tail[1, :, 0]
        x_axis = self._B0 * ca + self._B1 * sa  # (5, 3)
        ring = self._origin + u[:, None] * x_axis + w[:, None] * self._B2
        if not jacobian:
            return ring, None
        y_axis = self._B1 * ca - self._B0 * sa
        du, dw = -tail[1], -tail[0]  # d(u, w)/d flexion j: the links from j on turn
        dp = np.empty((5, 3, 4))
        dp[:, :, 0] = u[:, None] * y_axis
        dp[:, :, 1:] = x_axis[:, :, None] * du[:, None] + self._B2[:, :, None] * dw[:, None]
        return ring, dp @ self._dirs_t

    def _residuals(self, rays: RingRays, ring: np.ndarray, dp: np.ndarray | None, d: np.ndarray,
                   scale: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Pixel offsets / sigma (5, 3C) of rings (5, 3) from their rays (directions d (5, C, 3),
        `scale` (5, C) focal / sigma, 0 where unused) and their Jacobian (5, 3C, 4)."""
        rel = ring[:, None, :] - rays.origin_root_m[None]  # (5, C, 3)
        along = np.maximum(np.einsum("fci,fci->fc", rel, d), 1e-6)
        perp = rel - along[..., None] * d
        k = scale / along  # (5, C)
        r = perp * k[..., None]
        if dp is None:
            return r.reshape(5, -1), None
        # d r / d p = k (I - d d^T) - r d^T / along, applied to dp: with q = d^T dp (5, C, 4),
        # J = k (dp - d q) - (r / along) q.
        q = np.einsum("fci,fip->fcp", d, dp)[:, :, None, :]  # (5, C, 1, 4)
        J = k[..., None, None] * (dp[:, None] - d[..., None] * q) - (r / along[..., None])[..., None] * q
        return r.reshape(5, -1), J.reshape(5, -1, 4)

    def associate(self, rays: RingRays, angles: np.ndarray, candidate: np.ndarray | None = None,
                  ring: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per finger and camera the candidate feature nearest the ring of `angles` (5, 4):
        (index (5, C), used (5, C)). `candidate` (5, C, T): the features that may be each
        finger's (default: class probability >= min_prob)."""
        cfg = self.config
        if candidate is None:
            candidate = np.moveaxis(rays.probs, 2, 0) >= cfg.min_prob
        C, T = rays.dirs_root.shape[:2]
        if T == 0:
            return np.zeros((5, C), np.int64), np.zeros((5, C), bool)
        if ring is None:
            ring = self.ring_and_jacobian(angles, jacobian=False)[0]
        rel = ring[:, None, :] - rays.origin_root_m[None]  # (5, C, 3)
        along = np.einsum("fci,cti->fct", rel, rays.dirs_root)
        # Squared pixel offset of the ring from each ray: |perp|^2 f^2 / along^2.
        off2 = (np.einsum("fci,fci->fc", rel, rel)[..., None] - along * along) / (along * along)
        off2 = np.where(candidate & (along > 0), off2 * (rays.focal_px**2)[None, :, None], np.inf)
        feature = np.argmin(off2, axis=2)
        best = np.take_along_axis(off2, feature[..., None], axis=2)[..., 0]
        return feature, best <= cfg.gate_px**2

    def fit(self, angles: np.ndarray, rays: RingRays, prior_mean_rad: np.ndarray | None = None,
            prior_precision: np.ndarray | None = None, prior_weight: float = 1.0,
            targets_root_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fitted angles (5, 4) from `angles` (5, 4), and which fingers had a ring to fit (5,).
        The prior (means (5, 4), precisions (5, 4, 4)) is optional. `targets_root_m` (5, 3),
        NaN rows for none: triangulated rings, for a finger whose searched ring misses a
        camera's feature."""
        cfg = self.config
        if self._kernel is not None:
            from common.ring_fit_kernel import fit

            return fit(self._kernel, self, angles, rays, prior_mean_rad, prior_precision, prior_weight,
                       targets_root_m)
        angles = np.asarray(angles, float).copy()
        if rays.dirs_root.shape[1] == 0:
            return angles, np.zeros(5, bool)
        have_prior = prior_mean_rad is not None and prior_precision is not None
        D, free = self._dirs, self._free
        if have_prior:
            Pw = prior_weight * prior_precision  # (5, 4, 4) in angles
            P = np.einsum("fpi,fij,fqj->fpq", D, Pw, D)  # in params
        cams = np.arange(rays.dirs_root.shape[0])[None]

        candidate = np.moveaxis(rays.probs, 2, 0) >= cfg.min_prob  # (5, C, T)

        def setup(a, ring_dp):
            feature, use = self.associate(rays, a, candidate, ring_dp[0])
            return rays.dirs_root[cams, feature], np.where(use, rays.focal_px[None] / cfg.sigma_px, 0.0), use

        def evaluate(a, d, scale, jacobian=True, ring_dp=None):
            """Cost (5,), and unless not `jacobian` the gradient (5, 4) and Gauss-Newton
            Hessian (5, 4, 4) in parameters."""
            r, J = self._residuals(rays, *(ring_dp or self.ring_and_jacobian(a, jacobian)), d, scale)
            cost = (r * r).sum(axis=1)
            if have_prior:
                dev = a - prior_mean_rad
                pdev = (Pw @ dev[..., None])[..., 0]
                cost = cost + (dev * pdev).sum(axis=1)
            if J is None:
                return cost, None, None
            Jt = np.swapaxes(J, 1, 2)
            g = (Jt @ r[..., None])[..., 0]
            H = Jt @ J
            if have_prior:
                g, H = g + (D @ pdev[..., None])[..., 0], H + P
            return cost, g, H

        # Index..little on the coupling the fit keeps (the coordinate search moves DIP alone);
        # fingers without a ring to fit come back as they were.
        start = angles.copy()
        k = self.hand.dip_over_pip
        angles[1:, 3] = np.minimum(k * angles[1:, 2], self._lim[1:, 3, 1])
        ring_dp = self.ring_and_jacobian(angles)
        d, scale, use = setup(angles, ring_dp)
        cost, g, H = evaluate(angles, d, scale, ring_dp=ring_dp)
        # A finger whose searched ring misses features some camera has for it takes the
        # features near its triangulated ring instead, if that is more cameras' (the search's
        # hypotheses use a coarse thumb IK, and the prior can outweigh a hypothesis that
        # explains both cameras). The fit then pulls the ring onto them.
        missed = use.sum(axis=1) < candidate.any(axis=2).sum(axis=1)
        if targets_root_m is not None and missed.any():
            have = missed & ~np.isnan(targets_root_m[:, 0])
            at = np.where(have[:, None], targets_root_m, 0.0)
            feature2, use2 = self.associate(rays, angles, candidate, at)
            take = have & (use2.sum(axis=1) > use.sum(axis=1))
            if take.any():
                use = np.where(take[:, None], use2, use)
                d = np.where(take[:, None, None], rays.dirs_root[cams, feature2], d)
                scale = np.where(use, rays.focal_px[None] / cfg.sigma_px, 0.0)
                cost, g, H = evaluate(angles, d, scale, ring_dp=ring_dp)
        fitted = use.any(axis=1)
        if not fitted.any():
            return start, fitted
        lo, hi = self._lim[..., 0], self._lim[..., 1]
        # Levenberg-Marquardt (damping scaled by the curvature): the fit moves a finger only as
        # far as its rings ask; along a direction they leave free (the thumb's) it stays near
        # the search's choice, which edges, silhouette and the prediction made.
        lam = np.full(5, cfg.damping)
        # The unused parameter's row, and a finger with no ring and no prior, stay solvable.
        fixed = (~free)[..., None] * np.eye(4) + 1e-12 * np.eye(4)
        eye = np.eye(4)
        for i in range(cfg.iterations):
            A = H + lam[:, None, None] * (np.diagonal(H, axis1=1, axis2=2)[..., None] * eye) + fixed
            step = np.linalg.solve(A, -(g * free)[..., None])  # (5, 4, 1) params
            trial = np.clip(angles + (self._dirs_t @ step)[..., 0], lo, hi)
            last = i + 1 == cfg.iterations
            cost_t, g_t, H_t = evaluate(trial, d, scale, jacobian=not last)
            better = (cost_t < cost) & fitted
            angles = np.where(better[:, None], trial, angles)
            if last:
                break
            cost = np.where(better, cost_t, cost)
            g = np.where(better[:, None], g_t, g)
            H = np.where(better[:, None, None], H_t, H)
            lam = np.where(better, np.maximum(lam / 10, 1e-9), lam * 10)
        return np.where(fitted[:, None], angles, start), fitted


__all__ = ["RingFit", "RingFitConfig", "RingRays"]
