"""Accuracy figures (common/metrics.py): per-DOF errors normalised by the dynamic range,
curvature errors, root errors, re-expressing poses in another frame."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import (
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    pose_to_transform,
    rotation_angle_rad,
    rotvec_to_matrix,
)
from common.hand_model import FINGERS, JOINT_DOF_NAMES, HandModel, load_hand_model
from common.metrics import curvature_errors, finger_dof_errors, pose_in_frame, root_errors
from sim.motion import GloveMotion


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def poses(hand) -> np.ndarray:
    t = 1_800_000_000_000_000_000 + 33_333_333 * np.arange(0, 3000, 30, dtype=np.int64)
    return GloveMotion(hand, seed=2).pose(t)


def test_finger_dof_errors_on_known_errors(hand, poses):
    ref = poses[:5]
    scale = np.linspace(0.01, 0.2, 20)  # rad, per DOF
    pattern = np.array([1.0, -1.0, 2.0, -2.0, 3.0])  # |e| = 1, 1, 2, 2, 3 (x scale)
    est = ref.copy()
    est[:, 6:] += pattern[:, None] * scale[None, :]
    est[:, 0:6] += 0.5  # root errors do not enter the finger figures
    out = finger_dof_errors(est, ref, hand)
    rng = hand.dof_range_rad
    rmse_factor = np.sqrt(np.mean(pattern**2))  # sqrt(19 / 5)
    assert set(out["per_dof"]) == set(JOINT_DOF_NAMES)
    for i, name in enumerate(JOINT_DOF_NAMES):
        d = out["per_dof"][name]
        assert d["median_abs_rad"] == pytest.approx(2.0 * scale[i])
        assert d["rmse_rad"] == pytest.approx(rmse_factor * scale[i])
        assert d["p90_abs_rad"] == pytest.approx(np.percentile([1, 1, 2, 2, 3], 90) * scale[i])
        assert d["median_abs_norm"] == pytest.approx(2.0 * scale[i] / rng[i])
        assert d["rmse_norm"] == pytest.approx(rmse_factor * scale[i] / rng[i])
    assert out["finger_dof_median_abs_rad"] == pytest.approx(np.median(np.abs(pattern[:, None] * scale)))
    assert out["finger_dof_rmse_rad"] == pytest.approx(rmse_factor * scale.max())  # the worst DOF
    # The normalisation is by each DOF's joint-limit span.
    assert np.allclose(rng, hand.dof_limits_rad[:, 1] - hand.dof_limits_rad[:, 0])
    assert out["per_dof"]["index_pip"]["median_abs_norm"] == pytest.approx(
        2.0 * scale[JOINT_DOF_NAMES.index("index_pip")] / 1.75)


def test_finger_dof_errors_sign_and_empty(hand, poses):
    ref = poses[:4]
    est = ref.copy()
    est[:, 6] -= 0.1
    neg = finger_dof_errors(est, ref, hand)
    est[:, 6] += 0.2
    pos = finger_dof_errors(est, ref, hand)
    assert neg["per_dof"]["thumb_cmc_abd"] == pytest.approx(pos["per_dof"]["thumb_cmc_abd"])  # |error|
    assert pos["per_dof"]["thumb_cmc_abd"]["median_abs_rad"] == pytest.approx(0.1)
    assert pos["per_dof"]["index_mcp_abd"]["rmse_rad"] == 0.0
    empty = finger_dof_errors(np.zeros((0, 26)), np.zeros((0, 26)), hand)
    assert np.isnan(empty["finger_dof_median_abs_rad"]) and np.isnan(empty["finger_dof_rmse_rad"])


def test_root_errors_on_a_known_offset(poses):
    ref = poses[:20]
    Tr = pose_to_transform(ref[:, 3:6], ref[:, 0:3])
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    dR = rotvec_to_matrix(np.radians(4.0) * axis)
    offset_m = np.array([0.002, -0.001, 0.002])  # 3 mm
    est = ref.copy()
    est[:, 3:6] = matrix_to_rotvec(Tr[:, :3, :3] @ dR)
    est[:, 0:3] += offset_m
    est[:, 6:] += 0.3  # finger errors do not enter the root figures
    out = root_errors(est, ref)
    assert out["root_rot_median_deg"] == pytest.approx(4.0, abs=1e-9)
    assert out["root_rot_p90_deg"] == pytest.approx(4.0, abs=1e-9)
    assert out["root_pos_median_mm"] == pytest.approx(3.0, abs=1e-9)
    assert out["root_pos_p90_mm"] == pytest.approx(3.0, abs=1e-9)
    # Errors growing over the frames: the median is the middle one.
    est2 = ref.copy()
    est2[:, 0] += 0.001 * np.arange(1, 21)  # 1..20 mm
    out2 = root_errors(est2, ref)
    assert out2["root_pos_median_mm"] == pytest.approx(10.5)
    assert out2["root_rot_median_deg"] == pytest.approx(0.0, abs=1e-5)
    assert np.isnan(root_errors(np.zeros((0, 26)), np.zeros((0, 26)))["root_rot_median_deg"])


def test_curvature_errors_zero_for_identical_and_local_to_the_changed_finger(hand, poses):
    out = curvature_errors(poses, poses.copy(), hand)
    assert set(out) == {f"{f}_{k}" for f in FINGERS for k in ("major", "minor")}
    for v in out.values():
        assert v["median_abs_rad"] == pytest.approx(0.0, abs=1e-6)
        assert v["rmse_rad"] == pytest.approx(0.0, abs=1e-6)
    est = poses.copy()
    est[:, 6 + 4 * 2 + 2] = np.clip(est[:, 6 + 4 * 2 + 2] + 0.4, 0, 1.75)  # middle PIP bent more
    out = curvature_errors(est, poses, hand)
    assert out["middle_minor"]["median_abs_rad"] > 0.1
    assert out["middle_major"]["median_abs_rad"] > 0.05
    for f in FINGERS:
        if f != "middle":
            assert out[f"{f}_minor"]["rmse_rad"] == pytest.approx(0.0, abs=1e-6)
    assert curvature_errors(np.zeros((0, 26)), np.zeros((0, 26)), hand) == {}


def test_pose_in_frame_round_trip(poses):
    rng = np.random.default_rng(0)
    world2cam = make_transform(rotvec_to_matrix(rng.normal(0, 1.5, 3)), rng.normal(0, 0.5, 3))
    original = poses.copy()
    in_cam = pose_in_frame(poses, world2cam)
    assert np.array_equal(poses, original)  # the input is not modified
    assert np.array_equal(in_cam[:, 6:], poses[:, 6:])
    # The root origin and axes are transformed as points and directions.
    Tw = pose_to_transform(poses[:, 3:6], poses[:, 0:3])
    Tc = pose_to_transform(in_cam[:, 3:6], in_cam[:, 0:3])
    assert np.allclose(Tc, world2cam @ Tw, atol=1e-12)
    assert np.allclose(in_cam[:, 0:3], poses[:, 0:3] @ world2cam[:3, :3].T + world2cam[:3, 3], atol=1e-12)
    back = pose_in_frame(in_cam, invert_transform(world2cam))
    Tb = pose_to_transform(back[:, 3:6], back[:, 0:3])
    assert np.allclose(back[:, 0:3], poses[:, 0:3], atol=1e-12)
    assert np.allclose(Tb, Tw, atol=1e-12)
    assert np.max(np.degrees(rotation_angle_rad(Tb[:, :3, :3], Tw[:, :3, :3]))) < 1e-5  # arccos: ~sqrt(eps)
    assert np.array_equal(back[:, 6:], poses[:, 6:])
    # The identity changes nothing.
    same = pose_in_frame(poses, np.eye(4))
    assert np.allclose(pose_to_transform(same[:, 3:6], same[:, 0:3]), Tw, atol=1e-12)
