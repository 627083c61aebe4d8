"""Simulated calibration data: rigs and rendered board views (for demos and tests)."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from common.camera import CameraModel
from common.geometry import make_transform, rot_x, rot_y, rot_z
from common.rig import Rig
from services.calibrate.board import BoardSpec, board_centre_transform, look_at, render_board
from sim.render import make_background


def ring_rig(n: int = 4, radius_m: float = 0.7, height_m: float = 0.35, name: str = "sim-ring") -> Rig:
    """`n` VGA cameras evenly around the world z axis (z up), looking at the origin."""
    cams = {}
    for i in range(n):
        az = 2 * np.pi * i / n - np.pi / 2  # cam0 on the -y side
        eye = np.array([radius_m * np.cos(az), radius_m * np.sin(az), height_m])
        cid = f"cam{i}"
        cams[cid] = CameraModel.from_intrinsics(
            cid, 640, 480, 600.0 + 3 * i, 600.0 - 2 * i, 320.0 - i, 240.0 + i,
            dist=(-0.05, 0.01, 0.0, 0.0, 0.0), cam2world=look_at(eye, np.zeros(3)))
    return Rig(name=name, cameras=cams)


def _board_facing(direction: np.ndarray, centre: np.ndarray, spec: BoardSpec, roll: float) -> np.ndarray:
    """board2world with the printed side facing `direction` (world), chessboard centre at `centre`."""
    d = direction / np.linalg.norm(direction)
    z = -d  # board +z points into the board, away from the viewers
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ rot_z(roll)
    return make_transform(R, centre) @ board_centre_transform(spec)


def extrinsic_board_poses(rig: Rig, spec: BoardSpec, n_views: int, seed: int = 0,
                          spread_m: float = 0.08) -> list[np.ndarray]:
    """board2world per view: each faces between two neighbouring cameras (ring order) with
    jitter, so in a ring opposite cameras never see the same view."""
    rng = np.random.default_rng(seed)
    cams = list(rig.cameras.values())
    pos = [c.cam2world[:3, 3] for c in cams]
    n = len(cams)
    out = []
    for k in range(n_views):
        i = k % n if n > 2 else 0
        j = (i + 1) % n
        dirs = [p / np.linalg.norm(p) for p in (pos[i], pos[j])]
        w = rng.uniform(0.3, 0.7)
        d = w * dirs[0] + (1 - w) * dirs[1]
        jitter = rng.uniform(-0.15, 0.15, 3)
        d = rot_z(jitter[0]) @ rot_x(jitter[1]) @ rot_y(jitter[2]) @ d
        centre = rng.uniform(-spread_m, spread_m, 3) * (1.0, 1.0, 0.5)
        out.append(_board_facing(d, centre, spec, rng.uniform(-0.4, 0.4)))
    return out


def render_extrinsic_views(rig: Rig, spec: BoardSpec, board2world: list[np.ndarray], seed: int = 0,
                           noise_grey: float = 2.0, cluttered: bool = True, progress: bool = True
                           ) -> dict[str, list[np.ndarray]]:
    """Images per camera per view (BGR uint8)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[np.ndarray]] = {c: [] for c in rig.camera_ids}
    bgs = {c: make_background(cam.width_px, cam.height_px, [seed, i]) if cluttered else None
           for i, (c, cam) in enumerate(rig.cameras.items())}
    for T in tqdm(board2world, desc="render views", unit="view", disable=not progress):
        for c, cam in rig.cameras.items():
            out[c].append(render_board(spec, cam, board2world=T, background=bgs[c], noise_grey=noise_grey,
                                       rng=rng).image_bgr)
    return out


def strip_extrinsics(rig: Rig) -> Rig:
    return Rig(name=rig.name, cameras={c: CameraModel(c, m.width_px, m.height_px, m.K, m.dist, None)
                                       for c, m in rig.cameras.items()})
