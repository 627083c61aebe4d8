"""Square-marker pose from four image corners: the paper's N-vector solution plus refinement.

El-Sawah, Georganas, Petriu (IEEE TIM 2008), section III-A-3, eqs. 1-9, batched over any
leading shape `...`. Pure numpy, no Python loop over the batch; the
refinement also runs as a compiled loop (common/marker_pose_kernel.py, the default when numba
is there).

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

Latency: a tracker calls this for one marker (two candidates) at a time, so the cost is
numpy's per-call overhead, not arithmetic. The code therefore keeps the number of numpy calls
small: structure in constant maps applied by one matmul, component- or feature-major arrays so
elementwise steps act on contiguous rows, one error-state context per function, and callers
batch every marker of every camera into one call (np.linalg's per-call checks are then paid
once). The arithmetic is the paper's and the refinement's.
"""

from __future__ import annotations

import itertools

import numpy as np

from common.geometry import check_shape
from common.kernel_loader import compiled_loops


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve for (..., k, k), (..., k, n); a singular system gives NaN (the others
    are still solved). np.linalg's checks cost ~13 us a call over its LAPACK gufunc; the
    tracker pays them once per frame set by solving every camera's markers in one batch."""
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:  # rare: solve one by one, NaN for the singular ones
        out = np.full(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]) + b.shape[-2:], np.nan)
        a_b, b_b = np.broadcast_to(a, out.shape[:-2] + a.shape[-2:]), np.broadcast_to(b, out.shape)
        for i in np.ndindex(out.shape[:-2]):
            try:
                out[i] = np.linalg.solve(a_b[i], b_b[i])
            except np.linalg.LinAlgError:
                pass
        return out


def _eigvals(a: np.ndarray) -> np.ndarray:
    """np.linalg.eigvals for finite (..., k, k), always complex."""
    return np.linalg.eigvals(a).astype(complex, copy=False)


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


def _object_points_h(side_m: float) -> np.ndarray:
    """Homogeneous corner coordinates (4, 4): (x, y, 0, 1)."""
    h = 0.5 * _check_side(side_m)
    return np.array([[-h, h, 0.0, 1.0], [h, h, 0.0, 1.0], [h, -h, 0.0, 1.0], [-h, -h, 0.0, 1.0]])


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dot products over the last axis; a plain ufunc reduce is cheaper than np.sum here."""
    return np.add.reduce(x * y, axis=-1)


def _all(mask: np.ndarray) -> bool:
    """mask.all(), without its per-call overhead."""
    return np.count_nonzero(mask) == mask.size


def _to_transform(pose34: np.ndarray) -> np.ndarray:
    """(..., 3, 4) rows [R | t] -> (..., 4, 4)."""
    T = np.zeros(pose34.shape[:-2] + (4, 4))
    T[..., :3, :] = pose34
    T[..., 3, 3] = 1.0
    return T


# --- the quartic in u (eqs 6-7) ------------------------------------------------------------
# With features f = (1, P, Q, S), the unscaled linear terms are _LIN.T @ f:
#   d0 = Q - S, n0 = S - P - Q, d1 = 1 - S, n1 = S - P  (D = d0 + d1 u, N = n0 + n1 u)
#   g0 = 2 (P - Q), g1 = 2 P, g2 = 1                    (g = u^2 + 2 P u + 2 (P - Q))
#   and Q, 1 for the remaining terms; u = scale * v multiplies a degree-k term by scale^k.
_LIN_NAMES = ("d0", "n0", "d1", "n1", "g0", "g1", "g2", "Q", "1")
_LIN = np.array(
    [  # d0  n0  d1  n1  g0  g1  g2  Q   1
        [0, 0, 1, 0, 0, 0, 1, 0, 1],  # 1
        [0, -1, 0, -1, 2, 2, 0, 0, 0],  # P
        [1, -1, 0, 0, -2, 0, 0, 1, 0],  # Q
        [-1, 1, -1, 1, 0, 0, 0, 0, 0],  # S
    ],
    dtype=float,
)
_LIN_SCALE_POW = np.array([0, 0, 1, 1, 0, 1, 2, 0, 0], dtype=float)


def _quartic_map() -> np.ndarray:
    """Constant (80, 5) map from the products (g0, g1, g2, Q, 1) x (d0, n0, d1, n1)^2 of the
    scaled linear terms to the quartic's coefficients (low -> high) in v:
        g D^2 - 2 Q N D - N^2,  D = d0 + d1 v, N = n0 + n1 v, g = g0 + g1 v + g2 v^2.
    """
    g_idx = {"g0": 0, "g1": 1, "g2": 2, "Q": 3, "1": 4}
    y_idx = {"d0": 0, "n0": 1, "d1": 2, "n1": 3}
    out = np.zeros((80, 5))

    def add(g: str, y1: str, y2: str, degree: int, value: float) -> None:
        out[16 * g_idx[g] + 4 * y_idx[y1] + y_idx[y2], degree] += value

    for b, c in itertools.product(range(2), repeat=2):
        d_b, d_c, n_b, n_c = f"d{b}", f"d{c}", f"n{b}", f"n{c}"
        for a in range(3):
            add(f"g{a}", d_b, d_c, a + b + c, 1.0)  # g D^2
        add("Q", n_b, d_c, b + c, -2.0)  # -2 Q N D
        add("1", n_b, n_c, b + c, -1.0)  # -N^2
    return out


_QUARTIC_MAP = _quartic_map()
# Companion matrix of a monic quartic: _COMPANION - monic[:, :, None] * _LAST_COLUMN.
_COMPANION = np.eye(4, k=-1)
_LAST_COLUMN = np.array([0.0, 0.0, 0.0, 1.0])


def _quartic_real_roots(monic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real parts (n, 4) of the roots of finite monic quartics (n, 5), coefficients low ->
    high degree, and whether each root is real: batched companion-matrix eigenvalues.

    (A guarded Newton step per root changed them by < 1e-12 on real and random markers, i.e.
    numerical noise, so there is none.)
    """
    roots = _eigvals(_COMPANION - monic[:, :4, None] * _LAST_COLUMN)
    x = roots.real
    return x, np.abs(roots.imag) <= 1e-7 * np.maximum(1.0, np.abs(x))


# Component-first layouts (3, n, 4): x, y, z of a vector per marker and corner or root, so
# that elementwise steps act on contiguous rows.
_CHORD_FROM, _CHORD_TO = np.array([0, 1, 0]), np.array([1, 2, 2])  # half chords P, Q, S
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])  # cross products along axis 0
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])[:, None, None]


def _sum3(x: np.ndarray) -> np.ndarray:
    """Sum over the leading (x, y, z) axis."""
    return np.add.reduce(x, axis=0)


def _nvector_solutions(obs: np.ndarray, side: float):
    """All four roots for corners (n, 4, 2): marker2cam (4, 4, n, 4) (row, column, marker,
    root), valid (n, 4), D error (n, 4), is_real (n, 4). See nvector_marker_poses."""
    n = obs.shape[0]
    m = np.empty((3, n, 4))  # N-vectors (eq 1, f = 1) of the corners A, B, C, D
    m[:2] = obs.transpose(2, 0, 1)
    m[2] = 1.0
    m /= np.sqrt(_sum3(m * m))
    chord = m[:, :, _CHORD_FROM] - m[:, :, _CHORD_TO]
    pqs = 0.5 * _sum3(chord * chord)  # P, Q, S = 1 - mA.mB, 1 - mB.mC, 1 - mA.mC as |x - y|^2 / 2
    scale = np.sqrt(pqs[:, 2])  # u = scale * v keeps the quartic well scaled

    lin = pqs @ _LIN[1:] + _LIN[0]  # (n, 9), named by _LIN_NAMES
    scaled = lin * scale[:, None] ** _LIN_SCALE_POW
    y = scaled[:, :4]
    yy = (y[:, :, None] * y[:, None, :]).reshape(n, 16)
    coef = (scaled[:, 4:, None] * yy[:, None, :]).reshape(n, 80) @ _QUARTIC_MAP  # degree 4 in v
    monic = coef / coef[:, 4:5]
    ok_in = (scale > 1e-12) & np.isfinite(np.add.reduce(monic, axis=-1)) & (np.abs(coef[:, 4]) > _TINY)
    if not _all(ok_in):  # degenerate or non-finite corners: NaN roots, so no valid solution
        monic[~ok_in] = [1.0, 0.0, 0.0, 0.0, 1.0]  # harmless v^4 + 1 for the eigenvalues
        scale = np.where(ok_in, scale, np.nan)

    roots_v, is_real = _quartic_real_roots(monic)  # (n, 4)
    u = roots_v * scale[:, None]
    dn = lin[:, 2:4, None] * u[:, None, :] + lin[:, 0:2, None]  # D(u), N(u): (n, 2, 4)
    a = 1.0 + u  # depth ratios a = rA / rB, c = rC / rB
    c = 1.0 + dn[:, 1] / dn[:, 0]

    # Points divided by rB; rB from L, averaging |AB| and |BC| (equal for real roots).
    a_ma, c_mc, m_b = a * m[:, :, 0:1], c * m[:, :, 2:3], m[:, :, 1:2]  # (3, n, 4)
    ab, bc, a_plus_c = m_b - a_ma, c_mc - m_b, a_ma + c_mc
    ab2 = _sum3(ab * ab)
    r_b = side * np.sqrt(2.0 / (ab2 + _sum3(bc * bc)))

    # Eqs 8-9 in the paper frame: X along AB, Y along BC, Z = X x Y, origin B.
    # Marker (IPPE) frame: x = X, y = -Y, z = -Z, origin at the centre (A + C) / 2.
    pose = np.empty((4, 4, n, 4))
    x_ax = np.divide(ab, np.sqrt(ab2), out=pose[:3, 0])
    y_ax = bc - _sum3(bc * x_ax) * x_ax
    y_ax /= np.sqrt(_sum3(y_ax * y_ax))
    np.negative(y_ax, out=pose[:3, 1])
    normal = np.subtract(y_ax[_NEXT] * x_ax[_PREV], y_ax[_PREV] * x_ax[_NEXT], out=pose[:3, 2])
    origin = np.multiply(0.5 * r_b, a_plus_c, out=pose[:3, 3])
    pose[3] = _LAST_ROW
    p_d = a_plus_c - m_b
    d_res = p_d[:2] / p_d[2] - obs[:, 3].T[:, :, None]
    d_err = np.sqrt(_sum3(d_res * d_res))
    facing = _sum3(normal * origin)  # < 0: printed face towards the camera
    # facing < 0 also needs a finite rotation and origin (NaN fails every comparison).
    valid = (np.minimum(a, c) > 0) & (r_b > 0) & (facing < 0) & np.isfinite(d_err)
    # Slot 1 prefers the normal tilted to the other side of the line of sight (the flip): the
    # normal's component across the view direction, scaled by |origin|^2 (sign unchanged).
    tilt = normal * _sum3(origin * origin) - facing * origin
    return pose, valid, d_err, is_real, tilt


def _flip_pair(d_err, is_real, tilt) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n, 2) of the best root and of its planar flip, and whether each exists;
    d_err is inf for invalid roots."""
    n = len(d_err)
    rows = np.arange(n)
    keys = np.empty((n, 2, 4))
    # Slot 0: smallest D error, real roots first.
    np.add(d_err, np.where(is_real, 0.0, 1e6), out=keys[:, 0])
    first = np.argmin(keys[:, 0], axis=-1)
    # Slot 1: prefer a candidate whose normal tilts to the other side of the line of
    # sight than slot 0's (the flip, not a near-duplicate P3P root), then real roots.
    opposite = _sum3(tilt * tilt[:, rows, first][:, :, None]) < 0
    keys[:, 1] = d_err + np.where(is_real, 0.0, 1e3) + np.where(opposite, 0.0, 1e6)
    keys[rows, 1, first] = np.inf
    return np.argmin(keys, axis=-1), np.isfinite(np.min(keys, axis=-1))


def _nvector_pairs(obs: np.ndarray, side: float, kernel: str = "auto"):
    """Best and flip solution per marker: marker2cam (n, 2, 4, 4), valid (n, 2), D error
    (n, 2); invalid slots hold unspecified poses and infinite error. kernel="auto": the
    compiled loop of common/marker_pose_kernel.py when numba is there."""
    compiled = compiled_loops(kernel, "marker_pose_kernel")
    if compiled is not None:
        from common.marker_pose_kernel import nvector_pairs

        return nvector_pairs(compiled, obs, side)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        pose, valid, d_err, is_real, tilt = _nvector_solutions(obs, side)
        d_err = np.where(valid, d_err, np.inf)
        pick, valid = _flip_pair(d_err, is_real, tilt)
    rows = np.arange(len(obs))[:, None]
    return pose.transpose(2, 3, 0, 1)[rows, pick], valid, np.where(valid, d_err[rows, pick], np.inf)


def nvector_marker_poses(
    corners_norm: np.ndarray, side_m: float, kernel: str = "auto"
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
    marker2cam, valid, d_err = _nvector_pairs(corners.reshape(-1, 4, 2), side, kernel)
    marker2cam[~valid] = np.nan
    return (
        marker2cam.reshape(batch + (2, 4, 4)),
        valid.reshape(batch + (2,)),
        d_err.reshape(batch + (2,)),
    )


# --- four-corner refinement ----------------------------------------------------------------
# numpy's per-call overhead dominates a batch of two candidates, so the refinement keeps its
# per-corner work feature-major (rows: per-corner quantities in a fixed layout, columns: batch
# elements), where every elementwise step is a single call on contiguous rows and the geometry
# lives in constant maps applied by one matmul. Poses are 4x4 marker2cam.
#
# Corner rows are indexed (j, i, c) -> 12 j + 4 i + c for corner c, coordinate i of (x, y, z)
# and Jacobian factor j of (rx, ry, rz, 1), r = corner - marker centre (camera frame).
_XYZ, _Z, _R1 = slice(0, 48), slice(48, 96), slice(96, 144)  # rows of X = corner map @ pose
_COST = 48  # r^T r in the flattened (7, 7) normal equations [J | r]^T [J | r]


def _unit_corner_map() -> np.ndarray:
    """Constant (144, 16) map from marker2cam (flattened) of a marker with side 1 to its
    corners' x, y, z, to z and to (rx, ry, rz, 1), each in the (j, i, c) row layout."""
    obj_h = _object_points_h(1.0)  # (corner, x y z 1)
    out = np.zeros((144, 16))
    for j, i, c in itertools.product(range(4), range(3), range(4)):
        row = 12 * j + 4 * i + c
        out[row, 4 * i : 4 * i + 4] = obj_h[c]  # coordinate i of the corner
        out[48 + row, 8:12] = obj_h[c]  # z
        if j < 3:
            out[96 + row, 4 * j : 4 * j + 3] = obj_h[c, :3]  # r_j: no translation
        else:
            out[96 + row, 15] = 1.0  # the 1 of the last row
    return out


_UNIT_CORNER_MAP = _unit_corner_map()
_SIDE_SCALED = np.array([1.0, 1.0, 1.0, 0.0] * 3 + [0.0] * 4)  # entries multiplying x, y (z = 0)


def _corner_map(side: float) -> np.ndarray:
    """_unit_corner_map for a marker of side `side` (m)."""
    return _UNIT_CORNER_MAP * (1.0 + (side - 1.0) * _SIDE_SCALED)


def _normal_equations(pose: np.ndarray, corner_map: np.ndarray, obs8: np.ndarray) -> np.ndarray:
    """[J | r]^T [J | r] (m, 49), flattened (7, 7), of poses (m, 4, 4) against corners obs8
    (8, m: u0..u3, v0..v3): J^T J, J^T r and the cost r^T r (entry _COST). J is the Jacobian
    of the residuals r = (u, v) - obs for the update of _jacobian_map. A pose with a corner
    not in front of the camera (z <= 1e-9) gets cost NaN."""
    X = corner_map @ pose.reshape(-1, 16).T
    inv_z = 1.0 / X[_Z]
    uv1 = X[_XYZ] * inv_z  # (u, v, 1) = (x, y, z) / z
    feat_res = np.empty((56, len(pose)))  # Jacobian features (u, v, 1) x (r, 1) / z, residuals
    np.subtract(uv1[:8], obs8, out=feat_res[48:])
    np.multiply(uv1 * inv_z, X[_R1], out=feat_res[:48])
    jac_res = (feat_res.T @ _JAC_MAP).reshape(-1, 8, 7)
    normal = (jac_res.transpose(0, 2, 1) @ jac_res).reshape(-1, 49)
    if np.minimum.reduce(X[48:52], axis=None) <= 1e-9:  # rare: mark the poses concerned
        normal[np.minimum.reduce(X[48:52], axis=0) <= 1e-9, _COST] = np.nan
    return normal


def _corner_cost(pose: np.ndarray, side: float, obs8: np.ndarray) -> np.ndarray:
    """Sum of squared corner residuals (m,) of poses (m, 4, 4): inf if a corner is behind the
    camera, NaN for NaN poses or corners."""
    corner_map = _corner_map(side)
    cost = _normal_equations(pose, corner_map, obs8)[:, _COST]
    z_min = np.minimum.reduce((corner_map @ pose.reshape(-1, 16).T)[48:52], axis=0)
    return np.where(z_min <= 1e-9, np.inf, cost)


def _jacobian_map() -> np.ndarray:
    """Constant (56, 56) map from the features (u, v, 1) x (rx, ry, rz, 1) / z of the four
    corners (rows (j, i, c) as in _normal_equations) and the residuals (8) to [J | residual]
    (8, 7), the Jacobian d(u0..u3, v0..v3) / d(w, dt) for the update R <- rot(w) R,
    t <- t + dt, where r = corner - marker centre (camera frame) and (u, v) = corner / z:
        du = (-u ry, rz + u rx, -ry, 1, 0, -u) / z,  dv = (-v ry - rz, v rx, rx, 0, 1, -v) / z.
    """
    terms = (  # (feature, residual u or v, column, sign); "s" is the 1 / z
        ("uy", 0, 0, -1), ("1z", 0, 1, 1), ("ux", 0, 1, 1), ("1y", 0, 2, -1), ("1s", 0, 3, 1),
        ("us", 0, 5, -1),
        ("vy", 1, 0, -1), ("1z", 1, 0, -1), ("vx", 1, 1, 1), ("1x", 1, 2, 1), ("1s", 1, 4, 1),
        ("vs", 1, 5, -1),
    )  # fmt: skip
    out = np.zeros((56, 56))
    for (a, b), uv_row, col, sign in terms:
        for corner in range(4):
            feature = 12 * "xyzs".index(b) + 4 * "uv1".index(a) + corner
            out[feature, 7 * (4 * uv_row + corner) + col] = sign
    for row in range(8):
        out[48 + row, 7 * row + 6] = 1.0
    return out


_JAC_MAP = _jacobian_map()
_DIAG6 = np.diag([1.0] * 6 + [0.0]).ravel()  # the J^T J diagonal in [J^T J | J^T r] (7, 7)


def _quaternion_rotation_map() -> np.ndarray:
    """Constant (16, 17) map from q q^T (flattened) of a quaternion q = (x, y, z, w) to
    |q|^2 [[R(q), 0], [0, 1]] (flattened 4x4) and |q|^2."""
    idx = {a + b: 4 * i + j for i, a in enumerate("xyzw") for j, b in enumerate("xyzw")}
    norm2 = ((1, "xx"), (1, "yy"), (1, "zz"), (1, "ww"))
    terms = {  # output (row-major 4x4, 16 = |q|^2): [(coefficient, q_i q_j)]
        0: ((1, "ww"), (1, "xx"), (-1, "yy"), (-1, "zz")), 1: ((2, "xy"), (-2, "zw")),
        2: ((2, "xz"), (2, "yw")), 4: ((2, "xy"), (2, "zw")),
        5: ((1, "ww"), (-1, "xx"), (1, "yy"), (-1, "zz")), 6: ((2, "yz"), (-2, "xw")),
        8: ((2, "xz"), (-2, "yw")), 9: ((2, "yz"), (2, "xw")),
        10: ((1, "ww"), (-1, "xx"), (-1, "yy"), (1, "zz")), 15: norm2, 16: norm2,
    }  # fmt: skip
    out = np.zeros((16, 17))
    for col, products in terms.items():
        for coef, name in products:
            out[idx[name], col] += coef
    return out


_QUAT_ROT_MAP = _quaternion_rotation_map()
# The Cayley quaternion (-w / 2, 1) of a step (w, dt) (m, 6): step[:, :4] * scale + offset.
_CAYLEY_SCALE = np.array([-0.5, -0.5, -0.5, 0.0])
_CAYLEY_OFFSET = np.array([0.0, 0.0, 0.0, 1.0])


def _cayley_rotation_of_step(step: np.ndarray) -> np.ndarray:
    """[[R, 0], [0, 1]] (m, 4, 4) for rotation vectors -step[:, :3], R by the Cayley map.

    Unit quaternion ~ (-w / 2, 1), i.e. R = I + g K + (g / 2) K^2 with K = [-w]_x and
    g = 1 / (1 + |w|^2 / 4); it equals exp(K) to first order (angle 2 atan(|w| / 2)), which
    is all a Gauss-Newton update needs.
    """
    q = step[:, :4] * _CAYLEY_SCALE + _CAYLEY_OFFSET
    rot_h = (q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ _QUAT_ROT_MAP
    return (rot_h[:, :16] / rot_h[:, 16:]).reshape(-1, 4, 4)


def _refine_lm(pose: np.ndarray, obs: np.ndarray, side: float, iterations: int, kernel: str = "auto"):
    """Levenberg-Marquardt core on marker2cam (m, 4, 4) and corners (m, 4, 2); returns the
    refined poses and the corners' sum of squared residuals (m,). Elements that are not finite
    or put a corner behind the camera come back NaN with cost inf. kernel="auto": the compiled
    loop of common/marker_pose_kernel.py when numba is there (the same to rounding)."""
    compiled = compiled_loops(kernel, "marker_pose_kernel")
    if compiled is not None:
        from common.marker_pose_kernel import refine

        return refine(compiled, pose, obs, side, iterations)
    m = len(pose)
    corner_map = _corner_map(side)
    obs8 = obs.transpose(2, 1, 0).reshape(8, m)
    normal = _normal_equations(pose, corner_map, obs8)
    ok = np.isfinite(normal[:, _COST])
    if not _all(ok):  # refine the good ones only; each element's LM is independent
        out_pose, out_cost = np.full(pose.shape, np.nan), np.full(m, np.inf)
        if ok.any():
            out_pose[ok], out_cost[ok] = _refine_lm(pose[ok], obs[ok], side, iterations, "numpy")
        return out_pose, out_cost

    lam_diag = np.full((m, 1), 1e-3) * _DIAG6  # Marquardt damping on the J^T J diagonal
    for _ in range(int(iterations)):
        damped = (normal + (normal + 1e-12) * lam_diag).reshape(m, 7, 7)
        step = _solve(damped[:, :6, :6], damped[:, :6, 6:])[..., 0]
        pose_new = _cayley_rotation_of_step(step) @ pose
        pose_new[:, :3, 3] = pose[:, :3, 3] - step[:, 3:]
        # The linearisation at the new pose gives its cost and, if kept, the next step.
        normal_new = _normal_equations(pose_new, corner_map, obs8)
        better = normal_new[:, _COST] < normal[:, _COST]  # False for NaN: a corner behind
        if _all(better):
            pose, normal = pose_new, normal_new
            lam_diag *= 0.1
            continue
        np.copyto(pose, pose_new, where=better[:, None, None])
        np.copyto(normal, normal_new, where=better[:, None])
        lam_diag *= np.where(better, 0.1, 10.0)[:, None]
    return pose, normal[:, _COST]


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
    side = _check_side(side_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = _corner_cost(T, side, obs.transpose(2, 1, 0).reshape(8, -1))
    return np.sqrt(0.25 * cost).reshape(batch)


def refine_marker_pose(
    marker2cam: np.ndarray, corners_norm: np.ndarray, side_m: float, iterations: int = 6,
    kernel: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on all four corners' reprojection error (6-DOF), batched.

    marker2cam (..., 4, 4) and corners_norm (..., 4, 2) broadcast over their batch shapes.
    Fixed iteration count; per-element Marquardt damping, a step is kept only if it lowers
    the cost. Update: R <- cayley(w) R, t <- t + dt (camera-frame rotation about the marker
    centre, which decouples rotation from translation far better than a full twist).
    Returns (refined marker2cam (..., 4, 4), corner RMS error (...) in normalised units).
    Poses that are non-finite or put a corner behind the camera come back NaN, error inf.
    `kernel`: "auto" (compiled when numba is there) or "numpy" (the reference).
    """
    batch, T, obs = _flatten_pair(marker2cam, corners_norm)
    side = _check_side(side_m)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        pose, cost = _refine_lm(_to_transform(T[:, :3, :]), obs, side, iterations, kernel)
    return pose.reshape(batch + (4, 4)), np.sqrt(0.25 * cost).reshape(batch)


def marker_poses(
    corners_norm: np.ndarray, side_m: float, refine: bool = True, iterations: int = 6,
    kernel: str = "auto",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both flip candidates (N-vector solution, each refined on all four corners), best first.

    Returns marker2cam (..., 2, 4, 4), valid (..., 2) and the four-corner RMS reprojection
    error (..., 2) in normalised units, sorted ascending. Both candidates are always kept,
    since multi-camera fusion resolves the flip; for markers seen nearly face-on the flip
    has no separate minimum and both candidates may converge to the same pose.
    `kernel`: the refinement compiled ("auto", when numba is there) or numpy's ("numpy", the
    reference).
    """
    corners = check_shape("corners_norm", corners_norm, (4, 2))
    side = _check_side(side_m)
    batch = corners.shape[:-2]
    obs = corners.reshape(-1, 4, 2)
    n = obs.shape[0]
    pose, valid, _ = _nvector_pairs(obs, side, kernel)
    if not _all(valid):
        pose[~valid] = np.nan
    pose = pose.reshape(2 * n, 4, 4)
    obs2 = np.repeat(obs, 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if refine:
            pose, cost = _refine_lm(pose, obs2, side, iterations, kernel)
        else:
            cost = _corner_cost(pose, side, obs2.transpose(2, 1, 0).reshape(8, -1))
        err = np.sqrt(0.25 * cost).reshape(n, 2)
    pose = pose.reshape(n, 2, 4, 4)
    facing = _dot(pose[..., :3, 2], pose[..., :3, 3]) < 0  # printed face towards the camera
    valid = valid & np.isfinite(err) & facing
    err = np.where(valid, err, np.inf)
    swap = err[:, 1] < err[:, 0]
    if swap.any():
        order = np.where(swap[:, None], [1, 0], [0, 1])
        rows = np.arange(n)[:, None]
        pose, valid, err = pose[rows, order], valid[rows, order], err[rows, order]
    if not _all(valid):
        pose[~valid] = np.nan
    return pose.reshape(batch + (2, 4, 4)), valid.reshape(batch + (2,)), err.reshape(batch + (2,))
