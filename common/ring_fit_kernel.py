"""The ring fit (common/ring_fit.py, RingFit.fit) as one compiled loop (numba).

RingFit.fit is the reference: five fingers of a few cameras each are tiny arrays, so its
cost is numpy's fixed cost of about 150 calls per fit. This loop fits each finger in turn
with the same association, residuals, Jacobian, prior and Levenberg-Marquardt steps (4x4
systems by Gaussian elimination with partial pivoting, as LAPACK's), so it matches the
reference to rounding (tests/test_ring_fit_kernel.py: 1e-9; 1e-8 at the exact condition's
0.001 px, where the residuals are scaled by 1e6).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build, solve_pivoted

_solve4 = solve_pivoted  # a 4x4 solve, compiled into the loops by _build


_build = jitted_build(globals(), ("_solve4", "_ring_jacobian", "_associate", "_evaluate"), "_fit_loop")
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def _ring_jacobian(f, a, B0, B1, B2, origin, levers, D, ring, J):
    """RingFit.ring_and_jacobian of finger f at angles a (4,): ring (3,), J (3, 4 params)."""
    ca, sa = np.cos(a[0]), np.sin(a[0])
    l1, l2, l3 = a[1], a[1] + a[2], a[1] + a[2] + a[3]
    x2, y2 = levers[f, 2] * np.cos(l3), levers[f, 2] * np.sin(l3)
    x1, y1 = levers[f, 1] * np.cos(l2) + x2, levers[f, 1] * np.sin(l2) + y2
    x0, y0 = levers[f, 0] * np.cos(l1) + x1, levers[f, 0] * np.sin(l1) + y1
    u, w = x0, -y0
    for i in range(3):
        xa = B0[f, i] * ca + B1[f, i] * sa
        ring[i] = origin[f, i] + u * xa + w * B2[f, i]
        ya = B1[f, i] * ca - B0[f, i] * sa
        d0 = u * ya  # d ring / d angle: abduction, then the three flexions
        d1 = xa * -y0 + B2[f, i] * -x0
        d2 = xa * -y1 + B2[f, i] * -x1
        d3 = xa * -y2 + B2[f, i] * -x2
        for p in range(4):
            J[i, p] = d0 * D[f, p, 0] + d1 * D[f, p, 1] + d2 * D[f, p, 2] + d3 * D[f, p, 3]


def _associate(f, ring, origins, dirs, probs, focal, min_prob, gate2, feature, use):
    """RingFit.associate of finger f with its ring at `ring` (3,): feature (C,), use (C,)."""
    C, T = dirs.shape[0], dirs.shape[1]
    for c in range(C):
        r0, r1, r2 = ring[0] - origins[c, 0], ring[1] - origins[c, 1], ring[2] - origins[c, 2]
        rr = r0 * r0 + r1 * r1 + r2 * r2
        best, best_off = 0, np.inf
        for t in range(T):
            along = r0 * dirs[c, t, 0] + r1 * dirs[c, t, 1] + r2 * dirs[c, t, 2]
            if probs[c, t, f] >= min_prob and along > 0:
                off2 = (rr - along * along) / (along * along) * (focal[c] * focal[c])
                if off2 < best_off:
                    best, best_off = t, off2
        feature[c] = best
        use[c] = best_off <= gate2


def _evaluate(f, a, d, scale, origins, have_prior, mean, Pw, P, D, jacobian, B0, B1, B2, origin, levers,
              ring, Jr, g, H):
    """The fit's cost of finger f at angles a; with `jacobian` its gradient g (4,) and
    Gauss-Newton Hessian H (4, 4) in parameters."""
    _ring_jacobian(f, a, B0, B1, B2, origin, levers, D, ring, Jr)
    cost = 0.0
    if jacobian:
        g[:] = 0.0
        H[:, :] = 0.0
    for c in range(d.shape[0]):
        r0, r1, r2 = ring[0] - origins[c, 0], ring[1] - origins[c, 1], ring[2] - origins[c, 2]
        along = max(r0 * d[c, 0] + r1 * d[c, 1] + r2 * d[c, 2], 1e-6)
        k = scale[c] / along
        res = np.empty(3)
        res[0] = (r0 - along * d[c, 0]) * k
        res[1] = (r1 - along * d[c, 1]) * k
        res[2] = (r2 - along * d[c, 2]) * k
        cost += res[0] * res[0] + res[1] * res[1] + res[2] * res[2]
        if not jacobian:
            continue
        q = np.empty(4)
        for p in range(4):
            q[p] = d[c, 0] * Jr[0, p] + d[c, 1] * Jr[1, p] + d[c, 2] * Jr[2, p]
        Jc = np.empty((3, 4))
        for i in range(3):
            for p in range(4):
                Jc[i, p] = k * (Jr[i, p] - d[c, i] * q[p]) - (res[i] / along) * q[p]
        for p in range(4):
            g[p] += Jc[0, p] * res[0] + Jc[1, p] * res[1] + Jc[2, p] * res[2]
            for s in range(4):
                H[p, s] += Jc[0, p] * Jc[0, s] + Jc[1, p] * Jc[1, s] + Jc[2, p] * Jc[2, s]
    if have_prior:
        dev = np.empty(4)
        for i in range(4):
            dev[i] = a[i] - mean[f, i]
        pdev = np.empty(4)
        for i in range(4):
            pdev[i] = (Pw[f, i, 0] * dev[0] + Pw[f, i, 1] * dev[1] + Pw[f, i, 2] * dev[2]
                       + Pw[f, i, 3] * dev[3])
        cost += dev[0] * pdev[0] + dev[1] * pdev[1] + dev[2] * pdev[2] + dev[3] * pdev[3]
        if jacobian:
            for p in range(4):
                g[p] += (D[f, p, 0] * pdev[0] + D[f, p, 1] * pdev[1] + D[f, p, 2] * pdev[2]
                         + D[f, p, 3] * pdev[3])
                for s in range(4):
                    H[p, s] += P[f, p, s]
    return cost



def _fit_loop(angles, origins, dirs, probs, focal, have_prior, mean, Pw, P, have_targets, targets, sigma_px,
              gate_px, iterations, damping, min_prob, D, free, lo, hi, k_dip, B0, B1, B2, origin, levers,
              out, fitted):
    """RingFit.fit: out (5, 4) the fitted angles, fitted (5,) which fingers had a ring."""
    C, T = dirs.shape[0], dirs.shape[1]
    gate2 = gate_px * gate_px
    feature = np.empty(C, np.int64)
    use = np.empty(C, np.bool_)
    feature2 = np.empty(C, np.int64)
    use2 = np.empty(C, np.bool_)
    d = np.empty((C, 3))
    scale = np.empty(C)
    ring = np.empty(3)
    Jr = np.empty((3, 4))
    g, H = np.empty(4), np.empty((4, 4))
    g_t, H_t = np.empty(4), np.empty((4, 4))
    a = np.empty(4)
    trial = np.empty(4)
    A = np.empty((4, 4))
    rhs, step = np.empty(4), np.empty(4)
    for f in range(5):
        for i in range(4):
            out[f, i] = angles[f, i]
        fitted[f] = False
        if T == 0:
            continue
        for i in range(4):
            a[i] = angles[f, i]
        if f >= 1:
            a[3] = min(k_dip * a[2], hi[f, 3])
        _ring_jacobian(f, a, B0, B1, B2, origin, levers, D, ring, Jr)
        _associate(f, ring, origins, dirs, probs, focal, min_prob, gate2, feature, use)
        n_use, n_cand = 0, 0
        for c in range(C):
            n_use += use[c]
            for t in range(T):
                if probs[c, t, f] >= min_prob:
                    n_cand += 1
                    break
        if have_targets and n_use < n_cand and targets[f, 0] == targets[f, 0]:
            _associate(f, targets[f], origins, dirs, probs, focal, min_prob, gate2, feature2, use2)
            n_use2 = 0
            for c in range(C):
                n_use2 += use2[c]
            if n_use2 > n_use:
                for c in range(C):
                    use[c], feature[c] = use2[c], feature2[c]
                n_use = n_use2
        if n_use == 0:
            continue
        for c in range(C):
            for i in range(3):
                d[c, i] = dirs[c, feature[c], i]
            scale[c] = focal[c] / sigma_px if use[c] else 0.0
        cost = _evaluate(f, a, d, scale, origins, have_prior, mean, Pw, P, D, True, B0, B1, B2, origin,
                         levers, ring, Jr, g, H)
        lam = damping
        for it in range(iterations):
            for p in range(4):
                for s in range(4):
                    A[p, s] = H[p, s]
                A[p, p] += lam * H[p, p] + 1e-12 + (0.0 if free[f, p] else 1.0)
                rhs[p] = -g[p] if free[f, p] else 0.0
            _solve4(A, rhs, step)
            for i in range(4):
                v = a[i] + (D[f, 0, i] * step[0] + D[f, 1, i] * step[1] + D[f, 2, i] * step[2]
                            + D[f, 3, i] * step[3])
                trial[i] = min(max(v, lo[f, i]), hi[f, i])
            last = it + 1 == iterations
            cost_t = _evaluate(f, trial, d, scale, origins, have_prior, mean, Pw, P, D, not last, B0, B1, B2,
                               origin, levers, ring, Jr, g_t, H_t)
            better = cost_t < cost
            if better:
                a[:] = trial
            if last:
                break
            if better:
                cost = cost_t
                g[:] = g_t
                H[:, :] = H_t
                lam = max(lam / 10, 1e-9)
            else:
                lam = lam * 10
        fitted[f] = True
        for i in range(4):
            out[f, i] = a[i]


def fit(kernel, rf, angles, rays, prior_mean_rad, prior_precision, prior_weight, targets_root_m):
    """RingFit.fit by the compiled loop (`rf` the RingFit: its hand constants and config)."""
    cfg = rf.config
    have_prior = prior_mean_rad is not None and prior_precision is not None
    if have_prior:
        Pw = prior_weight * np.asarray(prior_precision, float)
        P = np.einsum("fpi,fij,fqj->fpq", rf._dirs, Pw, rf._dirs)
        mean = np.ascontiguousarray(prior_mean_rad, float)
    else:
        Pw = P = np.zeros((5, 4, 4))
        mean = np.zeros((5, 4))
    have_targets = targets_root_m is not None
    targets = np.ascontiguousarray(targets_root_m, float) if have_targets else np.zeros((5, 3))
    out, fitted = np.empty((5, 4)), np.empty(5, np.bool_)
    kernel(np.ascontiguousarray(angles, float), rays.origin_root_m, rays.dirs_root, rays.probs, rays.focal_px,
           have_prior, mean, np.ascontiguousarray(Pw), P, have_targets, targets, float(cfg.sigma_px),
           float(cfg.gate_px), int(cfg.iterations), float(cfg.damping), float(cfg.min_prob),
           *rf._kernel_consts, out, fitted)
    return out, fitted


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    z53, z544 = np.zeros((5, 3)), np.zeros((5, 4, 4))
    lim = np.full((5, 4), -1.0), np.ones((5, 4))
    kernel(np.zeros((5, 4)), np.zeros((1, 3)), np.ones((1, 1, 3)), np.ones((1, 1, 5)), np.ones(1), True,
           np.zeros((5, 4)), z544, z544, True, z53, 1.0, 8.0, 1, 1e-3, 0.15, z544 + 1.0,
           np.ones((5, 4), np.bool_), *lim, 0.6, z53, z53, z53, z53, z53 + 0.01, np.empty((5, 4)),
           np.empty(5, np.bool_))
