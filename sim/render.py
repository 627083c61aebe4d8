"""Renderer of the simulated marker glove: the paper's Phase 2 (III-B-1) without hardware.

A dark glove with five coloured ring markers on the distal phalanges and ArUco palm markers
(dorsal and palmar), drawn over a cluttered static background with numpy and cv2 only:

- geometry (root frame, docs/hand-model.md): the palm is a box from the wrist (x = 0) to
  the MCP joints (x = palm_length), centred in y on the MCP bases, z within +-thickness/2;
  each finger link is a tapered capsule between consecutive joints (the thumb's first link
  starts at its CMC base), radius link_radii_m at its proximal end tapering to the next
  link's (the fingertip: tip_taper x the distal radius); the metacarpal region is one
  capsule per finger from inside the palm to its MCP base. Capsules are drawn as
  flat-ended cylinder pieces plus a ball at every joint and tip. Rings are cylinder bands
  (ring_width_m long, the finger's radius) cut out of the distal link at the ring marker
  position, so glove shows on both sides of each band: seen side-on a band is a quad with
  straight edges; seen obliquely its ends are the projected (elliptic) cross-sections.
- visibility: painter's algorithm, primitives drawn far to near by the distance of their
  centre from the camera, into the colour image and the labels buffer in the same order.
  Palm faces are back-face culled and split into cells (each its own primitive) so fingers
  curled against the palm sort correctly; a palm marker is composited cell by cell with
  its host face, so it is hidden exactly where the face is.
- shading: each capsule is three nested layers (rim, middle, core) whose brightness follows
  a Lambertian term of the surface normal towards a fixed light; the glove stays dark.
- projection through CameraModel (lens distortion included) for every outline point; a
  marker is warped with a homography fitted to distorted projections of a 5x5 grid over
  its face (distortion curvature across a marker is < 0.05 px) and supersampled.
- sensor: Gaussian noise (sigma in grey levels); JPEG via `encode_jpeg` / `jpeg_roundtrip`.

Labels (int16 per pixel): LABEL_BACKGROUND 0, LABEL_PALM 1 (palm box and metacarpal
region), `link_label(f, k)` = 2 + 3 f + k for link k (0 proximal .. 2 distal) of finger f
(FINGERS order, thumb first: 2..16; the ball at a link's proximal joint carries its label,
the tip ball the distal link's), `ring_label(f)` = 100 + f, `marker_label(m)` = 200 + m
(the printed face including its white margin; ids 0..55).

Several gloves in one image (`render_hands`): one painter's pass over the primitives of all
hands (so they occlude each other as solids do), each hand with its own HandModel, pose and
GloveAppearance; hand k's labels are its one-hand labels + k * HAND_LABEL_STRIDE (1000), so
hand 0's are unchanged (`label_hand`, `label_part`, `hand_labels` split them), and
`RenderResult.hands[k]` holds hand k's truth (rings, pose, marker ids). A single hand renders
exactly as `render` (the same pixels and labels).

Deterministic given (pose, camera, background, appearance, rng seed). Sensor noise is a
window of a fixed pool of Gaussian samples (2 H x 2 W x 3) at an offset drawn from `rng`:
i.i.d. within a frame, ~0.3 ms instead of ~5 ms for fresh samples, but frames are shifted
copies of one pool (do not use it to study temporal noise statistics).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from common.camera import CameraModel
from common.geometry import pose_to_transform
from common.hand_model import N_FINGERS, HandModel, split_pose
from common.kinematics import POINT_BASE, POINT_J1, POINT_J2, POINT_RING, POINT_TIP, forward_kinematics

LABEL_BACKGROUND = 0
LABEL_PALM = 1
LABEL_LINK_BASE = 2
LABEL_RING_BASE = 100
LABEL_MARKER_BASE = 200
HAND_LABEL_STRIDE = 1000  # hand k's labels (render_hands) = its one-hand labels + k * this

_SHIFT = 4  # fixed-point bits for cv2 polygon fills
_ONE = 1 << _SHIFT
_NEAR_M = 0.02  # primitives with a point closer than this to the camera plane are skipped
_CIRCLE_N = 20  # outline points per capsule end circle
_LAYERS = ((1.0, 0.25), (0.72, 0.6), (0.42, 1.0))  # (radius scale, share of the lit term)
_SEAM_M = 0.0003  # overlap of adjacent pieces so antialiased shared edges leave no seam


def link_label(finger: int, link: int) -> int:
    """Label of link `link` (0 proximal, 1 middle, 2 distal) of finger `finger` (FINGERS order)."""
    return LABEL_LINK_BASE + 3 * finger + link


def ring_label(finger: int) -> int:
    return LABEL_RING_BASE + finger


def marker_label(marker_id: int) -> int:
    return LABEL_MARKER_BASE + marker_id


def label_hand(labels: np.ndarray) -> np.ndarray:
    """Per-pixel hand index of a render_hands labels image: -1 background, else k (int)."""
    labels = np.asarray(labels)
    return np.where(labels == LABEL_BACKGROUND, -1, labels // HAND_LABEL_STRIDE).astype(np.int64)


def label_part(labels: np.ndarray) -> np.ndarray:
    """The one-hand label (LABEL_PALM, link_label, ring_label, marker_label) of every pixel of
    a render_hands labels image, whichever hand it belongs to."""
    return np.asarray(labels) % HAND_LABEL_STRIDE


def hand_labels(labels: np.ndarray, hand_index: int) -> np.ndarray:
    """Hand `hand_index`'s pixels as one-hand labels (every other pixel LABEL_BACKGROUND), so
    one-hand consumers (ring masks, blob_truth, glove masks) work on any hand of a render."""
    labels = np.asarray(labels)
    mine = (labels != LABEL_BACKGROUND) & (labels // HAND_LABEL_STRIDE == hand_index)
    return np.where(mine, labels - hand_index * HAND_LABEL_STRIDE, LABEL_BACKGROUND).astype(labels.dtype)


@dataclass(frozen=True)
class GloveAppearance:
    """How the simulated glove looks. Colours are RGB; `from_hand` fills the hand's own."""

    glove_rgb: tuple[int, int, int] = (30, 30, 42)
    ring_colors_rgb: tuple[tuple[int, int, int], ...] = ()  # (5,) per finger; () = hand's
    ring_width_m: float = 0.008  # band length along the finger
    aruco_dictionary: int = cv2.aruco.DICT_4X4_50
    marker_ids: tuple[int, ...] | None = None  # printed palm markers; None = all of the hand's
    marker_margin_m: float = 0.004  # white quiet zone on each side of the black border
    marker_cell_px: int = 20  # texture resolution per ArUco cell
    marker_supersample: int = 4  # per axis, for an area-filtered marker warp
    paper_grey: float = 235.0  # white of the printed marker under full light
    ink_grey: float = 22.0
    shading_strength: float = 0.5  # glove brightness factor in [1 - s, 1 + s]
    light_dir_world: tuple[float, float, float] = (0.25, -0.45, 0.86)  # towards the light
    tip_taper: float = 0.85  # fingertip radius / distal link radius
    metacarpal_length_m: float = 0.035  # metacarpal capsule, back from each MCP base
    palm_cell_m: float = 0.025  # palm faces are split into cells about this size
    marker_min_visible_fraction: float = 0.95  # of the projected face, for marker_visible

    @classmethod
    def from_hand(cls, hand: HandModel, **overrides) -> GloveAppearance:
        """The default look with the hand model's ring colours and palm marker ids."""
        kwargs = {
            "ring_colors_rgb": tuple(tuple(int(c) for c in rgb) for rgb in hand.ring_colors_rgb),
            "marker_ids": tuple(sorted(hand.palm_markers)),
        }
        kwargs.update(overrides)
        return cls(**kwargs)


@dataclass
class HandRenderTruth:
    """One hand's ground truth in a render (render_hands: one per hand, in the given order)."""

    hand_index: int  # its labels are the one-hand labels + hand_index * HAND_LABEL_STRIDE
    hand_id: str
    side: str
    pose_world: np.ndarray  # (26,) the pose rendered, in the hand's own convention
    marker_ids: tuple[int, ...]  # its palm markers in the marker dicts of the RenderResult
    ring_centers_px: np.ndarray  # (5, 2) projected ring marker centres (NaN behind camera)
    ring_visible_px: np.ndarray  # (5,) int, labelled pixels of each ring after occlusion (by any hand)
    ring_centroid_px: np.ndarray  # (5, 2) centroid of those pixels, NaN if none


@dataclass
class RenderResult:
    """One rendered frame and its ground truth. Pixel coordinates are OpenCV's (centre of
    the top-left pixel at (0, 0))."""

    image_bgr: np.ndarray  # (H, W, 3) uint8, noise included
    labels: np.ndarray  # (H, W) int16, see the module docstring
    marker_corners_px: dict[int, np.ndarray]  # id -> (4, 2) black-border corners, ArUco order
    marker_visible: dict[int, bool]  # facing the camera, corners and >= min fraction unoccluded
    marker_visible_fraction: dict[int, float]  # labelled pixels / projected face area
    marker_view_angle_deg: dict[int, float]  # between the face normal and the line of sight
    ring_centers_px: np.ndarray  # (5, 2) projected ring marker centres (NaN behind camera)
    ring_visible_px: np.ndarray  # (5,) int, labelled pixels of each ring after occlusion
    ring_centroid_px: np.ndarray  # (5, 2) centroid of those pixels, NaN if none
    info: dict = field(default_factory=dict)  # marker_range_m {id: m}; sim.scene adds blur, exposure, ...
    hands: list[HandRenderTruth] = field(default_factory=list)  # per hand; [0] is the fields above

    @property
    def hand_mask(self) -> np.ndarray:
        """(H, W) bool: any part of the hand (of any hand of render_hands: glove, rings, markers)."""
        return self.labels != LABEL_BACKGROUND

    @property
    def glove_mask(self) -> np.ndarray:
        """(H, W) bool: glove fabric only (palm and links, not rings or markers; of any hand)."""
        part = label_part(self.labels)
        return (part > LABEL_BACKGROUND) & (part < LABEL_RING_BASE)


# ----------------------------------------------------------------------------- background


def _random_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    """BGR: a mix of dark (some glove-like), saturated and muted colours."""
    kind = rng.random()
    if kind < 0.22:  # dark, sometimes blue-tinted like the glove
        h, s, v = rng.uniform(0, 180), rng.uniform(0.0, 0.6), rng.uniform(0.04, 0.28)
    elif kind < 0.55:  # saturated
        h, s, v = rng.uniform(0, 180), rng.uniform(0.65, 1.0), rng.uniform(0.55, 1.0)
    else:  # muted
        h, s, v = rng.uniform(0, 180), rng.uniform(0.0, 0.45), rng.uniform(0.3, 0.95)
    hsv = np.array([[[h, s * 255, v * 255]]], dtype=np.float32)
    bgr = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
    return int(bgr[0]), int(bgr[1]), int(bgr[2])


def make_background(width_px: int, height_px: int, seed: int | list[int] = 0) -> np.ndarray:
    """A cluttered, seeded (H, W, 3) uint8 BGR scene: gradients, blotches, rectangles,
    ellipses, polygons, stripes, lines and fine texture, including dark and saturated objects.
    Same arguments -> same image; use one seed per (scene seed, camera) (`background_seed`)."""
    rng = np.random.default_rng(seed)
    w, h = int(width_px), int(height_px)
    # Base: a linear gradient between two muted colours plus low-frequency blotches.
    c0 = np.array(_random_colour(rng), dtype=np.float32)
    c1 = np.array(_random_colour(rng), dtype=np.float32)
    ang = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (np.cos(ang) * xx / w + np.sin(ang) * yy / h)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    img = c0 * (1.0 - t[..., None]) + c1 * t[..., None]
    blotch = rng.normal(0.0, 22.0, (5, 7, 3)).astype(np.float32)
    img += cv2.resize(blotch, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0, 255).astype(np.uint8)
    scale = math.hypot(w, h) / 800.0

    def pt() -> tuple[int, int]:
        return int(rng.uniform(-0.1, 1.1) * w), int(rng.uniform(-0.1, 1.1) * h)

    n_shapes = int(rng.integers(40, 56))
    for i in range(n_shapes):
        colour = _random_colour(rng)
        big = i < n_shapes // 3  # large shapes first, small clutter on top
        size = (rng.uniform(60, 260) if big else rng.uniform(10, 90)) * scale
        kind = rng.choice(5, p=[0.28, 0.24, 0.14, 0.12, 0.22])
        cx, cy = pt()
        if kind == 0:  # rectangle (possibly rotated)
            box = ((cx, cy), (size * rng.uniform(0.4, 1.6), size * rng.uniform(0.3, 1.2)),
                   rng.uniform(0, 180) if rng.random() < 0.5 else 0.0)
            cv2.fillConvexPoly(img, np.round(cv2.boxPoints(box)).astype(np.int32), colour, cv2.LINE_AA)
        elif kind == 1:  # ellipse
            axes = (int(size * rng.uniform(0.3, 0.8)), int(size * rng.uniform(0.2, 0.7)))
            cv2.ellipse(img, (cx, cy), axes, rng.uniform(0, 180), 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 2:  # polygon
            n = int(rng.integers(3, 7))
            pts = np.array([(cx + size * rng.uniform(-0.7, 0.7), cy + size * rng.uniform(-0.7, 0.7))
                            for _ in range(n)], dtype=np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        elif kind == 3:  # striped patch
            colour2 = _random_colour(rng)
            pw, ph = int(size * rng.uniform(0.6, 1.6)), int(size * rng.uniform(0.6, 1.6))
            period = int(rng.integers(3, 14))
            patch = np.empty((max(ph, 2), max(pw, 2), 3), np.uint8)
            stripes = (np.arange(patch.shape[1]) // period) % 2 == 0
            patch[:] = colour
            patch[:, stripes] = colour2
            x0, y0 = max(cx - pw // 2, 0), max(cy - ph // 2, 0)
            x1, y1 = min(x0 + patch.shape[1], w), min(y0 + patch.shape[0], h)
            if x1 > x0 and y1 > y0:
                img[y0:y1, x0:x1] = patch[: y1 - y0, : x1 - x0]
        else:  # line / cable
            thickness = max(1, int(rng.uniform(1, 9) * scale))
            cv2.line(img, (cx, cy), pt(), colour, thickness, cv2.LINE_AA)
    # Fine texture (fabric, paper grain) and a little optical blur.
    grain = rng.normal(0.0, 5.0, (h, w, 1)).astype(np.float32)
    grain = cv2.GaussianBlur(grain, (0, 0), 1.2)[..., None]
    img = np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(img, (3, 3), 0.7)


def background_seed(seed: int, cam_id: str) -> list[int]:
    """Seed of the static background of camera `cam_id` in scene `seed`."""
    return [int(seed), zlib.crc32(cam_id.encode())]


@dataclass
class Scene:
    """A static cluttered scene: one fixed background per camera, made on first use."""

    seed: int = 0
    backgrounds: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def background(self, cam: CameraModel) -> np.ndarray:
        bg = self.backgrounds.get(cam.cam_id)
        if bg is None or bg.shape[:2] != (cam.height_px, cam.width_px):
            bg = make_background(cam.width_px, cam.height_px, background_seed(self.seed, cam.cam_id))
            bg.setflags(write=False)
            self.backgrounds[cam.cam_id] = bg
        return bg

    def render(self, pose_world: np.ndarray, cam: CameraModel, hand: HandModel,
               appearance: GloveAppearance | None = None, rng: np.random.Generator | int | None = None,
               noise_sigma: float = 2.0) -> RenderResult:
        return render(pose_world, cam, hand, self.background(cam), appearance, rng, noise_sigma)

    def render_hands(self, poses_world, cam: CameraModel, hands, appearances=None,
                     rng: np.random.Generator | int | None = None, noise_sigma: float = 2.0) -> RenderResult:
        return render_hands(poses_world, cam, hands, self.background(cam), appearances, rng, noise_sigma)


# ----------------------------------------------------------------------------- geometry


def palm_box_root(hand: HandModel) -> tuple[np.ndarray, np.ndarray]:
    """Palm box in the root frame: (lo (3,), hi (3,)) corners (see HandModel.palm_box_root)."""
    return hand.palm_box_root


def _box_faces(lo: np.ndarray, hi: np.ndarray):
    """Six faces: (outward normal (3,), origin (3,), edge u (3,), edge v (3,)); u x v = n."""
    d = hi - lo
    ex, ey, ez = np.diag(d)
    faces = [
        (np.array([0, 0, 1.0]), np.array([lo[0], lo[1], hi[2]]), ex, ey),
        (np.array([0, 0, -1.0]), np.array([lo[0], hi[1], lo[2]]), ex, -ey),
        (np.array([0, 1.0, 0]), np.array([lo[0], hi[1], lo[2]]), ez, ex),
        (np.array([0, -1.0, 0]), np.array([lo[0], lo[1], lo[2]]), ex, ez),
        (np.array([1.0, 0, 0]), np.array([hi[0], lo[1], lo[2]]), ey, ez),
        (np.array([-1.0, 0, 0]), np.array([lo[0], lo[1], lo[2]]), ez, ey),
    ]
    return faces


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """Some unit vector perpendicular to each unit vector in a (..., 3)."""
    helper = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    return _normalize(np.cross(a, helper))


@dataclass
class _Capsules:
    """Finger primitives in the camera frame, (n, ...) arrays: tapered cylinder pieces with
    flat ends, and joint balls (p0 == p1, both ends spherical)."""

    p0: np.ndarray
    p1: np.ndarray
    axis: np.ndarray  # unit; a ball uses the axis of an adjacent link
    r0: np.ndarray
    r1: np.ndarray
    ball: np.ndarray  # bool
    label: np.ndarray  # int
    ring: np.ndarray  # int finger index for ring bands, -1 for glove
    under: list[tuple[int, ...]]  # per ball: the pieces it is drawn before (beneath)


def _finger_capsules(points_cam: np.ndarray, hand: HandModel, appearance: GloveAppearance,
                     root2cam: np.ndarray) -> _Capsules:
    """Per finger: metacarpal (not the thumb), three links (the distal one split into glove,
    ring band, glove) as flat-ended pieces, and balls at the joints and the tip.

    A ball is drawn beneath its adjacent pieces, so it shows only where it rounds a bent
    joint or the tip: a joint sphere drawn by its own depth would cover a ring band that
    starts within one radius of the DIP joint."""
    rows: list[tuple] = []
    under: list[tuple[int, ...]] = []

    def piece(a, b, ra, rb, lab, rg=-1) -> int:
        ax = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
        rows.append((a, b, ax, ra, rb, False, lab, rg))
        under.append(())
        return len(rows) - 1

    def ball(c, r, ax, lab, adjacent) -> None:
        rows.append((c, c, ax, r, r, True, lab, -1))
        under.append(tuple(adjacent))

    R = root2cam[:3, :3]
    for f in range(N_FINGERS):
        pts = points_cam[f]
        rad = hand.link_radii_m[f]
        r_end = (rad[1], rad[2], rad[2] * appearance.tip_taper)
        base_adj = []
        if f > 0:  # metacarpal region: from inside the palm to the MCP base
            back = R @ hand.base2root[f, :3, 0]
            base_adj.append(piece(pts[POINT_BASE] - appearance.metacarpal_length_m * back, pts[POINT_BASE],
                                  rad[0], rad[0], LABEL_PALM))
        k0 = piece(pts[POINT_BASE], pts[POINT_J1], rad[0], r_end[0], link_label(f, 0))
        k1 = piece(pts[POINT_J1], pts[POINT_J2], rad[1], r_end[1], link_label(f, 1))
        # Distal link: glove, ring band, glove; the cuts overlap by _SEAM_M.
        a, b = pts[POINT_J2], pts[POINT_TIP]
        length = float(hand.link_lengths_m[f, 2])
        t_ring = float(np.linalg.norm(pts[POINT_RING] - a)) / length
        half = 0.5 * appearance.ring_width_m / length
        t0, t1 = max(t_ring - half, 0.02), min(t_ring + half, 0.98)
        seam = _SEAM_M / length
        ts = np.array([t0 + seam, t0, t1, t1 - seam])
        p_t = a + ts[:, None] * (b - a)
        r_t = rad[2] + ts * (r_end[2] - rad[2])
        lab = link_label(f, 2)
        k2a = piece(a, p_t[0], rad[2], r_t[0], lab)
        k2r = piece(p_t[1], p_t[2], r_t[1], r_t[2], ring_label(f), f)
        k2b = piece(p_t[3], b, r_t[3], r_end[2], lab)
        ax = [rows[k][2] for k in (k0, k1, k2a)]
        ball(pts[POINT_BASE], rad[0], ax[0], link_label(f, 0), base_adj + [k0])
        ball(pts[POINT_J1], rad[1], ax[1], link_label(f, 1), [k0, k1])
        ball(pts[POINT_J2], rad[2], ax[2], lab, [k1, k2a, k2r, k2b])
        ball(b, r_end[2], ax[2], lab, [k2a, k2r, k2b])
    cols = list(zip(*rows, strict=True))
    return _Capsules(np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.array(cols[3], float),
                     np.array(cols[4], float), np.array(cols[5]), np.array(cols[6]), np.array(cols[7]),
                     under)


def _capsule_outlines(c: _Capsules, light_cam: np.ndarray):
    """3-D outline points (n, layers, 2 ends * _CIRCLE_N, 3) and lit terms (n, layers)."""
    axis = c.axis
    mid = 0.5 * (c.p0 + c.p1)
    e_mid = _normalize(mid)
    side = np.cross(axis, e_mid)
    side = np.where(np.linalg.norm(side, axis=-1, keepdims=True) > 1e-6, _normalize(side),
                    _perpendicular(axis))
    view = -e_mid
    n_c = np.where(c.ball[:, None], view, _normalize(view - np.sum(view * axis, -1, keepdims=True) * axis))
    ls = np.sum(side * light_cam, -1)  # light component along the silhouette side direction
    n_h = _normalize(n_c + 0.6 * ls[:, None] * side)
    lit = np.maximum(0.0, np.sum(n_h * light_cam, -1))

    theta = np.linspace(0.0, 2 * np.pi, _CIRCLE_N, endpoint=False)
    circle = np.stack([np.cos(theta), np.sin(theta)], -1) / math.cos(math.pi / _CIRCLE_N)
    ends = []
    cap = c.ball
    for p, r in ((c.p0, c.r0), (c.p1, c.r1)):
        d2 = np.sum(p * p, -1)
        e = p / np.sqrt(d2)[:, None]
        k = np.clip(1.0 - r * r / d2, 0.0, 1.0)
        # Sphere: silhouette circle (tangent cone) perpendicular to the view ray.
        # Flat cut: the cross-section circle perpendicular to the axis.
        centre = np.where(cap[:, None], p * k[:, None], p)
        radius = np.where(cap, r * np.sqrt(k), r)
        u = side
        v = np.where(cap[:, None], np.cross(e, side), np.cross(axis, side))
        ends.append((centre, radius, u, v))
    layers = []
    for scale, _share in _LAYERS:
        pts = []
        for centre, radius, u, v in ends:
            off = (1.0 - scale) * 0.8 * ls * radius  # highlight shifted towards the light
            cen = centre + off[:, None] * side
            rr = (scale * radius)[:, None, None]
            pts.append(cen[:, None, :] + rr * (circle[None, :, :1] * u[:, None, :]
                                                + circle[None, :, 1:] * v[:, None, :]))
        layers.append(np.concatenate(pts, axis=1))
    lit_layers = np.stack([share * lit for _scale, share in _LAYERS], -1)
    return np.stack(layers, axis=1), lit_layers


# ----------------------------------------------------------------------------- markers


@lru_cache(maxsize=32)
def _marker_texture(dictionary: int, marker_id: int, cell_px: int, margin_px: int) -> np.ndarray:
    """Printed ArUco marker (border 1 cell) with a white margin, grey uint8 (N, N)."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(f"marker id {marker_id} is not in ArUco dictionary {dictionary}")
    n_cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker_id, n_cells * cell_px, borderBits=1)
    img = cv2.copyMakeBorder(img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT,
                             value=255)
    img.setflags(write=False)
    return img


@dataclass
class _MarkerDraw:
    marker_id: int
    x0: int
    y0: int
    colour: np.ndarray  # (h, w) float32 grey, shaded
    alpha: np.ndarray  # (h, w) float32 coverage
    face_px: np.ndarray  # (4, 2) projected outer corners of the margin
    host: int  # palm face index, -1 if standalone
    hand: int = 0  # index of the hand it is printed on (render_hands)


def _prepare_marker(marker_id: int, marker2cam: np.ndarray, side_m: float, cam: CameraModel,
                    appearance: GloveAppearance, shade: float) -> _MarkerDraw | None:
    d = cv2.aruco.getPredefinedDictionary(appearance.aruco_dictionary)
    n_cells = d.markerSize + 2
    cell_px = int(appearance.marker_cell_px)
    inner_px = n_cells * cell_px
    margin_px = int(round(appearance.marker_margin_m / side_m * inner_px))
    tex = _marker_texture(appearance.aruco_dictionary, marker_id, cell_px, margin_px)
    n_px = tex.shape[0]
    m_per_px = side_m / inner_px
    # Texture pixel centre a -> marker frame (x right, y up): ((a + 0.5) - N / 2) * m_per_px.
    g = np.linspace(-0.5, n_px - 0.5, 5)
    ga, gb = np.meshgrid(g, g)
    src = np.stack([ga.ravel(), gb.ravel()], -1)
    local = np.stack([(src[:, 0] + 0.5 - n_px / 2) * m_per_px, -(src[:, 1] + 0.5 - n_px / 2) * m_per_px,
                      np.zeros(len(src))], -1)
    pts_cam = local @ marker2cam[:3, :3].T + marker2cam[:3, 3]
    if np.any(pts_cam[:, 2] < _NEAR_M):
        return None
    px = cam.project(pts_cam)
    if not np.all(np.isfinite(px)) or np.any(np.abs(px) > 1e5):
        return None
    x0 = max(int(math.floor(px[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(px[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(px[:, 0].max())) + 2, cam.width_px)
    y1 = min(int(math.ceil(px[:, 1].max())) + 2, cam.height_px)
    if x1 <= x0 or y1 <= y0:
        return None
    S = int(appearance.marker_supersample)
    dst = S * (px - (x0, y0) + 0.5) - 0.5  # supersampled ROI pixel-centre coordinates
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None:
        return None
    pair = np.dstack([tex, np.full_like(tex, 255)])
    warped = cv2.warpPerspective(pair, H, (S * (x1 - x0), S * (y1 - y0)), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    small = cv2.resize(warped, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
    alpha = small[..., 1] / 255.0
    grey = small[..., 0] / np.maximum(small[..., 1], 1e-3)  # un-premultiply: 0..1
    ink, paper = appearance.ink_grey * shade, appearance.paper_grey * shade
    colour = ink + (paper - ink) * grey
    half = 0.5 * n_px * m_per_px  # outer corners of the white margin, ArUco corner order
    face_local = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    face_px = cam.project(face_local @ marker2cam[:3, :3].T + marker2cam[:3, 3])
    return _MarkerDraw(marker_id, x0, y0, colour, alpha, face_px, -1)


def _composite_marker(image: np.ndarray, labels: np.ndarray, md: _MarkerDraw,
                      clip_px: list[np.ndarray] | None) -> None:
    """Blend the warped marker into image and labels, within the union of the `clip_px`
    polygons (host face cells drawn just before; None: everywhere)."""
    h, w = md.alpha.shape
    a = md.alpha
    if clip_px is not None:
        mask = np.zeros((h, w), np.uint8)
        for poly in clip_px:
            pts = np.round((poly - (md.x0, md.y0)) * _ONE).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 1, cv2.LINE_8, _SHIFT)
        mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))  # covers antialiased cell seams
        a = a * mask
    roi = image[md.y0:md.y0 + h, md.x0:md.x0 + w]
    a3 = a[..., None]
    blended = roi.astype(np.float32) * (1.0 - a3) + md.colour[..., None] * a3
    roi[:] = np.clip(blended + 0.5, 0, 255).astype(np.uint8)
    lab = labels[md.y0:md.y0 + h, md.x0:md.x0 + w]
    lab[a >= 0.5] = marker_label(md.marker_id) + md.hand * HAND_LABEL_STRIDE


# ----------------------------------------------------------------------------- render


def _bgr(rgb) -> np.ndarray:
    return np.array([rgb[2], rgb[1], rgb[0]], dtype=float)


def _box_overlaps(md: _MarkerDraw, lo_px: np.ndarray, hi_px: np.ndarray) -> bool:
    """Does the pixel box lo..hi (with 1 px for antialiasing) touch the marker's ROI?"""
    h, w = md.alpha.shape
    return bool(hi_px[0] >= md.x0 - 2 and lo_px[0] <= md.x0 + w + 1
                and hi_px[1] >= md.y0 - 2 and lo_px[1] <= md.y0 + h + 1)


_NOISE_POOL_SEED = 0x5EED


@lru_cache(maxsize=4)
def _noise_pool(height_px: int, width_px: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian noise rounded to grey levels, (2 H, 2 W, 3), as its positive and negative
    parts (uint8 each, one of them 0 per sample) so adding it is two saturating uint8 ops."""
    shape = (2 * height_px, 2 * width_px, 3)
    pool = np.round(np.random.default_rng(_NOISE_POOL_SEED).normal(0.0, sigma, shape))
    pos = np.clip(pool, 0, 255).astype(np.uint8)
    neg = np.clip(-pool, 0, 255).astype(np.uint8)
    pos.setflags(write=False)
    neg.setflags(write=False)
    return pos, neg


def _add_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add one frame of sensor noise: the pool window at an offset drawn from `rng`."""
    h, w = image.shape[:2]
    pos, neg = _noise_pool(h, w, sigma)
    oy, ox = int(rng.integers(0, h + 1)), int(rng.integers(0, w + 1))
    image = cv2.add(image, pos[oy:oy + h, ox:ox + w])
    return cv2.subtract(image, neg[oy:oy + h, ox:ox + w])


def _to_fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _ONE).astype(np.int32)


def render(
    pose_world: np.ndarray,
    cam: CameraModel,
    hand: HandModel,
    background: np.ndarray,
    appearance: GloveAppearance | None = None,
    rng: np.random.Generator | int | None = None,
    noise_sigma: float = 2.0,
) -> RenderResult:
    """Render the glove in pose `pose_world` (26,) (root2world) seen by `cam` over `background`.

    `background` is (H, W, 3) uint8 BGR of the camera's size (not modified). `rng` (a
    Generator or a seed; None = seed 0) drives the sensor noise only.
    """
    return render_hands([pose_world], cam, [hand], background, [appearance], rng, noise_sigma)


def _hand_primitives(h: int, pose_world: np.ndarray, cam: CameraModel, hand: HandModel,
                     app: GloveAppearance, prims: list, markers: dict) -> dict:
    """Append hand `h`'s primitives to `prims` and its markers' truth to `markers` (by id);
    returns the hand's per-capsule drawing arrays."""
    ring_rgb = app.ring_colors_rgb or tuple(tuple(int(c) for c in rgb) for rgb in hand.ring_colors_rgb)
    if len(ring_rgb) != N_FINGERS:
        raise ValueError(f"appearance.ring_colors_rgb: expected 5 colours, got {len(ring_rgb)}")
    marker_ids = tuple(sorted(hand.palm_markers)) if app.marker_ids is None else app.marker_ids
    for mid in marker_ids:
        if not 0 <= marker_label(mid) <= 255:
            raise ValueError(f"marker id {mid}: the labels buffer holds ids 0..{255 - LABEL_MARKER_BASE}")
        if mid in markers["hand"]:
            raise ValueError(f"marker id {mid} is printed on two hands ({markers['hand'][mid]} and {h})")
    offset = h * HAND_LABEL_STRIDE

    t_m, rotvec, _ = split_pose(pose_world)
    root2world = pose_to_transform(rotvec, t_m)
    root2cam = cam.world2cam @ root2world
    R_rc = root2cam[:3, :3]
    light_cam = cam.world2cam[:3, :3] @ _normalize(np.asarray(app.light_dir_world, float))
    fk = forward_kinematics(pose_world, hand)
    points_cam = cam.world_to_cam(fk.points_m)  # (5, 5, 3)

    glove = _bgr(app.glove_rgb)
    s = float(app.shading_strength)

    def glove_shade(lit):
        return (1.0 - s) + 2.0 * s * lit

    # -- capsules (fingers, metacarpals, ring bands)
    caps = _finger_capsules(points_cam, hand, app, root2cam)
    outline3d, lit_layers = _capsule_outlines(caps, light_cam)
    outline_px = cam.project(outline3d)  # (n, layers, 2N, 2)
    ok = np.all(outline3d[..., 2] > _NEAR_M, axis=(1, 2)) & np.all(np.isfinite(outline_px), axis=(1, 2, 3))
    ok &= np.all(np.abs(np.nan_to_num(outline_px)) < 1e5, axis=(1, 2, 3))
    depth_caps = np.linalg.norm(0.5 * (caps.p0 + caps.p1), axis=-1)
    for i, adjacent in enumerate(caps.under):  # balls beneath their adjacent pieces
        if adjacent:
            depth_caps[i] = max(float(depth_caps[i]), float(depth_caps[list(adjacent)].max())) + 1e-6
    for i in np.flatnonzero(ok):
        prims.append((float(depth_caps[i]), len(prims), "capsule", (h, i)))

    # -- palm box faces, back-face culled, split into cells
    lo, hi = palm_box_root(hand)
    cam_in_root = -R_rc.T @ root2cam[:3, 3]
    faces = _box_faces(lo, hi)
    visible_faces = []
    cells_px = []
    for fi, (n, o, u, v) in enumerate(faces):
        centre = o + 0.5 * (u + v)
        if np.dot(n, cam_in_root - centre) <= 0:
            continue
        visible_faces.append(fi)
        lit = max(0.0, float(np.dot(R_rc @ n, light_cam)))
        colour = np.clip(glove * glove_shade(lit), 0, 255).tolist()
        nu = max(1, int(math.ceil(np.linalg.norm(u) / app.palm_cell_m)))
        nv = max(1, int(math.ceil(np.linalg.norm(v) / app.palm_cell_m)))
        eu, ev = _SEAM_M / np.linalg.norm(u), _SEAM_M / np.linalg.norm(v)
        iu, iv = (g.ravel() for g in np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij"))
        a0, a1 = iu / nu - eu, (iu + 1) / nu + eu
        b0, b1 = iv / nv - ev, (iv + 1) / nv + ev
        ca = np.stack([a0, a1, a1, a0], -1)[..., None]  # (cells, 4, 1)
        cb = np.stack([b0, b0, b1, b1], -1)[..., None]
        corners = o + ca * u + cb * v  # (cells, 4, 3) root
        cc = corners @ R_rc.T + root2cam[:3, 3]
        cpx = cam.project(cc)
        good = np.all(cc[..., 2] > _NEAR_M, axis=1) & np.all(np.abs(np.nan_to_num(cpx, nan=1e9)) < 1e5,
                                                             axis=(1, 2))
        depths = np.linalg.norm(cc.mean(axis=1), axis=-1).tolist()
        for k in np.flatnonzero(good).tolist():
            prims.append((depths[k], len(prims), "cell", (h, fi, colour, cpx[k])))
            cells_px.append(cpx[k])

    # -- palm markers
    for mid in marker_ids:
        pm = hand.marker(mid)
        m2c = root2cam @ pm.marker2root
        h2 = pm.side_m / 2
        local = np.array([[-h2, h2, 0], [h2, h2, 0], [h2, -h2, 0], [-h2, -h2, 0]])
        corners_cam = local @ m2c[:3, :3].T + m2c[:3, 3]
        markers["hand"][mid] = h
        markers["corners"][mid] = cam.project(corners_cam)
        normal = m2c[:3, 2]
        cos_view = float(np.dot(normal, -m2c[:3, 3]) / np.linalg.norm(m2c[:3, 3]))
        markers["angle"][mid] = math.degrees(math.acos(max(-1.0, min(1.0, cos_view))))
        markers["range"][mid] = float(np.linalg.norm(m2c[:3, 3]))
        facing = bool(cos_view > 0 and np.all(corners_cam[:, 2] > _NEAR_M))
        markers["facing"][mid] = facing
        if not facing:
            continue
        lit = max(0.0, float(np.dot(normal, light_cam)))
        md = _prepare_marker(mid, m2c, pm.side_m, cam, app, 0.55 + 0.45 * lit)
        if md is None:
            continue
        md.hand = h
        markers["face_px"][mid] = md.face_px
        # Host: the palm face the marker lies on (same normal, in its plane).
        z_root, o_root = pm.marker2root[:3, 2], pm.marker2root[:3, 3]
        for fi, (n, o, _u, _v) in enumerate(faces):
            if np.dot(n, z_root) > 0.99 and abs(np.dot(o_root - o, n)) < 1e-3:
                md.host = fi
                break
        if md.host >= 0:
            markers["hosted"].setdefault((h, md.host), []).append(md)
        if md.host < 0 or md.host not in visible_faces:
            prims.append((float(np.linalg.norm(m2c[:3, 3])), len(prims), "marker", md))

    cap_base = np.array([_bgr(ring_rgb[r]) if r >= 0 else glove for r in caps.ring])
    cap_factor = np.where(caps.ring[:, None] >= 0, 0.55 + 0.45 * lit_layers, glove_shade(lit_layers))
    return {
        "fx": _to_fixed(np.where(ok[:, None, None, None], outline_px, 0.0)),
        "colour": np.clip(cap_base[:, None, :] * cap_factor[..., None], 0, 255).tolist(),
        "label": (caps.label + offset).tolist(),
        "lo": np.nan_to_num(outline_px[:, 0].min(axis=1)),  # (n, 2) outline bounding boxes
        "hi": np.nan_to_num(outline_px[:, 0].max(axis=1)),
        "extent": [outline_px[ok, 0].reshape(-1, 2)] + cells_px,
        "ring_centers": cam.project(points_cam[:, POINT_RING]),
        "marker_ids": marker_ids,
        "min_visible": app.marker_min_visible_fraction,
    }


def render_hands(
    poses_world,
    cam: CameraModel,
    hands,
    background: np.ndarray,
    appearances=None,
    rng: np.random.Generator | int | None = None,
    noise_sigma: float = 2.0,
) -> RenderResult:
    """Render several gloves in one image: hand k (`hands[k]`, a HandModel) in pose
    `poses_world[k]` (26,) with look `appearances[k]` (None or a None entry: the hand's own,
    `GloveAppearance.from_hand`). One painter's pass over the capsules, palm cells and
    markers of all hands gives their mutual occlusion. The hands' palm-marker ids must differ.

    Labels: hand k's pixels carry its one-hand label + k * HAND_LABEL_STRIDE (`label_hand`,
    `label_part` split them), so hand 0's are the one-hand labels. The RenderResult's
    ring_* fields are hand 0's; `hands[k]` (HandRenderTruth) has every hand's; the marker
    dicts cover every hand's markers (ids are unique over the hands). With one hand the
    output equals `render`'s exactly.
    """
    poses = [np.asarray(p, dtype=float) for p in poses_world]
    hands = list(hands)
    if not hands or len(poses) != len(hands):
        raise ValueError(f"render_hands: expected one pose per hand, got {len(poses)} poses for "
                         f"{len(hands)} hands")
    apps = [None] * len(hands) if appearances is None else list(appearances)
    if len(apps) != len(hands):
        raise ValueError(f"render_hands: expected one appearance per hand, got {len(apps)}")
    if len(hands) * HAND_LABEL_STRIDE > np.iinfo(np.int16).max:
        raise ValueError(f"render_hands: at most {np.iinfo(np.int16).max // HAND_LABEL_STRIDE} hands")
    for pose in poses:
        if pose.shape != (26,):
            raise ValueError(f"pose_world: expected shape (26,), got {pose.shape}")
    if cam.cam2world is None:
        raise ValueError(f"camera {cam.cam_id!r} has no extrinsics (cam2world)")
    H_px, W_px = cam.height_px, cam.width_px
    if background.shape != (H_px, W_px, 3) or background.dtype != np.uint8:
        raise ValueError(f"background: expected ({H_px}, {W_px}, 3) uint8, got {background.shape} "
                         f"{background.dtype}")

    # Primitives: (depth, order, kind, payload); drawn in decreasing depth.
    prims: list[tuple[float, int, str, object]] = []
    markers: dict = {k: {} for k in ("hand", "corners", "angle", "range", "facing", "face_px", "hosted")}
    per_hand = []
    for h, (pose, hand, app) in enumerate(zip(poses, hands, apps, strict=True)):
        app = app if app is not None else GloveAppearance.from_hand(hand)
        per_hand.append(_hand_primitives(h, pose, cam, hand, app, prims, markers))
    host_markers: dict[tuple[int, int], list[_MarkerDraw]] = markers["hosted"]

    # -- draw far to near
    image = background.copy()
    labels = np.zeros((H_px, W_px), np.uint8 if len(hands) == 1 else np.int16)
    n_layers = len(_LAYERS)
    prims.sort(key=lambda p: (-p[0], p[1]))
    pending: list[tuple[_MarkerDraw, list[np.ndarray]]] = []  # host cells drawn consecutively

    def flush() -> None:
        for md, cells in pending:
            _composite_marker(image, labels, md, cells)
        pending.clear()

    def covers_pending(lo_px, hi_px) -> bool:
        return any(_box_overlaps(md, lo_px, hi_px) for md, _cells in pending)

    for _depth, _order, kind, payload in prims:
        if kind == "capsule":
            h, i = payload
            ph = per_hand[h]
            if pending and covers_pending(ph["lo"][i], ph["hi"][i]):
                flush()
            cap_fx, colour = ph["fx"][i], ph["colour"][i]
            for layer in range(n_layers):
                hull = cv2.convexHull(cap_fx[layer])
                cv2.fillConvexPoly(image, hull, colour[layer], cv2.LINE_AA, _SHIFT)
                if layer == 0:
                    cv2.fillConvexPoly(labels, hull, ph["label"][i], cv2.LINE_8, _SHIFT)
        elif kind == "cell":
            h, fi, colour, cpx = payload
            lo_px, hi_px = cpx.min(axis=0), cpx.max(axis=0)
            hosted = [md for md in host_markers.get((h, fi), ()) if _box_overlaps(md, lo_px, hi_px)]
            first = pending[0][0] if pending else None
            if first is not None and (first.hand, first.host) != (h, fi) and covers_pending(lo_px, hi_px):
                flush()
            pts = _to_fixed(cpx)
            cv2.fillConvexPoly(image, pts, colour, cv2.LINE_AA, _SHIFT)
            cv2.fillConvexPoly(labels, pts, LABEL_PALM + h * HAND_LABEL_STRIDE, cv2.LINE_8, _SHIFT)
            for md in hosted:  # composited once per run of consecutive host cells
                for entry in pending:
                    if entry[0] is md:
                        entry[1].append(cpx)
                        break
                else:
                    pending.append((md, [cpx]))
        else:
            flush()
            _composite_marker(image, labels, payload, None)
    flush()

    # -- ground truth from the final labels, inside the hands' bounding box
    extent = [e for ph in per_hand for e in ph["extent"]]
    extent = np.concatenate(extent) if extent else np.zeros((0, 2))
    if len(extent):
        bx0 = int(np.clip(np.floor(extent[:, 0].min()) - 2, 0, W_px))
        by0 = int(np.clip(np.floor(extent[:, 1].min()) - 2, 0, H_px))
        bx1 = int(np.clip(np.ceil(extent[:, 0].max()) + 3, 0, W_px))
        by1 = int(np.clip(np.ceil(extent[:, 1].max()) + 3, 0, H_px))
    else:
        bx0 = by0 = bx1 = by1 = 0
    roi_labels = labels[by0:by1, bx0:bx1]

    marker_visible: dict[int, bool] = {}
    marker_fraction: dict[int, float] = {}
    for h, ph in enumerate(per_hand):
        for mid in ph["marker_ids"]:
            lab = marker_label(mid) + h * HAND_LABEL_STRIDE
            frac = 0.0
            if mid in markers["face_px"]:
                area = abs(float(cv2.contourArea(markers["face_px"][mid].astype(np.float32))))
                if area > 0:
                    frac = min(float(np.count_nonzero(roi_labels == lab)) / area, 1.0)
            c = markers["corners"][mid]
            corners_seen = bool(np.all(np.isfinite(c)) and np.all((c >= 1) & (c <= (W_px - 2, H_px - 2))))
            if corners_seen:  # the 3x3 pixels around each corner (inside the white margin) unoccluded
                for x, y in np.round(c).astype(int):
                    if not np.all(labels[y - 1:y + 2, x - 1:x + 2] == lab):
                        corners_seen = False
                        break
            marker_fraction[mid] = frac
            marker_visible[mid] = (markers["facing"][mid] and corners_seen and frac >= ph["min_visible"])

    truths = []
    for h, (hand, ph) in enumerate(zip(hands, per_hand, strict=True)):
        ring_px = np.zeros(N_FINGERS, dtype=np.int64)
        ring_centroid = np.full((N_FINGERS, 2), np.nan)
        base = LABEL_RING_BASE + h * HAND_LABEL_STRIDE
        ring_mask = (roi_labels >= base) & (roi_labels < base + N_FINGERS)
        if np.any(ring_mask):
            ys, xs = np.nonzero(ring_mask)
            vals = roi_labels[ys, xs].astype(np.int64) - base
            ring_px[:] = np.bincount(vals, minlength=N_FINGERS)
            sx = np.bincount(vals, weights=xs, minlength=N_FINGERS)
            sy = np.bincount(vals, weights=ys, minlength=N_FINGERS)
            seen = ring_px > 0
            ring_centroid[seen, 0] = sx[seen] / ring_px[seen] + bx0
            ring_centroid[seen, 1] = sy[seen] / ring_px[seen] + by0
        truths.append(HandRenderTruth(h, hand.hand_id, hand.side, poses[h].copy(), tuple(ph["marker_ids"]),
                                      ph["ring_centers"], ring_px, ring_centroid))

    # -- sensor noise
    if noise_sigma > 0:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng or 0)
        image = _add_noise(image, float(noise_sigma), gen)

    t0 = truths[0]
    return RenderResult(
        image_bgr=image,
        labels=labels.astype(np.int16),
        marker_corners_px=markers["corners"],
        marker_visible=marker_visible,
        marker_visible_fraction=marker_fraction,
        marker_view_angle_deg=markers["angle"],
        ring_centers_px=t0.ring_centers_px,
        ring_visible_px=t0.ring_visible_px,
        ring_centroid_px=t0.ring_centroid_px,
        info={"marker_range_m": markers["range"]},
        hands=truths,
    )


# ----------------------------------------------------------------------------- JPEG


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """BGR uint8 image -> JPEG bytes (what the camera agent publishes)."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return img


def jpeg_roundtrip(image: np.ndarray, quality: int = 90) -> np.ndarray:
    """The image as a receiver of the published JPEG sees it."""
    return decode_jpeg(encode_jpeg(image, quality))


__all__ = [
    "HAND_LABEL_STRIDE", "LABEL_BACKGROUND", "LABEL_MARKER_BASE", "LABEL_PALM", "LABEL_RING_BASE",
    "GloveAppearance", "HandRenderTruth", "RenderResult", "Scene", "background_seed", "decode_jpeg",
    "encode_jpeg", "hand_labels", "jpeg_roundtrip", "label_hand", "label_part", "link_label",
    "make_background", "marker_label", "palm_box_root", "render", "render_hands", "ring_label",
]
