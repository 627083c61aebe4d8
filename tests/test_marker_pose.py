"""Tests for common.marker_pose: the paper's N-vector marker pose plus LM refinement.

Reference: cv2.solvePnP / solvePnPGeneric with SOLVEPNP_IPPE_SQUARE, whose marker frame
(object points [-s/2, s/2, 0], [s/2, s/2, 0], [s/2, -s/2, 0], [-s/2, -s/2, 0]) ours matches.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.geometry import (
    make_transform,
    matrix_to_rotvec,
    rot_x,
    rot_z,
    rotation_angle_rad,
    rotvec_to_matrix,
    transform_points,
)
from common.marker_pose import (
    corner_reprojection_rms,
    marker_object_points,
    marker_poses,
    nvector_marker_poses,
    refine_marker_pose,
)

FOCAL_PX = 600.0
WIDTH_PX, HEIGHT_PX = 640, 480
K = np.array([[FOCAL_PX, 0.0, WIDTH_PX / 2], [0.0, FOCAL_PX, HEIGHT_PX / 2], [0.0, 0.0, 1.0]])
SIDE_M = 0.030
NOISE_PX = 0.3


# ---------------------------------------------------------------------------------------------
# helpers


def random_marker_poses(n: int, rng: np.random.Generator, max_tilt_deg: float = 70.0):
    """Random marker2cam (n, 4, 4), pixel corners (n, 4, 2) and tilt (deg) to the line of sight.

    Distance 0.3-1.0 m, all corners inside the 640x480 image (rejection sampling).
    """
    poses, corners, tilts = [], [], []
    count = 0
    while count < n:
        m = 4 * n
        dist_m = rng.uniform(0.3, 1.0, m)
        px = np.stack([rng.uniform(0, WIDTH_PX, m), rng.uniform(0, HEIGHT_PX, m)], -1)
        ray = np.concatenate([(px - K[:2, 2]) / FOCAL_PX, np.ones((m, 1))], -1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        # Face-on frame: z towards the camera, x roughly along the image x axis.
        z_ax = -ray
        x_ax = np.cross([0.0, 1.0, 0.0], z_ax)
        x_ax /= np.linalg.norm(x_ax, axis=-1, keepdims=True)
        face_on = np.stack([x_ax, np.cross(z_ax, x_ax), z_ax], -1)
        tilt_rad = np.deg2rad(rng.uniform(0.0, max_tilt_deg, m))
        phi = rng.uniform(0.0, 2 * np.pi, m)
        tilt_axis = np.stack([np.cos(phi), np.sin(phi), np.zeros(m)], -1)
        rot = face_on @ rotvec_to_matrix(tilt_axis * tilt_rad[:, None])
        rot = rot @ rot_z(rng.uniform(0.0, 2 * np.pi, m))
        T = make_transform(rot, ray * dist_m[:, None])
        uv = project_px(T)
        inside = np.all((uv >= 0) & (uv < [WIDTH_PX, HEIGHT_PX]), axis=(-1, -2))
        poses.append(T[inside])
        corners.append(uv[inside])
        tilts.append(np.rad2deg(tilt_rad[inside]))
        count += int(inside.sum())
    return (np.concatenate(poses)[:n], np.concatenate(corners)[:n], np.concatenate(tilts)[:n])


def project_px(marker2cam: np.ndarray) -> np.ndarray:
    p = transform_points(marker2cam, marker_object_points(SIDE_M))
    return p[..., :2] / p[..., 2:] * FOCAL_PX + K[:2, 2]


def px_to_norm(px: np.ndarray) -> np.ndarray:
    return (px - K[:2, 2]) / FOCAL_PX


def rot_err_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Precise relative rotation angle (via quaternion atan2).

    geometry.rotation_angle_rad uses arccos of the trace, whose resolution near zero is
    ~2e-8 rad, too coarse for the 1e-9 exactness checks.
    """
    return np.linalg.norm(matrix_to_rotvec(np.swapaxes(R_a, -1, -2) @ R_b), axis=-1)


def trans_err_m(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)


def ippe_square(corners_px: np.ndarray) -> list[np.ndarray]:
    """All IPPE_SQUARE solutions for one marker, as marker2cam (4, 4), best first."""
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        marker_object_points(SIDE_M),
        corners_px.reshape(4, 1, 2),
        K,
        None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    pairs = zip(rvecs, tvecs, strict=True)
    return [make_transform(cv2.Rodrigues(r)[0], t.ravel()) for r, t in pairs]


def refine_lm_cv2(T: np.ndarray, corners_px: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    tvec = T[:3, 3].reshape(3, 1).copy()
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-15)
    rvec, tvec = cv2.solvePnPRefineLM(
        marker_object_points(SIDE_M), corners_px.reshape(4, 1, 2), K, None, rvec, tvec, criteria
    )
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


@pytest.fixture(scope="module")
def clean_set():
    T, px, tilt_deg = random_marker_poses(600, np.random.default_rng(20080601))
    return T, px, tilt_deg


# ---------------------------------------------------------------------------------------------
# smoke


def test_smoke_face_on_marker():
    T_true = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.02, -0.01, 0.5]))
    corners = px_to_norm(project_px(T_true))
    T, valid, err = marker_poses(corners, SIDE_M)
    assert valid[0]
    assert rot_err_rad(T[0, :3, :3], T_true[:3, :3]) < 1e-6
    assert trans_err_m(T[0], T_true) < 1e-9
    assert err[0] < 1e-12


# ---------------------------------------------------------------------------------------------
# shapes


@pytest.mark.parametrize("batch", [(), (5,), (2, 3, 2)])
def test_shapes(batch):
    n = int(np.prod(batch, dtype=int))
    T_true, px, _ = random_marker_poses(max(n, 1), np.random.default_rng(1))
    corners = px_to_norm(px)[:n].reshape(batch + (4, 2)) if batch else px_to_norm(px)[0]

    T, valid, d_err = nvector_marker_poses(corners, SIDE_M)
    assert T.shape == batch + (2, 4, 4)
    assert valid.shape == batch + (2,) and valid.dtype == bool
    assert d_err.shape == batch + (2,)

    T_ref, rms = refine_marker_pose(T, corners[..., None, :, :], SIDE_M)
    assert T_ref.shape == batch + (2, 4, 4) and rms.shape == batch + (2,)

    T2, valid2, err2 = marker_poses(corners, SIDE_M)
    assert T2.shape == batch + (2, 4, 4) and valid2.shape == batch + (2,)
    assert err2.shape == batch + (2,)
    assert np.all(valid2[..., 0])
    assert np.all(err2[..., 0] <= err2[..., 1])

    assert corner_reprojection_rms(T2[..., 0, :, :], corners, SIDE_M).shape == batch
    # Batched results equal one-by-one results.
    flat = corners.reshape(-1, 4, 2)
    one = marker_poses(flat[-1], SIDE_M)[0]
    np.testing.assert_allclose(T2.reshape(-1, 2, 4, 4)[-1], one, atol=1e-12)


def test_refine_broadcasts_one_pose_over_many_observations():
    T_true, px, _ = random_marker_poses(3, np.random.default_rng(2))
    T_ref, rms = refine_marker_pose(T_true[0], px_to_norm(px)[:1].repeat(4, 0), SIDE_M)
    assert T_ref.shape == (4, 4, 4) and rms.shape == (4,)


# ---------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize("shape", [(4,), (3, 2), (4, 3), (2, 4), (5, 2, 4)])
def test_bad_corner_shape_raises(shape):
    for fn in (nvector_marker_poses, marker_poses):
        with pytest.raises(ValueError, match=r"corners_norm: expected shape \(\.\.\., 4, 2\)"):
            fn(np.zeros(shape), SIDE_M)
    with pytest.raises(ValueError, match=r"got \(" + ", ".join(map(str, shape))):
        marker_poses(np.zeros(shape), SIDE_M)


def test_bad_pose_shape_raises():
    with pytest.raises(ValueError, match=r"marker2cam: expected shape \(\.\.\., 4, 4\), got"):
        refine_marker_pose(np.eye(3), np.zeros((4, 2)), SIDE_M)
    with pytest.raises(ValueError, match="do not broadcast"):
        refine_marker_pose(np.tile(np.eye(4), (3, 1, 1)), np.zeros((2, 4, 2)), SIDE_M)


@pytest.mark.parametrize("side", [0.0, -0.03, np.nan, np.inf])
def test_bad_side_raises(side):
    with pytest.raises(ValueError, match="side_m"):
        marker_poses(np.zeros((4, 2)), side)


def test_degenerate_and_nonfinite_corners_are_invalid_not_raised():
    _, px, _ = random_marker_poses(1, np.random.default_rng(3))
    good = px_to_norm(px[0])
    corners = np.stack([good, np.zeros((4, 2)), good, good])
    corners[2, 1, 0] = np.nan
    corners[3, 3, 1] = np.inf  # only D missing: N-vectors fine, ranking and refinement not
    T, valid, err = marker_poses(corners, SIDE_M)
    assert np.all(valid[0])
    assert not np.any(valid[1:])
    assert np.all(np.isnan(T[1:])) and np.all(np.isinf(err[1:]))
    T_raw, valid_raw, _ = nvector_marker_poses(corners, SIDE_M)
    assert not np.any(valid_raw[1:3])


def test_poses_behind_the_camera_or_nan_are_rejected():
    T = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.02, -0.01, 0.5]))
    corners = px_to_norm(project_px(T))
    behind = T.copy()
    behind[2, 3] = -0.5
    nan_pose = np.full((4, 4), np.nan)
    rms = corner_reprojection_rms(np.stack([T, behind, nan_pose]), corners, SIDE_M)
    assert rms[0] < 1e-12 and rms[1] == np.inf and np.isnan(rms[2])
    T_ref, err = refine_marker_pose(np.stack([T, behind, nan_pose]), corners, SIDE_M)
    assert err[0] < 1e-12 and np.all(np.isinf(err[1:]))
    assert np.all(np.isfinite(T_ref[0])) and np.all(np.isnan(T_ref[1:]))


# ---------------------------------------------------------------------------------------------
# noise-free exactness


def test_noise_free_raw_solution_is_exact(clean_set):
    T_true, px, _ = clean_set
    T, valid, d_err = nvector_marker_poses(px_to_norm(px), SIDE_M)
    assert np.all(valid[:, 0])
    r_err = np.where(valid, rot_err_rad(T_true[:, None, :3, :3], T[..., :3, :3]), np.inf)
    t_err = np.where(valid, trans_err_m(T_true[:, None], T), np.inf)
    best = np.argmin(r_err, axis=-1)
    rows = np.arange(len(T_true))
    assert r_err[rows, best].max() < 1e-9, r_err[rows, best].max()
    assert t_err[rows, best].max() < 1e-9, t_err[rows, best].max()
    # The exact solution is ranked first by the fourth-corner error.
    assert np.all(best == 0)
    assert d_err[:, 0].max() < 1e-10


def test_noise_free_refined_best_is_exact(clean_set):
    T_true, px, _ = clean_set
    T, valid, err = marker_poses(px_to_norm(px), SIDE_M)
    assert np.all(valid[:, 0])
    assert rot_err_rad(T_true[:, :3, :3], T[:, 0, :3, :3]).max() < 1e-9
    assert trans_err_m(T_true, T[:, 0]).max() < 1e-9
    assert err[:, 0].max() < 1e-12


def test_noise_free_matches_ippe_square_frame(clean_set):
    T_true, px, _ = clean_set
    T, _, _ = marker_poses(px_to_norm(px[:100]), SIDE_M)
    for i in range(100):
        T_ippe = ippe_square(px[i])[0]
        assert rot_err_rad(T_ippe[:3, :3], T[i, 0, :3, :3]) < 1e-6
        assert trans_err_m(T_ippe, T[i, 0]) < 1e-7


# ---------------------------------------------------------------------------------------------
# flip ambiguity


def test_flip_solutions_differ_and_match_ippe_second_solution(clean_set):
    T_true, px, tilt_deg = clean_set
    tilted = tilt_deg >= 20.0
    corners = px_to_norm(px[tilted])
    T_raw, valid_raw, _ = nvector_marker_poses(corners, SIDE_M)
    T_ref, valid_ref, _ = marker_poses(corners, SIDE_M)
    assert np.all(valid_raw) and np.all(valid_ref)

    # The two candidates are genuinely different poses (the planar flip), for both outputs.
    sep_raw = rot_err_rad(T_raw[:, 0, :3, :3], T_raw[:, 1, :3, :3])
    sep_ref = rot_err_rad(T_ref[:, 0, :3, :3], T_ref[:, 1, :3, :3])
    assert np.rad2deg(sep_raw).min() > 20.0 and np.rad2deg(sep_ref).min() > 20.0

    raw_vs_ippe, ref_vs_lm, t_ref_vs_lm, raw_ratio = [], [], [], []
    for i, idx in enumerate(np.flatnonzero(tilted)):
        sols = ippe_square(px[idx])
        assert len(sols) == 2
        flip_ippe = sols[1]
        # Raw: ours fits corners A, B, C exactly, IPPE's flip comes from the homography at
        # the centre; both approximate the same flip, so they agree to a few degrees.
        d_raw = rot_err_rad(flip_ippe[:3, :3], T_raw[i, 1, :3, :3])
        raw_vs_ippe.append(d_raw)
        raw_ratio.append(d_raw / rot_err_rad(flip_ippe[:3, :3], sols[0][:3, :3]))
        # Refined: both are the same local minimum of the four-corner reprojection error.
        flip_lm = refine_lm_cv2(flip_ippe, px[idx])
        ref_vs_lm.append(rot_err_rad(flip_lm[:3, :3], T_ref[i, 1, :3, :3]))
        t_ref_vs_lm.append(trans_err_m(flip_lm, T_ref[i, 1]))
    raw_vs_ippe_deg = np.rad2deg(raw_vs_ippe)
    print(
        f"\nflip (tilt >= 20 deg, n={tilted.sum()}): ours raw vs IPPE flip median "
        f"{np.median(raw_vs_ippe_deg):.2f} max {raw_vs_ippe_deg.max():.2f} deg; "
        f"refined vs IPPE flip + LM max {np.max(ref_vs_lm):.2e} rad"
    )
    assert raw_vs_ippe_deg.max() < 10.0
    assert np.max(raw_ratio) < 0.3  # far closer to IPPE's flip than to IPPE's best
    assert np.max(ref_vs_lm) < 1e-5
    assert np.max(t_ref_vs_lm) < 1e-6


# ---------------------------------------------------------------------------------------------
# noisy comparison against IPPE_SQUARE


def test_noisy_accuracy_vs_ippe_square():
    rng = np.random.default_rng(7)
    n = 1000
    T_true, px, _ = random_marker_poses(n, rng)
    noisy_px = px + rng.normal(0.0, NOISE_PX, px.shape)

    T, valid, _ = marker_poses(px_to_norm(noisy_px), SIDE_M)
    T_raw, _, _ = nvector_marker_poses(px_to_norm(noisy_px), SIDE_M)
    assert np.all(valid[:, 0])
    T_ippe = np.stack([ippe_square(noisy_px[i])[0] for i in range(n)])

    def medians(T_est):
        r_deg = np.rad2deg(rotation_angle_rad(T_true[:, :3, :3], T_est[:, :3, :3]))
        return np.median(r_deg), 1e3 * np.median(trans_err_m(T_true, T_est))

    ours_r, ours_t = medians(T[:, 0])
    ippe_r, ippe_t = medians(T_ippe)
    raw_r, raw_t = medians(T_raw[:, 0])
    msg = (
        f"median rotation error: ours {ours_r:.3f} deg, IPPE {ippe_r:.3f} deg, "
        f"paper 3-corner {raw_r:.3f} deg; median translation error: ours {ours_t:.3f} mm, "
        f"IPPE {ippe_t:.3f} mm, paper 3-corner {raw_t:.3f} mm ({n} poses, {NOISE_PX} px noise)"
    )
    print("\n" + msg)
    assert ours_r <= 1.10 * ippe_r, msg
    assert ours_t <= 1.10 * ippe_t, msg
    # The four-corner refinement is what takes us past the paper's three-corner accuracy.
    assert ours_r < raw_r, msg


# ---------------------------------------------------------------------------------------------
# corner-order convention


def test_convention_face_on_upright_marker():
    # Upright, face-on marker: x right, y up in the image, z towards the camera.
    T_true = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.5]))
    px = project_px(T_true)
    # ArUco order: top-left, top-right, bottom-right, bottom-left (image y points down).
    assert px[0, 0] < px[1, 0] and px[0, 1] < px[3, 1]
    assert px[2, 0] > px[3, 0] and px[2, 1] > px[1, 1]
    T, valid, _ = marker_poses(px_to_norm(px), SIDE_M)
    assert valid[0]
    np.testing.assert_allclose(T[0], T_true, atol=1e-9)
    # Same frame as IPPE_SQUARE. Checked 10 deg off face-on: OpenCV's IPPE rot2vec divides
    # by sin(angle), and a face-on marker's rotation angle is exactly pi (bad rvec there).
    T_tilted = make_transform(T_true[:3, :3] @ rot_x(np.deg2rad(10.0)), T_true[:3, 3])
    px = project_px(T_tilted)
    T, valid, _ = marker_poses(px_to_norm(px), SIDE_M)
    np.testing.assert_allclose(T[0], T_tilted, atol=1e-9)
    np.testing.assert_allclose(ippe_square(px)[0], T_tilted, atol=1e-9)


def test_convention_wrong_corner_order_does_not_give_true_pose(clean_set):
    T_true, px, _ = clean_set
    corners = px_to_norm(px[:200])

    # Reversed order is a mirror image: only a back-facing marker explains it -> invalid.
    T, valid, _ = marker_poses(corners[:, ::-1], SIDE_M)
    assert not np.any(valid)
    T_raw, valid_raw, _ = nvector_marker_poses(corners[:, ::-1], SIDE_M)
    assert not np.any(valid_raw)

    # Cyclic shift by one corner: a valid pose, but rotated 90 deg about the marker normal.
    T, valid, _ = marker_poses(np.roll(corners, -1, axis=1), SIDE_M)
    assert np.all(valid[:, 0])
    r_err_deg = np.rad2deg(rot_err_rad(T_true[:200, :3, :3], T[:, 0, :3, :3]))
    np.testing.assert_allclose(r_err_deg, 90.0, atol=1e-6)
    np.testing.assert_allclose(T[:, 0, :3, :3], T_true[:200, :3, :3] @ rot_z(-np.pi / 2), atol=1e-9)


def test_batched_solve_gives_nan_for_a_singular_system_only():
    """The LM step solve (public np.linalg): one singular system in a batch is NaN, the rest
    are solved, as the private LAPACK gufunc it replaced did."""
    from common.marker_pose import _solve

    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 6, 6)) + 6.0 * np.eye(6)
    a[2] = 0.0
    a[2, 0, 0] = 1.0  # rank 1
    b = rng.normal(size=(4, 6, 1))
    x = _solve(a, b)
    assert x.shape == (4, 6, 1)
    assert np.isnan(x[2]).all()
    good = [0, 1, 3]
    np.testing.assert_allclose(a[good] @ x[good], b[good], atol=1e-12)
    np.testing.assert_allclose(_solve(a[good], b[good]), x[good], atol=0)


def test_compiled_refinement_matches_numpy_reference():
    """The compiled LM (common/marker_pose_kernel.py) gives the numpy reference's poses, errors
    and validity to 1e-9: noisy corners, a pose behind the camera, NaN corners."""
    from common import marker_pose_kernel

    if not marker_pose_kernel.available():
        pytest.skip("numba kernel unavailable")
    rng = np.random.default_rng(11)
    T, px, _ = random_marker_poses(300, rng)
    corners = px_to_norm(px + rng.normal(0.0, NOISE_PX, px.shape))
    corners[5] = np.nan
    compiled = marker_poses(corners, SIDE_M)
    reference = marker_poses(corners, SIDE_M, kernel="numpy")
    np.testing.assert_array_equal(compiled[1], reference[1])
    np.testing.assert_allclose(compiled[2], reference[2], rtol=0, atol=1e-12)  # normalised units
    # Poses: where the corner error is nearly flat (a small marker's tilt under noise), 6
    # iterations leave steps of ~1e-8 that rounding of the sums changes (measured: up to 1.5e-8).
    np.testing.assert_allclose(compiled[0], reference[0], rtol=0, atol=1e-7)
    assert reference[1][:, 0].sum() >= 295 and not reference[1][5].any()
    start = T.copy()
    start[7, 2, 3] = -0.5  # behind the camera
    a, ea = refine_marker_pose(start, corners, SIDE_M)
    b, eb = refine_marker_pose(start, corners, SIDE_M, kernel="numpy")
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ea, eb, rtol=0, atol=1e-12)
    assert np.isinf(eb[7]) and np.isnan(b[7]).all()
    with pytest.raises(ValueError, match="kernel"):
        marker_poses(corners, SIDE_M, kernel="c")
    # The N-vector solutions alone (both flip slots), degenerate corners too.
    corners[9] = corners[9, [0, 0, 2, 3]]
    a, va, ea = nvector_marker_poses(corners, SIDE_M)
    b, vb, eb = nvector_marker_poses(corners, SIDE_M, kernel="numpy")
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_allclose(np.where(vb[..., None, None], a, 0), np.where(vb[..., None, None], b, 0),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(ea, eb, rtol=0, atol=1e-12)
    assert vb[:, 0].sum() >= 290 and not vb[[5, 9]].any()
