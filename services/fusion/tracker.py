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
from common.geometry import (
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    rotation_angle_rad,
    rotvec_to_matrix,
)
from common.hand_model import N_DOF, HandModel
from common.hypotheses import (
    SOURCE_LAST,
    SOURCE_PREDICTED,
    SOURCE_RAY,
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
    root_candidates_all,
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

LINK_FRAMES = 90  # co-visible frame sets (3 s at 30 fps) a learnt camera -> reference link uses
# A frame's link within this of the medoid is an inlier; the rest are single-view flips
# (measured on the evaluation sequence: median 0.8 deg off the truth, 7% over 5 deg, up to 154).
LINK_INLIER_RAD = 0.05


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
    # Local coordinate search rounds around each finger's best. Measured on type2 (600 rendered
    # frames, ring fit and occlusion-aware tip term on; finger median / worst-DOF RMSE, rad):
    # seed 7 1 round 0.0342 / 0.112, 2 rounds 0.0336 / 0.103; seed 11 0.0404 / 0.327, 0.0376 /
    # 0.227, for about 0.5 ms CPU more per frame set (1.6 ms before the compiled kernel). Not the
    # default: with 2 rounds a finger no camera sees follows the others half as well (the ring
    # finger of tests/test_tracker.py: 0.27-0.30 rad median error with 1 round, 0.49-0.55 with 2).
    refine_rounds: int = 1
    refine_steps_rad: tuple[float, ...] = (0.06, 0.02)
    # Refine with each finger's prior conditioned on the other fingers (needs a joint prior).
    coupled_prior: bool = True
    # A finger no camera sees is refined with the prior's Gaussian mixture conditioned on the
    # other fingers (prior files of version 3), and also tries the conditional means of its
    # `hidden_modes` heaviest components: one Gaussian's conditional mean averages the
    # postures the others are seen in (a hidden ring finger with index and middle open came
    # out open, "victory" has it curled). Measured in README (Evaluation, the posture prior).
    mixture_for_hidden: bool = True
    hidden_modes: int = 2
    mixture_for_seen: bool = True  # seen fingers too, each given all the others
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
    # Free-running cameras (a frame set's cameras exposed at different instants): type2 scores
    # each camera at its own t_capture_ns, the world root moved to it by the root velocity (a
    # camera seeing the root moved by D over its dt is a camera moved by D^-1), and reports
    # the pose at the set's (reference camera's) stamp. MEASURED on type2-async (600 rendered
    # frames, seed 7, cam1 at 29.97 fps from a phase of 11.9 ms / of 27 ms; finger median rad,
    # worst-DOF RMSE rad, root position median mm):
    #   treated as simultaneous             0.0406 0.144 0.61 / 0.0429 0.136 0.39
    #   root moved, 2-sample velocity       0.0460 0.141 0.41 / 0.0436 0.191 0.33 (rotation too)
    #   root translation, 4-sample slope    0.0408 0.136 0.34 / 0.0423 0.142 0.33  <- kept
    #   + fingers shifted (linear slope)    0.0420 0.140 0.34 / 0.0424 0.141 0.33
    #   fingers shifted by eq 10 alone      0.0445 0.163 0.61
    # (synchronised type2 on the same motion: 0.0419 0.136 0.36). Moving the rotation too, or
    # a two-sample velocity, feeds the estimates' noise back through the moved cameras (with
    # 30 ms between cameras the two-sample version diverged on ideal features); the eq-10
    # finger prediction is too noisy over 1-16 ms. Cameras more than max_camera_dt_s from
    # the stamp are scored as simultaneous.
    per_camera_time: bool = True
    root_shift_rotation: bool = False
    root_velocity_samples: int = 4
    per_camera_fingers: bool = False  # the fingers too: shifted by their motion over dt
    finger_shift: str = "linear"  # the slope of the last 4 postures, or "eq10" (the damped prediction)
    max_camera_dt_s: float = 0.05
    # The observation model's occlusion-aware tip term (ObsModelConfig.occlusion_aware_tip);
    # None: on in type2, the model's own setting in single and type1. Measured on 600 rendered
    # frames (finger median / worst-DOF RMSE, rad; off -> on): type2 seed 7 0.0340 / 0.141 ->
    # 0.0342 / 0.112, seed 11 0.0408 / 0.337 -> 0.0404 / 0.327 (with 2 refinement rounds 0.0390 /
    # 0.346 -> 0.0376 / 0.227); type1 seed 7 0.0475 / 0.309 -> 0.0511 / 0.471 (each camera's
    # own root shows rings where the other camera's features are), phase1 and single 0.001 rad
    # worse medians. Cost: < 0.1 ms per frame set in the compiled kernel (1 ms with numpy's).
    occlusion_aware_tip: bool | None = None
    # Continuous fit of each finger to its rings' rays after the search (common/ring_fit.py);
    # None switches it off.
    ring_fit: RingFitConfig | None = field(default_factory=RingFitConfig)
    # The paper's start posture (the open hand) is the prediction of the tracker's first
    # frame set (after a loss nothing is known: the hand may come back in any posture). None:
    # with the branch tracks below (type1 on seed 11 measured 0.2548 -> 0.2743 rad worst-DOF
    # RMSE with it: its first choice tips later ones).
    start_prediction: bool | None = None
    # Branch tracks: besides the reported finger, its best hypothesis on another branch (a
    # joint differing by more than branch_separation_rad: more than a frame's motion and the
    # ring fit's corrections, so another solution on the ray, not a neighbour) is followed
    # with its own continuity; both are scored alike (fingertip, the per-finger prior,
    # nearness to their own last posture) and when the other branch has explained the recent
    # frames better (log-scores summed, decayed by branch_decay per frame set: about 5 frames'
    # memory) the finger moves to it. The marker's flip is chosen with the fingers too
    # (_root_by_fingers; root_corner_sigma_px: the corners' accuracy it assumes, that of the
    # root refinement). None: on in single mode (one camera cannot tell a finger's straight
    # and curled solutions on its ring's ray apart, nor a small marker's flip).
    branch_tracks: bool | None = None
    branch_separation_rad: float = 0.35
    branch_decay: float = 0.8
    root_corner_sigma_px: float = 0.3
    # Its rays' sampling step: it needs each root's best fingers, not their exact angles (4 mm:
    # the same phase1 figures on seeds 11, 13, 17 as 2 mm, for 15% less CPU per frame set).
    root_choice_ray_step_m: float = 0.004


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
    reference_changed: bool = False  # single/type1: frame_id differs from the previous reference


class Tracker:
    def __init__(self, hand: HandModel, model: ObservationModel, config: TrackerConfig | None = None,
                 ik: HandIK | None = None):
        self.config = config or TrackerConfig()
        occlusion = self.config.occlusion_aware_tip
        if occlusion is None:
            occlusion = True if self.config.mode == Mode.TYPE2 else model.config.occlusion_aware_tip
        if occlusion != model.config.occlusion_aware_tip:
            cfg = model.config.replace(occlusion_aware_tip=occlusion)
            model = ObservationModel(model.hand, cfg, model.prior, model.kernel)
        self.hand, self.model = hand, model
        self.ik = ik or HandIK.for_hypotheses(hand)
        self.fingers = PosturePredictor(dof=20)
        self._last_fingers = np.zeros((5, 4))  # the paper starts from the open hand
        self._started = False  # a first frame set has been tracked (start_prediction)
        self._root2frame: np.ndarray | None = None
        self._frame_id: str | None = None
        self._root2cam_prev: dict[str, np.ndarray] = {}
        self._t_marker_ns: int | None = None
        # Last two measured roots per frame ("world" or a camera id), for the root prior.
        self._root_history: dict[str, list[tuple[int, np.ndarray]]] = {}
        self._local_cams: dict[str, CameraModel] = {}
        # Seen fingers refined with the mixture (mixture_for_seen): index..little. The thumb's
        # ring leaves one direction free, which the prior chooses; the mixture's tight modes
        # chose it worse (exact features, seed 11: thumb IP RMSE 0.016 -> 0.020 rad).
        self._mix_seen = np.arange(5) > 0
        self._refine_offsets = np.concatenate([np.zeros((1, 4)), np.eye(4), -np.eye(4)])  # (9, 4)
        # single/type1 reference camera: sticky (see _reference); cam -> reference transforms
        # learned from frame sets where both saw the marker, so the root stays in its frame.
        self._ref_cam: str | None = None
        self._cam2ref: dict[str, np.ndarray] = {}
        self._cam2ref_samples: dict[str, list[np.ndarray]] = {}  # the last LINK_FRAMES links
        self.reference_changes = 0
        self._ring_fit = RingFit(hand, self.config.ring_fit) if self.config.ring_fit else None
        # Branch tracks (branch_tracks): each finger's other solution and how much better it
        # has explained the recent frames than the reported one (decayed log-score sum).
        self._alt_fingers: np.ndarray | None = None  # (5, 4), NaN rows: none
        self._alt_margin = np.zeros(5)
        self._peeked = None  # (t_ns, _forecast(t_ns)) of the root choice
        self.branch_swaps = 0
        branches = self.config.branch_tracks
        self._branches = self.config.mode == Mode.SINGLE if branches is None else branches
        start = self.config.start_prediction
        self._start_prediction = self._branches if start is None else start

    @property
    def reference_cam(self) -> str | None:
        """The camera whose frame single/type1 poses are reported in (None before the first)."""
        return self.config.reference_cam or self._ref_cam

    def forget_camera(self, cam_id: str) -> None:
        """Drop every per-camera state of `cam_id` (the service evicted it from its table)."""
        self._root_history.pop(cam_id, None)
        self._local_cams.pop(cam_id, None)
        self._root2cam_prev.pop(cam_id, None)
        self._cam2ref.pop(cam_id, None)
        self._cam2ref_samples.pop(cam_id, None)

    def _reference(self, cameras, candidates) -> tuple[str, bool]:
        """(reference camera, changed). It never changes while the hand is tracked or predicted;
        with no --reference-cam it may move to another camera once the hand is lost (no state
        to keep continuous) and the reference cannot give a root, counted and reported."""
        if self.config.reference_cam:
            return self.config.reference_cam, False
        cur = self._ref_cam
        linked = cur in candidates or any(c in self._cam2ref for c in candidates)
        if cur is not None and (self._root2frame is not None or linked or not candidates):
            return cur, False
        if not candidates:  # nothing measured yet: report in the first camera's frame, choose later
            return sorted(cameras)[0] if cameras else "", False
        new = sorted(candidates)[0]
        changed = cur is not None and new != cur
        if changed:
            self.reference_changes += 1
            self._cam2ref, self._cam2ref_samples = {}, {}
        self._ref_cam = new
        return new, changed

    def _learn_link(self, cam_id: str, cam2ref: np.ndarray) -> None:
        """Robust mean of a camera's cam -> reference transform over its last co-visible frame
        sets (the cameras are static): the medoid rotation, then the mean of the inliers. One
        frame's link carries both single-view marker poses' errors, flips included (measured:
        the plain mean drifted 2.5 deg off; the type1 root median was 0.7 deg, 0.24 with it)."""
        samples = self._cam2ref_samples.setdefault(cam_id, [])
        samples.append(cam2ref)
        del samples[:-LINK_FRAMES]
        T = np.stack(samples)  # (n, 4, 4)
        R = T[:, :3, :3]
        cos = (np.einsum("aji,bjk->abik", R, R).trace(axis1=2, axis2=3) - 1.0) / 2.0  # (n, n)
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        medoid = int(np.argmin(ang.sum(axis=1)))
        inl = ang[medoid] <= LINK_INLIER_RAD
        u, _, vt = np.linalg.svd(R[inl].sum(axis=0))
        link = np.eye(4)
        link[:3, :3] = u @ np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)))]) @ vt
        link[:3, 3] = np.median(T[inl, :3, 3], axis=0)
        self._cam2ref[cam_id] = link

    def _root_in_reference(self, ref: str, root2cam: dict[str, np.ndarray]) -> np.ndarray | None:
        """root2ref: measured by the reference, or through a learned cam -> reference transform."""
        if ref in root2cam:
            T = root2cam[ref]
            for c, Tc in root2cam.items():
                if c != ref:
                    self._learn_link(c, T @ np.linalg.inv(Tc))
            return T
        for c in sorted(root2cam):
            if c in self._cam2ref:
                return self._cam2ref[c] @ root2cam[c]
        return None

    def reset(self) -> None:
        self.fingers.clear()
        self._last_fingers = np.zeros((5, 4))
        self._root2frame, self._frame_id, self._t_marker_ns = None, None, None
        self._root2cam_prev = {}
        self._root_history = {}
        self._alt_fingers, self._alt_margin = None, np.zeros(5)

    def _remember_root(self, frame: str, t_ns: int, T: np.ndarray) -> None:
        hist = self._root_history.setdefault(frame, [])
        if hist and hist[-1][0] >= t_ns:
            hist.clear()
        hist.append((t_ns, T))
        del hist[:-4]  # the root prior uses the last two; per-camera time the slope of up to 4

    def _prior(self, frame: str, t_ns: int) -> RootPrior | None:
        pred = predict_root(self._root_history.get(frame, []), t_ns)
        if pred is None:
            return None
        return RootPrior(pred, self.config.root_prior_sigma_rad, self.config.root_prior_sigma_m)

    def _at_capture_times(self, t_ns: int, cameras: dict[str, CameraModel],
                          t_by_cam: dict[str, int]) -> dict[str, CameraModel]:
        """type2: each camera moved so the world root at `t_ns` appears to it as the root at
        its own capture time (constant velocity from the last two world roots)."""
        hist = self._root_history.get("world", [])
        if len(hist) < 2 or hist[-1][0] <= hist[-2][0]:
            return cameras
        (t0, T0), (t1, T1) = hist[-2], hist[-1]
        span = t1 - t0
        if span > 3 * self.config.max_camera_dt_s * 1e9:
            return cameras  # too old to give a velocity
        w = matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3])  # body-frame rotation over the span
        if not self.config.root_shift_rotation:
            w = np.zeros(3)
        v = T1[:3, 3] - T0[:3, 3]
        if self.config.root_velocity_samples > 2 and len(hist) >= 3:
            # Least-squares slope over the last few roots: the two-sample difference feeds the
            # estimates' noise back through the moved cameras.
            recent = hist[-self.config.root_velocity_samples:]
            ts = np.array([t for t, _ in recent], float)
            if ts[-1] - ts[0] <= 6 * self.config.max_camera_dt_s * 1e9:
                ps = np.stack([T[:3, 3] for _, T in recent])
                tc = ts - ts.mean()
                v = (tc[:, None] * (ps - ps.mean(axis=0))).sum(axis=0) / (tc @ tc) * span

        def root_at(t: int) -> np.ndarray:
            r = (t - t1) / span
            return make_transform(T1[:3, :3] @ rotvec_to_matrix(w * r), T1[:3, 3] + v * r)

        max_dt = self.config.max_camera_dt_s * 1e9
        ref_inv = None
        out = dict(cameras)
        for cid, t_c in t_by_cam.items():
            cam = cameras.get(cid)
            if cam is None or cam.cam2world is None or t_c == t_ns or abs(t_c - t_ns) > max_dt:
                continue
            if ref_inv is None:
                ref_inv = invert_transform(root_at(t_ns))
            motion = root_at(int(t_c)) @ ref_inv  # world root at t_ns -> at t_c
            moved = invert_transform(motion) @ cam.cam2world
            u, _, vt = np.linalg.svd(moved[:3, :3])  # re-orthonormalised: the product drifts ~1e-6
            moved[:3, :3] = u @ vt
            out[cid] = replace(cam, cam2world=moved)
        return out

    def _finger_shifts(self, t_ns: int, predicted: np.ndarray | None,
                       t_by_cam: dict[str, int] | None) -> dict[str, np.ndarray]:
        """(5, 4) predicted finger motion (eq 10) from `t_ns` to each camera's exposure."""
        if predicted is None or not t_by_cam or not len(self.fingers):
            return {}
        t_last = self.fingers.last()[0]
        max_dt = self.config.max_camera_dt_s * 1e9
        out = {}
        rate = None
        for cid, t_c in t_by_cam.items():
            if t_c == t_ns or t_c < t_last or abs(t_c - t_ns) > max_dt:
                continue
            if self.config.finger_shift == "linear":
                if rate is None:
                    rate = self._finger_rate()
                if rate is not None:
                    out[cid] = rate * ((t_c - t_ns) / 1e9)
                continue
            at_cam = self.fingers.forecast(int(t_c))
            if at_cam is not None:
                out[cid] = at_cam[0].reshape(5, 4) - predicted
        return out

    def _finger_rate(self) -> np.ndarray | None:
        """(5, 4) rad/s: least-squares slope through the last 4 estimated postures."""
        t_ns, p = self.fingers.samples()
        if len(t_ns) < 3:
            return None
        t_s = (t_ns[-4:] - t_ns[-1]) / 1e9
        p = p[-4:]
        tc = t_s - t_s.mean()
        return ((tc[:, None] * (p - p.mean(axis=0))).sum(axis=0) / (tc @ tc)).reshape(5, 4)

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
            cands = root_candidates(obs, cameras[cam_id], self.hand)
            cand = choose_candidate(cands, reference, self.config.ambiguity_ratio)
            if self._branches and obs.n_tips and len(cands) > 1:
                cand = self._root_by_fingers(t_ns, cands, cand, reference, obs, cameras[cam_id])
            if cand is None:
                continue
            T = cand.root2cam
            if prior is not None:
                T, _ = refine_root_world(T, {cam_id: obs}, {cam_id: self._local(cameras[cam_id])},
                                         self.hand, prior=prior)
            chosen[cam_id] = T
            self._remember_root(cam_id, t_ns, T)
        return chosen

    def _root_by_fingers(self, t_ns: int, cands: list, chosen, reference: np.ndarray | None,
                         obs: CameraObservation, cam: CameraModel):
        """branch_tracks: one camera's marker solutions (each marker's planar flip) chosen with
        the fingers: each candidate root's best finger hypotheses on the ring rays (the cheap
        terms: fingertip, prior, prediction), its corners' log-likelihood and its nearness to
        the predicted root (the root prior's sigma). A wrong root needs unnatural fingers to
        reach the rings; choosing by corner error and continuity alone kept a flipped root for
        tens of frames (measured on phase1, seeds 11, 13, 17: 124 / 114 / 42 frames more than
        10 deg off, 22 / 19 / 3 with the fingers)."""
        if chosen is not None and max(rotation_angle_rad(c.root2cam[:3, :3], chosen.root2cam[:3, :3])
                                      for c in cands) < self.config.root_prior_sigma_rad:
            return chosen  # the solutions are one root to the refinement (within its prior's sigma)
        rays = cam.pixels_to_rays(obs.tip_centers_px)
        prediction = self._or_start(self._forecast_peek(t_ns)[1])
        cfg = self.config
        scores = []
        for c in cands:
            bundle = ray_bundle(obs, rays, c.root2cam)
            hyps = FingerHypotheses.concat([
                ray_hypotheses(self.ik, [bundle], cfg.min_tip_prob, cfg.root_choice_ray_step_m),
                FingerHypotheses.from_postures(self._last_fingers, SOURCE_LAST)])
            ev = [CameraEvidence(cam, c.root2cam, obs)]  # no images: the cheap terms only
            total, _ = self.model.score(hyps.finger, hyps.angles_rad, ev, prediction, image_terms=False)
            best = best_per_finger(hyps.finger, total)
            ang = 0.0 if reference is None else float(
                rotation_angle_rad(c.root2cam[:3, :3], reference[:3, :3]))
            scores.append(float(np.sum(total[best[best >= 0]]))
                          - 0.5 * (ang / self.config.root_prior_sigma_rad) ** 2
                          - 0.5 * 4 * (c.err_px / self.config.root_corner_sigma_px) ** 2)
        return cands[int(np.argmax(scores))]

    def _or_start(self, prediction: Prediction | None) -> Prediction | None:
        """`prediction`, or before the first frame set (start_prediction) the paper's start
        posture, the open hand."""
        if prediction is None and self._start_prediction and not self._started:
            return Prediction(self._last_fingers[None], np.zeros(1))
        return prediction

    def _forecast_peek(self, t_ns: int):
        """_forecast without touching the history (a root choice before the fingers); the
        step's own _forecast of this t_ns reuses it."""
        if not len(self.fingers) or self.fingers.last()[0] >= t_ns:
            return None, None
        self._peeked = (t_ns, self._forecast(t_ns))
        return self._peeked[1]

    def _root_type2(self, t_ns, observations, cameras) -> np.ndarray | None:
        cands = root_candidates_all(observations, cameras, self.hand)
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
            T, _ = refine_root_world(T, observations, cameras, self.hand, prior=prior, corners=rows)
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
        then pulled a right one to the depth-ambiguous curled solution). With a prior mixture
        (TrackerConfig.mixture_for_hidden / _for_seen) the unseen fingers are scored with the
        mixture given the seen ones and try its heaviest modes, seen index..little with the
        mixture given the other four."""
        angles = best.copy()
        lim = self.hand.limits_rad
        prior = self.model.prior
        scored = 0
        coupled = self.config.coupled_prior and prior is not None and prior.has_joint
        have_mix = coupled and prior.mixture is not None
        mixture = have_mix and self.config.mixture_for_hidden and bool(unseen.any())
        each = have_mix and self.config.mixture_for_seen
        for step in self.config.refine_steps_rad[: self.config.refine_rounds]:
            cond = prior.conditional(angles) if coupled else None
            cand = angles[:, None, :] + step * self._refine_offsets[None]  # (5, 9, 4)
            if cond is not None:  # the conditional mean for unseen fingers (seen: the current angles)
                jump = np.where(unseen[:, None], cond.mean_rad, angles)
                cand = np.concatenate([cand, jump[:, None]], axis=1)
            if mixture:  # and the mixture's heaviest components' conditional means
                mix = prior.conditional_mixture(angles, ~unseen)
                modes = np.where(unseen[:, None, None], mix.modes(self.config.hidden_modes), angles[:, None])
                cand = np.concatenate([cand, modes], axis=1)
            cand = np.clip(cand, lim[:, None, :, 0], lim[:, None, :, 1])
            n = cand.shape[1]
            scored += 5 * n
            finger = np.repeat(np.arange(5), n)
            total, terms = self.model.score(finger, cand.reshape(-1, 4), evidence, prediction, prior=cond)
            if mixture or each:  # the mixture's term in place of the Gaussian's
                use = (unseen & mixture) | (each & self._mix_seen & ~unseen)
                if each:
                    mix_e = prior.conditional_mixture_each(angles)
                    mix = mix.where(unseen, mix_e) if mixture else mix_e
                rows = np.flatnonzero(use[finger])
                total[rows] += self.model.config.weight_prior * (
                    mix.log_prob(finger[rows], cand.reshape(-1, 4)[rows]) - terms["prior"][rows])
            total = total.reshape(5, n)
            pick = np.argmax(total, axis=1)
            angles = cand[np.arange(5), pick]
            score = total[np.arange(5), pick]
        return angles, score, scored

    def _follow_branches(self, t_ns: int, fingers: np.ndarray, hyps: FingerHypotheses,
                         evidence, started: bool) -> np.ndarray:
        """branch_tracks: score this frame's fingers (5, 4) and each finger's best ray hypothesis
        on another branch alike, update the other branch's margin, and move a finger to its
        other branch once that has explained the recent frames better. Returns the fingers."""
        cfg = self.config
        # The per-finger prior (the paper's canonical one): the joint prior conditioned on the
        # other fingers is too sure of them (conditional sigmas 0.02-0.23 rad) to judge a finger
        # that moves alone (measured on validation seeds 11, 13, 17: worst-DOF RMSE 0.44-0.63 rad
        # with it, 0.26-0.29 with the per-finger prior, before the root choice below).
        prior = self.model.prior
        last = self.fingers.last()
        mcfg = self.model.config
        sigma = mcfg.prediction_sigma_rad + mcfg.prediction_sigma_rate_rad_per_s * (
            (t_ns - last[0]) / 1e9 if last is not None else 0.0)
        start = last is None and not started

        def continuity(angles, anchor):  # nearness to the branch's own last posture (eq 10, order 0)
            if last is None and not start:
                return np.zeros(len(angles))
            return -0.5 * np.sum((angles - anchor) ** 2, axis=-1) / sigma**2

        own, _ = self.model.score(np.arange(5), fingers, evidence, None, prior=prior)
        own = own + mcfg.weight_prediction * continuity(fingers, self._last_fingers)
        far = (hyps.source == SOURCE_RAY) & (
            np.max(np.abs(hyps.angles_rad - fingers[hyps.finger]), axis=1) > cfg.branch_separation_rad)
        idx = np.flatnonzero(far)
        alt_prev = self._alt_fingers if self._alt_fingers is not None else np.full((5, 4), np.nan)
        born = np.isnan(alt_prev[:, 0])
        alt = np.full((5, 4), np.nan)
        margin = np.zeros(5)
        if len(idx):
            f = hyps.finger[idx]
            a = hyps.angles_rad[idx]
            score, _ = self.model.score(f, a, evidence, None, prior=prior)
            # A new other branch has no history: it is charged the reported finger's continuity
            # (on the first frame set both are charged theirs from the start posture).
            if start:
                cont = continuity(a, self._last_fingers[f])
            else:
                cont = np.where(born[f], continuity(fingers, self._last_fingers)[f],
                                continuity(a, np.where(born[f, None], a, alt_prev[f])))
            score = score + mcfg.weight_prediction * cont
            pick = best_per_finger(f, score)
            has = pick >= 0
            alt[has] = a[pick[has]]
            d = np.where(has, score[np.maximum(pick, 0)] - own, 0.0)
            margin = np.where(has, np.where(born, 0.0, cfg.branch_decay * self._alt_margin) + d, 0.0)
        swap = margin > 0.0
        if swap.any():
            old = fingers.copy()
            fingers = np.where(swap[:, None], alt, fingers)
            alt = np.where(swap[:, None], old, alt)
            margin = np.where(swap, -margin, margin)
            # The moved finger's history is its new branch (the eq-10 prediction follows it).
            t_hist, p_hist = self.fingers.samples()
            if len(t_hist):
                p_hist = p_hist.reshape(-1, 5, 4)
                p_hist[:, swap] = fingers[swap]
                self.fingers.clear()
                for t_h, p_h in zip(t_hist.tolist(), p_hist.reshape(-1, 20), strict=True):
                    self.fingers.push(t_h, p_h)
        self.branch_swaps += int(swap.sum())
        self._alt_fingers, self._alt_margin = alt, margin
        return fingers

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
            if self.config.mixture_for_seen and prior.mixture is not None:
                # the heaviest component of each finger's mixture given the others
                mix = prior.conditional_mixture_each(fingers)
                top = np.argmax(mix.log_weight, axis=1)
                cond = prior.conditional(fingers)
                seen = self._mix_seen[:, None]
                mean = np.where(seen, mix.mean_rad[np.arange(5), top], cond.mean_rad)
                precision = np.where(seen[..., None], mix.precision[np.arange(5), top], cond.precision)
                return self._ring_fit.fit(fingers, rays, mean, precision, self.model.config.weight_prior,
                                          targets)[0]
            prior = prior.conditional(fingers)
        return self._ring_fit.fit(fingers, rays, prior.mean_rad, prior.precision,
                                  self.model.config.weight_prior, targets)[0]

    def step(self, t_ns: int, observations: dict[str, CameraObservation],
             cameras: dict[str, CameraModel], t_capture_ns_by_cam: dict[str, int] | None = None,
             route_tips=None) -> TrackResult:
        """One frame set at `t_ns` (the reference camera's stamp; the pose is reported there).
        `t_capture_ns_by_cam`: each camera's own stamp, when the cameras run free.
        `route_tips(observations, root2cam, cameras) -> observations`: a multi-hand rig keeps
        this hand's fingertip candidates once its root is known (services/fusion/hands.py); its
        `tip_rays` attribute, if any, holds the kept candidates' rays per camera after the call."""
        cfg = self.config
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        observations = {k: v for k, v in observations.items() if k in cameras}
        mode = cfg.mode
        if mode == Mode.TYPE2 and cfg.per_camera_time and t_capture_ns_by_cam:
            cameras = self._at_capture_times(t_ns, cameras, t_capture_ns_by_cam)
        ref_cam, ref_changed = self._reference(cameras, cameras) if mode == Mode.SINGLE else (None, False)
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
            if mode == Mode.TYPE1:
                ref_cam, ref_changed = self._reference(cameras, root2cam)
            frame_id = ref_cam
            root2frame = self._root_in_reference(ref_cam, root2cam)
        timings["root_ms"] = (time.perf_counter() - t0) * 1e3
        status = Status.TRACKING
        if root2frame is None:
            lost_for_s = None if self._t_marker_ns is None else (t_ns - self._t_marker_ns) / 1e9
            if lost_for_s is None or lost_for_s > cfg.max_predict_s or self._root2frame is None:
                self.reset()
                pose = np.zeros(N_DOF)
                timings["total_ms"] = (time.perf_counter() - t0) * 1e3
                return TrackResult(t_ns, pose, frame_id, Status.LOST, tuple(sorted(observations)), 0,
                                   float("nan"), timings, reference_changed=ref_changed)
            status = Status.PREDICTED
            root2frame, frame_id = self._root2frame, self._frame_id
            if mode == Mode.TYPE2:
                root2cam = {cid: cam.world2cam @ root2frame for cid, cam in cameras.items()}
            else:
                root2cam = dict(self._root2cam_prev)
        else:
            self._t_marker_ns = t_ns
        if route_tips is not None:
            observations = route_tips(observations, root2cam, cameras)
        # the routed candidates' rays per camera, if the router has them (computed once for all hands)
        rays = getattr(route_tips, "tip_rays", None) or {}
        # 2. Finger hypotheses from every camera that has a root pose.
        t1 = time.perf_counter()
        seen = [cid for cid in sorted(root2cam) if cid in observations and observations[cid].n_tips]
        bundles = [ray_bundle(observations[c], rays[c] if c in rays else
                              cameras[c].pixels_to_rays(observations[c].tip_centers_px), root2cam[c])
                   for c in seen]
        extra = triangulated_targets(bundles) if mode == Mode.TYPE2 and len(bundles) >= 2 else None
        parts = [ray_hypotheses(self.ik, bundles, cfg.min_tip_prob, cfg.ray_step_m, extra)]
        peeked, self._peeked = self._peeked, None
        same = peeked is not None and peeked[0] == t_ns
        predicted, prediction = peeked[1] if same else self._forecast(t_ns)
        started = self._started or not self._start_prediction
        prediction = self._or_start(prediction)
        self._started = True
        if predicted is not None:
            parts.append(FingerHypotheses.from_postures(self.hand.clip_fingers(predicted), SOURCE_PREDICTED))
        parts.append(FingerHypotheses.from_postures(self._last_fingers, SOURCE_LAST))
        hyps = FingerHypotheses.concat(parts)
        timings["hypotheses_ms"] = (time.perf_counter() - t1) * 1e3
        # 3. Score every hypothesis on every camera, fingers independently.
        t2 = time.perf_counter()
        shifts = self._finger_shifts(t_ns, predicted, t_capture_ns_by_cam) if cfg.per_camera_fingers else {}
        evidence = [CameraEvidence.build(cameras[cid], root2cam[cid], observations[cid], shifts.get(cid))
                    for cid in sorted(root2cam) if cid in observations]
        points = self.model.finger_points(hyps.finger, hyps.angles_rad)
        if cfg.prune_per_finger and len(hyps) > 5 * cfg.prune_per_finger:
            # Cheap terms first (end effector, prediction, prior); image terms on the best few.
            rough, _ = self.model.score(hyps.finger, hyps.angles_rad, evidence, prediction,
                                        points_root=points, image_terms=False)
            keep = top_per_group(hyps.finger, rough, cfg.prune_per_finger)
            if self._branches and self._alt_fingers is not None:  # the other branch's neighbours stay
                near = -np.max(np.abs(hyps.angles_rad - self._alt_fingers[hyps.finger]), axis=1)
                near = np.where(np.isnan(near) | (hyps.source != SOURCE_RAY), -np.inf, near)
                keep = np.union1d(keep, top_per_group(hyps.finger, near, 4))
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
            unseen &= ~(observations[cid].tip_probs >= cfg.min_tip_prob).any(axis=0)
        fingers, finger_scores, n_refined = self._refine(fingers, finger_scores, evidence, prediction, unseen)
        t4 = time.perf_counter()
        if self._ring_fit is not None and bundles:
            fingers = self._fit_rings(fingers, bundles, [cameras[c].fx for c in seen], extra)
        timings["refine_ms"] = (t4 - t3) * 1e3
        timings["ring_fit_ms"] = (time.perf_counter() - t4) * 1e3
        if self._branches:
            fingers = self._follow_branches(t_ns, fingers, hyps, evidence, started)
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
                           float(np.sum(finger_scores)), timings, root2cam, ref_changed)


__all__ = ["Mode", "Status", "Tracker", "TrackerConfig", "TrackResult"]
