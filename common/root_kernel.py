"""The multi-camera root refinement (hypotheses.refine_root_world: Levenberg-Marquardt on the
6-DOF root pose over all cameras' palm-marker corners, with the root prior) as one compiled
loop (numba).

hypotheses.refine_root_world is the reference: its cost is numpy's fixed cost per call
(about 60 calls per residual evaluation of the pose and its 6 forward-difference variants,
three evaluations per refinement), 1-1.5 ms per frame set in which more than one camera
sees a palm marker. This loop evaluates the same residuals (CameraModel's distortion model,
the prior's rotation vector by the same quaternion formula as geometry's), the same
forward-difference Jacobian, Marquardt damping and acceptance test, and solves the 6x6
systems by Gaussian elimination with partial pivoting (as LAPACK's). The forward
differences (eps 1e-6) scale rounding by 1e6 in the Jacobian, so poses match the reference
to about 1e-9 (tests/test_hypotheses.py: 1e-8, the RMS to 1e-7 px; on the tracker's
evaluation sequences the reported poses to < 1e-7).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build, solve_pivoted

_solve6 = solve_pivoted  # compiled into the loop by _build


_build = jitted_build(globals(), (
    "_solve6", "_rotvec_of_relative", "_residuals", "_evaluate", "_rotvec_to_matrix"),
    ("_refine_loop", "_rms_loop"))  # refine, rms
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loop can be used
_load = _LOADER.get


def _rotvec_of_relative(R, P, out, o):
    """out[o:o + 3] = matrix_to_rotvec(R^T P) (geometry's quaternion formula)."""
    m = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            m[i, j] = R[0, i] * P[0, j] + R[1, i] * P[1, j] + R[2, i] * P[2, j]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2],
                                                   m[2, 0], m[2, 1], m[2, 2])
    pivots = (1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22)
    best = 0
    for k in range(1, 4):
        if pivots[k] > pivots[best]:
            best = k
    p = np.sqrt(max(pivots[best], 0.0)) / 2
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    s21, s02, s10 = m21 + m12, m02 + m20, m10 + m01
    if best == 0:
        q0, q1, q2, q3 = d21 / (4 * p), d02 / (4 * p), d10 / (4 * p), p
    elif best == 1:
        q0, q1, q2, q3 = p, s10 / (4 * p), s02 / (4 * p), d21 / (4 * p)
    elif best == 2:
        q0, q1, q2, q3 = s10 / (4 * p), p, s21 / (4 * p), d02 / (4 * p)
    else:
        q0, q1, q2, q3 = s02 / (4 * p), s21 / (4 * p), p, d10 / (4 * p)
    if q3 < 0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    norm = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q0, q1, q2, q3 = q0 / norm, q1 / norm, q2 / norm, q3 / norm
    s = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    scale = 2.0 if s < 1e-12 else 2.0 * np.arctan2(s, q3) / max(s, 1e-12)
    out[o], out[o + 1], out[o + 2] = q0 * scale, q1 * scale, q2 * scale


def _rotvec_to_matrix(x, y, z, out):
    """geometry.rotvec_to_matrix of one rotation vector into out (3, 3)."""
    theta2 = x * x + y * y + z * z
    theta = np.sqrt(theta2)
    if theta < 1e-8:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / (theta * theta)
    out[0, 0], out[0, 1], out[0, 2] = 1.0 + b * (-z * z - y * y), -a * z + b * (y * x), a * y + b * (z * x)
    out[1, 0], out[1, 1], out[1, 2] = a * z + b * (x * y), 1.0 + b * (-z * z - x * x), -a * x + b * (z * y)
    out[2, 0], out[2, 1], out[2, 2] = -a * y + b * (x * z), a * x + b * (y * z), 1.0 + b * (-y * y - x * x)


def _residuals(R, t, obj, px, W, focal, center, dist, use_k3, rational, tangential, has_prior, P,
               sigma_rad, sigma_m, corner_sigma, out):
    """refine_root_world's residuals of one root2world (R, t) into out: the corners' (marker,
    corner, x/y) pixel errors over corner_sigma, then the prior's rotation and translation."""
    k = obj.shape[0]
    M = np.empty((3, 4))
    n = 0
    for mk in range(k):
        for i in range(3):  # world2cam rows @ root2world
            for j in range(3):
                M[i, j] = W[mk, i, 0] * R[0, j] + W[mk, i, 1] * R[1, j] + W[mk, i, 2] * R[2, j]
            M[i, 3] = W[mk, i, 0] * t[0] + W[mk, i, 1] * t[1] + W[mk, i, 2] * t[2] + W[mk, i, 3]
        k1, k2, p1, p2, k3 = dist[mk, 0], dist[mk, 1], dist[mk, 2], dist[mk, 3], dist[mk, 4]
        k4, k5, k6 = dist[mk, 5], dist[mk, 6], dist[mk, 7]
        for c in range(4):
            o0, o1, o2, o3 = obj[mk, 0, c], obj[mk, 1, c], obj[mk, 2, c], obj[mk, 3, c]
            p0 = M[0, 0] * o0 + M[0, 1] * o1 + M[0, 2] * o2 + M[0, 3] * o3
            pp1 = M[1, 0] * o0 + M[1, 1] * o1 + M[1, 2] * o2 + M[1, 3] * o3
            z = M[2, 0] * o0 + M[2, 1] * o1 + M[2, 2] * o2 + M[2, 3] * o3
            if z > 0:
                x, y = p0 / z, pp1 / z
            else:
                x, y = np.nan, np.nan
            r2 = x * x + y * y
            if use_k3:
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            else:
                radial = 1.0 + r2 * (k1 + r2 * k2)
            if rational:
                radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            xd, yd = x * radial, y * radial
            if tangential:
                xy2 = 2.0 * x * y
                xd = xd + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
                yd = yd + p1 * (r2 + 2.0 * y * y) + p2 * xy2
            out[n] = (xd * focal[mk, 0] + center[mk, 0] - px[mk, c, 0]) / corner_sigma
            out[n + 1] = (yd * focal[mk, 1] + center[mk, 1] - px[mk, c, 1]) / corner_sigma
            n += 2
    if has_prior:
        _rotvec_of_relative(R, P, out, n)
        for i in range(3):
            out[n + i] = out[n + i] / sigma_rad
            out[n + 3 + i] = (t[i] - P[i, 3]) / sigma_m


def _evaluate(R, t, fd_rot, fd_delta, Rv, tv, args, res):
    """The residuals (rows of res) of the pose and its variants rot(delta_w) R, t + delta_t."""
    for v in range(fd_rot.shape[0]):
        for i in range(3):
            for j in range(3):
                Rv[i, j] = fd_rot[v, i, 0] * R[0, j] + fd_rot[v, i, 1] * R[1, j] + fd_rot[v, i, 2] * R[2, j]
            tv[i] = t[i] + fd_delta[v, 3 + i]
        _residuals(Rv, tv, *args, res[v])


def _refine_loop(T0, obj, px, W, focal, center, dist, use_k3, rational, tangential, has_prior, P, sigma_rad,
                 sigma_m, corner_sigma, iterations, damping, fd_rot, fd_delta, fd_eps, out_T):
    """refine_root_world from T0 (4, 4): the pose into out_T, returns the corners' RMS (px)."""
    n_res = 8 * obj.shape[0] + (6 if has_prior else 0)
    V = fd_rot.shape[0]  # the pose and its 6 variants
    r, r_new = np.empty((V, n_res)), np.empty((V, n_res))
    R, t = np.empty((3, 3)), np.empty(3)
    Rv, tv = np.empty((3, 3)), np.empty(3)
    R_new, t_new, dR = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    J = np.empty((n_res, 6))
    A, g, step = np.empty((6, 6)), np.empty(6), np.empty(6)
    for i in range(3):
        for j in range(3):
            R[i, j] = T0[i, j]
        t[i] = T0[i, 3]

    args = (obj, px, W, focal, center, dist, use_k3, rational, tangential, has_prior, P, sigma_rad, sigma_m,
            corner_sigma)
    _evaluate(R, t, fd_rot, fd_delta, Rv, tv, args, r)
    cost = 0.0
    for m in range(n_res):
        cost += r[0, m] * r[0, m]
    lam = damping
    for _ in range(iterations):
        finite = True
        for v in range(V):
            for m in range(n_res):
                if not np.isfinite(r[v, m]):
                    finite = False
        if not finite:
            break
        for m in range(n_res):
            for i in range(6):
                J[m, i] = (r[1 + i, m] - r[0, m]) / fd_eps
        for a in range(6):
            for b in range(6):
                acc = 0.0
                for m in range(n_res):
                    acc += J[m, a] * J[m, b]
                A[a, b] = acc
            acc = 0.0
            for m in range(n_res):
                acc += J[m, a] * r[0, m]
            g[a] = acc
        for a in range(6):
            A[a, a] = A[a, a] + lam * (A[a, a] + 1e-12)
        _solve6(A, g, step)  # J^T J + lam diag -> -step
        _rotvec_to_matrix(-step[0], -step[1], -step[2], dR)
        for i in range(3):
            for j in range(3):
                R_new[i, j] = dR[i, 0] * R[0, j] + dR[i, 1] * R[1, j] + dR[i, 2] * R[2, j]
            t_new[i] = t[i] + -step[3 + i]
        _evaluate(R_new, t_new, fd_rot, fd_delta, Rv, tv, args, r_new)
        cost_new = 0.0
        for m in range(n_res):
            cost_new += r_new[0, m] * r_new[0, m]
        if np.isfinite(cost_new) and cost_new < cost:
            converged = cost - cost_new < 1e-6 * cost
            for i in range(3):
                for j in range(3):
                    R[i, j] = R_new[i, j]
                t[i] = t_new[i]
            cost, lam = cost_new, max(lam / 3, 1e-9)
            r, r_new = r_new, r
            if converged:
                break
        else:
            lam *= 10
    for i in range(4):
        for j in range(4):
            out_T[i, j] = 0.0
    for i in range(3):
        for j in range(3):
            out_T[i, j] = R[i, j]
        out_T[i, 3] = t[i]
    out_T[3, 3] = 1.0
    sq = 0.0
    n_corner_res = 8 * obj.shape[0]
    for m in range(n_corner_res):
        e = r[0, m] * corner_sigma
        sq += e * e
    return np.sqrt(sq / (n_corner_res // 2))


def _rms_loop(T, obj, px, W, focal, center, dist, use_k3, rational, tangential, out):
    """hypotheses.multi_camera_rms_px of root poses T (B, 4, 4): out (B,), inf where a corner
    does not project."""
    n_res = 8 * obj.shape[0]
    res = np.empty(n_res)
    R = np.empty((3, 3))
    t = np.empty(3)
    for b in range(T.shape[0]):
        for i in range(3):
            for j in range(3):
                R[i, j] = T[b, i, j]
            t[i] = T[b, i, 3]
        _residuals(R, t, obj, px, W, focal, center, dist, use_k3, rational, tangential, False, R, 1.0, 1.0,
                   1.0, res)
        sq = 0.0
        for m in range(n_res):
            sq += res[m] * res[m]
        rms = np.sqrt(sq / (n_res // 2))
        out[b] = rms if np.isfinite(rms) else np.inf


def _corner_args(corners) -> tuple:
    """The loops' arguments of corners (hypotheses.MarkerCorners): per-marker camera rows (own
    writeable copies: one compiled signature), built once per MarkerCorners."""
    args = corners.__dict__.get("_kernel_args")
    if args is None:
        k = len(corners.px)
        W, focal, center, dist = np.empty((k, 3, 4)), np.empty((k, 2)), np.empty((k, 2)), np.empty((k, 8))
        W[:] = corners.world2cam  # broadcast over the markers (np.broadcast_to costs ~5 us a call)
        focal[:] = corners.focal_px[..., 0]
        center[:] = corners.center_px[..., 0]
        dist[:] = corners.dist[:, :, 0].T
        args = (np.ascontiguousarray(corners.obj_root_h, float), np.ascontiguousarray(corners.px, float), W,
                focal, center, dist, "k3" in corners.terms, "rational" in corners.terms,
                "tangential" in corners.terms)
        object.__setattr__(corners, "_kernel_args", args)  # MarkerCorners is frozen; this is a cache
    return args


def rms(kernels, root2world: np.ndarray, corners) -> np.ndarray:
    """hypotheses.multi_camera_rms_px(root2world (..., 4, 4), corners) -> (...)."""
    T = np.ascontiguousarray(root2world, float)
    out = np.empty(T.shape[:-2])
    kernels[1](T.reshape(-1, 4, 4), *_corner_args(corners), out.reshape(-1))
    return out


def refine(kernels, root2world: np.ndarray, corners, prior, iterations: int, damping: float,
           corner_sigma_px: float, fd_rot: np.ndarray, fd_delta: np.ndarray, fd_eps: float
           ) -> tuple[np.ndarray, float]:
    """refine_root_world's result (pose, corner RMS px) for corners (hypotheses.MarkerCorners)."""
    has_prior = prior is not None
    P = np.ascontiguousarray(prior.root2world, float) if has_prior else _EYE4
    out = np.empty((4, 4))
    rms = kernels[0](np.ascontiguousarray(root2world, float), *_corner_args(corners), has_prior, P,
                 float(prior.sigma_rad) if has_prior else 1.0, float(prior.sigma_m) if has_prior else 1.0,
                 float(corner_sigma_px), int(iterations), float(damping), fd_rot, fd_delta, float(fd_eps),
                 out)
    return out, float(rms)


_EYE4 = np.eye(4)


def _warm_up(kernels) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    T = np.eye(4)
    T[2, 3] = 0.5
    obj = np.zeros((1, 4, 4))
    obj[0, 3] = 1.0
    obj[0, 0] = [-0.01, 0.01, 0.01, -0.01]
    obj[0, 1] = [0.01, 0.01, -0.01, -0.01]
    W = np.zeros((1, 3, 4))
    W[0, :, :3] = np.eye(3)
    rot = np.repeat(np.eye(3)[None], 7, axis=0)
    kernels[1](T[None], obj, np.full((1, 4, 2), 320.0), W, np.full((1, 2), 500.0), np.full((1, 2), 320.0),
               np.zeros((1, 8)), True, True, True, np.empty(1))
    kernels[0](T, obj, np.full((1, 4, 2), 320.0), W, np.full((1, 2), 500.0), np.full((1, 2), 320.0),
           np.zeros((1, 8)), True, True, True, True, np.eye(4), 0.1, 0.01, 0.3, 2, 1e-3, rot,
           np.vstack([np.zeros(6), 1e-6 * np.eye(6)]), 1e-6, np.empty((4, 4)))
