"""The tracker on free-running cameras (TrackerConfig.per_camera_time): each camera is scored
at its own capture time, the world root moved to it by the root velocity, and the pose is
reported at the frame set's stamp."""

from __future__ import annotations

import numpy as np

from common.geometry import make_transform, rot_z
from common.hand_model import load_hand_model
from common.metrics import finger_dof_errors, root_errors
from common.obs_model import ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from services.fusion.tracker import Mode, Tracker, TrackerConfig
from sim.motion import GloveMotion, MotionConfig, segment_start_ns

T0_NS = 1_800_000_000_000_000_000
FRAME_NS = 33_333_333
HAND = load_hand_model()
RIG = load_rig(default_sim_rig_path())


def test_moved_camera_sees_the_root_at_its_own_time():
    """A root moving at constant velocity: the reference-time root seen through the moved
    camera projects where the real camera sees the root at its own exposure."""
    tracker = Tracker(HAND, ObservationModel(HAND), TrackerConfig(mode=Mode.TYPE2))
    v_m_per_s = np.array([0.3, -0.1, 0.2])

    def root(t_ns):
        return make_transform(rot_z(0.2), np.array([0.0, 0.0, 0.0]) + v_m_per_s * (t_ns - T0_NS) / 1e9)

    for k in range(4):
        tracker._remember_root("world", T0_NS + k * FRAME_NS, root(T0_NS + k * FRAME_NS))
    t_ref = T0_NS + 4 * FRAME_NS
    t_cam1 = t_ref + 14_000_000
    moved = tracker._at_capture_times(t_ref, dict(RIG.cameras), {"cam0": t_ref, "cam1": t_cam1})
    assert moved["cam0"] is RIG.cameras["cam0"]  # the reference camera is not moved
    points_root = np.array([[0.0, 0.0, 0.0, 1.0], [0.08, 0.02, 0.01, 1.0], [0.03, -0.04, 0.0, 1.0]])
    seen_moved = (moved["cam1"].world2cam @ root(t_ref) @ points_root.T).T[:, :3]
    seen_real = (RIG.cameras["cam1"].world2cam @ root(t_cam1) @ points_root.T).T[:, :3]
    assert np.allclose(seen_moved, seen_real, atol=1e-6)
    # 14 ms at 0.37 m/s is 5 mm: the move is not nothing.
    unmoved = (RIG.cameras["cam1"].world2cam @ root(t_ref) @ points_root.T).T[:, :3]
    assert np.linalg.norm(unmoved - seen_real, axis=1).min() > 0.004


def _run(per_camera_time: bool, dt_ns: int):
    motion = GloveMotion(HAND, seed=4, config=MotionConfig(sway_m=(0.12, 0.08, 0.1)))  # ~0.13 m/s
    t0 = segment_start_ns(motion, "open", T0_NS)
    t_ref = t0 + FRAME_NS * np.arange(45, dtype=np.int64)
    stamps = {"cam0": t_ref, "cam1": t_ref + dt_ns}
    rng = np.random.default_rng(5)
    obs = {c: [ideal_observation(motion.pose(int(t)), RIG.cameras[c], HAND, int(t), 0.3, rng) for t in ts]
           for c, ts in stamps.items()}
    tracker = Tracker(HAND, ObservationModel(HAND, prior=load_default_prior()),
                      TrackerConfig(mode=Mode.TYPE2, reference_cam="cam0", per_camera_time=per_camera_time))
    est = []
    for k, t in enumerate(t_ref):
        res = tracker.step(int(t), {c: obs[c][k] for c in stamps}, dict(RIG.cameras),
                           t_capture_ns_by_cam={c: int(stamps[c][k]) for c in stamps})
        assert res.t_capture_ns == t and res.cameras_used == ("cam0", "cam1")
        est.append(res.pose)
    est, truth = np.array(est)[5:], motion.pose(t_ref)[5:]  # after the velocity is known
    return {**root_errors(est, truth), **finger_dof_errors(est, truth, HAND)}


def test_per_camera_time_beats_simultaneous_on_an_async_pair():
    # Measured: root position median 0.71 -> 0.58 mm (+16 ms), 0.64 -> 0.54 mm (-16 ms).
    for dt_ns in (16_000_000, -16_000_000):
        sim, per = _run(False, dt_ns), _run(True, dt_ns)
        assert per["root_pos_median_mm"] < 0.9 * sim["root_pos_median_mm"], (dt_ns, per, sim)
        assert per["finger_dof_median_abs_rad"] < 1.3 * sim["finger_dof_median_abs_rad"], (dt_ns, per, sim)
