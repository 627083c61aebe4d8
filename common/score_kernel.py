"""The observation model's image terms (obs_model._score_stack) as one compiled loop (numba).

The numpy version in common/obs_model.py is the reference: it builds arrays of every
(camera, hypothesis, link, sample, side, probe) and pays numpy's fixed cost of about 100
calls per scoring, plus about 10 us per hypothesis in temporaries. This kernel walks the
same points once per hypothesis and camera with no temporaries, in the same arithmetic
(projection with OpenCV's distortion, the same roundings of probe pixels), so its terms
match the reference to rounding (tests/test_score_kernel.py: 1e-9).

numba compiles on first use (a few seconds) and caches the machine code next to this file
(`cache=True`); `available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_build = jitted_build(globals(), ("_project", "_outside", "_div0"),  # the loop's helpers, compiled into it
                      "_score_loop")
_LOADER = KernelLoader(_build, error_model=None)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def _project(p0, p1, p2, fx, fy, cx, cy, k1, k2, q1, q2, k3, k4, k5, k6, rational, tangential):
    """One camera-frame point -> distorted pixel (CameraModel.project, then the scoring's clamp
    of behind-camera points to -FAR). Scalars only: array views per call cost ~50 ns each."""
    far = 1e6
    if not p2 > 0.0:  # behind the camera (or NaN): fmax(NaN, -FAR) = -FAR in the reference
        return -far, -far
    x, y = p0 / p2, p1 / p2
    xx, yy = x * x, y * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if rational:
        radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    if tangential:
        xy2 = 2.0 * x * y
        xd = x * radial + q1 * xy2 + q2 * (r2 + 2.0 * xx)
        yd = y * radial + q1 * (r2 + 2.0 * yy) + q2 * xy2
    else:
        xd, yd = x * radial, y * radial
    u = fx * xd + cx
    v = fy * yd + cy
    return (min(max(u, -far), far) if u == u else -far), (min(max(v, -far), far) if v == v else -far)


def _outside(a, b, lo, hi):
    """Both ends a, b of a straight run of probes beyond the same edge of [lo, hi): every
    probe between them is on the border."""
    return (a < lo and b < lo) or (a >= hi and b >= hi)


def _score_loop(R, t, centre, cam_p, dist, wh, pts_root, finger, radii, tip_px, tip_probs, tip_norm,
                tip_two_s2, occl, palm_lo, palm_hi, has_mask, mask_flat, mask_geo, has_edges, edge_flat,
                edge_geo, fractions, offsets, weights, out):
    """Per hypothesis h: out[h] = (tip, shown count, silhouette inside count, edge)."""
    C = R.shape[0]
    H = pts_root.shape[0]
    S = fractions.shape[0]
    K = offsets.shape[0]
    T = tip_px.shape[1]
    sampled = has_mask or has_edges
    n_pts = 7 + 3 * S if sampled else 1
    cam = np.empty((n_pts, 3))
    px = np.empty((n_pts, 2))
    # A feature farther than this (in d^2 / 2 sigma^2) adds < 1e-13 to the tip term's log1p:
    # its exp is skipped (the cheap pruning pass scores every hypothesis on every camera).
    tip_e_max = -np.log(1e-13 * tip_norm)
    for h in range(H):
        f = finger[h]
        tip_sum = 0.0
        shown = 0
        n_in = 0
        edge = 0.0
        for c in range(C):
            # Camera-frame chain points: ring (0), link starts (1..3), link ends (4..6), axis samples.
            for q in range(5):
                if not sampled and q != 4:  # only the ring is projected
                    continue
                a0, a1, a2 = pts_root[h, q, 0], pts_root[h, q, 1], pts_root[h, q, 2]
                for i in range(3):
                    v = R[c, i, 0] * a0 + R[c, i, 1] * a1 + R[c, i, 2] * a2 + t[c, i]
                    if q == 4:
                        cam[0, i] = v
                    elif sampled:
                        if q < 3:
                            cam[1 + q, i] = v
                        if q >= 1:
                            cam[3 + q, i] = v
            if sampled:
                for li in range(3):
                    for s in range(S):
                        fr = fractions[s]
                        for i in range(3):
                            a = cam[1 + li, i]
                            cam[7 + li * S + s, i] = a + (cam[4 + li, i] - a) * fr
            fx_c, fy_c, cx_c, cy_c = cam_p[c, 0], cam_p[c, 1], cam_p[c, 2], cam_p[c, 3]
            k1, k2, q1, q2, k3 = dist[c, 0], dist[c, 1], dist[c, 2], dist[c, 3], dist[c, 4]
            k4, k5, k6 = dist[c, 5], dist[c, 6], dist[c, 7]
            rational = k4 != 0.0 or k5 != 0.0 or k6 != 0.0
            tangential = q1 != 0.0 or q2 != 0.0
            for j in range(n_pts):
                px[j, 0], px[j, 1] = _project(cam[j, 0], cam[j, 1], cam[j, 2], fx_c, fy_c, cx_c, cy_c,
                                              k1, k2, q1, q2, k3, k4, k5, k6, rational, tangential)
            rx, ry = px[0, 0], px[0, 1]
            if T > 0:
                found = 0.0
                for k in range(T):
                    dx = rx - tip_px[c, k, 0]
                    dy = ry - tip_px[c, k, 1]
                    e = (dx * dx + dy * dy) / tip_two_s2
                    if e < tip_e_max:
                        found += tip_probs[c, k, f] * np.exp(-e)
                tip_sum += np.log1p(found / tip_norm)
            if occl:
                inside = rx >= -0.5 and rx < wh[c, 0] - 0.5 and ry >= -0.5 and ry < wh[c, 1] - 0.5
                if inside:
                    # _behind_palm: the line of sight from the camera centre to the ring (root frame).
                    t_near, t_far, valid = -np.inf, np.inf, False
                    for i in range(3):
                        ci = centre[c, i]
                        d = pts_root[h, 4, i] - ci
                        t1 = (palm_lo[i] - ci) / d if d != 0.0 else _div0(palm_lo[i] - ci)
                        t2 = (palm_hi[i] - ci) / d if d != 0.0 else _div0(palm_hi[i] - ci)
                        if t1 == t1 and t2 == t2:
                            valid = True
                            t_near = max(t_near, min(t1, t2))
                            t_far = min(t_far, max(t1, t2))
                    hidden = valid and t_near < t_far and t_far > 0.0 and t_near < 1.0 - 1e-6
                    if not hidden:
                        shown += 1
            if not sampled:
                continue
            if has_mask:
                ox, oy = mask_geo[c, 0], mask_geo[c, 1]
                w, hh, off = int(mask_geo[c, 2]), int(mask_geo[c, 3]), int(mask_geo[c, 4])
                for j in range(7, n_pts):  # _ImageStack.lookup_image; on the border: False
                    x_img, y_img = px[j, 0] - ox, px[j, 1] - oy
                    if x_img >= 1.0 and x_img < w - 1.0 and y_img >= 1.0 and y_img < hh - 1.0:
                        if mask_flat[int(y_img) * w + int(x_img) + off]:
                            n_in += 1
            if has_edges:
                ox, oy = edge_geo[c, 0], edge_geo[c, 1]
                w, hh, off = int(edge_geo[c, 2]), int(edge_geo[c, 3]), int(edge_geo[c, 4])
                x_hi, y_hi = w - 1.0, hh - 1.0
                fx = cam_p[c, 0]
                for li in range(3):
                    tx = px[4 + li, 0] - px[1 + li, 0]
                    ty = px[4 + li, 1] - px[1 + li, 1]
                    inv_len = 1.0 / max(np.sqrt(tx * tx + ty * ty), 1e-9)
                    nx, ny = -ty * inv_len, tx * inv_len
                    r_m = radii[f, li]
                    for s in range(S):
                        j = 7 + li * S + s
                        radius = fx * r_m / max(cam[j, 2], 1e-6)
                        ix, iy = px[j, 0] - ox, px[j, 1] - oy
                        for side in (-1.0, 1.0):
                            bx, by = ix + side * (radius * nx), iy + side * (radius * ny)
                            found = 0.0
                            x0, x1 = bx + offsets[0] * nx, bx + offsets[K - 1] * nx
                            y0, y1 = by + offsets[0] * ny, by + offsets[K - 1] * ny
                            if (x0 >= 1.0 and x0 < x_hi and y0 >= 1.0 and y0 < y_hi
                                    and x1 >= 1.0 and x1 < x_hi and y1 >= 1.0 and y1 < y_hi):
                                # Both ends inside: so is every probe (monotone in the ascending
                                # offsets), no per-probe bounds test; a miss adds an exact 0.0
                                # (measured: the kernel 13-16% faster).
                                for k in range(K):
                                    px_k, py_k = bx + offsets[k] * nx, by + offsets[k] * ny
                                    found += weights[k] * edge_flat[int(py_k) * w + int(px_k) + off]
                            elif not (_outside(x0, x1, 1.0, x_hi) or _outside(y0, y1, 1.0, y_hi)):
                                for k in range(K):  # _ImageStack.lookup_image; on the border: False
                                    px_k, py_k = bx + offsets[k] * nx, by + offsets[k] * ny
                                    if px_k >= 1.0 and px_k < x_hi and py_k >= 1.0 and py_k < y_hi:
                                        if edge_flat[int(py_k) * w + int(px_k) + off]:
                                            found += weights[k]
                            edge += np.log1p(found)
        out[h, 0] = tip_sum
        out[h, 1] = shown
        out[h, 2] = n_in
        out[h, 3] = edge


def _div0(x):
    """x / 0.0 as numpy gives it (inf with x's sign, NaN for 0)."""
    if x > 0.0:
        return np.inf
    if x < 0.0:
        return -np.inf
    return np.nan


def _model_args(model) -> tuple:
    """The kernel's arguments that depend on the model only (built once per model and config)."""
    cfg = model.config
    cached = model.__dict__.get("_kernel_model_args")
    if cached is not None and cached[0] is cfg:
        return cached[1]
    args = (np.array(model.hand.link_radii_m, float),
            2 * np.pi * cfg.tip_sigma_px**2 * cfg.tip_q * cfg.tip_lambda_per_px2,
            2 * cfg.tip_sigma_px**2, bool(cfg.occlusion_aware_tip),
            tuple(np.array(b, float) for b in model.hand.palm_box_root),
            tuple(np.array(a, float) for a in (model._axis_fractions, model._edge_offsets_px,
                                               model._edge_weights)))
    model.__dict__["_kernel_model_args"] = (cfg, args)
    return args


def _stack_args(st, model) -> tuple:
    """The kernel's per-stack arguments (built once per camera stack, which a frame set's
    scorings share)."""
    args = st.__dict__.get("_kernel_args")
    if args is None:
        radii, tip_norm, tip_2s2, occlusion_aware, palm_box, sampling = _model_args(model)
        geo = []
        for images in (st.mask, st.edges):
            if images is None:
                geo += [False, np.zeros(1, bool), np.zeros((len(st.fx), 5))]
            else:
                g = np.empty((len(images.width), 5))
                g[:, 0:2] = images.origin_xy - 1.5
                g[:, 2], g[:, 3], g[:, 4] = images.width, images.height, images.offset
                geo += [True, np.ascontiguousarray(images.flat, bool), g]  # no copy
        args = (tuple(np.array(a, float) for a in (st.R, st.t, st.cam_centre_root, st.cam_params, st.dist,
                                                    st.wh)),  # own C-ordered copies: one compiled signature
                (radii, np.array(st.tip_px, float), np.array(st.tip_probs, float), tip_norm, tip_2s2,
                 occlusion_aware, *palm_box, *geo, *sampling))
        object.__setattr__(st, "_kernel_args", args)  # the stack is frozen; this is a cache
    return args


def score_terms(kernel, st, finger: np.ndarray, pts_root: np.ndarray, model) -> np.ndarray:
    """(H, 4) tip, shown count, silhouette count and edge sums of one camera stack."""
    cams, rest = _stack_args(st, model)
    out = np.empty((len(finger), 4))
    kernel(*cams, np.ascontiguousarray(pts_root, float), np.ascontiguousarray(finger, np.int64), *rest, out)
    return out


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code, about 1 s) happens
    when the kernel is loaded, not in a tracker's first frame set."""
    C, H = 1, 1
    eye = np.eye(3)[None]
    images = np.zeros(16, bool)
    geo = np.array([[0.0, 0.0, 4.0, 4.0, 0.0]])
    kernel(eye, np.array([[0.0, 0.0, 1.0]]), np.zeros((C, 3)), np.array([[500.0, 500.0, 2.0, 2.0]]),
           np.zeros((C, 8)), np.array([[4.0, 4.0]]), np.zeros((H, 5, 3)), np.zeros(H, np.int64),
           np.full((5, 3), 0.01), np.zeros((C, 1, 2)), np.zeros((C, 1, 5)), 1.0, 18.0, True,
           np.zeros(3), np.ones(3), True, images, geo, True, images, geo, np.array([0.5]),
           np.array([-1.0, 0.0, 1.0]), np.ones(3), np.empty((H, 4)))
