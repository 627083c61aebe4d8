"""Two gloves in the simulator: the left glove rendered and detected, one painter's pass with
mutual occlusion, per-hand labels and truth, the two-hand motions, sequence and sim source."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.camera import CameraModel
from common.geometry import invert_transform, make_transform, matrix_to_rotvec, rot_z
from common.hand_model import load_default_hand
from common.kinematics import forward_kinematics
from common.rig import default_sim_rig_path, load_rig
from sim import render as R
from sim.motion import MIRROR_WORLD_X, POSTURES, TWO_HAND_MOTIONS, TwoHandMotion, mirror_pose_world

RIGHT = load_default_hand("right")
LEFT = load_default_hand("left")
K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
UPRIGHT = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # root2world, dorsal +x


def _front_camera(y_m: float = -0.45, z_m: float = 0.09) -> CameraModel:
    """A camera on the -y side looking along +y (image x = world x, image up = world z)."""
    R_c = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).astype(float)
    return CameraModel("front", 640, 480, K, np.zeros(5), make_transform(R_c, np.array([0.0, y_m, z_m])))


def _pose(x_m: float, y_m: float, posture: str, dorsal_to_camera: bool = True) -> np.ndarray:
    p = np.zeros(26)
    p[:2] = x_m, y_m
    p[3:6] = matrix_to_rotvec(rot_z(-np.pi / 2 if dorsal_to_camera else np.pi / 2) @ UPRIGHT)
    p[6:] = POSTURES[posture]
    return p


def _grey() -> np.ndarray:
    return np.full((480, 640, 3), 200, np.uint8)


def test_left_glove_markers_are_printed_outward_and_detected():
    """The left glove's dorsal marker (id 2), rendered on the mirrored palm, is found by OpenCV
    with the pose root2cam @ marker2root: a proper, unmirrored print on the back of the hand."""
    from services.calibrate.hand import detect_markers, marker_pose

    cam = _front_camera()
    pr = _pose(0.1, 0.0, "open")
    pl = mirror_pose_world(pr)
    res = R.render_hands([pr, pl], cam, [RIGHT, LEFT], _grey(), noise_sigma=0)
    found = detect_markers(res.image_bgr)
    assert sorted(found) == [0, 2] and res.marker_visible[0] and res.marker_visible[2]
    for pose, hand, mid in ((pr, RIGHT, 0), (pl, LEFT, 2)):
        root2cam = cam.world2cam @ forward_kinematics(pose, hand).root2parent
        truth = root2cam @ hand.marker(mid).marker2root
        got = marker_pose(found[mid], hand.marker(mid).side_m, cam)
        E = invert_transform(truth) @ got
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 3.0
        assert np.linalg.norm(E[:3, 3]) < 0.004
    # the left hand's thumb is on its image right seen from the back (the right hand's on its left)
    for h, sign in ((0, -1.0), (1, 1.0)):
        t = res.hands[h].ring_centers_px
        assert sign * (t[0, 0] - t[4, 0]) > 20  # thumb ring vs little-finger ring, in x
    # palm side: the left glove's palmar marker (id 3) is found too
    pr2, pl2 = _pose(0.1, 0.0, "open", False), mirror_pose_world(_pose(0.1, 0.0, "open", False))
    res2 = R.render_hands([pr2, pl2], cam, [RIGHT, LEFT], _grey(), noise_sigma=0)
    assert sorted(detect_markers(res2.image_bgr)) == [1, 3]


def test_one_painter_pass_gives_mutual_occlusion():
    """The nearer hand hides the farther one where they overlap (not an image composite), and
    each hand's labels and ring truth are its own."""
    cam = _front_camera()
    near, far = _pose(0.02, -0.08, "spread"), mirror_pose_world(_pose(0.02, 0.0, "spread"))
    alone = [R.render(p, cam, h, _grey(), noise_sigma=0) for p, h in ((near, RIGHT), (far, LEFT))]
    both = R.render_hands([near, far], cam, [RIGHT, LEFT], _grey(), noise_sigma=0)
    a, b = alone[0].hand_mask, alone[1].hand_mask
    overlap = a & b
    assert overlap.sum() > 2000  # the test scene really overlaps
    who = R.label_hand(both.labels)
    assert np.array_equal(who[a & ~b], np.zeros(int((a & ~b).sum()), np.int64))
    assert np.array_equal(who[b & ~a], np.ones(int((b & ~a).sum()), np.int64))
    assert np.mean(who[overlap] == 0) > 0.99  # the nearer (right) hand wins
    assert np.all(who[~(a | b)] == -1)
    # pixels of the near hand are the near hand's own rendering (one pass, same shading)
    import cv2

    img_diff = np.abs(both.image_bgr.astype(int) - alone[0].image_bgr.astype(int)).max(axis=-1)
    inner = cv2.erode((who == 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert np.mean(img_diff[inner & overlap] == 0) > 0.97
    # hand 0's labels are the one-hand labels; hand 1's are offset by the stride
    assert np.array_equal(R.hand_labels(both.labels, 0)[a], alone[0].labels[a])
    mine = who == 1
    assert np.array_equal(R.label_part(both.labels)[mine], alone[1].labels[mine])
    assert np.all(both.labels[mine] >= R.HAND_LABEL_STRIDE)
    # ring truth per hand: hand 0 as alone, hand 1 partly hidden by hand 0
    np.testing.assert_array_equal(both.hands[0].ring_visible_px, alone[0].ring_visible_px)
    np.testing.assert_array_equal(both.ring_visible_px, alone[0].ring_visible_px)
    assert np.all(both.hands[1].ring_visible_px <= alone[1].ring_visible_px)
    assert np.any(both.hands[1].ring_visible_px < alone[1].ring_visible_px)
    assert [t.hand_id for t in both.hands] == ["right", "left"]
    assert both.glove_mask[mine].any() and both.glove_mask[who == 0].any()


def test_single_hand_render_hands_equals_render():
    cam = _front_camera()
    pose = _pose(0.0, 0.0, "pinch")
    one = R.render(pose, cam, RIGHT, _grey(), rng=3)
    again = R.render_hands([pose], cam, [RIGHT], _grey(), rng=3)
    assert np.array_equal(one.image_bgr, again.image_bgr)
    assert np.array_equal(one.labels, again.labels)
    assert one.labels.dtype == np.int16 and one.labels.max() < R.HAND_LABEL_STRIDE


def test_render_hands_refuses_shared_marker_ids_and_mismatched_lists():
    cam = _front_camera()
    pose = _pose(0.0, 0.0, "open")
    with pytest.raises(ValueError, match="marker id 0 is printed on two hands"):
        R.render_hands([pose, pose], cam, [RIGHT, RIGHT], _grey())
    with pytest.raises(ValueError, match="one pose per hand"):
        R.render_hands([pose], cam, [RIGHT, LEFT], _grey())


def test_mirror_pose_world_mirrors_every_point():
    rng = np.random.default_rng(4)
    poses = np.zeros((50, 26))
    poses[:, :3] = rng.uniform(-0.2, 0.2, (50, 3))
    poses[:, 3:6] = rng.uniform(-2, 2, (50, 3))
    lo, hi = RIGHT.dof_limits_rad.T
    poses[:, 6:] = rng.uniform(lo, hi, (50, 20))
    left = mirror_pose_world(poses)
    np.testing.assert_array_equal(left[:, 6:], poses[:, 6:])
    pts_r = forward_kinematics(poses, RIGHT).points_m
    pts_l = forward_kinematics(left, LEFT).points_m
    np.testing.assert_allclose(pts_l, pts_r @ MIRROR_WORLD_X, atol=1e-12)
    back = mirror_pose_world(left)  # an involution (rotation vectors near pi may flip sign)
    np.testing.assert_allclose(forward_kinematics(back, RIGHT).points_m, pts_r, atol=1e-12)


def _min_distance_m(poses: np.ndarray) -> np.ndarray:
    """(T, 2, 26) -> (T,) smallest distance between any joint / tip / ring of the two hands."""
    a = forward_kinematics(poses[:, 0], RIGHT).points_m.reshape(len(poses), -1, 1, 3)
    b = forward_kinematics(poses[:, 1], LEFT).points_m.reshape(len(poses), 1, -1, 3)
    return np.linalg.norm(a - b, axis=-1).min(axis=(1, 2))


def test_two_hand_motions():
    t_ns = np.arange(0, 6_000_000_000, 50_000_000)
    for kind in TWO_HAND_MOTIONS:
        mo = TwoHandMotion(RIGHT, LEFT, seed=3, kind=kind)
        p = mo.poses(t_ns)
        assert p.shape == (len(t_ns), 2, 26)
        np.testing.assert_array_equal(p, TwoHandMotion(RIGHT, LEFT, seed=3, kind=kind).poses(t_ns))
        for h, hand in enumerate((RIGHT, LEFT)):
            assert hand.within_limits(p[:, h, 6:].reshape(-1, 5, 4)).all()
        np.testing.assert_allclose(mo.pose(t_ns[5], 1), p[5, 1])
        d = _min_distance_m(p)
        if kind == "clap":  # the palms meet and part again
            centres = []
            for h, hand in enumerate((RIGHT, LEFT)):
                lo, hi = hand.palm_box_root
                centre_h = np.append(0.5 * (lo + hi), 1.0)
                centres.append(forward_kinematics(p[:, h], hand).root2parent @ centre_h)
            gap = np.linalg.norm(centres[0][:, :3] - centres[1][:, :3], axis=-1)
            assert d.min() < 0.005 and np.ptp(gap) > 0.12
        elif kind == "grasp":  # the right hand stays around the left's fingers
            assert d.max() < 0.02
        elif kind == "crossing":  # they pass: the right hand's root goes from +x to -x of the left's
            dx = p[:, 0, 0] - p[:, 1, 0]
            assert dx.max() > 0.1 and dx.min() < -0.1
            assert np.all(p[:, 0, 1] < p[:, 1, 1])  # the right hand nearer the cameras (-y)
        else:
            assert np.median(p[:, 0, 0] - p[:, 1, 0]) > 0.15  # right on +x, left on -x
    other = TwoHandMotion(RIGHT, LEFT, seed=4).poses(t_ns)
    assert not np.array_equal(other, TwoHandMotion(RIGHT, LEFT, seed=3).poses(t_ns))
    with pytest.raises(ValueError, match="kind"):
        TwoHandMotion(RIGHT, LEFT, kind="juggle")
    with pytest.raises(ValueError, match="a right and a left hand"):
        TwoHandMotion(LEFT, RIGHT)


def test_render_hands_sequence_per_hand_truth():
    from sim.sequence import render_hands_sequence

    rig = load_rig(default_sim_rig_path())
    frames = list(render_hands_sequence([LEFT, RIGHT], 5, 2, rig, motion="crossing"))
    assert len(frames) == 2 * len(rig.cameras)
    ref = TwoHandMotion(RIGHT, LEFT, seed=5, kind="crossing")
    for ef in frames:
        assert [h.hand_id for h in ef.hands] == ["left", "right"] and ef.hand is LEFT
        assert [t.hand_id for t in ef.render.hands] == ["left", "right"]
        p = ref.poses(ef.t_ns)
        np.testing.assert_array_equal(ef.poses_world, p[[1, 0]])
        np.testing.assert_array_equal(ef.render.hands[1].pose_world, p[0])
        assert 0.45 <= ef.distance_m <= 0.8
        for k, t in enumerate(ef.render.hands):
            assert t.ring_centers_px.shape == (5, 2) and t.ring_visible_px.shape == (5,)
            labels_k = R.hand_labels(ef.render.labels, k)
            rings = (labels_k >= R.LABEL_RING_BASE) & (labels_k < R.LABEL_RING_BASE + 5)
            assert rings.sum() == t.ring_visible_px.sum()
        assert sum(t.ring_visible_px.sum() for t in ef.render.hands) > 0
    one = next(render_hands_sequence([RIGHT], 5, 1, rig))
    assert len(one.render.hands) == 1 and one.poses_world.shape == (1, 26)


def test_sim_source_with_two_gloves():
    from services.camera_agent.sources import SourceError
    from sim.source import SimSource

    cam = load_rig(default_sim_rig_path()).cameras["cam1"]
    src = SimSource(cam, RIGHT, seed=2, hands=[RIGHT, LEFT], two_hand_motion="clap")
    t = 1_800_000_000_400_000_000
    cap = src.capture(t)
    assert [(h["hand_id"], h["side"]) for h in cap.truth["hands"]] == [("right", "right"), ("left", "left")]
    want = TwoHandMotion(RIGHT, LEFT, seed=2, kind="clap").poses(t)
    np.testing.assert_array_equal(cap.truth["hands"][1]["pose_world"], want[1])
    np.testing.assert_array_equal(cap.truth["pose_world"], want[0])
    res = cap.truth["render"]
    assert len(res.hands) == 2 and set(np.unique(R.label_hand(res.labels))) == {-1, 0, 1}
    single = SimSource(cam, RIGHT, seed=2).capture(t)
    assert [h["hand_id"] for h in single.truth["hands"]] == ["right"]
    with pytest.raises(SourceError, match="hand_id"):
        SimSource(cam, RIGHT, hands=[RIGHT, RIGHT])


def test_left_obs_model_scores_the_rendered_left_glove_best():
    """The observation model of the left hand, on a render of the left glove (its rings as tip
    features, its glove as the silhouette), scores the true finger angles above perturbed ones."""
    from common.obs_model import CameraEvidence, ObservationModel
    from common.observation import CameraObservation

    cam = _front_camera()
    pose = mirror_pose_world(_pose(-0.05, 0.0, "relaxed"))
    res = R.render(pose, cam, LEFT, _grey(), noise_sigma=0)
    seen = res.ring_visible_px > 20
    assert seen.sum() >= 4
    obs = CameraObservation(cam.cam_id, 0, {}, res.ring_centroid_px[seen], np.eye(5)[seen],
                            res.ring_visible_px[seen].astype(float),
                            roi_xywh_px=(0, 0, cam.width_px, cam.height_px),
                            hand_mask=res.hand_mask.astype(np.uint8))
    root2cam = cam.world2cam @ forward_kinematics(pose, LEFT).root2parent
    ev = CameraEvidence.build(cam, root2cam, obs)
    model = ObservationModel(LEFT, kernel="numpy")
    truth = pose[6:].reshape(5, 4)
    fingers = np.flatnonzero(seen)
    for delta in (np.array([0.15, 0, 0, 0]), np.array([0, 0.2, 0, 0]), np.array([0, 0, 0.3, 0.2])):
        angles = np.concatenate([truth[fingers], LEFT.clip_fingers(truth + delta)[fingers]])
        total, _ = model.score(np.r_[fingers, fingers], angles, [ev])
        assert np.all(total[:len(fingers)] > total[len(fingers):]), delta
    # the right hand's model in the same root pose puts the fingers on the wrong side
    wrong, _ = ObservationModel(RIGHT, kernel="numpy").score(fingers, truth[fingers], [ev])
    right_side, _ = model.score(fingers, truth[fingers], [ev])
    assert np.sum(wrong) < np.sum(right_side)


def test_blob_hand_truth_tells_the_hands_rings_apart():
    """Blobs on either glove's rings get their finger and hand; blob_truth keeps hand 0's only."""
    from types import SimpleNamespace

    import cv2

    from sim.sequence import blob_hand_truth, blob_truth

    cam = _front_camera()
    res = R.render_hands([_pose(0.1, 0.0, "spread"), mirror_pose_world(_pose(0.1, 0.0, "spread"))], cam,
                         [RIGHT, LEFT], _grey(), noise_sigma=0)
    part = R.label_part(res.labels)
    rings = ((part >= R.LABEL_RING_BASE) & (part < R.LABEL_RING_BASE + 5)).astype(np.uint8)
    n, blobs = cv2.connectedComponents(rings)
    clutter = np.zeros_like(blobs)
    clutter[5:15, 5:15] = n  # one blob on the background
    blobs = np.where(clutter > 0, clutter, blobs)
    dbg = SimpleNamespace(blob_areas_px=np.zeros(n), roi0_xywh_px=(0, 0, cam.width_px, cam.height_px),
                          blob_labels_roi0=blobs)
    cls, hand_of = blob_hand_truth(dbg, res.labels)
    who = R.label_hand(res.labels)
    for b in range(1, n):
        pix = blobs == b
        if pix.sum() < 5:
            continue
        assert hand_of[b - 1] == np.bincount(who[pix]).argmax()
        assert cls[b - 1] == np.bincount(part[pix] - R.LABEL_RING_BASE).argmax()
    assert (cls[-1], hand_of[-1]) == (5, -1)
    assert set(hand_of[:-1].tolist()) == {0, 1}
    np.testing.assert_array_equal(blob_truth(dbg, res.labels), np.where(hand_of == 0, cls, 5))


def test_randomised_scene_with_two_gloves():
    """A randomised scene renders both gloves (scaled to the scene's hand length) with its own
    look; the per-hand ring truth matches the labels, also after the scene's occluder."""
    from sim.scene import RandomisedScene, draw_scene
    from sim.sequence import render_hands_sequence

    seed = next(s for s in range(3001, 3100) if draw_scene(s).occluder)
    rig = load_rig(default_sim_rig_path())
    frames = list(render_hands_sequence([RIGHT, LEFT], seed, 1, rig, motion="clap", scene="randomised"))
    sc = RandomisedScene(seed, RIGHT)
    assert [h.hand_length_m for h in frames[0].hands] == [sc.hand.hand_length_m] * 2
    assert frames[0].hands[1].side == "left" and frames[0].scene_seed == seed
    for ef in frames:
        assert ef.render.image_bgr.shape == (480, 640, 3) and "blur_sigma_px" in ef.render.info
        for k, t in enumerate(ef.render.hands):
            lab = R.hand_labels(ef.render.labels, k)
            for f in range(5):
                assert t.ring_visible_px[f] == np.count_nonzero(lab == R.ring_label(f))
        assert {0, 1} <= set(np.unique(R.label_hand(ef.render.labels)).tolist())
