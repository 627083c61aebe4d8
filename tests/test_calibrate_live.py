"""Intrinsics from a live agent stream: a camera agent in calibration mode (no intrinsics) plays
rendered board views (an image folder source) over Zenoh, `handtrack-calibrate intrinsics
--live` collects and calibrates."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np

from common.rig import default_sim_rig_path, load_rig
from common.transport import find_free_tcp_port
from services.calibrate import cli
from services.calibrate.board import BoardSpec, random_intrinsics_views, render_board
from services.lifecycle import stop_processes
from sim.render import make_background


def test_live_intrinsics_from_an_agent_stream(tmp_path):
    rig_path = default_sim_rig_path()
    cam = load_rig(rig_path).cameras["cam0"]
    spec = BoardSpec()
    folder = tmp_path / "board"
    folder.mkdir()
    bg = make_background(640, 480, [3, 7])
    rng = np.random.default_rng(3)
    for i, view in enumerate(random_intrinsics_views(spec, cam, 30, seed=3, min_visible=0.5)):
        image = render_board(spec, cam, view, background=bg, rng=rng).image_bgr
        cv2.imwrite(str(folder / f"view{i:03d}.png"), image)
    port = find_free_tcp_port()
    agent = subprocess.Popen(
        [sys.executable, "-m", "services.camera_agent.agent", "--id", "cam0", "--source", str(folder),
         "--calibration", "--fps", "10", "--loop", "--rig-name", "calib", "--listen",
         f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "rig.toml"
    try:
        rc = cli.main(["intrinsics", "--live", "--id", "cam0", "--views", "24", "--timeout-s", "60",
                       "--out", str(out), "--rig-name", "calib", "--connect", f"tcp/127.0.0.1:{port}",
                       "--no-multicast-scouting"])
    finally:
        stop_processes([agent])
    assert rc == 0
    # No --rig: the agent streams frames with no intrinsics (issue 17's chicken-and-egg).
    log = agent.stderr.read()
    assert "calibration mode: frames only" in log and "no intrinsics yet" in log
    got = load_rig(out).cameras["cam0"]
    # JPEG frames (quality 90) and fewer views than the offline bar test: a looser check.
    assert abs(got.fx / cam.fx - 1) < 0.01 and abs(got.fy / cam.fy - 1) < 0.01, (got.fx, cam.fx)
    assert abs(got.cx - cam.cx) < 4.0 and abs(got.cy - cam.cy) < 4.0, (got.cx, got.cy)


def test_live_intrinsics_gives_up_with_a_clear_error(tmp_path, capsys):
    port = find_free_tcp_port()
    rc = cli.main(["intrinsics", "--live", "--id", "cam0", "--views", "5", "--timeout-s", "2",
                   "--out", str(tmp_path / "rig.toml"), "--rig-name", "nobody", "--listen",
                   f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "no frames on" in err and "nobody" in err and "--calibration" in err
