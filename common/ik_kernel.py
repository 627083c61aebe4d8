"""Compiled loops (numba) of the hypothesis search's inverse kinematics: the thumb's table
lookup with its damped least-squares refinement (ik.ThumbIK.solve), the finger
error-model IK (ik.FingerIK.solve) and the sampling of the rays inside each finger's reach
(ik.ray_samples_batch).

The numpy code in common/ik.py is the reference: for the few hundred targets of a frame set
its cost is numpy's fixed cost per call (about 40 calls per solve), not arithmetic. These
loops walk each target once in the same arithmetic (the table search in float32 as the
reference's), so they match it to rounding (tests/test_ik_kernel.py: 1e-9).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_build = jitted_build(globals(), ("_thumb_refine_one",),
                      {"thumb": "_thumb_loop", "finger": "_finger_loop", "rays": "_ray_samples_loop"})
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def _thumb_refine_one(a0, a1, a2, a3, q0, q1, q2, L1, L2, r, lo, hi, lam, iterations, out):
    """ThumbIK._refine of one posture towards one base-frame target: out[:4] the angles,
    out[4] the residual (m)."""
    for it in range(iterations + 1):
        # ThumbIK._ring_offsets: link angles, levers along x (u) and below it (h).
        l1, l2, l3 = a1, a1 + a2, a1 + a2 + a3
        c1, c2, c3 = np.cos(l1), np.cos(l2), np.cos(l3)
        s1, s2, s3 = np.sin(l1), np.sin(l2), np.sin(l3)
        u2, h2 = r * c3, r * s3
        u1, h1 = L2 * c2 + u2, L2 * s2 + h2
        u0, h0 = L1 * c1 + u1, L1 * s1 + h1
        c, s = np.cos(a0), np.sin(a0)
        ex = q0 * c + q1 * s - u0
        ey = q1 * c - q0 * s
        ez = q2 + h0
        if it == iterations:
            out[0], out[1], out[2], out[3] = a0, a1, a2, a3
            out[4] = np.sqrt(ex * ex + ey * ey + ez * ez)
            return
        a_xx = h0 * h0 + h1 * h1 + h2 * h2 + lam
        a_zz = u0 * u0 + u1 * u1 + u2 * u2 + lam
        a_xz = u0 * h0 + u1 * h1 + u2 * h2
        det = a_xx * a_zz - a_xz * a_xz
        zx_neg = (a_xz * ez - a_zz * ex) / det
        zz_neg = (a_xz * ex - a_xx * ez) / det
        a0 = min(max(a0 + u0 * ey / (u0 * u0 + lam), lo[0]), hi[0])
        a1 = min(max(a1 + (h0 * zx_neg + u0 * zz_neg), lo[1]), hi[1])
        a2 = min(max(a2 + (h1 * zx_neg + u1 * zz_neg), lo[2]), hi[2])
        a3 = min(max(a3 + (h2 * zx_neg + u2 * zz_neg), lo[3]), hi[3])


def _thumb_loop(targets, distance, ring_f32, angles_by_joint, base_m, base_rot, window, seeds, L1, L2, r,
                lo, hi, lam, iterations, tie_m, out_angles, out_residual):
    """ThumbIK.solve of targets (n, 3) in the root frame."""
    n_table = distance.shape[0]
    w = min(window, n_table)
    n_seeds = min(seeds, w)
    err = np.empty(w, np.float32)
    best = np.empty(n_seeds, np.int64)
    res = np.empty((n_seeds, 5))
    for i in range(targets.shape[0]):
        d0, d1, d2 = targets[i, 0] - base_m[0], targets[i, 1] - base_m[1], targets[i, 2] - base_m[2]
        centre = np.searchsorted(distance, np.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
        start = min(max(centre - w // 2, 0), n_table - w)
        t0, t1, t2 = np.float32(targets[i, 0]), np.float32(targets[i, 1]), np.float32(targets[i, 2])
        # Slices of the window: the loop then vectorises (measured: the thumb IK 12% faster).
        r0, r1, r2 = ring_f32[0, start:start + w], ring_f32[1, start:start + w], ring_f32[2, start:start + w]
        for j in range(w):
            x = r0[j] - t0
            y = r1[j] - t1
            z = r2[j] - t2
            err[j] = x * x + y * y + z * z
        if n_seeds == 2:  # one pass for the two smallest (the hypothesis search's setting)
            b0, b1 = 0, -1
            for j in range(1, w):
                if err[j] < err[b0]:
                    b0, b1 = j, b0
                elif b1 < 0 or err[j] < err[b1]:
                    b1 = j
            best[0], best[1] = b0, b1
        else:
            for k in range(n_seeds):  # the first of equal errors, as argmin
                b = 0
                for j in range(1, w):
                    if err[j] < err[b]:
                        b = j
                best[k] = b
                err[b] = np.inf
        q0 = d0 * base_rot[0, 0] + d1 * base_rot[1, 0] + d2 * base_rot[2, 0]  # (t - base) @ base_rot
        q1 = d0 * base_rot[0, 1] + d1 * base_rot[1, 1] + d2 * base_rot[2, 1]
        q2 = d0 * base_rot[0, 2] + d1 * base_rot[1, 2] + d2 * base_rot[2, 2]
        for k in range(n_seeds):
            e = start + best[k]
            _thumb_refine_one(angles_by_joint[0, e], angles_by_joint[1, e], angles_by_joint[2, e],
                              angles_by_joint[3, e], q0, q1, q2, L1, L2, r, lo, hi, lam, iterations, res[k])
        best_res = res[0, 4]
        for k in range(1, n_seeds):
            best_res = min(best_res, res[k, 4])
        for k in range(n_seeds):  # the nearest seed within `tie_m` of the best residual
            if res[k, 4] <= best_res + tie_m:
                out_angles[i, :] = res[k, :4]
                out_residual[i] = res[k, 4]
                break
        else:  # NaN residuals: the first seed, as argmax of no tie
            out_angles[i, :] = res[0, :4]
            out_residual[i] = res[0, 4]


def _finger_loop(fingers, targets, root2base_rot, root2base_m, abd_lo, abd_hi, mcp_lo, mcp_hi, reach_max,
                 G_cat, pip_cat, g_shift, H_coef, dH_coef, dG0, pip_max, angle_mult, L1, L2, r, g, k,
                 newton_iterations, done_step, out_angles, out_residual, out_inside):
    """FingerIK.solve of targets (n, 3) in the root frame, fingers (n,) in 1..4."""
    for i in range(targets.shape[0]):
        f = fingers[i]
        t0, t1, t2 = targets[i, 0], targets[i, 1], targets[i, 2]
        q0 = root2base_rot[f, 0, 0] * t0 + root2base_rot[f, 0, 1] * t1 + root2base_rot[f, 0, 2] * t2 \
            + root2base_m[f, 0]
        q1 = root2base_rot[f, 1, 0] * t0 + root2base_rot[f, 1, 1] * t1 + root2base_rot[f, 1, 2] * t2 \
            + root2base_m[f, 1]
        q2 = root2base_rot[f, 2, 0] * t0 + root2base_rot[f, 2, 1] * t1 + root2base_rot[f, 2, 2] * t2 \
            + root2base_m[f, 2]
        abd = np.arctan2(q1, q0)
        if abd < abd_lo[f] or abd > abd_hi[f]:
            abd = np.arctan2(-q1, -q0)  # the finger curled past 90 deg
        ca, sa = np.cos(abd), np.sin(abd)
        u = q0 * ca + q1 * sa
        v = q1 * ca - q0 * sa
        mcp_straight = np.arctan2(-q2, u)
        d = np.sqrt(u * u + q2 * q2)
        # FingerIK._pip_from_distance: table interpolation, then Newton on G(pip) = sqrt(H).
        d0 = reach_max[f]
        dm = min(d, d0)
        G_target = np.sqrt(max(d0 * d0 - dm * dm, 0.0))
        x = G_target + f * g_shift  # np.interp(x, G_cat, pip_cat), by binary search
        j = np.searchsorted(G_cat, x, side="right") - 1
        if j < 0:
            pip = pip_cat[0]
        elif j >= G_cat.shape[0] - 1:
            pip = pip_cat[G_cat.shape[0] - 1]
        else:
            pip = (pip_cat[j + 1] - pip_cat[j]) / (G_cat[j + 1] - G_cat[j]) * (x - G_cat[j]) + pip_cat[j]
        for _ in range(newton_iterations):
            s0 = np.sin(angle_mult[0] * pip)
            s1 = np.sin(angle_mult[1] * pip)
            s2 = np.sin(angle_mult[2] * pip)
            H = H_coef[0, f] * (s0 * s0) + H_coef[1, f] * (s1 * s1) + H_coef[2, f] * (s2 * s2)
            dH = dH_coef[0, f] * np.sin(angle_mult[3] * pip) + dH_coef[1, f] * np.sin(angle_mult[4] * pip) \
                + dH_coef[2, f] * np.sin(angle_mult[5] * pip)
            G = np.sqrt(H)
            dG = dH / (2.0 * max(G, 1e-300)) if G > 1e-12 else dG0[f]
            new_pip = min(max(pip - (G - G_target) / dG, 0.0), pip_max[f])
            step = abs(new_pip - pip)
            pip = new_pip
            if step < done_step:
                break
        l1, l2, rr = L1[f], L2[f], r[f]
        along = l1 + l2 * np.cos(pip) + rr * np.cos(g * pip)
        across = l2 * np.sin(pip) + rr * np.sin(g * pip)
        mcp = (mcp_straight - np.arctan2(across, along) + np.pi) % (2.0 * np.pi) - np.pi
        out_angles[i, 0], out_angles[i, 1], out_angles[i, 2], out_angles[i, 3] = abd, mcp, pip, k * pip
        reach = np.sqrt(along * along + across * across)
        out_residual[i] = np.sqrt((d - reach) ** 2 + v * v)
        out_inside[i] = (abd >= abd_lo[f] - 1e-9 and abd <= abd_hi[f] + 1e-9
                         and mcp >= mcp_lo[f] - 1e-9 and mcp <= mcp_hi[f] + 1e-9)


def _ray_samples_loop(fingers, origins, dirs, reach, base_m, step):
    """ik.ray_samples_batch: the ray index (n,), distance t (n,) and point (n, 3) of every
    sample of the (finger, ray) pairs, in the reference's order and arithmetic."""
    m = fingers.shape[0]
    unit = np.empty((m, 3))
    start = np.empty((m, 2))
    count = np.zeros((m, 2), np.int64)
    total = 0
    for i in range(m):
        f = fingers[i]
        d0, d1, d2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        norm = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0, d1, d2 = d0 / norm, d1 / norm, d2 / norm
        unit[i, 0], unit[i, 1], unit[i, 2] = d0, d1, d2
        o0, o1, o2 = origins[i, 0] - base_m[f, 0], origins[i, 1] - base_m[f, 1], origins[i, 2] - base_m[f, 2]
        b = (o0 * d0 + o2 * d2) + o1 * d1  # the order of numpy's einsum over 3 (tangent rays amplify it)
        c0 = (o0 * o0 + o2 * o2) + o1 * o1
        r_in, r_out = reach[f, 0], reach[f, 1]
        disc_out = b * b - (c0 - r_out * r_out)
        disc_in = b * b - (c0 - r_in * r_in)
        if not disc_out >= 0.0:
            continue
        s_out = np.sqrt(disc_out)
        hits_in = disc_in >= 0.0 and r_in > 0.0
        s_in = np.sqrt(disc_in) if hits_in else 0.0
        # Up to two intervals: [outer entry, inner entry] and [inner exit, outer exit].
        a0 = max(-b - s_out, 0.0)
        e0 = -b - s_in if hits_in else s_out - b
        a1 = max(s_in - b, 0.0) if hits_in else np.inf
        e1 = s_out - b
        if e0 > a0:
            start[i, 0] = a0
            count[i, 0] = np.int64(np.floor((e0 - a0 + 1e-12) / step)) + 1
        if e1 > a1:
            start[i, 1] = a1
            count[i, 1] = np.int64(np.floor((e1 - a1 + 1e-12) / step)) + 1
        total += count[i, 0] + count[i, 1]
    ray = np.empty(total, np.int64)
    t = np.empty(total)
    pts = np.empty((total, 3))
    n = 0
    for i in range(m):
        for part in range(2):
            for k in range(count[i, part]):
                tk = start[i, part] + k * step
                ray[n], t[n] = i, tk
                for c in range(3):
                    pts[n, c] = origins[i, c] + tk * unit[i, c]
                n += 1
    return ray, t, pts


def _warm_up(kernels: dict) -> None:
    """One tiny call of each, so that compiling (or loading the cached machine code) happens
    when the kernels are loaded, not in a tracker's first frame set."""
    lim = np.array([-1.0, -1.0, -1.0, -1.0]), np.ones(4)
    kernels["thumb"](np.zeros((1, 3)), np.array([0.0, 0.1]), np.zeros((3, 2), np.float32), np.zeros((4, 2)),
                     np.zeros(3), np.eye(3), 2, 1, 0.04, 0.03, 0.02, *lim, 1e-6, 2, 1e-9, np.empty((1, 4)),
                     np.empty(1))
    z5 = np.zeros(5)
    kernels["finger"](np.ones(1, np.int64), np.ones((1, 3)), np.zeros((5, 3, 3)), np.zeros((5, 3)), -z5 - 1,
                      z5 + 1, -z5 - 1, z5 + 1, z5 + 0.1, np.array([0.0, 1.0]), np.array([0.0, 1.0]), 10.0,
                      np.ones((3, 5)), np.ones((3, 5)), z5 + 1, z5 + 1, np.ones(6), z5 + 0.04, z5 + 0.03,
                      z5 + 0.02, 1.6, 0.6, 2, 1e-9, np.empty((1, 4)), np.empty(1), np.empty(1, np.bool_))
    kernels["rays"](np.zeros(1, np.int64), np.zeros((1, 3)), np.ones((1, 3)), np.ones((5, 2)),
                    np.zeros((5, 3)), 0.002)
