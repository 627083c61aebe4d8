"""The guide's path (docs/real-rig.md) on the simulator, in `make test`: one short run of
`handtrack-calibrate wizard --sim` (the same CLI entry a user runs; real Zenoh, real camera
agents and fusion-service as subprocesses) shared by the tests below, which check each step's
result against the truth the simulator renders: issue 7's calibration bars and the type2
tracking bars. The full-length run is `test_rig_setup.py`'s, behind HANDTRACK_SETUP_E2E=1.

Short: 12 board views per calibration, 10 fixture frames, 80 glove frames, 180 frame sets of
tracking at 30 fps (the default, the rate of the type2 bars). Every wait is bounded by counts
(views, frames, poses) with generous timeouts, never by the machine's speed."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from common.camera import CameraModel
from common.geometry import invert_transform, rotation_angle_rad
from common.hand_model import load_hand_model
from common.rig import default_sim_rig_path, load_rig
from services.calibrate import cli
from services.calibrate.board import BoardSpec, detect_board
from services.calibrate.wizard import STEPS

TRUTH = load_rig(default_sim_rig_path())
SHORT = ["--views", "12", "--hand-frames", "10", "--glove-frames", "80", "--capture-every-s", "0.1",
         "--min-samples-per-class", "3", "--track-s", "6"]


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("rig") / "myrig"
    t0 = time.monotonic()
    rc = cli.main(["wizard", "--sim", "--yes", "--dir", str(d), *SHORT])
    print(f"wizard --sim (short): {time.monotonic() - t0:.1f} s")
    assert rc == 0, "the wizard failed: see the captured output"
    return d


def _state(d) -> dict:
    return json.loads((d / "setup.json").read_text())


def test_every_step_is_done_and_the_board_prints_detectably(rig_dir):
    assert list(_state(rig_dir)["done"]) == list(STEPS)
    for name in ("board.pdf", "markers.pdf", "rig.toml", "hand.toml", "glove_colour.json",
                 "ring_classifier.yml.gz"):
        assert (rig_dir / name).stat().st_size > 0, name
    assert cli.main(["print", "board", "--out", str(rig_dir / "board.png"), "--dpi", "100"]) == 0
    page = cv2.imread(str(rig_dir / "board.png"))
    spec = BoardSpec()
    assert len(detect_board(page, spec)) == (spec.squares_x - 1) * (spec.squares_y - 1)


def test_intrinsics_from_agents_without_intrinsics_meet_issue7_bars(rig_dir):
    got = load_rig(rig_dir / "rig.toml")
    for cid, cam in TRUTH.cameras.items():
        g: CameraModel = got.cameras[cid]
        assert abs(g.fx / cam.fx - 1) < 0.005 and abs(g.fy / cam.fy - 1) < 0.005, (cid, g.fx, g.fy)
        assert abs(g.cx - cam.cx) < 2.0 and abs(g.cy - cam.cy) < 2.0, (cid, g.cx, g.cy)
    log = (rig_dir / "agent-cam0.log").read_text()
    # the first agent ran in calibration mode without a rig (issue 17's chicken-and-egg)
    assert "calibration mode: frames only" in log and "no intrinsics yet" in log


def test_live_extrinsics_from_two_synchronised_agents_meet_issue7_bars(rig_dir):
    got = load_rig(rig_dir / "rig.toml")
    for cid, cam in TRUTH.cameras.items():
        E = invert_transform(cam.cam2world) @ got.cameras[cid].cam2world
        ang_deg = np.degrees(rotation_angle_rad(E[:3, :3], np.eye(3)))
        dt_mm = np.linalg.norm(E[:3, 3]) * 1000
        assert ang_deg < 0.2 and dt_mm < 2.0, (cid, ang_deg, dt_mm)
        # the views kept as DIR/<cam_id>/<view>.png, the layout `extrinsics --images` re-solves
        assert len(list((rig_dir / "extrinsic_views" / cid).glob("*.png"))) == 12, cid


def test_hand_t2_from_captured_fixture_frames_meets_issue7_bar(rig_dir):
    truth = load_hand_model().marker(0).marker2root
    got = load_hand_model(rig_dir / "hand.toml").marker(0).marker2root
    E = invert_transform(truth) @ got
    assert np.degrees(rotation_angle_rad(E[:3, :3], np.eye(3))) < 1.0
    assert np.linalg.norm(E[:3, 3]) * 1000 < 1.0
    assert len(list((rig_dir / "hand_frames").glob("*.png"))) == 10  # captured from the agent's stream


def test_glove_models_learnt_from_marker_found_frames(rig_dir):
    labels = json.loads((rig_dir / "labels" / "labels.json").read_text())
    assert len(labels) >= 20  # frames where the palm marker was found, of 80
    assert {f for rings in labels.values() for _, _, f in rings} == {0, 1, 2, 3, 4}
    gc = json.loads((rig_dir / "glove_colour.json").read_text())
    lo, hi = np.array(gc["tight_hsv"])
    assert lo[0] < 115 < hi[0]  # the sim glove's dark blue hue (about 106..128)


def test_first_tracking_run_meets_the_type2_bars(rig_dir):
    track = _state(rig_dir)["track"]
    assert track["poses"] == 180 and track["fps"] == 30
    # At the bars' 30 fps: fusion got most frame slots (94-100 % measured, load 5-7), so the
    # figures are those of a run that kept up.
    assert track["frame_sets_share"] >= 0.8, track
    # The type2 bars (issue 4): continuity >= 0.99 (share of frame sets with a tracked or
    # predicted hand, as handtrack-eval fusion counts it), finger DOF median <= 0.10 rad,
    # root <= 2 deg and 5 mm; here with every file from the calibration above.
    assert track["continuity"] >= 0.99, track
    assert track["finger_dof_median_abs_rad"] <= 0.10, track
    assert track["root_rot_median_deg"] <= 2.0 and track["root_pos_median_mm"] <= 5.0, track
    assert track["poses_with_truth"] >= 90, track

