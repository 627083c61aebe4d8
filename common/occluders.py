"""Other hands as occluders (issue 19): one hand's projected model hides the rings of another.

When fusion scores hand A on a camera, every other hand B of the rig (its estimate of this
frame, or its last one) is drawn into a coarse depth raster of that camera: B's palm box and
its fingers as thick polylines, painted far to near so each raster pixel keeps the depth of
the nearest part of B. A ring of A that projects onto B and lies behind it is hidden: the
observation model's occlusion-aware tip term then does not charge it as a missed feature
(ObservationModel.score, `CameraObservation.occluder`). Pure math and OpenCV drawing, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from common.camera import CameraModel
from common.hand_model import HandModel
from common.kinematics import POINT_RING, finger_points_root

# Raster at 1/4 of the image (160 x 120 for VGA): a finger link (8-10 mm wide) at the sim
# rig's 0.6 m is about 13 px wide, 3 raster pixels, so no link falls between raster pixels.
OCCLUDER_SCALE = 4
# A ring this far behind the nearest surface of the other hand at its pixel is hidden: the
# primitives are painted at their mean depth, and a link's radius is 7-10 mm.
DEPTH_MARGIN_M = 0.01


@dataclass(frozen=True)
class OccluderRaster:
    """Nearest depth (m, camera frame) of the occluding hands per raster pixel, inf where none."""

    depth_m: np.ndarray  # (h, w) float32
    scale: int = OCCLUDER_SCALE
    min_depth_m: float = 0.0  # the nearest depth drawn: a point nearer than this is never hidden
    box_px: tuple[float, float, float, float] = (-np.inf, -np.inf, np.inf, np.inf)  # x0, y0, x1, y1 drawn

    def hides(self, px: np.ndarray, z_m: np.ndarray, margin_m: float = DEPTH_MARGIN_M) -> np.ndarray:
        """(..., 2) pixels and (...) depths -> (...) bool: behind an occluder at that pixel.
        NaN or out-of-raster pixels are never hidden."""
        h, w = self.depth_m.shape
        with np.errstate(invalid="ignore"):
            ix = np.floor((px[..., 0] + 0.5) / self.scale)
            iy = np.floor((px[..., 1] + 0.5) / self.scale)
            ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        d = self.depth_m[np.where(ok, iy, 0).astype(np.intp), np.where(ok, ix, 0).astype(np.intp)]
        with np.errstate(invalid="ignore"):
            return ok & (z_m > d + margin_m)

    def merged(self, other: OccluderRaster) -> OccluderRaster:
        """The nearer of two rasters of the same camera (several other hands)."""
        a, b = self.box_px, other.box_px
        return OccluderRaster(np.minimum(self.depth_m, other.depth_m), self.scale,
                              min(self.min_depth_m, other.min_depth_m),
                              (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])))


@dataclass(frozen=True)
class HandProjection:
    """One hand's primitives projected into one camera: its image box, and its raster once
    drawn (`raster()`, drawn on the first call: a hand far from the others is never drawn).
    Primitives: the palm box (its convex hull), and each finger as a 3-link polyline at the
    finger's mean depth and mean link width (one draw call per finger)."""

    box_px: tuple[float, float, float, float]  # x0, y0, x1, y1 of everything drawn (inf if nothing)
    q: np.ndarray  # (28, 2) int32 raster coordinates: palm box corners, then 4 chain points per finger
    z_m: np.ndarray  # (6,) painted depth: palm, then the 5 fingers
    ok: np.ndarray  # (6,) bool: in front of the camera and projectable
    width: np.ndarray  # (5,) finger widths in raster pixels
    shape: tuple[int, int]
    scale: int
    _raster: list = field(default_factory=list)

    @property
    def min_depth_m(self) -> float:
        """The nearest painted depth (inf if nothing is drawn)."""
        near = self.z_m[self.ok]
        return float(near.min()) if len(near) else float("inf")

    def overlaps(self, box_px: tuple[float, float, float, float], margin_px: float = 0.0) -> bool:
        a, b = self.box_px, box_px
        return (a[0] <= b[2] + margin_px and b[0] <= a[2] + margin_px and a[1] <= b[3] + margin_px
                and b[1] <= a[3] + margin_px)

    def raster(self) -> OccluderRaster:
        if not self._raster:
            depth = np.full(self.shape, np.inf, np.float32)
            q, z = self.q, self.z_m
            for k in np.argsort(-z):  # far first: near ones win
                if not self.ok[k]:
                    continue
                if k == 0:
                    cv2.fillConvexPoly(depth, cv2.convexHull(q[:8]), float(z[0]))
                else:
                    cv2.polylines(depth, [q[4 + 4 * k:8 + 4 * k]], False, float(z[k]), int(self.width[k - 1]))
            self._raster.append(OccluderRaster(depth, self.scale, self.min_depth_m, self.box_px))
        return self._raster[0]


_CORNERS: dict[int, tuple[HandModel, np.ndarray]] = {}


def _palm_corners(hand: HandModel) -> np.ndarray:
    """(8, 3) corners of the hand's palm box in its root frame (cached per hand model)."""
    hit = _CORNERS.get(id(hand))
    if hit is None or hit[0] is not hand:
        lo, hi = hand.palm_box_root
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        if len(_CORNERS) > 64:
            _CORNERS.clear()
        hit = _CORNERS[id(hand)] = (hand, corners)
    return hit[1]


def hand_points_root(hand: HandModel, finger_angles_rad: np.ndarray) -> np.ndarray:
    """(28, 3) points of a hand's occluder model in its root frame: the 8 palm-box corners,
    then per finger its base, joint 2, joint 3 and tip."""
    chain = finger_points_root(np.asarray(finger_angles_rad, float), hand)[:, :POINT_RING]  # (5, 4, 3)
    return np.concatenate([_palm_corners(hand), chain.reshape(20, 3)])


def project_hand(hand: HandModel, root2cam: np.ndarray, finger_angles_rad: np.ndarray | None,
                 cam: CameraModel, scale: int = OCCLUDER_SCALE, points_root: np.ndarray | None = None
                 ) -> HandProjection:
    """One hand (root2cam (4, 4), fingers (5, 4), or its `hand_points_root`) projected into `cam`."""
    if points_root is None:
        points_root = hand_points_root(hand, finger_angles_rad)
    pts = points_root @ root2cam[:3, :3].T + root2cam[:3, 3]  # (28, 3) camera frame
    px = cam.project(pts)  # NaN behind the camera
    z_pt = pts[:, 2]
    fine = (z_pt > 0) & (np.abs(px) < 1e5 * scale).all(axis=1)  # NaN compares False: not drawn
    z = np.empty(6)
    z[0] = z_pt[:8].mean()
    z[1:] = z_pt[8:].reshape(5, 4).mean(axis=1)
    ok = np.empty(6, bool)
    ok[0] = fine[:8].all()
    ok[1:] = fine[8:].reshape(5, 4).all(axis=1)
    width_px = hand.link_radii_m.mean(axis=1) * (2 * cam.fx) / np.maximum(z[1:], 1e-6)
    used = fine & np.r_[np.repeat(ok[0], 8), np.repeat(ok[1:], 4)]
    if used.any():
        pad = float(width_px.max())
        lo, hi = px[used].min(axis=0) - pad, px[used].max(axis=0) + pad
        box_px = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    else:
        box_px = (np.inf, np.inf, -np.inf, -np.inf)
    q = np.round(np.where(fine[:, None], px, 0.0) / scale).astype(np.int32)
    width = np.maximum(1, np.round(width_px / scale)).astype(int)
    shape = (-(-cam.height_px // scale), -(-cam.width_px // scale))
    return HandProjection(box_px, q, z, ok, width, shape, scale)


def hand_occluder(hand: HandModel, root2cam: np.ndarray, finger_angles_rad: np.ndarray,
                  cam: CameraModel, scale: int = OCCLUDER_SCALE) -> OccluderRaster:
    """The depth raster of one hand (root2cam (4, 4), fingers (5, 4)) seen by `cam`."""
    return project_hand(hand, root2cam, finger_angles_rad, cam, scale).raster()




__all__ = ["DEPTH_MARGIN_M", "OCCLUDER_SCALE", "HandProjection", "OccluderRaster", "hand_occluder",
           "hand_points_root", "project_hand"]
