"""From nothing to a calibrated rig on the simulator, as on hardware: the quality gates that
refuse a poor set of views, the live commands' errors, `label`, the wizard's resume, and the
full-length wizard run (HANDTRACK_SETUP_E2E=1). The short run of the whole path, with live
intrinsics and extrinsics from agents over real Zenoh, is tests/test_rig_path.py."""

from __future__ import annotations

import json
import os
import time

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.camera import CameraModel
from common.geometry import invert_transform
from common.rig import default_sim_rig_path, load_rig, rig_to_toml
from common.transport import find_free_tcp_port
from services.calibrate import cli
from services.calibrate.board import BoardSpec, random_intrinsics_views, render_board
from services.calibrate.intrinsics import calibrate_intrinsics, detect_all
from services.calibrate.quality import intrinsics_quality
from sim.render import make_background

SIM_RIG = load_rig(default_sim_rig_path())


def _board_folder(folder, cam: CameraModel, n: int, seed: int, **view_kw) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    spec = BoardSpec()
    bg = make_background(cam.width_px, cam.height_px, [seed, 7])
    rng = np.random.default_rng(seed)
    images = [render_board(spec, cam, v, background=bg, rng=rng).image_bgr
              for v in random_intrinsics_views(spec, cam, n, seed=seed, min_visible=0.5, **view_kw)]
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / f"view{i:03d}.png"), im)
    return images


def _zenoh(port: int) -> list[str]:
    return ["--rig-name", "setup", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]


def test_agent_without_a_rig_points_to_calibration_mode(tmp_path, capsys):
    from services.camera_agent import agent

    (tmp_path / "a.png").write_bytes(cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))[1].tobytes())
    assert agent.main(["--id", "cam0", "--source", str(tmp_path)]) == 2
    assert "--calibration" in capsys.readouterr().err


def test_a_poor_set_of_views_is_refused_with_what_to_capture(tmp_path, capsys):
    cam = SIM_RIG.cameras["cam0"]
    # Far and nearly fronto-parallel: the board stays small and square-on.
    _board_folder(tmp_path / "poor", cam, 12, seed=5, dist_m=(0.75, 0.9), max_tilt_rad=0.12)
    out = tmp_path / "rig.toml"
    assert cli.main(["intrinsics", "--images", str(tmp_path / "poor"), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert "calibration refused" in captured.err and "tilt the board" in captured.err
    assert "coverage of the image" in captured.out and "REFUSED" in captured.out
    assert not out.exists()
    assert cli.main(["intrinsics", "--images", str(tmp_path / "poor"), "--out", str(out),
                     "--accept-poor"]) == 0
    assert out.exists()


def test_implausible_distortion_is_refused():
    cam = SIM_RIG.cameras["cam0"]
    spec = BoardSpec()
    bg = make_background(640, 480, [1, 7])
    rng = np.random.default_rng(1)
    images = [render_board(spec, cam, v, background=bg, rng=rng).image_bgr
              for v in random_intrinsics_views(spec, cam, 12, seed=1, min_visible=0.5)]
    names, dets, size = detect_all(images, spec, progress=False)
    res = calibrate_intrinsics(names, dets, size, spec)
    assert intrinsics_quality(res, dets, size, spec).ok
    bad = res.camera.dist.copy()
    bad[4] = -1.66  # the k3 of issue 17's poor set
    res.camera = CameraModel("cam0", 640, 480, res.camera.K, bad)
    q = intrinsics_quality(res, dets, size, spec)
    assert not q.ok and any("k3 = -1.660" in f for f in q.failures)


def test_extrinsics_live_without_agents_fails_fast(tmp_path, capsys):
    rig_in = tmp_path / "intr.toml"
    rig_in.write_text(rig_to_toml(SIM_RIG))
    t0 = time.monotonic()
    rc = cli.main(["extrinsics", "--live", "--rig", str(rig_in), "--no-frames-s", "1.5",
                   "--out", str(tmp_path / "rig.toml"), *_zenoh(find_free_tcp_port())])
    assert rc == 2 and time.monotonic() - t0 < 10
    err = capsys.readouterr().err
    assert "no frames on" in err and "--calibration" in err


@pytest.mark.parametrize("target", ["board", "markers"])
def test_print_refuses_an_unknown_suffix(tmp_path, target, capsys):
    assert cli.main(["print", target, "--out", str(tmp_path / "x.jpg")]) == 2
    assert ".pdf or .png" in capsys.readouterr().err


def test_label_proposes_masks_and_rings_that_train_the_glove_models(tmp_path, capsys):
    from common.hand_model import load_hand_model
    from services.calibrate.glove_colour import learn_glove_colour
    from sim.sequence import render_sequence

    frames = list(render_sequence(load_hand_model(), 202, 30, SIM_RIG, n_backgrounds=8))
    (tmp_path / "frames").mkdir()
    for i, ef in enumerate(frames):
        cv2.imwrite(str(tmp_path / "frames" / f"f{i:03d}.png"), ef.render.image_bgr)
    out = tmp_path / "labels"
    assert cli.main(["label", "--images", str(tmp_path / "frames"), "--out", str(out)]) == 0
    labels = json.loads((out / "labels.json").read_text())
    assert len(labels) >= 0.4 * len(frames)  # frames with the palm marker found
    right = wrong = 0
    precision = []
    for name, rings in labels.items():
        r = frames[int(name[1:4])].render
        for x, y, f in rings:
            d = np.linalg.norm(np.nan_to_num(r.ring_centroid_px, nan=1e9) - (x, y), axis=1)
            right, wrong = (right + 1, wrong) if (np.argmin(d) == f and d.min() < 6) else (right, wrong + 1)
        m = cv2.imread(str(out / "masks" / name), cv2.IMREAD_GRAYSCALE) > 127
        precision.append((m & r.glove_mask).sum() / max(m.sum(), 1))
        assert (out / "review" / name).exists()
    assert right >= 0.9 * (right + wrong) and right >= 30, (right, wrong)
    assert np.median(precision) > 0.97, np.median(precision)
    gc = tmp_path / "glove_colour.json"
    assert cli.main(["glove-colour", "--images", str(tmp_path / "frames"), "--masks", str(out / "masks"),
                     "--skip-unmasked", "--out", str(gc)]) == 0
    truth = learn_glove_colour([ef.render.image_bgr for ef in frames],
                               [ef.render.glove_mask for ef in frames])
    got = json.loads(gc.read_text())
    assert np.abs(np.subtract(got["tight_hsv"], truth["tight_hsv"])).max() <= 15, (got["tight_hsv"],
                                                                                 truth["tight_hsv"])
    capsys.readouterr()
    # 60 frames hold a few rings per finger; the default of 50 samples a class wants ~300 frames.
    assert cli.main(["glove", "--images", str(tmp_path / "frames"), "--labels", str(out / "labels.json"),
                     "--min-samples-per-class", "1", "--out", str(tmp_path / "rc.yml.gz")]) == 0
    text = capsys.readouterr().out
    stats = json.loads(text.split("glove frames: ")[1].split("\n")[0].replace("'", '"'))
    assert stats["rings_matched"] == stats["rings_labelled"] > 0  # proposals sit on the blobs


def test_wizard_resumes_and_redoes_steps(tmp_path, capsys):
    d = tmp_path / "rig"
    assert cli.main(["wizard", "--sim", "--yes", "--dir", str(d), "--until", "print"]) == 0
    state = json.loads((d / "setup.json").read_text())
    assert list(state["done"]) == ["print"] and (d / "board.pdf").exists() and (d / "markers.pdf").exists()
    first = (d / "board.pdf").stat().st_mtime_ns
    capsys.readouterr()
    # A rerun skips what is done; --until stops after the step named even when it was skipped.
    assert cli.main(["wizard", "--sim", "--yes", "--dir", str(d), "--until", "print"]) == 0
    out = capsys.readouterr().out
    assert "print: done" in out and (d / "board.pdf").stat().st_mtime_ns == first
    assert "intrinsics" not in out and list(json.loads((d / "setup.json").read_text())["done"]) == ["print"]
    assert cli.main(["wizard", "--sim", "--yes", "--dir", str(d), "--until", "print", "--redo", "print"]) == 0
    assert (d / "board.pdf").stat().st_mtime_ns != first


def test_track_figures_count_skipped_frame_slots():
    """A run that fell behind shows it: poses over the frame slots their capture times span."""
    from common.hand_model import JOINT_DOF_NAMES
    from common.messages import PoseMsg
    from services.calibrate.wizard import TrackRun

    period_ns = int(round(1e9 / 30))
    slots = [k for k in range(90) if k % 3 != 2]  # every third slot skipped
    status = ["lost", "lost"] + ["tracking"] * (len(slots) - 3) + ["lost"]
    run = TrackRun(poses=[PoseMsg(k * period_ns, k * period_ns, "type2", "world", k, np.zeros(3),
                                  np.array([0, 0, 0, 1.0]), dict.fromkeys(JOINT_DOF_NAMES, 0.0), s,
                                  ("cam0", "cam1") if k % 2 else ("cam0",))
                          for k, s in zip(slots, status, strict=True)])
    fig = run.figures(fps=30.0)
    assert fig["warmup_poses"] == 2 and fig["poses"] == len(slots) - 2
    assert fig["frame_sets_share"] == pytest.approx(2 / 3, abs=0.02), fig
    assert fig["continuity"] == pytest.approx(1 - 1 / fig["poses"]) and fig["poses_with_truth"] == 0
    assert 0.4 < fig["both_cameras_share"] < 0.6
    assert run.figures()["frame_sets_share"] is None  # no rate given: not measured


def test_wizard_needs_cameras(tmp_path, capsys):
    assert cli.main(["wizard", "--dir", str(tmp_path / "rig")]) == 2
    assert "--camera ID=SOURCE" in capsys.readouterr().err


def _lockstep_finger_rmse_rad(d, n_poses: int, fps: float = 30.0) -> float:
    """The track run's frames (each camera's prerendered cycle, as its agent plays it) through
    the feature extractor with the wizard's glove models and a type2 tracker with its rig and
    hand, in lock step (every frame set with both cameras, nothing skipped): the worst finger
    DOF's RMSE on the tracked poses, a figure this machine's load does not change."""
    from common.hand_model import load_hand_model
    from common.messages import decode
    from common.metrics import finger_dof_errors
    from common.obs_model import ObservationModel, load_default_prior
    from services.calibrate.glove_colour import feature_config_with, load_glove_colour
    from services.camera_agent.agent import observation_to_msg
    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier
    from services.fusion.service import observation_from_msg
    from services.fusion.tracker import Mode, Tracker, TrackerConfig
    from sim.motion import segment_start_ns
    from sim.source import PRERENDER_START_NS, SimSource, prerender_index

    true_hand = load_hand_model()
    config = feature_config_with(FeatureConfig(), load_glove_colour(d / "glove_colour.json"))
    clf = RingClassifier.load(d / "ring_classifier.yml.gz")
    n = n_poses // 2 + 1
    period_ns = int(round(1e9 / fps))
    frames = {}
    for c, cam in SIM_RIG.cameras.items():  # as `camera-agent --source sim --prerender-frames n` renders
        src = SimSource(cam, true_hand, fps=fps)
        t0_ns = segment_start_ns(src.motion, "open", PRERENDER_START_NS)
        caps = (src.capture(t0_ns + k * period_ns) for k in range(n))
        frames[c] = [(cap.image_bgr, cap.truth) for cap in caps]
    rig, hand = load_rig(d / "rig.toml"), load_hand_model(d / "hand.toml")
    extractors = {c: FeatureExtractor(true_hand, clf, config) for c in rig.cameras}
    tracker = Tracker(hand, ObservationModel(hand, prior=load_default_prior()),
                      TrackerConfig(mode=Mode.TYPE2))
    est, ref = [], []
    for slot in range(n_poses):
        k, t_ns = prerender_index(slot, n), slot * period_ns
        obs = {}
        for c, ex in extractors.items():
            o, _ = ex.extract(frames[c][k][0], c, t_ns)
            obs[c] = observation_from_msg(decode(observation_to_msg(o, slot, 640, 480, {}).encode()))
        res = tracker.step(t_ns, obs, dict(rig.cameras))
        if res.status.value == "tracking":
            est.append(res.pose)
            ref.append(frames["cam0"][k][1]["pose_world"])
    assert len(est) >= 0.9 * n_poses, len(est)
    return finger_dof_errors(np.array(est), np.array(ref), true_hand)["finger_dof_rmse_rad"]


@pytest.mark.skipif(not os.environ.get("HANDTRACK_SETUP_E2E"), reason="about 5 min: HANDTRACK_SETUP_E2E=1")
def test_wizard_end_to_end_on_the_simulator(tmp_path):
    """The full-length path (docs/real-rig.md's figures); tests/test_rig_path.py runs a short one
    in `make test`."""
    d = tmp_path / "rig"
    assert cli.main(["wizard", "--sim", "--yes", "--dir", str(d), "--views", "20", "--glove-frames", "200",
                     "--capture-every-s", "0.1", "--min-samples-per-class", "5", "--track-s", "15"]) == 0
    state = json.loads((d / "setup.json").read_text())
    assert list(state["done"]) == ["print", "intrinsics", "extrinsics", "hand", "glove", "track"]
    got = load_rig(d / "rig.toml")
    for cid, cam in SIM_RIG.cameras.items():  # issue 7's bars
        g = got.cameras[cid]
        assert abs(g.fx / cam.fx - 1) < 0.005 and abs(g.fy / cam.fy - 1) < 0.005, (cid, g.fx, g.fy)
        assert abs(g.cx - cam.cx) < 2.0 and abs(g.cy - cam.cy) < 2.0, (cid, g.cx, g.cy)
        E = invert_transform(cam.cam2world) @ g.cam2world
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 0.2, cid
        assert np.linalg.norm(E[:3, 3]) * 1000 < 2.0, cid
    track = state["track"]  # the type2 bars (issue 4), at the 30 fps they are defined at
    print("track:", json.dumps(track))
    lockstep = _lockstep_finger_rmse_rad(d, 450)
    print(f"lock step: worst finger DOF RMSE {lockstep:.3f} rad")
    assert lockstep <= 0.175, lockstep  # the type2 bar, with the wizard's files, whatever the load
    assert track["poses"] == 450 and track["continuity"] >= 0.99, track
    assert track["frame_sets_share"] >= 0.9 and track["both_cameras_share"] >= 0.9, track  # it kept up
    assert track["finger_dof_median_abs_rad"] <= 0.10, track
    # the live run's worst DOF too (quiet machine: 0.134 and 0.163 rad in two runs; on a loaded
    # machine that falls behind, the frame-slot check above fails first)
    assert track["finger_dof_rmse_rad"] <= 0.175, track
    assert track["root_rot_median_deg"] <= 2.0 and track["root_pos_median_mm"] <= 5.0, track


def test_glove_frames_are_captured_losslessly(tmp_path):
    """`--frame-encoding png`: the captured training frames are the agent's pixels exactly (JPEG's
    chroma subsampling shifts the small rings' colours the classifier learns)."""
    import subprocess
    import sys

    from common.transport import loopback_config
    from services.calibrate.live import capture_frames
    from services.lifecycle import stop_processes

    src = tmp_path / "src"
    src.mkdir()
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    for i, im in enumerate(images):
        cv2.imwrite(str(src / f"f{i}.png"), im)
    port = find_free_tcp_port()
    agent = subprocess.Popen([sys.executable, "-m", "services.camera_agent.agent", "--id", "cam0", "--source",
                              str(src), "--calibration", "--frame-encoding", "png", "--fps", "20", "--loop",
                              "--rig-name", "setup", "--no-multicast-scouting", "--connect",
                              f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        paths = capture_frames(loopback_config(listen_port=port), "setup", "cam0", 4, tmp_path / "got",
                               every_s=0.01, no_frames_s=60.0, timeout_s=90.0, progress=False)
    finally:
        stop_processes([agent])
    for p in paths:
        got = cv2.imread(str(p))
        assert any(np.array_equal(got, im) for im in images), p


def test_glove_colour_range_leaves_out_background_the_masks_rim_holds():
    """Masks whose rim takes in a greyish background (low saturation, the glove's hue): the
    percentile range would take that background in; the learnt range is moved in off it."""
    from services.calibrate.glove_colour import TIGHT_BACKGROUND_FRAC, learn_glove_colour

    rng = np.random.default_rng(0)
    images, masks = [], []
    for _ in range(4):
        hsv = np.empty((120, 160, 3), np.float64)
        hsv[...] = (115, 30, 45)  # background: the glove's hue, greyish
        hsv[:, 100:] = (40, 120, 160)
        glove = np.zeros((120, 160), bool)
        glove[30:90, 30:80] = True
        hsv[glove] = (115, 80, 45)
        hsv += rng.normal(0, (1.5, 4, 3), hsv.shape)
        mask = cv2.dilate(glove.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2) > 0  # the rim
        images.append(cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2BGR))
        masks.append(mask)
    model = learn_glove_colour(images, masks)
    (lo, _hi), (clo, _chi) = model["tight_hsv"], model["coarse_hsv"]
    print(model["tight_hsv"], model["coarse_hsv"])
    assert lo[1] >= 38 and clo[1] >= 34, model  # the background: S 30 +- 4
    assert model["background_in_tight_range"] <= TIGHT_BACKGROUND_FRAC, model["background_in_tight_range"]
    assert model["background_in_coarse_range"] <= 0.03


def test_glove_refuses_a_model_that_does_not_know_a_finger(capsys):
    from services.calibrate.cli import check_holdout
    from services.calibrate.glove import holdout_check
    from services.camera_agent.features import BLOB_FEATURE_NAMES

    rng = np.random.default_rng(1)
    y = np.repeat(np.arange(6), 60)
    X = rng.normal(0, 1, (len(y), len(BLOB_FEATURE_NAMES))).astype(np.float32)
    X[:, 0] += 6.0 * y  # every class apart...
    ring = y == 3  # ...but the ring finger's labels sit on blobs of the other classes
    X[ring, 0] = 6.0 * rng.choice([0, 1, 2, 4, 5], ring.sum()) + rng.normal(0, 1, ring.sum())
    groups = np.tile(np.arange(60), 6)
    h = holdout_check(X, y, groups)
    assert h["held_out_frames"] == 12 and h["recall"][2] > 0.9 and h["recall"][3] < 0.5, h
    with pytest.raises(Exception, match="held-out rings of ring"):
        check_holdout(X, y, groups, None, accept_poor=False)
    check_holdout(X, y, groups, None, accept_poor=True)
    assert "held-out check" in capsys.readouterr().out
