"""Posture hypothesis generation (paper III-A-3): root pose from the palm markers, finger
hypotheses along the rays through the fingertip features, multi-camera root refinement and
fingertip triangulation. Pure math on arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.camera import CameraModel
from common.geometry import (
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    rotation_angle_rad,
    rotvec_to_matrix,
    transform_points,
)
from common.hand_model import HandModel
from common.ik import HandIK, ray_samples_batch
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
    out: list[RootCandidate] = []
    for marker_id, corners_px in obs.markers.items():
        marker = hand.palm_markers.get(marker_id)
        if marker is None:
            continue
        corners_norm = cam.undistort_pixels(np.asarray(corners_px, dtype=float))
        T, valid, err = marker_poses(corners_norm, marker.side_m)
        root2marker = invert_transform(marker.marker2root)
        for rank in range(2):
            if valid[rank]:
                out.append(RootCandidate(obs.cam_id, marker_id, rank, T[rank] @ root2marker,
                                         float(err[rank] * cam.fx)))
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


def marker_observations(observations: dict[str, CameraObservation], cameras: dict[str, CameraModel],
                         hand: HandModel):
    """Stacked (object points in root frame, camera, observed px) for every seen corner."""
    rows = []
    for cam_id, obs in observations.items():
        cam = cameras[cam_id]
        for marker_id, corners_px in obs.markers.items():
            marker = hand.palm_markers.get(marker_id)
            if marker is None:
                continue
            obj_root = transform_points(marker.marker2root, marker_corners_marker_frame(marker.side_m))
            rows.append((cam, obj_root, np.asarray(corners_px, dtype=float)))
    return rows


def multi_camera_rms_px(root2world: np.ndarray, rows) -> np.ndarray:
    """RMS reprojection error (px) of all cameras' palm-marker corners for root poses
    (..., 4, 4) -> (...); inf where a corner does not project."""
    errs = []
    for cam, obj_root, px in rows:
        proj = cam.project(transform_points(cam.world2cam @ root2world, obj_root))  # (..., 4, 2)
        errs.append(np.sum((proj - px) ** 2, axis=-1))
    e = np.concatenate(errs, axis=-1)
    rms = np.sqrt(np.mean(e, axis=-1))
    return np.where(np.isfinite(rms), rms, np.inf)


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


def refine_root_world(root2world: np.ndarray, observations: dict[str, CameraObservation],
                      cameras: dict[str, CameraModel], hand: HandModel, iterations: int = 2,
                      damping: float = 1e-3, prior: RootPrior | None = None,
                      corner_sigma_px: float = 0.3) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the 6-DOF root pose over all cameras' marker corners (px), with
    an optional prior on the pose. The Jacobian is by forward differences, all 7 pose variants
    projected in one batch. Returns the pose and the corners' RMS reprojection error (px)."""
    rows = marker_observations(observations, cameras, hand)
    if not rows:
        return root2world, float("inf")
    n_px = sum(len(px) for _, _, px in rows)
    eps = 1e-6

    def residuals(T_batch: np.ndarray) -> np.ndarray:  # (B, 4, 4) -> (B, 2M [+ 6])
        res = []
        for cam, obj_root, px in rows:
            pts = transform_points(cam.world2cam @ T_batch, obj_root)  # (B, 4, 3)
            res.append((cam.project(pts) - px).reshape(len(T_batch), -1) / corner_sigma_px)
        if prior is not None:
            P = prior.root2world
            dR = np.swapaxes(T_batch[:, :3, :3], -1, -2) @ P[:3, :3]
            res.append(matrix_to_rotvec(dR) / prior.sigma_rad)
            res.append((T_batch[:, :3, 3] - P[:3, 3]) / prior.sigma_m)
        return np.concatenate(res, axis=1)

    def perturb(T: np.ndarray, delta: np.ndarray) -> np.ndarray:  # delta (B, 6): rotvec, trans
        R = rotvec_to_matrix(delta[:, :3]) @ T[:3, :3]
        return make_transform(R, T[:3, 3] + delta[:, 3:])

    T = np.asarray(root2world, dtype=float)
    lam = damping
    r_best = residuals(T[None])[0]
    cost = float(r_best @ r_best)
    for _ in range(iterations):
        deltas = np.vstack([np.zeros(6), eps * np.eye(6)])
        r = residuals(perturb(T, deltas))
        if not np.all(np.isfinite(r)):
            break
        J = (r[1:] - r[0]).T / eps  # (2M, 6)
        JtJ = J.T @ J
        step = -np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), J.T @ r[0])
        T_new = perturb(T, step[None])[0]
        r_new = residuals(T_new[None])[0]
        cost_new = float(r_new @ r_new)
        if np.isfinite(cost_new) and cost_new < cost:
            converged = cost - cost_new < 1e-6 * cost
            T, cost, lam, r_best = T_new, cost_new, max(lam / 3, 1e-9), r_new
            if converged:
                break
        else:
            lam *= 10
    corner_res = r_best[: 2 * n_px] * corner_sigma_px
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
        pair_origin.append(np.broadcast_to(b.origin_root_m, (len(j), 3)))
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


def triangulated_targets(bundles: list[RayBundle], max_ray_gap_m: float = 0.008,
                         min_prob: float = 0.5) -> dict[int, np.ndarray]:
    """Type 2: the most probable feature of each finger in each camera (bundles in one shared
    root frame), triangulated when the rays pass within `max_ray_gap_m`: finger -> (1, 3)."""
    out: dict[int, np.ndarray] = {}
    for f in range(5):
        origins, dirs = [], []
        for b in bundles:
            if len(b.probs) == 0:
                continue
            j = int(np.argmax(b.probs[:, f]))
            if b.probs[j, f] >= min_prob:
                origins.append(b.origin_root_m)
                dirs.append(b.dirs_root[j])
        if len(origins) < 2:
            continue
        x, gap = triangulate_midpoint(np.array(origins), np.array(dirs))
        if gap <= max_ray_gap_m:
            out[f] = x[None]
    return out
