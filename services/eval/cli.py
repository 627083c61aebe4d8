"""`handtrack-eval`: the paper's evaluations, offline.

    handtrack-eval fusion --json eval.json --figures out/       # exact, phase1, single, type1, type2
    handtrack-eval fusion --conditions phase1 type2 --frames 300
    handtrack-eval detector --json detector.json                # feature-extraction accuracy
    handtrack-eval detector --scene randomised --rig common/data/sim-3cam.toml
    handtrack-eval fusion --scene randomised --conditions type2  # on randomised test scenes
    handtrack-eval fusion --hands both                          # right and left hands at once
    handtrack-eval fit-prior --out prior.json                   # canonical posture prior
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common.config import ConfigError
from common.hand_model import load_hand_model
from common.obs_model import PosturePrior, load_default_prior
from common.rig import default_sim_rig_path, load_rig
from services.cli import (
    ArgumentParser,
    UsageError,
    console_main,
    non_negative_int,
    positive_float,
    positive_int,
)

PRIOR_TRAINING_SEED = 1000  # never an evaluation seed (sim.seeds.TRAIN_SEEDS)


def _check_eval_seeds(args) -> None:
    """Warn when an evaluation would score on training or validation seeds."""
    from sim.seeds import seed_split

    if args.seed is None:
        return
    if args.seed == PRIOR_TRAINING_SEED:
        print(f"handtrack-eval: warning: seed {args.seed} is the prior's training seed", file=sys.stderr)
    elif args.scene == "randomised":
        split = {seed_split(s) for s in range(args.seed, args.seed + args.scenes)}
        if split != {"test"}:
            print(f"handtrack-eval: warning: seeds {args.seed}..{args.seed + args.scenes - 1} are not all "
                  f"test seeds (sim/seeds.py); do not report them as test figures", file=sys.stderr)


def _check_scenes(args) -> None:
    if args.frames < 1 or args.scenes < 1:
        raise ValueError("--frames and --scenes must be >= 1")


def _nan_figures(figures: dict, prefix: str = "", in_split: bool = False) -> list[str]:
    """Names of the NaN numbers in a (nested) report: figures with nothing to measure. A bin of a
    split (`by_...`) that counts no sample (`n` 0) is empty by design, not short of frames."""
    out = []
    for k, v in figures.items():
        if isinstance(v, dict):
            if not (in_split and v.get("n") == 0):
                out += _nan_figures(v, f"{prefix}{k}.", in_split=k.startswith("by_"))
        elif isinstance(v, float) and v != v:
            out.append(prefix + k)
    return out


def _too_few_frames(frames: int, nan: list[str], default: int) -> UsageError:
    shown = ", ".join(nan[:4]) + (f" and {len(nan) - 4} more" if len(nan) > 4 else "")
    return UsageError(f"--frames {frames} left nothing to measure for {shown}; use more frames "
                      f"(default {default})")


def _warn_nan(nan: list[str]) -> None:
    shown = ", ".join(nan[:4]) + (f" and {len(nan) - 4} more" if len(nan) > 4 else "")
    print(f"handtrack-eval: warning: nothing to measure for {shown} (NaN in the report)", file=sys.stderr)


def _check_json_out(path: Path | None) -> None:
    """Before a long run: the --json file's folder must exist."""
    if path is not None and not path.parent.is_dir():
        raise UsageError(f"--json {path}: no folder {path.parent}")


def _print_table(report: dict) -> None:
    rows = [("condition", "finger med (rad)", "worst RMSE (rad)", "root rot (deg)", "root pos (mm)",
             "continuity", "fusion p50/p99 (ms)")]
    for name, r in report["conditions"].items():
        rows.append((name, f"{r['finger_dof_median_abs_rad']:.3f}", f"{r['finger_dof_rmse_rad']:.3f}",
                     f"{r['root_rot_median_deg']:.2f}", f"{r['root_pos_median_mm']:.1f}",
                     f"{r['continuity']:.3f}", f"{r['fusion_ms_p50']:.1f}/{r['fusion_ms_p99']:.1f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))


CONDITION_TITLES = {"exact": "exact (noise-free features, 2 cameras, extrinsics)",
                    "phase1": "phase1 (ideal features, 1 camera)", "single": "single (rendered, 1 camera)",
                    "type1": "type1 (rendered, 2 cameras, no extrinsics)",
                    "type2": "type2 (rendered, 2 cameras, extrinsics)",
                    "type2-async": "type2-async (free-running cameras, 30 / 29.97 fps)"}


def markdown_table(report: dict) -> str:
    """The README's evaluation table."""
    rows = ["| condition | finger DOF median (rad) | worst-DOF RMSE (rad) | root rotation median (deg) "
            "| root position median (mm) | continuity | fusion p50 / p99 (ms) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in report["conditions"].items():
        rows.append(f"| {CONDITION_TITLES.get(name, name)} | {r['finger_dof_median_abs_rad']:.3f} "
                    f"| {r['finger_dof_rmse_rad']:.3f} | {r['root_rot_median_deg']:.2f} "
                    f"| {r['root_pos_median_mm']:.1f} | {r['continuity']:.3f} "
                    f"| {r['fusion_ms_p50']:.1f} / {r['fusion_ms_p99']:.1f} |")
    return "\n".join(rows)


def _cmd_fusion(args) -> int:
    from services.eval.fusion_eval import evaluate_fusion

    _check_json_out(args.json)
    if args.hands == "both":
        return _cmd_fusion_hands(args)
    hand = load_hand_model(args.hand)
    rig = load_rig(args.rig or default_sim_rig_path())
    prior = None if args.no_prior else (PosturePrior.load(args.prior) if args.prior else load_default_prior())
    _check_scenes(args)
    _check_eval_seeds(args)
    report = evaluate_fusion(hand, rig, prior, frames=args.frames, seed=args.seed,
                             conditions=tuple(args.conditions), progress=not args.quiet,
                             figures_dir=args.figures, scene=args.scene, n_scenes=args.scenes,
                             camera_distances=args.camera_distances)
    nan = _nan_figures(report["conditions"])
    if nan and args.scene == "randomised":  # a hard scene may leave a figure empty: a result
        _warn_nan(nan)
    elif nan:  # per condition: a condition with no scored frame has every figure NaN
        conditions = sorted({n.split(".")[0] + " (no tracked frame)" for n in nan})
        raise _too_few_frames(args.frames, conditions, 600)
    _print_table(report)
    if "per_camera" in report:
        _print_per_camera(report)
    if args.markdown:
        print(markdown_table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, allow_nan=True) + "\n")
        print(f"wrote {args.json}")
    return 0


def _cmd_fusion_hands(args) -> int:
    from common.hand_model import check_hands, load_default_hand
    from services.eval.hands_eval import evaluate_hands, print_report

    if args.scene != "default" or args.conditions != ["exact", "phase1", "single", "type1", "type2"]:
        raise UsageError("--hands both runs its own condition (type2 on projected features of both hands, "
                         "default scene): drop --scene / --conditions")
    if args.hand:
        raise UsageError("--hands both tracks the shipped right and left hands: drop --hand")
    hands = [load_default_hand("right"), load_default_hand("left")]
    check_hands(hands)
    rig = load_rig(args.rig or default_sim_rig_path())
    prior = None if args.no_prior else (PosturePrior.load(args.prior) if args.prior else load_default_prior())
    report = evaluate_hands(hands, rig, prior, frames=args.frames, seed=7 if args.seed is None else args.seed,
                            progress=not args.quiet, features=args.hand_features, motion=args.two_hand_motion)
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, allow_nan=True) + "\n")
        print(f"wrote {args.json}")
    return 0


def _print_per_camera(report: dict) -> None:
    for cid, r in report["per_camera"].items():
        se = r["marker_side_scale_error"]
        print(f"{cid}: marker found given visible {r['marker_found_given_visible']:.3f} "
              f"(n={r['n_markers_visible_ge_min_side']}), side scale error median {se['median']:+.4f}, "
              f"ring recall {r['ring_recall']:.3f}, precision {r['ring_precision']:.3f}, "
              f"class accuracy {r['ring_class_accuracy']:.3f}")


def _cmd_detector(args) -> int:
    from services.eval.detector_eval import evaluate_detector

    _check_json_out(args.json)
    _check_scenes(args)
    _check_eval_seeds(args)
    hand = load_hand_model(args.hand)
    report = evaluate_detector(n_frames=args.frames, seed=args.seed, rig_path=args.rig, hand=hand,
                               progress=not args.quiet, scene=args.scene, n_scenes=args.scenes)
    nan = _nan_figures({k: v for k, v in report.items() if k != "per_camera"})
    if nan and args.scene == "randomised":
        _warn_nan(nan)
    elif nan:
        raise _too_few_frames(args.frames, nan, 300)
    for k, v in report.items():
        if k != "per_camera":
            print(f"{k:28s} {v}")
    _print_per_camera(report)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def _cmd_fit_prior(args) -> int:
    hand = load_hand_model(args.hand)
    if args.recording:
        from services.recorder.mcapio import RecordingFileError, reference_poses

        try:
            poses = reference_poses(args.recording)
        except RecordingFileError as exc:  # missing, not MCAP, truncated, corrupt: the user's input
            raise UsageError(str(exc)) from None
        source = f"reference stream of {args.recording} ({len(poses)} postures)"
    else:
        from sim.motion import GloveMotion

        t = 1_700_000_000_000_000_000 + np.arange(args.frames, dtype=np.int64) * 33_333_333
        poses = GloveMotion(hand, seed=args.seed).pose(t)
        source = f"GloveMotion seed {args.seed}, {args.frames} frames at 30 fps"
    prior = PosturePrior.fit(np.asarray(poses)[:, 6:], source=source, components=args.components,
                             mixture_floor_rad=args.mixture_floor_rad)
    prior.save(args.out)
    print(f"wrote {args.out}: {source}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="handtrack-eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fusion", help="the paper's conditions on one generated sequence")
    f.add_argument("--conditions", nargs="+", default=["exact", "phase1", "single", "type1", "type2"],
                   choices=["exact", "phase1", "single", "type1", "type2", "type2-async"],
                   help="exact: noise-free features, 2 cameras, type2; phase1: ideal features "
                        "(0.3 px noise), 1 camera; single/type1/type2: rendered; type2-async: free-running "
                        "cameras (30 and 29.97 fps, random phase), paired by nearest capture time "
                        "(default: all but type2-async)")
    f.add_argument("--frames", type=positive_int, default=600, help="sequence length at 30 fps (600)")
    f.add_argument("--seed", type=non_negative_int, default=None,
                   help="default scene: motion seed (7; the prior is fitted on 1000); randomised: the first "
                        "scene seed (default: the first test seed, sim/seeds.py)")
    f.add_argument("--scene", choices=["default", "randomised"], default="default",
                   help="default: the project's renderer; randomised: randomised scenes (sim.scene)")
    f.add_argument("--scenes", type=positive_int, default=4,
                   help="randomised: number of scenes (seeds SEED..SEED+N-1), the frames split evenly (4)")
    f.add_argument("--camera-distances", choices=["rig", "scene"], default="rig",
                   help="randomised: cameras where the rig file puts them (rig), or moved along their axes "
                        "to each scene's distances, 0.4-1.2 m (scene)")
    f.add_argument("--rig", type=Path, default=None,
                   help="rig file (default: the shipped 2-camera sim rig; common/data/sim-3cam.toml has 3)")
    f.add_argument("--hand", type=Path, default=None,
                   help="hand-model file (randomised: the base hand each scene scales)")
    f.add_argument("--hands", choices=["one", "both"], default="one",
                   help="both: the shipped right and left hands at once (type2, 2 cameras, features "
                        "projected from both hands), per-hand figures alone and together: finger DOF "
                        "median, tracking share, frames with the hands swapped, fusion CPU time (one)")
    f.add_argument("--hand-features", choices=["projected", "rendered"], default="projected",
                   help="--hands both: features projected from both hands (0.3 px noise, no occlusion), or "
                        "both gloves rendered by the sim source and extracted (projected)")
    f.add_argument("--two-hand-motion", choices=["independent", "clap", "crossing", "grasp"],
                   default="independent", help="--hands both --hand-features rendered: the two-hand motion "
                                               "(sim.motion.TwoHandMotion; independent)")
    f.add_argument("--prior", type=Path, default=None, help="posture prior JSON (default: shipped)")
    f.add_argument("--no-prior", action="store_true", help="score without the canonical posture prior")
    f.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    f.add_argument("--figures", type=Path, default=None, help="draw the error histograms (PNG) here")
    f.add_argument("--markdown", action="store_true", help="also print the table as Markdown (README)")
    f.add_argument("--quiet", action="store_true", help="no progress bars")
    f.set_defaults(func=_cmd_fusion)
    d = sub.add_parser("detector", help="feature-extraction accuracy on a rendered sequence",
                       description="Score the camera agent's feature extraction against the renderer's "
                                   "ground truth: marker found given visible, corner RMS, marker side scale "
                                   "error (per blur level), ring recall / precision / class accuracy, hand "
                                   "mask IoU; pooled and per camera.")
    d.add_argument("--frames", type=positive_int, default=300,
                   help="frames per camera (300; randomised: over all scenes)")
    d.add_argument("--seed", type=non_negative_int, default=None,
                   help="default scene: motion seed (7); randomised: the first scene seed (default: the "
                        "first test seed, sim/seeds.py)")
    d.add_argument("--scene", choices=["default", "randomised"], default="default",
                   help="default: the project's renderer; randomised: randomised scenes (sim.scene)")
    d.add_argument("--scenes", type=positive_int, default=20,
                   help="randomised: number of scenes (seeds SEED..SEED+N-1), the frames split evenly (20)")
    d.add_argument("--rig", type=Path, default=None, help="rig file (default: the shipped 2-camera sim rig)")
    d.add_argument("--hand", type=Path, default=None,
                   help="hand-model file (randomised: the base hand each scene scales)")
    d.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=_cmd_detector)
    q = sub.add_parser("fit-prior", help="fit the canonical posture prior (sim motion or a recording)",
                       description="Fit the posture prior: a Gaussian per finger and the joint Gaussian "
                                   "over all 20 finger DOF (prior file version 2), from the simulated "
                                   "glove's motion or a recording's reference pose stream.")
    q.add_argument("--out", type=Path, required=True, help="prior JSON to write (fusion-service --prior)")
    q.add_argument("--recording", type=Path, default=None, help="an MCAP with a reference pose stream")
    q.add_argument("--seed", type=non_negative_int, default=PRIOR_TRAINING_SEED,
                   help=f"sim motion seed ({PRIOR_TRAINING_SEED}; keep it apart from evaluation seeds)")
    q.add_argument("--frames", type=positive_int, default=36000,
                   help="sim postures at 30 fps (36000 = 20 min)")
    q.add_argument("--hand", type=Path, default=None, help="hand-model file (default: shipped)")
    q.add_argument("--components", type=non_negative_int, default=16,
                   help="Gaussian mixture components over all 20 DOF, for fingers no camera sees "
                        "(16; 0: none, a version 2 file)")
    q.add_argument("--mixture-floor-rad", type=positive_float, default=0.05,
                   help="added to every mixture component's standard deviations (0.05 rad)")
    q.set_defaults(func=_cmd_fit_prior)
    from services.eval import gesture_eval

    gesture_eval.add_parser(sub)
    return p


@console_main("handtrack-eval")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"handtrack-eval: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
