"""The four-corner Levenberg-Marquardt refinement of marker poses (marker_pose._refine_lm) as
one compiled loop (numba).

marker_pose._refine_lm is the reference: a tracker refines two candidates per seen marker,
so its cost is numpy's fixed cost per call (about 25 calls per iteration, 6 iterations).
This loop refines each pose in turn with the same residuals, Jacobian (the update
R <- cayley(-w) R, t <- t - dt), Marquardt damping and acceptance test, the 6x6 systems by
Gaussian elimination with partial pivoting (as LAPACK's), so it matches the reference to
rounding (tests/test_marker_pose.py: corner errors to 1e-12 in normalised units; poses to
1e-7, as where the error is nearly flat the last steps are ~1e-8 and rounding changes them).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import os

import numpy as np

_KERNEL = None
_ERROR: str | None = None


def available() -> bool:
    """True when the compiled refinement can be used (numba importable, not switched off)."""
    return _load() is not None


def _load():
    global _KERNEL, _ERROR
    if _KERNEL is not None or _ERROR is not None:
        return _KERNEL
    if os.environ.get("HANDTRACK_KERNEL", "").lower() == "numpy":
        _ERROR = "switched off by HANDTRACK_KERNEL=numpy"
        return None
    try:
        import numba
    except ImportError as exc:  # pragma: no cover - numba is a pinned dependency
        _ERROR = f"numba not importable ({exc})"
        return None
    jit = numba.njit(cache=True, nogil=True)
    g = globals()
    for name in ("_normal", "_solve_spd6"):
        g[name] = jit(g[name])
    kernel = jit(_refine_loop)
    _warm_up(kernel)
    _KERNEL = kernel
    return _KERNEL


def _normal(R, t, obj, obs, N):
    """marker_pose._normal_equations of one pose (R (3, 3), t (3,)) against its corners obs
    (4, 2): fills N (7, 7) = [J | r]^T [J | r]; returns the cost r^T r (NaN when a corner is
    not in front of the camera, z <= 1e-9)."""
    for a in range(7):
        for b in range(7):
            N[a, b] = 0.0
    behind = False
    row = np.empty(7)
    for c in range(4):
        ox, oy = obj[c, 0], obj[c, 1]  # z = 0 on the marker
        rx = R[0, 0] * ox + R[0, 1] * oy
        ry = R[1, 0] * ox + R[1, 1] * oy
        rz = R[2, 0] * ox + R[2, 1] * oy
        x, y, z = rx + t[0], ry + t[1], rz + t[2]
        if not z > 1e-9:
            behind = True
        iz = 1.0 / z
        u, v = x * iz, y * iz
        for k in range(2):
            if k == 0:  # du = (-u ry, rz + u rx, -ry, 1, 0, -u) / z
                row[0], row[1], row[2] = -u * ry * iz, (rz + u * rx) * iz, -ry * iz
                row[3], row[4], row[5] = iz, 0.0, -u * iz
                row[6] = u - obs[c, 0]
            else:  # dv = (-v ry - rz, v rx, rx, 0, 1, -v) / z
                row[0], row[1], row[2] = (-v * ry - rz) * iz, v * rx * iz, rx * iz
                row[3], row[4], row[5] = 0.0, iz, -v * iz
                row[6] = v - obs[c, 1]
            for a in range(7):
                for b in range(7):
                    N[a, b] += row[a] * row[b]
    if behind:
        N[6, 6] = np.nan
    return N[6, 6]


def _solve_spd6(A, b, x):
    """x = A^-1 b for 6x6 A: Gaussian elimination with partial pivoting (A, b overwritten)."""
    n = 6
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(A[r, col]) > abs(A[piv, col]):
                piv = r
        if piv != col:
            for s in range(n):
                A[col, s], A[piv, s] = A[piv, s], A[col, s]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            m = A[r, col] / A[col, col]
            for s in range(col, n):
                A[r, s] -= m * A[col, s]
            b[r] -= m * b[col]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for s in range(r + 1, n):
            acc -= A[r, s] * x[s]
        x[r] = acc / A[r, r]


def _refine_loop(pose, obs, obj, iterations, out_pose, out_cost):
    """_refine_lm of poses (m, 4, 4) against corners (m, 4, 2)."""
    N, N_new = np.empty((7, 7)), np.empty((7, 7))
    A, b, step = np.empty((6, 6)), np.empty(6), np.empty(6)
    R, t = np.empty((3, 3)), np.empty(3)
    R_new, t_new = np.empty((3, 3)), np.empty(3)
    for e in range(pose.shape[0]):
        for i in range(3):
            for j in range(3):
                R[i, j] = pose[e, i, j]
            t[i] = pose[e, i, 3]
        cost = _normal(R, t, obj, obs[e], N)
        if not np.isfinite(cost):  # not finite or a corner behind: NaN, cost inf
            out_pose[e] = np.nan
            out_cost[e] = np.inf
            continue
        lam = 1e-3
        for _ in range(iterations):
            for i in range(6):
                for j in range(6):
                    A[i, j] = N[i, j]
                A[i, i] += (N[i, i] + 1e-12) * lam
                b[i] = N[i, 6]
            _solve_spd6(A, b, step)
            # Cayley rotation of -w: the quaternion (-w / 2, 1), normalised.
            qx, qy, qz, qw = -0.5 * step[0], -0.5 * step[1], -0.5 * step[2], 1.0
            n2 = qx * qx + qy * qy + qz * qz + qw * qw
            xx, yy, zz, ww = qx * qx, qy * qy, qz * qz, qw * qw
            Q00, Q01, Q02 = ww + xx - yy - zz, 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)
            Q10, Q11, Q12 = 2 * (qx * qy + qz * qw), ww - xx + yy - zz, 2 * (qy * qz - qx * qw)
            Q20, Q21, Q22 = 2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), ww - xx - yy + zz
            for j in range(3):
                R_new[0, j] = (Q00 / n2) * R[0, j] + (Q01 / n2) * R[1, j] + (Q02 / n2) * R[2, j]
                R_new[1, j] = (Q10 / n2) * R[0, j] + (Q11 / n2) * R[1, j] + (Q12 / n2) * R[2, j]
                R_new[2, j] = (Q20 / n2) * R[0, j] + (Q21 / n2) * R[1, j] + (Q22 / n2) * R[2, j]
            for i in range(3):
                t_new[i] = t[i] - step[3 + i]
            cost_new = _normal(R_new, t_new, obj, obs[e], N_new)
            if cost_new < cost:  # False for NaN: a corner behind
                R[:, :] = R_new
                t[:] = t_new
                N[:, :] = N_new
                cost = cost_new
                lam *= 0.1
            else:
                lam *= 10.0
        for i in range(3):
            for j in range(3):
                out_pose[e, i, j] = R[i, j]
            out_pose[e, i, 3] = t[i]
            out_pose[e, 3, i] = 0.0
        out_pose[e, 3, 3] = 1.0
        out_cost[e] = cost


def refine(kernel, pose: np.ndarray, obs: np.ndarray, side: float, iterations: int):
    """_refine_lm by the compiled loop: refined poses (m, 4, 4) and costs (m,)."""
    h = 0.5 * side
    obj = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    out_pose, out_cost = np.empty((len(pose), 4, 4)), np.empty(len(pose))
    kernel(np.ascontiguousarray(pose, float), np.ascontiguousarray(obs, float), obj, int(iterations),
           out_pose, out_cost)
    return out_pose, out_cost


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    pose = np.eye(4)[None].copy()
    pose[0, 2, 3] = 1.0
    kernel(pose, np.zeros((1, 4, 2)), np.ones((4, 2)) * 0.01, 1, np.empty((1, 4, 4)), np.empty(1))
