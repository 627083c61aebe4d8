"""A ChArUco calibration board: its definition, detection, and a simulated rendering.

Board frame (OpenCV's CharucoBoard convention): origin at the top-left outer corner of the
chessboard, x to the right along the squares_x columns, y down along the rows, z into the
board (away from a camera that sees the printed side). Metres.

The default board is 9 x 6 squares of 30 mm with 22 mm markers from DICT_5X5_100, so its
ids cannot be confused with the glove's palm markers (ids 0 / 1 of DICT_4X4_50).

The renderer maps every (supersampled) output pixel back through the lens model
(`cv2.undistortPointsIter`, converged) to a ray, intersects the ray with the board plane
and samples the printed texture there: distortion is exact across the whole board, not a
homography. The board is one-sided: seen from behind it is a plain grey card.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from common.camera import CameraModel
from common.geometry import invert_transform

DICTIONARIES = {
    "DICT_4X4_100": cv2.aruco.DICT_4X4_100,
    "DICT_5X5_100": cv2.aruco.DICT_5X5_100,
    "DICT_5X5_250": cv2.aruco.DICT_5X5_250,
    "DICT_6X6_100": cv2.aruco.DICT_6X6_100,
}


class CalibrationError(RuntimeError):
    """A calibration input problem a user can act on (no board, too few views, ...)."""


@dataclass(frozen=True)
class BoardSpec:
    squares_x: int = 9
    squares_y: int = 6
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"
    margin_m: float = 0.013  # white paper around the chessboard (296 x 206 mm: fits A4)

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"board: need at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"board: need 0 < marker_m < square_m, got {self.marker_m}, {self.square_m}")
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"board: dictionary {self.dictionary!r} not in {sorted(DICTIONARIES)}")

    @cached_property
    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    @cached_property
    def corners_board(self) -> np.ndarray:
        """(N, 3) inner chessboard corners in the board frame, ChArUco id order."""
        c = np.asarray(self.board.getChessboardCorners(), dtype=float).reshape(-1, 3)
        c.setflags(write=False)
        return c

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @cached_property
    def detector(self) -> cv2.aruco.CharucoDetector:
        cp = cv2.aruco.CharucoParameters()
        dp = cv2.aruco.DetectorParameters()
        dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        return cv2.aruco.CharucoDetector(self.board, cp, dp)

    def texture(self, px_per_square: int = 100) -> tuple[np.ndarray, float, int]:
        """Printed board (grey uint8) with its white margin, metres per texel, margin texels."""
        return _texture(self, px_per_square)


_TEXTURES: dict[tuple, tuple[np.ndarray, float, int]] = {}


def _texture(spec: BoardSpec, px_per_square: int) -> tuple[np.ndarray, float, int]:
    key = (spec, px_per_square)
    if key not in _TEXTURES:
        w, h = spec.squares_x * px_per_square, spec.squares_y * px_per_square
        img = spec.board.generateImage((w, h), marginSize=0, borderBits=1)
        m_per_px = spec.square_m / px_per_square
        margin = int(round(spec.margin_m / m_per_px))
        img = cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        img.setflags(write=False)
        _TEXTURES[key] = (img, m_per_px, margin)
    return _TEXTURES[key]


@dataclass
class Detection:
    """ChArUco corners found in one image."""

    ids: np.ndarray  # (n,) int corner ids
    corners_px: np.ndarray  # (n, 2)
    n_markers: int

    def __len__(self) -> int:
        return len(self.ids)


def detect_board(image: np.ndarray, spec: BoardSpec) -> Detection:
    """Detect the ChArUco corners of `spec` in a BGR or grey image (possibly none)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ch_corners, ch_ids, m_corners, m_ids = spec.detector.detectBoard(grey)
    n_markers = 0 if m_ids is None else len(m_ids)
    if ch_ids is None or len(ch_ids) == 0:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), n_markers)
    # CharucoDetector's corners carry a systematic offset of about +0.5 px in x and y
    # (measured on rendered boards); a plain cornerSubPix from them converges to the saddle.
    # The window stays inside the two white squares' quiet zone (the markers' edges would
    # bias it): half-size about 0.12 of the local square size in px.
    ids = np.asarray(ch_ids, int).ravel()
    pts = np.asarray(ch_corners, np.float32).reshape(-1, 2)
    refined = pts.copy()
    if len(pts) >= 2:
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        square_px = d.min(axis=1)
    else:
        square_px = np.full(len(pts), 20.0)
    quiet = 0.5 * (spec.square_m - spec.marker_m) / spec.square_m
    half = np.clip(np.floor(quiet * 0.9 * square_px), 2, 8).astype(int)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    for h in np.unique(half):
        sel = half == h
        refined[sel] = cv2.cornerSubPix(grey, pts[sel].reshape(-1, 1, 2).copy(), (int(h), int(h)), (-1, -1),
                                        crit).reshape(-1, 2)
    return Detection(ids, refined.astype(float), n_markers)


@dataclass
class BoardRender:
    image_bgr: np.ndarray
    corners_px: np.ndarray  # (N, 2) true projected corners (NaN behind the camera), all ids
    corner_visible: np.ndarray  # (N,) bool: in front, inside the image, printed side facing
    facing: bool


def board_outline_board(spec: BoardSpec, n: int = 12) -> np.ndarray:
    """Points along the outer edge of the paper (with margin), board frame, (4 n, 3)."""
    w, h = spec.size_m
    m = spec.margin_m
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    x0, x1, y0, y1 = -m, w + m, -m, h + m
    edges = [
        np.stack([x0 + (x1 - x0) * t, np.full(n, y0)], -1),
        np.stack([np.full(n, x1), y0 + (y1 - y0) * t], -1),
        np.stack([x1 - (x1 - x0) * t, np.full(n, y1)], -1),
        np.stack([np.full(n, x0), y1 - (y1 - y0) * t], -1),
    ]
    xy = np.concatenate(edges)
    return np.concatenate([xy, np.zeros((len(xy), 1))], -1)


def _to_cam(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def render_board(
    spec: BoardSpec,
    cam: CameraModel,
    board2cam: np.ndarray | None = None,
    *,
    board2world: np.ndarray | None = None,
    background: np.ndarray | None = None,
    noise_grey: float = 2.0,
    supersample: int = 3,
    px_per_square: int = 100,
    rng: np.random.Generator | None = None,
    shade: float = 1.0,
) -> BoardRender:
    """Render the board seen by `cam` at `board2cam` (or `board2world` with cam.cam2world).

    `background`: (H, W, 3) uint8 (e.g. `make_background`) or None for plain grey.
    `noise_grey`: Gaussian sensor noise, sigma in grey levels.
    """
    if board2cam is None:
        if board2world is None:
            raise ValueError("render_board: give board2cam or board2world")
        board2cam = cam.world2cam @ board2world
    board2cam = np.asarray(board2cam, float)
    rng = np.random.default_rng(0) if rng is None else rng
    W, H = cam.width_px, cam.height_px
    if background is None:
        image = np.full((H, W, 3), 110, np.uint8)
    else:
        if background.shape[:2] != (H, W):
            raise ValueError(f"background: expected {(H, W)}, got {background.shape[:2]}")
        image = background.copy()

    R, t = board2cam[:3, :3], board2cam[:3, 3]
    normal = R[:, 2]  # board +z (into the board) in camera coordinates
    facing = bool(np.dot(normal, t) > 0)  # camera on the printed side
    corners_cam = _to_cam(board2cam, spec.corners_board)
    corners_px = cam.project(corners_cam)
    vis = cam.in_image(corners_px, margin_px=2.0) & (corners_cam[:, 2] > 0) & facing

    outline = _to_cam(board2cam, board_outline_board(spec))
    if np.all(outline[:, 2] > 0.02):
        o_px = cam.project(outline)
        x0 = max(int(math.floor(np.nanmin(o_px[:, 0]))) - 2, 0)
        y0 = max(int(math.floor(np.nanmin(o_px[:, 1]))) - 2, 0)
        x1 = min(int(math.ceil(np.nanmax(o_px[:, 0]))) + 3, W)
        y1 = min(int(math.ceil(np.nanmax(o_px[:, 1]))) + 3, H)
    else:  # board crosses the camera plane: trace the whole image
        x0, y0, x1, y1 = 0, 0, W, H
    if not facing and np.all(outline[:, 2] > 0.02):  # the back: a plain grey card
        poly = np.round(cam.project(outline) * 16).astype(np.int32)
        cv2.fillPoly(image, [poly], (150, 150, 150), cv2.LINE_AA, 4)
    elif x1 > x0 and y1 > y0:
        tex, m_per_px, margin = spec.texture(px_per_square)
        draw_planar(image, cam, R, t, tex, m_per_px, margin, (x0, y0, x1, y1), supersample, shade)
    if noise_grey > 0:
        noisy = image.astype(np.float32) + rng.normal(0.0, noise_grey, image.shape).astype(np.float32)
        image = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
    return BoardRender(image, corners_px, vis, facing)


def draw_planar(image: np.ndarray, cam: CameraModel, R: np.ndarray, t: np.ndarray, tex: np.ndarray,
                m_per_px: float, margin: int, roi: tuple[int, int, int, int], S: int = 3,
                shade: float = 1.0) -> None:
    """Composite the grey texture `tex` lying in a plane into `image` (in place), ROI only.

    Plane frame (R, t: plane2cam): x right along texture columns, y down along rows, z into
    the plane; texel (a, b) centre at ((a + 0.5 - margin) m_per_px, (b + 0.5 - margin) m_per_px).
    """
    x0, y0, x1, y1 = roi
    # Texture coordinates at the ROI's pixel centres, then bilinearly resized to the
    # supersampled grid: cv2.resize samples at (k + 0.5) / S - 0.5, exactly the subpixel
    # centres, and the map is smooth (homography x lens), so this costs ~1e-4 px.
    us = np.arange(x0, x1, dtype=float)
    vs = np.arange(y0, y1, dtype=float)
    uu, vv = np.meshgrid(us, vs)
    pix = np.stack([uu.ravel(), vv.ravel()], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
    xy = cv2.undistortPointsIter(pix, cam.K, cam.dist, None, None, crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], -1)
    n = R[:, 2]
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.dot(n, t) / denom
    hit = np.isfinite(s) & (s > 0)
    pts = rays * np.where(hit, s, np.nan)[:, None]
    local = (pts - t) @ R  # board frame
    a = local[:, 0] / m_per_px + margin - 0.5
    b = local[:, 1] / m_per_px + margin - 0.5
    shape = uu.shape
    size_s = (S * (x1 - x0), S * (y1 - y0))
    map_x = cv2.resize(np.where(hit, a, -1e6).reshape(shape).astype(np.float32), size_s,
                       interpolation=cv2.INTER_LINEAR)
    map_y = cv2.resize(np.where(hit, b, -1e6).reshape(shape).astype(np.float32), size_s,
                       interpolation=cv2.INTER_LINEAR)
    src = np.dstack([tex, np.full_like(tex, 255)])
    warped = cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=(0, 0, 0, 0))
    small = cv2.resize(warped, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
    alpha = small[..., 1] / 255.0
    grey = small[..., 0] / np.maximum(small[..., 1], 1e-3)  # un-premultiplied, 0..1
    ink, paper = 25.0 * shade, 230.0 * shade
    colour = ink + (paper - ink) * grey
    roi_img = image[y0:y1, x0:x1].astype(np.float32)
    a3 = alpha[..., None]
    image[y0:y1, x0:x1] = np.clip(roi_img * (1 - a3) + colour[..., None] * a3 + 0.5, 0, 255).astype(np.uint8)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """cam2world of a camera at `eye` looking at `target` (OpenCV axes, image y along -up)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def board_centre_transform(spec: BoardSpec) -> np.ndarray:
    """board2centre: shifts the board frame so its origin is the chessboard centre."""
    T = np.eye(4)
    w, h = spec.size_m
    T[:3, 3] = (-w / 2, -h / 2, 0.0)
    return T


def random_intrinsics_views(spec: BoardSpec, cam: CameraModel, n: int, seed: int = 0,
                            min_visible: float = 1.0, dist_m: tuple[float, float] = (0.22, 0.45),
                            max_tilt_rad: float = 0.8) -> list[np.ndarray]:
    """`n` varied board2cam poses (tilts up to ~45 deg, 0.3..0.7 m, spread over the image)
    with at least `min_visible` of the corners inside the image."""
    rng = np.random.default_rng(seed)
    views: list[np.ndarray] = []
    centre = board_centre_transform(spec)
    tries = 0
    while len(views) < n:
        tries += 1
        if tries > 200 * n:
            raise RuntimeError("could not place enough board views in the image")
        dist = rng.uniform(dist_m[0], dist_m[1])
        u = rng.uniform(0.15, 0.85) * cam.width_px
        v = rng.uniform(0.15, 0.85) * cam.height_px
        ray = cam.pixels_to_rays(np.array([u, v]))
        pos = ray / ray[2] * dist
        # Board faces the camera (board z away from the camera), tilted.
        # Strong tilts (perspective separates focal length from distance): magnitude
        # 0.5..1 x max_tilt_rad about a random in-plane axis.
        mag = rng.uniform(0.5, 1.0) * max_tilt_rad
        phi = rng.uniform(0, 2 * np.pi)
        tilt = mag * np.array([np.cos(phi), np.sin(phi)])
        roll = rng.uniform(-0.5, 0.5)
        from common.geometry import rot_x, rot_y, rot_z

        R = rot_z(roll) @ rot_x(tilt[0]) @ rot_y(tilt[1])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos
        board2cam = T @ centre
        c = _to_cam(board2cam, spec.corners_board)
        px = cam.project(c)
        frac = float(np.mean(cam.in_image(px, margin_px=8.0) & (c[:, 2] > 0)))
        if frac >= min_visible and np.dot(board2cam[:3, 2], board2cam[:3, 3]) > 0:
            views.append(board2cam)
    return views


def world_to_board(board2world: np.ndarray) -> np.ndarray:
    return invert_transform(board2world)
