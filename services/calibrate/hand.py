"""Hand calibration: palm-marker-to-root transform T2 and link-length scaling.

T2 (marker2root of a palm marker) from frames in which a second ArUco marker (the root
marker, DICT_4X4_50, default id 10) sits at the hand root on a fixture, its frame aligned
with the root frame (x towards the middle finger, z dorsal, y = z x x: towards the thumb of a right
hand, away from the thumb of a left one) and its
centre at `--root-offset-mm` in the root frame: per frame both poses by solvePnP
(IPPE_SQUARE), marker2root = (rootmarker2cam rootmarker2root^-1)^-1 marker2cam, averaged
over frames (rotation mean, median translation) with a per-frame spread report.

Scaling: every length of the hand model (link lengths and radii, finger bases, palm size,
palm-marker positions) is multiplied by measured / model hand length (wrist crease to the
middle fingertip); angles, limits, colours and marker sizes are kept.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from common.camera import CameraModel
from common.geometry import invert_transform, make_transform, matrix_to_rotvec
from common.hand_model import HandModel, hand_from_dict, load_hand_model, mirror_for_side, resolve_hand_arg
from services.calibrate.board import CalibrationError, draw_planar
from services.cli import non_negative_int, positive_float, positive_int

PALM_DICT = cv2.aruco.DICT_4X4_50
DEFAULT_ROOT_MARKER_ID = 10

# ----------------------------------------------------------------------------- TOML


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict, header: str = "") -> str:
    """Minimal TOML writer for hand-model files (tables, arrays of tables, scalars, arrays)."""
    out: list[str] = [header.rstrip()] if header else []

    def table(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict)):
                out.append(f"{k} = {_toml_value(v)}")
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                out.extend(["", f"[{name}]"])
                table(v, name)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    out.extend(["", f"[[{name}]]"])
                    table(item, name)

    table(data, "")
    return "\n".join(out).strip() + "\n"


_SCALED_LISTS = ("base_position_m", "link_lengths_m", "link_radii_m", "marker2root_translation_m")
_SCALED_PALM = ("width_m", "thickness_m", "length_m")


def scale_hand_dict(data: dict, factor: float) -> dict:
    """Copy of a parsed hand TOML with every length scaled by `factor`."""
    d = json.loads(json.dumps(data))  # deep copy of plain TOML data
    d["hand_length_m"] = float(d["hand_length_m"]) * factor
    for k in _SCALED_PALM:
        if k in d.get("palm", {}):
            d["palm"][k] = float(d["palm"][k]) * factor
    for f in d.get("finger", {}).values():
        for k in _SCALED_LISTS:
            if k in f:
                f[k] = [float(x) * factor for x in f[k]]
    for m in d.get("palm_marker", []):
        if "marker2root_translation_m" in m:
            m["marker2root_translation_m"] = [float(x) * factor for x in m["marker2root_translation_m"]]
    return d


def _hand_source(path: Path | None) -> Path:
    return Path(load_hand_model(path).source_path) if path is None else path


def read_hand_dict(path: Path | None) -> tuple[dict, Path]:
    src = _hand_source(path)
    with open(src, "rb") as fh:
        return tomllib.load(fh), src


# ----------------------------------------------------------------------------- markers


def marker_object_points(side_m: float) -> np.ndarray:
    """ArUco corner order in the marker frame (x right, y up, z out of the face)."""
    h = side_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)


def detect_markers(image: np.ndarray) -> dict[int, np.ndarray]:
    d = cv2.aruco.getPredefinedDictionary(PALM_DICT)
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(d, p).detectMarkers(image)
    if ids is None:
        return {}
    return {int(i): np.asarray(c, float).reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}


def marker_pose(corners_px: np.ndarray, side_m: float, cam: CameraModel) -> np.ndarray | None:
    ok, rv, tv = cv2.solvePnP(marker_object_points(side_m), corners_px.astype(np.float64), cam.K, cam.dist,
                              flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return None
    return make_transform(cv2.Rodrigues(rv)[0], tv.ravel())


def render_marker(image: np.ndarray, cam: CameraModel, marker_id: int, side_m: float, marker2cam: np.ndarray,
                  margin_m: float = 0.004, cell_px: int = 24) -> None:
    """Composite a printed DICT_4X4_50 marker (white margin) at marker2cam, in place."""
    d = cv2.aruco.getPredefinedDictionary(PALM_DICT)
    n_cells = d.markerSize + 2
    inner = n_cells * cell_px
    tex = cv2.aruco.generateImageMarker(d, marker_id, inner, borderBits=1)
    m_per_px = side_m / inner
    margin = int(round(margin_m / m_per_px))
    tex = cv2.copyMakeBorder(tex, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    half = side_m / 2
    # plane frame (x right, y down, z into the face, origin at the printed square's top-left)
    plane2marker = np.array([[1, 0, 0, -half], [0, -1, 0, half], [0, 0, -1, 0], [0, 0, 0, 1.0]])
    T = marker2cam @ plane2marker
    hm = half + margin_m
    outline = np.array([[-hm, hm, 0], [hm, hm, 0], [hm, -hm, 0], [-hm, -hm, 0]])
    px = cam.project(outline @ marker2cam[:3, :3].T + marker2cam[:3, 3])
    if not np.all(np.isfinite(px)):
        return
    x0 = max(int(math.floor(px[:, 0].min())) - 2, 0)
    y0 = max(int(math.floor(px[:, 1].min())) - 2, 0)
    x1 = min(int(math.ceil(px[:, 0].max())) + 3, cam.width_px)
    y1 = min(int(math.ceil(px[:, 1].max())) + 3, cam.height_px)
    if x1 > x0 and y1 > y0:
        draw_planar(image, cam, T[:3, :3], T[:3, 3], tex, m_per_px, margin, (x0, y0, x1, y1))


def estimate_t2(frames: list[np.ndarray], cam: CameraModel, marker_id: int, side_m: float, root_id: int,
                root_side_m: float, rootmarker2root: np.ndarray, progress: bool = True
                ) -> tuple[np.ndarray, dict]:
    """marker2root averaged over frames where both markers are found; returns (T, stats)."""
    ests, roots, obs = [], [], []
    for img in tqdm(frames, desc="palm + root marker", unit="frame", disable=not progress):
        found = detect_markers(img)
        if marker_id not in found or root_id not in found:
            continue
        m2c = marker_pose(found[marker_id], side_m, cam)
        r2c = marker_pose(found[root_id], root_side_m, cam)
        if m2c is None or r2c is None:
            continue
        root2cam = r2c @ invert_transform(rootmarker2root)
        ests.append(invert_transform(root2cam) @ m2c)
        roots.append(root2cam)
        obs.append((found[root_id], found[marker_id]))
    if len(ests) < 3:
        raise CalibrationError(f"palm marker {marker_id} and root marker {root_id} found together in only "
                               f"{len(ests)} of {len(frames)} frames (need >= 3)")
    # Initial value: robust average of the per-frame estimates.
    rots = Rotation.from_matrix(np.stack([e[:3, :3] for e in ests]))
    R0 = rots.mean()
    ang = np.degrees(np.linalg.norm((R0.inv() * rots).as_rotvec(), axis=1))
    keep = ang <= max(3 * np.median(ang), 1.0)  # drop flipped per-frame poses
    R0 = Rotation.from_matrix(np.stack([e[:3, :3] for e, k in zip(ests, keep, strict=True) if k])).mean()
    t0 = np.median(np.stack([e[:3, 3] for e in ests]), axis=0)
    # Joint refinement: T2 shared by all frames, root2cam per frame, on all 8 corners per frame.
    T2, rms = _refine_t2(make_transform(R0.as_matrix(), t0), roots, obs, cam, side_m, root_side_m,
                         rootmarker2root)
    tr = np.stack([e[:3, 3] for e in ests])
    stats = {"frames_used": len(ests), "frames": len(frames),
             "rot_spread_deg": float(np.median(ang)),
             "trans_spread_mm": float(np.median(np.linalg.norm(tr - T2[:3, 3], axis=1)) * 1000),
             "rms_px": rms}
    return T2, stats


def _refine_t2(T2_0, roots, obs, cam, side_m, root_side_m, rootmarker2root) -> tuple[np.ndarray, float]:
    from scipy.optimize import least_squares

    from services.calibrate.extrinsics import project_batch

    pm = marker_object_points(side_m)
    pr = marker_object_points(root_side_m) @ rootmarker2root[:3, :3].T + rootmarker2root[:3, 3]
    n = len(roots)
    K = np.broadcast_to(cam.K, (8 * n, 3, 3))
    dist = np.broadcast_to(cam.dist, (8 * n, 8))
    target = np.concatenate([np.concatenate([r, m]) for r, m in obs])

    def pose(v):
        return Rotation.from_rotvec(v[:3]).as_matrix(), v[3:6]

    def res(x):
        Rt, tt = pose(x[:6])
        pts = []
        for i in range(n):
            Rr, trr = pose(x[6 + 6 * i:12 + 6 * i])
            pts.append(pr @ Rr.T + trr)  # root points
            pts.append((pm @ Rt.T + tt) @ Rr.T + trr)  # palm marker points via T2
        return (project_batch(np.concatenate(pts), K, dist) - target).ravel()

    x0 = np.concatenate([np.r_[matrix_to_rotvec(T2_0[:3, :3]), T2_0[:3, 3]]]
                        + [np.r_[matrix_to_rotvec(r[:3, :3]), r[:3, 3]] for r in roots])
    sol = least_squares(res, x0, method="trf", loss="soft_l1", f_scale=1.0, x_scale="jac")
    R, t = pose(sol.x[:6])
    rms = float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 2) ** 2, axis=1))))
    return make_transform(R, t), rms


def simulate_t2_frames(hand: HandModel, cam: CameraModel, marker_id: int, root_id: int, root_side_m: float,
                       rootmarker2root: np.ndarray, n: int, seed: int = 0, noise_grey: float = 2.0
                       ) -> list[np.ndarray]:
    """Frames of the palm marker and the root marker (the glove's body is not drawn), hand
    back facing the camera within ~35 deg, 0.3..0.5 m away."""
    from sim.render import make_background

    rng = np.random.default_rng(seed)
    bg = make_background(cam.width_px, cam.height_px, [seed, 3])
    pm = hand.marker(marker_id)
    frames = []
    for _ in range(n):
        # root z (dorsal) towards the camera: root2cam rotation = rot_x(pi) + tilt
        tilt = Rotation.from_rotvec(np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-np.pi, np.pi)])
        R = tilt.as_matrix() @ np.diag([1.0, -1.0, -1.0])
        t = np.r_[rng.uniform(-0.06, 0.06, 2), rng.uniform(0.3, 0.5)]
        root2cam = make_transform(R, t)
        img = bg.copy()
        render_marker(img, cam, root_id, root_side_m, root2cam @ rootmarker2root)
        render_marker(img, cam, marker_id, pm.side_m, root2cam @ pm.marker2root)
        noisy = img.astype(np.float32) + rng.normal(0, noise_grey, img.shape).astype(np.float32)
        frames.append(np.clip(np.round(noisy), 0, 255).astype(np.uint8))
    return frames


# ----------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hand", type=resolve_hand_arg,
                   help="hand model TOML to start from, or 'right' / 'left' for the shipped hands "
                        "(default: the shipped right hand)")
    p.add_argument("--out", type=Path, required=True, help="hand model TOML to write")
    p.add_argument("--length-mm", type=float, help="measured hand length (wrist crease to middle fingertip)")
    p.add_argument("--images", type=Path, help="frames with the palm marker and the root marker")
    p.add_argument("--rig", type=Path, help="rig file with the camera's intrinsics")
    p.add_argument("--cam", default=None, help="camera id in --rig (default: the first)")
    p.add_argument("--marker-id", type=non_negative_int, default=None,
                   help="palm marker to calibrate (DICT_4X4_50; default: the hand's dorsal marker, "
                        "0 on the shipped right hand, 2 on the left)")
    p.add_argument("--root-marker-id", type=non_negative_int, default=DEFAULT_ROOT_MARKER_ID,
                   help="the root marker: a printed DICT_4X4_50 marker (`handtrack-calibrate print markers`) "
                        "on a fixture the hand lies on, its axes along the root frame's (x towards the "
                        "middle finger, y towards the thumb of a right hand / away from the thumb of a left "
                        "one, face up = dorsal); see docs/glove.md (default: "
                        f"{DEFAULT_ROOT_MARKER_ID})")
    p.add_argument("--root-marker-mm", type=positive_float, default=30.0,
                   help="root marker side, black square, measured on the print (default: 30)")
    p.add_argument("--root-offset-mm", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="root marker centre in the root frame (origin at the wrist centre), measured on the "
                        "fixture (default: 0 0 0)")
    p.add_argument("--sim", action="store_true", help="render frames with the hand model's own T2")
    p.add_argument("--frames", type=positive_int, default=20, help="--sim: frames to render")
    p.add_argument("--seed", type=non_negative_int, default=0)


def run(args) -> int:
    from common.rig import default_sim_rig_path, load_rig

    data, src = read_hand_dict(args.hand)
    hand = hand_from_dict(data, src)
    notes = [f"from {src}"]
    if args.length_mm is not None:
        if not 50 <= args.length_mm <= 300:
            raise CalibrationError(f"--length-mm {args.length_mm:g}: expected a hand length of 50..300 mm")
        factor = args.length_mm / 1000.0 / hand.hand_length_m
        data = scale_hand_dict(data, factor)
        hand = hand_from_dict(data, src)
        print(f"hand length {hand.hand_length_m * 1000 / factor:.1f} mm -> "
              f"{hand.hand_length_m * 1000:.1f} mm "
              f"(scale {factor:.4f}); finger lengths now "
              + ", ".join(f"{x * 1000:.1f}" for x in hand.finger_lengths_m) + " mm")
        notes.append(f"scaled to hand length {args.length_mm:g} mm")
    if args.images is not None or args.sim:
        rig = load_rig(args.rig or default_sim_rig_path())
        cam = rig.cameras[args.cam or rig.reference_camera_id]
        if args.marker_id is None:
            dorsal = sorted(i for i, m in hand.palm_markers.items() if m.face == "dorsal")
            args.marker_id = (dorsal or sorted(hand.palm_markers))[0]
        if args.marker_id not in hand.palm_markers:
            raise CalibrationError(f"--marker-id {args.marker_id} is not a palm marker of the hand model "
                                   f"(ids {sorted(hand.palm_markers)})")
        pm = hand.marker(args.marker_id)
        rm2root = make_transform(np.eye(3), np.asarray(args.root_offset_mm) / 1000.0)
        root_side = args.root_marker_mm / 1000.0
        if args.sim:
            truth = pm.marker2root
            frames = simulate_t2_frames(hand, cam, args.marker_id, args.root_marker_id, root_side, rm2root,
                                        args.frames, args.seed)
        else:
            from services.calibrate.intrinsics import list_images, read_image

            truth = None
            frames = [read_image(p) for p in list_images(args.images)]
        T2, stats = estimate_t2(frames, cam, args.marker_id, pm.side_m, args.root_marker_id, root_side,
                                rm2root)
        print(f"T2 (marker {args.marker_id} -> root) from {stats['frames_used']} of {stats['frames']} "
              "frames:")
        print(f"  translation {np.round(T2[:3, 3] * 1000, 2).tolist()} mm, rotvec "
              f"{np.round(matrix_to_rotvec(T2[:3, :3]), 4).tolist()} rad")
        print(f"  joint fit RMS {stats['rms_px']:.3f} px; per-frame estimates spread (median) "
              f"{stats['rot_spread_deg']:.2f} deg, {stats['trans_spread_mm']:.2f} mm")
        if truth is not None:
            E = invert_transform(truth) @ T2
            err_deg = np.degrees(np.linalg.norm(matrix_to_rotvec(E[:3, :3])))
            print(f"  vs the hand model's T2: {err_deg:.3f} deg, "
                  f"{np.linalg.norm(E[:3, 3]) * 1000:.2f} mm")
        T2_file = mirror_for_side(hand.side, T2, both_sides=True)  # a left hand's file: right-hand numbers
        for m in data["palm_marker"]:
            if int(m["id"]) == args.marker_id:
                m["marker2root_translation_m"] = [float(x) for x in T2_file[:3, 3]]
                m["marker2root_rotvec_rad"] = [float(x) for x in matrix_to_rotvec(T2_file[:3, :3])]
        notes.append(f"T2 of marker {args.marker_id} from {stats['frames_used']} frames")
    if len(notes) == 1:
        raise CalibrationError("nothing to do: give --length-mm and/or --images / --sim")
    header = "# Hand model written by handtrack-calibrate hand: " + "; ".join(notes) + "\n# Units: m, rad."
    text = to_toml(data, header)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    load_hand_model(args.out)  # round-trip check
    print(f"wrote {args.out}")
    return 0
