"""Tests for common.geometry: single rotations (Python-float paths) agree with the batched
numpy paths, conventions of the rotation helpers, rigid-transform helpers."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import (
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    matrix_to_rotvec,
    quat_xyzw_to_matrix,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle_rad,
    rotvec_to_matrix,
    skew,
    transform_points,
)


def random_rotvecs(n: int, seed: int = 0) -> np.ndarray:
    """Axes uniform on the sphere; angles uniform in [0, pi], plus tiny and near-pi ones."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, np.pi, n)
    special = [0.0, 1e-12, 1e-9, np.pi - 1e-9, np.pi][:n]
    angle[: len(special)] = special
    return axis * angle[:, None]


SPECIAL_ROTATIONS = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                     np.diag([-1.0, -1.0, 1.0]), rot_x(np.pi - 1e-9), rot_y(np.pi), rot_z(1e-13)]


def test_single_rotation_paths_equal_the_batched_ones():
    rotvecs = random_rotvecs(300)
    batched_R = rotvec_to_matrix(rotvecs)
    mats = np.concatenate([batched_R, np.stack(SPECIAL_ROTATIONS)])
    batched_q, batched_w = matrix_to_quat_xyzw(mats), matrix_to_rotvec(mats)
    batched_angle = rotation_angle_rad(mats, mats[::-1])
    for i, v in enumerate(rotvecs):
        np.testing.assert_allclose(rotvec_to_matrix(v), batched_R[i], atol=1e-15)
    for i, R in enumerate(mats):
        np.testing.assert_allclose(matrix_to_quat_xyzw(R), batched_q[i], atol=1e-15)
        np.testing.assert_allclose(matrix_to_rotvec(R), batched_w[i], atol=1e-14)
        assert float(rotation_angle_rad(R, mats[::-1][i])) == pytest.approx(batched_angle[i], abs=1e-14)
    assert rotvec_to_matrix(rotvecs[7]).shape == (3, 3) and matrix_to_rotvec(mats[7]).shape == (3,)


def test_rotvec_round_trip_and_conventions():
    rotvecs = random_rotvecs(200, seed=1)[5:]
    for v in rotvecs[:50]:
        np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(v)), v, atol=1e-9)
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(rotvecs)), rotvecs, atol=1e-9)
    R = rotvec_to_matrix(rotvecs)
    np.testing.assert_allclose(quat_xyzw_to_matrix(matrix_to_quat_xyzw(R)), R, atol=1e-12)
    assert np.all(matrix_to_quat_xyzw(R)[:, 3] >= 0)
    np.testing.assert_allclose(rotvec_to_matrix(np.array([0.0, 0.0, 0.5])), rot_z(0.5), atol=1e-15)
    np.testing.assert_allclose(rotation_angle_rad(R, R @ rot_x(0.3)), 0.3, atol=1e-7)


def test_non_finite_single_rotations_give_nan_like_the_batched_path():
    bad = np.array([np.nan, 0.0, 0.0])
    assert np.all(np.isnan(rotvec_to_matrix(bad)) == np.isnan(rotvec_to_matrix(bad[None])[0]))
    R = np.full((3, 3), np.nan)
    assert np.all(np.isnan(matrix_to_quat_xyzw(R))) and np.all(np.isnan(matrix_to_rotvec(R)))
    assert np.isnan(rotation_angle_rad(R, np.eye(3)))


def test_skew_and_transforms():
    v = np.array([[0.3, -1.2, 2.0], [1.0, 2.0, 3.0]])
    w = np.array([-0.5, 0.25, 1.5])
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w), atol=1e-15)
    T = make_transform(rotvec_to_matrix(random_rotvecs(9, seed=2)[5:]), np.arange(12.0).reshape(4, 3))
    np.testing.assert_allclose(invert_transform(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    pts = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5]])
    np.testing.assert_allclose(transform_points(invert_transform(T), transform_points(T, pts)),
                               np.broadcast_to(pts, (4, 2, 3)), atol=1e-12)
    assert make_transform(np.eye(3), np.zeros((5, 3))).shape == (5, 4, 4)
