"""Batched rigid-body geometry on numpy arrays: rotations and 4x4 homogeneous transforms.

Conventions: a transform named `a2b` maps points from frame a into frame b
(`p_b = a2b @ p_a`). Rotation vectors are axis * angle (rad). Quaternions are
scalar-last `quat_xyzw`, as ROS and Foxglove use. Every function takes any leading
batch shape `...`.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def check_shape(name: str, arr: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    """Return `arr` as float64, raising ValueError unless its trailing shape is `tail`."""
    arr = np.asarray(arr, dtype=float)
    if arr.ndim < len(tail) or arr.shape[arr.ndim - len(tail):] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {arr.shape}")
    return arr


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices, shape (..., 3) -> (..., 3, 3)."""
    v = check_shape("v", v, (3,))
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, shape (..., 3) -> (..., 3, 3)."""
    rotvec = check_shape("rotvec", rotvec, (3,))
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    k = skew(rotvec)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar last, w >= 0."""
    R = check_shape("R", R, (3, 3))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate formulas; pick the numerically largest pivot per element.
    qw = np.sqrt(np.maximum(0.0, 1.0 + m00 + m11 + m22)) / 2
    qx = np.sqrt(np.maximum(0.0, 1.0 + m00 - m11 - m22)) / 2
    qy = np.sqrt(np.maximum(0.0, 1.0 - m00 + m11 - m22)) / 2
    qz = np.sqrt(np.maximum(0.0, 1.0 - m00 - m11 + m22)) / 2
    pivot = np.argmax(np.stack([qw, qx, qy, qz], -1), axis=-1)
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s21, s02, s10 = R[..., 2, 1] + R[..., 1, 2], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        cands = np.stack(
            [
                np.stack([d21 / (4 * qw), d02 / (4 * qw), d10 / (4 * qw), qw], -1),
                np.stack([qx, s10 / (4 * qx), s02 / (4 * qx), d21 / (4 * qx)], -1),
                np.stack([s10 / (4 * qy), qy, s21 / (4 * qy), d02 / (4 * qy)], -1),
                np.stack([s02 / (4 * qz), s21 / (4 * qz), qz, d10 / (4 * qz)], -1),
            ],
            -2,
        )
    q = np.take_along_axis(cands, pivot[..., None, None], axis=-2)[..., 0, :]
    q = np.where(q[..., 3:4] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), scalar last, to rotation matrices (..., 3, 3)."""
    q = check_shape("q", q, (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi]."""
    q = matrix_to_quat_xyzw(R)
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s < 1e-12, 2.0, angle / np.maximum(s, _EPS))
    return q[..., :3] * scale[..., None]


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of the relative rotation R_a^T R_b, shape (..., 3, 3) x2 -> (...)."""
    R_a = check_shape("R_a", R_a, (3, 3))
    R_b = check_shape("R_b", R_b, (3, 3))
    tr = np.einsum("...ji,...ji->...", R_a, R_b)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> homogeneous (..., 4, 4)."""
    R = check_shape("R", R, (3, 3))
    t = check_shape("t", t, (3,))
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    T = check_shape("T", T, (4, 4))
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply transforms (..., 4, 4) to points (..., N, 3); batch shapes broadcast."""
    T = check_shape("T", T, (4, 4))
    points = check_shape("points", points, (3,))
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], points) + T[..., None, :3, 3]


def pose_to_transform(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) and translation (..., 3) -> (..., 4, 4)."""
    return make_transform(rotvec_to_matrix(rotvec), t)


def rot_x(angle_rad: np.ndarray) -> np.ndarray:
    """Rotations about x, shape (...) -> (..., 3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(angle_rad: np.ndarray) -> np.ndarray:
    """Rotations about y, shape (...) -> (..., 3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """Rotations about z, shape (...) -> (..., 3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
