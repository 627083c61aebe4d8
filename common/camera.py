"""Pinhole camera with OpenCV lens distortion: projection, undistortion and pixel rays.

Pure numpy, no I/O. Camera frame is OpenCV's: x right, y down, z forward (m).
Pixel coordinates are OpenCV's: the centre of the top-left pixel is (0, 0).
Distortion is OpenCV's rational + tangential model, coefficients in OpenCV order
`k1, k2, p1, p2[, k3[, k4, k5, k6]]`, stored padded with zeros to 8 values.
Every method takes any leading batch shape `...`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from common.geometry import check_shape, invert_transform
from common.kernel_loader import check_kernel_choice

DIST_LENGTHS = (0, 4, 5, 8)
RIGID_TOL = 1e-6

# Undistortion: fixed-point iterations (robust start) then Newton steps (fast convergence).
_FIXED_POINT_ITERS = 3
_NEWTON_ITERS = 6


def rigid_transform_problem(T: np.ndarray, tol: float = RIGID_TOL) -> str | None:
    """Why the 4x4 `T` is not a proper rigid transform, or None if it is.

    Checks finiteness, last row (0, 0, 0, 1), R^T R = I and det R = +1 within `tol`.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        return f"shape (4, 4), got {T.shape}"
    if not np.all(np.isfinite(T)):
        return "finite values"
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > tol:
        return f"last row [0, 0, 0, 1], got {T[3].tolist()}"
    R = T[:3, :3]
    ortho_err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho_err > tol:
        return f"an orthonormal rotation (max |R^T R - I| = {ortho_err:.3g} > {tol:g})"
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"a rotation with det +1 (det = {det:.6g})"
    return None


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float)  # own copy
    arr.setflags(write=False)
    return arr


def _horner(r2: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    """coeffs[0] + coeffs[1] r2 + coeffs[2] r2^2 + ... (Horner's scheme)."""
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = c + r2 * acc
    return acc


def _trimmed(coeffs: tuple[float, ...]) -> tuple[float, ...]:
    """Polynomial coefficients without the trailing zeros (at least one kept). Horner on the
    rest is exact for finite r2 (each dropped term would add a zero)."""
    n = len(coeffs)
    while n > 1 and coeffs[n - 1] == 0.0:
        n -= 1
    return coeffs[:n]


def _keep_better(better: np.ndarray, cand: tuple, current: tuple) -> tuple:
    """The candidate arrays where `better`, the current ones elsewhere."""
    if better.all():
        return cand
    return tuple(np.where(better, c, v) for c, v in zip(cand, current, strict=True))


@dataclass(frozen=True)
class _DistortionModel:
    """The OpenCV model as Python floats (cheaper than numpy scalars in per-call arithmetic).

    radial(r2) = num(r2) / den(r2), the polynomials in r2 without their zero high-order
    terms; a zero denominator part (den = 1) or tangential part is skipped (exact: it would
    divide by 1 or add 0)."""

    num: tuple[float, ...]  # 1, k1, k2, k3
    den: tuple[float, ...]  # 1, k4, k5, k6
    dnum: tuple[float, ...]  # d num / d r2: k1, 2 k2, 3 k3
    dden: tuple[float, ...]  # d den / d r2: k4, 2 k5, 3 k6
    p1: float
    p2: float

    @classmethod
    def from_dist(cls, dist: np.ndarray) -> _DistortionModel:
        k1, k2, p1, p2, k3, k4, k5, k6 = dist.tolist()
        return cls(_trimmed((1.0, k1, k2, k3)), _trimmed((1.0, k4, k5, k6)),
                   _trimmed((k1, 2.0 * k2, 3.0 * k3)), _trimmed((k4, 2.0 * k5, 3.0 * k6)), p1, p2)

    @property
    def rational(self) -> bool:
        return len(self.den) > 1

    @property
    def tangential(self) -> bool:
        return bool(self.p1 or self.p2)

    @property
    def identity(self) -> bool:
        return len(self.num) == 1 and not self.rational and not self.tangential

    def radial(self, r2: np.ndarray) -> np.ndarray:
        num = _horner(r2, self.num)
        return num / _horner(r2, self.den) if self.rational else num

    def inverse_radial(self, r2: np.ndarray) -> np.ndarray:
        """1 / radial(r2), computed as OpenCV's fixed point does."""
        num = _horner(r2, self.num)
        return _horner(r2, self.den) / num if self.rational else 1.0 / num

    def radial_slope(self, r2: np.ndarray, radial: np.ndarray) -> np.ndarray:
        """d radial / d r2, given radial(r2)."""
        slope = _horner(r2, self.dnum)
        if self.rational:
            slope = (slope - radial * _horner(r2, self.dden)) / _horner(r2, self.den)
        return slope


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One calibrated camera.

    `K` (3, 3) has no skew; `dist` (8,) is padded OpenCV order; `cam2world` (4, 4)
    maps camera-frame points into the world frame, or None if extrinsics are unknown.
    Arrays are stored as read-only copies. Equality is identity (arrays inside).
    """

    cam_id: str
    width_px: int
    height_px: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(8))
    cam2world: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.cam_id, str) or not self.cam_id:
            raise ValueError(f"cam_id: expected a non-empty string, got {self.cam_id!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))

        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
        if not np.all(np.isfinite(K)):
            raise ValueError("K: expected finite values")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K: expected fx > 0 and fy > 0, got {K[0, 0]}, {K[1, 1]}")
        if K[0, 1] != 0 or K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
            raise ValueError(f"K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        object.__setattr__(self, "K", _readonly(K))

        dist = np.asarray(self.dist, dtype=float)
        if dist.ndim != 1 or dist.shape[0] not in DIST_LENGTHS:
            raise ValueError(f"dist: expected 0, 4, 5 or 8 coefficients, got shape {dist.shape}")
        if not np.all(np.isfinite(dist)):
            raise ValueError("dist: expected finite values")
        object.__setattr__(self, "dist", _readonly(np.pad(dist, (0, 8 - dist.shape[0]))))

        if self.cam2world is not None:
            problem = rigid_transform_problem(self.cam2world)
            if problem is not None:
                raise ValueError(f"cam2world: expected {problem}")
            object.__setattr__(self, "cam2world", _readonly(self.cam2world))

    @classmethod
    def from_intrinsics(
        cls,
        cam_id: str,
        width_px: int,
        height_px: int,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        dist: tuple[float, ...] | np.ndarray = (),
        cam2world: np.ndarray | None = None,
    ) -> CameraModel:
        """Build from focal lengths and principal point (px); `dist` has 0, 4, 5 or 8 values."""
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=float)
        return cls(cam_id, width_px, height_px, K, np.asarray(dist, dtype=float), cam2world)

    # -- intrinsics shorthands (px)
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_extrinsics(self) -> bool:
        return self.cam2world is not None

    @cached_property
    def world2cam(self) -> np.ndarray:
        """Inverse of `cam2world`, (4, 4); ValueError if extrinsics are unknown."""
        if self.cam2world is None:
            raise ValueError(f"camera {self.cam_id!r} has no extrinsics (cam2world is None)")
        return _readonly(invert_transform(self.cam2world))

    # -- distortion in normalized image coordinates
    @cached_property
    def _model(self) -> _DistortionModel:
        return _DistortionModel.from_dist(self.dist)

    def _distortion(self, x: np.ndarray, y: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, ...]:
        """Undistorted normalized coordinates x, y (arrays of one shape) -> distorted (xd, yd);
        with `jacobian` also d(xd)/dx, d(xd)/dy = d(yd)/dx and d(yd)/dy."""
        m = self._model
        xx, yy = x * x, y * y
        r2 = xx + yy
        radial = m.radial(r2)
        if m.tangential:
            xy2 = 2.0 * x * y
            xd = x * radial + m.p1 * xy2 + m.p2 * (r2 + 2.0 * xx)
            yd = y * radial + m.p1 * (r2 + 2.0 * yy) + m.p2 * xy2
        else:
            xd, yd = x * radial, y * radial
        if not jacobian:
            return xd, yd
        slope = m.radial_slope(r2, radial)
        j00 = radial + 2.0 * xx * slope
        j01 = 2.0 * x * y * slope
        j11 = radial + 2.0 * yy * slope
        if m.tangential:
            p1, p2 = m.p1, m.p2
            j00 = j00 + (2.0 * p1 * y + 6.0 * p2 * x)
            j01 = j01 + (2.0 * p1 * x + 2.0 * p2 * y)
            j11 = j11 + (6.0 * p1 * y + 2.0 * p2 * x)
        return xd, yd, j00, j01, j11

    def _distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted (..., 2) -> distorted (..., 2) normalized coordinates."""
        return np.stack(self._distortion(xy[..., 0], xy[..., 1]), axis=-1)

    def _distort_with_jacobian(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted coordinates (..., 2) and their Jacobian d(distorted)/d(xy) (..., 2, 2)."""
        xd, yd, j00, j01, j11 = self._distortion(xy[..., 0], xy[..., 1], jacobian=True)
        J = np.stack([np.stack([j00, j01], -1), np.stack([j01, j11], -1)], -2)
        return np.stack([xd, yd], axis=-1), J

    # -- public API
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2); z <= 0 gives NaN.

        Same model as `cv2.projectPoints` with zero rvec/tvec.
        """
        p = check_shape("points_cam", points_cam, (3,))
        z = p[..., 2]
        z_front = np.where(z > 0, z, np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            xd, yd = self._distortion(p[..., 0] / z_front, p[..., 1] / z_front)
        out = np.empty(p.shape[:-1] + (2,))
        out[..., 0] = self.K[0, 0] * xd + self.K[0, 2]
        out[..., 1] = self.K[1, 1] * yd + self.K[1, 2]
        return out

    def project_world(self, points_world: np.ndarray) -> np.ndarray:
        """World-frame points (..., 3) -> pixels (..., 2); needs `cam2world`."""
        return self.project(self.world_to_cam(points_world))

    def world_to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """World-frame points (..., 3) -> camera-frame points (..., 3); needs `cam2world`."""
        p = check_shape("points_world", points_world, (3,))
        T = self.world2cam
        return p @ T[:3, :3].T + T[:3, 3]

    def _undistort_xy(self, pixels: np.ndarray, kernel: str = "auto") -> tuple[np.ndarray, np.ndarray]:
        """`undistort_pixels` as separate x and y arrays (...). kernel="auto": the compiled
        loop of common/camera_kernel.py when numba is there (the same to rounding)."""
        px = check_shape("pixels", pixels, (2,))
        m = self._model
        if not m.identity and kernel == "auto":
            from common import camera_kernel

            compiled = camera_kernel._load()
            if compiled is not None:
                return camera_kernel.undistort(compiled, self, px, _FIXED_POINT_ITERS, _NEWTON_ITERS)
        else:
            check_kernel_choice(kernel)
        tx = (px[..., 0] - self.K[0, 2]) / self.K[0, 0]  # the distorted target
        ty = (px[..., 1] - self.K[1, 2]) / self.K[1, 1]
        if m.identity:
            return tx, ty
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if not m.tangential:
                return self._undistort_radial(tx, ty)
            # Fixed point, as OpenCV: xy = (target - tangential(xy)) / radial(xy).
            x, y = tx, ty
            for _ in range(_FIXED_POINT_ITERS):
                r2 = x * x + y * y
                icdist = m.inverse_radial(r2)
                dx = 2.0 * m.p1 * x * y + m.p2 * (r2 + 2.0 * x * x)
                dy = m.p1 * (r2 + 2.0 * y * y) + 2.0 * m.p2 * x * y
                x, y = (tx - dx) * icdist, (ty - dy) * icdist
            # Newton on distort(xy) - target = 0 with a closed-form 2x2 solve.
            xd, yd = self._distortion(x, y)
            rx, ry = xd - tx, yd - ty
            err = rx * rx + ry * ry
            for _ in range(_NEWTON_ITERS):
                if not (err >= 1e-30).any():  # converged everywhere (NaN cannot improve)
                    break
                _, _, j00, j01, j11 = self._distortion(x, y, jacobian=True)
                det = j00 * j11 - j01 * j01
                cand_x = x - (j11 * rx - j01 * ry) / det
                cand_y = y - (j00 * ry - j01 * rx) / det
                xd, yd = self._distortion(cand_x, cand_y)
                cand_rx, cand_ry = xd - tx, yd - ty
                cand_err = cand_rx * cand_rx + cand_ry * cand_ry
                # Keep the step only where it reduces the residual (False for NaN).
                x, y, rx, ry, err = _keep_better(cand_err < err, (cand_x, cand_y, cand_rx, cand_ry, cand_err),
                                                 (x, y, rx, ry, err))
        return x, y

    def _undistort_radial(self, tx: np.ndarray, ty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_undistort_xy` without tangential distortion: a point only moves along its ray from
        the centre, so (x, y) = s (tx, ty), with the scale s solving s radial(s^2 |t|^2) = 1.
        The same iterations as the 2-D case, on s."""
        m = self._model
        t2 = tx * tx + ty * ty
        s = 1.0
        for _ in range(_FIXED_POINT_ITERS):  # s = 1 / radial(xy)
            s = m.inverse_radial(t2 * (s * s))
        r2 = t2 * (s * s)
        radial = m.radial(r2)
        miss = s * radial - 1.0  # the distorted point misses the target by miss * |t|
        err = miss * miss * t2
        for _ in range(_NEWTON_ITERS):
            if not (err >= 1e-30).any():  # converged everywhere (NaN cannot improve)
                break
            cand_s = s - miss / (radial + 2.0 * r2 * m.radial_slope(r2, radial))
            cand_r2 = t2 * (cand_s * cand_s)
            cand_radial = m.radial(cand_r2)
            cand_miss = cand_s * cand_radial - 1.0
            cand_err = cand_miss * cand_miss * t2
            s, r2, radial, miss, err = _keep_better(cand_err < err, (cand_s, cand_r2, cand_radial, cand_miss,
                                                                     cand_err), (s, r2, radial, miss, err))
        return tx * s, ty * s

    def undistort_pixels(self, pixels: np.ndarray, kernel: str = "auto") -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted normalized coordinates (x/z, y/z) (..., 2).

        Like `cv2.undistortPoints` (no R, P) but converged to ~1e-15: fixed-point
        iterations, then Newton steps that are kept only where they reduce the residual.
        `kernel`: "auto" (compiled when numba is there) or "numpy" (the reference).
        """
        return np.stack(self._undistort_xy(pixels, kernel), axis=-1)

    def pixels_to_rays(self, pixels: np.ndarray, kernel: str = "auto") -> np.ndarray:
        """Distorted pixels (..., 2) -> unit ray directions in the camera frame (..., 3)."""
        x, y = self._undistort_xy(pixels, kernel)
        norm = np.sqrt(x * x + y * y + 1.0)
        rays = np.empty(x.shape + (3,))
        rays[..., 0], rays[..., 1], rays[..., 2] = x / norm, y / norm, 1.0 / norm
        return rays

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Pixels (..., 2) -> bool mask (...): inside the image, `margin_px` from the border.

        The image spans [-0.5, width_px - 0.5) x [-0.5, height_px - 0.5); NaN is outside.
        """
        px = check_shape("pixels", pixels, (2,))
        u, v = px[..., 0], px[..., 1]
        lo = -0.5 + margin_px
        return (
            (u >= lo)
            & (u < self.width_px - 0.5 - margin_px)
            & (v >= lo)
            & (v < self.height_px - 0.5 - margin_px)
        )
