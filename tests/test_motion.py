"""The simulated glove motion (common/motion.py): a deterministic function of (seed, time)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from common.geometry import rotation_angle_rad, rotvec_to_matrix
from common.hand_model import HandModel, load_hand_model
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from sim.motion import POSTURES, GloveMotion, MotionConfig, frame_time_ns, segment_start_ns

T0_NS = 1_800_000_000_000_000_000
FPS = 30.0
FRAME_NS = int(round(1e9 / FPS))


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def minutes_of_frames() -> np.ndarray:
    """Three minutes at 30 fps, crossing many segment and shuffle-cycle boundaries."""
    return T0_NS + FRAME_NS * np.arange(int(180 * FPS), dtype=np.int64)


def test_same_seed_and_time_give_identical_poses(hand, minutes_of_frames):
    t = minutes_of_frames[::7]
    a = GloveMotion(hand, seed=5).pose(t)
    b = GloveMotion(hand, seed=5).pose(t)
    assert a.shape == (len(t), 26)
    assert np.array_equal(a, b)


def test_no_hidden_state_call_order_and_batching_do_not_matter(hand, minutes_of_frames):
    t = minutes_of_frames[::97]
    fresh = GloveMotion(hand, seed=5).pose(t)
    used = GloveMotion(hand, seed=5)
    used.pose(minutes_of_frames[::-13])  # evaluate other instants first, in another order
    one_by_one = np.stack([used.pose(int(x)) for x in t[::-1]])[::-1]
    assert np.array_equal(used.pose(t), fresh)
    assert np.allclose(one_by_one, fresh, rtol=0, atol=1e-12)


def test_another_process_computes_the_same_pose(hand):
    """What a second machine's agent does: a fresh interpreter (another hash seed) agrees bit for bit."""
    t = T0_NS + 123_456_789_012
    code = ("import numpy as np\n"
            "from common.hand_model import load_hand_model\n"
            "from sim.motion import GloveMotion\n"
            f"print(GloveMotion(load_hand_model(), seed=9).pose({t}).tobytes().hex())\n")
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), env=env,
                         timeout=60)
    theirs = np.frombuffer(bytes.fromhex(out.stdout.strip()), dtype=float)
    assert np.array_equal(theirs, GloveMotion(hand, seed=9).pose(t))


def test_different_seeds_differ(hand, minutes_of_frames):
    t = minutes_of_frames[::11]
    a = GloveMotion(hand, seed=1).pose(t)
    b = GloveMotion(hand, seed=2).pose(t)
    # Root motion phases differ everywhere; the posture order differs somewhere.
    assert np.median(np.linalg.norm(a[:, 0:3] - b[:, 0:3], axis=1)) > 0.01
    assert np.mean(np.any(np.abs(a[:, 6:] - b[:, 6:]) > 0.1, axis=1)) > 0.3


def test_poses_stay_within_joint_limits(hand, minutes_of_frames):
    lim = hand.dof_limits_rad
    for seed in (0, 3, 1000):
        fingers = GloveMotion(hand, seed=seed).pose(minutes_of_frames)[:, 6:]
        assert np.all(fingers >= lim[:, 0]) and np.all(fingers <= lim[:, 1])
        assert np.all(hand.within_limits(fingers.reshape(-1, 5, 4), tol_rad=0.0))


def test_motion_is_smooth_at_30fps(hand, minutes_of_frames):
    cfg = MotionConfig()
    p = GloveMotion(hand, seed=4).pose(minutes_of_frames)
    # Fingers: the steepest cosine transition of the library (1.5 rad in transition_s) plus the wobble.
    steps = np.abs(np.diff(p[:, 6:], axis=0))
    biggest_jump = np.max(np.ptp(np.stack(list(POSTURES.values())), axis=0))
    bound = (np.pi / 2 * biggest_jump / cfg.transition_s + 2 * np.pi * 0.31 * cfg.coupling_noise_rad) / FPS
    assert steps.max() <= bound + 1e-9
    assert steps.max() < 0.12  # rad per frame
    # Root: sway and turn are slow sines.
    trans_mm = 1000 * np.linalg.norm(np.diff(p[:, 0:3], axis=0), axis=1)
    R = rotvec_to_matrix(p[:, 3:6])
    turn_deg = np.degrees(rotation_angle_rad(R[:-1], R[1:]))
    assert trans_mm.max() < 2.5
    assert turn_deg.max() < 1.5
    # The motion does move (a frozen generator would pass the bounds above).
    assert trans_mm.mean() > 0.1 and turn_deg.mean() > 0.05 and steps.max() > 0.02


def test_posture_sequence_never_repeats_a_posture_twice_in_a_row(hand):
    n = len(POSTURES)
    for seed in range(12):
        m = GloveMotion(hand, seed=seed)
        k = np.arange(-300 * n, 300 * n)  # many reshuffle boundaries, negative cycles too
        seq = m._segment_posture(k)
        assert not np.any(seq[1:] == seq[:-1]), f"seed {seed}: a posture follows itself"
        # Each cycle of n segments plays the whole library once.
        cycles = seq.reshape(-1, n)
        assert np.all(np.sort(cycles, axis=1) == np.arange(n))


def test_posture_name_and_angles_during_a_hold(hand):
    m = GloveMotion(hand, seed=6)
    cfg = m.config
    lim = hand.dof_limits_rad
    dip = np.array([7, 11, 15, 19])
    for name in ("open", "fist", "victory"):
        t = segment_start_ns(m, name, T0_NS) + int(0.5 * cfg.hold_s * 1e9)
        assert m.posture_name(t) == name
        angles = m.finger_angles(np.array([t]))[0]
        expected = np.clip(POSTURES[name], lim[:, 0], lim[:, 1])
        other = np.setdiff1d(np.arange(20), dip)
        assert np.allclose(angles[other], expected[other], atol=1e-12)
        assert np.all(np.abs(angles[dip] - expected[dip]) <= cfg.coupling_noise_rad + 1e-12)


def test_segment_start_ns_is_the_first_hold_of_the_requested_posture(hand):
    m = GloveMotion(hand, seed=8)
    cfg = m.config
    period_ns = int(round((cfg.hold_s + cfg.transition_s) * 1e9))
    after = T0_NS + 12_345_678_901
    for name in m.posture_names:
        t = segment_start_ns(m, name, after)
        assert t >= after and t % period_ns == 0
        assert m.posture_name(t) == name
        assert m.posture_name(t + int(cfg.hold_s * 1e9) - 1_000_000) == name
        assert m.posture_name(t - 1_000_000) != name  # a new hold starts here (1 ms: float time)
        # No earlier hold of that posture at or after `after`.
        starts = np.arange(-(-after // period_ns) * period_ns, t, period_ns)
        assert all(m.posture_name(int(s)) != name for s in starts)
        # The posture really is held: the pose does not change during the hold except the DIP wobble.
        a = m.finger_angles(np.array([t, t + int(cfg.hold_s * 1e9) - 1]))
        not_dip = np.setdiff1d(np.arange(20), [7, 11, 15, 19])
        assert np.allclose(a[0, not_dip], a[1, not_dip], atol=1e-12)
    first_open = segment_start_ns(m, "open", after)
    assert segment_start_ns(m, "open", first_open) == first_open
    with pytest.raises(ValueError):
        segment_start_ns(m, "no-such-posture", after)


def test_frame_time_ns_aligns_to_slots():
    rng = np.random.default_rng(0)
    for fps in (30.0, 25.0, 60.0, 7.5):
        period = int(round(1e9 / fps))
        for now in rng.integers(T0_NS, T0_NS + 10**12, 50):
            t = frame_time_ns(int(now), fps)
            assert t % period == 0
            assert 0 <= int(now) - t < period
            assert frame_time_ns(t, fps) == t
            assert frame_time_ns(t + period - 1, fps) == t
            assert frame_time_ns(t + period, fps) == t + period
    # Two agents started at different moments stamp the same instant identically.
    assert frame_time_ns(T0_NS + 5, 30.0) == frame_time_ns(T0_NS + 33_000_000, 30.0)


def test_root_faces_the_sim_rig_cameras_at_yaw_zero(hand):
    rig = load_rig(default_sim_rig_path())
    still = GloveMotion(hand, seed=3, config=MotionConfig(turn_rad=0.0, tilt_rad=0.0))
    t = T0_NS + FRAME_NS * np.arange(0, 3000, 100)
    R = rotvec_to_matrix(still.pose(t)[:, 3:6])
    assert np.allclose(R[:, :, 2], [0.0, -1.0, 0.0], atol=1e-12)  # dorsal +z towards -y world
    assert np.allclose(R[:, :, 0], [0.0, 0.0, 1.0], atol=1e-12)  # fingers up
    # Both cameras (on the -y side) see the dorsal marker, and all five rings.
    for cam in rig.cameras.values():
        for x, p in zip(t[:5], still.pose(t[:5]), strict=True):
            obs = ideal_observation(p, cam, hand, int(x))
            assert 0 in obs.markers and 1 not in obs.markers
            assert obs.n_tips == 5
    # With the default turns and tilts the dorsal side still points roughly at -y.
    moving = GloveMotion(hand, seed=3).pose(T0_NS + FRAME_NS * np.arange(0, 5400, 3))
    z = rotvec_to_matrix(moving[:, 3:6])[:, :, 2]
    assert np.all(-z[:, 1] > 0.3)
    assert np.mean(-z[:, 1]) > 0.6
