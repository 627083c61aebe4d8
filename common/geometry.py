"""Batched rigid-body geometry on numpy arrays: rotations and 4x4 homogeneous transforms.

Conventions: a transform named `a2b` maps points from frame a into frame b
(`p_b = a2b @ p_a`). Rotation vectors are axis * angle (rad). Quaternions are
scalar-last `quat_xyzw`, as ROS and Foxglove use. Every function takes any leading
batch shape `...`.
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-12
_EYE3 = np.eye(3)


def check_shape(name: str, arr: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    """Return `arr` as float64, raising ValueError unless its trailing shape is `tail`."""
    arr = np.asarray(arr, dtype=float)
    if arr.ndim < len(tail) or arr.shape[arr.ndim - len(tail):] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {arr.shape}")
    return arr


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices, shape (..., 3) -> (..., 3, 3)."""
    v = check_shape("v", v, (3,))
    neg = -v
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = neg[..., 2], v[..., 1], neg[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], neg[..., 1], v[..., 0]
    return out


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, shape (..., 3) -> (..., 3, 3)."""
    rotvec = check_shape("rotvec", rotvec, (3,))
    if rotvec.shape == (3,):
        single = _rotvec_to_matrix_single(*rotvec.tolist())
        if single is not None:
            return single
    theta2 = np.add.reduce(rotvec * rotvec, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    k = skew(rotvec)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    return _EYE3 + a * k + b * (k @ k)


# Single rotations on Python floats: numpy's per-call overhead, not arithmetic, dominates a
# 3x3 problem. Same formulas as the batched code; None where that code must handle it.
def _rotvec_to_matrix_single(x: float, y: float, z: float) -> np.ndarray | None:
    """rotvec_to_matrix of one finite rotation vector; None if not finite."""
    theta2 = x * x + y * y + z * z
    if not math.isfinite(theta2):
        return None
    theta = math.sqrt(theta2)
    if theta < 1e-8:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    # R = I + a K + b K^2, K = [v]_x, K^2 = v v^T - |v|^2 I.
    return np.array(
        [
            [1.0 + b * (-z * z - y * y), -a * z + b * (y * x), a * y + b * (z * x)],
            [a * z + b * (x * y), 1.0 + b * (-z * z - x * x), -a * x + b * (z * y)],
            [-a * y + b * (x * z), a * x + b * (y * z), 1.0 + b * (-y * y - x * x)],
        ]
    )


def _matrix_to_quat_single(m: list[float]) -> tuple[float, float, float, float] | None:
    """matrix_to_quat_xyzw of one rotation (row-major, 9 values); None if not finite or
    degenerate (no positive pivot)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    pivots = (1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22)
    best = max(range(4), key=pivots.__getitem__)  # first of equals, as np.argmax
    if not math.isfinite(sum(m)) or pivots[best] <= 0.0:
        return None
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    s21, s02, s10 = m21 + m12, m02 + m20, m10 + m01
    p = math.sqrt(pivots[best]) / 2
    if best == 0:
        q = (d21 / (4 * p), d02 / (4 * p), d10 / (4 * p), p)
    elif best == 1:
        q = (p, s10 / (4 * p), s02 / (4 * p), d21 / (4 * p))
    elif best == 2:
        q = (s10 / (4 * p), p, s21 / (4 * p), d02 / (4 * p))
    else:
        q = (s02 / (4 * p), s21 / (4 * p), p, d10 / (4 * p))
    if q[3] < 0:
        q = (-q[0], -q[1], -q[2], -q[3])
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)


def _quat_pivot_map() -> tuple[np.ndarray, np.ndarray]:
    """Constant map R (..., 9) -> the symmetric matrix 4 q q^T = R9 @ map + offset (..., 16).

    Row j (pivots w, x, y, z in this order) holds 4 q_j q in xyzw order; the pivot with the
    largest 4 q_j^2 = 1 +- m00 +- m11 +- m22 gives the best-conditioned formula.
    """
    entries = {  # (pivot, component) -> [(R index, sign)]; R index = 3 row + column
        ("w", "x"): [(7, 1), (5, -1)], ("w", "y"): [(2, 1), (6, -1)], ("w", "z"): [(3, 1), (1, -1)],
        ("w", "w"): [(0, 1), (4, 1), (8, 1)],
        ("x", "x"): [(0, 1), (4, -1), (8, -1)], ("x", "y"): [(3, 1), (1, 1)],
        ("x", "z"): [(2, 1), (6, 1)], ("x", "w"): [(7, 1), (5, -1)],
        ("y", "x"): [(3, 1), (1, 1)], ("y", "y"): [(0, -1), (4, 1), (8, -1)],
        ("y", "z"): [(7, 1), (5, 1)], ("y", "w"): [(2, 1), (6, -1)],
        ("z", "x"): [(2, 1), (6, 1)], ("z", "y"): [(7, 1), (5, 1)],
        ("z", "z"): [(0, -1), (4, -1), (8, 1)], ("z", "w"): [(3, 1), (1, -1)],
    }  # fmt: skip
    mat, offset = np.zeros((9, 16)), np.zeros(16)
    for (pivot, comp), terms in entries.items():
        col = 4 * "wxyz".index(pivot) + "xyzw".index(comp)
        for idx, sign in terms:
            mat[idx, col] = sign
        if pivot == comp:
            offset[col] = 1.0
    return mat, offset


_QUAT_PIVOT_MAP, _QUAT_PIVOT_OFFSET = _quat_pivot_map()
_QUAT_PIVOT_DIAG = np.array([3, 4, 9, 14])  # 4 q_j^2 for pivots w, x, y, z


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar last, w >= 0."""
    R = check_shape("R", R, (3, 3))
    if R.shape == (3, 3):
        single = _matrix_to_quat_single(R.ravel().tolist())
        if single is not None:
            return np.array(single)
    batch = R.shape[:-2]
    # Four candidate formulas; pick the numerically largest pivot per element.
    outer4 = (R.reshape(-1, 9) @ _QUAT_PIVOT_MAP + _QUAT_PIVOT_OFFSET).reshape(-1, 4, 4)
    diag = outer4.reshape(-1, 16)[:, _QUAT_PIVOT_DIAG]
    pivot = np.argmax(diag, axis=-1)
    rows = np.arange(len(pivot))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = outer4[rows, pivot] / (2.0 * np.sqrt(np.maximum(0.0, diag[rows, pivot])))[:, None]
    q = np.where(q[:, 3:4] < 0, -q, q)
    return (q / np.sqrt(np.add.reduce(q * q, axis=-1))[:, None]).reshape(batch + (4,))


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
    R = check_shape("R", R, (3, 3))
    if R.shape == (3, 3):
        single = _matrix_to_quat_single(R.ravel().tolist())
        if single is not None:
            x, y, z, w = single
            s = math.sqrt(x * x + y * y + z * z)
            scale = 2.0 if s < 1e-12 else 2.0 * math.atan2(s, w) / max(s, _EPS)
            return np.array([x * scale, y * scale, z * scale])
    q = matrix_to_quat_xyzw(R)
    s = np.sqrt(np.add.reduce(q[..., :3] * q[..., :3], axis=-1))
    angle = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s < 1e-12, 2.0, angle / np.maximum(s, _EPS))
    return q[..., :3] * scale[..., None]


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of the relative rotation R_a^T R_b, shape (..., 3, 3) x2 -> (...)."""
    R_a = check_shape("R_a", R_a, (3, 3))
    R_b = check_shape("R_b", R_b, (3, 3))
    if R_a.shape == R_b.shape == (3, 3):
        tr = sum(a * b for a, b in zip(R_a.ravel().tolist(), R_b.ravel().tolist(), strict=True))
        return np.arccos(np.float64(min(max((tr - 1.0) / 2.0, -1.0), 1.0)))
    prod = R_a * R_b
    tr = np.add.reduce(prod.reshape(prod.shape[:-2] + (9,)), axis=-1)
    return np.arccos(np.minimum(np.maximum((tr - 1.0) / 2.0, -1.0), 1.0))


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> homogeneous (..., 4, 4)."""
    R = check_shape("R", R, (3, 3))
    t = check_shape("t", t, (3,))
    shape = R.shape[:-2] if R.shape[:-2] == t.shape[:-1] else np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    T = check_shape("T", T, (4, 4))
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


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
