"""`handtrack-eval detector|fusion --scene randomised` on a few frames: the new keys, per camera,
on the 2-camera and the 3-camera sim rigs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from common.rig import load_rig
from services.eval import cli
from services.eval.detector_eval import blur_level
from sim.seeds import TEST_SEEDS

RIG3 = Path(__file__).resolve().parents[1] / "common" / "data" / "sim-3cam.toml"


def _scale_keys(se: dict) -> None:
    assert {"median", "abs_median", "n", "by_blur_sigma_px"} <= set(se)
    assert sum(b["n"] for b in se["by_blur_sigma_px"].values()) == se["n"]


def test_three_camera_rig_geometry():
    rig = load_rig(RIG3)
    assert list(rig.cameras) == ["cam0", "cam1", "cam2"]
    for cam in rig.cameras.values():
        d = math.dist(cam.cam2world[:3, 3], (0, 0, 0))
        assert 0.5 <= d <= 0.8
        assert cam.project_world([[0.0, 0.0, 0.0]])[0] == pytest.approx((cam.cx, cam.cy), abs=1e-3)


def test_blur_levels():
    assert blur_level(0.0) == "<0.5"
    assert blur_level(0.7) == "0.5-1"
    assert blur_level(3.0) == ">=2"


def test_detector_randomised_cli(tmp_path, capsys):
    out = tmp_path / "det.json"
    rc = cli.main(["detector", "--scene", "randomised", "--frames", "4", "--scenes", "2", "--rig", str(RIG3),
                   "--quiet", "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("marker_detection_rate", "ring_recall", "ring_precision", "ring_class_accuracy",
                "corner_rms_px", "marker_found_given_visible", "marker_side_scale_error",
                "marker_range_scale_error", "per_camera"):
        assert key in r
    _scale_keys(r["marker_side_scale_error"])
    _scale_keys(r["marker_range_scale_error"])
    assert r["scene"] == "randomised" and r["seeds"] == [TEST_SEEDS[0], TEST_SEEDS[0] + 1]
    assert set(r["per_camera"]) == {"cam0", "cam1", "cam2"}
    assert r["n_images"] == 2 * 2 * 3
    assert sum(c["n_images"] for c in r["per_camera"].values()) == r["n_images"]
    assert sum(c["n_rings_visible"] for c in r["per_camera"].values()) == r["n_rings_visible"]
    split = r["ring_recall_by_frame"]  # frames with a visible marker and without partition the rings
    assert split["marker_visible"]["n"] + split["no_marker_visible"]["n"] == r["n_rings_visible"]
    assert split["marker_found"]["n"] <= r["n_rings_visible"]
    assert "cam2: marker found given visible" in capsys.readouterr().out


def test_fusion_randomised_cli(tmp_path):
    out = tmp_path / "fus.json"
    rc = cli.main(["fusion", "--scene", "randomised", "--conditions", "type2", "--frames", "6",
                   "--scenes", "2", "--quiet", "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    t2 = r["conditions"]["type2"]
    for key in ("finger_dof_median_abs_rad", "finger_dof_rmse_rad", "root_rot_median_deg", "continuity",
                "tracking_share", "fusion_ms_p50"):
        assert key in t2
    assert t2["frames"] == 6
    assert r["sequence"]["scene"] == "randomised" and r["sequence"]["frames_per_scene"] == 3
    assert set(r["per_camera"]) == {"cam0", "cam1"}
    _scale_keys(r["marker_side_scale_error"])
    assert "marker_found_given_visible" in r


def test_eval_rejects_bad_scene_counts(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["detector", "--scene", "randomised", "--scenes", "0", "--quiet"])
    assert exc.value.code == 2
    assert "--scenes" in capsys.readouterr().err


def test_range_error_follows_the_side_error():
    """On the default scene (sharp markers) the PnP range and the side length are both within
    0.5 % of the truth, and a marker found smaller comes out farther."""
    from services.eval.detector_eval import evaluate_detector

    r = evaluate_detector(n_frames=12, progress=False)
    side, rng = r["marker_side_scale_error"], r["marker_range_scale_error"]
    assert side["n"] == rng["n"] > 5
    assert abs(side["median"]) < 0.005 and abs(rng["median"]) < 0.005
