"""Fusion's CPU time per frame set, this checkout against another (e.g. `git archive main | tar -x
-C /tmp/old`), both in one process and stepped frame by frame in turn on `bench_fusion`'s frames,
so the machine's drift (other jobs, up to 1.6x within minutes here) hits both alike. Each build
keeps its own modules; `sys.modules` is switched to a build's before its step (the trackers import
some kernels lazily). Prints each pass's p50 / p99 / mean thread CPU time (ms) and the p50 ratio.
Absolute times run above `bench_fusion`'s (two trackers share the caches): quote the ratio.

`python -m bench.fusion_paired --old-code /tmp/old [--cameras 8] [--passes 3]`
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

_PACKAGES = ("common", "services", "sim", "bench")


def _load(root: Path, n_cameras: int) -> dict:
    """Import one build from `root` (its kernels loaded) and return what a pass needs."""
    for name in [k for k in sys.modules if k.split(".")[0] in _PACKAGES]:
        del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        from common.hand_model import load_hand_model
        from common.kernel_loader import load_all
        from common.obs_model import ObservationModel, load_default_prior
        from common.rig import default_sim_rig_path, load_rig
        from services.calibrate.sim import ring_rig
        from services.fusion.tracker import Mode, Tracker, TrackerConfig

        load_all()
        hand = load_hand_model()
        if n_cameras:
            ring = ring_rig(8, radius_m=0.67, height_m=0.3)
            cameras = {c: ring.cameras[c] for c in list(ring.cameras)[:: 8 // n_cameras]}
        else:
            cameras = load_rig(default_sim_rig_path()).cameras
        return {"hand": hand, "model": ObservationModel(hand, prior=load_default_prior()), "Tracker": Tracker,
                "config": TrackerConfig(mode=Mode.TYPE2), "cameras": cameras,
                "modules": {k: v for k, v in sys.modules.items() if k.split(".")[0] in _PACKAGES}}
    finally:
        sys.path.remove(str(root))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Frames: bench_fusion's sequence (2 cameras, 240 frame sets) or, "
                                        "with --cameras, its ring rig (90 frame sets).")
    ap.add_argument("--old-code", type=Path, required=True, help="root of the other checkout (holds common/)")
    ap.add_argument("--cameras", type=int, default=0, choices=(0, 1, 2, 4, 8),
                    help="ring rig cameras (default 0: the 2-camera sim rig)")
    ap.add_argument("--passes", type=int, default=3, help="timed passes after one warm-up pass (default 3)")
    args = ap.parse_args(argv)
    if not (args.old_code / "common" / "__init__.py").is_file():
        print(f"error: {args.old_code} holds no common/ package", file=sys.stderr)
        return 2
    if args.passes < 1:
        print("error: --passes must be >= 1", file=sys.stderr)
        return 2
    here = Path(__file__).resolve().parents[1]
    builds = {"old": _load(args.old_code.resolve(), args.cameras), "new": _load(here, args.cameras)}
    sys.modules.update(builds["new"]["modules"])
    from common.hand_model import load_hand_model
    from services.calibrate.sim import ring_rig
    from services.eval.fusion_eval import generate_sequence

    frames = 90 if args.cameras else 240
    ring = ring_rig(8, radius_m=0.67, height_m=0.3)
    rig_cameras = ring.cameras if args.cameras else builds["new"]["cameras"]
    from common.rig import Rig

    seq = generate_sequence(load_hand_model(), Rig(name="paired", cameras=dict(rig_cameras)), 7, frames,
                            progress=False)
    gc.freeze()
    out: dict[str, list[tuple[float, float, float]]] = {name: [] for name in builds}
    for p in range(args.passes + 1):
        trackers = {n: b["Tracker"](b["hand"], b["model"], b["config"]) for n, b in builds.items()}
        cpu: dict[str, list[float]] = {n: [] for n in builds}
        for k in range(frames):
            for n in (("old", "new") if k % 2 == 0 else ("new", "old")):
                sys.modules.update(builds[n]["modules"])
                cams = builds[n]["cameras"]
                obs = {c: seq.rendered[c][k] for c in cams}
                c0 = time.thread_time()
                trackers[n].step(int(seq.t_ns[k]), obs, cams)
                cpu[n].append((time.thread_time() - c0) * 1e3)
        if p:  # pass 0 warms up
            for n in builds:
                out[n].append((float(np.percentile(cpu[n], 50)), float(np.percentile(cpu[n], 99)),
                               float(np.mean(cpu[n]))))
    for n, rows in out.items():
        a = np.array(rows)
        print(f"{n}: p50 " + " / ".join(f"{x:.2f}" for x in a[:, 0]) + "  p99 "
              + " / ".join(f"{x:.2f}" for x in a[:, 1]) + "  mean " + " / ".join(f"{x:.2f}" for x in a[:, 2]))
    ratio = np.array(out["new"])[:, 0] / np.array(out["old"])[:, 0]
    print("new / old p50: " + " / ".join(f"{x:.3f}" for x in ratio))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
