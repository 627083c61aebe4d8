"""What one camera saw in one frame, as arrays: the input of hypothesis generation and of the
observation model. Produced by the feature extractor (camera agent), by the Phase-1 ideal
feature generator below, or decoded from a features message by the fusion service's adapter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.camera import CameraModel
from common.geometry import pose_to_transform, transform_points
from common.hand_model import FINGERS, HandModel
from common.kinematics import forward_kinematics


@dataclass(frozen=True)
class CameraObservation:
    cam_id: str
    t_capture_ns: int
    markers: dict[int, np.ndarray] = field(default_factory=dict)  # marker id -> (4, 2) corners px
    tip_centers_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (n, 2)
    tip_probs: np.ndarray = field(default_factory=lambda: np.zeros((0, len(FINGERS))))  # (n, 5)
    tip_areas_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,)
    roi_xywh_px: tuple[int, int, int, int] | None = None
    hand_mask: np.ndarray | None = None  # (h, w) uint8 0/1 inside the ROI
    edges: np.ndarray | None = None  # (h, w) uint8 0/1 inside the ROI
    ideal: bool = False
    # Other hands of the rig seen by this camera (common.occluders.OccluderRaster), set by a
    # multi-hand fusion for the hand it scores; None: no other hand.
    occluder: object | None = None

    @property
    def n_tips(self) -> int:
        return len(self.tip_centers_px)


def marker_corners_marker_frame(side_m: float) -> np.ndarray:
    """(4, 3) black-border corners in the marker frame, OpenCV ArUco order (TL, TR, BR, BL)."""
    h = side_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def ideal_observation(pose_world: np.ndarray, cam: CameraModel, hand: HandModel, t_capture_ns: int,
                      noise_px: float = 0.0, rng: np.random.Generator | None = None,
                      min_facing_cos: float = 0.2) -> CameraObservation:
    """Phase 1 (paper III-A-5): exact projections of the palm-marker corners and ring markers,
    plus Gaussian pixel noise. A marker counts as seen when its face turns towards the camera
    (cos of the angle > `min_facing_cos`); rings when they project inside the image. No
    occlusion, no images."""
    rng = rng or np.random.default_rng(0)
    root2world = pose_to_transform(pose_world[3:6], pose_world[0:3])
    world2cam = cam.world2cam
    root2cam = world2cam @ root2world
    markers: dict[int, np.ndarray] = {}
    for mid, m in hand.palm_markers.items():
        marker2cam = root2cam @ m.marker2root
        corners_cam = transform_points(marker2cam, marker_corners_marker_frame(m.side_m))
        to_cam = -marker2cam[:3, 3] / np.linalg.norm(marker2cam[:3, 3])
        if marker2cam[:3, 2] @ to_cam < min_facing_cos:
            continue
        px = cam.project(corners_cam)
        if np.all(np.isfinite(px)) and np.all(cam.in_image(px)):
            markers[mid] = px + noise_px * rng.standard_normal(px.shape)
    rings_world = forward_kinematics(pose_world, hand).ring_m
    rings_px = cam.project_world(rings_world)
    seen = np.isfinite(rings_px).all(axis=1) & cam.in_image(rings_px)
    centers = rings_px[seen] + noise_px * rng.standard_normal((int(seen.sum()), 2))
    probs = np.eye(len(FINGERS))[seen]
    return CameraObservation(cam.cam_id, int(t_capture_ns), markers, centers, probs,
                             np.full(len(centers), np.nan), ideal=True)
