"""Every console script, run as a new user would (a subprocess), with bad input: one line on
stderr naming the problem, the documented exit code (2 usage / input, 1 a bad recording or
a demo process that failed), and no traceback (issue 14). The cases run in a small thread
pool; the port-in-use and unreachable-router cases fail at once (a bound socket, a closed
port)."""

from __future__ import annotations

import hashlib
import os
import random
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from common.transport import find_free_tcp_port
from services.camera_agent.ring_classifier import default_classifier_path
from services.recorder.mcapio import McapSink, open_summary

REPO = Path(__file__).resolve().parents[1]
RIG = "cli"
MODULES = {
    "camera-agent": "services.camera_agent.agent", "fusion-service": "services.fusion.service",
    "handtrack-eval": "services.eval.cli", "handtrack-demo": "services.demo",
    "handtrack-router": "services.router", "recorder": "services.recorder",
    "handtrack-calibrate": "services.calibrate.cli",
}
ENV = {**os.environ, "TQDM_DISABLE": "1"}  # no progress bars: stderr holds only the error
TIMEOUT_S = 60


def _write_recording(path: Path, n: int, spacing_ns: int, payload_bytes: int = 1024) -> None:
    """A small finished recording of one raw stream, several chunks (random, incompressible payloads)."""
    rng = random.Random(n)
    sink = McapSink(path, chunk_size=4096, flush_interval_s=float("inf"), fsync=False)
    cid = sink.raw_channel(f"handtrack/{RIG}/cam/cam0/features", "features")
    t0 = 1_800_000_000_000_000_000
    for k in range(n):
        sink.write(cid, rng.randbytes(payload_bytes), t0 + k * spacing_ns, sequence=k)
    sink.close()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    good = tmp / "good.mcap"
    _write_recording(good, 60, 33_000_000)
    data = good.read_bytes()
    truncated = tmp / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    f, _reader, summary = open_summary(good)
    offsets = [ci.chunk_start_offset for ci in summary.chunk_indexes]
    f.close()
    assert len(offsets) >= 3
    corrupt = tmp / "corrupt.mcap"
    damaged = bytearray(data)
    damaged[offsets[1] + 200: offsets[1] + 264] = bytes(64)
    corrupt.write_bytes(bytes(damaged))
    two = tmp / "two.mcap"
    _write_recording(two, 2, 17_000_000, payload_bytes=16)
    text = tmp / "notes.mcap"
    text.write_text("not a recording\n" * 10)
    exists = tmp / "exists.mcap"
    exists.write_bytes(b"mine")
    glove_cwd = tmp / "glove"
    glove_cwd.mkdir()
    shipped = hashlib.sha256(default_classifier_path().read_bytes()).hexdigest()
    return {"shipped_model_sha256": shipped,
            "tmp": tmp, "good": good, "truncated": truncated, "corrupt": corrupt, "two": two, "text": text,
            "exists": exists, "glove_cwd": glove_cwd}


def _cases(f) -> dict[str, tuple]:
    """id -> (program, args, expected exit code, text the error line must contain, cwd)."""
    tmp = f["tmp"]
    busy = f["busy_port"]
    listen = ["--listen", f"tcp/127.0.0.1:{busy}", "--no-multicast-scouting"]
    unreachable = ["--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{f['closed_port']}",
                   "--no-multicast-scouting"]
    def listen_free() -> list[str]:
        return ["--listen", f"tcp/127.0.0.1:{find_free_tcp_port()}", "--no-multicast-scouting"]

    quiet_peer = listen_free()
    agent = ["--id", "cam0", "--source", "sim", "--ideal"]
    in_use, no_router = "Address already in use", "Unable to connect"
    c: dict[str, tuple] = {}
    for name, zargs, why in (("busy-port", listen, in_use), ("no-router", unreachable, no_router)):
        c[f"agent-{name}"] = ("camera-agent", [*agent, *zargs], 2, why, None)
        c[f"fusion-{name}"] = ("fusion-service", zargs, 2, why, None)
        c[f"recorder-{name}"] = ("recorder", ["--out", str(tmp / f"rec-{name}.mcap"), *zargs], 2, why, None)
        c[f"replay-{name}"] = ("recorder", ["replay", str(f["good"]), *zargs], 2, why, None)
        c[f"calibrate-live-{name}"] = ("handtrack-calibrate", ["intrinsics", "--live", "--out",
                                                               str(tmp / "rig.toml"), *zargs], 2, why, None)
    c["router-busy-port"] = ("handtrack-router", listen, 2, in_use, None)
    # OpenCV's own "[ WARN:0@...] global cap_v4l.cpp ..." lines are off: only the tool's error remains
    c["agent-no-device"] = ("camera-agent", ["--id", "cam0", "--source", "9", "--rig",
                                             str(REPO / "common/data/sim-2cam.toml"), *listen_free()], 2,
                            "cannot open video device 9", None)
    c["agent-fps-0"] = ("camera-agent", [*agent, "--fps", "0"], 2, "--fps", None)
    c["agent-fps-negative"] = ("camera-agent", [*agent, "--fps", "-5"], 2, "--fps", None)
    c["fusion-tolerance-negative"] = ("fusion-service", ["--tolerance-ms", "-1"], 2, "--tolerance-ms", None)
    c["fusion-deadline-0"] = ("fusion-service", ["--deadline-ms", "0"], 2, "--deadline-ms", None)
    c["router-log-level"] = ("handtrack-router", ["--log-level", "loud"], 2, "--log-level", None)
    for name in ("missing", "text", "truncated"):
        path = str(tmp / "missing.mcap") if name == "missing" else str(f[name])
        c[f"fit-prior-{name}"] = ("handtrack-eval", ["fit-prior", "--out", str(tmp / "prior.json"),
                                                     "--recording", path], 2, Path(path).name, None)
    c["eval-fusion-frames-0"] = ("handtrack-eval", ["fusion", "--frames", "0"], 2, "--frames", None)
    c["eval-detector-frames-0"] = ("handtrack-eval", ["detector", "--frames", "0"], 2, "--frames", None)
    c["eval-detector-nan"] = ("handtrack-eval", ["detector", "--frames", "1", "--quiet"], 2,
                              "nothing to measure", None)
    c["recorder-unknown-command"] = ("recorder", ["inof", str(f["good"])], 2, "unknown command 'inof'", None)
    c["info-truncated"] = ("recorder", ["info", str(f["truncated"])], 1, "recorder recover", None)
    c["info-corrupt"] = ("recorder", ["info", str(f["corrupt"])], 1, "corrupt", None)
    c["replay-corrupt"] = ("recorder", ["replay", str(f["corrupt"]), "--fast", "--wait-s", "0",
                                        "--no-progress", "--log-level", "ERROR", *quiet_peer], 1,
                           "corrupt chunk", None)
    c["glove-tiny-classes"] = ("handtrack-calibrate", ["glove", "--frames", "1"], 2,
                               "too few training samples", f["glove_cwd"])
    c["glove-into-package"] = ("handtrack-calibrate", ["glove", "--out", str(default_classifier_path())], 2,
                               "inside the installed package", None)
    c["glove-exists"] = ("handtrack-calibrate", ["glove", "--out", str(f["exists"])], 2, "already exists",
                         None)
    c["demo-out-exists"] = ("handtrack-demo", ["--out", str(f["exists"])], 2, "already exists", None)
    c["demo-not-up"] = ("handtrack-demo", ["--startup-timeout-s", "0.2", "--duration-s", "1", "--out",
                                           str(tmp / "demo.mcap"), "--summary", str(tmp / "demo.json"),
                                           "--log-dir", str(tmp / "demo-logs")], 1, "did not come up", None)
    return c


def _run(prog: str, args: list[str], cwd: Path | None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", MODULES[prog], *args], cwd=cwd or REPO, env=ENV,
                          capture_output=True, text=True, timeout=TIMEOUT_S)


CASE_IDS = list(_cases({"tmp": Path("."), "busy_port": 0, "closed_port": 0, "good": "", "truncated": "",
                        "corrupt": "", "two": "", "text": "", "exists": "", "glove_cwd": None}))


@pytest.fixture(scope="module")
def results(files):
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        cases = _cases({**files, "busy_port": busy.getsockname()[1], "closed_port": find_free_tcp_port()})
        with ThreadPoolExecutor(max_workers=4) as pool:
            futures = {cid: pool.submit(_run, prog, args, cwd)
                       for cid, (prog, args, _, _, cwd) in cases.items()}
            out = {cid: (cases[cid], fut.result()) for cid, fut in futures.items()}
    finally:
        busy.close()
    return out


@pytest.mark.parametrize("case", CASE_IDS)
def test_bad_input_is_one_line_and_an_exit_code(results, case):
    (prog, args, code, text, _cwd), r = results[case]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1, r.stderr
    assert r.returncode == code, (r.returncode, r.stderr)
    assert lines[0].startswith(f"{prog}") and "error:" in lines[0] and text in lines[0], lines[0]


def test_what_a_failed_command_leaves_behind(results, files):
    tmp = files["tmp"]
    for name in ("busy-port", "no-router"):  # a recorder whose session failed leaves no file to block a retry
        assert not (tmp / f"rec-{name}.mcap").exists()
    assert list(files["glove_cwd"].iterdir()) == []  # the refused model was not written
    assert files["exists"].read_bytes() == b"mine"  # neither glove nor the demo replaced it
    shipped = hashlib.sha256(default_classifier_path().read_bytes()).hexdigest()
    assert results["glove-into-package"][1].returncode == 2 and shipped == files["shipped_model_sha256"]


def test_closed_stdout_exits_quietly(files):
    """`recorder info FILE | head`: the reader goes away; no BrokenPipeError, exit 141 as for SIGPIPE."""
    p = subprocess.Popen([sys.executable, "-m", "services.recorder", "info", str(files["good"])], cwd=REPO,
                         env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=TIMEOUT_S) == 141 and err == "", err


def test_info_shows_no_rate_for_two_messages(files):
    r = _run("recorder", ["info", str(files["two"])], None)
    assert r.returncode == 0, r.stderr
    row = next(ln for ln in r.stdout.splitlines() if "/cam/cam0/features" in ln)
    assert row.split()[-2:] == ["2", "-"], row
    r = _run("recorder", ["info", str(files["good"])], None)
    row = next(ln for ln in r.stdout.splitlines() if "/cam/cam0/features" in ln)
    assert row.split()[-2] == "60" and abs(float(row.split()[-1]) - 1e9 / 33e6) < 0.1, row


def test_an_empty_bin_of_a_split_is_not_a_missing_figure():
    from services.eval.cli import _nan_figures

    nan = float("nan")
    report = {"ring_recall": 0.9,
              "marker_side_scale_error": {"median": 0.001, "n": 40, "by_blur_sigma_px": {
                  "<0.5": {"median": 0.001, "n": 40}, ">=2": {"median": nan, "n": 0}}},
              "corner_rms_px": nan}
    assert _nan_figures(report) == ["corner_rms_px"]
    report["marker_side_scale_error"]["median"] = nan
    report["marker_side_scale_error"]["by_blur_sigma_px"]["<0.5"] = {"median": nan, "n": 3}
    assert _nan_figures(report) == ["marker_side_scale_error.median",
                                    "marker_side_scale_error.by_blur_sigma_px.<0.5.median", "corner_rms_px"]
