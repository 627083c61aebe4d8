"""Square-marker pose from four image corners: the paper's N-vector solution plus refinement.

El-Sawah, Georganas, Petriu (IEEE TIM 2008), section III-A-3, eqs. 1-9, batched over any
leading shape `...`. Pure numpy, no Python loop over the batch.

Inputs are NORMALISED undistorted image coordinates (x/z, y/z), i.e. pixels already mapped
through K^-1 and undistorted, so the paper's focal length is f = 1. Reprojection errors are
returned in the same normalised units (multiply by the focal length in px to get pixels).

Marker frame (identical to OpenCV's SOLVEPNP_IPPE_SQUARE, so results are interchangeable):
origin at the marker centre, marker in its z = 0 plane, corners in ArUco order

    0 top-left     (-s/2, +s/2, 0)        0 ---- 1      x to the right (0 -> 1)
    1 top-right    (+s/2, +s/2, 0)        |      |      y up           (3 -> 0)
    2 bottom-right (+s/2, -s/2, 0)        |      |      z = x cross y, out of the printed
    3 bottom-left  (-s/2, -s/2, 0)        3 ---- 2        face (towards a viewing camera)

A marker seen face-on and upright has marker2cam rotation diag(1, -1, -1); its corners then
run clockwise in the image (image y points down).

The N-vector solution uses the paper's A, B, C = corners 0, 1, 2 (right angle at corner 1);
the fourth corner D = corner 3 only ranks the solutions. All four right-angle triples of a
square share one circumcircle, so no other triple is better conditioned in general.
"""

from __future__ import annotations

import numpy as np

from common.geometry import check_shape

_TINY = 1e-300
_EYE3 = np.eye(3)


def marker_object_points(side_m: float) -> np.ndarray:
    """Corner coordinates in the marker frame, shape (4, 3), in ArUco / IPPE_SQUARE order."""
    h = 0.5 * _check_side(side_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _check_side(side_m: float) -> float:
    side = float(side_m)
    if not np.isfinite(side) or side <= 0.0:
        raise ValueError(f"side_m: expected a finite positive length in metres, got {side_m!r}")
    return side


# Small helpers: plain ufunc calls are several times cheaper than np.sum / np.cross on the
# tiny arrays of a single marker, which dominates latency for a batch of one.
def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.add.reduce(x * y, axis=-1)


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.empty(np.broadcast_shapes(x.shape, y.shape))
    out[..., 0] = x[..., 1] * y[..., 2] - x[..., 2] * y[..., 1]
    out[..., 1] = x[..., 2] * y[..., 0] - x[..., 0] * y[..., 2]
    out[..., 2] = x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]
    return out


def _all_finite(x: np.ndarray, n: int) -> np.ndarray:
    """Per batch element (leading axis n): True if every entry is finite."""
    return np.isfinite(np.add.reduce(np.abs(x.reshape(n, -1)), axis=-1))


def _to_transform(rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(rot.shape[:-2] + (4, 4))
    T[..., :3, :3] = rot
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _poly_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of batched polynomials, coefficients low -> high on the last axis."""
    out = np.zeros(a.shape[:-1] + (a.shape[-1] + b.shape[-1] - 1,))
    for i in range(a.shape[-1]):
        out[..., i : i + b.shape[-1]] += a[..., i : i + 1] * b
    return out


def _quartic_roots(coef: np.ndarray) -> np.ndarray:
    """Complex roots (n, 4) of quartics with coefficients (n, 5), low -> high degree.

    Batched companion-matrix eigenvalues, then a guarded Newton step per root.
    """
    monic = coef[:, :4] / coef[:, 4:5]
    comp = np.zeros(coef.shape[:-1] + (4, 4))
    comp[:, 1:, :3] = np.eye(3)
    comp[:, :, 3] = -monic
    roots = np.linalg.eigvals(comp).astype(complex)
    c0, c1, c2, c3 = (monic[:, k : k + 1] for k in range(4))

    def poly(x: np.ndarray) -> np.ndarray:
        return (((x + c3) * x + c2) * x + c1) * x + c0

    f = poly(roots)
    for _ in range(1):
        df = ((4.0 * roots + 3.0 * c3) * roots + 2.0 * c2) * roots + c1
        cand = roots - f / np.where(df == 0, 1.0, df)
        f_cand = poly(cand)
        better = np.abs(f_cand) < np.abs(f)  # keeps near-double roots from wandering
        roots = np.where(better, cand, roots)
        f = np.where(better, f_cand, f)
    return roots


def _half_chord2(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """1 - x.y for unit vectors, computed as |x - y|^2 / 2 (no cancellation)."""
    d = x - y
    return 0.5 * _dot(d, d)


def nvector_marker_poses(
    corners_norm: np.ndarray, side_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paper's closed-form pose from corners A, B, C = 0, 1, 2; the two flip solutions.

    corners_norm: (..., 4, 2) normalised image coordinates, ArUco order (see module doc).
    Returns marker2cam (..., 2, 4, 4), valid (..., 2) and the reprojection error of the
    fourth corner D (..., 2) in normalised units. Slot 0 is the candidate with the smallest
    D error, slot 1 the best candidate tilted to the other side of the line of sight (the
    planar flip; if there is none, the next best root). A solution is valid if it has
    positive depths and shows the marker's printed face (+z) to the camera; mirrored corner
    orders (e.g. reversed) therefore give no valid solution. Invalid slots hold NaN poses
    and infinite error.

    With N-vectors m (eq 1), depth ratios a = rA/rB = 1 + u, c = rC/rB = 1 + w and
    P = 1 - mA.mB, Q = 1 - mB.mC, S = 1 - mA.mC, the square constraints become
        eq 7 (AB perp. BC):  w = N(u) / D(u),  N = (S - P) u + (S - P - Q),
                                               D = (1 - S) u + (Q - S)
        eq 6 (|AB| = |BC|):  (u^2 + 2 P u + 2 (P - Q)) D^2 - 2 Q N D - N^2 = 0,
    a quartic in u. (Eqs 6-7 are the paper's "two quadratic equations" in a and c; together
    they have up to four solutions, the P3P solutions of the isosceles right triangle ABC,
    not two.) Real roots with a, c > 0 include the true pose and its flip. Should pixel noise
    push a pair off the real axis, its real part is used (eq 7, so X perp. Y, still holds
    exactly), ranked after real roots, so the marker stays trackable. rB follows from L
    (eq 6), axes and origin from eqs 8-9. Near the "danger cylinder" (camera at distance
    s / sqrt(2) from the marker's normal axis) the true root is a double root and the
    3-corner solution loses precision (to ~1e-9 rad noise-free); refinement on all four
    corners removes that.
    """
    corners = check_shape("corners_norm", corners_norm, (4, 2))
    side = _check_side(side_m)
    batch = corners.shape[:-2]
    obs = corners.reshape(-1, 4, 2)
    n = obs.shape[0]
    rows = np.arange(n)

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok_in = _all_finite(obs, n)
        m = np.ones((n, 4, 3))
        m[..., :2] = obs
        m /= np.sqrt(_dot(m, m))[..., None]  # eq 1 with f = 1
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
        ok_in &= np.isfinite(np.add.reduce(coef, axis=-1)) & (np.abs(coef[:, 4]) > _TINY)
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
        p_b = m_b[:, None, :]
        ab, bc = p_b - p_a, p_c - p_b
        ab2, bc2 = _dot(ab, ab), _dot(bc, bc)
        r_b = side * np.sqrt(2.0 / (ab2 + bc2))

        # Eqs 8-9 in the paper frame: X along AB, Y along BC, Z = X x Y, origin B.
        x_ax = ab / np.sqrt(ab2)[..., None]
        y_ax = bc - _dot(bc, x_ax)[..., None] * x_ax
        y_ax /= np.sqrt(_dot(y_ax, y_ax))[..., None]
        # Marker (IPPE) frame: x = X, y = -Y, z = -Z, origin at the centre (A + C) / 2.
        rot = np.empty(p_a.shape + (3,))  # (n, 4, 3, 3)
        rot[..., 0] = x_ax
        rot[..., 1] = -y_ax
        rot[..., 2] = _cross(y_ax, x_ax)
        origin = (0.5 * r_b)[..., None] * (p_a + p_c)
        p_d = p_a + p_c - p_b
        d_res = p_d[..., :2] / p_d[..., 2:3] - obs[:, None, 3, :]
        d_err = np.sqrt(_dot(d_res, d_res))

        valid = (
            ok_in[:, None]
            & (a > 0)
            & (c > 0)
            & (r_b > 0)
            & np.isfinite(r_b + d_err + np.add.reduce(rot.reshape(n, 4, 9), axis=-1))
            & (_dot(rot[..., 2], origin) < 0)  # printed face towards the camera
        )
        # Slot 0: smallest D error, real roots first.
        key = np.where(valid, d_err + np.where(is_real, 0.0, 1e6), np.inf)
        first = np.argmin(key, axis=-1)
        # Slot 1: prefer a candidate whose normal tilts to the other side of the line of
        # sight than slot 0's (the flip, not a near-duplicate P3P root), then real roots.
        view = origin / np.sqrt(_dot(origin, origin))[..., None]
        normal = rot[..., 2]
        tilt_dir = normal - _dot(normal, view)[..., None] * view
        opposite = _dot(tilt_dir, tilt_dir[rows, first][:, None, :]) < 0
        key2 = np.where(valid, d_err + np.where(is_real, 0.0, 1e3), np.inf)
        key2 += np.where(opposite, 0.0, 1e6)
        key2[rows, first] = np.inf
        second = np.argmin(key2, axis=-1)

    pick = np.stack([first, second], -1)  # (n, 2)
    valid = valid[rows[:, None], pick]
    valid[:, 0] &= np.isfinite(key[rows, first])
    valid[:, 1] &= np.isfinite(key2[rows, second])
    marker2cam = _to_transform(rot[rows[:, None], pick], origin[rows[:, None], pick])
    marker2cam[~valid] = np.nan
    d_err = np.where(valid, d_err[rows[:, None], pick], np.inf)
    return (
        marker2cam.reshape(batch + (2, 4, 4)),
        valid.reshape(batch + (2,)),
        d_err.reshape(batch + (2,)),
    )


def _residuals(pose34: np.ndarray, obj_h: np.ndarray, obs: np.ndarray):
    """Camera-frame corners (n, 4, 3), residuals (n, 4, 2), sum of squares (n,).

    The cost is inf when a corner is not in front of the camera.
    """
    p = obj_h @ np.swapaxes(pose34, -1, -2)
    res = p[..., :2] / p[..., 2:3] - obs
    res_flat = res.reshape(-1, 8)
    cost = np.add.reduce(res_flat * res_flat, axis=-1)
    cost[np.minimum.reduce(p[..., 2], axis=-1) <= 1e-9] = np.inf  # behind the camera
    return p, res, cost


def _jacobian_map() -> np.ndarray:
    """Constant (12, 12) map from a corner's features (u, v, 1) x (rx, ry, rz, 1) / z to its
    Jacobian rows d(u, v) / d(w, dt) for the update R <- rot(w) R, t <- t + dt, where
    r = corner - marker centre (camera frame) and (u, v) = corner / z:
        du = (-u ry, rz + u rx, -ry, 1, 0, -u) / z,  dv = (-v ry - rz, v rx, rx, 0, 1, -v) / z.
    """
    feature = {f"{a}{b}": 4 * i + j for i, a in enumerate("uv1") for j, b in enumerate("xyzs")}
    terms = (  # (feature, column, sign); columns 0-5 are du, 6-11 are dv; "s" is the 1 / z
        ("uy", 0, -1), ("1z", 1, 1), ("ux", 1, 1), ("1y", 2, -1), ("1s", 3, 1), ("us", 5, -1),
        ("vy", 6, -1), ("1z", 6, -1), ("vx", 7, 1), ("1x", 8, 1), ("1s", 10, 1), ("vs", 11, -1),
    )  # fmt: skip
    out = np.zeros((12, 12))
    for name, col, sign in terms:
        out[feature[name], col] = sign
    return out


_JAC_MAP = _jacobian_map()
# K = [w]_x as w @ _SKEW_MAP, reshaped to (3, 3).
_SKEW_MAP = np.array(
    [[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]],
    dtype=float,
)


def _cayley_rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rotation for (n, 3) vectors w via the Cayley map: unit quaternion ~ (w / 2, 1).

    R = I + g K + (g / 2) K^2 with K = [w]_x and g = 1 / (1 + |w|^2 / 4); it equals exp(K)
    to first order (angle 2 atan(|w| / 2)), which is all a Gauss-Newton update needs.
    """
    k = (rotvec @ _SKEW_MAP).reshape(-1, 3, 3)
    g = (1.0 / (1.0 + 0.25 * _dot(rotvec, rotvec)))[:, None, None]
    return _EYE3 + g * (k + 0.5 * (k @ k))


def _flatten_pair(marker2cam: np.ndarray, corners_norm: np.ndarray):
    T = check_shape("marker2cam", marker2cam, (4, 4))
    obs = check_shape("corners_norm", corners_norm, (4, 2))
    try:
        batch = np.broadcast_shapes(T.shape[:-2], obs.shape[:-2])
    except ValueError:
        raise ValueError(
            f"marker2cam {T.shape} and corners_norm {obs.shape}: batch shapes do not broadcast"
        ) from None
    T = np.broadcast_to(T, batch + (4, 4)).reshape(-1, 4, 4)
    obs = np.broadcast_to(obs, batch + (4, 2)).reshape(-1, 4, 2)
    return batch, T, obs


def corner_reprojection_rms(
    marker2cam: np.ndarray, corners_norm: np.ndarray, side_m: float
) -> np.ndarray:
    """RMS corner distance (normalised units) of projected vs observed corners, shape (...).

    marker2cam (..., 4, 4) and corners_norm (..., 4, 2) broadcast; inf if a corner is behind
    the camera, NaN for NaN poses.
    """
    batch, T, obs = _flatten_pair(marker2cam, corners_norm)
    obj_h = np.concatenate([marker_object_points(side_m), np.ones((4, 1))], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        _, _, cost = _residuals(T[:, :3, :], obj_h, obs)
    return np.sqrt(0.25 * cost).reshape(batch)


def refine_marker_pose(
    marker2cam: np.ndarray, corners_norm: np.ndarray, side_m: float, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on all four corners' reprojection error (6-DOF), batched.

    marker2cam (..., 4, 4) and corners_norm (..., 4, 2) broadcast over their batch shapes.
    Fixed iteration count; per-element Marquardt damping, a step is kept only if it lowers
    the cost. Update: R <- cayley(w) R, t <- t + dt (camera-frame rotation about the marker
    centre, which decouples rotation from translation far better than a full twist).
    Returns (refined marker2cam (..., 4, 4), corner RMS error (...) in normalised units).
    Poses that are non-finite or put a corner behind the camera come back NaN, error inf.
    """
    batch, T, obs = _flatten_pair(marker2cam, corners_norm)
    obj_h = np.concatenate([marker_object_points(side_m), np.ones((4, 1))], axis=-1)
    n = T.shape[0]
    pose = T[:, :3, :].copy()
    obs = obs.copy()

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = _all_finite(pose, n) & _all_finite(obs, n)
        safe = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1.0]])  # 1 m ahead
        pose[~ok], obs[~ok] = safe, 0.0
        p, res, cost = _residuals(pose, obj_h, obs)
        ok &= np.isfinite(cost)
        pose[~ok], obs[~ok] = safe, 0.0
        p, res, cost = _residuals(pose, obj_h, obs)

    lam = np.full(n, 1e-3)
    feat_r = np.empty((n, 4, 4))
    for _ in range(int(iterations)):
        # Each Jacobian entry is linear in (u, v, 1) x (r / z, 1 / z), r = corner - centre.
        inv_z = 1.0 / p[..., 2:3]
        feat_r[..., :3] = (p - pose[:, None, :, 3]) * inv_z
        feat_r[..., 3:] = inv_z
        feat = (p * inv_z)[..., :, None] * feat_r[..., None, :]  # (n, 4, 3, 4)
        j = (feat.reshape(n, 4, 12) @ _JAC_MAP).reshape(n, 8, 6)
        j_t = np.swapaxes(j, -1, -2)
        hess = j_t @ j
        grad = j_t @ res.reshape(n, 8, 1)
        diag = hess.reshape(n, 36)[:, ::7]  # view of the diagonal
        diag += lam[:, None] * (diag + 1e-12)
        step = np.linalg.solve(hess, grad)[..., 0]
        pose_new = _cayley_rotation(-step[:, :3]) @ pose
        pose_new[:, :, 3] = pose[:, :, 3] - step[:, 3:]
        with np.errstate(divide="ignore", invalid="ignore"):
            p_new, res_new, cost_new = _residuals(pose_new, obj_h, obs)
        better = cost_new < cost
        b3 = better[:, None, None]
        np.copyto(pose, pose_new, where=b3)
        np.copyto(p, p_new, where=b3)
        np.copyto(res, res_new, where=b3)
        np.copyto(cost, cost_new, where=better)
        lam = np.where(better, 0.1 * lam, 10.0 * lam)

    out = _to_transform(pose[:, :, :3], pose[:, :, 3])
    out[~ok] = np.nan
    rms = np.where(ok, np.sqrt(0.25 * cost), np.inf)
    return out.reshape(batch + (4, 4)), rms.reshape(batch)


def marker_poses(
    corners_norm: np.ndarray, side_m: float, refine: bool = True, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both flip candidates (N-vector solution, each refined on all four corners), best first.

    Returns marker2cam (..., 2, 4, 4), valid (..., 2) and the four-corner RMS reprojection
    error (..., 2) in normalised units, sorted ascending. Both candidates are always kept,
    since multi-camera fusion resolves the flip; for markers seen nearly face-on the flip
    has no separate minimum and both candidates may converge to the same pose.
    """
    corners = check_shape("corners_norm", corners_norm, (4, 2))
    T, valid, _ = nvector_marker_poses(corners, side_m)
    if refine:
        T, err = refine_marker_pose(T, corners[..., None, :, :], side_m, iterations)
    else:
        err = corner_reprojection_rms(T, corners[..., None, :, :], side_m)
    facing = np.einsum("...i,...i->...", T[..., :3, 2], T[..., :3, 3]) < 0
    valid = valid & np.isfinite(err) & facing
    err = np.where(valid, err, np.inf)
    swap = err[..., 1] < err[..., 0]
    T = np.where(swap[..., None, None, None], T[..., ::-1, :, :], T)
    valid = np.where(swap[..., None], valid[..., ::-1], valid)
    err = np.where(swap[..., None], err[..., ::-1], err)
    T[~valid] = np.nan
    return T, valid, err
