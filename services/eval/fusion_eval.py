"""`handtrack-eval fusion`: the paper's conditions on one generated sequence, offline.

Conditions (paper Figs 8, 14, 15): `phase1` ideal projected features on one camera; `single`
rendered images on one camera; `type1` and `type2` two cameras without / with extrinsics.
The rendered images go through the real feature extractor and the real features message
codec, so this is the pipeline the services run, minus the network.
"""

from __future__ import annotations

import gc
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from common.hand_model import JOINT_DOF_NAMES, HandModel
from common.messages import decode
from common.metrics import curvature_errors, finger_dof_errors, pose_in_frame, root_errors
from common.obs_model import ObservationModel, PosturePrior
from common.observation import CameraObservation, ideal_observation
from common.rig import Rig
from services.eval.detector_eval import PER_CAMERA_KEYS, DetectorScores
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from sim.motion import GloveMotion, segment_start_ns

CONDITIONS = ("phase1", "single", "type1", "type2")
SEQUENCE_START_NS = 1_800_000_000_000_000_000  # any instant; the sequence starts at an open hand after it


@dataclass
class Sequence:
    t_ns: np.ndarray  # (N,)
    poses_world: np.ndarray  # (N, 26) reference
    ideal: dict[str, list[CameraObservation]] = field(default_factory=dict)
    rendered: dict[str, list[CameraObservation]] = field(default_factory=dict)
    detector: dict = field(default_factory=dict)  # cam_id -> DetectorScores of the rendered frames


def _progress(iterable, enabled: bool, desc: str, total: int | None = None):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, unit="frame", leave=False)


def generate_sequence(hand: HandModel, rig: Rig, seed: int, frames: int, fps: float = 30.0,
                      rendered: bool = True, ideal_noise_px: float = 0.3, progress: bool = True,
                      scene=None, classifier=None) -> Sequence:
    """The reference motion, its ideal features and (optionally) rendered-and-extracted features.

    `scene`: None renders the default scene (the sim source of motion seed `seed`); a
    `sim.scene.RandomisedScene` renders that scene with its own motion (`hand` and `rig` must
    then be the scene's hand and placed rig)."""
    motion = GloveMotion(hand, seed=seed) if scene is None else scene.motion
    period_ns = int(round(1e9 / fps))
    t0 = segment_start_ns(motion, "open", SEQUENCE_START_NS)  # the paper starts from the open hand
    t_ns = t0 + period_ns * np.arange(frames, dtype=np.int64)
    poses = motion.pose(t_ns)
    seq = Sequence(t_ns, poses)
    rng = np.random.default_rng([seed, 99])
    for cam_id, cam in rig.cameras.items():
        seq.ideal[cam_id] = [ideal_observation(p, cam, hand, int(t), ideal_noise_px, rng)
                             for t, p in zip(t_ns, poses, strict=True)]
    if rendered:
        from services.camera_agent.agent import observation_to_msg
        from services.camera_agent.features import FeatureExtractor
        from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
        from services.fusion.service import observation_from_msg
        from sim.source import SimSource

        extractor = FeatureExtractor(hand, classifier or RingClassifier.load(default_classifier_path()))
        for cam_id, cam in rig.cameras.items():
            source = SimSource(cam, hand, seed=seed) if scene is None else None
            scores = seq.detector.setdefault(cam_id, DetectorScores())
            out = []
            for k in _progress(range(frames), progress, f"render+features {cam_id}"):
                if scene is None:
                    res = source.capture(int(t_ns[k])).truth["render"]
                else:
                    rng = np.random.default_rng([scene.seed, k, zlib.crc32(cam_id.encode())])
                    res = scene.render(poses[k], cam, int(t_ns[k]), rng)
                t_x = time.perf_counter()
                obs, dbg = extractor.extract(res.image_bgr, cam_id, int(t_ns[k]))
                scores.add(res, obs, dbg, extractor.marker_ids, (time.perf_counter() - t_x) * 1e3)
                # Through the wire format, as the services see it.
                msg = decode(observation_to_msg(obs, k, cam.width_px, cam.height_px, {}).encode())
                out.append(observation_from_msg(msg))
            seq.rendered[cam_id] = out
    return seq


def run_condition(name: str, seq: Sequence, hand: HandModel, rig: Rig, prior: PosturePrior | None,
                  progress: bool = True) -> dict:
    ref_cam = rig.reference_camera_id
    if name == "phase1":
        mode, cams, source = Mode.SINGLE, {ref_cam: rig.cameras[ref_cam]}, seq.ideal
    elif name == "single":
        mode, cams, source = Mode.SINGLE, {ref_cam: rig.cameras[ref_cam]}, seq.rendered
    elif name == "type1":
        mode, cams, source = Mode.TYPE1, dict(rig.cameras), seq.rendered
    elif name == "type2":
        mode, cams, source = Mode.TYPE2, dict(rig.cameras), seq.rendered
    else:
        raise ValueError(f"unknown condition {name!r}; known: {', '.join(CONDITIONS)}")
    if not source:
        kind = "rendered" if source is seq.rendered else "ideal"
        raise ValueError(f"condition {name} needs {kind} features")
    tracker = Tracker(hand, ObservationModel(hand, prior=prior),
                      TrackerConfig(mode=mode, reference_cam=ref_cam))
    est, ref, fusion_ms, status = [], [], [], []
    for k in _progress(range(len(seq.t_ns)), progress, name):
        obs = {cid: source[cid][k] for cid in cams}
        t0 = time.perf_counter()
        res = tracker.step(int(seq.t_ns[k]), obs, cams)
        fusion_ms.append((time.perf_counter() - t0) * 1e3)
        status.append(res.status)
        if res.status == Status.LOST:
            continue
        truth = seq.poses_world[k][None]
        if res.frame_id != "world":
            truth = pose_in_frame(truth, rig.cameras[res.frame_id].world2cam)
        est.append(res.pose)
        ref.append(truth[0])
    est_a = np.array(est).reshape(-1, 26)
    ref_a = np.array(ref).reshape(-1, 26)
    out = finger_dof_errors(est_a, ref_a, hand)
    out.update(root_errors(est_a, ref_a))
    out["curvature"] = curvature_errors(est_a, ref_a, hand)
    out["continuity"] = float(np.mean([s != Status.LOST for s in status]))
    out["tracking_share"] = float(np.mean([s == Status.TRACKING for s in status]))
    out["fusion_ms_p50"] = float(np.percentile(fusion_ms, 50))
    out["fusion_ms_p99"] = float(np.percentile(fusion_ms, 99))
    out["frames"] = len(seq.t_ns)
    out["_errors_rad"] = (est_a[:, 6:] - ref_a[:, 6:])  # for the figures, dropped from JSON
    out["_raw"] = (est_a, ref_a, status, fusion_ms)  # for pooling scenes, dropped from JSON
    return out


def pool_conditions(parts: list[dict], hand: HandModel) -> dict:
    """One condition's figures over several sequences (randomised scenes), from their raw
    estimates: errors, continuity and timing as if one sequence."""
    est = np.concatenate([p["_raw"][0] for p in parts])
    ref = np.concatenate([p["_raw"][1] for p in parts])
    status = [s for p in parts for s in p["_raw"][2]]
    fusion_ms = [m for p in parts for m in p["_raw"][3]]
    out = finger_dof_errors(est, ref, hand)
    out.update(root_errors(est, ref))
    out["curvature"] = curvature_errors(est, ref, hand)
    out["continuity"] = float(np.mean([s != Status.LOST for s in status]))
    out["tracking_share"] = float(np.mean([s == Status.TRACKING for s in status]))
    out["fusion_ms_p50"] = float(np.percentile(fusion_ms, 50))
    out["fusion_ms_p99"] = float(np.percentile(fusion_ms, 99))
    out["frames"] = len(status)
    out["_errors_rad"] = est[:, 6:] - ref[:, 6:]
    out["_raw"] = (est, ref, status, fusion_ms)
    return out


def detector_split(scores: dict[str, list]) -> tuple[dict, dict]:
    """(pooled, per camera) detector figures of the rendered frames of a fusion evaluation:
    `scores` maps cam_id -> DetectorScores (one or several per camera, merged)."""
    per_cam = {}
    pooled = DetectorScores()
    for cid, lst in scores.items():
        merged = DetectorScores()
        for sc in lst:
            merged.merge(sc)
            pooled.merge(sc)
        per_cam[cid] = {k: merged.report()[k] for k in PER_CAMERA_KEYS}
    rep = pooled.report()
    return {k: rep[k] for k in PER_CAMERA_KEYS}, per_cam


def draw_figures(results: dict[str, dict], hand: HandModel, out_dir) -> list[str]:
    """Histograms of the normalised DOF errors per condition, like the paper's Figs 14 and 15."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = hand.dof_range_rad
    paths = []
    groups = {"fig14_fingers": list(range(4, 20)), "fig15_thumb": list(range(0, 4))}
    for fname, dofs in groups.items():
        cols = 4
        rows = int(np.ceil(len(dofs) / cols))
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
        bins = np.linspace(-0.5, 0.5, 41)
        for ax, d in zip(axes.flat, dofs, strict=False):
            for name, r in results.items():
                e = r["_errors_rad"][:, d] / rng[d]
                ax.hist(np.clip(e, bins[0], bins[-1]), bins=bins, histtype="step", label=name, density=True)
            ax.set_title(JOINT_DOF_NAMES[d], fontsize=9)
            ax.tick_params(labelsize=7)
        for ax in list(axes.flat)[len(dofs):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.suptitle("error normalised by the DOF's dynamic range", fontsize=10)
        fig.tight_layout()
        path = out_dir / f"{fname}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(str(path))
    return paths


DEFAULT_N_SCENES = 4  # randomised: scenes per evaluation (frames split evenly, a fresh tracker each)


def evaluate_fusion(hand: HandModel, rig: Rig, prior: PosturePrior | None, frames: int = 600,
                    seed: int | None = None, conditions=CONDITIONS, progress: bool = True, figures_dir=None,
                    scene: str = "default", n_scenes: int = DEFAULT_N_SCENES,
                    camera_distances: str = "rig") -> dict:
    """The conditions on the default sequence (motion seed `seed`, default 7), or with
    `scene="randomised"` on `n_scenes` randomised scenes (seeds `seed`, `seed` + 1, ...;
    default the first test seeds) of `frames // n_scenes` frames each: each scene renders
    its own scaled hand, which the tracker uses (as a calibrated hand file); the cameras stay
    where the rig puts them (`camera_distances="rig"`) or move along their axes to the
    scene's distances, 0.4..1.2 m (`"scene"`); the figures pool all scenes' frames."""
    from sim.seeds import TEST_SEEDS

    rendered = any(c != "phase1" for c in conditions)
    if scene == "default":
        seed = 7 if seed is None else int(seed)
        seq = generate_sequence(hand, rig, seed, frames, rendered=rendered, progress=progress)
        gc.freeze()  # the sequence's many objects stay put: the collector need not rescan them per step
        results = {}
        for name in conditions:
            results[name] = run_condition(name, seq, hand, rig, prior, progress)
        detector_scores = {cid: [sc] for cid, sc in seq.detector.items()}
        seeds = [seed]
        per_scene = frames
    elif scene == "randomised":
        from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
        from sim.scene import RandomisedScene

        seed = TEST_SEEDS.start if seed is None else int(seed)
        n_scenes = max(1, min(int(n_scenes), frames))
        seeds = list(range(seed, seed + n_scenes))
        per_scene = max(2, frames // n_scenes)
        clf = RingClassifier.load(default_classifier_path()) if rendered else None
        parts: dict[str, list[dict]] = {c: [] for c in conditions}
        detector_scores = {cid: [] for cid in rig.cameras}
        for s in seeds:
            sc = RandomisedScene(s, hand)
            srig = sc.place_rig(rig) if camera_distances == "scene" else rig
            seq = generate_sequence(sc.hand, srig, s, per_scene, rendered=rendered, progress=progress,
                                    scene=sc, classifier=clf)
            for name in conditions:
                parts[name].append(run_condition(name, seq, sc.hand, srig, prior, progress))
            for cid, ds in seq.detector.items():
                detector_scores[cid].append(ds)
        results = {name: pool_conditions(p, hand) for name, p in parts.items()}
    else:
        raise ValueError(f"scene: expected 'default' or 'randomised', got {scene!r}")
    if camera_distances not in ("rig", "scene"):
        raise ValueError(f"camera_distances: expected 'rig' or 'scene', got {camera_distances!r}")
    figures = draw_figures(results, hand, figures_dir) if figures_dir else []
    for r in results.values():
        r.pop("_errors_rad")
        r.pop("_raw")
    report = {"sequence": {"seed": seed, "frames": per_scene * len(seeds), "fps": 30.0, "rig": rig.name,
                           "prior": prior.source if prior else None, "scene": scene, "seeds": seeds,
                           "frames_per_scene": per_scene, "camera_distances": camera_distances},
              "conditions": results, "figures": figures}
    if rendered:
        pooled, per_cam = detector_split(detector_scores)
        report["detector"] = pooled
        report["marker_found_given_visible"] = pooled["marker_found_given_visible"]
        report["marker_side_scale_error"] = pooled["marker_side_scale_error"]
        report["per_camera"] = per_cam
    return report
