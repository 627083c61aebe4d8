"""`make bench`: run every benchmark, print the figures, write them as one JSON object.

Each `bench/bench_*.py` module exposes `bench_*() -> dict[str, float]`. Figures are medians
of repeated runs measured in this one process; the machine is shared, so compare ratios
measured together rather than absolute numbers across runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import platform
import sys
import time
from pathlib import Path

import bench


def discover() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="make bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, default=Path("bench.json"), help="output file (bench.json)")
    parser.add_argument("--only", action="append", default=[],
                        help="run only these modules (e.g. bench_kinematics); repeatable")
    args = parser.parse_args(argv)
    results: dict[str, object] = {}
    failures: list[str] = []
    for name in discover():
        if args.only and name not in args.only:
            continue
        module = importlib.import_module(f"bench.{name}")
        fn = getattr(module, name, None)
        if fn is None:
            failures.append(f"{name}: no function {name}()")
            continue
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        try:
            figures = fn()
        except Exception as exc:  # a broken benchmark is reported, the others still run
            failures.append(f"{name}: {type(exc).__name__}: {exc}")
            continue
        for key, value in figures.items():
            print(f"  {key:32s} {value}")
        results.update(figures)
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    results["_meta"] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "failures": failures,
    }
    args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, sort_keys=True))
    for f in failures:
        print(f"[bench] FAILED {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
