"""Posture hypothesis generation (paper III-A-3): root pose from the palm markers, finger
hypotheses along the rays through the fingertip features, multi-camera root refinement and
fingertip triangulation. Pure math on arrays.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from common.camera import CameraModel
from common.geometry import (
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    rotation_angle_rad,
    rotvec_to_matrix,
)
from common.hand_model import HandModel
from common.ik import HandIK, ray_samples_batch
from common.kernel_loader import compiled_loops
from common.marker_pose import marker_poses
from common.observation import CameraObservation, marker_corners_marker_frame


@dataclass(frozen=True)
class RootCandidate:
    """One solution of one palm marker seen by one camera: T = T2^-1 applied to T1."""

    cam_id: str
    marker_id: int
    rank: int  # 0: best by the four-corner error, 1: the planar flip
    root2cam: np.ndarray  # (4, 4)
    err_px: float  # four-corner RMS reprojection error


def root_candidates(obs: CameraObservation, cam: CameraModel, hand: HandModel) -> list[RootCandidate]:
    """Both N-vector solutions (refined) of every known palm marker the camera sees."""
    return root_candidates_all({obs.cam_id: obs}, {obs.cam_id: cam}, hand)


def root_candidates_all(observations: dict[str, CameraObservation], cameras: dict[str, CameraModel],
                        hand: HandModel) -> list[RootCandidate]:
    """`root_candidates` of every camera, in camera then marker order, with every marker of
    one size solved in one batch (marker_poses costs about the same for one or ten)."""
    rows = []  # (cam_id, marker_id, marker, normalised corners (4, 2), focal px)
    for cam_id, obs in observations.items():
        seen = [(marker_id, hand.palm_markers[marker_id], corners_px)
                for marker_id, corners_px in obs.markers.items() if marker_id in hand.palm_markers]
        if not seen:
            continue
        cam = cameras[cam_id]
        corners_norm = cam.undistort_pixels(np.array([px for _, _, px in seen], dtype=float))  # (k, 4, 2)
        rows += [(cam_id, marker_id, marker, c, cam.fx)
                 for (marker_id, marker, _), c in zip(seen, corners_norm, strict=True)]
    solved: list = [None] * len(rows)
    for side in {r[2].side_m for r in rows}:
        idx = [i for i, r in enumerate(rows) if r[2].side_m == side]
        T, valid, err = marker_poses(np.stack([rows[i][3] for i in idx]), side)
        for j, i in enumerate(idx):
            solved[i] = (T[j], valid[j], err[j])
    out: list[RootCandidate] = []
    for (cam_id, marker_id, marker, _, fx), (T, valid, err) in zip(rows, solved, strict=True):
        root2cam = T @ invert_transform(marker.marker2root)
        for rank in range(2):
            if valid[rank]:
                out.append(RootCandidate(cam_id, marker_id, rank, root2cam[rank], float(err[rank] * fx)))
    return out


def choose_candidate(cands: list[RootCandidate], previous_root2cam: np.ndarray | None,
                     ambiguity_ratio: float = 4.0) -> RootCandidate | None:
    """Best candidate of one camera: by corner error, unless the flip is within
    `ambiguity_ratio` of it; then by closeness to the previous orientation (temporal prior)."""
    if not cands:
        return None
    cands = sorted(cands, key=lambda c: c.err_px)
    best = cands[0]
    if previous_root2cam is None:
        return best
    close = [c for c in cands if c.err_px <= ambiguity_ratio * max(best.err_px, 0.05)]
    angles = [float(rotation_angle_rad(c.root2cam[:3, :3], previous_root2cam[:3, :3])) for c in close]
    return close[int(np.argmin(angles))]


@dataclass(frozen=True)
class MarkerCorners:
    """Every seen palm marker of all cameras, stacked one row per (camera, marker) in
    observation order, with its camera's model, so all cameras project in one pass. Camera
    arrays have one row per marker, or a single row when one camera saw them all."""

    obj_root_h: np.ndarray  # (k, 4, 4) homogeneous corner coordinates (column per corner), root frame
    px: np.ndarray  # (k, 4, 2) observed distorted pixels
    world2cam: np.ndarray  # (k | 1, 3, 4) rows of the marker's camera's world2cam
    focal_px: np.ndarray  # (k | 1, 2, 1) fx, fy
    center_px: np.ndarray  # (k | 1, 2, 1) cx, cy
    dist: np.ndarray  # (8, k | 1, 1) OpenCV distortion coefficients (CameraModel order)
    terms: frozenset[str]  # distortion terms with a non-zero coefficient: "k3", "rational", "tangential"

    def __len__(self) -> int:
        """Number of corners."""
        return 4 * len(self.px)

    def project(self, root2world: np.ndarray) -> np.ndarray:
        """Pixels (B, k, 4, 2) of the corners for root poses (B, 4, 4); NaN behind a camera.

        CameraModel.project's model (OpenCV rational + tangential distortion) for all cameras
        at once; terms whose coefficients are all zero are skipped (they add exact zeros)."""
        p = (self.world2cam @ root2world[:, None]) @ self.obj_root_h  # (B, k, 3, 4 corners)
        z = p[:, :, 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :, :2] / np.where(z > 0, z, np.nan)
        x, y = xy[:, :, 0], xy[:, :, 1]
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        r2 = x * x + y * y
        if "k3" in self.terms:
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        else:
            radial = 1.0 + r2 * (k1 + r2 * k2)
        if "rational" in self.terms:
            radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xy = xy * radial[:, :, None]
        if "tangential" in self.terms:
            xy2 = 2.0 * x * y
            xy[:, :, 0] = xy[:, :, 0] + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
            xy[:, :, 1] = xy[:, :, 1] + p1 * (r2 + 2.0 * y * y) + p2 * xy2
        return (xy * self.focal_px + self.center_px).transpose(0, 1, 3, 2)


@functools.lru_cache(maxsize=32)
def _camera_arrays(cam: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, frozenset[str]]:
    """A camera's rows for MarkerCorners: world2cam (3, 4), focal (2, 1) and centre (2, 1) px,
    distortion (8, 1) and its non-zero terms (cameras are immutable)."""
    dist = cam.dist
    terms = {"k3": dist[4] != 0, "rational": np.any(dist[5:]), "tangential": np.any(dist[2:4])}
    return (cam.world2cam[:3], np.array([[cam.fx], [cam.fy]]), np.array([[cam.cx], [cam.cy]]), dist[:, None],
            frozenset(name for name, used in terms.items() if used))


def marker_observations(observations: dict[str, CameraObservation], cameras: dict[str, CameraModel],
                        hand: HandModel) -> MarkerCorners:
    """All cameras' seen palm markers with their corners' object points and cameras, stacked."""
    obj, px, cams = [], [], []
    for cam_id, obs in observations.items():
        for marker_id, corners_px in obs.markers.items():
            marker = hand.palm_markers.get(marker_id)
            if marker is None:
                continue
            obj.append(marker.marker2root @ _marker_corners_h(marker.side_m))
            px.append(corners_px)
            cams.append(cameras[cam_id])
    if cams and all(c is cams[0] for c in cams):  # one camera: its rows broadcast over markers
        world2cam, focal, center, dist, terms = _camera_arrays(cams[0])
        world2cam, focal, center, dist = world2cam[None], focal[None], center[None], dist[:, None]
    else:
        blocks = [_camera_arrays(c) for c in cams]
        world2cam, focal, center, dist = (np.array([b[i] for b in blocks]).reshape((-1,) + shape)
                                          for i, shape in enumerate([(3, 4), (2, 1), (2, 1), (8, 1)]))
        dist = dist.transpose(1, 0, 2)
        terms = frozenset().union(*(b[4] for b in blocks))
    return MarkerCorners(np.array(obj).reshape(-1, 4, 4), np.array(px, dtype=float).reshape(-1, 4, 2),
                         world2cam, focal, center, dist, terms)


@functools.lru_cache(maxsize=8)
def _marker_corners_h(side_m: float) -> np.ndarray:
    """(4, 4) homogeneous marker-frame corners (observation's ArUco order), one column each."""
    out = np.ones((4, 4))
    out[:3] = marker_corners_marker_frame(side_m).T
    out.setflags(write=False)
    return out


def multi_camera_rms_px(root2world: np.ndarray, corners: MarkerCorners, kernel: str = "auto") -> np.ndarray:
    """RMS reprojection error (px) of all cameras' palm-marker corners for root poses
    (..., 4, 4) -> (...); inf where a corner does not project. `kernel`: "auto" the compiled
    loop (common/root_kernel.py) when numba is there, "numpy" these arrays (the reference)."""
    compiled = compiled_loops(kernel, "root_kernel")
    if compiled is not None and len(corners):
        from common import root_kernel

        return root_kernel.rms(compiled, root2world, corners)
    T = np.asarray(root2world, dtype=float)
    err = (corners.project(T.reshape(-1, 4, 4)) - corners.px).reshape(-1, 2 * len(corners))
    rms = np.sqrt(np.add.reduce(err * err, axis=-1) / len(corners))
    return np.where(np.isfinite(rms), rms, np.inf).reshape(T.shape[:-2])


@dataclass(frozen=True)
class RootPrior:
    """A predicted root pose and its uncertainty: a soft constraint for the refinement, so
    that directions the marker corners barely constrain (a small marker's tilt) follow the
    motion instead of the corner noise."""

    root2world: np.ndarray  # (4, 4)
    sigma_rad: float = 0.03
    sigma_m: float = 0.004


def predict_root(history: list[tuple[int, np.ndarray]], t_ns: int) -> np.ndarray | None:
    """Constant-velocity extrapolation of root poses [(t_ns, root2x)] (the last two) to t_ns."""
    if not history:
        return None
    if len(history) == 1:
        return history[-1][1]
    (t0, T0), (t1, T1) = history[-2], history[-1]
    if t1 <= t0:
        return T1
    ratio = (t_ns - t1) / (t1 - t0)
    if not 0.0 <= ratio <= 3.0:
        return T1
    dR = T0[:3, :3].T @ T1[:3, :3]
    R = T1[:3, :3] @ rotvec_to_matrix(matrix_to_rotvec(dR) * ratio)
    return make_transform(R, T1[:3, 3] + (T1[:3, 3] - T0[:3, 3]) * ratio)


# Forward differences of refine_root_world: pose variants rot(delta_w) R, t + delta_t for
# delta = 0 and eps along each of the 6 coordinates.
_FD_EPS = 1e-6
_FD_DELTAS = np.vstack([np.zeros(6), _FD_EPS * np.eye(6)])
_FD_ROTATIONS = rotvec_to_matrix(_FD_DELTAS[:, :3])  # (7, 3, 3)


def _pose_variants(T: np.ndarray) -> np.ndarray:
    """(7, 4, 4): T itself, then T perturbed by eps along each coordinate."""
    out = np.zeros((7, 4, 4))
    out[:, :3, :3] = _FD_ROTATIONS @ T[:3, :3]
    out[:, :3, 3] = T[:3, 3] + _FD_DELTAS[:, 3:]
    out[:, 3, 3] = 1.0
    return out


def refine_root_world(root2world: np.ndarray, observations: dict[str, CameraObservation],
                      cameras: dict[str, CameraModel], hand: HandModel, iterations: int = 2,
                      damping: float = 1e-3, prior: RootPrior | None = None,
                      corner_sigma_px: float = 0.3, corners: MarkerCorners | None = None,
                      kernel: str = "auto") -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the 6-DOF root pose over all cameras' marker corners (px), with
    an optional prior on the pose. The Jacobian is by forward differences: each evaluation
    projects the pose and its 6 variants in one batch (the variants of an accepted pose are
    the next iteration's Jacobian). Returns the pose and the corners' RMS reprojection error
    (px). `corners`: marker_observations(observations, cameras, hand), if already built.
    `kernel`: "auto" the compiled loop (common/root_kernel.py) when numba is there, "numpy"
    this function's arrays (the reference)."""
    compiled = compiled_loops(kernel, "root_kernel")
    if corners is None:
        corners = marker_observations(observations, cameras, hand)
    n_px = len(corners)
    if not n_px:
        return root2world, float("inf")
    if compiled is not None:
        from common import root_kernel

        return root_kernel.refine(compiled, root2world, corners, prior, iterations, damping,
                                  corner_sigma_px, _FD_ROTATIONS, _FD_DELTAS, _FD_EPS)

    def residuals(T_batch: np.ndarray) -> np.ndarray:  # (B, 4, 4) -> (B, 2M [+ 6])
        res = [((corners.project(T_batch) - corners.px) / corner_sigma_px).reshape(len(T_batch), -1)]
        if prior is not None:
            P = prior.root2world
            dR = np.swapaxes(T_batch[:, :3, :3], -1, -2) @ P[:3, :3]
            res.append(matrix_to_rotvec(dR) / prior.sigma_rad)
            res.append((T_batch[:, :3, 3] - P[:3, 3]) / prior.sigma_m)
        return np.concatenate(res, axis=1)

    T = np.asarray(root2world, dtype=float)
    lam = damping
    r = residuals(_pose_variants(T))  # row 0: T itself
    cost = float(r[0] @ r[0])
    for _ in range(iterations):
        if not np.all(np.isfinite(r)):
            break
        J = (r[1:] - r[0]).T / _FD_EPS  # (2M, 6)
        JtJ = J.T @ J
        step = -np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), J.T @ r[0])
        T_new = make_transform(rotvec_to_matrix(step[:3]) @ T[:3, :3], T[:3, 3] + step[3:])
        r_new = residuals(_pose_variants(T_new))
        cost_new = float(r_new[0] @ r_new[0])
        if np.isfinite(cost_new) and cost_new < cost:
            converged = cost - cost_new < 1e-6 * cost
            T, cost, lam, r = T_new, cost_new, max(lam / 3, 1e-9), r_new
            if converged:
                break
        else:
            lam *= 10
    corner_res = r[0, : 2 * n_px] * corner_sigma_px
    return T, float(np.sqrt(np.sum(corner_res**2) / n_px))


@dataclass(frozen=True)
class FingerHypotheses:
    finger: np.ndarray  # (H,) int
    angles_rad: np.ndarray  # (H, 4)
    source: np.ndarray  # (H,) int: 0 ray sample, 1 triangulated, 2 predicted, 3 last

    def __len__(self) -> int:
        return len(self.finger)

    def subset(self, index: np.ndarray) -> FingerHypotheses:
        return FingerHypotheses(self.finger[index], self.angles_rad[index], self.source[index])

    @staticmethod
    def concat(parts: list[FingerHypotheses]) -> FingerHypotheses:
        parts = [p for p in parts if len(p)]
        if not parts:
            return FingerHypotheses(np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0, np.int64))
        return FingerHypotheses(np.concatenate([p.finger for p in parts]),
                                np.concatenate([p.angles_rad for p in parts]),
                                np.concatenate([p.source for p in parts]))

    @staticmethod
    def from_postures(finger_angles_rad: np.ndarray, source: int) -> FingerHypotheses:
        """One hypothesis per finger from a (5, 4) posture."""
        return FingerHypotheses(np.arange(5), np.asarray(finger_angles_rad, float).reshape(5, 4),
                                np.full(5, source))


SOURCE_RAY, SOURCE_TRIANGULATED, SOURCE_PREDICTED, SOURCE_LAST = range(4)


@dataclass(frozen=True)
class RayBundle:
    """One camera's fingertip features as rays in the root frame."""

    origin_root_m: np.ndarray  # (3,) camera centre
    dirs_root: np.ndarray  # (n, 3) unit rays
    probs: np.ndarray  # (n, 5) class probabilities


def ray_bundle(obs: CameraObservation, rays_cam: np.ndarray, root2cam: np.ndarray) -> RayBundle:
    cam2root = invert_transform(root2cam)
    return RayBundle(cam2root[:3, 3], rays_cam @ cam2root[:3, :3].T, obs.tip_probs)


def ray_hypotheses(ik: HandIK, bundles: list[RayBundle], min_prob: float = 0.15,
                   step_m: float = 0.002, extra_targets: dict[int, np.ndarray] | None = None
                   ) -> FingerHypotheses:
    """Samples of the reachable segment of every fingertip feature's ray (paper Fig. 7), for
    every finger whose class probability reaches `min_prob`, from all cameras; plus any
    `extra_targets` (finger -> (m, 3) points, e.g. triangulated). All targets of one finger
    are solved by IK in one batch; unreachable ones are dropped as noise."""
    pair_finger, pair_origin, pair_dir = [], [], []
    for b in bundles:
        j, f = np.nonzero(b.probs >= min_prob)  # features x fingers that may explain them
        pair_finger.append(f)
        pair_origin.append(np.repeat(b.origin_root_m[None], len(j), axis=0))  # not broadcast_to: 5 us a call
        pair_dir.append(b.dirs_root[j])
    fingers, targets, sources = [np.zeros(0, np.int64)], [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    if bundles:
        pf = np.concatenate(pair_finger)
        ray, _, pts = ray_samples_batch(ik, pf, np.concatenate(pair_origin), np.concatenate(pair_dir), step_m)
        fingers.append(pf[ray])
        targets.append(pts)
        sources.append(np.full(len(ray), SOURCE_RAY))
    for f, pts in (extra_targets or {}).items():
        pts = np.asarray(pts, float).reshape(-1, 3)
        fingers.append(np.full(len(pts), f))
        targets.append(pts)
        sources.append(np.full(len(pts), SOURCE_TRIANGULATED))
    fingers, source = np.concatenate(fingers), np.concatenate(sources)
    if len(fingers) == 0:
        return FingerHypotheses.concat([])
    res = ik.solve_rows(fingers, np.concatenate(targets))
    keep = res.feasible
    return FingerHypotheses(fingers[keep], res.angles_rad[keep], source[keep])


def triangulate_midpoint(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares closest point to several rays (n, 3); returns the point and its RMS distance."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(0)
    b = np.einsum("nij,nj->i", P, origins)
    x = np.linalg.solve(A, b)
    dist = np.linalg.norm(np.einsum("nij,nj->ni", P, x - origins), axis=1)
    return x, float(np.sqrt(np.mean(dist**2)))


_FINGER_IDS = np.arange(5)
_EYE3 = np.eye(3)


def triangulated_targets(bundles: list[RayBundle], max_ray_gap_m: float = 0.008,
                         min_prob: float = 0.5, kernel: str = "auto") -> dict[int, np.ndarray]:
    """Type 2: the most probable feature of each finger in each camera (bundles in one shared
    root frame), triangulated when the rays pass within `max_ray_gap_m`: finger -> (1, 3).
    `kernel`: "auto" the compiled loop (common/triangulation_kernel.py) when numba is there,
    "numpy" this function's arrays (the reference)."""
    bundles = [b for b in bundles if len(b.probs)]
    if len(bundles) < 2:
        return {}
    compiled = compiled_loops(kernel, "triangulation_kernel")
    if compiled is not None:
        from common import triangulation_kernel

        return triangulation_kernel.triangulate(compiled, bundles, max_ray_gap_m, min_prob)
    best = [np.argmax(b.probs, axis=0) for b in bundles]  # per camera, the best feature of each finger
    use = np.array([b.probs[j, _FINGER_IDS] for b, j in zip(bundles, best, strict=True)]) >= min_prob
    fingers = np.flatnonzero(use.sum(axis=0) >= 2)
    if len(fingers) == 0:
        return {}
    origins = np.array([b.origin_root_m for b in bundles])  # (B, 3)
    dirs = np.array([b.dirs_root[j[fingers]] for b, j in zip(bundles, best, strict=True)])  # (B, F, 3)
    dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    w = use[:, fingers]  # (B, F)
    # Midpoint of each finger's rays: sum_b P_b (x - o_b) = 0 with P_b = I - d d^T over its cameras
    # (matmuls, not einsum: the same sums to rounding, about 65 us less per call on 2 cameras).
    P = (_EYE3 - dirs[..., :, None] * dirs[..., None, :]) * w[..., None, None]  # (B, F, 3, 3)
    x = np.linalg.solve(P.sum(axis=0), (P @ origins[:, None, :, None]).sum(axis=0))  # (F, 3, 1)
    off_ray = P @ (x[None] - origins[:, None, :, None])  # (B, F, 3, 1), 0 for unused cameras
    gap = np.sqrt(np.sum(off_ray**2, axis=(0, 2, 3)) / w.sum(axis=0))
    x = x[..., 0]
    return {int(f): x[i][None] for i, f in enumerate(fingers) if gap[i] <= max_ray_gap_m}
