"""`handtrack-calibrate intrinsics --live` without an agent. The live path itself (an agent in
calibration mode, no intrinsics, playing rendered board views over Zenoh; intrinsics within
issue 7's bars) is tests/test_rig_path.py's, in the guide's order."""

from __future__ import annotations

from common.transport import find_free_tcp_port
from services.calibrate import cli


def test_live_intrinsics_gives_up_with_a_clear_error(tmp_path, capsys):
    port = find_free_tcp_port()
    rc = cli.main(["intrinsics", "--live", "--id", "cam0", "--views", "5", "--timeout-s", "2",
                   "--out", str(tmp_path / "rig.toml"), "--rig-name", "nobody", "--listen",
                   f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "no frames on" in err and "nobody" in err and "--calibration" in err
