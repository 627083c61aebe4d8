"""The per-hand, per-camera steps of a multi-hand rig (services/fusion/hands.py) as compiled
loops (numba): a hand's occluder model and rings projected into a camera, and a hand's
fingertip candidates routed by its projected reach, the explained-candidate gate and the
choice of the other hands that can hide it.

The numpy versions are the reference (common/occluders.project_hand, services/fusion/hands.py
route_tips, projected_reach, explained_by_other, MultiHandTracker._occluder): with two hands
their cost was numpy's fixed cost per call (about 60 small calls per hand and camera), which
made the two-hand step 2.5x the one-hand one. These loops compute the same arithmetic in the
same order, one call per hand and camera (tests/test_hands.py: 1e-12).

A hand's state per camera for the other hands is one float64 row (`ROW`): its rings' pixels
(NaN behind the camera) and fx / depth, its projection's image box and nearest depth, and
whether it is valid this frame.

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader
from common.kinematics_kernel import chain_uw_py

chain_uw = chain_uw_py  # compiled into the projection by _build

# The explained-candidate gate (services/fusion/hands.py imports them from here; their reasons
# are given there): candidate within EXPLAINED_M of the other hand's ring, own ring at least
# OWN_FAR_M and EXPLAINED_RATIO times further.
EXPLAINED_M = 0.02
OWN_FAR_M = 0.05
EXPLAINED_RATIO = 3.0
ROW = 21  # per hand and camera: ring px (5, 2), fx / depth (5,), box (4,), min depth, valid
_RING_PX, _PPM, _BOX, _MIN_DEPTH, _VALID = 0, 10, 15, 19, 20


def _build(jit):
    globals()["_pixel"] = jit(_pixel)  # compiled into both loops
    globals()["_to_cam"] = jit(_to_cam)
    globals()["chain_uw"] = jit(chain_uw_py)
    project, route = jit(_project_loop), jit(_route_loop)
    T = np.eye(4)
    T[2, 3] = 0.6
    cam = np.r_[600.0, 600.0, 320.0, 240.0, np.zeros(8), 640.0, 480.0]
    ring = np.empty((5, 3))
    project(np.zeros(20), np.tile(np.eye(4), (5, 1, 1)), np.ones((5, 3)), np.ones(5), np.zeros((8, 3)),
            np.ones(5), T, cam, 4, 120, 160, ring, np.zeros(ROW), *projection_buffers())  # compile now
    state = np.zeros((2, ROW))
    tips = (np.zeros((1, 2)), np.ones((1, 5)), np.ones(1))
    for readonly in (False, True):  # features decoded from a message are read-only arrays
        for a in tips:
            a.flags.writeable = not readonly
        route(*tips, np.ones((5, 4)), T, cam, ring, True, state, 0, np.empty((1, 2)), np.empty((1, 5)),
              np.empty(1), np.empty(1, np.int64), np.empty(2, np.int64))
    return project, route


_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def projection_buffers() -> tuple[np.ndarray, ...]:
    """Fresh outputs of `_project_loop`: q (28, 2) int32, z (6,), ok (6,) bool, width (5,) and
    cells (6, 4) int64."""
    return (np.empty((28, 2), np.int32), np.empty(6), np.empty(6, np.bool_), np.empty(5, np.int64),
            np.empty((6, 4), np.int64))


def _to_cam(T, p):
    """T (4, 4) @ (p, 1) for one point p (3,): (X, Y, Z)."""
    return (T[0, 0] * p[0] + T[0, 1] * p[1] + T[0, 2] * p[2] + T[0, 3],
            T[1, 0] * p[0] + T[1, 1] * p[1] + T[1, 2] * p[2] + T[1, 3],
            T[2, 0] * p[0] + T[2, 1] * p[1] + T[2, 2] * p[2] + T[2, 3])


def _pixel(X, Y, Z, cam):
    """One camera-frame point -> (u, v), OpenCV's 8-coefficient model (z > 0)."""
    x, y = X / Z, Y / Z
    k1, k2, p1, p2, k3, k4, k5, k6 = cam[4], cam[5], cam[6], cam[7], cam[8], cam[9], cam[10], cam[11]
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    u = cam[0] * (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)) + cam[2]
    v = cam[1] * (y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y) + cam[3]
    return u, v


def _project_loop(fingers, base2root, lengths, ring_offsets, corners, mean_radius, T, cam, scale, rh, rw,
                  ring_root, row, q, z, ok, width, cells):
    """One hand (fingers (20,) rad) into one camera (T root2cam, cam `camera_args`): the
    `project_hand` primitives into q (28, 2) int32, z (6,), ok (6,) bool, width (5,) int64 and
    the drawn cells (6, 4) int64 (occluders.drawn_cells); its rings (root frame) into ring_root
    (5, 3); its state for the other hands into row (ROW,). (Outputs as arguments: a returned
    array costs more than the loop.)"""
    pts = np.empty((33, 3))  # palm corners, 4 chain points per finger, then the 5 rings
    pts[:8] = corners
    u = np.empty(5)
    w = np.empty(5)
    for f in range(5):  # kinematics_kernel's closed form
        c0, n0 = chain_uw(fingers[4 * f], fingers[4 * f + 1], fingers[4 * f + 2], fingers[4 * f + 3],
                          lengths[f, 0], lengths[f, 1], lengths[f, 2], ring_offsets[f], u, w)
        for i in range(3):
            x_axis = base2root[f, i, 0] * c0 + base2root[f, i, 1] * n0
            z_axis, origin = base2root[f, i, 2], base2root[f, i, 3]
            for p in range(4):
                pts[8 + 4 * f + p, i] = u[p] * x_axis + w[p] * z_axis + origin
            pts[28 + f, i] = u[4] * x_axis + w[4] * z_axis + origin
            ring_root[f, i] = pts[28 + f, i]
    zc = np.empty(33)
    px = np.empty((33, 2))
    fine = np.zeros(28, np.bool_)
    lim = 1e5 * scale
    for k in range(33):
        X, Y, Z = _to_cam(T, pts[k])
        zc[k] = Z
        if Z > 0:
            px[k, 0], px[k, 1] = _pixel(X, Y, Z, cam)
        else:
            px[k, 0], px[k, 1] = np.nan, np.nan
        if k < 28:
            fine[k] = Z > 0 and abs(px[k, 0]) < lim and abs(px[k, 1]) < lim
    s, good = 0.0, True
    for k in range(8):
        s += zc[k]
        good = good and fine[k]
    z[0], ok[0] = s / 8.0, good
    for f in range(5):
        s, good = 0.0, True
        for k in range(8 + 4 * f, 12 + 4 * f):
            s += zc[k]
            good = good and fine[k]
        z[f + 1], ok[f + 1] = s / 4.0, good
    width_px = np.empty(5)
    pad = -np.inf
    for f in range(5):
        width_px[f] = mean_radius[f] * (2 * cam[0]) / max(z[f + 1], 1e-6)
        width[f] = max(1, int(np.rint(width_px[f] / scale)))
        pad = max(pad, width_px[f])
    for k in range(28):
        if fine[k]:
            q[k, 0], q[k, 1] = np.int32(np.rint(px[k, 0] / scale)), np.int32(np.rint(px[k, 1] / scale))
        else:
            q[k, 0], q[k, 1] = 0, 0
    lo0, lo1, hi0, hi1 = np.inf, np.inf, -np.inf, -np.inf
    any_used = False
    for k in range(6):
        cells[k, 0], cells[k, 1], cells[k, 2], cells[k, 3] = 0, 0, -1, -1
        if not ok[k]:
            continue
        any_used = True
        a, b = (0, 8) if k == 0 else (4 + 4 * k, 8 + 4 * k)
        cpad = 2 if k == 0 else width[k - 1] // 2 + 2  # occluders.drawn_cells
        ql0, ql1, qh0, qh1 = q[a, 0], q[a, 1], q[a, 0], q[a, 1]
        for m in range(a, b):
            lo0, lo1 = min(lo0, px[m, 0]), min(lo1, px[m, 1])
            hi0, hi1 = max(hi0, px[m, 0]), max(hi1, px[m, 1])
            ql0, ql1 = min(ql0, q[m, 0]), min(ql1, q[m, 1])
            qh0, qh1 = max(qh0, q[m, 0]), max(qh1, q[m, 1])
        cells[k, 0], cells[k, 1] = max(ql0 - cpad, 0), max(ql1 - cpad, 0)
        cells[k, 2], cells[k, 3] = min(qh0 + cpad, rw - 1), min(qh1 + cpad, rh - 1)
    if any_used:
        row[_BOX], row[_BOX + 1], row[_BOX + 2], row[_BOX + 3] = lo0 - pad, lo1 - pad, hi0 + pad, hi1 + pad
    else:
        row[_BOX], row[_BOX + 1], row[_BOX + 2], row[_BOX + 3] = np.inf, np.inf, -np.inf, -np.inf
    near = np.inf
    for k in range(6):
        if ok[k]:
            near = min(near, z[k])
    row[_MIN_DEPTH] = near
    for f in range(5):
        row[_RING_PX + 2 * f], row[_RING_PX + 2 * f + 1] = px[28 + f, 0], px[28 + f, 1]
        row[_PPM + f] = cam[0] / max(zc[28 + f], 1e-6)
    row[_VALID] = 1.0


def _route_loop(tips, probs, areas, reach, T, cam, own_ring, has_own, state, i, tips_out, probs_out,
                areas_out, index_out, occ):
    """Hand i's candidates on one camera (tips (n, 2), probs (n, 5), areas (n,)): kept ones, with
    the probabilities of the fingers whose projected reach (reach (5, 4): centre root frame,
    radius m) they are outside of, or that another valid hand explains (its state row, against
    own_ring (5, 3) root frame when has_own), set to 0, compacted into *_out (index_out: their
    rows in tips); the other hands
    whose projection can hide hand i (image box meets the reach discs' box, nearest depth
    before the farthest reach) into occ. Returns (kept, hands in occ). The gate's thresholds are
    hands.py's EXPLAINED_M, OWN_FAR_M and EXPLAINED_RATIO (compiled in)."""
    explained_m, own_far_m, ratio = EXPLAINED_M, OWN_FAR_M, EXPLAINED_RATIO
    fx = cam[0]
    cpx = np.empty((5, 2))
    rad = np.empty(5)
    far = -np.inf
    finite = True
    for f in range(5):  # projected_reach
        X, Y, Z = _to_cam(T, reach[f])
        if Z > 1e-3:
            cpx[f, 0], cpx[f, 1] = _pixel(X, Y, Z, cam)
        else:
            cpx[f, 0], cpx[f, 1] = cam[2], cam[3]
        r = reach[f, 3]
        near = Z - r
        if near > 1e-3:
            rad[f] = fx * r * (1.0 + np.sqrt(X ** 2 + Y ** 2) / Z) / near
        else:
            rad[f] = np.inf
            finite = False
        far = max(far, Z + r)
    if finite:
        b0, b1, b2, b3 = np.inf, np.inf, -np.inf, -np.inf
        for f in range(5):
            b0, b1 = min(b0, cpx[f, 0] - rad[f]), min(b1, cpx[f, 1] - rad[f])
            b2, b3 = max(b2, cpx[f, 0] + rad[f]), max(b3, cpx[f, 1] + rad[f])
    else:
        b0, b1, b2, b3 = -np.inf, -np.inf, np.inf, np.inf
    n_occ = 0
    others = 0
    for j in range(state.shape[0]):
        if j == i or state[j, _VALID] == 0.0:
            continue
        others += 1
        a = state[j, _BOX:_BOX + 4]
        if a[0] <= b2 and b0 <= a[2] and a[1] <= b3 and b1 <= a[3] and not state[j, _MIN_DEPTH] >= far:
            occ[n_occ] = j
            n_occ += 1
    n = tips.shape[0]
    gate = has_own and others > 0 and n > 0
    own_px = np.empty((5, 2))
    own_ppm = np.empty(5)
    if gate:
        for f in range(5):
            X, Y, Z = _to_cam(T, own_ring[f])
            if Z > 1e-3:
                own_px[f, 0], own_px[f, 1] = _pixel(X, Y, Z, cam)
            else:
                own_px[f, 0], own_px[f, 1] = np.nan, np.nan
            own_ppm[f] = fx / max(Z, 1e-6)
    kept = 0
    for t in range(n):
        tx, ty = tips[t, 0], tips[t, 1]
        any_p = False
        for f in range(5):
            inside = (tx - cpx[f, 0]) ** 2 + (ty - cpx[f, 1]) ** 2 <= rad[f] ** 2
            if inside and gate:  # explained_by_other
                d_own = np.sqrt((tx - own_px[f, 0]) ** 2 + (ty - own_px[f, 1]) ** 2)
                for j in range(state.shape[0]):
                    if j == i or state[j, _VALID] == 0.0:
                        continue
                    ox, oy = state[j, _RING_PX + 2 * f], state[j, _RING_PX + 2 * f + 1]
                    d_other = np.sqrt((tx - ox) ** 2 + (ty - oy) ** 2)
                    if (d_other <= explained_m * state[j, _PPM + f] and d_own >= own_far_m * own_ppm[f]
                            and d_own >= ratio * d_other):
                        inside = False
                        break
            p = probs[t, f] if inside else 0.0
            probs_out[kept, f] = p
            any_p = any_p or p > 0.0
        if any_p:
            tips_out[kept, 0], tips_out[kept, 1] = tx, ty
            areas_out[kept] = areas[t]
            index_out[kept] = t
            kept += 1
    return kept, n_occ


__all__ = ["EXPLAINED_M", "EXPLAINED_RATIO", "OWN_FAR_M", "ROW", "available", "projection_buffers"]
