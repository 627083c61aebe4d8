"""`handtrack-eval fusion`: the paper's conditions on one generated sequence, offline.

Conditions (paper Figs 8, 14, 15): `phase1` ideal projected features on one camera; `single`
rendered images on one camera; `type1` and `type2` two cameras without / with extrinsics.
`exact`: noise-free projected features on two cameras (type2), with the tracker told so (its
ring fit assumes 0.001 px rings): what the fusion itself gets wrong when the features are right.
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
from common.ring_fit import RingFitConfig
from services.eval.detector_eval import PER_CAMERA_KEYS, DetectorScores
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from sim.motion import GloveMotion, segment_start_ns

CONDITIONS = ("exact", "phase1", "single", "type1", "type2", "type2-async")
# Exact features: the ring fit trusts the rings almost fully, so the posture prior only settles
# what they leave free (the fit's default 1 px suits rendered features; see common/ring_fit.py).
EXACT_RING_FIT = RingFitConfig(sigma_px=0.001, iterations=6)
SEQUENCE_START_NS = 1_800_000_000_000_000_000  # any instant; the sequence starts at an open hand after it


@dataclass
class Sequence:
    t_ns: np.ndarray  # (N,)
    poses_world: np.ndarray  # (N, 26) reference
    ideal: dict[str, list[CameraObservation]] = field(default_factory=dict)
    rendered: dict[str, list[CameraObservation]] = field(default_factory=dict)
    seed: int | None = None  # the motion's seed (type2-async renders more frames of it)
    exact: dict[str, list[CameraObservation]] = field(default_factory=dict)  # ideal, no noise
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
    seq = Sequence(t_ns, poses, seed=seed)
    rng = np.random.default_rng([seed, 99])
    for cam_id, cam in rig.cameras.items():
        seq.ideal[cam_id] = [ideal_observation(p, cam, hand, int(t), ideal_noise_px, rng)
                             for t, p in zip(t_ns, poses, strict=True)]
        seq.exact[cam_id] = [ideal_observation(p, cam, hand, int(t), 0.0)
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
                scores.add(res, obs, dbg, extractor.marker_ids, (time.perf_counter() - t_x) * 1e3, cam, hand)
                # Through the wire format, as the services see it.
                msg = decode(observation_to_msg(obs, k, cam.width_px, cam.height_px, {}).encode())
                out.append(observation_from_msg(msg))
            seq.rendered[cam_id] = out
    return seq


def condition_figures(est: np.ndarray, ref: np.ndarray, status: list, fusion_ms: list,
                      hand: HandModel) -> dict:
    """A condition's figures from its estimates and truths (N, 26) on the frames it tracked,
    the status and fusion time of every frame; `_errors_rad` (the figures) and `_raw` (pooling
    scenes) are dropped from the JSON."""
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


def run_condition(name: str, seq: Sequence, hand: HandModel, rig: Rig, prior: PosturePrior | None,
                  progress: bool = True) -> dict:
    if name == "type2-async":
        return run_async_condition(seq, hand, rig, prior, progress)
    ref_cam = rig.reference_camera_id
    config = {}
    if name == "exact":
        mode, cams, source = Mode.TYPE2, dict(rig.cameras), seq.exact
        config["ring_fit"] = EXACT_RING_FIT
    elif name == "phase1":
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
        kind = {id(seq.rendered): "rendered", id(seq.exact): "exact"}.get(id(source), "ideal")
        raise ValueError(f"condition {name} needs {kind} features")
    tracker = Tracker(hand, ObservationModel(hand, prior=prior),
                      TrackerConfig(mode=mode, reference_cam=ref_cam, **config))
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
    return condition_figures(est_a, ref_a, status, fusion_ms, hand)


# --- type2-async: free-running cameras ---------------------------------------------------------
ASYNC_FPS = (30.0, 29.97)  # the reference camera's rate, the other cameras' (NTSC video)
ASYNC_LATENCY_NS = 3_000_000  # capture -> fusion arrival on the virtual clock of the pairing


def async_stamps(seq: Sequence, rig: Rig) -> dict[str, np.ndarray]:
    """Capture instants of free-running cameras over the sequence: the reference camera on the
    sequence's own 30 fps instants (the same motion and truth as type2), every other camera at
    29.97 fps from a random phase of 0-33 ms (seeded by the sequence's seed)."""
    ref = rig.reference_camera_id
    rng = np.random.default_rng([seq.seed or 0, 0xA5])
    n = len(seq.t_ns)
    out = {ref: seq.t_ns.copy()}
    for cid in rig.cameras:
        if cid != ref:
            phase_ns = rng.uniform(0.0, 1e9 / ASYNC_FPS[0])
            out[cid] = (seq.t_ns[0] + np.round(phase_ns + np.arange(n) * 1e9 / ASYNC_FPS[1])).astype(np.int64)
    return out


def _async_features(seq: Sequence, hand: HandModel, rig: Rig, stamps: dict[str, np.ndarray],
                    progress: bool) -> dict[str, list[CameraObservation]]:
    """Rendered-and-extracted features at each camera's own instants (the reference camera's
    are the sequence's own)."""
    from services.camera_agent.agent import observation_to_msg
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from services.fusion.service import observation_from_msg
    from sim.source import SimSource

    ref = rig.reference_camera_id
    out = {ref: seq.rendered[ref]}
    extractor = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
    for cid, t_cam in stamps.items():
        if cid == ref:
            continue
        cam = rig.cameras[cid]
        source = SimSource(cam, hand, seed=seq.seed or 0)
        obs = []
        for k in _progress(range(len(t_cam)), progress, f"render+features {cid} (async)"):
            cap = source.capture(int(t_cam[k]))
            o, _ = extractor.extract(cap.image_bgr, cid, int(t_cam[k]))
            msg = decode(observation_to_msg(o, k, cam.width_px, cam.height_px, {}).encode())
            obs.append(observation_from_msg(msg))
        out[cid] = obs
    return out


def pair_async(stamps: dict[str, np.ndarray], ref_cam: str, deadline_ms: float = 40.0):
    """The fusion service's pairing (FrameSetSync, tolerance half the reference period) on a
    virtual clock: each frame arrives ASYNC_LATENCY_NS after its capture. Frame sets whose items
    are frame indices."""
    from common.sync import FrameSetSync

    sync = FrameSetSync(tolerance_ns=int(0.5e9 / ASYNC_FPS[0]), deadline_ns=int(deadline_ms * 1e6),
                        reference_cam=ref_cam)
    sync.set_cameras(stamps)
    events = sorted((int(t) + ASYNC_LATENCY_NS, cid, k, int(t))
                    for cid, ts in stamps.items() for k, t in enumerate(ts))
    sets = []
    for now, cid, k, t in events:
        sets += sync.poll(now)  # what became ready before this arrival
        sync.add(cid, t, k, now)
        sets += sync.poll(now)
    sets += sync.poll(events[-1][0] + 10**12)
    return sets, sync.counters()


def run_async_condition(seq: Sequence, hand: HandModel, rig: Rig, prior: PosturePrior | None,
                        progress: bool = True) -> dict:
    """type2 on free-running cameras: paired by nearest capture time, each camera scored at
    its own instant (TrackerConfig.per_camera_time), the pose compared with the truth at the
    frame set's stamp. Also reports the same sets fused as if simultaneous."""
    if not seq.rendered:
        raise ValueError("condition type2-async needs rendered features")
    ref = rig.reference_camera_id
    stamps = async_stamps(seq, rig)
    features = _async_features(seq, hand, rig, stamps, progress)
    sets, counters = pair_async(stamps, ref)
    motion = GloveMotion(hand, seed=seq.seed or 0)
    cams = dict(rig.cameras)
    out: dict = {}
    for variant, per_cam in (("simultaneous", False), ("per_camera_time", True)):
        tracker = Tracker(hand, ObservationModel(hand, prior=prior),
                          TrackerConfig(mode=Mode.TYPE2, reference_cam=ref, per_camera_time=per_cam))
        est, truth_t, fusion_ms, status, n_cams = [], [], [], [], []
        for fs in _progress(sets, progress, f"type2-async {variant}"):
            obs = {cid: features[cid][k] for cid, k in fs.items.items()}
            t0 = time.perf_counter()
            res = tracker.step(fs.t_capture_ns, obs, cams, t_capture_ns_by_cam=dict(fs.t_capture_ns_by_cam))
            fusion_ms.append((time.perf_counter() - t0) * 1e3)
            status.append(res.status)
            n_cams.append(len(fs.items))
            if res.status != Status.LOST:
                est.append(res.pose)
                truth_t.append(fs.t_capture_ns)
        est_a = np.array(est).reshape(-1, 26)
        ref_a = motion.pose(np.array(truth_t, dtype=np.int64)).reshape(-1, 26)
        r = condition_figures(est_a, ref_a, status, fusion_ms, hand)
        r["both_cameras_share"] = float(np.mean(np.array(n_cams) >= len(cams)))
        out[variant] = r
    chosen = out["per_camera_time" if TrackerConfig().per_camera_time else "simultaneous"]
    result = dict(chosen)
    other = out["simultaneous" if TrackerConfig().per_camera_time else "per_camera_time"]
    result["other_variant"] = {k: v for k, v in other.items() if not k.startswith("_") and k != "curvature"}
    result["other_variant"]["per_camera_time"] = not TrackerConfig().per_camera_time
    phases = {cid: float((stamps[cid][0] - stamps[ref][0]) / 1e6) for cid in stamps if cid != ref}
    result["async"] = {"rates_fps": {cid: ASYNC_FPS[0] if cid == ref else ASYNC_FPS[1] for cid in stamps},
                       "start_phase_ms": phases, "sync_counters": counters}
    return result


def pool_conditions(parts: list[dict], hand: HandModel) -> dict:
    """One condition's figures over several sequences (randomised scenes), from their raw
    estimates: errors, continuity and timing as if one sequence."""
    est = np.concatenate([p["_raw"][0] for p in parts])
    ref = np.concatenate([p["_raw"][1] for p in parts])
    status = [s for p in parts for s in p["_raw"][2]]
    fusion_ms = [m for p in parts for m in p["_raw"][3]]
    return condition_figures(est, ref, status, fusion_ms, hand)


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

    rendered = any(c not in ("phase1", "exact") for c in conditions)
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
        if "type2-async" in conditions:
            raise ValueError("condition type2-async runs on the default scene only")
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
            gc.freeze()
            for name in conditions:
                parts[name].append(run_condition(name, seq, sc.hand, srig, prior, progress))
            for cid, ds in seq.detector.items():
                detector_scores[cid].append(ds)
        results = {name: pool_conditions(p, hand) for name, p in parts.items()}
    else:
        raise ValueError(f"scene: expected 'default' or 'randomised', got {scene!r}")
    if camera_distances not in ("rig", "scene"):
        raise ValueError(f"camera_distances: expected 'rig' or 'scene', got {camera_distances!r}")
    empty = [name for name, r in results.items() if not len(r["_errors_rad"])]
    figures = draw_figures(results, hand, figures_dir) if figures_dir and not empty else []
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
        report["marker_range_scale_error"] = pooled["marker_range_scale_error"]
        report["per_camera"] = per_cam
    return report
