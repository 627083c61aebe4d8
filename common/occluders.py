"""Other hands as occluders (issue 19): one hand's projected model hides the rings of another.

When fusion scores hand A on a camera, every other hand B of the rig (its estimate of this
frame, or its last one) is drawn into a coarse depth raster of that camera: B's palm box and
its fingers as thick polylines, painted far to near so each raster pixel keeps the depth of
the nearest part of B. A ring of A that projects onto B and lies behind it is hidden: the
observation model's occlusion-aware tip term then does not charge it as a missed feature
(ObservationModel.score, `CameraObservation.occluder`). The raster is drawn only when a ring
falls on a cell one of B's primitives can paint (`drawn_cells`); `hidden_rings_compiled` finds
that out before drawing. Pure math and OpenCV drawing, no I/O.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.camera import CameraModel
from common.hand_model import HandModel
from common.kernel_loader import KernelLoader
from common.kinematics import POINT_RING, finger_points_root

# Raster at 1/4 of the image (160 x 120 for VGA): a finger link (8-10 mm wide) at the sim
# rig's 0.6 m is about 13 px wide, 3 raster pixels, so no link falls between raster pixels.
OCCLUDER_SCALE = 4
# A ring this far behind the nearest surface of the other hand at its pixel is hidden: the
# primitives are painted at their mean depth, and a link's radius is 7-10 mm.
DEPTH_MARGIN_M = 0.01


_NO_CELLS = np.tile(np.array([0, 0, -1, -1], np.int64), (6, 1))  # nothing drawn: every box empty


class OccluderRaster:
    """Nearest depth (m, camera frame) of the occluding hands per raster pixel, inf where none.
    Drawn on the first read of `depth_m` (a raster no ring falls on is never drawn). A plain
    class with slots: one or two are made per hand and camera in every frame set."""

    __slots__ = ("sources", "scale", "min_depth_m", "box_px", "cells", "_depth", "kernel_args")

    def __init__(self, sources: tuple, scale: int = OCCLUDER_SCALE, min_depth_m: float = 0.0,
                 box_px: tuple[float, float, float, float] = (-np.inf, -np.inf, np.inf, np.inf),
                 cells: np.ndarray = _NO_CELLS):
        self.sources = sources  # the HandProjections drawn into it
        self.scale = scale
        self.min_depth_m = min_depth_m  # the nearest depth drawn: a point nearer is never hidden
        self.box_px = box_px  # x0, y0, x1, y1 drawn
        # (k, 4) int64 x0, y0, x1, y1 (inclusive): boxes of the raster cells each drawn primitive can
        # paint (empty if x0 > x1), `drawn_cells`; outside all of them the raster is inf
        self.cells = cells
        self._depth: np.ndarray | None = None
        self.kernel_args: tuple | None = None  # hidden_rings_compiled's, for the camera and hand it met

    @property
    def depth_m(self) -> np.ndarray:
        """(h, w) float32, drawn now if not yet."""
        if self._depth is None:
            d = self.sources[0].depth_m()
            for s in self.sources[1:]:
                d = np.minimum(d, s.depth_m())
            self._depth = d
        return self._depth

    @property
    def drawn(self) -> bool:
        return self._depth is not None

    def hides(self, px: np.ndarray, z_m: np.ndarray, margin_m: float = DEPTH_MARGIN_M) -> np.ndarray:
        """(..., 2) pixels and (...) depths -> (...) bool: behind an occluder at that pixel.
        NaN or out-of-raster pixels are never hidden."""
        depth = self.depth_m
        h, w = depth.shape
        with np.errstate(invalid="ignore"):
            ix = np.floor((px[..., 0] + 0.5) / self.scale)
            iy = np.floor((px[..., 1] + 0.5) / self.scale)
            ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        d = depth[np.where(ok, iy, 0).astype(np.intp), np.where(ok, ix, 0).astype(np.intp)]
        with np.errstate(invalid="ignore"):
            return ok & (z_m > d + margin_m)

    def merged(self, other: OccluderRaster) -> OccluderRaster:
        """The nearer of two rasters of the same camera (several other hands)."""
        a, b = self.box_px, other.box_px
        cells = np.concatenate([self.cells, other.cells])
        near = min(self.min_depth_m, other.min_depth_m)
        return OccluderRaster(self.sources + other.sources, self.scale, near,
                              (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])), cells)


class HandProjection:
    """One hand's primitives projected into one camera: its image box, and its raster
    (`raster()`, drawn on the first read of its depth: a hand far from the others' rings is
    never drawn). Primitives: the palm box (its convex hull), and each finger as a 3-link
    polyline at the finger's mean depth and mean link width (one draw call per finger).
    A plain class with slots (one per hand and camera in every frame set)."""

    __slots__ = ("box_px", "q", "z_m", "ok", "width", "shape", "scale", "extra_px", "cells", "_near",
                 "_raster", "_depth")

    def __init__(self, box_px: tuple[float, float, float, float], q: np.ndarray, z_m: np.ndarray,
                 ok: np.ndarray, width: np.ndarray, shape: tuple[int, int], scale: int,
                 extra_px: np.ndarray | None = None, cells: np.ndarray | None = None,
                 min_depth_m: float | None = None):
        self.box_px = box_px  # x0, y0, x1, y1 of everything drawn (inf if nothing)
        self.q = q  # (28, 2) int32 raster coordinates: palm box corners, then 4 chain points per finger
        self.z_m = z_m  # (6,) painted depth: palm, then the 5 fingers
        self.ok = ok  # (6,) bool: in front of the camera and projectable
        self.width = width  # (5,) finger widths in raster pixels
        self.shape = shape
        self.scale = scale
        self.extra_px = extra_px  # pixels of the points given after the 28 (NaN behind the camera)
        self.cells = cells  # (6, 4) int64 cells each primitive can paint (`drawn_cells`), None: computed
        self._near = min_depth_m  # `min_depth_m` if known
        self._raster: OccluderRaster | None = None
        self._depth: np.ndarray | None = None

    @property
    def min_depth_m(self) -> float:
        """The nearest painted depth (inf if nothing is drawn)."""
        if self._near is None:
            near = self.z_m[self.ok]
            self._near = float(near.min()) if len(near) else float("inf")
        return self._near

    def overlaps(self, box_px: tuple[float, float, float, float], margin_px: float = 0.0) -> bool:
        a, b = self.box_px, box_px
        return (a[0] <= b[2] + margin_px and b[0] <= a[2] + margin_px and a[1] <= b[3] + margin_px
                and b[1] <= a[3] + margin_px)

    def depth_m(self) -> np.ndarray:
        """The (h, w) float32 depth raster, drawn on the first call."""
        if self._depth is None:
            depth = np.full(self.shape, np.inf, np.float32)
            q, z, ok, width = self.q, self.z_m.tolist(), self.ok.tolist(), self.width.tolist()
            # far first, near ones win (the order of np.argsort(-z), a stable sort, on the drawn ones)
            for k in sorted((k for k in range(6) if ok[k]), key=z.__getitem__, reverse=True):
                if k == 0:
                    cv2.fillConvexPoly(depth, cv2.convexHull(q[:8]), z[0])
                else:
                    cv2.polylines(depth, [q[4 + 4 * k:8 + 4 * k]], False, z[k], width[k - 1])
            self._depth = depth
        return self._depth

    def raster(self) -> OccluderRaster:
        """Its raster (one object per projection: drawn at most once whichever hand reads it)."""
        if self._raster is None:
            cells = self.cells
            if cells is None:
                cells = self.cells = drawn_cells(self.q, self.ok, self.width, self.shape)
            self._raster = OccluderRaster((self,), self.scale, self.min_depth_m, self.box_px, cells)
        return self._raster


def drawn_cells(q: np.ndarray, ok: np.ndarray, width: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(6, 4) int64 x0, y0, x1, y1 (inclusive, clipped to the raster) of the cells each primitive
    can paint, empty (0, 0, -1, -1) if it is not drawn: its points' box padded by half its link
    width plus 2 cells for a finger (OpenCV's thick line reaches thickness / 2 + 1 from its
    points), 2 for the palm (tests/test_hands.py checks it)."""
    out = _NO_CELLS.copy()
    for k in range(6):
        if not ok[k]:
            continue
        pts, pad = (q[:8], 2) if k == 0 else (q[4 + 4 * k:8 + 4 * k], int(width[k - 1]) // 2 + 2)
        lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
        out[k] = max(lo[0], 0), max(lo[1], 0), min(hi[0], shape[1] - 1), min(hi[1], shape[0] - 1)
    return out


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


def palm_corners_root(hand: HandModel) -> np.ndarray:
    """(8, 3) corners of the hand's palm box, root frame (the first rows of `hand_points_root`)."""
    return _palm_corners(hand)


def hand_points_root(hand: HandModel, finger_angles_rad: np.ndarray) -> np.ndarray:
    """(28, 3) points of a hand's occluder model in its root frame: the 8 palm-box corners,
    then per finger its base, joint 2, joint 3 and tip."""
    chain = finger_points_root(np.asarray(finger_angles_rad, float), hand)[:, :POINT_RING]  # (5, 4, 3)
    return np.concatenate([_palm_corners(hand), chain.reshape(20, 3)])


def project_px(cam: CameraModel, points_cam: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points -> (n, 2) distorted pixels, NaN where z <= 0: the model of
    `CameraModel.project` (to ~1e-13 px) through cv2.projectPoints, which costs a third of it
    on the few points of a hand (17 vs 45 us for 28 points)."""
    hit = _PX_ARGS.get(id(cam))
    if hit is None or hit[0] is not cam:
        if len(_PX_ARGS) > 64:
            _PX_ARGS.clear()
        hit = _PX_ARGS[id(cam)] = (cam, np.ascontiguousarray(cam.K, np.float64),
                                   np.ascontiguousarray(cam.dist, np.float64))
    K, dist = hit[1], hit[2]
    pts = np.ascontiguousarray(points_cam, np.float64).reshape(-1, 3)
    if not len(pts):
        return np.zeros((0, 2))
    px = cv2.projectPoints(pts, _ZERO3, _ZERO3, K, dist)[0].reshape(-1, 2)
    px[~(pts[:, 2] > 0)] = np.nan
    return px


_ZERO3 = np.zeros(3)
_PRIMITIVE = np.r_[np.zeros(8, np.intp), np.repeat(np.arange(1, 6), 4)]  # point -> palm 0, finger 1..5
_PRIMITIVE_N = np.bincount(_PRIMITIVE).astype(float)


def _mean_link_radius(hand: HandModel) -> np.ndarray:
    hit = _RADII.get(id(hand))
    if hit is None or hit[0] is not hand:
        if len(_RADII) > 64:
            _RADII.clear()
        hit = _RADII[id(hand)] = (hand, hand.link_radii_m.mean(axis=1))
    return hit[1]


_RADII: dict[int, tuple] = {}  # id(hand) -> (hand, its mean link radius per finger (5,))
_PX_ARGS: dict[int, tuple] = {}  # id(camera) -> (camera, K, dist)


def project_hand(hand: HandModel, root2cam: np.ndarray, finger_angles_rad: np.ndarray | None,
                 cam: CameraModel, scale: int = OCCLUDER_SCALE, points_root: np.ndarray | None = None
                 ) -> HandProjection:
    """One hand (root2cam (4, 4), fingers (5, 4), or its `hand_points_root`) projected into `cam`.
    `points_root` may carry further points after the 28 (e.g. the rings): projected in the same
    call, in `extra_px`."""
    if points_root is None:
        points_root = hand_points_root(hand, finger_angles_rad)
    pts = points_root @ root2cam[:3, :3].T + root2cam[:3, 3]  # (28 + k, 3) camera frame
    px = project_px(cam, pts)  # NaN behind the camera
    extra_px = px[28:] if len(px) > 28 else None
    pts, px = pts[:28], px[:28]
    z_pt = pts[:, 2]
    with np.errstate(invalid="ignore"):
        fine = (z_pt > 0) & (np.abs(px) < 1e5 * scale).all(axis=1)  # NaN compares False: not drawn
    # per primitive (palm: 8 points, fingers: 4 each): mean depth, all points drawable
    z = np.bincount(_PRIMITIVE, z_pt, 6) / _PRIMITIVE_N
    ok = np.bincount(_PRIMITIVE, fine, 6) == _PRIMITIVE_N
    width_px = _mean_link_radius(hand) * (2 * cam.fx) / np.maximum(z[1:], 1e-6)
    used = fine & ok[_PRIMITIVE]
    if used.any():
        pad = float(width_px.max())
        u = px[used]
        lo, hi = u.min(axis=0) - pad, u.max(axis=0) + pad
        box_px = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    else:
        box_px = (np.inf, np.inf, -np.inf, -np.inf)
    q = np.round(np.where(fine[:, None], px, 0.0) / scale).astype(np.int32)
    width = np.maximum(1, np.round(width_px / scale)).astype(int)
    shape = (-(-cam.height_px // scale), -(-cam.width_px // scale))
    return HandProjection(box_px, q, z, ok, width, shape, scale, extra_px=extra_px,
                          cells=drawn_cells(q, ok, width, shape))


def _build(jit):
    kernel = jit(_hidden_loop)
    T, cam = np.eye(4), np.r_[600.0, 600.0, 320.0, 240.0, np.zeros(8), 640.0, 480.0]
    pts = np.zeros((2, 5, 3))  # the observation model passes its chain points' ring column (strided)
    par = np.r_[cam, np.zeros(3), np.ones(3), 4.0, DEPTH_MARGIN_M, 0.0]
    for ring in (pts[:, POINT_RING], np.zeros((2, 3))):
        kernel(ring, T, par, _NOT_DRAWN, np.zeros((6, 4), np.int64), np.zeros(2))  # compile (or load) now
    return kernel


_LOADER = KernelLoader(_build, error_model=None)


def hidden_kernel():
    """The compiled hidden-ring count (numba), or None (numba missing, HANDTRACK_KERNEL=numpy):
    the observation model then counts with numpy (ObservationModel._hidden_by_others)."""
    return _LOADER.get()


def _hidden_loop(ring, T, cam, depth, cells, out):
    """out[h] += 1 for each ring h (root frame) that the camera (T: root2cam (4, 4); cam (23,):
    `camera_args`, then the palm box's lo (3,) and hi (3,), the raster scale, the depth margin
    and the raster's nearest depth) shows (in the image, not behind its own palm box) and that
    lies behind the occluder raster `depth` at its pixel: the numpy count's arithmetic, one
    pass, no temporaries. Only the `cells` boxes (k, 4) can be painted. An empty `depth` (not
    drawn yet): returns 1 (out untouched) as soon as a ring needs it, else 0. (One packed array
    of constants: each argument costs the call about 0.3 us.)"""
    lo, hi = cam[14:17], cam[17:20]
    scale, margin_m, min_depth_m = cam[20], cam[21], cam[22]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    k1, k2, p1, p2, k3, k4, k5, k6 = cam[4], cam[5], cam[6], cam[7], cam[8], cam[9], cam[10], cam[11]
    w_px, h_px = cam[12], cam[13]
    c0 = -(T[0, 0] * T[0, 3] + T[1, 0] * T[1, 3] + T[2, 0] * T[2, 3])  # camera centre in the root frame
    c1 = -(T[0, 1] * T[0, 3] + T[1, 1] * T[1, 3] + T[2, 1] * T[2, 3])
    c2 = -(T[0, 2] * T[0, 3] + T[1, 2] * T[1, 3] + T[2, 2] * T[2, 3])
    drawn = depth.shape[0] > 0
    for h in range(ring.shape[0]):
        q0, q1, q2 = ring[h, 0], ring[h, 1], ring[h, 2]
        z = T[2, 0] * q0 + T[2, 1] * q1 + T[2, 2] * q2 + T[2, 3]
        if not z > min_depth_m + margin_m:
            continue
        x = (T[0, 0] * q0 + T[0, 1] * q1 + T[0, 2] * q2 + T[0, 3]) / z
        y = (T[1, 0] * q0 + T[1, 1] * q1 + T[1, 2] * q2 + T[1, 3]) / z
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        u = fx * (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)) + cx
        v = fy * (y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y) + cy
        if not (u >= -0.5 and u < w_px - 0.5 and v >= -0.5 and v < h_px - 0.5):
            continue
        ix, iy = int(np.floor((u + 0.5) / scale)), int(np.floor((v + 0.5) / scale))
        painted = False
        for b in range(cells.shape[0]):
            if cells[b, 0] <= ix <= cells[b, 2] and cells[b, 1] <= iy <= cells[b, 3]:
                painted = True
                break
        if not painted:
            continue  # a cell no primitive paints: inf
        if not drawn:
            return 1
        if not z > depth[iy, ix] + margin_m:
            continue
        # behind its own palm box: the sight line from the camera centre crosses the box
        t_near, t_far = -np.inf, np.inf
        crosses = True
        for a in range(3):
            c = c0 if a == 0 else c1 if a == 1 else c2
            d = (q0 if a == 0 else q1 if a == 1 else q2) - c
            if d == 0.0:
                if c < lo[a] or c > hi[a]:
                    crosses = False
                continue
            ta, tb = (lo[a] - c) / d, (hi[a] - c) / d
            t_near = max(t_near, min(ta, tb))
            t_far = min(t_far, max(ta, tb))
        if crosses and t_near < t_far and t_far > 0.0 and t_near < 1.0 - 1e-6:
            continue
        out[h] += 1.0
    return 0


_ARGS: dict[int, tuple] = {}  # id(camera or hand) -> (object, its kernel arguments)


def _cached_args(obj, make):
    hit = _ARGS.get(id(obj))
    if hit is None or hit[0] is not obj:
        if len(_ARGS) > 256:
            _ARGS.clear()
        hit = _ARGS[id(obj)] = (obj, make(obj))
    return hit[1]


def _camera_args(cam: CameraModel) -> np.ndarray:
    K = cam.K
    return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(cam.dist, np.float64),
                 float(cam.width_px), float(cam.height_px)]


def camera_args(cam: CameraModel) -> np.ndarray:
    """(14,) float64 of the compiled loops: fx, fy, cx, cy, OpenCV's 8 distortion coefficients,
    width and height (px); cached per camera model."""
    return _cached_args(cam, _camera_args)


_NOT_DRAWN = np.zeros((0, 0), np.float32)
_HIDDEN_ARGS: dict[tuple[int, int, int], tuple] = {}  # (id(camera), id(hand), scale) -> (camera, hand, args)


def _hidden_args(cam: CameraModel, hand: HandModel, scale: int) -> np.ndarray:
    """`_hidden_loop`'s (23,) constants for one camera, hand and raster scale, the raster's
    nearest depth 0 (cached: callers copy it and set it)."""
    key = (id(cam), id(hand), scale)
    hit = _HIDDEN_ARGS.get(key)
    if hit is None or hit[0] is not cam or hit[1] is not hand:
        if len(_HIDDEN_ARGS) > 256:
            _HIDDEN_ARGS.clear()
        lo, hi = hand.palm_box_root
        par = np.r_[_camera_args(cam), lo, hi, float(scale), DEPTH_MARGIN_M, 0.0]
        hit = _HIDDEN_ARGS[key] = (cam, hand, par)
    return hit[2]


def hidden_rings_compiled(kernel, ring_root: np.ndarray, root2cam: np.ndarray, cam: CameraModel,
                          occluder: OccluderRaster, hand: HandModel, out: np.ndarray) -> None:
    """`_hidden_loop` for one camera (adds into `out` (H,)); draws the occluder only when a ring
    falls on a cell it can paint."""
    a = occluder.kernel_args
    if a is None or a[0] is not cam or a[1] is not hand:
        par = _hidden_args(cam, hand, occluder.scale).copy()  # a copy per raster: np.r_ cost 20 us
        par[22] = occluder.min_depth_m
        a = occluder.kernel_args = (cam, hand, par)
    par = a[2]
    T = root2cam if root2cam.dtype == np.float64 else root2cam.astype(np.float64)
    ring = ring_root if ring_root.dtype == np.float64 else ring_root.astype(np.float64)
    depth = _NOT_DRAWN if occluder._depth is None else occluder._depth
    if kernel(ring, T, par, depth, occluder.cells, out):
        kernel(ring, T, par, occluder.depth_m, occluder.cells, out)


def hand_occluder(hand: HandModel, root2cam: np.ndarray, finger_angles_rad: np.ndarray,
                  cam: CameraModel, scale: int = OCCLUDER_SCALE) -> OccluderRaster:
    """The depth raster of one hand (root2cam (4, 4), fingers (5, 4)) seen by `cam`."""
    return project_hand(hand, root2cam, finger_angles_rad, cam, scale).raster()




__all__ = ["DEPTH_MARGIN_M", "OCCLUDER_SCALE", "HandProjection", "OccluderRaster", "camera_args",
           "drawn_cells", "hand_occluder", "hand_points_root", "hidden_kernel", "hidden_rings_compiled",
           "palm_corners_root", "project_hand", "project_px"]
