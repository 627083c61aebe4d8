"""Issue 14, the wire half, piece by piece: fusion's camera table and its cap, which cameras
fusion waits for, the recorder's bounded tables and shared key check, and the sticky
reference camera of type1 (the fuzz over real Zenoh is tests/test_fuzz.py)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from common import keys
from common import messages as M
from common.hand_model import load_hand_model
from common.metrics import pose_in_frame
from common.obs_model import ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from common.sync import FrameSetSync
from services.fusion import service as fusion_service
from services.fusion.service import FusionService
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from services.recorder.recorder import OTHER_KEYS_TOPIC, UNKNOWN_KEYS_TOPIC, Recorder, RecorderConfig
from services.recorder.synthetic import SyntheticRig
from sim.motion import GloveMotion, segment_start_ns

HAND = load_hand_model()
MODEL = ObservationModel(HAND, prior=load_default_prior())
RIG = "hard"
CAM = SyntheticRig(1, jpeg_variants=1).cams[0]


def _service(mode: Mode = Mode.TYPE2, **kw) -> FusionService:
    tracker = Tracker(HAND, MODEL, TrackerConfig(mode=mode))
    return FusionService(tracker, mode, RIG, FrameSetSync(5_000_000, 40_000_000), **kw)


def _info(cam_id: str) -> M.CameraInfoMsg:
    return M.CameraInfoMsg.from_camera_model(dataclasses.replace(CAM, cam_id=cam_id), time.time_ns())


def _drops(service: FusionService) -> dict[str, int]:
    return {k: v for k, v in service.status_msg().counters.items() if k.startswith("drop.")}


# --- fusion's camera table -------------------------------------------------------------------------


def test_seventy_cameras_fill_the_table_and_the_status_stays_valid():
    service = _service()
    for i in range(70):
        service.on_info("", _info(f"c{i:02d}"))
    for i in range(70):
        service.on_alive(keys.alive_cam(RIG, f"t{i:02d}"), True)
    status = service.status_msg()
    assert len(status.cameras) == M.MAX_CAMERAS  # 64, the schema's cap: never 65
    assert M.decode(status.encode()) == status
    assert _drops(service) == {"drop.info.too_many_cameras": 6, "drop.alive.too_many_cameras": 70}
    assert len(service.sync.expected_cameras()) == 64  # the calibrated ones; tokens found no room
    # The cheap check refuses a new id before its payload is decoded; a known id passes.
    assert service.admit(keys.parse_key(keys.cam_features(RIG, "new0"))) == "too_many_cameras"
    assert service.admit(keys.parse_key(keys.cam_features(RIG, "c00"))) is None


def test_a_full_table_forgets_the_camera_silent_longest(monkeypatch):
    monkeypatch.setattr(fusion_service, "EVICT_AFTER_S", 0.05)
    service = _service(max_cameras=3)
    service.on_alive(keys.alive_cam(RIG, "live"), True)  # a live token is never forgotten
    service.on_info("", _info("old"))
    time.sleep(0.02)
    service.on_info("", _info("older_but_heard"))
    time.sleep(0.1)
    service.on_info("", _info("older_but_heard"))  # heard again: now the newest
    service.on_info("", _info("new"))
    service.housekeeping()  # the fusion thread drops the evicted camera's sync state
    assert set(service.status_msg().cameras) == {"live", "older_but_heard", "new"}
    assert service.counters["cameras_forgotten"] == 1
    assert "old" not in service.sync.expected_cameras() and "old" not in service.info_cameras


def test_bad_liveliness_keys_are_counted_and_register_nothing():
    service = _service()
    for key in (f"handtrack/{RIG}/alive/cam/a b", f"handtrack/{RIG}/alive/cam/" + "x" * 65,
                f"handtrack/{RIG}/alive/cam/café"):
        service.on_alive(key, True)
    assert _drops(service) == {"drop.alive.unknown_key": 3}
    assert service.status_msg().cameras == {}
    service.on_alive(keys.alive_cam(RIG, "never_up"), False)  # a DELETE of an unknown camera
    assert service.status_msg().cameras == {}


def test_token_less_cameras_are_waited_for_only_while_they_send(monkeypatch):
    monkeypatch.setattr(fusion_service, "DATA_TIMEOUT_S", 0.05)
    service = _service()
    service.on_info("", _info("quiet"))
    service.on_alive(keys.alive_cam(RIG, "tok"), True)
    assert service.sync.expected_cameras() == {"quiet"}  # tok: no calibration yet, not waited for
    assert service.status_msg().cameras == {"quiet": "sending", "tok": "up,no_info"}
    # tok's features are refused before decoding until its info arrives (fusion cannot use them)
    tok_features = keys.parse_key(keys.cam_features(RIG, "tok"))
    assert service.admit(tok_features) == "" and service.counters["waiting_for_info"] == 1
    service.on_info("", _info("tok"))
    assert service.admit(tok_features) is None
    assert service.sync.expected_cameras() == {"quiet", "tok"}
    time.sleep(0.1)
    service.housekeeping()
    assert service.sync.expected_cameras() == {"tok"}  # the token decides for tok
    assert service.status_msg().cameras["quiet"] == "stale"
    service.on_info("", _info("quiet"))  # it speaks again: waited for again
    assert "quiet" in service.sync.expected_cameras()
    service.on_alive(keys.alive_cam(RIG, "tok"), False)
    assert service.status_msg().cameras["tok"] == "down"
    assert "tok" not in service.sync.expected_cameras()


def test_a_rig_file_of_more_than_64_cameras_is_refused():
    many = {f"c{i}": dataclasses.replace(CAM, cam_id=f"c{i}") for i in range(65)}
    with pytest.raises(ValueError, match="at most 64"):
        _service(rig_cameras=many)


# --- the recorder: one key check, bounded tables ------------------------------------------------------


def test_recorder_counts_unknown_keys_bad_time_and_caps_cameras_and_topics(tmp_path):
    rec = Recorder(RecorderConfig(out=tmp_path / "r.mcap", rig=RIG, raw_only=True, fsync=False))
    now = time.time_ns()
    info = _info("c00")
    try:
        for chunk in ("a b", "café", "..", "cam0 ", "x" * 65):
            rec.enqueue(f"handtrack/{RIG}/cam/{chunk}/info", _info("fz0").encode(), now)
        far = dataclasses.replace(info, t_publish_ns=now + 3600 * 10**9)
        rec.enqueue(keys.cam_info(RIG, "c00"), far.encode(), now)  # bad_time: an hour ahead
        for i in range(66):  # 64 cameras are recorded; 2 are over the cap
            rec.enqueue(keys.cam_info(RIG, f"c{i:02d}"), _info(f"c{i:02d}").encode(), now)
        for i in range(300):  # garbage on 300 keys of new cameras: at most 256 per-key counters
            rec.enqueue(keys.cam_features(RIG, f"g{i:03d}"), b"\xc1", now)
    finally:
        stats = rec.stop(10)
    assert stats["recorded"] == 64
    assert stats["invalid_by_reason"] == {"unknown_key": 5, "bad_time": 1, "too_many_cameras": 302}
    assert stats["invalid_by_topic"][UNKNOWN_KEYS_TOPIC] == 5
    assert len(stats["invalid_by_topic"]) == 256 and stats["invalid_by_topic"][OTHER_KEYS_TOPIC] > 0


# --- the reference camera of type1 is sticky ----------------------------------------------------------


@pytest.fixture(scope="module")
def sequence():
    rig = load_rig(default_sim_rig_path())
    motion = GloveMotion(HAND, seed=4)  # both cameras see the dorsal marker throughout (test_tracker)
    t = segment_start_ns(motion, "open", 1_800_000_000_000_000_000) + 33_333_333 * np.arange(40)
    poses = motion.pose(t)
    rng = np.random.default_rng(3)
    obs = {cid: [ideal_observation(p, cam, HAND, int(x), 0.3, rng) for x, p in zip(t, poses, strict=True)]
           for cid, cam in rig.cameras.items()}
    return rig, t, poses, obs


def _root_error_m(result, rig, pose_world) -> float:
    truth = pose_in_frame(pose_world[None], rig.cameras[result.frame_id].world2cam)[0]
    return float(np.linalg.norm(result.pose[:3] - truth[:3]))


def test_type1_keeps_its_first_reference_when_a_smaller_id_appears(sequence):
    """Issue 14 item 11: cam1 alone first (cam0's info late), then both: still cam1's frame."""
    rig, t, poses, obs = sequence
    tracker = Tracker(HAND, MODEL, TrackerConfig(mode=Mode.TYPE1))
    res = []
    for k in range(len(t)):
        cams = {c: rig.cameras[c] for c in (("cam1",) if k < 10 else ("cam0", "cam1"))}
        res.append(tracker.step(int(t[k]), {c: obs[c][k] for c in cams}, cams))
    assert {r.frame_id for r in res} == {"cam1"} and not any(r.reference_changed for r in res)
    assert all(r.status == Status.TRACKING for r in res)
    # The root is cam1's own throughout, as with --reference-cam cam1: no jump when cam0 joins
    # (before the fix it moved to cam0's frame at frame 10).
    pinned = Tracker(HAND, MODEL, TrackerConfig(mode=Mode.TYPE1, reference_cam="cam1"))
    for k, r in enumerate(res):
        cams = {c: rig.cameras[c] for c in (("cam1",) if k < 10 else ("cam0", "cam1"))}
        ref = pinned.step(int(t[k]), {c: obs[c][k] for c in cams}, cams)
        assert np.allclose(r.pose[:6], ref.pose[:6]), k
    assert max(_root_error_m(r, rig, poses[k]) for k, r in enumerate(res)) < 0.05  # cam1's view: 43 mm
    # The reference loses the marker: the root comes through the learnt cam0 -> cam1 transform.
    blind = range(20, 30)
    tracker2 = Tracker(HAND, MODEL, TrackerConfig(mode=Mode.TYPE1, reference_cam=None))
    cams = dict(rig.cameras)
    res2 = []
    for k in range(len(t)):
        o = {c: obs[c][k] for c in cams}
        if k in blind:
            o["cam0"] = dataclasses.replace(o["cam0"], markers={})
        res2.append(tracker2.step(int(t[k]), o, cams))
    assert {r.frame_id for r in res2} == {"cam0"}
    assert all(r.status == Status.TRACKING for r in res2)
    assert max(_root_error_m(res2[k], rig, poses[k]) for k in blind) < 0.02
    assert tracker2.reference_changes == 0


def test_type1_changes_reference_only_after_the_hand_is_lost_and_says_so(sequence):
    rig, t, poses, obs = sequence
    tracker = Tracker(HAND, MODEL, TrackerConfig(mode=Mode.TYPE1, max_predict_s=0.1))
    res = []
    for k in range(len(t)):
        cams = {c: rig.cameras[c] for c in (("cam0",) if k < 10 else ("cam1",))}  # never both
        res.append(tracker.step(int(t[k]), {c: obs[c][k] for c in cams}, cams))
    changed = [k for k, r in enumerate(res) if r.reference_changed]
    assert len(changed) == 1 and tracker.reference_changes == 1 and tracker.reference_cam == "cam1"
    k = changed[0]
    assert all(r.frame_id == "cam0" for r in res[:k]) and all(r.frame_id == "cam1" for r in res[k:])
    # Before the change: predicted in cam0's frame, then lost; never cam1's root in cam0's name.
    assert [r.status for r in res[10:k]][:3] == [Status.PREDICTED] * 3
    assert res[k - 1].status == Status.LOST
    assert res[k].status == Status.TRACKING and _root_error_m(res[k], rig, poses[k]) < 0.01


def test_recorder_takes_a_seq_that_goes_back_as_a_restart_not_a_gap(tmp_path):
    rig = SyntheticRig(1, jpeg_variants=1)
    cam = rig.cams[0]
    rec = Recorder(RecorderConfig(out=tmp_path / "s.mcap", rig=RIG, raw_only=True, fsync=False))
    try:
        for seq in (5, 6, 9, 0, 1, 2):  # 7 and 8 lost; then the agent restarted from 0
            now = time.time_ns()
            msg = rig.features(cam, rig.pose_at(0.1 * seq), seq, now - 5_000_000)
            rec.enqueue(keys.cam_features(RIG, cam.cam_id), msg.encode(), now)
    finally:
        stats = rec.stop(10)
    assert stats["recorded"] == 6 and stats["invalid"] == 0
    assert stats["seq_gaps_by_topic"] == {keys.cam_features(RIG, cam.cam_id): 2}


def test_samples_after_stop_are_not_counted_as_drops(tmp_path):
    rec = Recorder(RecorderConfig(out=tmp_path / "late.mcap", rig=RIG, raw_only=True, fsync=False))
    assert rec.enqueue(keys.cam_info(RIG, "c00"), _info("c00").encode(), time.time_ns())
    stats = rec.stop(10)
    assert not rec.enqueue(keys.cam_info(RIG, "c00"), _info("c00").encode(), time.time_ns())  # in flight
    assert stats["recorded"] == 1 and rec.stats()["dropped"] == 0 and rec.stats()["received"] == 1


def test_a_camera_clock_ahead_within_the_skew_still_gives_valid_poses():
    """t_publish >= t_capture: fusion publishes at t_capture when a camera's clock is ahead."""
    rig = SyntheticRig(1, jpeg_variants=1)
    cam = rig.cams[0]
    service = _service()
    service.on_info("", M.CameraInfoMsg.from_camera_model(cam, time.time_ns()))
    ahead_ns = 500_000_000  # within the 1 s skew bound
    t_capture = time.time_ns() + ahead_ns
    feats = rig.features(cam, rig.pose_at(0.0), 0, t_capture)
    payload = feats.encode()
    assert M.decode(payload, "features", key_cam_id=cam.cam_id, now_ns=time.time_ns()) == feats  # accepted
    service.on_features("", feats)
    ready = service.sync.poll(time.monotonic_ns() + 10**9)
    pose = service.process(ready[-1])
    assert pose is not None and pose.t_publish_ns >= pose.t_capture_ns == t_capture
    assert M.decode(pose.encode()) == pose
