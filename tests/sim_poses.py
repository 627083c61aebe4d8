"""Poses of the simulated glove that tests render: the hand held up, facing a camera."""

from __future__ import annotations

import numpy as np

from common.geometry import matrix_to_rotvec


def facing_pose(towards_m: np.ndarray, fingers: np.ndarray, dorsal: bool = True,
                palm_centre_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Root pose with the root +z axis (the back of the hand) pointing at `towards_m` (or
    away from it if not dorsal), fingers (+x) pointing up as far as possible, and the palm
    centre (5 cm along +x from the wrist) at `palm_centre_m`."""
    centre = np.asarray(palm_centre_m, dtype=float)
    z = np.asarray(towards_m, dtype=float) - centre
    z /= np.linalg.norm(z)
    if not dorsal:
        z = -z
    up = np.array([0.0, 0.0, 1.0])
    x = up - (up @ z) * z
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z], axis=1)
    pose = np.zeros(26)
    pose[3:6] = matrix_to_rotvec(rot)
    pose[0:3] = centre - rot @ np.array([0.05, 0.0, 0.0])
    pose[6:] = fingers
    return pose
