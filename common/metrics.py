"""Accuracy figures of the paper's evaluation (Figs 8, 9, 14, 15), on arrays.

Errors are estimate minus reference. Finger DOF errors in rad, and normalised by each DOF's
dynamic range (its joint-limit span in the hand model) as the paper does.
"""

from __future__ import annotations

import numpy as np

from common.geometry import pose_to_transform, rotation_angle_rad
from common.hand_model import FINGERS, JOINT_DOF_NAMES, HandModel
from common.kinematics import curvatures_rad


def _stats(abs_err: np.ndarray) -> dict[str, float]:
    if len(abs_err) == 0:
        return {"median_abs": float("nan"), "rmse": float("nan"), "p90_abs": float("nan")}
    return {"median_abs": float(np.median(abs_err)), "rmse": float(np.sqrt(np.mean(abs_err**2))),
            "p90_abs": float(np.percentile(abs_err, 90))}


def finger_dof_errors(estimate: np.ndarray, reference: np.ndarray, hand: HandModel) -> dict:
    """(N, 26) estimates and references -> per-DOF statistics and the headline figures."""
    err = estimate[:, 6:] - reference[:, 6:]
    rng = hand.dof_range_rad
    per_dof = {}
    for i, name in enumerate(JOINT_DOF_NAMES):
        s = _stats(np.abs(err[:, i]))
        n = _stats(np.abs(err[:, i]) / rng[i])
        per_dof[name] = {f"{k}_rad": v for k, v in s.items()} | {f"{k}_norm": v for k, v in n.items()}
    return {
        "finger_dof_median_abs_rad": float(np.median(np.abs(err))) if len(err) else float("nan"),
        "finger_dof_rmse_rad": (float(max(d["rmse_rad"] for d in per_dof.values())) if len(err)
                                else float("nan")),
        "per_dof": per_dof,
    }


def curvature_errors(estimate: np.ndarray, reference: np.ndarray, hand: HandModel) -> dict:
    """Eq 11 major and minor curvature errors per finger, in rad and normalised by 2 pi."""
    if len(estimate) == 0:
        return {}
    maj_e, min_e = curvatures_rad(estimate[:, 6:].reshape(-1, 5, 4), hand)
    maj_r, min_r = curvatures_rad(reference[:, 6:].reshape(-1, 5, 4), hand)
    out = {}
    for f, name in enumerate(FINGERS):
        for kind, e, r in (("major", maj_e, maj_r), ("minor", min_e, min_r)):
            s = _stats(np.abs(e[:, f] - r[:, f]))
            out[f"{name}_{kind}"] = {f"{k}_rad": v for k, v in s.items()}
    return out


def root_errors(estimate: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Root rotation (deg) and position (mm) errors of poses in the same frame."""
    if len(estimate) == 0:
        return {"root_rot_median_deg": float("nan"), "root_pos_median_mm": float("nan")}
    Te = pose_to_transform(estimate[:, 3:6], estimate[:, 0:3])
    Tr = pose_to_transform(reference[:, 3:6], reference[:, 0:3])
    rot = np.degrees(rotation_angle_rad(Te[:, :3, :3], Tr[:, :3, :3]))
    pos = 1000.0 * np.linalg.norm(Te[:, :3, 3] - Tr[:, :3, 3], axis=1)
    return {"root_rot_median_deg": float(np.median(rot)), "root_rot_p90_deg": float(np.percentile(rot, 90)),
            "root_pos_median_mm": float(np.median(pos)), "root_pos_p90_mm": float(np.percentile(pos, 90))}


def pose_in_frame(pose_world: np.ndarray, world2frame: np.ndarray) -> np.ndarray:
    """Re-express (N, 26) root2world poses in another frame (e.g. a camera's)."""
    from common.geometry import matrix_to_rotvec

    T = world2frame @ pose_to_transform(pose_world[:, 3:6], pose_world[:, 0:3])
    out = pose_world.copy()
    out[:, 0:3] = T[:, :3, 3]
    out[:, 3:6] = matrix_to_rotvec(T[:, :3, :3])
    return out
