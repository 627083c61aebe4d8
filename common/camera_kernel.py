"""Undistortion (camera.CameraModel._undistort_xy) as one compiled loop (numba).

CameraModel._undistort_xy is the reference: a frame set undistorts a few marker corners and
fingertip centres per camera, so its cost is numpy's fixed cost of about 60 calls per call.
This loop runs the same fixed-point iterations and Newton steps (a step kept only where it
lowers the residual) per point, with the same trimmed polynomials, so it matches the
reference to rounding (tests/test_camera.py: 1e-12). One difference: the reference stops
its Newton steps when every point has converged, this loop per point (a converged point's
further steps change it by less than 1e-15).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import functools

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_build = jitted_build(globals(), ("_horner", "_distortion"), "_undistort_loop")
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def _horner(r2, c):
    """camera._horner: c[0] + c[1] r2 + ... for one r2."""
    acc = c[c.shape[0] - 1]
    for i in range(c.shape[0] - 2, -1, -1):
        acc = c[i] + r2 * acc
    return acc


def _undistort_loop(px, fx, fy, cx, cy, num, den, dnum, dden, p1, p2, fp_iters, newton_iters, out):
    """CameraModel._undistort_xy of pixels (n, 2) into out (n, 2) (normalised x, y)."""
    rational = den.shape[0] > 1
    tangential = p1 != 0.0 or p2 != 0.0
    for i in range(px.shape[0]):
        tx = (px[i, 0] - cx) / fx
        ty = (px[i, 1] - cy) / fy
        if not tangential:  # along the ray from the centre: (x, y) = s (tx, ty)
            t2 = tx * tx + ty * ty
            s = 1.0
            for _ in range(fp_iters):
                r2 = t2 * (s * s)
                n = _horner(r2, num)
                s = _horner(r2, den) / n if rational else 1.0 / n
            r2 = t2 * (s * s)
            radial = _horner(r2, num) / _horner(r2, den) if rational else _horner(r2, num)
            miss = s * radial - 1.0
            err = miss * miss * t2
            for _ in range(newton_iters):
                if not err >= 1e-30:
                    break
                slope = _horner(r2, dnum)
                if rational:
                    slope = (slope - radial * _horner(r2, dden)) / _horner(r2, den)
                cand_s = s - miss / (radial + 2.0 * r2 * slope)
                cand_r2 = t2 * (cand_s * cand_s)
                cand_radial = _horner(cand_r2, num) / _horner(cand_r2, den) if rational else \
                    _horner(cand_r2, num)
                cand_miss = cand_s * cand_radial - 1.0
                cand_err = cand_miss * cand_miss * t2
                if cand_err < err:
                    s, r2, radial, miss, err = cand_s, cand_r2, cand_radial, cand_miss, cand_err
            out[i, 0], out[i, 1] = tx * s, ty * s
            continue
        x, y = tx, ty
        for _ in range(fp_iters):  # fixed point, as OpenCV
            r2 = x * x + y * y
            n = _horner(r2, num)
            icdist = _horner(r2, den) / n if rational else 1.0 / n
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = (tx - dx) * icdist, (ty - dy) * icdist
        xd, yd, j00, j01, j11 = _distortion(x, y, num, den, dnum, dden, p1, p2, rational)
        rx, ry = xd - tx, yd - ty
        err = rx * rx + ry * ry
        for _ in range(newton_iters):
            if not err >= 1e-30:
                break
            det = j00 * j11 - j01 * j01
            cand_x = x - (j11 * rx - j01 * ry) / det
            cand_y = y - (j00 * ry - j01 * rx) / det
            xd, yd, c00, c01, c11 = _distortion(cand_x, cand_y, num, den, dnum, dden, p1, p2, rational)
            cand_rx, cand_ry = xd - tx, yd - ty
            cand_err = cand_rx * cand_rx + cand_ry * cand_ry
            if cand_err < err:
                x, y, rx, ry, err = cand_x, cand_y, cand_rx, cand_ry, cand_err
                j00, j01, j11 = c00, c01, c11
        out[i, 0], out[i, 1] = x, y


def _distortion(x, y, num, den, dnum, dden, p1, p2, rational):
    """CameraModel._distortion with the Jacobian, tangential terms on, for one point."""
    xx, yy = x * x, y * y
    r2 = xx + yy
    radial = _horner(r2, num) / _horner(r2, den) if rational else _horner(r2, num)
    xy2 = 2.0 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + p2 * xy2
    slope = _horner(r2, dnum)
    if rational:
        slope = (slope - radial * _horner(r2, dden)) / _horner(r2, den)
    j00 = radial + 2.0 * xx * slope + (2.0 * p1 * y + 6.0 * p2 * x)
    j01 = 2.0 * x * y * slope + (2.0 * p1 * x + 2.0 * p2 * y)
    j11 = radial + 2.0 * yy * slope + (6.0 * p1 * y + 2.0 * p2 * x)
    return xd, yd, j00, j01, j11


def undistort(kernel, cam, pixels: np.ndarray, fp_iters: int,
              newton_iters: int) -> tuple[np.ndarray, np.ndarray]:
    """CameraModel._undistort_xy by the compiled loop: x, y (...)."""
    px = np.ascontiguousarray(pixels, float).reshape(-1, 2)
    out = np.empty(px.shape)
    kernel(px, cam.fx, cam.fy, cam.cx, cam.cy, *_model_args(cam._model), fp_iters, newton_iters, out)
    shape = pixels.shape[:-1]
    return out[:, 0].reshape(shape), out[:, 1].reshape(shape)


@functools.lru_cache(maxsize=64)
def _model_args(m) -> tuple:
    """The loop's arguments of a distortion model (immutable, hashable)."""
    return (*(np.array(c, float) for c in (m.num, m.den, m.dnum, m.dden)), float(m.p1), float(m.p2))


def _warm_up(kernel) -> None:
    """One tiny call per branch, so that compiling (or loading the cached machine code) happens
    when the kernel is loaded."""
    c = np.array([1.0, 0.1])
    for p1 in (0.0, 0.001):
        kernel(np.ones((1, 2)), 500.0, 500.0, 0.0, 0.0, c, c, c[1:], c[1:], p1, 0.0, 1, 1, np.empty((1, 2)))
