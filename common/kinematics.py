"""Batched forward kinematics of the 26-DOF hand and the curvature measures of eq 11.

Every finger (thumb included) is the same chain of 4x4 homogeneous transforms:
  base2root @ Rz(abduction) @ Ry(flexion) -> link 1 -> Ry(flexion) -> link 2 -> Ry(flexion)
  -> link 3, with the ring marker on link 3.
Per finger the output points are, in this order (POINT_*): the base joint (MCP; thumb CMC),
the second joint (PIP; thumb MCP), the third joint (DIP; thumb IP), the fingertip, the ring
marker centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import check_shape, pose_to_transform
from common.hand_model import N_DOF, HandModel, split_pose

POINT_BASE, POINT_J1, POINT_J2, POINT_TIP, POINT_RING = range(5)
N_POINTS = 5


def _chain_frames(angles_rad, base2root, link_lengths_m, ring_offset_m):
    """Abducted finger frame (x axis (..., 3); z axis and origin broadcastable to it) and the planar
    coordinates (u, w; each (..., 5)) of the chain points in it."""
    L = np.asarray(link_lengths_m, dtype=float)
    ring_offset_m = np.asarray(ring_offset_m, dtype=float)
    B = np.asarray(base2root, dtype=float)
    phi = np.cumsum(angles_rad, axis=-1)  # (..., 4): abd, then cumulative flexions from [1]
    phi[..., 1:] -= angles_rad[..., :1]
    c, s = np.cos(phi), np.sin(phi)
    # Columns of base2root @ Rz(abd): x and z axes (y is not needed: points have y = 0).
    x_axis = B[..., :3, 0] * c[..., 0, None] + B[..., :3, 1] * s[..., 0, None]
    z_axis, origin = B[..., :3, 2], B[..., :3, 3]  # broadcast against x_axis where used
    shape = angles_rad.shape[:-1] + (N_POINTS,)
    u, w = np.zeros(shape), np.zeros(shape)
    # Planar chain: link k runs along (cos phi_k, 0, -sin phi_k) in the abducted frame.
    np.cumsum(L * c[..., 1:], axis=-1, out=u[..., 1:4])
    np.cumsum(-L * s[..., 1:], axis=-1, out=w[..., 1:4])
    u[..., 4] = u[..., 2] + ring_offset_m * c[..., 3]
    w[..., 4] = w[..., 2] - ring_offset_m * s[..., 3]
    return x_axis, z_axis, origin, u, w


def _combine(x_axis, z_axis, origin, u, w):
    out = u[..., None] * x_axis[..., None, :]
    out += w[..., None] * z_axis[..., None, :]
    out += origin[..., None, :]
    return out


def chain_points(
    angles_rad: np.ndarray,
    base2root: np.ndarray,
    link_lengths_m: np.ndarray,
    ring_offset_m: np.ndarray,
) -> np.ndarray:
    """Points of finger chains in the root frame.

    The chain base2root @ Rz(abd) @ Ry(f1) @ Tx(L1) @ Ry(f2) @ Tx(L2) @ Ry(f3) @ Tx(L3) is
    evaluated in closed form: the three flexions turn about the same local y axis, so
    their product is Ry(f1 + f2 + f3) and every point lies in the local x-z plane; only
    base2root @ Rz(abd) is formed as a 4x4 product (its first two columns rotate).

    angles_rad : (..., 4) abduction, flexion 1, flexion 2, flexion 3.
    base2root : (..., 4, 4), link_lengths_m : (..., 3), ring_offset_m : (...); all broadcast.
    Returns (..., 5, 3): base, joint 2, joint 3, tip, ring marker.
    """
    angles_rad = check_shape("angles_rad", angles_rad, (4,))
    return _combine(*_chain_frames(angles_rad, base2root, link_lengths_m, ring_offset_m))


def finger_points_root(finger_angles_rad: np.ndarray, hand: HandModel) -> np.ndarray:
    """All five fingers in the root frame: (..., 5, 4) angles -> (..., 5, 5, 3) points."""
    finger_angles_rad = check_shape("finger_angles_rad", finger_angles_rad, (5, 4))
    return chain_points(finger_angles_rad, hand.base2root, hand.link_lengths_m,
                        hand.ring_offsets_m)


@dataclass(frozen=True)
class HandPoints:
    """Forward-kinematics result for a batch of poses."""

    root2parent: np.ndarray  # (..., 4, 4)
    points_m: np.ndarray  # (..., 5, 5, 3) in the parent frame, fingers x POINT_*

    @property
    def root_m(self) -> np.ndarray:
        return self.root2parent[..., :3, 3]

    @property
    def ring_m(self) -> np.ndarray:
        return self.points_m[..., POINT_RING, :]

    @property
    def tips_m(self) -> np.ndarray:
        return self.points_m[..., POINT_TIP, :]


def forward_kinematics(pose: np.ndarray, hand: HandModel) -> HandPoints:
    """(..., 26) poses -> every joint, fingertip and ring marker in the parent frame.

    root2parent is applied to each finger's frame (3 vectors) rather than to its 5 points.
    """
    pose = check_shape("pose", pose, (N_DOF,))
    t_m, rotvec, fingers = split_pose(pose)
    root2parent = pose_to_transform(rotvec, t_m)
    x_axis, z_axis, origin, u, w = _chain_frames(fingers, hand.base2root, hand.link_lengths_m,
                                                 hand.ring_offsets_m)
    z_axis, origin = np.broadcast_to(z_axis, x_axis.shape), np.broadcast_to(origin, x_axis.shape)
    R_t = np.swapaxes(root2parent[..., :3, :3], -1, -2)
    x_axis, z_axis = x_axis @ R_t, z_axis @ R_t
    origin = origin @ R_t + t_m[..., None, :]
    return HandPoints(root2parent=root2parent, points_m=_combine(x_axis, z_axis, origin, u, w))


def inverse_sinc(y: np.ndarray) -> np.ndarray:
    """x in [0, pi] with sin(x)/x = y, for y in [0, 1] (clipped); vectorised Newton."""
    y = np.clip(np.asarray(y, dtype=float), 0.0, 1.0)
    # Start from the series inverse near 1 and a linear guess near 0; sinc is monotone here.
    x = np.where(y > 0.5, np.sqrt(np.maximum(6.0 * (1.0 - y), 0.0)), np.pi * (1.0 - y))
    for _ in range(30):
        xs = np.maximum(x, 1e-8)
        f = np.sin(xs) / xs - y
        df = (xs * np.cos(xs) - np.sin(xs)) / xs**2
        step = np.where(np.abs(df) > 1e-14, f / np.where(df == 0, 1.0, df), 0.0)
        x = np.clip(x - step, 0.0, np.pi)
    return np.where(y >= 1.0, 0.0, x)


def curvatures_rad(finger_angles_rad: np.ndarray, hand: HandModel) -> tuple[np.ndarray, np.ndarray]:
    """Curvature measures of eq 11, C = 2 InvSinc(d / L), per finger.

    Minor: the finger alone (base joint to tip, L = the three links).
    Major: finger and palm (root origin through the base joint to the tip).
    (..., 5, 4) -> (major (..., 5), minor (..., 5)), in [0, 2 pi] rad.
    """
    pts = finger_points_root(finger_angles_rad, hand)
    base, tip = pts[..., POINT_BASE, :], pts[..., POINT_TIP, :]
    finger_len = hand.finger_lengths_m
    palm_len = np.linalg.norm(hand.base2root[:, :3, 3], axis=-1)
    minor = 2.0 * inverse_sinc(np.linalg.norm(tip - base, axis=-1) / finger_len)
    major = 2.0 * inverse_sinc(np.linalg.norm(tip, axis=-1) / (finger_len + palm_len))
    return major, minor
