"""`handtrack-demo` (what `make demo` runs): the whole system on the simulated glove.

Starts, as separate processes talking over real Zenoh on this machine: two sim camera agents
(rendered images, two viewpoints), `fusion-service --mode type2`, the recorder and
`handtrack-live` (Foxglove: Open connection -> ws://localhost:8765; --live-port 0: none). This
process holds a Zenoh router session they all connect to, watches the streams for about
20 s with a progress display, stops everything cleanly, and prints (and writes to
demo-summary.json) frames per camera, poses, tracked share, errors against the reference,
capture-to-pose latency and drops.

The timed run starts once every process is up: fusion's first status, the recorder
recording and each camera's first features (a busy machine can take many seconds to start
them; --startup-timeout-s bounds the wait). A process that exits or does not come up, or a
run without a single pose, is one line naming the process and its log file, exit code 1.
The default outputs (demo.mcap, demo-summary.json) are replaced on every run; an --out or
--summary you name is not replaced unless --force.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common.geometry import pose_to_transform, rotation_angle_rad
from common.messages import MessageError, decode
from common.transport import find_free_tcp_port, open_session
from services.cli import (
    ArgumentParser,
    CliError,
    UsageError,
    console_main,
    int_range,
    non_negative_int,
    positive_float,
)

RIG_NAME = "demo"
DEFAULT_OUT = Path("demo.mcap")
DEFAULT_SUMMARY = Path("demo-summary.json")
# A camera imports OpenCV, loads its models and renders its first frame: seconds, more on a busy machine.
DEFAULT_STARTUP_TIMEOUT_S = 120.0
RECORDER_READY_TEXT = "recording handtrack/"  # the recorder logs this once it is subscribed


class DemoError(CliError):
    """A demo process failed or never came up; the text names it and its log file (exit code 1)."""

    exit_code = 1


def _zenoh_router(port: int):
    """The demo's router session (a context manager); TransportError if it cannot listen."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return open_session(conf)


class Watcher:
    """Subscribes to the rig and keeps what the summary needs (bounded by the run length)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.features: dict[str, int] = {}
        self.refs: dict[int, np.ndarray] = {}
        self.poses: list[tuple[int, int, object]] = []  # (t_capture_ns, t_receive_ns, msg)
        self.status = None
        self.bad = 0
        self.status_seen = 0

    def reset(self) -> None:
        """Forget what was seen so far (the summary covers the timed window only)."""
        with self.lock:
            self.features.clear()
            self.refs.clear()
            self.poses.clear()

    def on_sample(self, sample) -> None:
        t_rx = time.time_ns()
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes())
        except MessageError:
            with self.lock:
                self.bad += 1
            return
        with self.lock:
            if key.endswith("/features"):
                self.features[msg.cam_id] = self.features.get(msg.cam_id, 0) + 1
            elif key.endswith("/reference/pose"):
                self.refs[msg.t_capture_ns] = msg.pose
            elif key.endswith("/fusion/pose"):
                self.poses.append((msg.t_capture_ns, t_rx, msg))
            elif key.endswith("/fusion/status"):
                self.status = msg
                self.status_seen += 1

    def summary(self, recorder_drops: int) -> dict:
        with self.lock:
            poses = list(self.poses)
            refs = dict(self.refs)
            features = dict(self.features)
            status = self.status
        lat = np.array([(rx - t) / 1e6 for t, rx, _ in poses])
        tracked = [m for _, _, m in poses if m.status != "lost"]
        finger_err, rot, pos = [], [], []
        for m in tracked:
            ref = refs.get(m.t_capture_ns)
            if ref is None or m.frame_id != "world":
                continue
            est = m.to_pose_vector()
            finger_err.append(np.abs(est[6:] - ref[6:]))
            A, B = pose_to_transform(est[3:6], est[:3]), pose_to_transform(ref[3:6], ref[:3])
            rot.append(float(np.degrees(rotation_angle_rad(A[:3, :3], B[:3, :3]))))
            pos.append(float(1000 * np.linalg.norm(A[:3, 3] - B[:3, 3])))
        fusion_drops = 0
        if status is not None:
            fusion_drops = sum(v for k, v in status.counters.items() if k.startswith("drop."))
        nan = float("nan")
        return {
            "frames_per_camera": features,
            "poses": len(poses),
            "tracked_share": len(tracked) / len(poses) if poses else 0.0,
            "finger_dof_median_abs_rad": float(np.median(finger_err)) if finger_err else nan,
            "root_rot_median_deg": float(np.median(rot)) if rot else nan,
            "root_pos_median_mm": float(np.median(pos)) if pos else nan,
            "e2e_ms_p50": float(np.percentile(lat, 50)) if len(lat) else nan,
            "e2e_ms_p99": float(np.percentile(lat, 99)) if len(lat) else nan,
            "drops": {"fusion": int(fusion_drops), "recorder": int(recorder_drops),
                      "undecodable_seen_by_demo": self.bad,
                      "fusion_skipped_sets": int(status.counters.get("skipped_sets", 0)) if status else 0},
            "matched_reference": len(finger_err),
        }


def _spawn(args: list[str], log_dir: Path, name: str) -> subprocess.Popen:
    log = open(log_dir / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
    return subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT)


def _log_tail(path: Path) -> str:
    """The last non-empty line of a process log (its error, usually)."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][-300:] if lines else ""


def _wait_until(what: dict[str, object], procs: dict[str, subprocess.Popen], log_dir: Path,
                timeout_s: float) -> None:
    """Wait until every `what[name]()` is true; DemoError naming the first process that exits
    or is not up within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    pending = dict(what)
    while pending:
        for name in list(pending):
            if pending[name]():
                del pending[name]
        for name, p in procs.items():
            if p.poll() is not None:
                log = log_dir / f"{name}.log"
                raise DemoError(f"{name} exited with code {p.returncode} while starting; see {log}: "
                                f"{_log_tail(log)}")
        if not pending:
            return
        if time.monotonic() > deadline:
            name = next(iter(pending))
            raise DemoError(f"{name} did not come up within {timeout_s:g} s (no first message; a busy "
                            f"machine? raise --startup-timeout-s); see {log_dir / (name + '.log')}")
        time.sleep(0.1)


def run_demo(duration_s: float, out: Path, summary_path: Path, fps: float, log_dir: Path,
             seed: int, startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S, live_port: int = 0,
             live_render: bool = False) -> int:
    from tqdm import tqdm

    log_dir.mkdir(parents=True, exist_ok=True)
    port = find_free_tcp_port()
    zargs = ["--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
             "--rig-name", RIG_NAME, "--log-level", "INFO"]
    watcher = Watcher()
    with _zenoh_router(port) as router:
        sub = router.declare_subscriber(f"handtrack/{RIG_NAME}/**", watcher.on_sample)
        procs = {
            "recorder": _spawn(["services.recorder", "--out", str(out), "--overwrite", *zargs], log_dir,
                               "recorder"),
            "fusion": _spawn(["services.fusion.service", "--mode", "type2", *zargs], log_dir, "fusion"),
        }
        if live_port:
            procs["live"] = _spawn(["services.live", "--port", str(live_port), *zargs], log_dir, "live")
        # Render ahead: every frame of the run (and 2 s of slack) before the cameras publish, so
        # the figures below are the pipeline's, not the renderer's.
        ahead = [] if live_render else ["--prerender-frames", str(int(math.ceil((duration_s + 2.0) * fps)))]
        failed = None
        startup_error = None
        seconds = max(1, math.ceil(duration_s))
        try:
            # Fusion and the recorder subscribe before the cameras start; the timed run starts
            # once every camera publishes (however long this machine takes to start them).
            _wait_until({"fusion": lambda: watcher.status_seen > 0,
                         "recorder": lambda: RECORDER_READY_TEXT in (log_dir / "recorder.log").read_text()},
                        procs, log_dir, startup_timeout_s)
            for cam in ("cam0", "cam1"):
                procs[cam] = _spawn(["services.camera_agent.agent", "--id", cam, "--source", "sim",
                                     "--fps", str(fps), "--seed", str(seed), *ahead, *zargs], log_dir, cam)
            _wait_until({cam: (lambda c=cam: watcher.summary(0)["frames_per_camera"].get(c, 0) > 0)
                         for cam in ("cam0", "cam1")}, procs, log_dir, startup_timeout_s)
            watcher.reset()  # the summary covers the timed window only
            if live_port:  # once the session runs, so a failed start stays one error line
                print(f"live: Foxglove -> Open connection -> Foxglove WebSocket -> ws://localhost:{live_port}",
                      flush=True)
            with tqdm(total=seconds, desc="demo", unit="s",
                      bar_format="{desc}: {n}/{total} s |{bar}| {postfix}") as bar:
                for _ in range(seconds):
                    time.sleep(1.0)
                    s = watcher.summary(0)
                    bar.set_postfix_str(f"poses {s['poses']}, tracked {s['tracked_share']:.2f}, "
                                        f"frames {sum(s['frames_per_camera'].values())}")
                    bar.update(1)
                    if "live" in procs and procs["live"].poll() is not None:  # e.g. its port is taken
                        code = procs.pop("live").returncode
                        bar.write(f"demo: the live server stopped (exit code {code}, see "
                                  f"{log_dir}/live.log); the demo goes on", file=sys.stderr)
                    dead = [n for n, p in procs.items() if p.poll() is not None]
                    if dead:
                        failed = dead
                        break
        except KeyboardInterrupt:
            print("interrupted: stopping", file=sys.stderr)
        except DemoError as exc:
            startup_error = exc  # reported once the processes are stopped
        finally:
            for name in ("cam0", "cam1", "fusion", "recorder", "live"):
                p = procs.get(name)
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            codes = {}
            for name, p in procs.items():
                try:
                    codes[name] = p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = "killed"
            sub.undeclare()
    if startup_error is not None:
        raise startup_error
    recorder_drops = _recorder_drops(log_dir / "recorder.log")
    summary = watcher.summary(recorder_drops)
    summary["exit_codes"] = codes
    summary["recording"] = str(out)
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    _print_summary(summary, out, summary_path)
    if failed:
        name = failed[0]
        raise DemoError(f"{', '.join(failed)} stopped early (exit code {codes[name]}); see "
                        f"{log_dir / (name + '.log')}: {_log_tail(log_dir / (name + '.log'))}")
    if not summary["poses"]:
        raise DemoError(f"fusion published no pose in {duration_s:g} s although both cameras ran; "
                        f"see {log_dir / 'fusion.log'}")
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        name = next(iter(bad))
        raise DemoError(f"{name} exited with code {bad[name]} when stopped (all: {bad}); see "
                        f"{log_dir / (name + '.log')}: {_log_tail(log_dir / (name + '.log'))}")
    return 0


def _recorder_drops(log_path: Path) -> int:
    """The recorder logs `dropped N` on exit; 0 when it said nothing about drops."""
    try:
        text = log_path.read_text()
    except OSError:
        return 0
    import re

    found = re.findall(r"dropped[= ](\d+)", text)
    return int(found[-1]) if found else 0


def _print_summary(s: dict, out: Path, summary_path: Path) -> None:
    print()
    print("handtrack demo summary")
    print(f"  frames per camera       {s['frames_per_camera']}")
    print(f"  poses                   {s['poses']}  (tracked share {s['tracked_share']:.3f})")
    print(f"  finger DOF median error {s['finger_dof_median_abs_rad']:.3f} rad")
    print(f"  root error (median)     {s['root_rot_median_deg']:.2f} deg, {s['root_pos_median_mm']:.1f} mm")
    print(f"  capture-to-pose latency p50 {s['e2e_ms_p50']:.1f} ms, p99 {s['e2e_ms_p99']:.1f} ms")
    print(f"  drops                   {s['drops']}")
    print(f"  recording               {out}   summary {summary_path}")
    print()
    print("Open it in Foxglove: File > Open local file > " + str(out) + ", then Layouts > Import")
    print("deploy/foxglove/handtrack-layout.json. Or: recorder info " + str(out))


@console_main("handtrack-demo")
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="handtrack-demo", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=positive_float, default=20.0,
                   help="how long to run once every process is up (20 s)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"recording (default {DEFAULT_OUT}, replaced on every run)")
    p.add_argument("--summary", type=Path, default=None,
                   help=f"summary JSON (default {DEFAULT_SUMMARY}, replaced on every run)")
    p.add_argument("--force", action="store_true",
                   help="replace an --out or --summary you named if it exists")
    p.add_argument("--fps", type=positive_float, default=20.0, help="camera frame rate (20: two rendering "
                   "cameras, fusion and the recorder share this machine's cores)")
    p.add_argument("--seed", type=non_negative_int, default=7, help="glove motion seed (7)")
    p.add_argument("--live-render", action="store_true",
                   help="render every frame live instead of ahead (the renderer then competes with the "
                        "pipeline for the CPU, and the latency figures include it)")
    p.add_argument("--log-dir", type=Path, default=Path("demo-logs"), help="per-process logs (demo-logs/)")
    p.add_argument("--startup-timeout-s", type=positive_float, default=DEFAULT_STARTUP_TIMEOUT_S,
                   help=f"give up if a process is not up this long after it started "
                        f"({DEFAULT_STARTUP_TIMEOUT_S:.0f} s)")
    p.add_argument("--live-port", type=int_range(0, 65535), default=8765, metavar="PORT",
                   help="also serve the session live to Foxglove on ws://localhost:PORT (8765; 0: no live "
                        "server)")
    args = p.parse_args(argv)
    for given, flag in ((args.out, "--out"), (args.summary, "--summary")):
        if given is not None and given.exists() and not args.force:
            raise UsageError(f"{flag} {given} already exists (--force replaces it)")
    return run_demo(args.duration_s, args.out or DEFAULT_OUT, args.summary or DEFAULT_SUMMARY, args.fps,
                    args.log_dir, args.seed, args.startup_timeout_s, live_port=args.live_port,
                    live_render=args.live_render)


if __name__ == "__main__":
    raise SystemExit(main())
