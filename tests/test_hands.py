"""Several hands in one rig (issue 19): routing of fingertip candidates, occluders, the
multi-hand tracker, the service's per-hand output, and fusion of two hands over real Zenoh."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from common import keys
from common.config import ConfigError
from common.geometry import pose_to_transform
from common.hand_model import load_default_hand
from common.messages import decode
from common.obs_model import CameraEvidence, ObservationModel, ObsModelConfig, load_default_prior
from common.observation import ideal_observation
from common.occluders import hand_occluder
from common.rig import default_sim_rig_path, load_rig
from common.sync import FrameSet, FrameSetSync
from common.transport import declare_publisher, find_free_tcp_port, loopback_config, open_session
from services.camera_agent.agent import observation_to_msg
from services.eval.hands_eval import merge_observations, second_hand, two_hand_poses
from services.fusion.hands import MultiHandTracker, check_hands, reach_spheres, route_tips
from services.fusion.service import FusionService
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from services.lifecycle import stop_processes

RIG = "handstest"


@pytest.fixture(scope="module")
def setup():
    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    t_ns, truths = two_hand_poses(hands, 7, 40)
    return hands, rig, t_ns, truths


def _tracker(hand, prior, mode=Mode.TYPE2):
    return Tracker(hand, ObservationModel(hand, prior=prior), TrackerConfig(mode=mode, reference_cam="cam0"))


def _root2cam(pose, cam):
    return cam.world2cam @ pose_to_transform(pose[3:6], pose[0:3])


def test_candidates_go_to_the_hand_whose_finger_reaches_them(setup):
    hands, rig, t_ns, truths = setup
    cam = rig.cameras["cam0"]
    k = 0
    obs = [ideal_observation(truths[i][k], cam, hands[i], int(t_ns[k])) for i in range(2)]
    merged = merge_observations(obs)
    for i in range(2):
        centres, radii = reach_spheres(hands[i])
        routed = route_tips(merged, centres, radii, _root2cam(truths[i][k], cam), cam)
        own = obs[i].tip_centers_px
        # every ring of the hand stays, with its own finger's probability
        for c, p in zip(own, obs[i].tip_probs, strict=True):
            j = np.flatnonzero(np.all(routed.tip_centers_px == c, axis=1))
            assert len(j) == 1 and routed.tip_probs[j[0]] @ p == 1.0
        # the other hand's rings stay only where a finger of the same colour reaches them
        assert len(routed.tip_centers_px) < len(merged.tip_centers_px)
        assert np.all(routed.tip_probs.sum(axis=1) > 0)
    # a candidate of the index colour at the far corner of the image belongs to neither hand
    far = replace(merged, tip_centers_px=np.array([[2.0, 2.0]]), tip_probs=np.eye(5)[[1]],
                  tip_areas_px=np.ones(1))
    centres, radii = reach_spheres(hands[0])
    assert route_tips(far, centres, radii, _root2cam(truths[0][0], cam), cam).n_tips == 0
    # a candidate at the thumb's ring with the little finger's colour loses that class there
    thumb = obs[0].tip_centers_px[np.argmax(obs[0].tip_probs[:, 0])]
    little_tip = replace(merged, tip_centers_px=thumb[None], tip_probs=np.array([[0.5, 0, 0, 0, 0.5]]),
                         tip_areas_px=np.ones(1))
    routed = route_tips(little_tip, centres, radii, _root2cam(truths[0][0], cam), cam)
    assert routed.n_tips == 1 and routed.tip_probs[0, 0] == 0.5


def test_duplicate_marker_or_hand_ids_are_refused():
    right = load_default_hand("right")
    with pytest.raises(ConfigError, match="palm-marker ids unique"):
        check_hands([right, second_hand(right, "other", (0, 9))])
    with pytest.raises(ConfigError, match="hand_id"):
        check_hands([right, second_hand(right, "right", (4, 5))])
    assert check_hands([right, load_default_hand("left")]) == ["right", "left"]


def test_a_hand_in_front_hides_the_rings_behind_it(setup):
    hands, rig, t_ns, truths = setup
    cam = rig.cameras["cam0"]
    hand = hands[0]
    pose = truths[0][0].copy()
    # hand B: the same hand 12 cm nearer the camera along the line of sight to hand A's root
    T_a = _root2cam(pose, cam)
    T_b = T_a.copy()
    T_b[:3, 3] *= 1.0 - 0.12 / np.linalg.norm(T_a[:3, 3])
    raster = hand_occluder(hand, T_b, pose[6:].reshape(5, 4), cam)
    ring_cam = (np.c_[hand.base2root[:, :3, 3], np.ones(5)] @ T_a.T)[:, :3]  # A's MCPs, behind B's palm
    assert raster.hides(cam.project(ring_cam), ring_cam[:, 2]).sum() >= 3
    nearer = ring_cam * 0.7  # the same rays, in front of B
    assert not raster.hides(cam.project(nearer), nearer[:, 2]).any()
    # the tip term takes back q for each ring shown but hidden by the other hand
    model = ObservationModel(hand, ObsModelConfig(occlusion_aware_tip=True), kernel="numpy")
    obs = ideal_observation(pose, cam, hand, 0)
    obs = replace(obs, tip_centers_px=np.zeros((0, 2)), tip_probs=np.zeros((0, 5)), tip_areas_px=np.zeros(0))
    fingers = np.arange(5)
    angles = pose[6:].reshape(5, 4)
    plain, _ = model.score(fingers, angles, [CameraEvidence.build(cam, T_a, obs)])
    hidden, _ = model.score(fingers, angles, [CameraEvidence.build(cam, T_a, replace(obs, occluder=raster))])
    gain = (hidden - plain) / -np.log(model.config.tip_q)
    assert np.all(np.isclose(gain, np.round(gain))) and gain.sum() >= 2, gain


def test_two_hands_are_tracked_at_once_and_one_hand_is_unchanged(setup):
    hands, rig, t_ns, truths = setup
    prior = load_default_prior()
    cams = dict(rig.cameras)
    feats = {cid: [merge_observations([ideal_observation(truths[i][k], cam, hands[i], int(t_ns[k]))
                                       for i in range(2)]) for k in range(len(t_ns))]
             for cid, cam in cams.items()}
    multi = MultiHandTracker(hands, [_tracker(h, prior) for h in hands])
    errs = [[], []]
    for k in range(len(t_ns)):
        res = multi.step(int(t_ns[k]), {c: feats[c][k] for c in cams}, cams)
        for i in range(2):
            assert res[i].status == Status.TRACKING
            errs[i].append(np.abs(res[i].pose - truths[i][k]))
            # never nearer the other hand's root than its own
            own = np.linalg.norm(res[i].pose[:3] - truths[i][k][:3])
            assert own < 0.005 and own < np.linalg.norm(res[i].pose[:3] - truths[1 - i][k][:3])
    for i in range(2):
        assert np.median(np.array(errs[i])[:, 6:]) < 0.05
    assert multi.counters[1]["tracking"] == len(t_ns)
    # one hand: the tracker's own step, bit for bit
    own = {cid: [ideal_observation(truths[0][k], cam, hands[0], int(t_ns[k])) for k in range(5)]
           for cid, cam in cams.items()}
    single, plain = MultiHandTracker([hands[0]], [_tracker(hands[0], prior)]), _tracker(hands[0], prior)
    for k in range(5):
        a = single.step(int(t_ns[k]), {c: own[c][k] for c in cams}, cams)[0]
        b = plain.step(int(t_ns[k]), {c: own[c][k] for c in cams}, cams)
        assert np.array_equal(a.pose, b.pose)


def test_service_publishes_one_pose_per_hand_and_a_status_section(setup):
    hands, rig, t_ns, truths = setup
    prior = load_default_prior()
    multi = MultiHandTracker(hands, [_tracker(h, prior) for h in hands])
    service = FusionService(multi, Mode.TYPE2, RIG, FrameSetSync(5_000_000, 40_000_000), dict(rig.cameras))
    for k in range(3):
        items = {cid: observation_to_msg(merge_observations(
            [ideal_observation(truths[i][k], cam, hands[i], int(t_ns[k])) for i in range(2)]), k,
            cam.width_px, cam.height_px, {}) for cid, cam in rig.cameras.items()}
        fs = FrameSet(int(t_ns[k]), items, {c: int(t_ns[k]) for c in items}, (), True, 0, 0)
        msgs = service.process_all(fs)
    assert [(m.hand_id, m.side, m.seq) for m in msgs] == [("right", "right", 3), ("left", "left", 3)]
    assert np.linalg.norm(msgs[1].to_pose_vector()[:3] - truths[1][2][:3]) < 0.005
    st = service.status_msg()
    assert st.detail["hands"] == 2 and st.detail["hand.left.state"] == "tracking"
    assert st.detail["hand.left.side"] == "left" and st.counters["hand.right.tracking"] == 3


def _features_publisher(session, hands, rig, motions_t, stop: threading.Event, fps: float = 15.0):
    pubs = {cid: declare_publisher(session, keys.cam_features(RIG, cid)) for cid in rig.cameras}
    seq = 0
    while not stop.is_set():
        t = time.time_ns()
        poses = motions_t(np.array([t], np.int64))
        for cid, cam in rig.cameras.items():
            obs = merge_observations([ideal_observation(p[0], cam, h, t)
                                      for h, p in zip(hands, poses, strict=True)])
            pubs[cid].put(observation_to_msg(obs, seq, cam.width_px, cam.height_px, {}))
        seq += 1
        time.sleep(max(0.0, 1.0 / fps - (time.time_ns() - t) / 1e9))


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Until `proc` accepts TCP connections on `port` (a loaded machine imports slowly)."""
    import socket

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"fusion-service not listening on {port} after {timeout_s} s")


def test_two_hands_over_zenoh(tmp_path):
    """Fusion with two hands and the recorder, as processes on real Zenoh: both poses on their
    keys, near the truth, and both hands recorded raw and drawn in the Foxglove view."""
    from mcap_checks import decode_protobuf, read_messages

    from sim.motion import GloveMotion, MotionConfig

    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    motions = [GloveMotion(h, seed=7 + k, config=MotionConfig(centre_world_m=((-1) ** (k + 1) * 0.08, 0, 0)))
               for k, h in enumerate(hands)]
    port = find_free_tcp_port()
    fusion = subprocess.Popen([sys.executable, "-m", "services.fusion.service", "--mode", "type2",
                               "--rig", str(default_sim_rig_path()), "--hand", "right", "--hand", "left",
                               "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
                               "--rig-name", RIG, "--log-level", "WARNING"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "two_hands.mcap"
    recorder = None
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_pose(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append(decode(sample.payload.to_bytes()))

    stop = threading.Event()
    try:
        _wait_listening(port, fusion)
        recorder = subprocess.Popen([sys.executable, "-m", "services.recorder", "--out", str(out),
                                     "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
                                     "--rig-name", RIG, "--hand", "right", "--hand", "left",
                                     "--log-level", "WARNING"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        with open_session(loopback_config(connect_ports=[port])) as session:
            session.declare_subscriber(keys.fusion_pose_all(RIG), on_pose)
            time.sleep(2.0)  # the recorder's subscription (a loaded machine imports slowly)
            th = threading.Thread(target=_features_publisher, daemon=True,
                                  args=(session, hands, rig, lambda t: [m.pose(t) for m in motions], stop))
            th.start()
            time.sleep(6.0)
            stop.set()
            th.join(timeout=5)
    finally:
        stop_processes([p for p in (recorder, fusion) if p is not None])
    assert fusion.returncode == 0, fusion.stderr.read()[-2000:]
    assert recorder.returncode == 0, recorder.stderr.read()[-2000:]
    bare, left = keys.fusion_pose(RIG), keys.fusion_pose(RIG, "left")
    messages = read_messages(out)
    topics = {ch.topic for _, ch, _ in messages}
    assert {bare, left, "/hand/joints", "/hand/joints/left", "/hand/skeleton"} <= topics, sorted(topics)
    entities = {e.id: e for _, upd in decode_protobuf(messages)["/hand/skeleton"] for e in upd.entities}
    assert {"fused", "fused/left"} <= set(entities)
    assert {kv.key: kv.value for kv in entities["fused/left"].metadata}["side"] == "left"
    assert set(got) == {bare, left}, set(got)
    expected = ((bare, "right", "right", motions[0]), (left, "left", "left", motions[1]))
    for key, hand_id, side, motion in expected:
        msgs = [m for m in got[key] if m.status == "tracking"]
        assert len(msgs) > 30, (key, len(msgs))
        assert {(m.hand_id, m.side) for m in got[key]} == {(hand_id, side)}
        truth = motion.pose(np.array([m.t_capture_ns for m in msgs], np.int64))
        est = np.array([m.to_pose_vector() for m in msgs])
        assert np.median(np.linalg.norm(est[:, :3] - truth[:, :3], axis=1)) < 0.005
        assert np.median(np.abs(est[:, 6:] - truth[:, 6:])) < 0.08


def test_agent_merges_every_gloves_features():
    from services.camera_agent.multi import merge_features

    a = replace(ideal_observation(np.zeros(26), load_rig(default_sim_rig_path()).cameras["cam0"],
                                  load_default_hand("right"), 0),
                markers={0: np.zeros((4, 2))}, tip_centers_px=np.array([[10.0, 10.0], [50.0, 50.0]]),
                tip_probs=np.eye(5)[[0, 1]], tip_areas_px=np.ones(2), roi_xywh_px=(0, 0, 60, 60),
                hand_mask=np.ones((60, 60), np.uint8), edges=np.zeros((60, 60), np.uint8))
    b = replace(a, markers={2: np.ones((4, 2))}, tip_centers_px=np.array([[50.5, 50.0], [200.0, 100.0]]),
                tip_probs=np.eye(5)[[2, 3]], roi_xywh_px=(100, 40, 120, 80),
                hand_mask=np.ones((80, 120), np.uint8), edges=np.ones((80, 120), np.uint8))
    m = merge_features([a, b])
    assert sorted(m.markers) == [0, 2]
    assert m.n_tips == 3 and m.tip_probs[1, 1] == 1.0  # the blob both found kept once, the first glove's
    assert m.roi_xywh_px == (0, 0, 220, 120)
    assert m.hand_mask.shape == (120, 220) and m.hand_mask.sum() == 60 * 60 + 80 * 120
    assert m.edges[40:120, 100:220].all() and not m.edges[:40].any()


def test_agent_publishes_both_gloves_of_a_rendered_frame():
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.multi import MultiGloveExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.source import SimSource

    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    clf = RingClassifier.load(default_classifier_path())
    seen = set()
    for cid, cam in rig.cameras.items():
        cap = SimSource(cam, hands[0], seed=7, hands=hands).capture(10**18)
        extractor = MultiGloveExtractor([FeatureExtractor(h, clf) for h in hands])
        obs, _ = extractor.extract(cap.image_bgr, cid, 10**18)
        seen |= set(obs.markers)
        assert obs.n_tips >= 2 and obs.roi_xywh_px is not None
    assert seen & {0, 1} and seen & {2, 3}, seen  # each glove's markers, from the cameras that see them


def test_compiled_hidden_ring_count_matches_numpy(setup):
    from common.occluders import hidden_kernel

    if hidden_kernel() is None:
        pytest.skip("numba not available")
    hands, rig, t_ns, truths = setup
    cam = replace(rig.cameras["cam0"], dist=np.array([-0.2, 0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0]))
    hand = hands[0]
    pose = truths[0][0]
    T_a = _root2cam(pose, cam)
    T_b = T_a.copy()
    T_b[:3, 3] *= 1.0 - 0.12 / np.linalg.norm(T_a[:3, 3])
    raster = hand_occluder(hand, T_b, pose[6:].reshape(5, 4), cam)
    rng = np.random.default_rng(3)
    fingers = rng.integers(0, 5, 400)
    lim = hand.limits_rad[fingers]
    angles = rng.uniform(lim[..., 0], lim[..., 1])
    obs = replace(ideal_observation(pose, cam, hand, 0), occluder=raster)
    ev = [CameraEvidence.build(cam, T_a, obs)]
    counts = {}
    for kernel in ("auto", "numpy"):
        model = ObservationModel(hand, ObsModelConfig(occlusion_aware_tip=True), kernel=kernel)
        counts[kernel] = model._hidden_by_others(ev, model.finger_points(fingers, angles))
    assert counts["numpy"].sum() > 20  # the test sees hidden rings at all
    assert np.array_equal(counts["auto"], counts["numpy"])


def test_a_glove_without_its_marker_never_takes_the_other_gloves_segment():
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.source import SimSource

    hands = [load_default_hand("right"), load_default_hand("left")]
    cam = load_rig(default_sim_rig_path()).cameras["cam1"]
    clf = RingClassifier.load(default_classifier_path())
    blind = second_hand(hands[1], "blind", (8, 9))  # a left glove whose markers are never seen
    image = SimSource(cam, hands[0], seed=7, hands=hands).capture(10**18).image_bgr
    right, _ = FeatureExtractor(hands[0], clf).extract(image, "cam1", 0)
    assert right.markers
    centre = np.mean([c.mean(axis=0) for c in right.markers.values()], axis=0)

    def holds_right_marker(dbg):
        x, y, w, h = dbg.roi0_xywh_px
        return x <= centre[0] <= x + w and y <= centre[1] <= y + h

    _, alone = FeatureExtractor(blind, clf).extract(image, "cam1", 0)
    assert alone.marker_source == "glove_estimate" and holds_right_marker(alone)  # the largest blob
    _, claimed = FeatureExtractor(blind, clf).extract(image, "cam1", 0, claimed=right.markers)
    assert claimed.roi0_xywh_px is None or not holds_right_marker(claimed)


def test_a_candidate_at_the_other_hands_ring_is_not_this_hands():
    from services.fusion.hands import explained_by_other

    own = np.array([[100.0, 100.0]] * 5)
    other = np.array([[300.0, 100.0]] * 5)
    other[1] = np.nan  # behind the camera: explains nothing
    px_per_m = np.full(5, 1000.0)  # 2 cm = 20 px, 5 cm = 50 px
    tips = np.array([[305.0, 100.0], [330.0, 100.0], [120.0, 100.0]])
    hit = explained_by_other(tips, own, px_per_m, other, px_per_m)
    assert hit[0].tolist() == [True, False, True, True, True]
    assert not hit[1].any()  # 30 px from the other's ring: not explained
    assert not hit[2].any()  # at this hand's own ring
