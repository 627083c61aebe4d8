"""`handtrack-process` on two rendered videos of one sim session: pairing, accuracy against the
tracker run in process on the same frames, offset estimation (a 26-frame start error), the
MCAP and the pose tables, `recorder export-video`, and bad inputs."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from common.hand_model import JOINT_DOF_NAMES, load_hand_model
from common.messages import decode
from common.obs_model import ObservationModel, load_default_prior
from common.rig import default_sim_rig_path, load_rig
from services.process import cli
from services.process.inputs import CameraInput
from services.recorder import cli as recorder_cli

FRAMES = 90  # 3 s at 30 fps
TRIM = 26  # frames cut from the start of cam1: a start-time error
FPS = 30.0
START_NS = 1_800_000_000_000_000_000


def _render_session(frames: int, fps: float):
    """Rendered frames of both rig cameras at the same instants, and the reference poses: the
    one place this test uses the simulator."""
    from sim.motion import GloveMotion, segment_start_ns
    from sim.source import SimSource

    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    motion = GloveMotion(hand, seed=7)
    t0 = segment_start_ns(motion, "open", START_NS)
    t_ns = t0 + int(round(1e9 / fps)) * np.arange(frames, dtype=np.int64)
    images = {cid: [SimSource(cam, hand, seed=7).capture(int(t)).image_bgr for t in t_ns]
              for cid, cam in rig.cameras.items()}
    return images, motion.pose(t_ns)


def _write_avi(path, images) -> None:
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    assert writer.isOpened()
    for img in images:
        writer.write(img)
    writer.release()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("videos")
    images, truth = _render_session(FRAMES, FPS)
    _write_avi(d / "cam0.avi", images["cam0"])
    _write_avi(d / "cam1.avi", images["cam1"])
    _write_avi(d / "cam1_trim.avi", images["cam1"][TRIM:])
    return d, truth


def _process(tmp, *args, name="out"):
    out = tmp / f"{name}.mcap"
    rc = cli.main(["--rig", str(default_sim_rig_path()), "--out", str(out), "--start-ns", str(START_NS),
                   "--no-progress", *args])
    return rc, out, json.loads(out.with_suffix(".poses.json").read_text())


def _finger_median(rows, truth, cam="cam0"):
    names = [f"{n}_rad" for n in JOINT_DOF_NAMES]
    ok = [r for r in rows if r["status"] != "lost"]
    est = np.array([[r[n] for n in names] for r in ok])
    ref = truth[[r[f"frame_{cam}"] for r in ok], 6:]
    return float(np.median(np.abs(est - ref)))


@pytest.fixture(scope="module")
def processed(session, tmp_path_factory):
    d, _truth = session
    tmp = tmp_path_factory.mktemp("out")
    rc, out, doc = _process(tmp, "--camera", f"cam0={d / 'cam0.avi'}", "--camera", f"cam1={d / 'cam1.avi'}",
                            "--jobs", "0")
    assert rc == 0
    return out, doc


def _in_process_tracker(d, truth) -> float:
    """The same frames decoded from the same files, through the agent's features and the wire
    codec into the Tracker directly (what fusion-service runs), frame k with frame k."""
    from services.camera_agent.agent import observation_to_msg
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from services.fusion.service import observation_from_msg
    from services.fusion.tracker import Mode, Tracker, TrackerConfig

    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    ex = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
    obs = {}
    for cid, cam in rig.cameras.items():
        obs[cid] = []
        for fr in CameraInput(cid, d / f"{cid}.avi").frames():
            o, _ = ex.extract(fr.image_bgr, cid, fr.t_file_ns)
            wire = observation_to_msg(o, fr.index, cam.width_px, cam.height_px, {}).encode()
            obs[cid].append(observation_from_msg(decode(wire)))
    tracker = Tracker(hand, ObservationModel(hand, prior=load_default_prior()),
                      TrackerConfig(mode=Mode.TYPE2))
    rows = []
    for k in range(FRAMES):
        res = tracker.step(START_NS + obs["cam0"][k].t_capture_ns, {c: obs[c][k] for c in obs}, rig.cameras)
        row = {f"{n}_rad": float(v) for n, v in zip(JOINT_DOF_NAMES, res.pose[6:], strict=True)}
        rows.append(row | {"status": res.status.value, "frame_cam0": k})
    return _finger_median(rows, truth)


def test_offline_pairs_every_frame_and_matches_the_tracker_in_process(session, processed):
    d, truth = session
    _out, doc = processed
    s = doc["summary"]
    poses = doc["poses"]
    assert s["frame_sets"] == FRAMES and s["frame_sets_all_cameras"] == FRAMES
    assert len(poses) == FRAMES
    # 100 % paired correctly: every set holds frame k of both files, at one instant.
    assert all(r["frame_cam0"] == r["frame_cam1"] for r in poses)
    assert all(r["t_cam0_ns"] == r["t_cam1_ns"] for r in poses)
    assert [r["frame_cam0"] for r in poses] == list(range(FRAMES))
    assert s["sync"]["late"] == s["sync"]["duplicate"] == s["sync"]["superseded"] == 0
    assert s["status"]["tracking"] >= 0.9 * FRAMES
    offline = _finger_median(poses, truth)
    direct = _in_process_tracker(d, truth)
    assert offline < 0.08, offline
    assert abs(offline - direct) <= 0.003, (offline, direct)  # same frames, same code
    # The offset check found nothing to warn about.
    assert s["start_offset_warnings"] == []
    assert s["offset_estimates"][0]["kind"] == "check"
    assert abs(s["offset_estimates"][0]["offset_frames"]) < 0.5


def test_find_offsets_detects_a_26_frame_start_error(session, tmp_path, capsys):
    d, truth = session
    rc, _out, doc = _process(tmp_path, "--camera", f"cam0={d / 'cam0.avi'}",
                             "--camera", f"cam1={d / 'cam1_trim.avi'}", "--find-offsets", "--no-frames")
    assert rc == 0
    err = capsys.readouterr().err
    s = doc["summary"]
    est = s["offset_estimates"][0]
    assert est["kind"] == "estimate" and est["used"]
    assert abs(est["offset_frames"] - TRIM) <= 1, est
    assert s["start_offset_warnings"] and s["start_offset_warnings"][0]["frames"] == TRIM
    assert "warning: cam1 starts 26 frames" in err and "cam0" in err
    both = [r for r in doc["poses"] if r["frame_cam0"] is not None and r["frame_cam1"] is not None]
    assert len(both) == FRAMES - TRIM
    assert all(r["frame_cam0"] - r["frame_cam1"] == TRIM for r in both)
    assert _finger_median(both, truth) < 0.08


def test_unnoticed_start_error_is_warned(session, tmp_path, capsys):
    d, _truth = session
    rc, _out, doc = _process(tmp_path, "--camera", f"cam0={d / 'cam0.avi'}",
                             "--camera", f"cam1={d / 'cam1_trim.avi'}", "--no-frames")
    assert rc == 0
    err = capsys.readouterr().err
    assert doc["summary"]["start_offset_warnings"][0]["frames"] == TRIM
    assert "warning: with the offsets given, cam1 looks 26 frames" in err
    assert "--offset cam1=+26f" in err


def test_mcap_and_tables(processed, capsys):
    out, doc = processed
    assert recorder_cli.main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    by_topic = {c["topic"]: c for c in info["channels"]}
    for cam in ("cam0", "cam1"):
        for stream in ("features", "frame"):
            assert by_topic[f"handtrack/default/cam/{cam}/{stream}"]["count"] == FRAMES
            assert by_topic[f"handtrack/default/cam/{cam}/{stream}"]["message_encoding"] == "msgpack"
        assert by_topic[f"handtrack/default/cam/{cam}/info"]["count"] >= 1
        assert by_topic[f"/{cam}/image"]["count"] == FRAMES
        assert by_topic[f"/{cam}/annotations"]["count"] == FRAMES
    assert by_topic["handtrack/default/fusion/pose"]["count"] == FRAMES
    assert by_topic["/hand/skeleton"]["count"] == FRAMES
    assert info["recorder_stats"]["dropped"] == 0
    cols = cli.table_columns(["cam0", "cam1"])
    assert doc["columns"] == cols
    for name in ("t_capture_ns", "t_s", "status", "cameras_used", "root_tx_m", "root_rz_rad",
                 "index_pip_rad", "thumb_ip_rad"):
        assert name in cols
    assert len([c for c in cols if c.endswith("_rad") and not c.startswith("root_")]) == 20
    with open(out.with_suffix(".poses.csv")) as f:
        table = list(csv.reader(f))
    assert table[0] == cols and len(table) == FRAMES + 1
    assert {r[cols.index("cameras_used")] for r in table[1:]} <= {"cam0;cam1", "cam0", "cam1", ""}
    assert table[1][cols.index("status")] in ("tracking", "predicted", "lost")


def test_export_video_round_trip(processed, tmp_path, capsys):
    out, doc = processed
    avi, png = tmp_path / "cam1.avi", tmp_path / "cam1"
    assert recorder_cli.main(["export-video", str(out), "--camera", "cam1", "--out", str(avi)]) == 0
    assert recorder_cli.main(["export-video", str(out), "--camera", "cam1", "--out", str(png),
                              "--format", "png"]) == 0
    assert f"wrote {FRAMES} frames of cam1" in capsys.readouterr().out
    video = CameraInput("cam1", avi)
    assert video.time_base.startswith("container") and abs(video.fps - FPS) < 1e-6
    assert len(list(video.frames())) == FRAMES
    folder = CameraInput("cam1", png)
    assert folder.time_base == "file names"
    stamps = [fr.t_file_ns for fr in folder.frames()]
    assert stamps == [r["t_cam1_ns"] for r in doc["poses"]]  # the recorded capture times, exactly
    assert recorder_cli.main(["export-video", str(out), "--camera", "cam7", "--out", str(avi)]) == 2


@pytest.mark.parametrize("case", ["missing", "not_in_rig", "bad_offset", "unreadable", "bad_spec",
                                  "wrong_size", "bad_classifier"])
def test_bad_inputs_exit_2_with_one_line(session, tmp_path, capsys, case):
    d, _truth = session
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(b"not a video" * 100)
    small = tmp_path / "small.avi"
    _write_avi(small, [np.zeros((240, 320, 3), np.uint8)] * 3)
    cams = {"wrong_size": ["cam0=" + str(d / "cam0.avi"), "cam1=" + str(small)],
            "bad_classifier": ["cam0=" + str(d / "cam0.avi")],
            "missing": ["cam0=" + str(d / "cam0.avi"), "cam1=" + str(tmp_path / "nope.avi")],
            "not_in_rig": ["cam0=" + str(d / "cam0.avi"), "cam5=" + str(d / "cam1.avi")],
            "bad_offset": ["cam0=" + str(d / "cam0.avi"), "cam1=" + str(d / "cam1.avi")],
            "unreadable": ["cam0=" + str(d / "cam0.avi"), "cam1=" + str(garbage)],
            "bad_spec": ["cam0" + str(d / "cam0.avi")]}[case]
    extra = {"bad_offset": ["--offset", "cam1=12.5 parsecs"],
             "bad_classifier": ["--ring-classifier", str(garbage)]}.get(case, [])
    argv = ["--rig", str(default_sim_rig_path()), "--out", str(tmp_path / "x.mcap"), "--no-progress", *extra]
    for c in cams:
        argv += ["--camera", c]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handtrack-process: error: "), err
    expect = {"missing": "no such file", "not_in_rig": "cam5", "bad_offset": "parsecs",
              "unreadable": "not a video", "bad_spec": "CAM=VALUE", "wrong_size": "320x240",
              "bad_classifier": "garbage.avi"}[case]
    assert expect in err[0]
    assert not (tmp_path / "x.mcap").exists()


def test_recorder_replay_publishes_the_processed_streams(processed):
    """The raw channels replay into Zenoh as a live rig's would: every features message, with the
    capture times of the pose table."""
    import threading
    import time

    from common.transport import find_free_tcp_port, loopback_config, open_session
    from services.recorder.replay import ReplayOptions, replay

    out, doc = processed
    got: dict[str, list[int]] = {"cam0": [], "cam1": []}
    lock = threading.Lock()

    def on_features(sample):
        msg = decode(sample.payload.to_bytes())
        with lock:
            got[msg.cam_id].append(msg.t_capture_ns)

    port = find_free_tcp_port()
    with open_session(loopback_config(listen_port=port)) as sub_session:
        sub_session.declare_subscriber("handtrack/default/cam/*/features", on_features)
        with open_session(loopback_config(connect_ports=[port])) as pub_session:
            sent = replay(out, pub_session, ReplayOptions(rate=0.0, topics=("handtrack/*/cam/*/features",),
                                                          progress=False, wait_s=5.0))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and sum(map(len, got.values())) < 2 * FRAMES:
            time.sleep(0.05)
    assert sent == 2 * FRAMES
    for cam in ("cam0", "cam1"):
        assert sorted(got[cam]) == [r[f"t_{cam}_ns"] for r in doc["poses"]]


def _synthetic_tracks(phase_ns: int, frames: int = 150, flash_at: int | None = None):
    """Rays of two sim-rig cameras to a marker moving like the sim hand (sinusoids, a few cm),
    cam1 exposing `phase_ns` after cam0; both files start at file time 0."""
    from services.process.offsets import Track

    rig = load_rig(default_sim_rig_path())
    rng = np.random.default_rng(3)
    period = 1e9 / FPS

    def position(t_ns):
        t = np.asarray(t_ns, float)[:, None] / 1e9
        return np.array([0.06, 0.04, 0.05]) * np.sin(2 * np.pi * np.array([0.37, 0.51, 0.29]) * t + [0, 1, 2])

    tracks = []
    for cid, phase in (("cam0", 0), ("cam1", phase_ns)):
        cam = rig.cameras[cid]
        t_file = np.round(np.arange(frames) * period).astype(np.int64)
        centre = np.asarray(cam.cam2world)[:3, 3]
        d = position(t_file + phase) - centre
        rays = d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 5e-4, (frames, 3))  # ~0.3 px
        rays[rng.random(frames) < 0.3] = np.nan  # marker not seen
        bright = 100 + rng.normal(0, 0.5, frames)
        if flash_at is not None:
            bright[(t_file + phase) >= flash_at] += 40
        tracks.append(Track(t_file, np.full((frames, 3), np.nan), rays[:, None, :], centre, bright, period))
    return tracks


@pytest.mark.parametrize("phase_ms", [12.5, -7.0, 26 * 1e3 / FPS])
def test_offset_estimate_from_marker_rays_is_sub_frame(phase_ms):
    from services.process.offsets import estimate_offset

    a, b = _synthetic_tracks(int(phase_ms * 1e6))
    est = estimate_offset("cam0", a, "cam1", b, 3e9)
    assert est.signal == "world" and est.confidence > 0.5
    assert abs(est.offset_ns / 1e6 - phase_ms) <= 2.0, est  # the fine search steps a tenth of a frame
    assert (est.whole_frames == 26) == (abs(phase_ms - 26 * 1e3 / FPS) < 1e-6)


def test_offset_estimate_from_a_flash_without_extrinsics():
    from services.process.offsets import estimate_offset

    a, b = _synthetic_tracks(int(400e6), flash_at=int(2.5e9))
    a.rays_world = b.rays_world = None
    est = estimate_offset("cam0", a, "cam1", b, 3e9)
    assert est.signal == "brightness"
    assert abs(est.offset_ns / 1e6 - 400.0) <= 1e3 / FPS, est  # a step is located to the frame


def test_parse_offset_units():
    from services.process.inputs import InputError, parse_offset

    period = 1e9 / 30
    assert parse_offset("+12.5ms", period) == 12_500_000
    assert parse_offset("-3f", period) == -100_000_000
    assert parse_offset("0.2s", period) == 200_000_000
    assert parse_offset("250us", period) == 250_000
    for bad in ("12", "ms", "+-3f", "3 frames", "nanms"):
        with pytest.raises(InputError):
            parse_offset(bad, period)


def test_export_video_fills_empty_frame_slots(tmp_path, capsys):
    """A camera that skipped a slot: the video repeats the frame before, so its index / fps time
    base stays the recording's clock; PNGs keep the recorded frames only."""
    from common.messages import FrameMsg, ImageEncoding
    from services.process.pipeline import OfflineRecording

    path = tmp_path / "gap.mcap"
    rec = OfflineRecording(path, "default", load_hand_model(), False, {})
    period = 50_000_000
    for k in (0, 1, 3, 4):  # slot 2 missing
        img = np.full((48, 64, 3), 40 * k, np.uint8)
        ok, buf = cv2.imencode(".jpg", img)
        t = START_NS + k * period
        rec.write("handtrack/default/cam/cam0/frame",
                  FrameMsg("cam0", k, t, t, 64, 48, ImageEncoding.JPEG, buf.tobytes()), t)
    rec.close({})
    avi = tmp_path / "gap.avi"
    assert recorder_cli.main(["export-video", str(path), "--camera", "cam0", "--out", str(avi)]) == 0
    assert "1 empty frame slots filled" in capsys.readouterr().out
    levels = [int(round(fr.image_bgr.mean() / 40)) for fr in CameraInput("cam0", avi).frames()]
    assert levels == [0, 1, 1, 3, 4]
    raw = tmp_path / "raw.avi"
    assert recorder_cli.main(["export-video", str(path), "--camera", "cam0", "--out", str(raw),
                              "--no-fill-gaps"]) == 0
    assert len(list(CameraInput("cam0", raw).frames())) == 4


def test_image_folder_time_bases(tmp_path):
    img = np.zeros((48, 64, 3), np.uint8)
    plain, stamped = tmp_path / "plain", tmp_path / "stamped"
    plain.mkdir()
    stamped.mkdir()
    for k in range(3):
        cv2.imwrite(str(plain / f"frame{k:04d}.png"), img)
        cv2.imwrite(str(stamped / f"{k:06d}_{START_NS + k * 40_000_000}.png"), img)
    a = CameraInput("cam0", plain)
    assert a.time_base == "index / 30 fps" and [f.t_file_ns for f in a.frames()] == [0, 33333333, 66666667]
    b = CameraInput("cam0", plain, fps=25.0)
    assert [f.t_file_ns for f in b.frames()] == [0, 40_000_000, 80_000_000]
    c = CameraInput("cam0", stamped)
    assert c.time_base == "file names" and abs(c.fps - 25.0) < 1e-9
    assert [f.t_file_ns for f in c.frames()] == [START_NS + k * 40_000_000 for k in range(3)]
    assert c.size_px == (64, 48)
