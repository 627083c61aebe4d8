"""handtrack-calibrate: intrinsics | extrinsics | hand | glove.

Writes the rig file (`[[camera]]` entries, common/rig.py) and hand-model files the services
read. Every command prints a quality report; `--sim` runs it on rendered data with the
rendering rig as ground truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from common.camera import CameraModel
from common.config import ConfigError
from common.geometry import invert_transform
from common.rig import Rig, default_sim_rig_path, load_rig, rig_to_toml
from services.calibrate.board import (
    DICTIONARIES,
    BoardSpec,
    CalibrationError,
    detect_board,
    random_intrinsics_views,
    render_board,
)
from services.calibrate.extrinsics import calibrate_extrinsics
from services.calibrate.intrinsics import calibrate_intrinsics, detect_all, list_images, read_image
from services.calibrate.printables import PAPERS_MM as P_PAPERS
from services.cli import (
    ArgumentParser,
    console_main,
    non_negative_int,
    positive_float,
    positive_int,
)

DEFAULT_GLOVE_OUT = Path("ring_classifier.yml.gz")  # in the working directory, never the package
# Fewest training blobs per class (each finger and clutter) for a model the agents may load.
# Measured: 86..113 per finger (80 labelled frames per camera, tests/test_calibrate_glove.py)
# classify another seed's rings at >= 98 %; 50 is about half that. Empty or tiny classes
# (7,0,0,0,3,33 from a 1-frame run) teach the forest nothing about the missing fingers: one
# such model cut ring recall from 1.0 to 0.21 (issue 14). The shipped model has 613..916.
MIN_SAMPLES_PER_CLASS = 50


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w <= 0 or h <= 0:
            raise ValueError
        return w, h
    except ValueError:
        msg = f"expected WIDTHxHEIGHT in px (e.g. 640x480), got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def _squares(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.lower().split("x"))
        return x, y
    except ValueError:
        msg = f"expected COLUMNSxROWS of squares (e.g. 9x6), got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def _add_board_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("board (as printed by `handtrack-calibrate print board`)")
    g.add_argument("--board", type=_squares, default=(9, 6), help="squares COLUMNSxROWS (default: 9x6)")
    g.add_argument("--square-mm", type=positive_float, default=30.0,
                   help="chessboard square side, measured on the print (default: 30)")
    g.add_argument("--marker-mm", type=positive_float, default=22.0,
                   help="ArUco marker side inside a white square (default: 22)")
    g.add_argument("--dict", default="DICT_5X5_100", choices=sorted(DICTIONARIES),
                   help="ArUco dictionary of the board's markers (default: DICT_5X5_100)")


def _spec(args) -> BoardSpec:
    try:
        return BoardSpec(args.board[0], args.board[1], args.square_mm / 1000.0, args.marker_mm / 1000.0,
                         args.dict)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None


def _load_rig_or_none(path: Path | None) -> Rig | None:
    if path is None or not path.exists():
        return None
    return load_rig(path)


def _write_rig(rig: Rig, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(rig_to_toml(rig))
    load_rig(out)  # round-trip check
    print(f"wrote {out}")


def _save_images(folder: Path | None, images: dict[str, list[np.ndarray]] | list[np.ndarray]) -> None:
    if folder is None:
        return
    if isinstance(images, dict):
        for cid, ims in images.items():
            (folder / cid).mkdir(parents=True, exist_ok=True)
            for i, im in enumerate(ims):
                cv2.imwrite(str(folder / cid / f"view{i:03d}.png"), im)
    else:
        folder.mkdir(parents=True, exist_ok=True)
        for i, im in enumerate(images):
            cv2.imwrite(str(folder / f"view{i:03d}.png"), im)
    print(f"saved rendered views under {folder}")


# ----------------------------------------------------------------------------- intrinsics


def cmd_intrinsics(args) -> int:
    spec = _spec(args)
    truth: CameraModel | None = None
    if args.sim:
        sim_rig = load_rig(args.sim_rig or default_sim_rig_path())
        if args.id not in sim_rig.cameras:
            raise CalibrationError(f"--id {args.id!r} is not a camera of the sim rig "
                                   f"({', '.join(sim_rig.camera_ids)})")
        truth = sim_rig.cameras[args.id]
        from tqdm import tqdm

        from sim.render import make_background

        views = random_intrinsics_views(spec, truth, args.views, seed=args.seed, min_visible=0.5)
        bg = make_background(truth.width_px, truth.height_px, [args.seed, 7])
        rng = np.random.default_rng(args.seed)
        images = [render_board(spec, truth, v, background=bg, rng=rng).image_bgr
                  for v in tqdm(views, desc="render board", unit="img")]
        _save_images(args.save_images, images)
        names, dets, size = detect_all(images, spec)
    elif args.live:
        from common.transport import zenoh_config_from_args
        from services.calibrate.live import collect_live_views

        images = collect_live_views(zenoh_config_from_args(args), args.rig_name, args.id, spec, args.views,
                                    min_corners=args.min_corners, timeout_s=args.timeout_s,
                                    no_frames_s=args.no_frames_s)
        _save_images(args.save_images, images)
        names, dets, size = detect_all(images, spec)
    else:
        if args.images is None:
            raise CalibrationError("give --images DIR, --live or --sim")
        names, dets, size = detect_all(list_images(args.images), spec)
    if args.size is not None and tuple(args.size) != tuple(size):
        raise CalibrationError(f"--size {args.size[0]}x{args.size[1]} but the images are {size[0]}x{size[1]}")
    base = _load_rig_or_none(args.out) or _load_rig_or_none(args.rig)
    prev = base.cameras.get(args.id) if base is not None else None
    res = calibrate_intrinsics(names, dets, size, spec, args.id, min_corners=args.min_corners,
                               reject_k=args.reject_k, n_dist=args.dist_coeffs,
                               cam2world=prev.cam2world if prev is not None else None)
    print(res.report())
    from services.calibrate.quality import intrinsics_quality

    quality = intrinsics_quality(res, dets, size, spec)
    print(quality.report())
    if truth is not None:
        c = res.camera
        print(f"  vs rendering camera: fx {100 * (c.fx / truth.fx - 1):+.3f} %"
              f"  fy {100 * (c.fy / truth.fy - 1):+.3f} %"
              f"  cx {c.cx - truth.cx:+.3f} px  cy {c.cy - truth.cy:+.3f} px")
    if not quality.ok and not args.accept_poor:
        raise CalibrationError(f"camera {args.id}: calibration refused: {quality.refusal()}")
    cams = dict(base.cameras) if base is not None else {}
    cams[args.id] = res.camera
    rig = Rig(name=base.name if base is not None else args.rig_name, cameras=cams)
    _write_rig(rig, args.out)
    return 0


# ----------------------------------------------------------------------------- extrinsics


def _ring_or_file(text: str) -> Rig:
    if text.startswith("ring:"):
        from services.calibrate.sim import ring_rig

        n = text.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise CalibrationError(f"--sim-rig {text!r}: expected ring:N with N >= 1 cameras, or a rig file")
        return ring_rig(int(n))
    return load_rig(text)


def cmd_extrinsics(args) -> int:
    spec = _spec(args)
    truth: Rig | None = None
    if args.sim:
        from services.calibrate.sim import extrinsic_board_poses, render_extrinsic_views

        truth = _ring_or_file(args.sim_rig) if args.sim_rig else load_rig(default_sim_rig_path())
        ref_id = args.reference or truth.reference_camera_id
        # Intrinsics as rendered; only the reference camera keeps its pose (fixes the world).
        rig = Rig(truth.name, {c: CameraModel(c, m.width_px, m.height_px, m.K, m.dist,
                                              m.cam2world if c == ref_id else None)
                               for c, m in truth.cameras.items()})
        poses = extrinsic_board_poses(truth, spec, args.views, seed=args.seed)
        images = render_extrinsic_views(truth, spec, poses, seed=args.seed)
        _save_images(args.save_images, images)
    elif args.live:
        if args.rig is None:
            raise CalibrationError("--live needs --rig FILE with every camera's intrinsics")
        from common.transport import zenoh_config_from_args
        from services.calibrate.live import collect_live_sets

        rig = load_rig(args.rig)
        images = collect_live_sets(zenoh_config_from_args(args), args.rig_name, rig, spec, args.views,
                                   min_corners=args.min_corners, timeout_s=args.timeout_s,
                                   tolerance_ms=args.tolerance_ms, no_frames_s=args.no_frames_s)
        _save_images(args.save_images, images)
    else:
        if args.images is None or args.rig is None:
            raise CalibrationError("give --rig FILE (intrinsics) and --images DIR (DIR/<cam_id>/<view>.png), "
                                   "--live, or --sim")
        rig = load_rig(args.rig)
        images = _load_synchronized(args.images, rig)
    from tqdm import tqdm

    dets = {c: [detect_board(im, spec) if im is not None else None for im in ims]
            for c, ims in tqdm(images.items(), desc="detect board", unit="cam")}
    res = calibrate_extrinsics(rig, dets, spec, reference_id=args.reference, min_corners=args.min_corners)
    print(res.report())
    from services.calibrate.quality import extrinsics_quality

    quality = extrinsics_quality(res)
    print(quality.report())
    if truth is not None:
        print("  vs rendering rig:")
        for cid, cam in res.rig.cameras.items():
            E = invert_transform(truth.cameras[cid].cam2world) @ cam.cam2world
            ang = np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec()))
            dt = np.linalg.norm(cam.cam2world[:3, 3] - truth.cameras[cid].cam2world[:3, 3]) * 1000
            print(f"    {cid:<8} rotation {ang:.3f} deg  translation {dt:.2f} mm")
    if not quality.ok and not args.accept_poor:
        raise CalibrationError(f"extrinsics refused: {quality.refusal()}")
    _write_rig(res.rig, args.out)
    return 0


def _load_synchronized(folder: Path, rig: Rig) -> dict[str, list[np.ndarray | None]]:
    if not folder.is_dir():
        raise CalibrationError(f"image folder {str(folder)!r} does not exist")
    per_cam: dict[str, dict[str, Path]] = {}
    for cid in rig.camera_ids:
        sub = folder / cid
        if not sub.is_dir():
            raise CalibrationError(f"no folder {str(sub)!r} for camera {cid} "
                                   "(expected DIR/<cam_id>/<view>.png)")
        per_cam[cid] = {p.stem: p for p in list_images(sub)}
    stems = sorted(set().union(*[set(v) for v in per_cam.values()]))
    return {cid: [read_image(files[s]) if s in files else None for s in stems]
            for cid, files in per_cam.items()}


# ----------------------------------------------------------------------------- print


def cmd_print(args) -> int:
    from services.calibrate import printables as P

    if args.target == "board":
        fig, layout = P.board_page(_spec(args), args.paper)
        x0, y0, bw, bh = layout["board_mm"]
        what = f"ChArUco board {bw:.0f} x {bh:.0f} mm"
    else:
        from common.hand_model import load_hand_model
        from services.camera_agent.features import FeatureConfig

        hand = load_hand_model(args.hand)
        markers = P.palm_marker_list(hand, None if args.no_root_marker else args.root_marker_id,
                                     args.root_marker_mm)
        fig, _ = P.markers_page(markers, FeatureConfig().aruco_dictionary, args.paper)
        what = "markers " + ", ".join(f"id {m.marker_id} ({m.side_mm:g} mm)" for m in markers)
    P.save_page(fig, args.out, args.dpi)
    print(f"wrote {args.out}: {what} on {args.paper.upper()}; print at 100 % (actual size) and check the "
          "100 mm scale bar with a ruler")
    return 0


# ----------------------------------------------------------------------------- hand, glove


def cmd_hand(args) -> int:
    from services.calibrate import hand as H

    return H.run(args)


def _inside_package(path: Path) -> Path | None:
    """The handtrack package folder `path` would land in, if any."""
    import common
    import services
    import sim

    target = path.resolve()
    for pkg in (services, common, sim):
        root = Path(pkg.__file__).resolve().parent
        if target.is_relative_to(root):
            return root
    return None


def _check_glove_out(out: Path, force: bool) -> None:
    root = _inside_package(out)
    if root is not None:
        raise CalibrationError(f"--out {out} is inside the installed package ({root}); write the model "
                               "elsewhere and pass it to camera-agent --ring-classifier (the shipped model "
                               "is rebuilt only by `python -m sim.training --out ...`)")
    if out.exists() and not force:
        raise CalibrationError(f"{out} already exists (--force replaces it)")


def check_class_counts(counts: np.ndarray, minimum: int) -> None:
    """CalibrationError naming every class with fewer than `minimum` training samples."""
    from common.hand_model import FINGERS

    names = [*FINGERS, "clutter"]
    low = [n for n, c in zip(names, counts, strict=True) if c < minimum]
    if low:
        every = ", ".join(f"{n} {int(c)}" for n, c in zip(names, counts, strict=True))
        raise CalibrationError(f"too few training samples for {', '.join(low)}: samples per class {every} "
                               f"(need >= {minimum} of each); use more --frames (or label more frames); "
                               "no model written")


def check_holdout(X: np.ndarray, y: np.ndarray, groups: np.ndarray, config, accept_poor: bool) -> None:
    """Print the held-out check of `glove.holdout_check`; CalibrationError for a finger the model
    does not recognise, judged on MIN_HOLDOUT_RINGS held-out rings or more (unless `accept_poor`)."""
    from common.hand_model import FINGERS
    from services.calibrate.glove import HOLDOUT_EVERY, MIN_HOLDOUT_RECALL, MIN_HOLDOUT_RINGS, holdout_check
    from services.camera_agent.features import FeatureConfig

    cut = (config or FeatureConfig()).clutter_max_prob
    h = holdout_check(X, y, groups, cut)
    recall = ", ".join(f"{f} {'-' if r is None else f'{r:.2f}'} of {n}"
                       for f, r, n in zip(FINGERS, h["recall"], h["rings"], strict=True))
    clutter = "-" if h["clutter_kept"] is None else f"{h['clutter_kept']:.2f}"
    print(f"held-out check (a model trained without every {HOLDOUT_EVERY}th frame, on the "
          f"{h['held_out_frames']} left out): rings kept and named right: {recall}; clutter kept as a "
          f"ring: {clutter}")
    poor = [f for f, r, n in zip(FINGERS, h["recall"], h["rings"], strict=True)
            if n >= MIN_HOLDOUT_RINGS and r < MIN_HOLDOUT_RECALL]
    if poor and not accept_poor:
        raise CalibrationError(f"the model recognises under {MIN_HOLDOUT_RECALL:.0%} of the held-out rings "
                               f"of {', '.join(poor)}: check those labels in the review pictures (a wrong "
                               "finger, a ring on the background) and label more frames with them in view; "
                               "no model written (--accept-poor writes it anyway)")


def cmd_glove(args) -> int:
    from common.hand_model import load_hand_model
    from services.camera_agent.ring_classifier import RingClassifier
    from sim.training import train_from_renders

    out = args.out or DEFAULT_GLOVE_OUT
    _check_glove_out(out, args.force)
    t0 = time.perf_counter()
    hand = load_hand_model(args.hand)
    if args.images is not None or args.labels is not None:
        from services.calibrate.glove import describe_misses, read_ring_labels, training_data_from_labels

        if args.images is None or args.labels is None:
            raise CalibrationError("give both --images DIR and --labels FILE "
                                   "(or neither, to train on renders)")
        config = None
        if args.glove_colour is not None:
            from services.calibrate.glove_colour import feature_config_with, load_glove_colour
            from services.camera_agent.features import FeatureConfig

            try:
                config = feature_config_with(FeatureConfig(), load_glove_colour(args.glove_colour))
            except ValueError as exc:
                raise CalibrationError(str(exc)) from None
        groups: list[int] = []
        X, y, stats = training_data_from_labels(hand, args.images, read_ring_labels(args.labels),
                                                match_px=args.match_px, config=config, groups=groups)
        print(f"glove frames: {stats}")
        if stats["rings_matched"] < 0.8 * stats["rings_labelled"]:
            raise CalibrationError(f"only {stats['rings_matched']} of {stats['rings_labelled']} labelled "
                                   f"rings were found as blobs within {args.match_px} px: "
                                   f"{describe_misses(stats)}")
        if stats["rings_matched"] < stats["rings_labelled"]:
            print(f"note: {describe_misses(stats)}")
        counts = np.bincount(y, minlength=6)
        check_class_counts(counts, args.min_samples_per_class)
        check_holdout(X, y, np.asarray(groups), config, args.accept_poor)
        clf = RingClassifier().train(X, y)
        clf.info = {"source": f"{args.images} with {args.labels}",
                    "class_counts": ",".join(str(int(c)) for c in counts)}
    else:
        clf = train_from_renders(hand, seed=args.seed, n_frames=args.frames, progress=True)
        check_class_counts(np.array([int(c) for c in clf.info["class_counts"].split(",")]),
                           args.min_samples_per_class)
    clf.save(out)
    print(f"glove colours: trained in {time.perf_counter() - t0:.0f} s, samples per class "
          f"{clf.info['class_counts']}; wrote {out}")
    return 0


def cmd_glove_colour(args) -> int:
    from services.calibrate.glove_colour import learn_glove_colour, save_glove_colour, sim_glove_frames

    if args.sim:
        images, masks = sim_glove_frames(args.seed, args.frames)
        source = f"simulated glove, seed {args.seed}, {args.frames} frames per camera"
    else:
        if args.images is None or args.masks is None:
            raise CalibrationError("give --images DIR and --masks DIR (same file names; white = glove), "
                                   "or --sim")
        paths = list_images(args.images)
        images, masks = [], []
        for p in paths:
            m = args.masks / p.name
            if not m.exists():
                if args.skip_unmasked:
                    continue
                raise CalibrationError(f"no glove mask {m} for image {p} (--skip-unmasked leaves such "
                                       "frames out)")
            images.append(read_image(p))
            masks.append(cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) > 127)
        if not images:
            raise CalibrationError(f"no frame of {args.images} has a mask in {args.masks}")
        source = f"{args.images} with masks {args.masks}"
    model = learn_glove_colour(images, masks, source)
    save_glove_colour(model, args.out)
    print(f"glove colour from {model['pixels']} glove pixels in {len(images)} frames:")
    print(f"  tight HSV range  {model['tight_hsv'][0]} .. {model['tight_hsv'][1]}")
    print(f"  coarse HSV range {model['coarse_hsv'][0]} .. {model['coarse_hsv'][1]}")
    from services.calibrate.glove_colour import BACKGROUND_WARN_FRAC

    bg = model["background_in_tight_range"]
    print(f"  background in the tight range: {100 * bg:.1f} % of the other pixels"
          + (" (near-neutral glove: hue not used)" if model["neutral"] else ""))
    if bg > BACKGROUND_WARN_FRAC:
        print("  warning: the colour alone does not separate this glove from the background; the agent "
              "keeps only the segment joined to a decoded palm marker, so keep one in view")
    print(f"wrote {args.out} (camera-agent --glove-colour {args.out})")
    return 0


def _camera_source(text: str) -> tuple[str, str]:
    cam_id, sep, source = text.partition("=")
    if not sep or not cam_id or not source:
        raise argparse.ArgumentTypeError(f"expected ID=SOURCE (e.g. cam0=/dev/video0), got {text!r}")
    return cam_id, source


def _wizard_doc() -> str:
    from services.calibrate import wizard

    return wizard.__doc__


def cmd_wizard(args) -> int:
    from services.calibrate.wizard import Wizard

    return Wizard(args).run()


def cmd_label(args) -> int:
    from common.hand_model import load_hand_model
    from services.calibrate.label import label_folder
    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

    hand = load_hand_model(args.hand)
    config = FeatureConfig()
    if args.glove_colour is not None:
        from services.calibrate.glove_colour import feature_config_with, load_glove_colour

        try:
            config = feature_config_with(config, load_glove_colour(args.glove_colour))
        except ValueError as exc:
            raise CalibrationError(str(exc)) from None
    clf = RingClassifier.load(args.ring_classifier or default_classifier_path())
    stats = label_folder(args.images, args.out, FeatureExtractor(hand, clf, config), args.min_prob)
    from common.hand_model import FINGERS

    print(f"palm marker found in {stats.with_marker} of {stats.frames} frames; {stats.rings} rings proposed ("
          + ", ".join(f"{f} {n}" for f, n in zip(FINGERS, stats.per_finger, strict=True)) + ")")
    print(f"review {args.out / 'review'}, edit {args.out / 'labels.json'}, then:\n"
          f"  handtrack-calibrate glove-colour --images {args.images} --masks {args.out / 'masks'} "
          "--skip-unmasked --out glove_colour.json\n"
          f"  handtrack-calibrate glove --images {args.images} --labels {args.out / 'labels.json'} "
          "--out ring_classifier.yml.gz")
    return 0


# ----------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="handtrack-calibrate", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    pi = sub.add_parser("intrinsics", help="camera intrinsics from ChArUco views")
    pi.add_argument("--images", type=Path, help="folder of board images")
    pi.add_argument("--id", default="cam0", help="camera id in the rig file")
    pi.add_argument("--size", type=_size, help="expected image size WIDTHxHEIGHT")
    pi.add_argument("--out", type=Path, required=True, help="rig file to write (updated if it exists)")
    pi.add_argument("--rig", type=Path, help="rig file to start from if --out does not exist")
    pi.add_argument("--min-corners", type=positive_int, default=8, help="corners a view needs (8)")
    pi.add_argument("--reject-k", type=positive_float, default=3.0,
                    help="reject views with error > k x median")
    pi.add_argument("--dist-coeffs", type=int, default=5, choices=(4, 5, 8))
    pi.add_argument("--sim", action="store_true",
                    help="render views of the board from the sim rig camera --id")
    pi.add_argument("--sim-rig", type=Path, help="rig to render from (default: the shipped sim rig)")
    pi.add_argument("--live", action="store_true",
                    help="collect board views from camera --id's frame stream (a running camera-agent)")
    pi.add_argument("--timeout-s", type=positive_float, default=120.0,
                    help="--live: give up after this long (120)")
    pi.add_argument("--no-frames-s", type=positive_float, default=10.0,
                    help="--live: give up after this long if no frame arrives at all (10)")
    pi.add_argument("--views", type=positive_int, default=40, help="--sim / --live: number of views")
    pi.add_argument("--seed", type=non_negative_int, default=0)
    pi.add_argument("--save-images", type=Path, help="--sim / --live: also write the views here")
    pi.add_argument("--accept-poor", action="store_true",
                    help="write the file even when the quality gates refuse it (coverage, tilt, error, "
                         "distortion)")
    _add_board_args(pi)
    from common.transport import add_zenoh_args

    add_zenoh_args(pi)  # --live; also gives --rig-name (the rig's name, in the file too)
    pi.set_defaults(func=cmd_intrinsics)

    pe = sub.add_parser("extrinsics", help="camera poses from synchronized ChArUco views")
    pe.add_argument("--images", type=Path, help="folder DIR/<cam_id>/<view>.png (same names = same instant)")
    pe.add_argument("--rig", type=Path, help="rig file with the cameras' intrinsics")
    pe.add_argument("--out", type=Path, required=True)
    pe.add_argument("--reference", help="reference camera (default: the rig's first); its frame (or its "
                                        "cam2world in --rig, if given) is the world")
    pe.add_argument("--min-corners", type=positive_int, default=6)
    pe.add_argument("--sim", action="store_true")
    pe.add_argument("--sim-rig", help="rig FILE or ring:N to render from (default: the shipped sim rig)")
    pe.add_argument("--live", action="store_true",
                    help="capture synchronised board views from every rig camera's running agent "
                         "(camera-agent --calibration), paired on t_capture_ns as fusion pairs them")
    pe.add_argument("--tolerance-ms", type=positive_float, default=16.0,
                    help="--live: largest stamp difference of a synchronised set (16: half a 30 fps period)")
    pe.add_argument("--timeout-s", type=positive_float, default=180.0, help="--live: give up after (180)")
    pe.add_argument("--no-frames-s", type=positive_float, default=10.0,
                    help="--live: give up after this long if a camera sends no frame at all (10)")
    pe.add_argument("--views", type=positive_int, default=32, help="--sim / --live: number of views (32)")
    pe.add_argument("--seed", type=non_negative_int, default=0)
    pe.add_argument("--save-images", type=Path)
    pe.add_argument("--accept-poor", action="store_true",
                    help="write the rig even when the quality gates refuse it (per-camera error, views)")
    _add_board_args(pe)
    add_zenoh_args(pe)  # --live
    pe.set_defaults(func=cmd_extrinsics)

    pp = sub.add_parser("print", help="printable ChArUco board or glove markers at true size (PDF or PNG)",
                        description="Draws the ChArUco board (landscape) or the glove's palm markers and the "
                        "root marker (portrait) at true size, from the definitions the detectors use, with "
                        "the ids and a 100 mm scale bar. Print at 100 %% (actual size).")
    pp.add_argument("target", choices=("board", "markers"))
    pp.add_argument("--out", type=Path, required=True, help="FILE.pdf or FILE.png")
    pp.add_argument("--paper", choices=sorted(P_PAPERS), default="a4", help="paper size (default: a4)")
    pp.add_argument("--dpi", type=positive_int, default=300, help="PNG resolution, stored in the file (300)")
    pp.add_argument("--hand", type=Path, help="markers: hand model with the palm markers (default: the "
                                              "shipped hand)")
    pp.add_argument("--root-marker-id", type=non_negative_int, default=10,
                    help="markers: id of the root marker of `calibrate hand` (default: 10)")
    pp.add_argument("--root-marker-mm", type=positive_float, default=30.0,
                    help="markers: root marker side (default: 30)")
    pp.add_argument("--no-root-marker", action="store_true", help="markers: palm markers only")
    _add_board_args(pp)
    pp.set_defaults(func=cmd_print)

    ph = sub.add_parser("hand", help="palm-marker-to-root transform (T2) and link-length scaling")
    from services.calibrate.hand import add_arguments

    add_arguments(ph)
    ph.set_defaults(func=cmd_hand)

    pg = sub.add_parser("glove", help="train the fingertip ring classifier: on renders of the sim glove, "
                        "or on your frames with --images DIR --labels FILE")
    pg.add_argument("--images", type=Path, help="folder of frames of the real glove")
    pg.add_argument("--labels", type=Path,
                    help='JSON {"frame.png": [[x_px, y_px, finger 0..4], ...]}: the rings visible in '
                         'each frame')
    pg.add_argument("--match-px", type=positive_float, default=4.0, help="blob-to-label distance (4 px)")
    pg.add_argument("--glove-colour", type=Path, default=None,
                    help="the glove's colour model (from `handtrack-calibrate glove-colour`): candidate "
                         "rings are found with it, as `camera-agent --glove-colour` does")
    pg.add_argument("--seed", type=non_negative_int, default=101, help="render seed (101)")
    pg.add_argument("--frames", type=positive_int, default=600, help="rendered frames per camera (600)")
    pg.add_argument("--hand", type=Path, help="hand model TOML (default: the shipped hand)")
    pg.add_argument("--out", type=Path,
                    help=f"model file to write (default: ./{DEFAULT_GLOVE_OUT}; never inside the package); "
                         "use it with camera-agent --ring-classifier FILE")
    pg.add_argument("--force", action="store_true", help="replace --out if it exists")
    pg.add_argument("--min-samples-per-class", type=positive_int, default=MIN_SAMPLES_PER_CLASS, metavar="N",
                    help=f"refuse to write a model with fewer than N training blobs of any finger or of "
                         f"clutter ({MIN_SAMPLES_PER_CLASS})")
    pg.add_argument("--accept-poor", action="store_true",
                    help="--labels: write the model even when the held-out check finds a finger it does not "
                         "recognise (a model trained without every 5th labelled frame, tested on those)")
    pg.set_defaults(func=cmd_glove)

    pc = sub.add_parser("glove-colour", help="the glove's colour histogram and segmentation ranges, from "
                        "frames with glove masks (or the simulated glove)")
    pc.add_argument("--images", type=Path, help="folder of frames")
    pc.add_argument("--masks", type=Path,
                    help="folder of glove masks with the frames' file names (white = glove)")
    pc.add_argument("--skip-unmasked", action="store_true",
                    help="leave out frames without a mask (`label` writes masks only where the palm marker "
                         "was found)")
    pc.add_argument("--sim", action="store_true", help="learn from renders of the simulated glove")
    pc.add_argument("--seed", type=non_negative_int, default=101)
    pc.add_argument("--frames", type=positive_int, default=60)
    pc.add_argument("--out", type=Path, required=True, help="glove colour file (JSON) to write")
    pc.set_defaults(func=cmd_glove_colour)

    pl = sub.add_parser("label", help="propose glove masks and ring labels on your frames, for review "
                        "(the inputs of glove-colour --masks and glove --labels)",
                        description="On every frame where a palm marker is found, the current models "
                        "propose the glove mask (OUT/masks/) and one ring per finger (OUT/labels.json), "
                        "with a review picture per frame (OUT/review/). Check the pictures, fix labels.json "
                        "(delete a wrong ring, correct a finger 0 thumb .. 4 little), delete wrong masks, "
                        "then train "
                        "with glove-colour --masks OUT/masks --skip-unmasked and glove --labels "
                        "OUT/labels.json.")
    pl.add_argument("--images", type=Path, required=True, help="folder of frames of the glove")
    pl.add_argument("--out", type=Path, required=True, help="folder to write labels.json, masks/, review/")
    pl.add_argument("--hand", type=Path, help="hand model TOML (default: the shipped hand)")
    pl.add_argument("--ring-classifier", type=Path, help="current ring classifier (default: the shipped one)")
    pl.add_argument("--glove-colour", type=Path, help="current glove colour model (default: the sim glove's)")
    pl.add_argument("--min-prob", type=positive_float, default=0.5,
                    help="classifier probability a ring proposal needs (0.5)")
    pl.set_defaults(func=cmd_label)

    from services.calibrate.wizard import STEPS

    pw = sub.add_parser("wizard", help="the guided path: print, intrinsics per camera, extrinsics, hand, "
                        "glove, a first tracking run; resumable", description=_wizard_doc(),
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    pw.add_argument("--dir", type=Path, required=True,
                    help="folder for every file of the rig (resumes there)")
    pw.add_argument("--camera", type=_camera_source, action="append", metavar="ID=SOURCE",
                    help="a camera and its source (/dev/video0, an index, a video file); repeat per camera")
    pw.add_argument("--sim", action="store_true", help="the simulator instead of cameras (cam0, cam1)")
    pw.add_argument("--yes", action="store_true", help="do not wait for Enter between steps")
    pw.add_argument("--paper", choices=sorted(P_PAPERS), default="a4", help="paper size (default: a4)")
    pw.add_argument("--views", type=positive_int, default=30, help="board views per calibration (30)")
    pw.add_argument("--hand-length-mm", type=positive_float, help="hand length, wrist crease to middle tip")
    pw.add_argument("--hand-frames", type=positive_int, default=20, help="frames on the T2 fixture (20)")
    pw.add_argument("--root-offset-mm", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                    help="the root marker's centre in the root frame, measured on the T2 fixture "
                         "(docs/glove.md; default: 0 0 0)")
    pw.add_argument("--glove-frames", type=positive_int, default=300, help="glove frames to label (300)")
    pw.add_argument("--capture-every-s", type=positive_float, default=0.2,
                    help="least time between captured frames (0.2)")
    pw.add_argument("--min-samples-per-class", type=positive_int, default=MIN_SAMPLES_PER_CLASS, metavar="N",
                    help=f"glove: training blobs a finger needs ({MIN_SAMPLES_PER_CLASS})")
    pw.add_argument("--track-s", type=positive_float, default=20.0,
                    help="length of the first run: --track-s x --track-fps frame sets (20 s)")
    pw.add_argument("--track-fps", type=positive_float, default=None,
                    help="frame rate of the first run: the run is --track-s x --track-fps frame sets; "
                         "your cameras' rate, or the simulated cameras' (default 30, the rate the type2 "
                         "bars are measured at); a pipeline that falls behind skips frames, and the "
                         "run reports the share of frame slots it got")
    pw.add_argument("--startup-timeout-s", type=positive_float, default=120.0,
                    help="longest wait for an agent's first frame, and for fusion-service and the agents "
                         "of the first run to start (120)")
    pw.add_argument("--redo", action="append", choices=STEPS, help="repeat this step even if done")
    pw.add_argument("--until", choices=STEPS, help="stop after this step")
    _add_board_args(pw)
    pw.set_defaults(func=cmd_wizard)
    return p


@console_main("handtrack-calibrate")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CalibrationError, ConfigError) as exc:
        print(f"handtrack-calibrate {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
