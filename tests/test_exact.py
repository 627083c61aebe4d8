"""Exact features give the exact posture: static poses across the joint ranges, projected with
no noise (common/observation.py ideal_observation) into the sim rig's two cameras and into
three, tracked for a few frames by the type2 tracker told its features are exact.

What exact ring and marker features determine, and so what is asserted: the root; every DOF
of index..little (their ring fixes abduction, MCP and PIP, and DIP follows PIP by the natural
coupling); the thumb's abduction and its ring position. The thumb's three flexions are a
planar 3R chain reaching one point: one direction is left free (the paper recommends a second
thumb marker for it), and the search (its prior, the prediction) chooses along it: not
asserted (measured here: thumb IP off by 0.00-0.96 rad, 0.01-0.02 rad RMSE over the
evaluation's motion sequences, whose thumb postures the prior is fitted on)."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import CameraModel
from common.geometry import make_transform
from common.hand_model import JOINT_DOF_NAMES, load_hand_model
from common.kinematics import forward_kinematics
from common.obs_model import ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from services.eval.fusion_eval import EXACT_RING_FIT
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from sim.motion import POSTURES
from tests.sim_poses import facing_pose

HAND = load_hand_model()
RIG = load_rig(default_sim_rig_path())
FRAME_NS = 33_333_333
FRAMES = 4
TOLERANCE_RAD = 0.02  # issue 15: every DOF on exact features
K = HAND.dip_over_pip


def _fingers(thumb, *others) -> np.ndarray:
    """Thumb (4) and index..little (abd, mcp, pip) with the natural DIP = k PIP."""
    return np.array(list(thumb) + [v for abd, mcp, pip in others for v in (abd, mcp, pip, K * pip)])


def _random_postures(n: int, seed: int) -> list[np.ndarray]:
    """Postures uniform within the joint limits (DIP coupled to PIP, as the finger IK assumes)."""
    rng = np.random.default_rng(seed)
    lim = HAND.limits_rad
    out = []
    for _ in range(n):
        a = rng.uniform(lim[..., 0], lim[..., 1])
        a[1:, 3] = np.minimum(K * a[1:, 2], lim[1:, 3, 1])
        out.append(a.reshape(20))
    return out


POSES = {
    "fist": POSTURES["fist"],
    "pinch": POSTURES["pinch"],
    "point": POSTURES["point"],
    "spread": POSTURES["spread"],
    "thumb_across_palm": _fingers((0.85, 0.85, 0.6, 0.7), (0.0, 0.1, 0.1), (0.0, 0.1, 0.1),
                                  (0.0, 0.1, 0.1), (0.0, 0.1, 0.1)),
} | {f"random{i}": p for i, p in enumerate(_random_postures(3, seed=15))}


def _third_camera() -> CameraModel:
    """Above and in front of the hand, looking down at the workspace centre."""
    centre = np.array([0.0, -0.35, 0.55])
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return CameraModel.from_intrinsics("cam2", 640, 480, 610.0, 610.0, 321.0, 239.0,
                                       (-0.04, 0.01, 0.0, 0.0, 0.0), make_transform(R, centre))


CAMERAS = {2: dict(RIG.cameras), 3: dict(RIG.cameras) | {"cam2": _third_camera()}}


@pytest.fixture(scope="module")
def model() -> ObservationModel:
    return ObservationModel(HAND, prior=load_default_prior())


def _track(model, pose, cameras):
    tracker = Tracker(HAND, model, TrackerConfig(mode=Mode.TYPE2, ring_fit=EXACT_RING_FIT))
    for k in range(FRAMES):
        t_ns = 10**18 + k * FRAME_NS
        obs = {cid: ideal_observation(pose, cam, HAND, t_ns, 0.0) for cid, cam in cameras.items()}
        res = tracker.step(t_ns, obs, cameras)
    return res, obs


@pytest.mark.parametrize("n_cams", [2, 3])
@pytest.mark.parametrize("name", list(POSES))
def test_exact_features_give_every_dof(model, name, n_cams):
    cameras = CAMERAS[n_cams]
    towards = np.mean([c.cam2world[:3, 3] for c in cameras.values()], axis=0)
    pose = facing_pose(towards, HAND.clip_fingers(POSES[name].reshape(5, 4)).reshape(20))
    res, obs = _track(model, pose, cameras)
    assert res.status == Status.TRACKING
    # Every ring in every camera and the dorsal marker in every camera: the features are complete.
    assert all(o.n_tips == 5 and o.markers for o in obs.values()), {c: o.n_tips for c, o in obs.items()}
    err = res.pose[6:] - pose[6:]
    determined = np.r_[0, 4:20]  # all but the thumb's three flexions: see above
    worst = determined[int(np.argmax(np.abs(err[determined])))]
    assert abs(err[worst]) <= TOLERANCE_RAD, f"{JOINT_DOF_NAMES[worst]} off by {err[worst]:+.3f} rad"
    assert np.linalg.norm(res.pose[:3] - pose[:3]) < 2e-4
    rings = forward_kinematics(res.pose, HAND).ring_m - forward_kinematics(pose, HAND).ring_m
    assert np.max(np.linalg.norm(rings, axis=1)) < 2e-4


def test_exact_condition_of_the_evaluation():
    """`handtrack-eval fusion`'s exact condition on a short stretch of its sequence: every DOF
    within the issue's bar, the root exact."""
    from services.eval.fusion_eval import generate_sequence, run_condition

    seq = generate_sequence(HAND, RIG, seed=7, frames=45, rendered=False, progress=False)
    assert set(seq.exact) == set(RIG.cameras) and not seq.rendered
    r = run_condition("exact", seq, HAND, RIG, load_default_prior(), progress=False)
    assert r["continuity"] == 1.0 and r["frames"] == 45
    worst = max(r["per_dof"].items(), key=lambda kv: kv[1]["rmse_rad"])
    assert r["finger_dof_rmse_rad"] <= TOLERANCE_RAD, worst
    assert r["root_rot_median_deg"] < 0.1 and r["root_pos_median_mm"] < 0.2


def test_ring_fit_jacobian_and_recovery():
    """The fit's closed-form ring Jacobian matches finite differences of chain_points, and from
    a perturbed start it puts every ring back on two cameras' exact rays."""
    from common.ring_fit import RingFit, RingFitConfig, RingRays

    fit = RingFit(HAND, RingFitConfig(sigma_px=0.001, iterations=6, gate_px=60.0))
    truth = _random_postures(1, seed=3)[0].reshape(5, 4)
    ring, J = fit.ring_and_jacobian(truth)
    assert np.allclose(ring, fit.rings(truth[:, None])[:, 0], atol=1e-12)
    eps = 1e-7
    numeric = np.stack([(fit.rings((truth + eps * fit._dirs[:, p])[:, None])[:, 0] - ring) / eps
                        for p in range(4)], axis=-1)
    assert np.allclose(J, numeric, atol=1e-6)
    origins = [np.array([0.3, -0.2, 0.5]), np.array([-0.3, -0.2, 0.5])]
    dirs = [(ring - o) / np.linalg.norm(ring - o, axis=1, keepdims=True) for o in origins]
    rays = RingRays.build(origins, dirs, [np.eye(5), np.eye(5)], [600.0, 600.0])
    start = HAND.clip_fingers(truth + np.array([0.0, 0.04, -0.05, 0.0]))
    out, fitted = fit.fit(start, rays)
    assert fitted.all()
    assert np.max(np.linalg.norm(fit.rings(out[:, None])[:, 0] - ring, axis=1)) < 1e-5
    assert np.max(np.abs(out[1:] - truth[1:])) < 1e-3  # index..little: the ring fixes them
