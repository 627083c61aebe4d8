"""One camera, ideal features (the paper's Phase 1): a finger curling into a fist is followed
on its curled branch, and the palm marker's flip is chosen with the fingers (TrackerConfig.
branch_tracks, on in single mode)."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import rotation_angle_rad, rotvec_to_matrix
from common.hand_model import load_hand_model
from common.metrics import pose_in_frame
from common.obs_model import ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from sim.motion import GloveMotion, segment_start_ns

SEED = 11  # a validation motion seed: open hand, then a fist the little finger curls into late
FRAMES = 60
T0_NS = 1_800_000_000_000_000_000
LITTLE_PIP = 6 + 18  # pose index


@pytest.fixture(scope="module")
def tracked():
    hand = load_hand_model()
    cam = load_rig(default_sim_rig_path()).cameras["cam0"]
    motion = GloveMotion(hand, seed=SEED)
    t = segment_start_ns(motion, "open", T0_NS) + 33_333_333 * np.arange(FRAMES, dtype=np.int64)
    poses = motion.pose(t)
    rng = np.random.default_rng([SEED, 99])  # the evaluation's phase1 features (0.3 px noise)
    tracker = Tracker(hand, ObservationModel(hand, prior=load_default_prior()),
                      TrackerConfig(mode=Mode.SINGLE, reference_cam="cam0"))
    est = []
    for k in range(FRAMES):
        res = tracker.step(int(t[k]), {"cam0": ideal_observation(poses[k], cam, hand, int(t[k]), 0.3, rng)},
                           {"cam0": cam})
        assert res.status == Status.TRACKING
        est.append(res.pose)
    truth = pose_in_frame(poses, cam.world2cam)
    return np.array(est), truth, tracker


def test_the_little_finger_curls_into_the_fist_on_its_curled_branch(tracked):
    est, truth, tracker = tracked
    assert truth[30, LITTLE_PIP] < 0.3 and truth[45:, LITTLE_PIP].min() > 1.4  # it does curl
    # Before the branch tracks it stayed straight (0.0 rad) through the fist, 1.45 rad off.
    assert np.abs(est[45:, LITTLE_PIP] - truth[45:, LITTLE_PIP]).max() < 0.15
    assert np.abs(est[40:, 6:] - truth[40:, 6:]).max() < 0.25  # every finger DOF
    assert tracker.branch_swaps >= 1  # it got there by moving to the other branch


def test_the_marker_flip_is_chosen_with_the_fingers(tracked):
    est, truth, _ = tracked
    err_deg = np.degrees([rotation_angle_rad(rotvec_to_matrix(e[3:6]), rotvec_to_matrix(r[3:6]))
                          for e, r in zip(est, truth, strict=True)])
    assert err_deg.max() < 10.0  # by corner error and continuity alone: 51 deg at frame 45


def test_branch_tracks_default_only_in_single_mode():
    hand = load_hand_model()
    model = ObservationModel(hand, prior=load_default_prior())
    assert Tracker(hand, model, TrackerConfig(mode=Mode.SINGLE))._branches
    assert not Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))._branches
    assert not Tracker(hand, model, TrackerConfig(mode=Mode.TYPE1))._branches
    assert not Tracker(hand, model, TrackerConfig(mode=Mode.SINGLE, branch_tracks=False))._branches
