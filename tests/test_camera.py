"""CameraModel: shapes, agreement with OpenCV, round trips, z <= 0, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.camera import CameraModel, rigid_transform_problem
from common.geometry import invert_transform, matrix_to_rotvec, pose_to_transform

WEBCAM_DIST = (-0.05, 0.01, 0.0008, -0.0005, 0.002)  # k1, k2, p1, p2, k3
RATIONAL_DIST = (-0.12, 0.03, 0.001, -0.0008, 0.004, 0.02, -0.004, 0.001)
# Without tangential terms (undistortion then solves for a scale along the ray).
RADIAL_DIST = (-0.05, 0.01, 0.0, 0.0)
RADIAL_RATIONAL_DIST = (-0.12, 0.03, 0.0, 0.0, 0.004, 0.02, -0.004, 0.001)
CAM2WORLD = pose_to_transform(np.array([-1.9, 0.7, -0.45]), np.array([-0.4, -0.45, 0.3]))


def webcam(dist=WEBCAM_DIST, cam2world=None) -> CameraModel:
    return CameraModel.from_intrinsics(
        "cam0", 640, 480, 605.0, 598.0, 322.5, 237.0, dist=dist, cam2world=cam2world
    )


def points_in_view(rng: np.random.Generator, n: int) -> np.ndarray:
    """Camera-frame points (n, 3) inside a ~60 x 45 deg field of view, 0.3-2 m away."""
    z = rng.uniform(0.3, 2.0, n)
    x = rng.uniform(-0.5, 0.5, n) * z
    y = rng.uniform(-0.37, 0.37, n) * z
    return np.stack([x, y, z], -1)


def pixel_grid(cam: CameraModel, n: int = 41) -> np.ndarray:
    """Pixels (n, n, 2) covering the whole image, borders included."""
    u = np.linspace(-0.5, cam.width_px - 0.5, n)
    v = np.linspace(-0.5, cam.height_px - 0.5, n)
    return np.stack(np.meshgrid(u, v), -1)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


# --- construction -------------------------------------------------------------------------


def test_from_intrinsics_builds_K_and_pads_dist():
    cam = webcam()
    assert cam.K.tolist() == [[605.0, 0.0, 322.5], [0.0, 598.0, 237.0], [0.0, 0.0, 1.0]]
    assert cam.dist.shape == (8,)
    assert cam.dist.tolist() == list(WEBCAM_DIST) + [0.0, 0.0, 0.0]
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (605.0, 598.0, 322.5, 237.0)
    assert webcam(dist=()).dist.tolist() == [0.0] * 8
    assert webcam(dist=(0.1, 0.2, 0.3, 0.4)).dist.tolist() == [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0]


def test_arrays_are_read_only_copies():
    c2w = CAM2WORLD.copy()
    cam = webcam(cam2world=c2w)
    c2w[0, 3] = 99.0  # caller's array changes, the camera's does not
    assert cam.cam2world[0, 3] == pytest.approx(-0.4)
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0
    with pytest.raises(ValueError):
        cam.dist[0] = 1.0


@pytest.mark.parametrize("dist", [(0.1,), (0.1, 0.2, 0.3), (0.0,) * 6, (0.0,) * 14])
def test_bad_dist_length_raises(dist):
    with pytest.raises(ValueError, match="dist"):
        webcam(dist=dist)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"width_px": 0}, "width_px"),
        ({"height_px": -3}, "height_px"),
        ({"fx": 0.0}, "fx"),
        ({"fy": -1.0}, "fx"),  # message names both focal lengths
        ({"cx": float("nan")}, "finite"),
        ({"cam_id": ""}, "cam_id"),
    ],
)
def test_bad_intrinsics_raise(kwargs, match):
    args = {"cam_id": "c", "width_px": 640, "height_px": 480,
            "fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0} | kwargs
    with pytest.raises(ValueError, match=match):
        CameraModel.from_intrinsics(**args)


def test_skewed_K_raises():
    K = np.array([[600.0, 1.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="K"):
        CameraModel("c", 640, 480, K)


def test_rigid_transform_problem():
    assert rigid_transform_problem(CAM2WORLD) is None
    scaled = CAM2WORLD.copy()
    scaled[:3, :3] *= 1.01
    assert "orthonormal" in rigid_transform_problem(scaled)
    mirrored = CAM2WORLD.copy()
    mirrored[:3, 0] *= -1
    assert "det" in rigid_transform_problem(mirrored)
    bad_row = CAM2WORLD.copy()
    bad_row[3, 0] = 0.5
    assert "last row" in rigid_transform_problem(bad_row)
    assert "shape" in rigid_transform_problem(np.eye(3))
    with pytest.raises(ValueError, match="cam2world"):
        webcam(cam2world=scaled)


def test_world2cam_inverts_cam2world():
    cam = webcam(cam2world=CAM2WORLD)
    np.testing.assert_allclose(cam.world2cam @ CAM2WORLD, np.eye(4), atol=1e-12)
    assert cam.has_extrinsics and not webcam().has_extrinsics


# --- shapes -------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (0,), (7,), (2, 3, 4)])
def test_shapes(batch, rng):
    cam = webcam(cam2world=CAM2WORLD)
    pts = points_in_view(rng, int(np.prod(batch, dtype=int))).reshape(batch + (3,))
    px = cam.project(pts)
    assert px.shape == batch + (2,)
    assert cam.project_world(pts).shape == batch + (2,)
    assert cam.world_to_cam(pts).shape == batch + (3,)
    assert cam.undistort_pixels(px).shape == batch + (2,)
    assert cam.pixels_to_rays(px).shape == batch + (3,)
    mask = cam.in_image(px)
    assert mask.shape == batch and mask.dtype == bool


def test_batched_equals_one_at_a_time(rng):
    cam = webcam(dist=RATIONAL_DIST)
    pts = points_in_view(rng, 6).reshape(2, 3, 3)
    px = cam.project(pts)
    for idx in np.ndindex(2, 3):
        np.testing.assert_array_equal(px[idx], cam.project(pts[idx]))
        np.testing.assert_allclose(cam.undistort_pixels(px[idx]),
                                   cam.undistort_pixels(px)[idx], atol=1e-15)


# --- agreement with OpenCV ----------------------------------------------------------------


@pytest.mark.parametrize("dist", [(), WEBCAM_DIST, RATIONAL_DIST, (0.2, -0.1, 0.01, 0.01)])
def test_project_matches_cv2(dist, rng):
    cam = webcam(dist=dist)
    pts = points_in_view(rng, 2000)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(pts), ref[:, 0], atol=1e-9)


def test_project_world_matches_cv2_with_pose(rng):
    cam = webcam(dist=RATIONAL_DIST, cam2world=CAM2WORLD)
    pts_cam = points_in_view(rng, 500)
    pts_world = pts_cam @ CAM2WORLD[:3, :3].T + CAM2WORLD[:3, 3]
    w2c = invert_transform(CAM2WORLD)
    ref, _ = cv2.projectPoints(pts_world, matrix_to_rotvec(w2c[:3, :3]), w2c[:3, 3],
                               cam.K, cam.dist)
    np.testing.assert_allclose(cam.project_world(pts_world), ref[:, 0], atol=1e-8)
    np.testing.assert_allclose(cam.project_world(pts_world), cam.project(pts_cam), atol=1e-8)


@pytest.mark.parametrize("dist", [WEBCAM_DIST, RATIONAL_DIST, RADIAL_DIST, RADIAL_RATIONAL_DIST])
def test_undistort_matches_cv2(dist, rng):
    cam = webcam(dist=dist)
    px = cam.project(points_in_view(rng, 2000))
    ours = cam.undistort_pixels(px)
    # OpenCV iterated to convergence agrees tightly ...
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    tight = cv2.undistortPointsIter(px.reshape(-1, 1, 2), cam.K, cam.dist, None, None, crit)
    np.testing.assert_allclose(ours, tight[:, 0], atol=1e-10)
    # ... and its default (5 fixed-point iterations) is close but looser.
    default = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist)
    np.testing.assert_allclose(ours, default[:, 0], atol=1e-4)


# --- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("dist", [(), WEBCAM_DIST, RATIONAL_DIST, RADIAL_DIST, RADIAL_RATIONAL_DIST])
def test_project_then_undistort_recovers_normalized_coords(dist, rng):
    cam = webcam(dist=dist)
    pts = points_in_view(rng, 5000)
    xy = cam.undistort_pixels(cam.project(pts))
    assert np.max(np.abs(xy - pts[:, :2] / pts[:, 2:])) < 1e-9


@pytest.mark.parametrize("dist", [WEBCAM_DIST, RATIONAL_DIST, (-0.3, 0.1, 0.0, 0.0, 0.0)])
def test_undistort_then_project_recovers_pixels_to_the_corners(dist):
    cam = webcam(dist=dist)
    px = pixel_grid(cam)
    xy = cam.undistort_pixels(px)
    back = cam.project(np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1))
    assert np.all(np.isfinite(back))
    assert np.max(np.abs(back - px)) < 1e-9


def test_distortion_actually_moves_pixels():
    # Guards the round trips above against a model that ignores dist.
    px = np.array([[10.0, 10.0], [600.0, 400.0]])
    moved = webcam().undistort_pixels(px) - webcam(dist=()).undistort_pixels(px)
    assert np.all(np.linalg.norm(moved, axis=-1) > 1e-3)


@pytest.mark.parametrize("dist", [RATIONAL_DIST, RADIAL_RATIONAL_DIST, (-0.3, 0.1, 0.0, 0.0)])
def test_distortion_jacobian_matches_finite_differences(dist, rng):
    # The Newton steps in undistort_pixels rely on this (private) Jacobian.
    cam = webcam(dist=dist)
    xy = rng.uniform(-0.5, 0.5, (50, 2))
    d, J = cam._distort_with_jacobian(xy)
    np.testing.assert_allclose(d, cam._distort(xy), atol=1e-15)
    h = 1e-6
    for k in range(2):
        step = np.zeros(2)
        step[k] = h
        fd = (cam._distort(xy + step) - cam._distort(xy - step)) / (2 * h)
        np.testing.assert_allclose(J[..., :, k], fd, atol=1e-8)


@pytest.mark.parametrize("dist", [WEBCAM_DIST, RATIONAL_DIST, RADIAL_DIST, RADIAL_RATIONAL_DIST,
                                  (-0.3, 0.1, 0.0, 0.0)])
def test_compiled_undistortion_matches_numpy_reference(dist, rng):
    """common/camera_kernel.py against the numpy path, the whole image and beyond, NaN too."""
    from common import camera_kernel

    if not camera_kernel.available():
        pytest.skip("numba kernel unavailable")
    cam = webcam(dist=dist)
    px = np.concatenate([pixel_grid(cam).reshape(-1, 2), rng.uniform(-200, 800, (500, 2)), [[np.nan, 3.0]]])
    ours = cam.undistort_pixels(px)
    ref = cam.undistort_pixels(px, kernel="numpy")
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)
    assert np.isnan(ours[-1]).all() and np.isfinite(ours[:-1]).all()
    np.testing.assert_allclose(cam.pixels_to_rays(px[None, :5]), cam.pixels_to_rays(px[None, :5], "numpy"),
                               rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="kernel"):
        cam.undistort_pixels(px, kernel="c")


@pytest.mark.parametrize("dist", [(), WEBCAM_DIST, RADIAL_DIST])
def test_undistort_nan_pixels_stay_nan_alone(dist):
    cam = webcam(dist=dist)
    px = np.array([[10.0, 10.0], [np.nan, 200.0], [600.0, 400.0]])
    xy = cam.undistort_pixels(px)
    assert np.isnan(xy[1, 0]) and np.all(np.isfinite(xy[[0, 2]]))
    np.testing.assert_array_equal(xy[[0, 2]], cam.undistort_pixels(px[[0, 2]]))
    assert np.all(np.isnan(cam.pixels_to_rays(px)[1]))


def test_zero_distortion_terms_are_skipped_exactly(rng):
    # Coefficients that are zero are left out of the arithmetic; the result must be the one
    # of the full formula (which adds zeros and divides by one).
    cam = webcam(dist=RADIAL_DIST)
    xy = rng.uniform(-0.6, 0.6, (500, 2))
    k1, k2 = RADIAL_DIST[:2]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * 0.0))) / (1.0 + r2 * (0.0 + r2 * (0.0 + r2 * 0.0)))
    full = np.stack([x * radial + 0.0 * (2.0 * x * y) + 0.0 * (r2 + 2.0 * x * x),
                     y * radial + 0.0 * (r2 + 2.0 * y * y) + 0.0 * (2.0 * x * y)], -1)
    np.testing.assert_array_equal(cam._distort(xy), full)


def test_rays_are_unit_and_point_at_the_points(rng):
    cam = webcam(dist=RATIONAL_DIST)
    pts = points_in_view(rng, 3000).reshape(30, 100, 3)
    rays = cam.pixels_to_rays(cam.project(pts))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    assert np.all(rays[..., 2] > 0)
    expected = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    assert np.max(np.abs(rays - expected)) < 1e-9


def test_principal_point_ray_is_optical_axis():
    cam = webcam()
    np.testing.assert_allclose(cam.pixels_to_rays(np.array([cam.cx, cam.cy])), [0, 0, 1])
    np.testing.assert_allclose(cam.project(np.array([0.0, 0.0, 2.0])), [cam.cx, cam.cy])


# --- z <= 0 and in_image ------------------------------------------------------------------


def test_points_behind_or_on_the_camera_plane_give_nan():
    cam = webcam()
    pts = np.array([[0.1, 0.1, 1.0], [0.1, 0.1, 0.0], [0.1, 0.1, -1.0], [0.0, 0.0, -1e-9],
                    [0.0, 0.0, 1e-6]])
    px = cam.project(pts)
    assert np.all(np.isfinite(px[[0, 4]]))
    assert np.all(np.isnan(px[[1, 2, 3]]))
    assert cam.in_image(px).tolist() == [True, False, False, False, True]


def test_project_world_behind_camera_is_nan():
    cam = webcam(cam2world=CAM2WORLD)
    behind_world = CAM2WORLD[:3, :3] @ np.array([0.0, 0.0, -0.5]) + CAM2WORLD[:3, 3]
    in_front_world = CAM2WORLD[:3, :3] @ np.array([0.0, 0.0, 0.5]) + CAM2WORLD[:3, 3]
    px = cam.project_world(np.stack([behind_world, in_front_world]))
    assert np.all(np.isnan(px[0]))
    np.testing.assert_allclose(px[1], [cam.cx, cam.cy], atol=1e-9)


def test_in_image_borders_and_margin():
    cam = webcam()
    px = np.array([[-0.5, -0.5], [-0.51, 10.0], [639.49, 479.49], [639.5, 100.0],
                   [100.0, 479.5], [np.nan, 100.0]])
    assert cam.in_image(px).tolist() == [True, False, True, False, False, False]
    # margin_px shrinks the valid area on every side
    inner = np.array([[4.5, 100.0], [4.4, 100.0], [634.4, 100.0], [634.5, 100.0],
                      [100.0, 474.4], [100.0, 474.5]])
    assert cam.in_image(inner, margin_px=5.0).tolist() == [True, False, True, False, True, False]


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "method, shape",
    [
        ("project", (5, 2)),
        ("project", (3, 4)),
        ("project_world", (2,)),
        ("undistort_pixels", (5, 3)),
        ("pixels_to_rays", (1,)),
        ("in_image", (4, 3)),
    ],
)
def test_wrong_shapes_raise_naming_the_shape(method, shape):
    cam = webcam(cam2world=CAM2WORLD)
    with pytest.raises(ValueError, match=rf"got \({shape[0]},"):
        getattr(cam, method)(np.zeros(shape))


def test_project_world_without_extrinsics_raises():
    with pytest.raises(ValueError, match="no extrinsics"):
        webcam().project_world(np.zeros(3))
    with pytest.raises(ValueError, match="cam0"):
        _ = webcam().world2cam
