"""Finger chain points of many (finger, angles) rows (kinematics.chain_points with per-row
constants, as ObservationModel.finger_points uses it) as one compiled loop (numba).

kinematics.chain_points is the reference: for the few hundred hypotheses of a frame set its
cost is numpy's fixed cost per call and the (H, 4, 4) gather of every row's base2root. This
loop computes the same closed form per row in the same order of operations, so it matches
the reference to rounding (tests/test_kinematics.py: 1e-12).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader


def _build(jit):
    globals()["chain_uw"] = jit(chain_uw_py)  # compiled into the loop
    kernel = jit(_points_loop)
    kernel(np.zeros((1, 4)), np.zeros(1, np.int64), np.zeros((1, 4, 4)), np.ones((1, 3)), np.ones(1),
           np.empty((1, 5, 3)))  # compile (or load the cached machine code) now
    return kernel


_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def chain_uw(a0, a1, a2, a3, L0, L1, L2, ring_offset, u, w):
    """One finger's chain in its base plane: u, w (5,) of base, joint 2, joint 3, tip and ring
    (chain_points' cumsum less the abduction); returns cos and sin of the abduction a0. Also
    compiled into common/hands_kernel.py's projection."""
    s1 = a0 + a1
    s2 = s1 + a2
    s3 = s2 + a3
    p1, p2, p3 = s1 - a0, s2 - a0, s3 - a0
    c1, c2, c3 = np.cos(p1), np.cos(p2), np.cos(p3)
    n1, n2, n3 = np.sin(p1), np.sin(p2), np.sin(p3)
    u[0], w[0] = 0.0, 0.0
    u[1], w[1] = L0 * c1, -L0 * n1
    u[2], w[2] = u[1] + L1 * c2, w[1] + -L1 * n2
    u[3], w[3] = u[2] + L2 * c3, w[2] + -L2 * n3
    u[4] = u[2] + ring_offset * c3
    w[4] = w[2] - ring_offset * n3
    return np.cos(a0), np.sin(a0)


chain_uw_py = chain_uw  # the Python function (`chain_uw` is rebound to its compiled form)


def _points_loop(angles, finger, base2root, lengths, ring_offsets, out):
    """out (H, 5, 3): base, joint 2, joint 3, tip and ring of rows (finger (H,), angles (H, 4))."""
    u = np.empty(5)
    w = np.empty(5)
    for h in range(angles.shape[0]):
        f = finger[h]
        c0, n0 = chain_uw(angles[h, 0], angles[h, 1], angles[h, 2], angles[h, 3], lengths[f, 0],
                          lengths[f, 1], lengths[f, 2], ring_offsets[f], u, w)
        for i in range(3):
            x_axis = base2root[f, i, 0] * c0 + base2root[f, i, 1] * n0
            z_axis, origin = base2root[f, i, 2], base2root[f, i, 3]
            for p in range(5):
                out[h, p, i] = u[p] * x_axis + w[p] * z_axis + origin
