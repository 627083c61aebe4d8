"""The fusion tracker (paper III-A-3..III-C) on short generated sequences with ideal features:
type2, single and type1 modes, the marker-loss statuses and recovery."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.geometry import pose_to_transform
from common.hand_model import HandModel, load_hand_model
from common.metrics import finger_dof_errors, pose_in_frame, root_errors
from common.obs_model import ObservationModel, load_default_prior
from common.observation import CameraObservation, ideal_observation
from common.rig import default_sim_rig_path, load_rig
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig, TrackResult
from sim.motion import GloveMotion, segment_start_ns

T0_NS = 1_800_000_000_000_000_000
FRAME_NS = 33_333_333
N_FRAMES = 60  # open hold (0.8 s), the transition to the next posture (0.7 s), part of its hold
SEED = 4  # both sim cameras see the dorsal marker on every frame of this sequence (checked below)
HAND = load_hand_model()


@dataclasses.dataclass
class Seq:
    t_ns: np.ndarray
    poses_world: np.ndarray
    obs: dict[str, list[CameraObservation]]


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HAND


@pytest.fixture(scope="module")
def rig():
    return load_rig(default_sim_rig_path())


@pytest.fixture(scope="module")
def model(hand) -> ObservationModel:
    return ObservationModel(hand, prior=load_default_prior())


@pytest.fixture(scope="module")
def seq(hand, rig) -> Seq:
    motion = GloveMotion(hand, seed=SEED)
    t0 = segment_start_ns(motion, "open", T0_NS)
    t = t0 + FRAME_NS * np.arange(N_FRAMES, dtype=np.int64)
    poses = motion.pose(t)
    rng = np.random.default_rng([SEED, 99])
    obs = {cid: [ideal_observation(p, cam, hand, int(x), 0.3, rng) for x, p in zip(t, poses, strict=True)]
           for cid, cam in rig.cameras.items()}
    return Seq(t, poses, obs)


def run(hand, model, seq, cams, mode, obs=None, frames: int = N_FRAMES, **cfg) -> list[TrackResult]:
    obs = obs or seq.obs
    tracker = Tracker(hand, model, TrackerConfig(mode=mode, reference_cam="cam0", **cfg))
    return [tracker.step(int(seq.t_ns[k]), {c: obs[c][k] for c in cams}, cams) for k in range(frames)]


def errors(results, seq, rig, frames=None):
    """Finger and root error figures of `results` against the truth in each result's frame."""
    frames = range(len(results)) if frames is None else frames
    est, ref = [], []
    for k in frames:
        r = results[k]
        truth = seq.poses_world[k][None]
        if r.frame_id != "world":
            truth = pose_in_frame(truth, rig.cameras[r.frame_id].world2cam)
        est.append(r.pose)
        ref.append(truth[0])
    est, ref = np.array(est), np.array(ref)
    return finger_dof_errors(est, ref, HAND) | root_errors(est, ref)


@pytest.fixture(scope="module")
def type2(hand, model, seq, rig) -> list[TrackResult]:
    return run(hand, model, seq, dict(rig.cameras), Mode.TYPE2)


@pytest.fixture(scope="module")
def single(hand, model, seq, rig) -> list[TrackResult]:
    return run(hand, model, seq, {"cam0": rig.cameras["cam0"]}, Mode.SINGLE)


def test_sequence_is_what_the_tests_assume(hand, seq):
    motion = GloveMotion(hand, seed=SEED)
    assert motion.posture_name(int(seq.t_ns[0])) == "open"
    assert motion.posture_name(int(seq.t_ns[-1])) != "open"  # the fingers do move
    assert np.ptp(seq.poses_world[:, 6:], axis=0).max() > 0.5
    for obs in seq.obs.values():
        assert all(0 in o.markers and o.n_tips == 5 for o in obs)


def test_type2_tracks_both_cameras(type2, seq, rig):
    assert all(r.status == Status.TRACKING for r in type2)
    assert all(r.frame_id == "world" for r in type2)
    assert all(r.cameras_used == ("cam0", "cam1") for r in type2)
    e = errors(type2, seq, rig)
    assert e["finger_dof_median_abs_rad"] < 0.06
    assert e["root_rot_median_deg"] < 3.0
    assert e["root_pos_median_mm"] < 5.0
    # Also while the fingers move (the transition and the next hold), not only on the open hand.
    assert errors(type2, seq, rig, range(30, N_FRAMES))["finger_dof_median_abs_rad"] < 0.06


def test_track_result_bookkeeping(type2, seq):
    for k, r in enumerate(type2):
        assert r.t_capture_ns == int(seq.t_ns[k])
        assert r.pose.shape == (26,) and np.all(np.isfinite(r.pose))
        assert r.hypotheses > 0
        assert np.isfinite(r.log_score)
        assert {"total_ms", "root_ms", "hypotheses_ms", "score_ms", "refine_ms"} <= set(r.timings_ms)
        assert r.timings_ms["total_ms"] >= r.timings_ms["score_ms"] >= 0.0
        assert set(r.root2cam) == {"cam0", "cam1"}
    # The reported root and the per-camera roots agree with the rig.
    rig = load_rig(default_sim_rig_path())
    r = type2[-1]
    root2world = pose_to_transform(r.pose[3:6], r.pose[0:3])
    for cid, cam in rig.cameras.items():
        assert np.allclose(r.root2cam[cid], cam.world2cam @ root2world, atol=1e-9)


def test_single_mode_reports_in_the_camera_frame(hand, model, seq, rig, single):
    res = single
    assert all(r.status == Status.TRACKING for r in res)
    assert all(r.frame_id == "cam0" and r.cameras_used == ("cam0",) for r in res)
    e = errors(res, seq, rig)
    assert e["root_rot_median_deg"] < 3.0
    assert e["root_pos_median_mm"] < 10.0  # one small marker: depth is the weak direction
    assert e["finger_dof_median_abs_rad"] < 0.06
    # Compared with the world-frame truth it is far off: the pose really is in cam0's frame.
    est = np.array([r.pose for r in res])
    assert np.median(np.linalg.norm(est[:, 0:3] - seq.poses_world[:, 0:3], axis=1)) > 0.3
    assert np.median(est[:, 2]) == pytest.approx(0.67, abs=0.1)  # the hand is ~0.67 m in front
    # In single mode other cameras' observations are ignored.
    both = run(hand, model, seq, dict(rig.cameras), Mode.SINGLE, frames=10)
    assert all(r.cameras_used == ("cam0",) and r.frame_id == "cam0" for r in both)
    assert np.allclose(np.array([r.pose for r in both]), est[:10])


def without_markers(obs: CameraObservation) -> CameraObservation:
    return dataclasses.replace(obs, markers={})


def test_marker_loss_predicts_then_loses_then_recovers(hand, model, seq, rig):
    drop = range(30, 45)  # 15 frames = 0.5 s without any marker
    obs = {cid: [without_markers(o) if k in drop else o for k, o in enumerate(lst)]
           for cid, lst in seq.obs.items()}
    max_predict_s = 0.2
    res = run(hand, model, seq, dict(rig.cameras), Mode.TYPE2, obs=obs, max_predict_s=max_predict_s)
    status = [r.status for r in res]
    last_seen = drop[0] - 1
    for k in drop:
        gap_s = (seq.t_ns[k] - seq.t_ns[last_seen]) / 1e9
        expected = Status.PREDICTED if gap_s <= max_predict_s + 1e-9 else Status.LOST
        assert status[k] == expected, (k, gap_s, status[k])
    assert status.count(Status.PREDICTED) == 6 and status.count(Status.LOST) == 9
    assert all(s == Status.TRACKING for k, s in enumerate(status) if k not in drop)
    # While predicted: the last root, fingers still from the rays; lost: nothing.
    for k in drop:
        r = res[k]
        if r.status == Status.PREDICTED:
            assert r.frame_id == "world" and r.hypotheses > 0
            assert np.allclose(r.pose[0:6], res[last_seen].pose[0:6])
        else:
            assert r.hypotheses == 0 and np.all(r.pose == 0) and "total_ms" in r.timings_ms
    # Recovery: tracking again, and accurately, once the markers are back.
    e = errors(res, seq, rig, range(drop[-1] + 3, N_FRAMES))
    assert e["finger_dof_median_abs_rad"] < 0.06
    assert e["root_rot_median_deg"] < 3.0 and e["root_pos_median_mm"] < 5.0


def test_marker_loss_shorter_than_max_predict_is_only_predicted(hand, model, seq, rig):
    drop = range(20, 26)
    obs = {cid: [without_markers(o) if k in drop else o for k, o in enumerate(lst)]
           for cid, lst in seq.obs.items()}
    res = run(hand, model, seq, dict(rig.cameras), Mode.TYPE2, obs=obs, frames=30)  # default 0.5 s
    assert [r.status for r in res[20:26]] == [Status.PREDICTED] * 6
    assert all(r.status == Status.TRACKING for r in res[:20] + res[26:])


def test_no_markers_from_the_start_is_lost(hand, model, seq, rig):
    tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
    cams = dict(rig.cameras)
    r = tracker.step(int(seq.t_ns[0]), {c: without_markers(seq.obs[c][0]) for c in cams}, cams)
    assert r.status == Status.LOST and r.hypotheses == 0


def without_tips(obs: CameraObservation) -> CameraObservation:
    return dataclasses.replace(obs, tip_centers_px=np.zeros((0, 2)), tip_probs=np.zeros((0, 5)),
                               tip_areas_px=np.zeros(0))


def test_type1_reports_in_the_reference_camera_and_uses_both_cameras(hand, model, seq, rig, single):
    cams = dict(rig.cameras)
    res = run(hand, model, seq, cams, Mode.TYPE1)
    assert all(r.status == Status.TRACKING for r in res)
    assert all(r.frame_id == "cam0" and r.cameras_used == ("cam0", "cam1") for r in res)
    assert all(set(r.root2cam) == {"cam0", "cam1"} for r in res)
    e = errors(res, seq, rig)
    assert e["finger_dof_median_abs_rad"] < 0.06
    assert e["root_rot_median_deg"] < 3.0 and e["root_pos_median_mm"] < 10.0
    # The root pose is cam0's own: type1 does not use the extrinsics (single mode's root as
    # type1 chooses it, by corners and continuity: without single mode's branch tracks).
    single_own = run(hand, model, seq, {"cam0": rig.cameras["cam0"]}, Mode.SINGLE, branch_tracks=False)
    assert np.allclose(np.array([r.pose[0:6] for r in res]), np.array([r.pose[0:6] for r in single_own]))
    # cam0 sees no fingertip at all: the fingers come from cam1's features alone.
    blind0 = {"cam0": [without_tips(o) for o in seq.obs["cam0"]], "cam1": seq.obs["cam1"]}
    res_b = run(hand, model, seq, cams, Mode.TYPE1, obs=blind0)
    single_b = run(hand, model, seq, {"cam0": rig.cameras["cam0"]}, Mode.SINGLE, obs=blind0)
    moving = range(30, N_FRAMES)
    e_type1 = errors(res_b, seq, rig, moving)["finger_dof_median_abs_rad"]
    e_single = errors(single_b, seq, rig, moving)["finger_dof_median_abs_rad"]
    assert all(r.frame_id == "cam0" for r in res_b)
    assert e_type1 < 0.1  # measured 0.080 rad (one view's depth along cam1's rays)
    assert e_type1 < 0.6 * e_single  # measured 0.187 rad: cam0 alone keeps the last posture


def test_type1_reference_camera_option(hand, model, seq, rig):
    cams = dict(rig.cameras)
    tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE1, reference_cam="cam1"))
    r = None
    for k in range(5):
        r = tracker.step(int(seq.t_ns[k]), {c: seq.obs[c][k] for c in cams}, cams)
    assert r.frame_id == "cam1"
    truth = pose_in_frame(seq.poses_world[4][None], rig.cameras["cam1"].world2cam)[0]
    assert np.linalg.norm(r.pose[0:3] - truth[0:3]) < 0.01


def _without_finger(obs: CameraObservation, finger: int) -> CameraObservation:
    keep = np.argmax(obs.tip_probs, axis=1) != finger
    return dataclasses.replace(obs, tip_centers_px=obs.tip_centers_px[keep], tip_probs=obs.tip_probs[keep],
                               tip_areas_px=obs.tip_areas_px[keep])


def test_a_finger_no_camera_sees_follows_the_others_through_the_joint_prior(hand, model, seq, rig):
    # The sequence goes from the open hand to "victory": the ring finger curls with the little
    # finger while no camera sees its ring marker.
    ring = 3
    assert GloveMotion(hand, seed=SEED).posture_name(int(seq.t_ns[-1])) == "victory"
    assert model.prior.has_joint
    obs = {c: [_without_finger(o, ring) for o in seq.obs[c]] for c in seq.obs}

    def ring_error(**cfg):
        e = errors(run(hand, model, seq, dict(rig.cameras), Mode.TYPE2, obs=obs, **cfg), seq, rig,
                   range(30, N_FRAMES))
        return np.median([v["median_abs_rad"] for k, v in e["per_dof"].items() if k.startswith("ring")])

    coupled, alone = ring_error(), ring_error(coupled_prior=False)
    assert coupled < 0.4
    assert coupled < 0.5 * alone  # alone, the hidden finger stays open (the last posture)


def test_a_hidden_finger_takes_the_posture_the_seen_fingers_make_through_the_mixture(hand, model, seq, rig):
    # "victory": index and middle open, ring and little curled. The joint Gaussian's conditional
    # mean of the hidden ring given the others averages the postures they are seen in; the
    # prior's mixture (version 3 file) picks the posture they make.
    ring = 3
    assert model.prior.mixture is not None
    obs = {c: [_without_finger(o, ring) for o in seq.obs[c]] for c in seq.obs}
    held = range(N_FRAMES - 10, N_FRAMES)  # the last frames: "victory" held

    def ring_error(**cfg):
        res = run(hand, model, seq, dict(rig.cameras), Mode.TYPE2, obs=obs, **cfg)
        est = np.array([res[k].pose[6 + 4 * ring:10 + 4 * ring] for k in held])
        return float(np.max(np.abs(est - seq.poses_world[list(held), 6 + 4 * ring:10 + 4 * ring])))

    mixture, gaussian = ring_error(), ring_error(mixture_for_hidden=False, mixture_for_seen=False)
    assert mixture < 0.1  # measured 0.031 rad
    assert mixture < 0.5 * gaussian  # measured 0.506 rad: the Gaussian's conditional mean is half open
