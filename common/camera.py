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
    def _distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted (..., 2) -> distorted (..., 2) normalized coordinates."""
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xy2 = 2.0 * x * y
        xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2
        return np.stack([xd, yd], axis=-1)

    def _distort_with_jacobian(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted coordinates (..., 2) and their Jacobian d(distorted)/d(xy) (..., 2, 2)."""
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dnum = k1 + r2 * (2.0 * k2 + r2 * 3.0 * k3)
        dden = k4 + r2 * (2.0 * k5 + r2 * 3.0 * k6)
        radial = num / den
        dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j10 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j11 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        J = np.stack([np.stack([j00, j01], -1), np.stack([j10, j11], -1)], -2)
        return np.stack([xd, yd], axis=-1), J

    # -- public API
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2); z <= 0 gives NaN.

        Same model as `cv2.projectPoints` with zero rvec/tvec.
        """
        p = check_shape("points_cam", points_cam, (3,))
        z = p[..., 2]
        front = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[..., :2] / np.where(front, z, np.nan)[..., None]
        d = self._distort(xy)
        u = self.K[0, 0] * d[..., 0] + self.K[0, 2]
        v = self.K[1, 1] * d[..., 1] + self.K[1, 2]
        return np.stack([u, v], axis=-1)

    def project_world(self, points_world: np.ndarray) -> np.ndarray:
        """World-frame points (..., 3) -> pixels (..., 2); needs `cam2world`."""
        return self.project(self.world_to_cam(points_world))

    def world_to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """World-frame points (..., 3) -> camera-frame points (..., 3); needs `cam2world`."""
        p = check_shape("points_world", points_world, (3,))
        T = self.world2cam
        return p @ T[:3, :3].T + T[:3, 3]

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted normalized coordinates (x/z, y/z) (..., 2).

        Like `cv2.undistortPoints` (no R, P) but converged to ~1e-15: fixed-point
        iterations, then Newton steps that are kept only where they reduce the residual.
        """
        px = check_shape("pixels", pixels, (2,))
        f = np.array([self.K[0, 0], self.K[1, 1]])
        c = np.array([self.K[0, 2], self.K[1, 2]])
        target = (px - c) / f
        if not np.any(self.dist):
            return target
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        xy = target.copy()
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # Fixed point, as OpenCV: xy = (target - tangential(xy)) / radial(xy).
            for _ in range(_FIXED_POINT_ITERS):
                x, y = xy[..., 0], xy[..., 1]
                r2 = x * x + y * y
                icdist = (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (
                    1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                )
                dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                xy = np.stack([(target[..., 0] - dx) * icdist, (target[..., 1] - dy) * icdist], -1)
            # Newton on distort(xy) - target = 0 with a closed-form 2x2 solve.
            d, J = self._distort_with_jacobian(xy)
            res = d - target
            err = np.einsum("...i,...i->...", res, res)
            for _ in range(_NEWTON_ITERS):
                if np.all(err < 1e-30):  # converged everywhere (NaN never passes)
                    break
                det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
                step_x = (J[..., 1, 1] * res[..., 0] - J[..., 0, 1] * res[..., 1]) / det
                step_y = (J[..., 0, 0] * res[..., 1] - J[..., 1, 0] * res[..., 0]) / det
                cand = xy - np.stack([step_x, step_y], -1)
                d_c, J_c = self._distort_with_jacobian(cand)
                res_c = d_c - target
                err_c = np.einsum("...i,...i->...", res_c, res_c)
                better = err_c < err  # False for NaN: keep the previous estimate
                xy = np.where(better[..., None], cand, xy)
                res = np.where(better[..., None], res_c, res)
                J = np.where(better[..., None, None], J_c, J)
                err = np.where(better, err_c, err)
        return xy

    def pixels_to_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> unit ray directions in the camera frame (..., 3)."""
        xy = self.undistort_pixels(pixels)
        rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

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
