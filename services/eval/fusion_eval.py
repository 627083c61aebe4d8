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
from dataclasses import dataclass, field

import numpy as np

from common.hand_model import JOINT_DOF_NAMES, HandModel
from common.messages import decode
from common.metrics import curvature_errors, finger_dof_errors, pose_in_frame, root_errors
from common.obs_model import ObservationModel, PosturePrior
from common.observation import CameraObservation, ideal_observation
from common.rig import Rig
from common.ring_fit import RingFitConfig
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from sim.motion import GloveMotion, segment_start_ns

CONDITIONS = ("exact", "phase1", "single", "type1", "type2")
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
    exact: dict[str, list[CameraObservation]] = field(default_factory=dict)  # ideal, no noise


def _progress(iterable, enabled: bool, desc: str, total: int | None = None):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, unit="frame", leave=False)


def generate_sequence(hand: HandModel, rig: Rig, seed: int, frames: int, fps: float = 30.0,
                      rendered: bool = True, ideal_noise_px: float = 0.3, progress: bool = True) -> Sequence:
    """The reference motion, its ideal features and (optionally) rendered-and-extracted features."""
    motion = GloveMotion(hand, seed=seed)
    period_ns = int(round(1e9 / fps))
    t0 = segment_start_ns(motion, "open", SEQUENCE_START_NS)  # the paper starts from the open hand
    t_ns = t0 + period_ns * np.arange(frames, dtype=np.int64)
    poses = motion.pose(t_ns)
    seq = Sequence(t_ns, poses)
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

        extractor = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
        for cam_id, cam in rig.cameras.items():
            source = SimSource(cam, hand, seed=seed)
            out = []
            for k in _progress(range(frames), progress, f"render+features {cam_id}"):
                cap = source.capture(int(t_ns[k]))
                obs, _ = extractor.extract(cap.image_bgr, cam_id, int(t_ns[k]))
                # Through the wire format, as the services see it.
                msg = decode(observation_to_msg(obs, k, cam.width_px, cam.height_px, {}).encode())
                out.append(observation_from_msg(msg))
            seq.rendered[cam_id] = out
    return seq


def run_condition(name: str, seq: Sequence, hand: HandModel, rig: Rig, prior: PosturePrior | None,
                  progress: bool = True) -> dict:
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
    out = finger_dof_errors(est_a, ref_a, hand)
    out.update(root_errors(est_a, ref_a))
    out["curvature"] = curvature_errors(est_a, ref_a, hand)
    out["continuity"] = float(np.mean([s != Status.LOST for s in status]))
    out["tracking_share"] = float(np.mean([s == Status.TRACKING for s in status]))
    out["fusion_ms_p50"] = float(np.percentile(fusion_ms, 50))
    out["fusion_ms_p99"] = float(np.percentile(fusion_ms, 99))
    out["frames"] = len(seq.t_ns)
    out["_errors_rad"] = (est_a[:, 6:] - ref_a[:, 6:])  # for the figures, dropped from JSON
    return out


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


def evaluate_fusion(hand: HandModel, rig: Rig, prior: PosturePrior | None, frames: int = 600, seed: int = 7,
                    conditions=CONDITIONS, progress: bool = True, figures_dir=None) -> dict:
    rendered = any(c not in ("phase1", "exact") for c in conditions)
    seq = generate_sequence(hand, rig, seed, frames, rendered=rendered, progress=progress)
    gc.freeze()  # the sequence's many objects stay put: the collector need not rescan them per step
    results = {}
    for name in conditions:
        results[name] = run_condition(name, seq, hand, rig, prior, progress)
    figures = draw_figures(results, hand, figures_dir) if figures_dir else []
    for r in results.values():
        r.pop("_errors_rad")
    return {"sequence": {"seed": seed, "frames": frames, "fps": 30.0, "rig": rig.name,
                         "prior": prior.source if prior else None},
            "conditions": results, "figures": figures}
