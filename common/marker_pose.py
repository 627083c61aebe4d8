"""Square-marker pose from four image corners: the paper's N-vector solution plus refinement.

El-Sawah, Georganas, Petriu (IEEE TIM 2008), section III-A-3, eqs. 1-9, batched over any
leading shape `...`. Pure numpy.

Inputs are NORMALISED undistorted image coordinates (x/z, y/z), i.e. pixels already mapped
through K^-1 and undistorted, so the paper's focal length is f = 1. Reprojection errors are
returned in the same normalised units (multiply by the focal length in px to get pixels).

Marker frame (identical to OpenCV's SOLVEPNP_IPPE_SQUARE, so results are interchangeable):
origin at the marker centre, marker in its z = 0 plane, corners in ArUco order

    0 top-left     (-s/2, +s/2, 0)        0 ---- 1      x to the right (0 -> 1)
    1 top-right    (+s/2, +s/2, 0)        |      |      y up           (3 -> 0)
    2 bottom-right (+s/2, -s/2, 0)        |      |      z = x cross y, out of the printed
    3 bottom-left  (-s/2, -s/2, 0)        3 ---- 2        face (towards a viewing camera)

A marker seen face-on and upright by the camera has marker2cam rotation diag(1, -1, -1);
its corners then run clockwise in the image (image y points down).

The N-vector solution uses the paper's A, B, C = corners 0, 1, 2 (right angle at corner 1)
and the fourth corner D = corner 3 only to rank the two solutions.
"""

from __future__ import annotations

import numpy as np

from common.geometry import check_shape, make_transform

_TINY = 1e-300


def marker_object_points(side_m: float) -> np.ndarray:
    """Corner coordinates in the marker frame, shape (4, 3), in ArUco / IPPE_SQUARE order."""
    h = 0.5 * _check_side(side_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _check_side(side_m: float) -> float:
    side = float(side_m)
    if not np.isfinite(side) or side <= 0.0:
        raise ValueError(f"side_m: expected a finite positive length in metres, got {side_m!r}")
    return side


def _project(p_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> normalised image points (..., 2)."""
    return p_cam[..., :2] / p_cam[..., 2:3]


def _poly_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of batched polynomials, coefficients low -> high on the last axis."""
    out = np.zeros(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]) + (a.shape[-1] + b.shape[-1] - 1,))
    for i in range(a.shape[-1]):
        out[..., i : i + b.shape[-1]] += a[..., i : i + 1] * b
    return out


def _quartic_roots(coef: np.ndarray) -> np.ndarray:
    """Complex roots (..., 4) of quartics with coefficients (..., 5) low -> high.

    Batched companion-matrix eigenvalues, then two Newton steps to polish each root.
    """
    monic = coef[..., :4] / coef[..., 4:5]
    comp = np.zeros(coef.shape[:-1] + (4, 4))
    comp[..., 1:, :3] = np.eye(3)
    comp[..., :, 3] = -monic
    roots = np.linalg.eigvals(comp).astype(complex)
    c = monic[..., None, :]
    for _ in range(2):
        f = (((roots + c[..., 3]) * roots + c[..., 2]) * roots + c[..., 1]) * roots + c[..., 0]
        df = ((4.0 * roots + 3.0 * c[..., 3]) * roots + 2.0 * c[..., 2]) * roots + c[..., 1]
        step = np.where(np.abs(df) > 0, f / np.where(df == 0, 1.0, df), 0.0)
        # Only accept a step that does not grow |f| (guards near-double roots).
        cand = roots - step
        fc = (((cand + c[..., 3]) * cand + c[..., 2]) * cand + c[..., 1]) * cand + c[..., 0]
        roots = np.where(np.abs(fc) <= np.abs(f), cand, roots)
    return roots


def _half_chord2(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """1 - x.y for unit vectors, computed as |x - y|^2 / 2 (no cancellation)."""
    d = x - y
    return 0.5 * np.sum(d * d, axis=-1)


def nvector_marker_poses(
    corners_norm: np.ndarray, side_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paper's closed-form pose from corners A, B, C = 0, 1, 2; the two flip solutions.

    corners_norm: (..., 4, 2) normalised image coordinates, ArUco order (see module doc).
    Returns marker2cam (..., 2, 4, 4), valid (..., 2) and the reprojection error of the
    fourth corner D (..., 2) in normalised units. Slot 0 is the candidate with the smallest
    D error, slot 1 the best candidate tilted to the other side of the line of sight (the
    planar flip). Invalid slots hold NaN poses and infinite error.

    With N-vectors m (eq 1), depth ratios a = rA/rB = 1 + u, c = rC/rB = 1 + w and
    P = 1 - mA.mB, Q = 1 - mB.mC, S = 1 - mA.mC, the square constraints become
        eq 7 (AB perp. BC):  w = N(u) / D(u),  N = (S - P) u + (S - P - Q),
                                               D = (1 - S) u + (Q - S)
        eq 6 (|AB| = |BC|):  (u^2 + 2 P u + 2 (P - Q)) D^2 - 2 Q N D - N^2 = 0,
    a quartic in u (the P3P solutions of the isosceles right triangle ABC). Real roots with
    a, c > 0 include the true pose and its flip. Pixel noise can push a near-degenerate
    pair off the real axis; then the real part is used (eq 7, so X perp. Y, still holds
    exactly), ranked after the real roots, so that the marker stays trackable. rB follows
    from L (eq 6), the axes and origin from eqs 8-9. Near the "danger cylinder" (camera at
    distance s / sqrt(2) from the marker's normal axis) the true root is a double root and
    the 3-corner solution loses precision; refinement on all four corners fixes that.
    """
    corners = check_shape("corners_norm", corners_norm, (4, 2))
    side = _check_side(side_m)
    batch = corners.shape[:-2]
    obs = corners.reshape(-1, 4, 2)
    n = obs.shape[0]

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok_in = np.all(np.isfinite(obs), axis=(-1, -2))
        m = np.ones((n, 4, 3))
        m[..., :2] = obs
        m /= np.sqrt(np.sum(m * m, axis=-1, keepdims=True))  # eq 1 with f = 1
        m_a, m_b, m_c = m[:, 0], m[:, 1], m[:, 2]
        P, Q, S = _half_chord2(m_a, m_b), _half_chord2(m_b, m_c), _half_chord2(m_a, m_c)
        scale = np.sqrt(S)  # u = scale * v keeps the quartic well scaled
        ok_in &= scale > 1e-12
        scale = np.where(ok_in, scale, 1.0)

        d_poly = np.stack([Q - S, (1.0 - S) * scale], -1)
        n_poly = np.stack([S - P - Q, (S - P) * scale], -1)
        g_poly = np.stack([2.0 * (P - Q), 2.0 * P * scale, scale * scale], -1)
        coef = _poly_mul(g_poly, _poly_mul(d_poly, d_poly))  # degree 4 in v
        coef[:, :3] -= 2.0 * Q[:, None] * _poly_mul(n_poly, d_poly) + _poly_mul(n_poly, n_poly)
        ok_in &= np.all(np.isfinite(coef), axis=-1) & (np.abs(coef[:, 4]) > _TINY)
        coef[~ok_in] = [1.0, 0.0, 0.0, 0.0, 1.0]  # harmless v^4 + 1 for masked entries

        roots_v = _quartic_roots(coef)  # (n, 4)
        is_real = np.abs(roots_v.imag) <= 1e-7 * np.maximum(1.0, np.abs(roots_v.real))
        u = roots_v.real * scale[:, None]
        d_u = (1.0 - S[:, None]) * u + (Q - S)[:, None]
        n_u = (S - P)[:, None] * u + (S - P - Q)[:, None]
        a = 1.0 + u  # (n, 4)
        c = 1.0 + n_u / d_u

        # Points divided by rB; rB from L, averaging |AB| and |BC| (equal for real roots).
        p_a = a[..., None] * m_a[:, None, :]  # (n, 4, 3)
        p_c = c[..., None] * m_c[:, None, :]
        p_b = np.broadcast_to(m_b[:, None, :], p_a.shape)
        ab, bc = p_b - p_a, p_c - p_b
        ab2, bc2 = np.sum(ab * ab, -1), np.sum(bc * bc, -1)
        r_b = side * np.sqrt(2.0 / (ab2 + bc2))

        # Eqs 8-9 in the paper frame: X along AB, Y along BC, Z = X x Y, origin B.
        x_ax = ab / np.sqrt(ab2)[..., None]
        y_ax = bc - np.sum(bc * x_ax, -1, keepdims=True) * x_ax
        y_ax /= np.sqrt(np.sum(y_ax * y_ax, -1, keepdims=True))
        # Marker (IPPE) frame: x = X, y = -Y, z = -Z, origin at the centre (A + C) / 2.
        rot = np.stack([x_ax, -y_ax, np.cross(y_ax, x_ax)], axis=-1)  # (n, 4, 3, 3)
        origin = (0.5 * r_b)[..., None] * (p_a + p_c)
        p_d = p_a + p_c - p_b
        d_res = p_d[..., :2] / p_d[..., 2:3] - obs[:, None, 3, :]
        d_err = np.sqrt(np.sum(d_res * d_res, axis=-1))

        valid = (
            ok_in[:, None]
            & (a > 0)
            & (c > 0)
            & (r_b > 0)
            & np.isfinite(r_b)
            & np.isfinite(d_err)
            & np.all(np.isfinite(rot), axis=(-1, -2))
        )
        # Slot 0: smallest D error, real roots first.
        key = np.where(valid, d_err + np.where(is_real, 0.0, 1e6), np.inf)
        first = np.argmin(key, axis=-1)
        rows = np.arange(n)
        # Slot 1: prefer the other side of the line of sight (the flip), then real roots.
        view = origin / np.sqrt(np.sum(origin * origin, -1, keepdims=True))
        normal = rot[..., 2]
        tilt_dir = normal - np.sum(normal * view, -1, keepdims=True) * view
        opposite = np.sum(tilt_dir * tilt_dir[rows, first][:, None, :], -1) < 0
        key2 = np.where(valid, d_err + np.where(is_real, 0.0, 1e3), np.inf)
        key2 += np.where(opposite, 0.0, 1e6)
        key2[rows, first] = np.inf
        second = np.argmin(key2, axis=-1)

    pick = np.stack([first, second], -1)  # (n, 2)
    valid = valid[rows[:, None], pick]
    valid[:, 0] &= np.isfinite(key[rows, first])
    valid[:, 1] &= np.isfinite(key2[rows, second])
    marker2cam = make_transform(rot[rows[:, None], pick], origin[rows[:, None], pick])
    marker2cam[~valid] = np.nan
    d_err = np.where(valid, d_err[rows[:, None], pick], np.inf)
    return (
        marker2cam.reshape(batch + (2, 4, 4)),
        valid.reshape(batch + (2,)),
        d_err.reshape(batch + (2,)),
    )


def _residuals(pose34: np.ndarray, obj_h: np.ndarray, obs: np.ndarray):
    """Camera-frame corners (n, 4, 3), residuals (n, 4, 2), sum of squares (n,) (inf if behind)."""
    p = obj_h @ np.swapaxes(pose34, -1, -2)
    in_front = np.all(p[..., 2] > 1e-9, axis=-1)
    res = p[..., :2] / p[..., 2:3] - obs
    cost = np.where(in_front, np.sum(res * res, axis=(-1, -2)), np.inf)
    return p, res, cost


def _small_rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues for (n, 3) rotation vectors, safe at zero angle (np.sinc)."""
    theta = np.sqrt(np.sum(rotvec * rotvec, axis=-1))[:, None, None]
    k = np.zeros(rotvec.shape[:-1] + (3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -rotvec[:, 2], rotvec[:, 1], -rotvec[:, 0]
    k = k - np.swapaxes(k, -1, -2)
    a = np.sinc(theta / np.pi)
    b = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2
    return np.eye(3) + a * k + b * (k @ k)


def corner_reprojection_rms(
    marker2cam: np.ndarray, corners_norm: np.ndarray, side_m: float
) -> np.ndarray:
    """RMS distance (normalised units) between projected and observed corners, shape (...).

    Infinite when a corner lies behind the camera.
    """
    T = check_shape("marker2cam", marker2cam, (4, 4))
    obs = check_shape("corners_norm", corners_norm, (4, 2))
    obj_h = np.concatenate([marker_object_points(side_m), np.ones((4, 1))], axis=-1)
    batch = np.broadcast_shapes(T.shape[:-2], obs.shape[:-2])
    T = np.broadcast_to(T, batch + (4, 4)).reshape(-1, 4, 4)
    obs = np.broadcast_to(obs, batch + (4, 2)).reshape(-1, 4, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        _, _, cost = _residuals(T[:, :3, :], obj_h, obs)
    return np.sqrt(cost / 4.0).reshape(batch)


def refine_marker_pose(
    marker2cam: np.ndarray, corners_norm: np.ndarray, side_m: float, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on all four corners' reprojection error (6-DOF), batched.

    marker2cam (..., 4, 4) and corners_norm (..., 4, 2) broadcast over their batch shapes.
    Fixed iteration count; per-element damping, and a step is kept only if it lowers the
    cost. Update: R <- exp(w) R, t <- t + dt (camera-frame rotation about the marker centre).
    Returns (refined marker2cam (..., 4, 4), corner RMS error (...) in normalised units).
    Poses that are non-finite or put a corner behind the camera come back NaN, error inf.
    """
    T = check_shape("marker2cam", marker2cam, (4, 4))
    obs = check_shape("corners_norm", corners_norm, (4, 2))
    obj_h = np.concatenate([marker_object_points(side_m), np.ones((4, 1))], axis=-1)
    batch = np.broadcast_shapes(T.shape[:-2], obs.shape[:-2])
    pose = np.broadcast_to(T, batch + (4, 4)).reshape(-1, 4, 4)[:, :3, :]
    obs = np.broadcast_to(obs, batch + (4, 2)).reshape(-1, 4, 2)
    n = pose.shape[0]

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = np.all(np.isfinite(pose), axis=(-1, -2)) & np.all(np.isfinite(obs), axis=(-1, -2))
        safe = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1.0]])
        pose = np.where(ok[:, None, None], pose, safe)
        obs = np.where(ok[:, None, None], obs, 0.0)
        p, res, cost = _residuals(pose, obj_h, obs)
        ok &= np.isfinite(cost)
        pose = np.where(ok[:, None, None], pose, safe)
        obs = np.where(ok[:, None, None], obs, 0.0)
        p, res, cost = _residuals(pose, obj_h, obs)

    lam = np.full(n, 1e-3)
    diag_idx = np.arange(6)
    jac = np.zeros((n, 4, 2, 6))
    for _ in range(int(iterations)):
        # d(corner_norm)/d(w, dt) for R <- exp(w) R, t <- t + dt (rotation about the centre).
        inv_z = 1.0 / p[..., 2]
        u = p[..., 0] * inv_z
        v = p[..., 1] * inv_z
        r = p - pose[:, None, :, 3]
        rx, ry, rz = r[..., 0] * inv_z, r[..., 1] * inv_z, r[..., 2] * inv_z
        jac[..., 0, 0] = -u * ry
        jac[..., 0, 1] = rz + u * rx
        jac[..., 0, 2] = -ry
        jac[..., 0, 3] = inv_z
        jac[..., 0, 5] = -u * inv_z
        jac[..., 1, 0] = -v * ry - rz
        jac[..., 1, 1] = v * rx
        jac[..., 1, 2] = rx
        jac[..., 1, 4] = inv_z
        jac[..., 1, 5] = -v * inv_z
        j = jac.reshape(n, 8, 6)
        j_t = np.swapaxes(j, -1, -2)
        hess = j_t @ j
        grad = j_t @ res.reshape(n, 8, 1)
        diag = hess[:, diag_idx, diag_idx]
        hess[:, diag_idx, diag_idx] = diag + lam[:, None] * (diag + 1e-12)
        step = -np.linalg.solve(hess, grad)[..., 0]
        pose_new = np.empty_like(pose)
        pose_new[:, :, :3] = _small_rotation(step[:, :3]) @ pose[:, :, :3]
        pose_new[:, :, 3] = pose[:, :, 3] + step[:, 3:]
        with np.errstate(divide="ignore", invalid="ignore"):
            p_new, res_new, cost_new = _residuals(pose_new, obj_h, obs)
        better = cost_new < cost
        pose = np.where(better[:, None, None], pose_new, pose)
        p = np.where(better[:, None, None], p_new, p)
        res = np.where(better[:, None, None], res_new, res)
        cost = np.where(better, cost_new, cost)
        lam = np.clip(np.where(better, lam * 0.1, lam * 10.0), 1e-12, 1e12)

    out = np.zeros((n, 4, 4))
    out[:, :3, :] = pose
    out[:, 3, 3] = 1.0
    out[~ok] = np.nan
    rms = np.where(ok, np.sqrt(cost / 4.0), np.inf)
    return out.reshape(batch + (4, 4)), rms.reshape(batch)


def marker_poses(
    corners_norm: np.ndarray, side_m: float, refine: bool = True, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both flip candidates, each refined on all four corners, best first.

    Returns marker2cam (..., 2, 4, 4), valid (..., 2) and the four-corner RMS reprojection
    error (..., 2) in normalised units. Both candidates are kept even when the error ranks
    them clearly (multi-camera fusion resolves the flip); near face-on they may coincide.
    """
    corners = check_shape("corners_norm", corners_norm, (4, 2))
    T, valid, _ = nvector_marker_poses(corners, side_m)
    if refine:
        T, err = refine_marker_pose(T, corners[..., None, :, :], side_m, iterations)
    else:
        err = corner_reprojection_rms(
            np.where(valid[..., None, None], T, np.eye(4)), corners[..., None, :, :], side_m
        )
    valid = valid & np.isfinite(err)
    err = np.where(valid, err, np.inf)
    order = np.argsort(err, axis=-1, kind="stable")
    T = np.take_along_axis(T, order[..., None, None], axis=-3)
    valid = np.take_along_axis(valid, order, axis=-1)
    err = np.take_along_axis(err, order, axis=-1)
    T[~valid] = np.nan
    return T, valid, err
