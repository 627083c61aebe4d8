"""Console scripts: --help explains, bad input gives a clear error and a non-zero exit code."""

from __future__ import annotations

import subprocess
import sys

import pytest

from services.camera_agent import sources


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("module", ["services.camera_agent.agent", "services.fusion.service",
                                    "services.recorder", "services.eval.cli", "services.demo",
                                    "services.router"])
def test_help_explains_the_options(module):
    res = _run(module, "--help")
    assert res.returncode == 0, res.stderr
    assert "usage:" in res.stdout and len(res.stdout) > 400


def test_agent_without_a_video_device_names_the_sim_source(monkeypatch):
    if sources.first_video_device() is not None:
        pytest.skip("this machine has a video device")
    res = _run("services.camera_agent.agent", "--id", "cam0")
    assert res.returncode == 2
    assert "--source sim" in res.stderr


def test_agent_bad_sources_and_rig_errors(tmp_path):
    res = _run("services.camera_agent.agent", "--id", "cam0", "--source", str(tmp_path / "missing.mp4"),
               "--rig", "common/data/sim-2cam.toml")
    assert res.returncode == 2 and "missing.mp4': no such file or folder" in res.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    res = _run("services.camera_agent.agent", "--id", "cam0", "--source", str(empty),
               "--rig", "common/data/sim-2cam.toml")
    assert res.returncode == 2 and "holds no images" in res.stderr
    res = _run("services.camera_agent.agent", "--id", "cam7", "--source", "sim")
    assert res.returncode == 2 and "sim-2cam.toml" in res.stderr and "cam7" in res.stderr
    bad_rig = tmp_path / "rig.toml"
    bad_rig.write_text('[[camera]]\nid = "cam0"\nwidth_px = 640\nheight_px = 480\nfx = -1\nfy = 600\n'
                       'cx = 320\ncy = 240\n')
    res = _run("services.camera_agent.agent", "--id", "cam0", "--source", "sim", "--rig", str(bad_rig))
    assert res.returncode == 2 and str(bad_rig) in res.stderr and "fx" in res.stderr


def test_agent_rejects_a_missing_ring_classifier(tmp_path):
    res = _run("services.camera_agent.agent", "--id", "cam0", "--source", "sim",
               "--ring-classifier", str(tmp_path / "model.yml.gz"))
    assert res.returncode == 2 and "model.yml.gz" in res.stderr
    res = _run("services.camera_agent.agent", "--id", "cam0", "--source", "sim",
               "--glove-colour", str(tmp_path / "glove.json"))
    assert res.returncode == 2 and "glove.json" in res.stderr


def test_fusion_and_eval_reject_bad_files(tmp_path):
    res = _run("services.fusion.service", "--rig", str(tmp_path / "nope.toml"))
    assert res.returncode == 2 and "nope.toml" in res.stderr
    bad_prior = tmp_path / "prior.json"
    bad_prior.write_text("{not json")
    res = _run("services.fusion.service", "--prior", str(bad_prior))
    assert res.returncode == 2 and "prior.json" in res.stderr
    res = _run("services.eval.cli", "fusion", "--hand", str(tmp_path / "hand.toml"))
    assert res.returncode == 2 and "hand.toml" in res.stderr
