"""The marker pose's N-vector solution with its flip pairing (marker_pose._nvector_pairs) and
its four-corner Levenberg-Marquardt refinement (marker_pose._refine_lm) as compiled loops
(numba). The quartic's roots are the companion matrix's eigenvalues, as in the reference
(np.linalg.eigvals, here of the complex matrix: numba's needs the output's type).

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

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build, solve_pivoted

_solve_spd6 = solve_pivoted  # a 6x6 solve, compiled into the loops by _build


_build = jitted_build(globals(), ("_solve_spd6", "_normal"),
                      {"refine": "_refine_loop", "nvector": "_nvector_loop"})
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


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
    kernel["refine"](np.ascontiguousarray(pose, float), np.ascontiguousarray(obs, float), obj,
                     int(iterations), out_pose, out_cost)
    return out_pose, out_cost


def nvector_pairs(kernel, obs: np.ndarray, side: float):
    """marker_pose._nvector_pairs by the compiled loop: marker2cam (n, 2, 4, 4), valid (n, 2),
    D error (n, 2)."""
    n = len(obs)
    pose, valid, err = np.empty((n, 2, 4, 4)), np.empty((n, 2), np.bool_), np.empty((n, 2))
    kernel["nvector"](np.ascontiguousarray(obs, float), float(side), pose, valid, err)
    return pose, valid, err


def _nvector_loop(obs, side, out_pose, out_valid, out_err):
    """_nvector_solutions and _flip_pair per marker: corners (n, 4, 2) -> the best root and its
    flip (marker2cam, valid, D error; invalid slots hold unspecified poses and inf)."""
    m = np.empty((4, 3))
    M = np.zeros((4, 4), np.complex128)
    poses = np.empty((4, 4, 4))
    d_err = np.empty(4)
    real = np.empty(4, np.bool_)
    tilt = np.empty((4, 3))
    for e in range(obs.shape[0]):
        for c in range(4):  # N-vectors (eq 1, f = 1) of A, B, C, D
            x, y = obs[e, c, 0], obs[e, c, 1]
            nrm = np.sqrt(x * x + y * y + 1.0)
            m[c, 0], m[c, 1], m[c, 2] = x / nrm, y / nrm, 1.0 / nrm
        P = Q = S = 0.0
        for i in range(3):
            P += (m[0, i] - m[1, i]) ** 2
            Q += (m[1, i] - m[2, i]) ** 2
            S += (m[0, i] - m[2, i]) ** 2
        P, Q, S = 0.5 * P, 0.5 * Q, 0.5 * S
        scale = np.sqrt(S)
        d0, n0, d1, n1 = Q - S, S - P - Q, 1.0 - S, S - P
        g0, g1, g2 = 2.0 * (P - Q), 2.0 * P, 1.0
        sd1, sn1, sg1, sg2 = d1 * scale, n1 * scale, g1 * scale, g2 * scale * scale
        # g D^2 - 2 Q N D - N^2 in v (u = scale v), low -> high degree.
        c0 = g0 * d0 * d0 - 2.0 * Q * n0 * d0 - n0 * n0
        c1 = g0 * 2.0 * d0 * sd1 + sg1 * d0 * d0 - 2.0 * Q * (n0 * sd1 + sn1 * d0) - 2.0 * n0 * sn1
        c2 = g0 * sd1 * sd1 + sg1 * 2.0 * d0 * sd1 + sg2 * d0 * d0 - 2.0 * Q * sn1 * sd1 - sn1 * sn1
        c3 = sg1 * sd1 * sd1 + sg2 * 2.0 * d0 * sd1
        c4 = sg2 * sd1 * sd1
        mon0, mon1, mon2, mon3 = c0 / c4, c1 / c4, c2 / c4, c3 / c4
        if not (scale > 1e-12 and np.isfinite(mon0 + mon1 + mon2 + mon3 + 1.0) and abs(c4) > 1e-300):
            mon0, mon1, mon2, mon3 = 1.0, 0.0, 0.0, 0.0  # harmless v^4 + 1; no valid solution
            scale = np.nan
        M[:, :] = 0.0
        M[1, 0] = M[2, 1] = M[3, 2] = 1.0
        M[0, 3], M[1, 3], M[2, 3], M[3, 3] = -mon0, -mon1, -mon2, -mon3
        roots = np.linalg.eigvals(M)
        for k in range(4):
            xr = roots[k].real
            real[k] = abs(roots[k].imag) <= 1e-7 * max(1.0, abs(xr))
            u = xr * scale
            a = 1.0 + u
            c = 1.0 + (n0 + n1 * u) / (d0 + d1 * u)
            ab2 = bc2 = 0.0
            ab, bc, apc = np.empty(3), np.empty(3), np.empty(3)
            for i in range(3):
                ab[i] = m[1, i] - a * m[0, i]
                bc[i] = c * m[2, i] - m[1, i]
                apc[i] = a * m[0, i] + c * m[2, i]
                ab2 += ab[i] * ab[i]
                bc2 += bc[i] * bc[i]
            r_b = side * np.sqrt(2.0 / (ab2 + bc2))
            nab = np.sqrt(ab2)
            xa = ab / nab
            dot = bc[0] * xa[0] + bc[1] * xa[1] + bc[2] * xa[2]
            ya = bc - dot * xa
            ya = ya / np.sqrt(ya[0] * ya[0] + ya[1] * ya[1] + ya[2] * ya[2])
            nz = np.empty(3)
            nz[0] = ya[1] * xa[2] - ya[2] * xa[1]
            nz[1] = ya[2] * xa[0] - ya[0] * xa[2]
            nz[2] = ya[0] * xa[1] - ya[1] * xa[0]
            origin = 0.5 * r_b * apc
            for i in range(3):
                poses[k, i, 0], poses[k, i, 1] = xa[i], -ya[i]
                poses[k, i, 2], poses[k, i, 3] = nz[i], origin[i]
                poses[k, 3, i] = 0.0
            poses[k, 3, 3] = 1.0
            pd = apc - m[1]
            rx, ry = pd[0] / pd[2] - obs[e, 3, 0], pd[1] / pd[2] - obs[e, 3, 1]
            de = np.sqrt(rx * rx + ry * ry)
            facing = nz[0] * origin[0] + nz[1] * origin[1] + nz[2] * origin[2]
            ok = min(a, c) > 0 and r_b > 0 and facing < 0 and np.isfinite(de)
            d_err[k] = de if ok else np.inf
            oo = origin[0] * origin[0] + origin[1] * origin[1] + origin[2] * origin[2]
            for i in range(3):
                tilt[k, i] = nz[i] * oo - facing * origin[i]
        # _flip_pair: slot 0 the smallest D error (real roots first), slot 1 the best tilted to
        # the other side of the line of sight (the flip), then real roots.
        first, best0 = 0, np.inf
        for k in range(4):
            key = d_err[k] + (0.0 if real[k] else 1e6)
            if key < best0 or (k == 0):
                first, best0 = k, key
        second, best1 = 0, np.inf
        for k in range(4):
            if k == first:
                key = np.inf
            else:
                opp = (tilt[k, 0] * tilt[first, 0] + tilt[k, 1] * tilt[first, 1]
                       + tilt[k, 2] * tilt[first, 2]) < 0
                key = d_err[k] + (0.0 if real[k] else 1e3) + (0.0 if opp else 1e6)
            if key < best1 or k == 0:
                second, best1 = k, key
        for slot in range(2):
            k = first if slot == 0 else second
            best = best0 if slot == 0 else best1
            out_pose[e, slot] = poses[k]
            out_valid[e, slot] = np.isfinite(best)
            out_err[e, slot] = d_err[k] if np.isfinite(best) else np.inf


def _warm_up(kernels) -> None:
    """One tiny call each, so that compiling (or loading the cached machine code) happens when
    the kernels are loaded, not in a tracker's first frame set."""
    pose = np.eye(4)[None].copy()
    pose[0, 2, 3] = 1.0
    kernels["refine"](pose, np.zeros((1, 4, 2)), np.ones((4, 2)) * 0.01, 1, np.empty((1, 4, 4)), np.empty(1))
    corners = np.array([[[-0.01, 0.01], [0.01, 0.01], [0.01, -0.01], [-0.01, -0.01]]])
    kernels["nvector"](corners, 0.03, np.empty((1, 2, 4, 4)), np.empty((1, 2), np.bool_), np.empty((1, 2)))
