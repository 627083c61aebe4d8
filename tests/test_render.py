"""Simulated glove renderer: images, labels, marker and ring ground truth, determinism."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from sim_poses import facing_pose

from common.geometry import matrix_to_rotvec
from common.hand_model import N_FINGERS, load_hand_model
from common.rig import load_rig
from sim import render as R
from sim.motion import POSTURES

RIG_PATH = Path(__file__).resolve().parents[1] / "common" / "data" / "sim-2cam.toml"
EXAMPLE_PNG = Path("/tmp/render_example.png")
CORNER_TOL_PX = 1.0
RING_CENTROID_TOL_PX = 3.0


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIG_PATH)


@pytest.fixture(scope="module")
def hand():
    return load_hand_model()


@pytest.fixture(scope="module")
def scene():
    return R.Scene(seed=3)


def detector(refine: int = cv2.aruco.CORNER_REFINE_SUBPIX) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refine
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)


def detect(image: np.ndarray) -> dict[int, np.ndarray]:
    corners, ids, _ = detector().detectMarkers(image)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}


def cam_centre(rig, cam_id: str) -> np.ndarray:
    return rig.cameras[cam_id].cam2world[:3, 3]


def midpoint(rig) -> np.ndarray:
    return 0.5 * (cam_centre(rig, "cam0") + cam_centre(rig, "cam1"))


def fingers(name: str) -> np.ndarray:
    return POSTURES[name]


def ring_mask(res: R.RenderResult, f: int, erode: bool = False) -> np.ndarray:
    mask = (res.labels == R.ring_label(f)).astype(np.uint8)
    if erode:
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
    return mask.astype(bool)


# ----------------------------------------------------------------------------- basics


@pytest.mark.parametrize("posture", ["open", "fist"])
@pytest.mark.parametrize("target", ["cam0", "cam1", "mid"])
def test_shapes_dtypes_and_label_values(rig, hand, scene, posture, target):
    towards = midpoint(rig) if target == "mid" else cam_centre(rig, target)
    pose = facing_pose(towards, fingers(posture))
    allowed = ({R.LABEL_BACKGROUND, R.LABEL_PALM}
               | {R.link_label(f, k) for f in range(5) for k in range(3)}
               | {R.ring_label(f) for f in range(5)} | {R.marker_label(m) for m in hand.palm_markers})
    for cam in rig.cameras.values():
        res = scene.render(pose, cam, hand, rng=0)
        assert res.image_bgr.shape == (cam.height_px, cam.width_px, 3)
        assert res.image_bgr.dtype == np.uint8
        assert res.labels.shape == (cam.height_px, cam.width_px)
        assert res.labels.dtype == np.int16
        assert set(np.unique(res.labels).tolist()) <= allowed
        assert np.count_nonzero(res.hand_mask) > 2000  # the hand is in view
        assert res.ring_centers_px.shape == (5, 2) and res.ring_centroid_px.shape == (5, 2)
        assert res.ring_visible_px.shape == (5,)
        assert set(res.marker_corners_px) == set(hand.palm_markers)
        for c in res.marker_corners_px.values():
            assert c.shape == (4, 2)


def test_example_image_saved(rig, hand, scene):
    cam = rig.cameras["cam0"]
    res = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers("spread")), cam, hand, rng=1)
    assert cv2.imwrite(str(EXAMPLE_PNG), res.image_bgr)
    assert EXAMPLE_PNG.stat().st_size > 10_000


def test_palm_box_encloses_the_markers(hand):
    lo, hi = R.palm_box_root(hand)
    app = R.GloveAppearance.from_hand(hand)
    for pm in hand.palm_markers.values():
        h = pm.side_m / 2 + app.marker_margin_m
        local = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]])
        corners = (pm.marker2root @ local.T).T[:, :3]
        assert np.all(corners >= lo - 1e-9) and np.all(corners <= hi + 1e-9)
        # on the face the marker points out of
        axis = int(np.argmax(np.abs(pm.marker2root[:3, 2])))
        face = hi[axis] if pm.marker2root[axis, 2] > 0 else lo[axis]
        assert np.allclose(corners[:, axis], face, atol=1e-6)


# ----------------------------------------------------------------------------- markers


@pytest.mark.parametrize("posture", ["open", "fist", "spread"])
@pytest.mark.parametrize("cam_id", ["cam0", "cam1"])
def test_dorsal_marker_detected_with_true_corners(rig, hand, scene, posture, cam_id):
    cam = rig.cameras[cam_id]
    res = scene.render(facing_pose(cam_centre(rig, cam_id), fingers(posture)), cam, hand, rng=7)
    assert res.marker_visible[0]
    assert not res.marker_visible[1]
    assert res.marker_view_angle_deg[0] < 5.0
    found = detect(res.image_bgr)
    assert set(found) == {0}
    err = np.linalg.norm(found[0] - res.marker_corners_px[0], axis=-1)
    assert np.all(err < CORNER_TOL_PX), err


def test_marker_seen_by_both_cameras_at_an_angle(rig, hand, scene):
    pose = facing_pose(midpoint(rig), fingers("open"))
    for cam in rig.cameras.values():
        res = scene.render(pose, cam, hand, rng=3)
        assert 30.0 < res.marker_view_angle_deg[0] < 45.0
        assert res.marker_visible[0]
        found = detect(res.image_bgr)
        assert 0 in found
        # ArUco's own corners are biased inwards at oblique views (~0.5-0.9 px here);
        # the rendered edges themselves match the true corners to ~0.01 px.
        assert np.all(np.linalg.norm(found[0] - res.marker_corners_px[0], axis=-1) < 1.5)


def test_marker_corner_order_is_aruco_order(rig, hand, scene):
    """Rolled hand: the detected corner k is still the true corner k."""
    cam = rig.cameras["cam0"]
    pose = facing_pose(cam_centre(rig, "cam0"), fingers("open"))
    from common.geometry import rotvec_to_matrix

    for roll in (0.7, 2.2, -1.9):
        rot = rotvec_to_matrix(pose[3:6]) @ rotvec_to_matrix(np.array([0.0, 0.0, roll]))
        p = pose.copy()
        p[3:6] = matrix_to_rotvec(rot)
        p[0:3] = -rot @ np.array([0.04, 0.0, 0.0])  # marker centre at the origin
        res = scene.render(p, cam, hand, rng=5)
        found = detect(res.image_bgr)
        assert 0 in found
        assert np.all(np.linalg.norm(found[0] - res.marker_corners_px[0], axis=-1) < CORNER_TOL_PX)


@pytest.mark.parametrize("posture", ["open", "fist"])
def test_palm_facing_away_hides_the_dorsal_marker(rig, hand, scene, posture):
    pose = facing_pose(cam_centre(rig, "cam0"), fingers(posture), dorsal=False)
    for cam in rig.cameras.values():
        res = scene.render(pose, cam, hand, rng=2)
        assert not res.marker_visible[0]
        assert res.marker_visible_fraction[0] == 0.0
        assert not np.any(res.labels == R.marker_label(0))
        assert 0 not in detect(res.image_bgr)


def test_palmar_marker_detected_when_the_palm_faces_the_camera(rig, hand, scene):
    cam = rig.cameras["cam0"]
    res = scene.render(facing_pose(midpoint(rig), fingers("open"), dorsal=False), cam, hand, rng=2)
    assert res.marker_visible[1] and not res.marker_visible[0]
    found = detect(res.image_bgr)
    assert set(found) == {1}
    assert np.all(np.linalg.norm(found[1] - res.marker_corners_px[1], axis=-1) < 1.5)


def test_fingers_in_front_of_the_palm_occlude_the_palmar_marker(rig, hand, scene):
    """Painter's order: a fist seen from the palm side covers most of the palmar marker."""
    cam = rig.cameras["cam0"]
    res = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers("fist"), dorsal=False), cam, hand,
                       rng=2)
    assert res.marker_visible_fraction[1] < 0.5
    assert not res.marker_visible[1]
    assert 1 not in detect(res.image_bgr)
    # the curled fingers' rings face the camera and are drawn over the palm
    assert np.all(res.ring_visible_px > 20)


# ----------------------------------------------------------------------------- rings, glove


@pytest.mark.parametrize("cam_id", ["cam0", "cam1"])
def test_open_hand_rings_visible_at_their_projections(rig, hand, scene, cam_id):
    cam = rig.cameras[cam_id]
    res = scene.render(facing_pose(cam_centre(rig, cam_id), fingers("open")), cam, hand, rng=4)
    assert np.all(res.ring_visible_px > 30)
    for f in range(N_FINGERS):
        assert res.ring_visible_px[f] == np.count_nonzero(ring_mask(res, f))
    err = np.linalg.norm(res.ring_centroid_px - res.ring_centers_px, axis=-1)
    assert np.all(err < RING_CENTROID_TOL_PX), err


def test_ring_is_a_band_with_glove_on_both_sides(rig, hand, scene):
    cam = rig.cameras["cam0"]
    res = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers("open")), cam, hand, rng=4)
    for f in range(1, N_FINGERS):  # straight fingers pointing up in the image
        ys, xs = np.nonzero(ring_mask(res, f))
        col = int(round(xs.mean()))
        column = res.labels[:, col]
        top, bottom = ys.min(), ys.max()
        assert column[top - 2] == R.link_label(f, 2)  # glove towards the tip
        assert column[bottom + 2] == R.link_label(f, 2)  # glove towards the DIP


def test_ring_pixels_have_the_ring_hue(rig, hand, scene):
    cam = rig.cameras["cam0"]
    res = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers("open")), cam, hand, noise_sigma=0)
    hsv = cv2.cvtColor(res.image_bgr, cv2.COLOR_BGR2HSV).astype(int)
    for f in range(N_FINGERS):
        rgb = hand.ring_colors_rgb[f].astype(np.uint8)
        ref = cv2.cvtColor(rgb[None, None, ::-1].copy(), cv2.COLOR_BGR2HSV)[0, 0].astype(int)
        inner = ring_mask(res, f, erode=True)
        assert np.count_nonzero(inner) > 10
        dh = np.abs(hsv[inner, 0] - ref[0])
        dh = np.minimum(dh, 180 - dh)
        assert np.all(dh <= 4), (f, dh.max())
        assert np.all(hsv[inner, 1] > 0.6 * ref[1])


@pytest.mark.parametrize("posture", ["open", "fist"])
def test_glove_is_dark(rig, hand, scene, posture):
    for cam_id in ("cam0", "cam1"):
        cam = rig.cameras[cam_id]
        res = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers(posture)), cam, hand, rng=6)
        v = cv2.cvtColor(res.image_bgr, cv2.COLOR_BGR2HSV)[..., 2][res.glove_mask] / 255.0
        assert np.median(v) < 0.35
        assert np.percentile(v, 99) < 0.35
        assert np.ptp(np.percentile(v, [5, 95])) > 0.03  # shaded, not flat


# ----------------------------------------------------------------------------- determinism, noise


def test_deterministic(rig, hand):
    cam = rig.cameras["cam1"]
    pose = facing_pose(midpoint(rig), fingers("relaxed"))
    bg = R.make_background(cam.width_px, cam.height_px, seed=11)
    a = R.render(pose, cam, hand, bg, rng=np.random.default_rng(42))
    b = R.render(pose, cam, hand, bg.copy(), rng=np.random.default_rng(42))
    assert np.array_equal(a.image_bgr, b.image_bgr)
    assert np.array_equal(a.labels, b.labels)
    c = R.render(pose, cam, hand, bg, rng=np.random.default_rng(43))
    assert not np.array_equal(a.image_bgr, c.image_bgr)
    assert np.array_equal(a.labels, c.labels)
    assert np.array_equal(R.render(pose, cam, hand, bg).image_bgr, R.render(pose, cam, hand, bg).image_bgr)


def test_noise_has_the_requested_sigma(rig, hand, scene):
    cam = rig.cameras["cam0"]
    pose = facing_pose(cam_centre(rig, "cam0"), fingers("open"))
    clean = scene.render(pose, cam, hand, noise_sigma=0).image_bgr.astype(float)
    noisy = scene.render(pose, cam, hand, rng=9, noise_sigma=3.0).image_bgr.astype(float)
    ok = (clean > 20) & (clean < 235)
    diff = (noisy - clean)[ok]
    assert abs(diff.mean()) < 0.05
    assert diff.std() == pytest.approx(3.0, rel=0.05)


def test_background_is_static_cluttered_and_seeded(rig):
    cam = rig.cameras["cam0"]
    a = R.make_background(cam.width_px, cam.height_px, seed=5)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, R.make_background(cam.width_px, cam.height_px, seed=5))
    assert not np.array_equal(a, R.make_background(cam.width_px, cam.height_px, seed=6))
    scene = R.Scene(seed=5)
    b0, b1 = scene.background(rig.cameras["cam0"]), scene.background(rig.cameras["cam1"])
    assert scene.background(rig.cameras["cam0"]) is b0  # fixed over time
    assert not np.array_equal(b0, b1)  # one scene, a different view per camera
    hsv = cv2.cvtColor(a, cv2.COLOR_BGR2HSV)
    edges = cv2.Canny(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), 50, 150)
    assert np.count_nonzero(edges) > 0.01 * edges.size  # clutter
    fractions = []
    for seed in range(6):
        hsv = cv2.cvtColor(R.make_background(320, 240, seed=seed), cv2.COLOR_BGR2HSV)
        fractions.append((np.mean(hsv[..., 2] < 70), np.mean((hsv[..., 1] > 150) & (hsv[..., 2] > 120))))
    dark, saturated = np.array(fractions).mean(axis=0)
    assert dark > 0.01 and saturated > 0.05


def test_jpeg_roundtrip(rig, hand, scene):
    cam = rig.cameras["cam0"]
    img = scene.render(facing_pose(cam_centre(rig, "cam0"), fingers("open")), cam, hand, rng=1).image_bgr
    data = R.encode_jpeg(img, quality=90)
    assert data[:2] == b"\xff\xd8" and len(data) < img.nbytes / 4
    back = R.jpeg_roundtrip(img, 90)
    assert back.shape == img.shape and back.dtype == np.uint8
    assert np.mean(np.abs(back.astype(int) - img.astype(int))) < 4.0
    assert 0 in detect(back)


def test_hand_behind_the_camera_renders_nothing(rig, hand, scene):
    cam = rig.cameras["cam0"]
    behind = 1.5 * cam_centre(rig, "cam0")
    pose = facing_pose(behind + (behind - cam_centre(rig, "cam0")), fingers("open"), palm_centre_m=behind)
    res = scene.render(pose, cam, hand, rng=0)
    assert not np.any(res.hand_mask)
    assert not any(res.marker_visible.values())
    assert np.all(res.ring_visible_px == 0) and np.all(np.isnan(res.ring_centroid_px))


def test_bad_inputs(rig, hand):
    cam = rig.cameras["cam0"]
    bg = np.zeros((cam.height_px, cam.width_px, 3), np.uint8)
    with pytest.raises(ValueError, match="pose_world"):
        R.render(np.zeros(25), cam, hand, bg)
    with pytest.raises(ValueError, match="background"):
        R.render(np.zeros(26), cam, hand, bg[:10])
