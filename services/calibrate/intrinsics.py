"""Intrinsic calibration from ChArUco views: detect, cv2.calibrateCamera, reject, recalibrate."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.camera import CameraModel
from services.calibrate.board import BoardSpec, CalibrationError, Detection, detect_board

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class IntrinsicsResult:
    camera: CameraModel
    rms_px: float  # over the kept views
    view_names: list[str]
    view_rms_px: np.ndarray  # (n_views,) per view, NaN for views never used
    kept: np.ndarray  # (n_views,) bool
    reasons: dict[str, str] = field(default_factory=dict)  # rejected view -> why
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)

    def report(self) -> str:
        c = self.camera
        lines = [
            f"camera {c.cam_id}: {c.width_px}x{c.height_px}",
            f"  fx = {c.fx:.3f}  fy = {c.fy:.3f}  cx = {c.cx:.3f}  cy = {c.cy:.3f} px",
            "  dist (k1 k2 p1 p2 k3) = " + " ".join(f"{v:+.5f}" for v in c.dist[:5]),
            f"  RMS reprojection error {self.rms_px:.3f} px over {int(self.kept.sum())} of "
            f"{len(self.kept)} views",
            "  per view:",
        ]
        for name, e, k in zip(self.view_names, self.view_rms_px, self.kept, strict=True):
            tag = "" if k else f"  REJECTED: {self.reasons.get(name, '')}"
            err = "   -  " if not np.isfinite(e) else f"{e:6.3f}"
            lines.append(f"    {name:<24} {err} px{tag}")
        return "\n".join(lines)


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"image folder {str(folder)!r} does not exist or is not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {str(folder)!r}")
    return files


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CalibrationError(f"cannot read image {str(path)!r}")
    return img


def detect_all(images, spec: BoardSpec, names: list[str] | None = None, progress: bool = True
               ) -> tuple[list[str], list[Detection], tuple[int, int]]:
    """Detect the board in every image (arrays or paths); returns names, detections, (w, h)."""
    names_out: list[str] = []
    dets: list[Detection] = []
    size: tuple[int, int] | None = None
    for i, im in enumerate(tqdm(images, desc="detect board", unit="img", disable=not progress)):
        name = names[i] if names is not None else (im.name if isinstance(im, Path) else f"view{i:03d}")
        img = read_image(im) if isinstance(im, Path) else im
        wh = (img.shape[1], img.shape[0])
        if size is None:
            size = wh
        elif wh != size:
            raise CalibrationError(f"image {name}: size {wh[0]}x{wh[1]}, "
                                   f"the first image is {size[0]}x{size[1]}")
        names_out.append(name)
        dets.append(detect_board(img, spec))
    if size is None:
        raise CalibrationError("no images given")
    return names_out, dets, size


def _view_rms(obj, img, rvec, tvec, K, dist) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


def calibrate_intrinsics(
    names: list[str],
    detections: list[Detection],
    size: tuple[int, int],
    spec: BoardSpec,
    cam_id: str = "cam0",
    min_corners: int = 8,
    reject_k: float = 3.0,
    min_views: int = 4,
    n_dist: int = 5,
    cam2world: np.ndarray | None = None,
) -> IntrinsicsResult:
    """cv2.calibrateCamera (k1 k2 p1 p2 k3) on views with >= `min_corners` corners; views
    whose RMS error exceeds `reject_k` x the median are rejected and the rest recalibrated."""
    n = len(names)
    reasons: dict[str, str] = {}
    usable = np.zeros(n, bool)
    for i, d in enumerate(detections):
        if len(d) < min_corners:
            reasons[names[i]] = (f"{len(d)} corners < {min_corners}" if len(d) else
                                 f"no board found ({d.n_markers} markers)")
        else:
            usable[i] = True
    if usable.sum() < min_views:
        found = int(sum(len(d) > 0 for d in detections))
        raise CalibrationError(
            f"camera {cam_id}: only {int(usable.sum())} usable views (board found in {found} of {n} images, "
            f"need {min_views} with >= {min_corners} corners); check the board definition "
            f"({spec.squares_x}x{spec.squares_y} squares, {spec.dictionary})")
    w, h = size
    flags = 0 if n_dist == 5 else (cv2.CALIB_RATIONAL_MODEL if n_dist == 8 else cv2.CALIB_FIX_K3)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)

    def run(sel: np.ndarray):
        idx = np.flatnonzero(sel)
        obj = [spec.corners_board[detections[i].ids].astype(np.float32) for i in idx]
        img = [detections[i].corners_px.astype(np.float32).reshape(-1, 1, 2) for i in idx]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (w, h), None, None, flags=flags,
                                                         criteria=crit)
        errs = np.full(n, np.nan)
        for j, i in enumerate(idx):
            errs[i] = _view_rms(obj[j], img[j], rvecs[j], tvecs[j], K, dist)
        return rms, K, dist.ravel(), rvecs, tvecs, errs

    kept = usable.copy()
    for _ in range(3):
        rms, K, dist, rvecs, tvecs, errs = run(kept)
        med = float(np.nanmedian(errs[kept]))
        bad = kept & (errs > reject_k * med)
        if not bad.any() or kept.sum() - bad.sum() < min_views:
            break
        for i in np.flatnonzero(bad):
            reasons[names[i]] = f"error {errs[i]:.3f} px > {reject_k:g} x median {med:.3f} px"
        kept &= ~bad
    # Report rejected views' errors under the final model too (via their own PnP pose).
    for i in np.flatnonzero(usable & ~kept):
        obj = spec.corners_board[detections[i].ids].astype(np.float32)
        img = detections[i].corners_px.astype(np.float32)
        ok, rv, tv = cv2.solvePnP(obj, img, K, dist)
        if ok:
            errs[i] = _view_rms(obj, img, rv, tv, K, dist)
    dist8 = np.zeros(8)
    dist8[: len(dist)] = dist[:8]
    cam = CameraModel(cam_id, w, h, np.array([[K[0, 0], 0, K[0, 2]], [0, K[1, 1], K[1, 2]], [0, 0, 1.0]]),
                      dist8, cam2world)
    return IntrinsicsResult(cam, float(rms), list(names), errs, kept, reasons, list(rvecs), list(tvecs))
