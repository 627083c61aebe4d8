"""Recorder throughput: four VGA cameras at 30 fps for 10 s into one recorder, over real Zenoh.

A publisher subprocess plays four camera agents (a ~45-55 KB JPEG frame and a features
message per camera and frame, camera info once a second) with the live QoS of
docs/protocol.md (congestion control DROP); the recorder runs in this process with its
defaults (Foxglove view included, zstd chunks, fsync every 0.5 s) on loopback. Figures:
`recorder_mb_per_s` (file bytes written per second of offered traffic) and
`recorder_drop_ratio` (offered messages missing from the file, for any reason: the
recorder's queue or Zenoh); the requirement is a drop ratio of 0.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import keys
from common.transport import declare_publisher, find_free_tcp_port, loopback_config, open_session

RIG = "bench"
N_CAMS = 4
FPS = 30
SECONDS = 10.0
ROOT = Path(__file__).resolve().parents[1]


def publish(port: int, seconds: float) -> dict:
    """The publisher side (run in a subprocess): returns what was offered."""
    from services.recorder.synthetic import SyntheticRig

    rig = SyntheticRig(N_CAMS, jpeg_bytes=56_000, jpeg_variants=48)
    offered = 0
    payload_bytes = 0
    with open_session(loopback_config(connect_ports=[port])) as session:
        pubs = {}
        for cam in rig.cams:
            for key in (keys.cam_frame(RIG, cam.cam_id), keys.cam_features(RIG, cam.cam_id),
                        keys.cam_info(RIG, cam.cam_id)):
                pubs[key] = declare_publisher(session, key)
        if not all(p.wait_matching(15.0) for p in pubs.values()):
            raise RuntimeError("the recorder did not subscribe")
        t0 = time.monotonic()
        i = 0
        while True:
            tick = t0 + i / FPS
            if tick - t0 >= seconds:
                break
            delay = tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t_cap = time.time_ns()
            pose = rig.pose_at(i / FPS)
            for cam in rig.cams:
                msgs = [(keys.cam_frame(RIG, cam.cam_id), rig.frame(cam, i, t_cap)),
                        (keys.cam_features(RIG, cam.cam_id), rig.features(cam, pose, i, t_cap))]
                if i % FPS == 0:
                    msgs.append((keys.cam_info(RIG, cam.cam_id), rig.info(cam, t_cap)))
                for key, msg in msgs:
                    payload = msg.encode()
                    pubs[key].put_payload(payload)
                    offered += 1
                    payload_bytes += len(payload)
            i += 1
        elapsed = time.monotonic() - t0
        time.sleep(0.3)  # let Zenoh send what it has queued before closing
    return {"offered": offered, "payload_bytes": payload_bytes, "seconds": elapsed,
            "frame_bytes": [len(j) for j in rig.jpegs]}


def bench_recorder() -> dict:
    """Offer 4 x VGA @ 30 fps for 10 s to an in-process recorder; MB/s written and drop ratio."""
    from services.recorder.recorder import Recorder, RecorderConfig

    port = find_free_tcp_port()
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        out = Path(tmp) / "bench.mcap"
        recorder = Recorder(RecorderConfig(out=out, rig=RIG))
        with open_session(loopback_config(listen_port=port)) as session:
            recorder.start(session)
            cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
            proc = subprocess.run(
                [sys.executable, "-m", "bench.bench_recorder", "--publish", str(port),
                 "--seconds", str(SECONDS)],
                cwd=ROOT, capture_output=True, text=True, timeout=SECONDS + 30)
            if proc.returncode != 0:
                recorder.stop()
                raise RuntimeError(f"publisher failed: {proc.stderr.strip()[-2000:]}")
            offered = json.loads(proc.stdout.strip().splitlines()[-1])
            deadline = time.monotonic() + 5.0
            while recorder.received < offered["offered"] and time.monotonic() < deadline:
                time.sleep(0.05)
            cpu1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
            t_stop = time.monotonic()
            stats = recorder.stop()
            drain_s = time.monotonic() - t_stop
        file_bytes = out.stat().st_size
    missing = offered["offered"] - stats["recorded"]
    return {
        "recorder_mb_per_s": file_bytes / offered["seconds"] / 1e6,
        "recorder_drop_ratio": max(missing, 0) / offered["offered"],
        "recorder_offered_mb_per_s": offered["payload_bytes"] / offered["seconds"] / 1e6,
        "recorder_offered_messages": float(offered["offered"]),
        "recorder_queue_drops": float(stats["dropped"]),
        "recorder_queue_max_depth": float(stats["queue_max_depth"]),
        "recorder_stop_drain_s": drain_s,
        # CPU of the recorder process (Zenoh threads + writer) per second of traffic, in cores
        "recorder_cpu_cores": (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime)
        / (wall1 - wall0),
        "recorder_frame_kb": sum(offered["frame_bytes"]) / len(offered["frame_bytes"]) / 1e3,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--publish", type=int, metavar="PORT", default=None,
                   help="internal: run the publisher side, connecting to a recorder on PORT")
    p.add_argument("--seconds", type=float, default=SECONDS)
    args = p.parse_args(argv)
    if args.publish is not None:
        print(json.dumps(publish(args.publish, args.seconds)))
        return 0
    t0 = time.perf_counter()
    print(json.dumps(bench_recorder(), indent=2))
    print(f"total {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
