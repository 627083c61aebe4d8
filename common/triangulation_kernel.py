"""Type 2's fingertip triangulation (hypotheses.triangulated_targets: each finger's most
probable feature per camera, the midpoint of their rays) as one compiled loop (numba).

hypotheses.triangulated_targets is the reference: about 20 numpy calls on (cameras, 5, 3, 3)
arrays, 0.1-0.25 ms per two-camera frame set of numpy's fixed cost. This loop picks the same
features (the first of equal probabilities, as argmax), sums the same projectors
I - d d^T over the cameras that use a feature and solves the 3x3 system by Gaussian
elimination with partial pivoting (as LAPACK's), so the points match the reference to
rounding (tests/test_hypotheses.py: 1e-12 m) and the same fingers pass the gap test.

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build, solve_pivoted

_solve3 = solve_pivoted  # compiled into the loop by _build


_build = jitted_build(globals(), ("_solve3",), "_triangulate_loop")
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loop can be used
_load = _LOADER.get


def _triangulate_loop(origins, dirs, probs, start, min_prob, max_gap, out_x, out_ok):
    """Cameras b with features start[b]:start[b + 1] of dirs (N, 3), probs (N, 5), centres
    origins (B, 3): out_x[f] the midpoint of finger f's best rays, out_ok[f] whether at least
    two cameras' best features reach min_prob and their rays pass within max_gap of it."""
    B = origins.shape[0]
    n_f = probs.shape[1]
    best = np.empty(B, np.int64)
    unit = np.empty((B, 3))
    P = np.empty((B, 3, 3))
    A = np.empty((3, 3))
    rhs = np.empty(3)
    x = np.empty(3)
    for f in range(n_f):
        out_ok[f] = False
        used = 0
        for b in range(B):
            best[b] = -1
            if start[b + 1] == start[b]:
                continue
            j = start[b]
            for i in range(start[b] + 1, start[b + 1]):
                if probs[i, f] > probs[j, f]:
                    j = i
            if probs[j, f] >= min_prob:
                best[b] = j
                used += 1
        if used < 2:
            continue
        for i in range(3):
            rhs[i] = 0.0
            for k in range(3):
                A[i, k] = 0.0
        for b in range(B):
            j = best[b]
            if j < 0:
                continue
            d0, d1, d2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
            norm = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            unit[b, 0], unit[b, 1], unit[b, 2] = d0 / norm, d1 / norm, d2 / norm
            for i in range(3):
                for k in range(3):
                    P[b, i, k] = (1.0 if i == k else 0.0) - unit[b, i] * unit[b, k]
                    A[i, k] += P[b, i, k]
            for i in range(3):
                rhs[i] += P[b, i, 0] * origins[b, 0] + P[b, i, 1] * origins[b, 1] + P[b, i, 2] * origins[b, 2]
        _solve3(A, rhs, x)
        sq = 0.0
        for b in range(B):
            if best[b] < 0:
                continue
            e0, e1, e2 = x[0] - origins[b, 0], x[1] - origins[b, 1], x[2] - origins[b, 2]
            for i in range(3):
                o = P[b, i, 0] * e0 + P[b, i, 1] * e1 + P[b, i, 2] * e2
                sq += o * o
        out_x[f, 0], out_x[f, 1], out_x[f, 2] = x[0], x[1], x[2]
        out_ok[f] = np.sqrt(sq / used) <= max_gap


def triangulate(kernel, bundles, max_ray_gap_m: float, min_prob: float) -> dict[int, np.ndarray]:
    """triangulated_targets(bundles, max_ray_gap_m, min_prob): finger -> (1, 3)."""
    counts = [len(b.probs) for b in bundles]
    start = np.zeros(len(bundles) + 1, np.int64)
    np.cumsum(counts, out=start[1:])
    n_f = bundles[0].probs.shape[1]
    out_x, out_ok = np.empty((n_f, 3)), np.empty(n_f, bool)
    kernel(np.array([b.origin_root_m for b in bundles], float),
           np.ascontiguousarray(np.concatenate([b.dirs_root for b in bundles]), float),
           np.ascontiguousarray(np.concatenate([b.probs for b in bundles]), float), start, float(min_prob),
           float(max_ray_gap_m), out_x, out_ok)
    return {int(f): out_x[f][None] for f in np.flatnonzero(out_ok)}


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    kernel(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0], [-0.7, 0.0, 0.7]]),
           np.ones((2, 5)), np.array([0, 1, 2]), 0.5, 0.01, np.empty((5, 3)), np.empty(5, bool))
