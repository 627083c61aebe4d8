"""`handtrack-eval fusion --hands both`: two hands in one rig, tracked at once (issue 19).

The sequence: two gloves in front of the default 2-camera rig, each with its own motion
(sim.motion.GloveMotion, its own seed, side by side: the first hand's workspace centred
HAND_OFFSET_M to one side of the default, the second's to the other, so their sways bring
them within a few centimetres of each other), and each camera's features of both hands
merged into one features message per frame, as an agent of a two-glove rig publishes them.
Features: projected from the two hands' forward kinematics (the `phase1` generator, 0.3 px
noise, no occlusion between the hands), fused in type2 with both cameras.

Figures per hand: the same hand tracked alone on its own features (the one-hand figure),
then both hands tracked at once on the merged features: finger DOF median, tracking share,
frames with the hands swapped (a hand's root nearer the other hand's true root than its
own), fusion CPU time per frame set of one hand alone and of both.
"""

from __future__ import annotations

import gc
import time
from dataclasses import replace

import numpy as np

from common.config import load_toml
from common.hand_model import HandModel, hand_from_dict
from common.metrics import finger_dof_errors, root_errors
from common.obs_model import ObservationModel, PosturePrior
from common.observation import CameraObservation, ideal_observation
from common.rig import Rig
from services.eval.fusion_eval import SEQUENCE_START_NS, _progress
from services.fusion.hands import MultiHandTracker
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig, TrackResult
from sim.motion import GloveMotion, MotionConfig, segment_start_ns

HAND_OFFSET_M = 0.08  # along world x: hand roots 16 cm apart at rest, 4 cm at the sways' extremes
IDEAL_NOISE_PX = 0.3  # as the phase1 condition


def second_hand(hand: HandModel, hand_id: str = "second", marker_ids: tuple[int, int] = (2, 3)) -> HandModel:
    """A copy of `hand` with its own id and palm-marker ids (a second glove of the same side:
    fusion does not care about the side)."""
    if not hand.source_path:
        raise ValueError("second_hand needs a hand loaded from a file")
    data = load_toml(hand.source_path)
    data["name"] = data["hand_id"] = hand_id
    for m, mid in zip(data["palm_marker"], marker_ids, strict=False):
        m["id"] = int(mid)
    return hand_from_dict(data, hand.source_path)


def merge_observations(parts: list[CameraObservation]) -> CameraObservation:
    """One camera's features of several gloves as one observation (markers and candidates
    together, as the agent publishes them)."""
    first = parts[0]
    markers: dict[int, np.ndarray] = {}
    for p in parts:
        markers.update(p.markers)
    return replace(first, markers=markers,
                   tip_centers_px=np.concatenate([p.tip_centers_px for p in parts]),
                   tip_probs=np.concatenate([p.tip_probs for p in parts]),
                   tip_areas_px=np.concatenate([p.tip_areas_px for p in parts]))


def two_hand_poses(hands: list[HandModel], seed: int, frames: int, fps: float = 30.0,
                   offset_m: float = HAND_OFFSET_M) -> tuple[np.ndarray, list[np.ndarray]]:
    """Times (N,) and each hand's reference poses (N, 26): hand k's motion has seed
    `seed + k`, its workspace at x = -offset (first hand) / +offset (second hand)."""
    motions = [GloveMotion(h, seed=seed + k, config=MotionConfig(
        centre_world_m=((-1) ** (k + 1) * offset_m, 0.0, 0.0))) for k, h in enumerate(hands)]
    period_ns = int(round(1e9 / fps))
    t0 = segment_start_ns(motions[0], "open", SEQUENCE_START_NS)
    t_ns = t0 + period_ns * np.arange(frames, dtype=np.int64)
    return t_ns, [m.pose(t_ns) for m in motions]


def _run(trackers: MultiHandTracker, t_ns, features, cams, progress: bool, desc: str):
    """`features`: cam_id -> per-frame observations, or a list of per-frame {cam_id: obs}."""
    results, times = [], []
    for k in _progress(range(len(t_ns)), progress, desc):
        obs = features[k] if isinstance(features, list) else {cid: features[cid][k] for cid in cams}
        t0 = time.thread_time()  # CPU time: the figures do not depend on the machine's other load
        results.append(trackers.step(int(t_ns[k]), obs, cams))
        times.append((time.thread_time() - t0) * 1e3)
    return results, times


def rendered_frames(hands: list[HandModel], rig: Rig, seed: int, frames: int, motion: str, progress: bool,
                    drawn_hand_ids=None):
    """The sim source's renders (sim.source.SimSource, the cameras of `rig`, 30 fps: as the
    one-hand type2 condition) of both gloves in the two-hand `motion` (`drawn_hand_ids`: only
    these gloves drawn, and extracted), through one feature extractor per drawn glove and the
    features message codec: times (N,), per-frame observations, truths (n_hands, N, 26)."""
    from common.messages import decode
    from services.camera_agent.agent import observation_to_msg
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.multi import MultiGloveExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from services.fusion.service import observation_from_msg
    from sim.source import SimSource

    clf = RingClassifier.load(default_classifier_path())
    t0 = segment_start_ns(GloveMotion(hands[0], seed=seed), "open", SEQUENCE_START_NS)
    t_ns = t0 + int(round(1e9 / 30.0)) * np.arange(frames, dtype=np.int64)
    obs: list[dict] = [{} for _ in range(frames)]
    truths = np.zeros((len(hands), frames, 26))
    for cid, cam in rig.cameras.items():
        source = SimSource(cam, hands[0], seed=seed, hands=hands if len(hands) > 1 else None,
                           two_hand_motion=motion, drawn_hand_ids=drawn_hand_ids)
        drawn = [h for h in hands if drawn_hand_ids is None or h.hand_id in drawn_hand_ids]
        extractor = MultiGloveExtractor([FeatureExtractor(h, clf) for h in drawn])
        desc = f"render+features {cid} {'+'.join(h.hand_id for h in drawn)}"
        for k in _progress(range(frames), progress, desc):
            cap = source.capture(int(t_ns[k]))
            if len(hands) == 1:
                truths[0, k] = cap.truth["pose_world"]
            else:
                by_id = {h["hand_id"]: h["pose_world"] for h in cap.truth["hands"]}
                truths[:, k] = [by_id[h.hand_id] for h in hands]
            o, _ = extractor.extract(cap.image_bgr, cid, int(t_ns[k]))
            msg = decode(observation_to_msg(o, k, cam.width_px, cam.height_px, {}).encode())
            obs[k][cid] = observation_from_msg(msg)
    return t_ns, obs, truths


def _hand_figures(results: list[TrackResult], truth: np.ndarray, other_truth: np.ndarray | None,
                  hand: HandModel) -> dict:
    tracked = [k for k, r in enumerate(results) if r.status != Status.LOST]
    est = np.array([results[k].pose for k in tracked]).reshape(-1, 26)
    ref = truth[tracked].reshape(-1, 26)
    out = {"finger_dof_median_abs_rad": finger_dof_errors(est, ref, hand)["finger_dof_median_abs_rad"]}
    out.update(root_errors(est, ref))
    out["tracking_share"] = float(np.mean([r.status == Status.TRACKING for r in results]))
    if other_truth is not None:
        own = np.linalg.norm(est[:, 0:3] - ref[:, 0:3], axis=1)
        other = np.linalg.norm(est[:, 0:3] - other_truth[tracked, 0:3], axis=1)
        out["swapped_frames"] = int(np.count_nonzero(other < own))
    return out


def _tracker(hand: HandModel, prior, ref_cam: str) -> Tracker:
    return Tracker(hand, ObservationModel(hand, prior=prior),
                   TrackerConfig(mode=Mode.TYPE2, reference_cam=ref_cam))


def evaluate_hands(hands: list[HandModel], rig: Rig, prior: PosturePrior | None, frames: int = 600,
                   seed: int = 7, progress: bool = True, features: str = "projected",
                   motion: str = "independent") -> dict:
    """Per-hand figures alone and together (module docstring); `features="rendered"`: both
    gloves rendered by the sim source in the two-hand `motion` (sim.motion.TwoHandMotion), each
    hand's one-hand figure on the same motion rendered with only its own glove drawn (the same
    poses and images, less the other glove)."""
    if len(hands) != 2:
        raise ValueError(f"expected two hands, got {len(hands)}")
    if features == "rendered":
        return _evaluate_rendered(hands, rig, prior, frames, seed, progress, motion)
    if features != "projected":
        raise ValueError(f"features: expected 'projected' or 'rendered', got {features!r}")
    ids = MultiHandTracker(hands, [_tracker(h, prior, rig.reference_camera_id) for h in hands]).ids
    t_ns, truths = two_hand_poses(hands, seed, frames)
    rng = np.random.default_rng([seed, 99])
    cams = dict(rig.cameras)
    own = {hid: {cid: [ideal_observation(p, cam, h, int(t), IDEAL_NOISE_PX, rng)
                       for t, p in zip(t_ns, truth, strict=True)] for cid, cam in cams.items()}
           for hid, h, truth in zip(ids, hands, truths, strict=True)}
    merged = {cid: [merge_observations([own[hid][cid][k] for hid in ids]) for k in range(frames)]
              for cid in cams}
    gc.freeze()
    report: dict = {"sequence": {"seed": seed, "frames": frames, "fps": 30.0, "rig": rig.name,
                                 "features": f"projected, {IDEAL_NOISE_PX} px noise", "mode": "type2",
                                 "hand_offset_m": HAND_OFFSET_M, "hands": ids},
                    "hands": {}}
    alone_ms = []
    for i, (hid, h) in enumerate(zip(ids, hands, strict=True)):
        single = MultiHandTracker([h], [_tracker(h, prior, rig.reference_camera_id)])
        res, ms = _run(single, t_ns, own[hid], cams, progress, f"{hid} alone")
        alone_ms.append(ms)
        alone = _hand_figures([r[0] for r in res], truths[i], None, h)
        report["hands"][hid] = {"side": h.side, "alone": alone}
        report["hands"][hid]["alone"]["fusion_ms_p50"] = float(np.median(ms))
    both = MultiHandTracker(hands, [_tracker(h, prior, rig.reference_camera_id) for h in hands])
    res, both_ms = _run(both, t_ns, merged, cams, progress, "both hands")
    for i, (hid, h) in enumerate(zip(ids, hands, strict=True)):
        r = _hand_figures([x[i] for x in res], truths[i], truths[1 - i], h)
        r["finger_median_ratio"] = r["finger_dof_median_abs_rad"] / report["hands"][hid]["alone"][
            "finger_dof_median_abs_rad"]
        report["hands"][hid]["both"] = r
    one_p50 = float(np.median(alone_ms[0]))
    report["fusion_ms_p50_one_hand"] = one_p50
    report["fusion_ms_p50_two_hands"] = float(np.median(both_ms))
    report["fusion_time_ratio"] = report["fusion_ms_p50_two_hands"] / one_p50
    return report


def _evaluate_rendered(hands, rig, prior, frames, seed, progress, motion) -> dict:
    ids = MultiHandTracker(hands, [_tracker(h, prior, rig.reference_camera_id) for h in hands]).ids
    report: dict = {"sequence": {"seed": seed, "frames": frames, "fps": 30.0, "rig": rig.name,
                                 "features": "rendered (sim.sequence.render_hands_sequence), extracted",
                                 "mode": "type2", "motion": motion, "hands": ids}, "hands": {}}
    alone_ms = []
    for i, (hid, h) in enumerate(zip(ids, hands, strict=True)):
        # alone: the same two-hand motion with only this glove drawn (the same poses, no other hand)
        t_ns, obs, truth = rendered_frames(hands, rig, seed, frames, motion, progress, drawn_hand_ids=[hid])
        res, ms = _run(MultiHandTracker([h], [_tracker(h, prior, rig.reference_camera_id)]), t_ns, obs,
                       dict(rig.cameras), progress, f"{hid} alone")
        alone_ms.append(ms)
        alone = _hand_figures([r[0] for r in res], truth[i], None, h)
        report["hands"][hid] = {"side": h.side, "alone": alone}
        report["hands"][hid]["alone"]["fusion_ms_p50"] = float(np.median(ms))
    t_ns, obs, truths = rendered_frames(hands, rig, seed, frames, motion, progress)
    gc.freeze()
    both = MultiHandTracker(hands, [_tracker(h, prior, rig.reference_camera_id) for h in hands])
    res, both_ms = _run(both, t_ns, obs, dict(rig.cameras), progress, "both hands")
    for i, (hid, h) in enumerate(zip(ids, hands, strict=True)):
        r = _hand_figures([x[i] for x in res], truths[i], truths[1 - i], h)
        r["finger_median_ratio"] = r["finger_dof_median_abs_rad"] / report["hands"][hid]["alone"][
            "finger_dof_median_abs_rad"]
        report["hands"][hid]["both"] = r
    report["fusion_ms_p50_one_hand"] = float(np.median(alone_ms[0]))
    report["fusion_ms_p50_two_hands"] = float(np.median(both_ms))
    report["fusion_time_ratio"] = report["fusion_ms_p50_two_hands"] / report["fusion_ms_p50_one_hand"]
    return report


def print_report(report: dict) -> None:
    rows = [("hand", "finger med alone / both (rad)", "ratio", "tracking", "swapped", "root pos (mm)")]
    for hid, r in report["hands"].items():
        a, b = r["alone"], r["both"]
        med = f"{a['finger_dof_median_abs_rad']:.4f} / {b['finger_dof_median_abs_rad']:.4f}"
        rows.append((f"{hid} ({r['side']})", med, f"{b['finger_median_ratio']:.2f}",
                     f"{b['tracking_share']:.3f}", str(b["swapped_frames"]),
                     f"{b['root_pos_median_mm']:.1f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
    print(f"fusion p50: one hand {report['fusion_ms_p50_one_hand']:.1f} ms, two hands "
          f"{report['fusion_ms_p50_two_hands']:.1f} ms ({report['fusion_time_ratio']:.2f}x)")


__all__ = ["evaluate_hands", "merge_observations", "print_report", "second_hand", "two_hand_poses"]
