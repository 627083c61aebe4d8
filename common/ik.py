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

from common.geometry import check_shape, invert_transform
from common.hand_model import FINGERS, HandModel
from common.kinematics import POINT_BASE, POINT_RING, chain_points

THUMB = 0
_NEWTON_ITERATIONS = 4  # from the 512-entry table, Newton converges in 3 (measured)
_TABLE_SIZE = 512
_G_SHIFT = 10.0  # m: larger than any finger's G range, to stack the per-finger tables


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products over the last axis (np.cross has a large per-call overhead)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched 3x3 solve A x = b by the adjugate (np.linalg.solve is slow on tiny systems)."""
    c0 = _cross(A[..., 1, :], A[..., 2, :])
    c1 = _cross(A[..., 2, :], A[..., 0, :])
    c2 = _cross(A[..., 0, :], A[..., 1, :])
    det = np.einsum("...i,...i->...", A[..., 0, :], c0)
    inv_t = np.stack([c0, c1, c2], axis=-1) / det[..., None, None]  # inverse = adj / det
    return np.einsum("...ij,...j->...i", inv_t, b)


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

    def __init__(self, hand: HandModel, tolerance_m: float = 1e-4):
        self.hand = hand
        self.tolerance_m = tolerance_m
        self._models = {f: _error_model(hand, f) for f in range(1, 5)}
        ms = [self._models.get(f) or self._models[1] for f in range(5)]  # row 0 unused (thumb)
        self._L1 = np.array([m.L1 for m in ms])
        self._L2 = np.array([m.L2 for m in ms])
        self._r = np.array([m.r for m in ms])
        self._g = 1.0 + hand.dip_over_pip
        self._pip_max = np.array([m.pip_max_rad for m in ms])
        self._reach_max = np.array([m.reach_max_m for m in ms])
        self._dG0 = np.array([m.dG0 for m in ms])
        # One monotone table for all fingers: finger f's G values shifted by f * _G_SHIFT.
        self._G_cat = np.concatenate([ms[f].G_table + f * _G_SHIFT for f in range(5)])
        self._pip_cat = np.concatenate([ms[f].pip_table for f in range(5)])
        self._root2base = invert_transform(hand.base2root)

    def reach_m(self, finger: int) -> tuple[float, float]:
        """Min and max ring-marker distance from the MCP joint."""
        m = self._models[finger]
        return m.reach_min_m, m.reach_max_m

    def _pip_from_distance(self, f: np.ndarray, d_m: np.ndarray) -> np.ndarray:
        L1, L2, r, g = self._L1[f], self._L2[f], self._r[f], self._g
        d0 = L1 + L2 + r
        G_target = np.sqrt(np.maximum(d0**2 - d_m**2, 0.0))
        pip = np.interp(G_target + f * _G_SHIFT, self._G_cat, self._pip_cat)
        for _ in range(_NEWTON_ITERATIONS):  # Newton on G(pip) = sqrt(H): a simple root at 0
            s1, sg, sg1 = np.sin(pip / 2), np.sin(g * pip / 2), np.sin((g - 1) * pip / 2)
            H = 4.0 * (L1 * L2 * s1**2 + L1 * r * sg**2 + L2 * r * sg1**2)
            dH = 2.0 * (L1 * L2 * np.sin(pip) + L1 * r * g * np.sin(g * pip)
                        + L2 * r * (g - 1) * np.sin((g - 1) * pip))
            G = np.sqrt(H)
            dG = np.where(G > 1e-12, dH / (2.0 * np.maximum(G, 1e-300)), self._dG0[f])
            pip = np.clip(pip - (G - G_target) / dG, 0.0, self._pip_max[f])
        return pip

    def solve(self, finger: int | np.ndarray, targets_root_m: np.ndarray) -> IKResult:
        """Ring-marker targets (..., 3) in the root frame -> 4 DOF of `finger` (1..4; one id,
        or an int array of the targets' batch shape)."""
        targets_root_m = check_shape("targets_root_m", targets_root_m, (3,))
        f = np.broadcast_to(np.asarray(finger, dtype=np.int64), targets_root_m.shape[:-1])
        if np.any((f < 1) | (f > 4)):
            raise ValueError(f"FingerIK solves fingers 1..4 (index..little), got {np.unique(f).tolist()}")
        T = self._root2base[f]
        q = np.einsum("...ij,...j->...i", T[..., :3, :3], targets_root_m) + T[..., :3, 3]
        lim = self.hand.limits_rad[f]  # (..., 4, 2)
        # Step 1, straight finger (PIP = DIP = 0): abduction and MCP point at the target.
        abd = np.arctan2(q[..., 1], q[..., 0])
        flipped = np.arctan2(-q[..., 1], -q[..., 0])  # the finger curled past 90 deg
        use_flip = (abd < lim[..., 0, 0]) | (abd > lim[..., 0, 1])
        abd = np.where(use_flip, flipped, abd)
        u = q[..., 0] * np.cos(abd) + q[..., 1] * np.sin(abd)
        mcp_straight = np.arctan2(-q[..., 2], u)
        # Step 2, error model: distance -> PIP (with DIP = k PIP), correct the MCP estimate.
        d = np.sqrt(u**2 + q[..., 2] ** 2)
        pip = self._pip_from_distance(f, np.minimum(d, self._reach_max[f]))
        L1, L2, r, g = self._L1[f], self._L2[f], self._r[f], self._g
        chain = np.arctan2(L2 * np.sin(pip) + r * np.sin(g * pip),
                           L1 + L2 * np.cos(pip) + r * np.cos(g * pip))
        mcp = _wrap(mcp_straight - chain)
        angles = np.stack([abd, mcp, pip, self.hand.dip_over_pip * pip], axis=-1)
        reached = chain_points(angles, self.hand.base2root[f], self.hand.link_lengths_m[f],
                               self.hand.ring_offsets_m[f])[..., POINT_RING, :]
        residual = np.linalg.norm(reached - targets_root_m, axis=-1)
        inside = np.all((angles >= lim[..., 0] - 1e-9) & (angles <= lim[..., 1] + 1e-9), axis=-1)
        return IKResult(angles, inside & (residual <= self.tolerance_m), residual)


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
    table: ThumbTable = field(init=False)

    def __post_init__(self):
        self.table = build_thumb_table(self.hand, self.step_rad)
        self._ring_f32 = self.table.ring_root_m.astype(np.float32)
        self._base_m = self.hand.base2root[THUMB, :3, 3]

    def _points(self, angles: np.ndarray) -> np.ndarray:
        return chain_points(angles, self.hand.base2root[THUMB], self.hand.link_lengths_m[THUMB],
                            self.hand.ring_offsets_m[THUMB])

    def _ring(self, angles: np.ndarray) -> np.ndarray:
        return self._points(angles)[..., POINT_RING, :]

    def lookup(self, targets_root_m: np.ndarray, seeds: int = 1) -> np.ndarray:
        """The `seeds` nearest table postures to each target (..., seeds, 4): binary search
        on the distance from the thumb base, then the nearest within a window."""
        targets_root_m = np.asarray(targets_root_m, dtype=float)
        t = targets_root_m.reshape(-1, 3)
        d = np.linalg.norm(t - self._base_m, axis=-1)
        n = len(self.table.distance_m)
        w = min(self.window, n)
        seeds = min(seeds, w)
        centre = np.searchsorted(self.table.distance_m, d)
        start = np.clip(centre - w // 2, 0, n - w)
        idx = start[:, None] + np.arange(w)
        diff = self._ring_f32[idx] - t[:, None, :].astype(np.float32)
        err = np.einsum("nwk,nwk->nw", diff, diff)  # squared distances rank the same
        nearest = np.argpartition(err, seeds - 1, axis=1)[:, :seeds] if seeds < w else \
            np.argsort(err, axis=1)
        best = np.take_along_axis(idx, nearest, axis=1)
        return self.table.angles_rad[best].reshape(targets_root_m.shape[:-1] + (seeds, 4))

    def solve(self, targets_root_m: np.ndarray) -> IKResult:
        targets_root_m = check_shape("targets_root_m", targets_root_m, (3,))
        lim = self.hand.limits_rad[THUMB]
        targets = targets_root_m[..., None, :]  # (..., 1, 3) against (..., seeds, 4)
        angles = self.lookup(targets_root_m, self.seeds)
        B = self.hand.base2root[THUMB]
        for _ in range(self.refine_iterations):
            pts = self._points(angles)  # (..., seeds, 5, 3)
            ring = pts[..., POINT_RING, :]
            r = targets - ring  # (..., seeds, 3)
            # Analytic Jacobian of revolute joints: d ring / d theta_i = axis_i x (ring - joint_i).
            ca, sa = np.cos(angles[..., 0:1]), np.sin(angles[..., 0:1])
            y_axis = B[:3, 1] * ca - B[:3, 0] * sa  # flexion axis after abduction
            z_axis = np.broadcast_to(B[:3, 2], y_axis.shape)
            lever = ring[..., None, :] - pts[..., [POINT_BASE, POINT_BASE, 1, 2], :]  # (..., 4, 3)
            axes = np.stack([z_axis, y_axis, y_axis, y_axis], axis=-2)
            J = np.swapaxes(_cross(axes, lever), -1, -2)  # (..., 3, 4)
            # Damped minimum-norm step J^T (J J^T + lambda I)^-1 r: a 3x3 system, solved in closed form.
            A = J @ np.swapaxes(J, -1, -2) + self.damping * np.eye(3)
            step = np.einsum("...ji,...j->...i", J, _solve3(A, r))
            angles = np.clip(angles + step, lim[:, 0], lim[:, 1])
        residual = np.linalg.norm(self._ring(angles) - targets, axis=-1)
        best = np.argmin(residual, axis=-1)[..., None]
        residual = np.take_along_axis(residual, best, axis=-1)[..., 0]
        angles = np.take_along_axis(angles, best[..., None], axis=-2)[..., 0, :]
        return IKResult(angles, residual <= self.tolerance_m, residual)


class HandIK:
    """Both solvers behind one call: `solve(finger, targets)` for any finger 0..4."""

    def __init__(self, hand: HandModel, thumb: ThumbIK | None = None):
        self.hand = hand
        self.fingers = FingerIK(hand)
        self.thumb = thumb or ThumbIK(hand)

    @staticmethod
    def for_hypotheses(hand: HandModel) -> HandIK:
        """Cheaper thumb settings for hypothesis generation, where the observation model and
        the local search refine the posture anyway (measured: median residual still < 0.1 mm)."""
        return HandIK(hand, ThumbIK(hand, window=384, seeds=2, refine_iterations=3))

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
        for rows, solve in ((fingers == THUMB, self.thumb.solve),
                            (fingers != THUMB, lambda t, f=fingers: self.fingers.solve(f[f != THUMB], t))):
            if np.any(rows):
                res = solve(targets_root_m[rows])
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
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    reach = np.array([ik.reach_m(f) for f in range(5)])[fingers]  # (m, 2)
    oc = o - ik.hand.base2root[fingers, :3, 3]
    b = np.einsum("mi,mi->m", oc, d)
    c0 = np.einsum("mi,mi->m", oc, oc)
    disc_out = b * b - (c0 - reach[:, 1] ** 2)
    disc_in = b * b - (c0 - reach[:, 0] ** 2)
    s_out = np.sqrt(np.maximum(disc_out, 0.0))
    s_in = np.sqrt(np.maximum(disc_in, 0.0))
    hits_in = (disc_in >= 0) & (reach[:, 0] > 0)
    # Up to two intervals per ray: [outer entry, inner entry] and [inner exit, outer exit].
    start = np.stack([-b - s_out, np.where(hits_in, -b + s_in, np.inf)], axis=1)
    end = np.stack([np.where(hits_in, -b - s_in, -b + s_out), -b + s_out], axis=1)
    start = np.maximum(start, 0.0)
    ok = (disc_out >= 0)[:, None] & (end > start)
    span = np.where(ok, end - start, 0.0)
    counts = np.where(ok, np.floor((span + 1e-12) / step_m).astype(np.int64) + 1, 0).ravel()
    interval = np.repeat(np.arange(counts.size), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    t = np.where(ok, start, 0.0).ravel()[interval] + (np.arange(counts.sum()) - first) * step_m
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
