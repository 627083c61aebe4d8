"""`handtrack-demo` (what `make demo` runs): the whole system on the simulated glove.

Starts, as separate processes talking over real Zenoh on this machine: two sim camera agents
(rendered images, two viewpoints), `fusion-service --mode type2` and the recorder. This
process holds a Zenoh router session they all connect to, watches the streams for about
20 s with a progress display, stops everything cleanly, and prints (and writes to
demo-summary.json) frames per camera, poses, tracked share, errors against the reference,
capture-to-pose latency and drops.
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
from common.transport import find_free_tcp_port

RIG_NAME = "demo"


def _zenoh_router(port: int):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Watcher:
    """Subscribes to the rig and keeps what the summary needs (bounded by the run length)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.features: dict[str, int] = {}
        self.refs: dict[int, np.ndarray] = {}
        self.poses: list[tuple[int, int, object]] = []  # (t_capture_ns, t_receive_ns, msg)
        self.status = None
        self.bad = 0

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
            fusion_drops = sum(v for k, v in status.counters.items() if k.startswith("drop_"))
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


READY_TIMEOUT_S = 90.0  # for the agents to render ahead (2 x ~400 VGA frames on 2 cores: ~10 s)


def run_demo(duration_s: float, out: Path, summary_path: Path, fps: float, log_dir: Path,
             seed: int, live_render: bool = False) -> int:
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
        time.sleep(1.0)  # let fusion and the recorder subscribe before the cameras start
        # Render ahead: every frame of the run (and 2 s of slack) before the cameras start, so
        # the figures below are the pipeline's, not the renderer's.
        ahead = [] if live_render else ["--prerender-frames", str(int(math.ceil((duration_s + 2.0) * fps)))]
        for cam in ("cam0", "cam1"):
            procs[cam] = _spawn(["services.camera_agent.agent", "--id", cam, "--source", "sim",
                                 "--fps", str(fps), "--seed", str(seed), *ahead, *zargs], log_dir, cam)
        failed = None
        try:
            if not live_render:
                failed = _wait_for_cameras(watcher, procs, ("cam0", "cam1"), READY_TIMEOUT_S)
                watcher.reset()
        except KeyboardInterrupt:
            print("interrupted: stopping", file=sys.stderr)
            failed = ["interrupted"]
        try:
            if failed:
                raise _Stop
            with tqdm(total=int(duration_s), desc="demo", unit="s",
                      bar_format="{desc}: {n}/{total} s |{bar}| {postfix}") as bar:
                for _ in range(int(duration_s)):
                    time.sleep(1.0)
                    s = watcher.summary(0)
                    bar.set_postfix_str(f"poses {s['poses']}, tracked {s['tracked_share']:.2f}, "
                                        f"frames {sum(s['frames_per_camera'].values())}")
                    bar.update(1)
                    dead = [n for n, p in procs.items() if p.poll() is not None]
                    if dead:
                        failed = dead
                        break
        except KeyboardInterrupt:
            print("interrupted: stopping", file=sys.stderr)
        except _Stop:
            pass
        finally:
            for name in ("cam0", "cam1", "fusion", "recorder"):
                p = procs[name]
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            codes = {}
            for name, p in procs.items():
                try:
                    codes[name] = p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = "killed"
            sub.undeclare()
    recorder_drops = _recorder_drops(log_dir / "recorder.log")
    summary = watcher.summary(recorder_drops)
    summary["exit_codes"] = codes
    summary["recording"] = str(out)
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    _print_summary(summary, out, summary_path)
    if failed:
        print(f"demo: {', '.join(failed)} stopped early; see {log_dir}/", file=sys.stderr)
        return 1
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        print(f"demo: processes exited with errors {bad}; see {log_dir}/", file=sys.stderr)
        return 1
    return 0


class _Stop(Exception):
    """The run ends before its timed window (a process died while the cameras rendered ahead)."""


def _wait_for_cameras(watcher: Watcher, procs: dict, cams, timeout_s: float) -> list[str] | None:
    """Wait until every camera has published features (they render ahead first); the names
    of processes that died meanwhile, or None."""
    print(f"demo: the cameras render {', '.join(cams)} ahead ...", file=sys.stderr, flush=True)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            return dead
        with watcher.lock:
            if all(watcher.features.get(c, 0) > 0 for c in cams):
                return None
        time.sleep(0.2)
    return [c for c in cams if watcher.features.get(c, 0) == 0]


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handtrack-demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=20.0, help="how long to run (20 s)")
    p.add_argument("--out", type=Path, default=Path("demo.mcap"), help="recording (demo.mcap)")
    p.add_argument("--summary", type=Path, default=Path("demo-summary.json"))
    p.add_argument("--fps", type=float, default=20.0, help="camera frame rate (20)")
    p.add_argument("--live-render", action="store_true",
                   help="render every frame live instead of ahead (the renderer then competes with the "
                        "pipeline for the CPU, and the latency figures include it)")
    p.add_argument("--seed", type=int, default=7, help="glove motion seed (7)")
    p.add_argument("--log-dir", type=Path, default=Path("demo-logs"), help="per-process logs (demo-logs/)")
    args = p.parse_args(argv)
    return run_demo(args.duration_s, args.out, args.summary, args.fps, args.log_dir, args.seed,
                    args.live_render)


if __name__ == "__main__":
    raise SystemExit(main())
