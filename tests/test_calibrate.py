"""handtrack-calibrate on rendered ChArUco boards and markers, with real OpenCV."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.geometry import invert_transform
from common.hand_model import hand_from_dict, load_default_hand, load_hand_model
from common.rig import default_sim_rig_path, load_rig
from services.calibrate import cli
from services.calibrate.board import (
    BoardSpec,
    CalibrationError,
    Detection,
    detect_board,
    random_intrinsics_views,
    render_board,
)
from services.calibrate.extrinsics import calibrate_extrinsics
from services.calibrate.hand import read_hand_dict, scale_hand_dict, to_toml
from services.calibrate.intrinsics import calibrate_intrinsics, detect_all
from services.calibrate.sim import extrinsic_board_poses, render_extrinsic_views, ring_rig, strip_extrinsics
from sim.render import make_background

NOISE_PX = 0.2  # Gaussian noise (per axis) added to the detected corners on top of the rendering


def _add_noise(dets, seed):
    rng = np.random.default_rng(seed)
    for d in dets:
        if d is not None and len(d):
            d.corners_px = d.corners_px + rng.normal(0.0, NOISE_PX, d.corners_px.shape)
    return dets


@pytest.fixture(scope="module")
def spec():
    return BoardSpec()


@pytest.fixture(scope="module")
def sim_cam():
    return load_rig(default_sim_rig_path()).cameras["cam1"]


def test_rendered_board_corners_match_truth(spec, sim_cam):
    views = random_intrinsics_views(spec, sim_cam, 4, seed=11)
    bg = make_background(640, 480, 3)
    errs = []
    for i, v in enumerate(views):
        r = render_board(spec, sim_cam, v, background=bg, rng=np.random.default_rng(i))
        d = detect_board(r.image_bgr, spec)
        assert len(d) >= 0.7 * spec.n_corners
        assert r.corner_visible[d.ids].all()
        errs.append(d.corners_px - r.corners_px[d.ids])
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.15
    assert np.abs(e.mean(axis=0)).max() < 0.05  # no systematic offset
    # Seen from behind: a plain card, no corners.
    back = views[0] @ np.diag([1.0, -1.0, -1.0, 1.0])
    back[:3, 3] = views[0][:3, 3]
    r = render_board(spec, sim_cam, back, background=bg)
    assert not r.facing and len(detect_board(r.image_bgr, spec)) == 0


def test_intrinsics_bar_and_rejection(spec, sim_cam):
    views = random_intrinsics_views(spec, sim_cam, 40, seed=0, min_visible=0.5)
    bg = make_background(640, 480, [0, 7])
    rng = np.random.default_rng(0)
    images = [render_board(spec, sim_cam, v, background=bg, rng=rng).image_bgr for v in views]
    names, dets, size = detect_all(images, spec, progress=False)
    assert size == (640, 480)
    _add_noise(dets, 1)
    dets[5].corners_px[:4] += 6.0  # a bad view: must be rejected
    res = calibrate_intrinsics(names, dets, size, spec, "cam1")
    c = res.camera
    assert abs(c.fx / sim_cam.fx - 1) < 0.005 and abs(c.fy / sim_cam.fy - 1) < 0.005
    assert abs(c.cx - sim_cam.cx) < 2.0 and abs(c.cy - sim_cam.cy) < 2.0
    assert not res.kept[5] and res.kept.sum() >= 35
    assert "REJECTED" in res.report() and res.rms_px < 0.4


def test_intrinsics_errors(spec):
    empty = [Detection(np.zeros(0, int), np.zeros((0, 2)), 0) for _ in range(5)]
    with pytest.raises(CalibrationError, match="usable views"):
        calibrate_intrinsics([f"v{i}" for i in range(5)], empty, (640, 480), spec)


@pytest.fixture(scope="module")
def ring_data(spec):
    truth = ring_rig(4)
    poses = extrinsic_board_poses(truth, spec, 32, seed=1)
    images = render_extrinsic_views(truth, spec, poses, seed=1, progress=False)
    dets = {c: _add_noise([detect_board(im, spec) for im in ims], k)
            for k, (c, ims) in enumerate(images.items())}
    return truth, dets


def _rel(T_ref, T):
    return invert_transform(T_ref) @ T


def test_extrinsics_ring_bar(spec, ring_data):
    truth, dets = ring_data
    res = calibrate_extrinsics(strip_extrinsics(truth), dets, spec, progress=False)
    # Opposite cameras never share a view: connected through neighbours only.
    assert ("cam0", "cam2") not in res.edges and ("cam1", "cam3") not in res.edges
    assert set(res.edges) == {("cam0", "cam1"), ("cam1", "cam2"), ("cam2", "cam3"), ("cam0", "cam3")}
    T0 = truth.cameras["cam0"].cam2world
    for cid, cam in res.rig.cameras.items():
        exp = _rel(T0, truth.cameras[cid].cam2world)
        E = invert_transform(exp) @ cam.cam2world  # estimate is in the cam0 frame
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 0.2, cid
        assert np.linalg.norm(cam.cam2world[:3, 3] - exp[:3, 3]) < 0.002, cid
        assert res.camera_rms_px[cid] < 0.5
    assert res.final_rms_px < res.initial_rms_px
    assert "bundle adjusted" in res.report()


def test_extrinsics_disconnected_graph_names_cameras(spec, ring_data):
    truth, dets = ring_data
    # Keep only the views shared by cam0-cam1 and cam2-cam3.
    pair = {0: ("cam0", "cam1"), 2: ("cam2", "cam3")}
    cut = {c: [d if (v % 4 in pair and c in pair[v % 4]) else None for v, d in enumerate(ds)]
           for c, ds in dets.items()}
    with pytest.raises(CalibrationError, match=r"disconnected.*\{cam0, cam1\}.*\{cam2, cam3\}"):
        calibrate_extrinsics(strip_extrinsics(truth), cut, spec, progress=False)


def test_cli_intrinsics_and_extrinsics_sim(tmp_path, capsys):
    out = tmp_path / "rig.toml"
    assert cli.main(["intrinsics", "--sim", "--id", "cam0", "--views", "12", "--size", "640x480",
                     "--out", str(out)]) == 0
    rig = load_rig(out)
    assert abs(rig.cameras["cam0"].fx - 600.0) < 3.0
    imgs = tmp_path / "views"
    assert cli.main(["extrinsics", "--sim", "--views", "10", "--out", str(out),
                     "--save-images", str(imgs)]) == 0
    rig2 = load_rig(out)
    truth = load_rig(default_sim_rig_path())
    assert rig2.has_extrinsics
    for cid in truth.camera_ids:  # world kept: the reference camera's pose in the sim rig
        dt = rig2.cameras[cid].cam2world[:3, 3] - truth.cameras[cid].cam2world[:3, 3]
        assert np.linalg.norm(dt) < 0.003
    text = capsys.readouterr().out
    assert "vs rendering camera" in text and "vs rendering rig" in text
    # The same views from the image folders (DIR/<cam_id>/<view>.png), intrinsics from the sim rig.
    out2 = tmp_path / "rig2.toml"
    assert cli.main(["extrinsics", "--images", str(imgs), "--rig", str(default_sim_rig_path()),
                     "--out", str(out2)]) == 0
    got = load_rig(out2).cameras
    rel = invert_transform(got["cam0"].cam2world) @ got["cam1"].cam2world
    exp = invert_transform(truth.cameras["cam0"].cam2world) @ truth.cameras["cam1"].cam2world
    assert np.linalg.norm(rel[:3, 3] - exp[:3, 3]) < 0.003
    assert cli.main(["intrinsics", "--images", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_hand_toml_roundtrip_and_scaling():
    data, src = read_hand_dict(None)
    ref = load_hand_model()
    back = hand_from_dict(tomllib.loads(to_toml(data)), "rt")
    np.testing.assert_allclose(back.link_lengths_m, ref.link_lengths_m)
    np.testing.assert_allclose(back.base2root, ref.base2root)
    scaled = hand_from_dict(tomllib.loads(to_toml(scale_hand_dict(data, 0.9))), "sc")
    np.testing.assert_allclose(scaled.link_lengths_m, 0.9 * ref.link_lengths_m)
    assert scaled.hand_length_m == pytest.approx(0.9 * ref.hand_length_m)
    np.testing.assert_allclose(scaled.limits_rad, ref.limits_rad)


def test_cli_hand_sim_t2(tmp_path, capsys):
    out = tmp_path / "hand.toml"
    assert cli.main(["hand", "--sim", "--frames", "20", "--seed", "1", "--length-mm", "175",
                     "--out", str(out)]) == 0
    hand = load_hand_model(out)
    assert hand.hand_length_m == pytest.approx(0.175)
    truth = scale_hand_dict(read_hand_dict(None)[0], 0.175 / 0.189)
    exp = hand_from_dict(truth, "t").marker(0).marker2root
    E = invert_transform(exp) @ hand.marker(0).marker2root
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 1.0
    assert np.linalg.norm(E[:3, 3]) < 0.001
    assert "T2 (marker 0 -> root)" in capsys.readouterr().out


def test_cli_hand_sim_t2_left_hand(tmp_path, capsys):
    """`--hand left`: T2 of the left glove's dorsal marker (id 2 by default), measured in the
    left hand's own root frame and written back in the file's right-hand convention."""
    out = tmp_path / "left.toml"
    argv = ["hand", "--hand", "left", "--sim", "--frames", "10", "--seed", "2", "--out", str(out)]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "T2 (marker 2 -> root)" in text
    got, ref = load_hand_model(out), load_default_hand("left")
    assert (got.side, got.hand_id, sorted(got.palm_markers)) == ("left", "left", [2, 3])
    E = invert_transform(ref.marker(2).marker2root) @ got.marker(2).marker2root
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 1.0
    assert np.linalg.norm(E[:3, 3]) < 0.001
    np.testing.assert_allclose(got.base2root, ref.base2root, atol=1e-12)
    raw = tomllib.loads(out.read_text())
    dorsal = next(m for m in raw["palm_marker"] if m["id"] == 2)
    # file convention: the right hand's dorsal marker rotation (0, 0, -pi/2), within the fit's error
    assert np.allclose(dorsal["marker2root_rotvec_rad"], [0, 0, -np.pi / 2], atol=0.02)
    assert cli.main(["hand", "--hand", "left", "--sim", "--marker-id", "0", "--out", str(out)]) == 2
    assert "ids [2, 3]" in capsys.readouterr().err


def test_cli_glove_trains_classifier(tmp_path, capsys):
    out = tmp_path / "glove.yml.gz"
    argv = ["glove", "--seed", "3", "--frames", "4", "--out", str(out)]
    # 4 frames give a few blobs per finger: refused (no file) unless the minimum is lowered on purpose
    assert cli.main(argv) == 2 and not out.exists()
    assert "too few training samples" in capsys.readouterr().err
    assert cli.main([*argv, "--min-samples-per-class", "3"]) == 0
    from services.camera_agent.ring_classifier import RingClassifier

    assert RingClassifier.load(out).is_trained
    assert cli.main([*argv, "--min-samples-per-class", "3"]) == 2  # exists: --force replaces it
    assert "already exists" in capsys.readouterr().err
