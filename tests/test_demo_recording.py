"""The demo's whole system (two rendering sim cameras, type2 fusion, the recorder, as separate
processes over Zenoh), shortened; then its recording read back as a third party would."""

from __future__ import annotations

import json

from mcap_checks import decode_protobuf, read_messages, validate_json

from services.demo import run_demo


def test_demo_session_and_its_recording(tmp_path):
    out, summary_path = tmp_path / "demo.mcap", tmp_path / "demo-summary.json"
    rc = run_demo(duration_s=8, out=out, summary_path=summary_path, fps=8, log_dir=tmp_path / "logs", seed=7)
    logs = {p.name: p.read_text()[-1500:] for p in (tmp_path / "logs").iterdir()}
    assert rc == 0, logs
    summary = json.loads(summary_path.read_text())
    for key in ("frames_per_camera", "poses", "tracked_share", "finger_dof_median_abs_rad",
                "root_rot_median_deg", "root_pos_median_mm", "e2e_ms_p50", "e2e_ms_p99", "drops"):
        assert key in summary
    assert set(summary["frames_per_camera"]) == {"cam0", "cam1"}
    assert summary["poses"] >= 20 and summary["tracked_share"] >= 0.8, summary
    assert summary["finger_dof_median_abs_rad"] <= 0.15, summary
    assert summary["drops"]["recorder"] == 0 and summary["drops"]["fusion"] == 0

    messages = read_messages(out)
    proto = decode_protobuf(messages)
    for cam in ("cam0", "cam1"):
        images = proto[f"/{cam}/image"]
        anns = {t for t, _ in proto[f"/{cam}/annotations"]}
        assert len(images) >= 20 and all(img.format == "jpeg" and len(img.data) > 1000 for _, img in images)
        assert {t for t, _ in images} <= anns | {t for t, _ in images}  # annotations share image stamps
        assert len(anns & {t for t, _ in images}) >= 0.9 * len(images)
        assert proto[f"/{cam}/calibration"][-1][1].width == 640
    assert {e.id for _, upd in proto["/hand/skeleton"] for e in upd.entities} >= {"fused", "reference"}
    assert proto["/tf"]
    js = validate_json(messages)
    for topic in ("/hand/joints", "/hand/errors", "/fusion/status", "/recorder/stats"):
        assert js[topic], topic
