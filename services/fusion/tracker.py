"""The fusion tracker: one frame set in, one 26-DOF posture out (paper III-A-3..III-C).

Pure computation and state (no transport): the service feeds it frame sets; the evaluation
command feeds it generated sequences. Modes:
- single: one camera.
- type1: extrinsics unknown; each camera keeps its own root pose from its own marker view,
  every camera's features generate hypotheses and every hypothesis (the joint angles) is
  scored on every camera that has a root pose. Reported in the reference camera's frame.
- type2: extrinsics known; root candidates of all cameras go to the world frame, the best
  orientation is chosen on all cameras' corners (this resolves the flip) and refined jointly;
  every camera scores with that root. Fingertips seen twice are triangulated. World frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from common.camera import CameraModel
from common.geometry import matrix_to_rotvec, rotation_angle_rad
from common.hand_model import N_DOF, HandModel
from common.hypotheses import (
    SOURCE_LAST,
    SOURCE_PREDICTED,
    FingerHypotheses,
    RootPrior,
    choose_candidate,
    marker_observations,
    multi_camera_rms_px,
    predict_root,
    ray_bundle,
    ray_hypotheses,
    refine_root_world,
    root_candidates,
    triangulated_targets,
)
from common.ik import HandIK
from common.obs_model import (
    CameraEvidence,
    ObservationModel,
    Prediction,
    best_per_finger,
    top_per_group,
)
from common.observation import CameraObservation
from common.prediction import PosturePredictor
from common.ring_fit import RingFit, RingFitConfig, RingRays


class Mode(StrEnum):
    SINGLE = "single"
    TYPE1 = "type1"
    TYPE2 = "type2"


class Status(StrEnum):
    TRACKING = "tracking"
    PREDICTED = "predicted"
    LOST = "lost"


@dataclass(frozen=True)
class TrackerConfig:
    mode: Mode = Mode.TYPE2
    max_predict_s: float = 0.5  # marker lost longer than this -> hand reported lost
    ray_step_m: float = 0.002  # reachable-segment sampling step
    min_tip_prob: float = 0.15  # feature class probability that makes a finger try it
    ambiguity_ratio: float = 4.0  # flip candidates this close are settled by continuity
    # Local coordinate search rounds around each finger's best. Measured on the default
    # sequence (type2): 2 rounds give finger median 0.038 rad / worst-DOF RMSE 0.125 rad but
    # cost 1.6 ms more per frame set than 1 round (0.042 / 0.136), which the 10 ms budget needs.
    refine_rounds: int = 1
    refine_steps_rad: tuple[float, ...] = (0.06, 0.02)
    # Refine with each finger's prior conditioned on the other fingers (needs a joint prior).
    coupled_prior: bool = True
    # Every hypothesis is scored on every camera by the cheap terms (end effector, prediction,
    # prior); the image terms then score the best 16 per finger (measured: 1.5 ms less per
    # frame set, median error 0.0419 -> 0.0427 rad on rendered type2). 0 scores all fully.
    prune_per_finger: int = 16
    reference_cam: str | None = None  # type1/single output frame; default the first camera
    # Root prior from constant-velocity prediction, deliberately weak: it settles directions
    # the marker corners barely constrain but must not outweigh them, or the extrapolation
    # drifts (measured: 0.03 rad / 4 mm drifted to 38 deg on a one-camera stretch; 0.1 rad /
    # 10 mm gave a 0.24 deg type2 median on rendered images).
    root_prior_sigma_rad: float = 0.1
    root_prior_sigma_m: float = 0.01
    # Continuous fit of each finger to its rings' rays after the search (common/ring_fit.py);
    # None switches it off.
    ring_fit: RingFitConfig | None = field(default_factory=RingFitConfig)


@dataclass(frozen=True)
class TrackResult:
    t_capture_ns: int
    pose: np.ndarray  # (26,) root2frame, frame named by frame_id
    frame_id: str
    status: Status
    cameras_used: tuple[str, ...]
    hypotheses: int
    log_score: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    root2cam: dict[str, np.ndarray] = field(default_factory=dict)


class Tracker:
    def __init__(self, hand: HandModel, model: ObservationModel, config: TrackerConfig | None = None,
                 ik: HandIK | None = None):
        self.hand, self.model = hand, model
        self.config = config or TrackerConfig()
        self.ik = ik or HandIK.for_hypotheses(hand)
        self.fingers = PosturePredictor(dof=20)
        self._last_fingers = np.zeros((5, 4))  # the paper starts from the open hand
        self._root2frame: np.ndarray | None = None
        self._frame_id: str | None = None
        self._root2cam_prev: dict[str, np.ndarray] = {}
        self._t_marker_ns: int | None = None
        # Last two measured roots per frame ("world" or a camera id), for the root prior.
        self._root_history: dict[str, list[tuple[int, np.ndarray]]] = {}
        self._local_cams: dict[str, CameraModel] = {}
        self._refine_offsets = np.concatenate([np.zeros((1, 4)), np.eye(4), -np.eye(4)])  # (9, 4)
        self._ring_fit = RingFit(hand, self.config.ring_fit) if self.config.ring_fit else None

    def reset(self) -> None:
        self.fingers.clear()
        self._last_fingers = np.zeros((5, 4))
        self._root2frame, self._frame_id, self._t_marker_ns = None, None, None
        self._root2cam_prev = {}
        self._root_history = {}

    def _remember_root(self, frame: str, t_ns: int, T: np.ndarray) -> None:
        hist = self._root_history.setdefault(frame, [])
        if hist and hist[-1][0] >= t_ns:
            hist.clear()
        hist.append((t_ns, T))
        del hist[:-2]

    def _prior(self, frame: str, t_ns: int) -> RootPrior | None:
        pred = predict_root(self._root_history.get(frame, []), t_ns)
        if pred is None:
            return None
        return RootPrior(pred, self.config.root_prior_sigma_rad, self.config.root_prior_sigma_m)

    def _local(self, cam: CameraModel) -> CameraModel:
        """The camera with cam2world = identity: its own frame as the 'world' of a refinement."""
        local = self._local_cams.get(cam.cam_id)
        if local is None or local.K is not cam.K:
            local = replace(cam, cam2world=np.eye(4))
            self._local_cams[cam.cam_id] = local
        return local

    # --- root pose -------------------------------------------------------------------
    def _roots_per_camera(self, t_ns, observations, cameras) -> dict[str, np.ndarray]:
        """root2cam per camera from its own marker view (single, type1), with the root prior."""
        chosen = {}
        for cam_id, obs in observations.items():
            prior = self._prior(cam_id, t_ns)
            reference = prior.root2world if prior else self._root2cam_prev.get(cam_id)
            cand = choose_candidate(root_candidates(obs, cameras[cam_id], self.hand), reference,
                                    self.config.ambiguity_ratio)
            if cand is None:
                continue
            T = cand.root2cam
            if prior is not None:
                T, _ = refine_root_world(T, {cam_id: obs}, {cam_id: self._local(cameras[cam_id])},
                                         self.hand, prior=prior)
            chosen[cam_id] = T
            self._remember_root(cam_id, t_ns, T)
        return chosen

    def _root_type2(self, t_ns, observations, cameras) -> np.ndarray | None:
        cands = [c for cam_id, obs in observations.items()
                 for c in root_candidates(obs, cameras[cam_id], self.hand)]
        if not cands:
            return None
        rows = marker_observations(observations, cameras, self.hand)
        worlds = np.stack([cameras[c.cam_id].cam2world @ c.root2cam for c in cands])
        errs = multi_camera_rms_px(worlds, rows).tolist()
        prior = self._prior("world", t_ns)
        reference = prior.root2world if prior else self._root2frame
        if reference is not None:  # near-ties settled by continuity, as in single mode
            best_err = min(errs)
            close = [i for i, e in enumerate(errs) if e <= self.config.ambiguity_ratio * max(best_err, 0.05)]
            ang = [float(rotation_angle_rad(worlds[i][:3, :3], reference[:3, :3])) for i in close]
            best = close[int(np.argmin(ang))]
        else:
            best = int(np.argmin(errs))
        T = worlds[best]
        if len({c.cam_id for c in cands}) > 1:  # one camera: its candidates are already refined
            T, _ = refine_root_world(T, observations, cameras, self.hand, prior=prior)
        self._remember_root("world", t_ns, T)
        return T

    # --- fingers ---------------------------------------------------------------------
    def _forecast(self, t_ns: int) -> tuple[np.ndarray | None, Prediction | None]:
        """The damped eq-10 prediction of the fingers (5, 4) and its raw extrapolations."""
        if len(self.fingers) and self.fingers.last()[0] >= t_ns:
            self.fingers.clear()  # a repeated or earlier frame set: start the history over
        forecast = self.fingers.forecast(t_ns) if len(self.fingers) else None
        if forecast is None:
            return None, None
        damped, raw, periods_s = forecast
        return damped.reshape(5, 4), Prediction(raw.reshape(-1, 5, 4), periods_s)

    def _refine(self, best: np.ndarray, score: np.ndarray, evidence, prediction, unseen: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, int]:
        """Coordinate search around each finger's best posture, all fingers in one batch.

        With a joint posture prior, each round scores every finger with its prior conditioned
        on the other fingers' current angles, and the `unseen` fingers (no fingertip feature
        in any camera) also try that conditional mean: a hidden finger follows the fingers it
        moves with. Seen fingers do not jump to it (measured: with one camera a wrong finger
        then pulled a right one to the depth-ambiguous curled solution)."""
        angles = best.copy()
        lim = self.hand.limits_rad
        prior = self.model.prior
        scored = 0
        coupled = self.config.coupled_prior and prior is not None and prior.has_joint
        for step in self.config.refine_steps_rad[: self.config.refine_rounds]:
            cond = prior.conditional(angles) if coupled else None
            cand = angles[:, None, :] + step * self._refine_offsets[None]  # (5, 9, 4)
            if cond is not None:  # the conditional mean for unseen fingers (seen: the current angles)
                jump = np.where(unseen[:, None], cond.mean_rad, angles)
                cand = np.concatenate([cand, jump[:, None]], axis=1)
            cand = np.clip(cand, lim[:, None, :, 0], lim[:, None, :, 1])
            n = cand.shape[1]
            scored += 5 * n
            total, _ = self.model.score(np.repeat(np.arange(5), n), cand.reshape(-1, 4), evidence,
                                        prediction, prior=cond)
            total = total.reshape(5, n)
            pick = np.argmax(total, axis=1)
            angles = cand[np.arange(5), pick]
            score = total[np.arange(5), pick]
        return angles, score, scored

    def _fit_rings(self, fingers: np.ndarray, bundles, focal_px: list[float],
                   triangulated: dict[int, np.ndarray] | None) -> np.ndarray:
        """The search's fingers (5, 4) fitted to their rings' rays, with the posture prior
        (conditioned on the other fingers when the prior has a joint part); the triangulated
        rings re-associate a finger whose searched ring misses a camera's feature."""
        targets = None
        if triangulated:
            targets = np.full((5, 3), np.nan)
            for f, pts in triangulated.items():
                targets[f] = pts[0]
        rays = RingRays.build([b.origin_root_m for b in bundles], [b.dirs_root for b in bundles],
                              [b.probs for b in bundles], focal_px)
        prior = self.model.prior
        if prior is None:
            return self._ring_fit.fit(fingers, rays, targets_root_m=targets)[0]
        if self.config.coupled_prior and prior.has_joint:
            prior = prior.conditional(fingers)
        return self._ring_fit.fit(fingers, rays, prior.mean_rad, prior.precision,
                                  self.model.config.weight_prior, targets)[0]

    def step(self, t_ns: int, observations: dict[str, CameraObservation],
             cameras: dict[str, CameraModel]) -> TrackResult:
        cfg = self.config
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        observations = {k: v for k, v in observations.items() if k in cameras}
        mode = cfg.mode
        ref_cam = cfg.reference_cam or (sorted(cameras)[0] if cameras else "")
        # 1. Root pose per camera (root2cam for every camera that can score).
        root2cam: dict[str, np.ndarray] = {}
        frame_id = "world" if mode == Mode.TYPE2 else ref_cam
        root2frame = None
        if mode == Mode.TYPE2:
            root2world = self._root_type2(t_ns, observations, cameras)
            if root2world is not None:
                root2frame = root2world
                root2cam = {cid: cam.world2cam @ root2world for cid, cam in cameras.items()}
        else:
            if mode == Mode.SINGLE:
                observations = {ref_cam: observations[ref_cam]} if ref_cam in observations else {}
            root2cam = self._roots_per_camera(t_ns, observations, cameras)
            if root2cam:
                frame_id = ref_cam if ref_cam in root2cam else sorted(root2cam)[0]
                root2frame = root2cam[frame_id]
        timings["root_ms"] = (time.perf_counter() - t0) * 1e3
        status = Status.TRACKING
        if root2frame is None:
            lost_for_s = None if self._t_marker_ns is None else (t_ns - self._t_marker_ns) / 1e9
            if lost_for_s is None or lost_for_s > cfg.max_predict_s or self._root2frame is None:
                self.reset()
                pose = np.zeros(N_DOF)
                timings["total_ms"] = (time.perf_counter() - t0) * 1e3
                return TrackResult(t_ns, pose, frame_id, Status.LOST, tuple(sorted(observations)), 0,
                                   float("nan"), timings)
            status = Status.PREDICTED
            root2frame, frame_id = self._root2frame, self._frame_id
            if mode == Mode.TYPE2:
                root2cam = {cid: cam.world2cam @ root2frame for cid, cam in cameras.items()}
            else:
                root2cam = dict(self._root2cam_prev)
        else:
            self._t_marker_ns = t_ns
        # 2. Finger hypotheses from every camera that has a root pose.
        t1 = time.perf_counter()
        seen = [cid for cid in sorted(root2cam) if cid in observations and observations[cid].n_tips]
        bundles = [ray_bundle(observations[c], cameras[c].pixels_to_rays(observations[c].tip_centers_px),
                              root2cam[c]) for c in seen]
        extra = triangulated_targets(bundles) if mode == Mode.TYPE2 and len(bundles) >= 2 else None
        parts = [ray_hypotheses(self.ik, bundles, cfg.min_tip_prob, cfg.ray_step_m, extra)]
        predicted, prediction = self._forecast(t_ns)
        if predicted is not None:
            parts.append(FingerHypotheses.from_postures(self.hand.clip_fingers(predicted), SOURCE_PREDICTED))
        parts.append(FingerHypotheses.from_postures(self._last_fingers, SOURCE_LAST))
        hyps = FingerHypotheses.concat(parts)
        timings["hypotheses_ms"] = (time.perf_counter() - t1) * 1e3
        # 3. Score every hypothesis on every camera, fingers independently.
        t2 = time.perf_counter()
        evidence = [CameraEvidence.build(cameras[cid], root2cam[cid], observations[cid])
                    for cid in sorted(root2cam) if cid in observations]
        points = self.model.finger_points(hyps.finger, hyps.angles_rad)
        if cfg.prune_per_finger and len(hyps) > 5 * cfg.prune_per_finger:
            # Cheap terms first (end effector, prediction, prior); image terms on the best few.
            cheap = [replace(ev, edges=None, mask=None) for ev in evidence]
            rough, _ = self.model.score(hyps.finger, hyps.angles_rad, cheap, prediction, points_root=points)
            keep = top_per_group(hyps.finger, rough, cfg.prune_per_finger)
            hyps, points = hyps.subset(keep), points[keep]
        total, _ = self.model.score(hyps.finger, hyps.angles_rad, evidence, prediction, points_root=points)
        best = best_per_finger(hyps.finger, total)
        fingers = self._last_fingers.copy()
        has = best >= 0
        fingers[has] = hyps.angles_rad[best[has]]
        timings["score_ms"] = (time.perf_counter() - t2) * 1e3
        t3 = time.perf_counter()
        finger_scores = np.where(has, total[np.maximum(best, 0)], 0.0)
        unseen = np.ones(5, bool)
        for cid in seen:
            unseen &= ~np.any(observations[cid].tip_probs >= cfg.min_tip_prob, axis=0)
        fingers, finger_scores, n_refined = self._refine(fingers, finger_scores, evidence, prediction, unseen)
        t4 = time.perf_counter()
        if self._ring_fit is not None and bundles:
            fingers = self._fit_rings(fingers, bundles, [cameras[c].fx for c in seen], extra)
        timings["refine_ms"] = (t4 - t3) * 1e3
        timings["ring_fit_ms"] = (time.perf_counter() - t4) * 1e3
        # 4. State: prediction FIFO, last posture, root continuity.
        self._last_fingers = fingers
        self.fingers.push(t_ns, fingers.reshape(20))
        self._root2frame, self._frame_id = root2frame, frame_id
        if status == Status.TRACKING:
            self._root2cam_prev = dict(root2cam)
        pose = np.zeros(N_DOF)
        pose[0:3] = root2frame[:3, 3]
        pose[3:6] = matrix_to_rotvec(root2frame[:3, :3])
        pose[6:] = fingers.reshape(20)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        used = tuple(sorted(cid for cid in root2cam if cid in observations))
        return TrackResult(t_ns, pose, frame_id, status, used, len(hyps) + n_refined,
                           float(np.sum(finger_scores)), timings, root2cam)


__all__ = ["Mode", "Status", "Tracker", "TrackerConfig", "TrackResult"]
