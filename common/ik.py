"""Inverse kinematics of the fingers and the thumb, and the reachable ray segment (paper III-A-3).

Index..little: the error-model technique. First the straight-finger estimate (PIP = DIP = 0):
abduction and MCP flexion point the finger at the ring-marker target. Then the error model:
with the natural coupling DIP = k * PIP (k from the hand file, default 2/3) the target's
distance from the MCP fixes PIP, and the angle the curled finger subtends corrects the MCP
estimate. Abduction needs no correction here because all three flexion axes are parallel
(the finger stays in the plane through the abduction direction and the local z axis).

Thumb: the paper's lookup table of all feasible 4-DOF postures at 0.1 rad, sorted by the ring
marker's distance from the thumb base and searched by binary search, then a damped
least-squares refinement below the table's granularity.

All targets are ring-marker positions in the hand root frame (m). Everything is vectorised
over targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from common.geometry import check_shape, invert_transform
from common.hand_model import FINGERS, HandModel
from common.kernel_loader import compiled_loops
from common.kinematics import POINT_BASE, POINT_RING, chain_points

THUMB = 0
_NEWTON_ITERATIONS = 4  # at most: from the 512-entry table, Newton converges in 2-3 (measured)
_NEWTON_DONE_STEP_RAD = 1e-9  # after a step this small the next is ~1e-18 rad (quadratic convergence)
_TABLE_SIZE = 512
_SEED_TIE_M = 1e-9  # thumb seeds whose residuals differ by less reach the target equally
_G_SHIFT = 10.0  # m: larger than any finger's G range, to stack the per-finger tables


def _wrap(angle_rad: np.ndarray) -> np.ndarray:
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi


def _to_base(targets_root_m: np.ndarray, hand: HandModel, finger: int) -> np.ndarray:
    root2base = invert_transform(hand.base2root[finger])
    return targets_root_m @ root2base[:3, :3].T + root2base[:3, 3]


@dataclass(frozen=True)
class _FingerErrorModel:
    """Per-finger constants of the coupled planar chain and the tabulated error model."""

    L1: float
    L2: float
    r: float  # ring offset along the distal link
    g: float  # 1 + k: cumulative flexion of the distal link per unit PIP
    pip_max_rad: float
    reach_max_m: float
    reach_min_m: float
    G_table: np.ndarray  # sqrt(d0^2 - d^2) on the PIP grid: monotone increasing
    pip_table: np.ndarray

    def H(self, pip):
        """d0^2 - d(pip)^2 written with sin^2 to avoid cancellation near PIP = 0."""
        L1, L2, r, g = self.L1, self.L2, self.r, self.g
        return 4.0 * (L1 * L2 * np.sin(pip / 2) ** 2 + L1 * r * np.sin(g * pip / 2) ** 2
                      + L2 * r * np.sin((g - 1) * pip / 2) ** 2)

    @property
    def dG0(self) -> float:
        """dG/dpip at PIP = 0, where G = sqrt(H) has a simple root."""
        L1, L2, r, g = self.L1, self.L2, self.r, self.g
        return float(np.sqrt(L1 * L2 + L1 * r * g**2 + L2 * r * (g - 1) ** 2))


def _error_model(hand: HandModel, finger: int) -> _FingerErrorModel:
    k = hand.dip_over_pip
    lim = hand.limits_rad[finger]
    pip_hi = lim[2, 1] if k == 0 else min(lim[2, 1], lim[3, 1] / k)
    if lim[2, 0] > 0 or lim[3, 0] > 0:
        raise ValueError(f"{FINGERS[finger]}: the coupled IK needs PIP and DIP limits that include 0")
    L1, L2 = hand.link_lengths_m[finger, :2]
    r = hand.ring_offsets_m[finger]
    proto = _FingerErrorModel(float(L1), float(L2), float(r), 1.0 + k, float(pip_hi), 0.0, 0.0,
                              np.zeros(1), np.zeros(1))
    pip_grid = np.linspace(0.0, pip_hi, _TABLE_SIZE)
    G = np.sqrt(proto.H(pip_grid))
    if np.any(np.diff(G) <= 0):
        raise ValueError(f"{FINGERS[finger]}: ring distance is not monotone in PIP over its limits")
    d0 = L1 + L2 + r
    return _FingerErrorModel(float(L1), float(L2), float(r), 1.0 + k, float(pip_hi), float(d0),
                             float(np.sqrt(d0**2 - G[-1] ** 2)), G, pip_grid)


@dataclass(frozen=True)
class IKResult:
    angles_rad: np.ndarray  # (..., 4)
    feasible: np.ndarray  # (...,) bool: inside joint limits and target reached
    residual_m: np.ndarray  # (...,) distance of the reached ring marker from the target


class FingerIK:
    """Error-model IK for index, middle, ring and little (fingers 1..4).

    `solve` takes one finger id or one id per target, so all four fingers' targets can be
    solved in a single vectorised call."""

    def __init__(self, hand: HandModel, tolerance_m: float = 1e-4, kernel: str = "auto"):
        self.hand = hand
        self.tolerance_m = tolerance_m
        self._kernel = compiled_loops(kernel, "ik_kernel")
        self._models = {f: _error_model(hand, f) for f in range(1, 5)}
        ms = [self._models.get(f) or self._models[1] for f in range(5)]  # row 0 unused (thumb)
        L1, L2, r = (np.array([getattr(m, a) for m in ms]) for a in ("L1", "L2", "r"))
        self._L1, self._L2, self._r = L1, L2, r
        self._g = g = 1.0 + hand.dip_over_pip
        self._pip_max = np.array([m.pip_max_rad for m in ms])
        self._reach_max = np.array([m.reach_max_m for m in ms])
        self._dG0 = np.array([m.dG0 for m in ms])
        # Newton on PIP: the six angles whose sines H and dH/dpip need are these multiples of
        # PIP; H and dH are these per-finger combinations (rows) of the first and last three
        # sines (squared for H): see _FingerErrorModel.H.
        self._pip_angle_mult = np.array([0.5, g / 2, (g - 1) / 2, 1.0, g, g - 1])[:, None]
        self._H_coef = 4.0 * np.stack([L1 * L2, L1 * r, L2 * r])  # (3, 5)
        self._dH_coef = 2.0 * np.stack([L1 * L2, L1 * r * g, L2 * r * (g - 1)])
        # One monotone table for all fingers: finger f's G values shifted by f * _G_SHIFT.
        self._G_cat = np.concatenate([ms[f].G_table + f * _G_SHIFT for f in range(5)])
        self._pip_cat = np.concatenate([ms[f].pip_table for f in range(5)])
        root2base = invert_transform(hand.base2root)
        self._root2base_rot = np.ascontiguousarray(root2base[:, :3, :3])
        self._root2base_m = np.ascontiguousarray(root2base[:, :3, 3])
        self._abd_lo, self._abd_hi = hand.limits_rad[:, 0, 0], hand.limits_rad[:, 0, 1]
        self._mcp_lo, self._mcp_hi = hand.limits_rad[:, 1, 0], hand.limits_rad[:, 1, 1]
        if self._kernel is not None:  # the compiled loop's constant arguments
            self._kernel_args = (
                self._root2base_rot, self._root2base_m, *(np.ascontiguousarray(a, float) for a in (
                    self._abd_lo, self._abd_hi, self._mcp_lo, self._mcp_hi)), self._reach_max, self._G_cat,
                self._pip_cat, _G_SHIFT, np.ascontiguousarray(self._H_coef),
                np.ascontiguousarray(self._dH_coef),
                self._dG0, self._pip_max, np.ascontiguousarray(self._pip_angle_mult[:, 0]), L1, L2, r,
                float(g), float(hand.dip_over_pip), _NEWTON_ITERATIONS, _NEWTON_DONE_STEP_RAD)

    def reach_m(self, finger: int) -> tuple[float, float]:
        """Min and max ring-marker distance from the MCP joint."""
        m = self._models[finger]
        return m.reach_min_m, m.reach_max_m

    def _pip_from_distance(self, f: np.ndarray, d_m: np.ndarray) -> np.ndarray:
        """PIP (n,) that puts the ring marker of fingers f (n,) at distances d_m (n,) from the
        MCP (clipped to the reachable PIP range): table interpolation, then Newton."""
        d0 = self._reach_max[f]
        G_target = np.sqrt(np.maximum(d0**2 - d_m**2, 0.0))
        pip = np.interp(G_target + f * _G_SHIFT, self._G_cat, self._pip_cat)
        H_coef, dH_coef = self._H_coef[:, f], self._dH_coef[:, f]
        dG0, pip_max = self._dG0[f], self._pip_max[f]
        for _ in range(_NEWTON_ITERATIONS):  # Newton on G(pip) = sqrt(H): a simple root at 0
            s = np.sin(self._pip_angle_mult * pip)  # (6, n)
            H = np.einsum("kn,kn->n", H_coef, s[:3] * s[:3])
            dH = np.einsum("kn,kn->n", dH_coef, s[3:])
            G = np.sqrt(H)
            dG = np.where(G > 1e-12, dH / (2.0 * np.maximum(G, 1e-300)), dG0)
            new_pip = np.minimum(np.maximum(pip - (G - G_target) / dG, 0.0), pip_max)  # np.clip, faster
            converged = np.max(np.abs(new_pip - pip), initial=0.0) < _NEWTON_DONE_STEP_RAD
            pip = new_pip
            if converged:
                break
        return pip

    def solve(self, finger: int | np.ndarray, targets_root_m: np.ndarray) -> IKResult:
        """Ring-marker targets (..., 3) in the root frame -> 4 DOF of `finger` (1..4; one id,
        or an int array of the targets' batch shape)."""
        targets_root_m = check_shape("targets_root_m", targets_root_m, (3,))
        shape = targets_root_m.shape[:-1]
        f = np.asarray(finger, dtype=np.int64)
        if f.size and (f.min() < 1 or f.max() > 4):
            raise ValueError(f"FingerIK solves fingers 1..4 (index..little), got {np.unique(f).tolist()}")
        f = (f if f.shape == shape else np.broadcast_to(f, shape)).ravel()
        t = targets_root_m.reshape(-1, 3)
        if self._kernel is not None:
            angles, residual, inside = np.empty((len(f), 4)), np.empty(len(f)), np.empty(len(f), bool)
            self._kernel["finger"](np.ascontiguousarray(f), np.ascontiguousarray(t, float),
                                   *self._kernel_args, angles, residual, inside)
            feasible = inside & (residual <= self.tolerance_m)
            return IKResult(angles.reshape(shape + (4,)), feasible.reshape(shape), residual.reshape(shape))
        q = np.einsum("nij,nj->ni", self._root2base_rot[f], t) + self._root2base_m[f]  # base frame
        q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
        abd_lo, abd_hi = self._abd_lo[f], self._abd_hi[f]
        # Step 1, straight finger (PIP = DIP = 0): abduction and MCP point at the target.
        abd = np.arctan2(q1, q0)
        use_flip = (abd < abd_lo) | (abd > abd_hi)
        abd = np.where(use_flip, np.arctan2(-q1, -q0), abd)  # the finger curled past 90 deg
        ca, sa = np.cos(abd), np.sin(abd)
        u = q0 * ca + q1 * sa  # the target in the finger's plane: (u, -q2); off the plane by v
        v = q1 * ca - q0 * sa
        mcp_straight = np.arctan2(-q2, u)
        # Step 2, error model: distance -> PIP (with DIP = k PIP), correct the MCP estimate.
        d = np.sqrt(u**2 + q2**2)
        pip = self._pip_from_distance(f, np.minimum(d, self._reach_max[f]))
        L1, L2, r, g = self._L1[f], self._L2[f], self._r[f], self._g
        # The curled chain from the MCP, in the frame of its first link: (along, across).
        along = L1 + L2 * np.cos(pip) + r * np.cos(g * pip)
        across = L2 * np.sin(pip) + r * np.sin(g * pip)
        mcp = _wrap(mcp_straight - np.arctan2(across, along))
        angles = np.empty((len(f), 4))
        angles[:, 0], angles[:, 1], angles[:, 2] = abd, mcp, pip
        angles[:, 3] = self.hand.dip_over_pip * pip
        # The chain points along the target's direction in the plane, so the ring marker misses
        # the target by the difference in distance and by the target's offset from the plane.
        residual = np.sqrt((d - np.sqrt(along**2 + across**2)) ** 2 + v**2)
        # PIP and DIP are within their limits by construction (the PIP range of the model).
        inside = ((abd >= abd_lo - 1e-9) & (abd <= abd_hi + 1e-9)
                  & (mcp >= self._mcp_lo[f] - 1e-9) & (mcp <= self._mcp_hi[f] + 1e-9))
        feasible = inside & (residual <= self.tolerance_m)
        return IKResult(angles.reshape(shape + (4,)), feasible.reshape(shape), residual.reshape(shape))


@dataclass(frozen=True)
class ThumbTable:
    """All feasible thumb postures on a grid, sorted by ring-marker distance from the CMC."""

    angles_rad: np.ndarray  # (M, 4)
    ring_root_m: np.ndarray  # (M, 3)
    distance_m: np.ndarray  # (M,) ascending
    step_rad: float

    @property
    def reach_m(self) -> tuple[float, float]:
        return float(self.distance_m[0]), float(self.distance_m[-1])


def build_thumb_table(hand: HandModel, step_rad: float = 0.1) -> ThumbTable:
    # The grid includes each upper limit even when it is not a whole number of steps away.
    axes = [np.unique(np.r_[np.arange(lo, hi - 1e-9, step_rad), hi]) for lo, hi in hand.limits_rad[THUMB]]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 4)
    pts = chain_points(grid, hand.base2root[THUMB], hand.link_lengths_m[THUMB],
                       hand.ring_offsets_m[THUMB])
    ring = pts[:, POINT_RING]
    dist = np.linalg.norm(ring - pts[:, POINT_BASE], axis=-1)
    order = np.argsort(dist, kind="stable")
    return ThumbTable(grid[order], ring[order], dist[order], step_rad)


@dataclass
class ThumbIK:
    """Lookup-table thumb IK with damped least-squares refinement."""

    hand: HandModel
    step_rad: float = 0.1
    window: int = 1024  # table entries examined around the binary-search position (about +-1 mm)
    refine_iterations: int = 12
    seeds: int = 3  # nearest table entries refined; the best wins (a single seed can stall)
    damping: float = 1e-6
    tolerance_m: float = 1e-3
    # "auto": the compiled loop (common/ik_kernel.py) when numba is there; "numpy": this
    # module's arrays (the reference the loop is tested against).
    kernel: str = "auto"
    table: ThumbTable = field(init=False)

    def __post_init__(self):
        self.table = build_thumb_table(self.hand, self.step_rad)
        self._angles_by_joint = np.ascontiguousarray(self.table.angles_rad.T)  # (4, M)
        self._ring_by_axis_f32 = np.ascontiguousarray(self.table.ring_root_m.T, dtype=np.float32)
        self._ring_windows_f32 = np.zeros((3, 0, 0), np.float32)  # built by _windows
        B = self.hand.base2root[THUMB]
        self._base_rot, self._base_m = B[:3, :3], B[:3, 3]
        L1, L2, _ = self.hand.link_lengths_m[THUMB]
        r = self.hand.ring_offsets_m[THUMB]
        # _link_angle_mix @ angles = abduction, then the absolute angles of the proximal, middle
        # and distal links in the flexion plane (sums of the flexions up to each link).
        self._link_angle_mix = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 1, 1, 0], [0, 1, 1, 1]], float)
        # _lever_mix_m @ (cos or sin of those link angles) = the ring marker's offsets from the
        # CMC, MCP and IP flexion joints along the finger (or below it).
        self._lever_mix_m = np.array([[L1, L2, r], [0.0, L2, r], [0.0, 0.0, r]])
        self._kernel = compiled_loops(self.kernel, "ik_kernel")
        self._levers_m = (float(L1), float(L2), float(r))

    def _windows(self) -> np.ndarray:
        """Every window of `window` consecutive table ring positions, per coordinate:
        (3, M - w + 1, w) float32 views (rebuilt only when `window` changes)."""
        w = min(self.window, len(self.table.distance_m))
        if self._ring_windows_f32.shape[-1] != w:
            self._ring_windows_f32 = sliding_window_view(self._ring_by_axis_f32, w, axis=1)
        return self._ring_windows_f32

    def _nearest(self, t: np.ndarray, seeds: int) -> np.ndarray:
        """Table indices (n, seeds) of the postures nearest to targets (n, 3), nearest first:
        binary search on the distance from the thumb base, then the nearest in 3-D within
        the window of table entries around that position."""
        windows = self._windows()
        n_table, w = len(self.table.distance_m), windows.shape[-1]
        # (np.linalg.norm, as the table: the sorted distances come in blocks of equal values)
        centre = np.searchsorted(self.table.distance_m, np.linalg.norm(t - self._base_m, axis=-1))
        start = np.minimum(np.maximum(centre - w // 2, 0), n_table - w)  # np.clip, faster on ints
        diff = windows[:, start] - t.T.astype(np.float32)[:, :, None]  # (3, n, w)
        err = np.einsum("knw,knw->nw", diff, diff)  # squared distances rank the same
        best = np.empty((len(t), min(seeds, w)), dtype=np.int64)
        for k in range(best.shape[1]):  # a few argmins beat partitioning every window
            best[:, k] = np.argmin(err, axis=1)
            if k + 1 < best.shape[1]:
                err[np.arange(len(t)), best[:, k]] = np.inf
        return start[:, None] + best

    def lookup(self, targets_root_m: np.ndarray, seeds: int = 1) -> np.ndarray:
        """The `seeds` nearest table postures to each target (..., seeds, 4): binary search
        on the distance from the thumb base, then the nearest within a window."""
        targets_root_m = np.asarray(targets_root_m, dtype=float)
        idx = self._nearest(targets_root_m.reshape(-1, 3), seeds)
        return self.table.angles_rad[idx].reshape(targets_root_m.shape[:-1] + idx.shape[1:] + (4,))

    def _ring_offsets(self, angles: np.ndarray, targets_base_m: np.ndarray):
        """The planar chains of postures (4, n) (joint-major) in their abducted base frames
        (x along the straight thumb, y the flexion axis, z the base z axis), and the targets'
        errors there; targets (3, n) in the base frame.

        Returns the ring marker's offsets from the CMC, MCP and IP flexion joints along x and
        along -z, (2, 3, n) (so [:, 0] is the ring marker relative to the base), and the target
        minus the ring marker (ex, ey, ez; each (n,)).
        """
        link_angles = self._link_angle_mix @ angles
        trig = np.empty((2,) + link_angles.shape)
        np.cos(link_angles, out=trig[0])
        np.sin(link_angles, out=trig[1])
        levers = self._lever_mix_m @ trig[:, 1:]
        c, s = trig[0, 0], trig[1, 0]
        q0, q1, q2 = targets_base_m
        ex = q0 * c + q1 * s - levers[0, 0]
        ey = q1 * c - q0 * s
        ez = q2 + levers[1, 0]
        return levers, ex, ey, ez

    def _refine(self, angles: np.ndarray, targets_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Damped least squares from postures (4, n) towards base-frame targets (3, n): the
        refined postures (4, n) and their residuals (n,)."""
        lo, hi = self.hand.limits_rad[THUMB, :, :1], self.hand.limits_rad[THUMB, :, 1:]
        lam = self.damping
        for _ in range(self.refine_iterations):
            levers, ex, ey, ez = self._ring_offsets(angles, targets_base_m)
            # Analytic Jacobian (revolute joints: axis x lever) in the abducted frame: the
            # abduction moves the ring along y by its x offset u from the base; flexion k along
            # (-h_k, 0, -u_k) for its offsets (u_k, h_k) = levers[:, k]. So J J^T + lambda I is
            # block diagonal: y alone, and a 2x2 system in x, z.
            u, h = levers
            gram = np.einsum("akn,bkn->abn", levers, levers)
            a_xx, a_zz, a_xz = gram[1, 1] + lam, gram[0, 0] + lam, gram[0, 1]
            det = a_xx * a_zz - a_xz * a_xz
            # Damped minimum-norm step J^T (J J^T + lambda I)^-1 e, (x, z) part negated.
            zx_neg = (a_xz * ez - a_zz * ex) / det
            zz_neg = (a_xz * ex - a_xx * ez) / det
            step = np.empty_like(angles)
            step[0] = u[0] * ey / (u[0] * u[0] + lam)
            np.add(h * zx_neg, u * zz_neg, out=step[1:])
            angles = angles + step
            np.minimum(np.maximum(angles, lo, out=angles), hi, out=angles)  # np.clip, faster
        _, ex, ey, ez = self._ring_offsets(angles, targets_base_m)
        return angles, np.sqrt(ex * ex + ey * ey + ez * ez)

    def solve(self, targets_root_m: np.ndarray) -> IKResult:
        targets_root_m = check_shape("targets_root_m", targets_root_m, (3,))
        t = targets_root_m.reshape(-1, 3)
        shape = targets_root_m.shape[:-1]
        if self._kernel is not None:
            angles, residual = np.empty((len(t), 4)), np.empty(len(t))
            lim = self.hand.limits_rad[THUMB]
            self._kernel["thumb"](np.ascontiguousarray(t, float), self.table.distance_m,
                                  self._ring_by_axis_f32, self._angles_by_joint,
                                  np.ascontiguousarray(self._base_m), np.ascontiguousarray(self._base_rot),
                                  int(self.window), int(self.seeds),
                                  *self._levers_m, np.ascontiguousarray(lim[:, 0]),
                                  np.ascontiguousarray(lim[:, 1]), float(self.damping),
                                  int(self.refine_iterations), _SEED_TIE_M, angles, residual)
            residual = residual.reshape(shape)
            return IKResult(angles.reshape(shape + (4,)), residual <= self.tolerance_m, residual)
        idx = self._nearest(t, self.seeds)
        seeds = idx.shape[1]
        q = np.repeat(((t - self._base_m) @ self._base_rot).T, seeds, axis=1)  # (3, n seeds), base frame
        angles, residual = self._refine(self._angles_by_joint[:, idx.ravel()], q)
        # The nearest seed among those within _SEED_TIE_M of the best residual: seeds that all
        # reach the target (the thumb's free direction) differ by rounding alone.
        res = residual.reshape(-1, seeds)
        tied = res <= np.min(res, axis=1, keepdims=True) + _SEED_TIE_M
        best = np.argmax(tied, axis=-1) + seeds * np.arange(len(t))
        residual = residual[best].reshape(shape)
        return IKResult(angles[:, best].T.reshape(shape + (4,)), residual <= self.tolerance_m, residual)


class HandIK:
    """Both solvers behind one call: `solve(finger, targets)` for any finger 0..4."""

    def __init__(self, hand: HandModel, thumb: ThumbIK | None = None, kernel: str = "auto"):
        self.hand = hand
        self.fingers = FingerIK(hand, kernel=kernel)
        self.thumb = thumb or ThumbIK(hand, kernel=kernel)
        # (5, 2) min and max ring-marker distance from each finger's base joint (see reach_m).
        self.reach_table_m = np.array([self.reach_m(f) for f in range(5)])
        self.base_m = np.ascontiguousarray(hand.base2root[:, :3, 3], float)  # (5, 3) base joints, root frame

    @staticmethod
    def for_hypotheses(hand: HandModel, kernel: str = "auto") -> HandIK:
        """Cheaper thumb settings for hypothesis generation, where the observation model and
        the local search refine the posture anyway (measured: median residual still < 0.1 mm)."""
        return HandIK(hand, ThumbIK(hand, window=384, seeds=2, refine_iterations=3, kernel=kernel), kernel)

    def solve(self, finger: int, targets_root_m: np.ndarray) -> IKResult:
        return self.thumb.solve(targets_root_m) if finger == THUMB else \
            self.fingers.solve(finger, targets_root_m)

    def solve_rows(self, fingers: np.ndarray, targets_root_m: np.ndarray) -> IKResult:
        """(n,) finger ids and (n, 3) targets: the thumb's rows by its table, the others by
        the error model, each in one call."""
        fingers = np.asarray(fingers, dtype=np.int64)
        angles = np.zeros((len(fingers), 4))
        feasible = np.zeros(len(fingers), dtype=bool)
        residual = np.zeros(len(fingers))
        is_thumb = fingers == THUMB
        for rows, solve in ((np.flatnonzero(is_thumb), lambda rows: self.thumb.solve(targets_root_m[rows])),
                            (np.flatnonzero(~is_thumb),
                             lambda rows: self.fingers.solve(fingers[rows], targets_root_m[rows]))):
            if len(rows):
                res = solve(rows)
                angles[rows], feasible[rows], residual[rows] = res.angles_rad, res.feasible, res.residual_m
        return IKResult(angles, feasible, residual)

    def reach_m(self, finger: int) -> tuple[float, float]:
        """Min and max distance of the ring marker from the finger's base joint."""
        return self.thumb.table.reach_m if finger == THUMB else self.fingers.reach_m(finger)


@dataclass(frozen=True)
class ReachableSegment:
    """Samples of a camera ray that the finger's ring marker can reach (paper Fig. 7)."""

    t_m: np.ndarray  # (n,) distance along the ray from its origin
    targets_root_m: np.ndarray  # (n, 3)
    angles_rad: np.ndarray  # (n, 4) IK solution per sample
    residual_m: np.ndarray  # (n,)

    def __len__(self) -> int:
        return len(self.t_m)

    @property
    def range_m(self) -> tuple[float, float] | None:
        return (float(self.t_m[0]), float(self.t_m[-1])) if len(self.t_m) else None


def ray_shell_intervals(origin_m: np.ndarray, direction: np.ndarray, centre_m: np.ndarray,
                        r_min_m: float, r_max_m: float) -> list[tuple[float, float]]:
    """Parts (t >= 0) of the ray origin + t * direction inside the shell r_min <= |p - c| <= r_max."""
    direction = direction / np.linalg.norm(direction)
    oc = origin_m - centre_m
    b = float(oc @ direction)
    c0 = float(oc @ oc)

    def sphere(r):
        disc = b * b - (c0 - r * r)
        if disc < 0:
            return None
        s = np.sqrt(disc)
        return -b - s, -b + s

    outer = sphere(r_max_m)
    if outer is None:
        return []
    inner = sphere(r_min_m) if r_min_m > 0 else None
    parts = [outer] if inner is None else [(outer[0], inner[0]), (inner[1], outer[1])]
    return [(max(a, 0.0), z) for a, z in parts if z > max(a, 0.0)]


def ray_samples_batch(ik: HandIK, fingers: np.ndarray, origins_root_m: np.ndarray, dirs_root: np.ndarray,
                      step_m: float = 0.002) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`ray_samples` for m (finger, ray) pairs at once: the ray index (n,), distance t (n,) and
    point (n, 3) of every sample. Each ray's shell parts are sampled from their start at a
    constant step, as `ray_shell_intervals` and `ray_samples` define."""
    if step_m <= 0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    fingers = np.asarray(fingers, dtype=np.int64)
    o = check_shape("origins_root_m", origins_root_m, (3,)).reshape(-1, 3)
    d = check_shape("dirs_root", dirs_root, (3,)).reshape(-1, 3)
    kernel = ik.fingers._kernel
    if kernel is not None:  # the same samples, compiled (common/ik_kernel.py)
        return kernel["rays"](np.ascontiguousarray(fingers), np.ascontiguousarray(o, float),
                              np.ascontiguousarray(d, float), ik.reach_table_m, ik.base_m, float(step_m))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    reach = ik.reach_table_m[fingers]  # (m, 2)
    oc = o - ik.hand.base2root[fingers, :3, 3]
    b = np.einsum("mi,mi->m", oc, d)
    c0 = np.einsum("mi,mi->m", oc, oc)
    disc_out = b * b - (c0 - reach[:, 1] ** 2)
    disc_in = b * b - (c0 - reach[:, 0] ** 2)
    s_out = np.sqrt(np.maximum(disc_out, 0.0))
    s_in = np.sqrt(np.maximum(disc_in, 0.0))
    hits_in = (disc_in >= 0) & (reach[:, 0] > 0)
    # Up to two intervals per ray: [outer entry, inner entry] and [inner exit, outer exit].
    start, end = np.empty((len(b), 2)), np.empty((len(b), 2))
    start[:, 0] = np.maximum(-b - s_out, 0.0)
    start[:, 1] = np.where(hits_in, np.maximum(s_in - b, 0.0), np.inf)
    end[:, 0] = np.where(hits_in, -b - s_in, s_out - b)
    end[:, 1] = s_out - b
    ok = (disc_out >= 0)[:, None] & (end > start)
    span = np.where(ok, end - start, 0.0)
    counts = np.where(ok, np.floor((span + 1e-12) / step_m).astype(np.int64) + 1, 0).ravel()
    interval = np.repeat(np.arange(counts.size), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    t = np.where(ok, start, 0.0).ravel()[interval] + (np.arange(len(interval)) - first) * step_m
    ray = interval // 2
    return ray, t, o[ray] + t[:, None] * d[ray]


def ray_samples(ik: HandIK, finger: int, ray_origin_root_m: np.ndarray, ray_dir_root: np.ndarray,
                step_m: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Distances t (n,) and points (n, 3) at a constant step along the part of the ray inside
    the finger's reach shell (no IK yet): the candidates of `reachable_segment`."""
    origin = check_shape("ray_origin_root_m", ray_origin_root_m, (3,))
    direction = check_shape("ray_dir_root", ray_dir_root, (3,))
    _, t, pts = ray_samples_batch(ik, np.array([finger]), origin[None], direction[None], step_m)
    return t, pts


def reachable_segment(ik: HandIK, finger: int, ray_origin_root_m: np.ndarray,
                      ray_dir_root: np.ndarray, step_m: float = 0.002) -> ReachableSegment:
    """Sample the ray through a fingertip feature at a constant step inside the finger's reach
    and keep the samples the IK reaches within the joint limits. Unreachable rays yield none."""
    t, targets = ray_samples(ik, finger, ray_origin_root_m, ray_dir_root, step_m)
    if len(t) == 0:
        return ReachableSegment(t, targets, np.zeros((0, 4)), np.zeros(0))
    res = ik.solve(finger, targets)
    keep = res.feasible
    return ReachableSegment(t[keep], targets[keep], res.angles_rad[keep], res.residual_m[keep])
