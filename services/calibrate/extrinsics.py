"""Extrinsic calibration of a multi-camera rig from synchronized ChArUco views.

1. Per view and camera: board2cam by solvePnP (IPPE for the planar board, then LM).
2. View graph: cameras are connected when they see the board in the same view. Relative
   poses cam_j -> cam_i from every shared view are averaged (rotation mean, median-weighted
   translation) and chained along a breadth-first spanning tree from the reference camera.
3. Bundle adjustment (scipy least_squares, TRF, sparse Jacobian pattern, soft-L1 loss) over
   all camera poses but the reference one and all board poses per view, on reprojection
   residuals through each camera's lens model.

World frame: the reference camera's frame, or, if the reference camera already has a
cam2world in the input rig, that world (the reference camera's pose is kept as given).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from common.camera import CameraModel
from common.geometry import invert_transform, make_transform
from common.rig import Rig
from services.calibrate.board import BoardSpec, CalibrationError, Detection


@dataclass
class ExtrinsicsResult:
    rig: Rig
    reference_id: str
    camera_rms_px: dict[str, float]
    camera_n_obs: dict[str, int]  # views used per camera
    initial_rms_px: float
    final_rms_px: float
    edges: dict[tuple[str, str], int] = field(default_factory=dict)  # shared views per pair
    board2world: dict[int, np.ndarray] = field(default_factory=dict)

    def report(self) -> str:
        lines = [f"extrinsics: reference camera {self.reference_id}; RMS reprojection error "
                 f"{self.initial_rms_px:.3f} px (chained) -> {self.final_rms_px:.3f} px (bundle adjusted)",
                 "  view graph (shared views):"]
        for (a, b), n in sorted(self.edges.items()):
            lines.append(f"    {a} -- {b}: {n}")
        lines.append("  per camera:")
        ref_T = self.rig.cameras[self.reference_id].cam2world
        for cid, cam in self.rig.cameras.items():
            rel = invert_transform(ref_T) @ cam.cam2world
            ang = np.degrees(np.linalg.norm(Rotation.from_matrix(rel[:3, :3]).as_rotvec()))
            lines.append(f"    {cid:<8} views {self.camera_n_obs.get(cid, 0):3d}  RMS "
                         f"{self.camera_rms_px.get(cid, float('nan')):.3f} px  from {self.reference_id}: "
                         f"{np.linalg.norm(rel[:3, 3]) * 1000:.1f} mm, {ang:.2f} deg")
        return "\n".join(lines)


def board_pose(det: Detection, cam: CameraModel, spec: BoardSpec, min_corners: int = 6
               ) -> tuple[np.ndarray, float] | None:
    """board2cam (4, 4) and its RMS reprojection error (px) from one detection, or None."""
    if len(det) < min_corners:
        return None
    obj = spec.corners_board[det.ids].astype(np.float64)
    img = det.corners_px.astype(np.float64)
    best = None
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_ITERATIVE):
        try:
            ok, rv, tv = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=flag)
        except cv2.error:
            continue
        if not ok:
            continue
        rv, tv = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rv, tv)
        proj, _ = cv2.projectPoints(obj, rv, tv, cam.K, cam.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
        if tv.ravel()[2] > 0 and (best is None or err < best[1]):
            best = (make_transform(cv2.Rodrigues(rv)[0], tv.ravel()), err)
    return best


def _components(ids: list[str], edges: dict[tuple[str, str], int]) -> list[list[str]]:
    adj = {c: set() for c in ids}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    seen: set[str] = set()
    comps = []
    for c in ids:
        if c in seen:
            continue
        comp, q = [], deque([c])
        seen.add(c)
        while q:
            u = q.popleft()
            comp.append(u)
            for v in sorted(adj[u]):
                if v not in seen:
                    seen.add(v)
                    q.append(v)
        comps.append(comp)
    return comps


def _average_transforms(Ts: list[np.ndarray]) -> np.ndarray:
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    t = np.median(np.stack([T[:3, 3] for T in Ts]), axis=0)
    return make_transform(R, t)


def project_batch(p: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Camera-frame points (n, 3) -> pixels (n, 2), per-point K (n, 3, 3) and dist (n, 8)
    (the CameraModel.project model)."""
    x = p[:, 0] / p[:, 2]
    y = p[:, 1] / p[:, 2]
    k1, k2, p1, p2, k3, k4, k5, k6 = dist.T
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([K[:, 0, 0] * xd + K[:, 0, 2], K[:, 1, 1] * yd + K[:, 1, 2]], axis=-1)


def calibrate_extrinsics(
    rig: Rig,
    detections: dict[str, list[Detection | None]],
    spec: BoardSpec,
    reference_id: str | None = None,
    min_corners: int = 6,
    max_pnp_rms_px: float = 2.0,
    loss: str = "soft_l1",
    f_scale_px: float = 1.0,
    progress: bool = True,
) -> ExtrinsicsResult:
    """`detections[cam_id][view]`: the board seen by each camera in each synchronized view
    (None or empty if not seen). Cameras need intrinsics; cam2world is (re)computed."""
    cam_ids = [c for c in rig.camera_ids if c in detections]
    missing = [c for c in rig.camera_ids if c not in detections]
    if missing:
        raise CalibrationError(f"no views given for camera(s) {', '.join(missing)}")
    ref = reference_id or rig.reference_camera_id
    if ref not in cam_ids:
        raise CalibrationError(f"reference camera {ref!r} not in the rig ({', '.join(cam_ids)})")
    n_views = {len(v) for v in detections.values()}
    if len(n_views) != 1:
        raise CalibrationError(f"cameras have different numbers of views: "
                               f"{ {c: len(v) for c, v in detections.items()} }")
    n_view = n_views.pop()

    # 1. board poses per (view, camera)
    poses: dict[tuple[int, str], np.ndarray] = {}
    for cid in tqdm(cam_ids, desc="board poses", unit="cam", disable=not progress):
        cam = rig.cameras[cid]
        for v, det in enumerate(detections[cid]):
            if det is None:
                continue
            bp = board_pose(det, cam, spec, min_corners)
            if bp is not None and bp[1] <= max_pnp_rms_px:
                poses[(v, cid)] = bp[0]
    n_obs = {c: sum(1 for (_, cc) in poses if cc == c) for c in cam_ids}
    unseen = [c for c in cam_ids if n_obs[c] == 0]
    if unseen:
        raise CalibrationError(f"camera(s) {', '.join(unseen)} never saw the board "
                               f"(>= {min_corners} corners)")

    # 2. view graph + spanning tree
    rel: dict[tuple[str, str], list[np.ndarray]] = {}
    for v in range(n_view):
        seen = [c for c in cam_ids if (v, c) in poses]
        for i, a in enumerate(seen):
            for b in seen[i + 1:]:
                # b2a = board2cam_a * inv(board2cam_b): cam_b frame -> cam_a frame
                rel.setdefault((a, b), []).append(poses[(v, a)] @ invert_transform(poses[(v, b)]))
    edges = {k: len(v) for k, v in rel.items()}
    comps = _components(cam_ids, edges)
    if len(comps) > 1:
        groups = "; ".join("{" + ", ".join(c) + "}" for c in comps)
        raise CalibrationError(f"view graph is disconnected: camera groups {groups} never see the board "
                               f"in the same view; add views the groups share")
    cam2ref: dict[str, np.ndarray] = {ref: np.eye(4)}
    q = deque([ref])
    while q:
        u = q.popleft()
        # Strongest edges first, so the tree uses the best-supported pairs.
        nbrs = sorted(((n, k) for k, n in edges.items() if u in k), reverse=True)
        for _, (a, b) in nbrs:
            w = b if a == u else a
            if w in cam2ref:
                continue
            b2a = _average_transforms(rel[(a, b)])
            w2u = b2a if a == u else invert_transform(b2a)
            cam2ref[w] = cam2ref[u] @ w2u
            q.append(w)

    # board2ref per view: average over the cameras that see it
    views = sorted({v for (v, _) in poses})
    board2ref = {v: _average_transforms([cam2ref[c] @ poses[(v, c)] for c in cam_ids if (v, c) in poses])
                 for v in views}

    # 3. bundle adjustment
    free = [c for c in cam_ids if c != ref]
    obs = []  # (view index in `views`, camera index in cam_ids, corner ids, pixels)
    for vi, v in enumerate(views):
        for ci, c in enumerate(cam_ids):
            det = detections[c][v]
            if (v, c) in poses:
                obs.append((vi, ci, det.ids, det.corners_px))
    n_res = sum(2 * len(o[2]) for o in obs)
    n_cam_par = 6 * len(free)
    n_par = n_cam_par + 6 * len(views)
    free_index = {c: i for i, c in enumerate(free)}

    def pack(c2r: dict[str, np.ndarray], b2r: dict[int, np.ndarray]) -> np.ndarray:
        x = np.zeros(n_par)
        for c, i in free_index.items():
            T = invert_transform(c2r[c])  # ref2cam
            x[6 * i:6 * i + 3] = Rotation.from_matrix(T[:3, :3]).as_rotvec()
            x[6 * i + 3:6 * i + 6] = T[:3, 3]
        for vi, v in enumerate(views):
            T = b2r[v]
            k = n_cam_par + 6 * vi
            x[k:k + 3] = Rotation.from_matrix(T[:3, :3]).as_rotvec()
            x[k + 3:k + 6] = T[:3, 3]
        return x

    def unpack(x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        ref2cam = []
        for c in cam_ids:
            if c == ref:
                ref2cam.append(np.eye(4))
            else:
                i = free_index[c]
                ref2cam.append(make_transform(Rotation.from_rotvec(x[6 * i:6 * i + 3]).as_matrix(),
                                              x[6 * i + 3:6 * i + 6]))
        b2r = []
        for vi in range(len(views)):
            k = n_cam_par + 6 * vi
            b2r.append(make_transform(Rotation.from_rotvec(x[k:k + 3]).as_matrix(), x[k + 3:k + 6]))
        return ref2cam, b2r

    cams = [rig.cameras[c] for c in cam_ids]
    # Flattened observations: one row per corner.
    p_view = np.concatenate([np.full(len(o[2]), o[0]) for o in obs])
    p_cam = np.concatenate([np.full(len(o[2]), o[1]) for o in obs])
    p_board = np.concatenate([spec.corners_board[o[2]] for o in obs])
    p_px = np.concatenate([o[3] for o in obs])
    Ks = np.stack([c.K for c in cams])[p_cam]
    dists = np.stack([c.dist for c in cams])[p_cam]
    ref_ci = cam_ids.index(ref)
    free_ci = np.array([cam_ids.index(c) for c in free], dtype=int)

    def residuals(x: np.ndarray) -> np.ndarray:
        Rc = np.tile(np.eye(3), (len(cam_ids), 1, 1))
        tc = np.zeros((len(cam_ids), 3))
        if len(free):
            cp = x[:n_cam_par].reshape(-1, 6)
            Rc[free_ci] = Rotation.from_rotvec(cp[:, :3]).as_matrix()
            tc[free_ci] = cp[:, 3:]
        Rc[ref_ci] = np.eye(3)
        bp = x[n_cam_par:].reshape(-1, 6)
        Rb = Rotation.from_rotvec(bp[:, :3]).as_matrix()
        tb = bp[:, 3:]
        p_ref = np.einsum("nij,nj->ni", Rb[p_view], p_board) + tb[p_view]
        pc = np.einsum("nij,nj->ni", Rc[p_cam], p_ref) + tc[p_cam]
        return (project_batch(pc, Ks, dists) - p_px).ravel()

    sparsity = lil_matrix((n_res, n_par), dtype=np.int8)
    row = 0
    for vi, ci, ids, _ in obs:
        m = 2 * len(ids)
        c = cam_ids[ci]
        if c != ref:
            i = free_index[c]
            sparsity[row:row + m, 6 * i:6 * i + 6] = 1
        k = n_cam_par + 6 * vi
        sparsity[row:row + m, k:k + 6] = 1
        row += m

    x0 = pack(cam2ref, board2ref)
    r0 = residuals(x0)
    rms0 = float(np.sqrt(np.mean(r0.reshape(-1, 2) ** 2) * 2))
    with tqdm(total=1, desc="bundle adjustment", disable=not progress) as bar:
        sol = least_squares(residuals, x0, jac_sparsity=sparsity, method="trf", loss=loss,
                            f_scale=f_scale_px, x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10,
                            max_nfev=100)
        bar.set_postfix(nfev=sol.nfev, cost=f"{sol.cost:.4g}")
        bar.update(1)
    r = sol.fun.reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    per_cam_sq: dict[str, list[np.ndarray]] = {c: [] for c in cam_ids}
    row = 0
    for _, ci, ids, _ in obs:
        per_cam_sq[cam_ids[ci]].append(np.sum(r[row:row + len(ids)] ** 2, axis=1))
        row += len(ids)
    cam_rms = {c: float(np.sqrt(np.mean(np.concatenate(v)))) for c, v in per_cam_sq.items() if v}

    ref2cam, b2r = unpack(sol.x)
    ref_cam = rig.cameras[ref]
    ref2world = ref_cam.cam2world if ref_cam.cam2world is not None else np.eye(4)
    new_cams = {}
    for cid, cam in rig.cameras.items():
        if cid in cam_ids:
            c2w = ref2world @ invert_transform(ref2cam[cam_ids.index(cid)])
            # re-orthonormalise against float drift
            c2w[:3, :3] = Rotation.from_matrix(c2w[:3, :3]).as_matrix()
            cam = CameraModel(cid, cam.width_px, cam.height_px, cam.K, cam.dist, c2w)
        new_cams[cid] = cam
    out_rig = Rig(name=rig.name, cameras=new_cams)
    return ExtrinsicsResult(
        rig=out_rig, reference_id=ref, camera_rms_px=cam_rms, camera_n_obs=n_obs,
        initial_rms_px=rms0, final_rms_px=rms, edges=edges,
        board2world={v: ref2world @ b2r[vi] for vi, v in enumerate(views)},
    )
