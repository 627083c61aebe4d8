"""The eq-10 forecast's extrapolation table (prediction._extrapolations at one time) as one
compiled loop (numba).

The numpy code in common/prediction.py is the reference: for the 4 x 20 table of a frame set
it pays numpy's fixed cost of about 40 small-array calls (measured: about 0.1 ms of the
tracker's forecast). This loop fills the same divided-difference table and Newton sums in
the reference's order of operations (row by row, the same scalar subtractions and
divisions), so the extrapolations are the same bit for bit (tests/test_prediction.py).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_build = jitted_build(globals(), (), "_extrapolation_loop")
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loop can be used
_load = _LOADER.get


def _extrapolation_loop(times_s, postures, t_s, out):
    """out (k, dof): the raw extrapolations P_i(t_s), i < k, through the last i + 1 of the
    samples times_s (n,), postures (n, dof) (Newton form, nodes latest first)."""
    n, dof = postures.shape
    k = out.shape[0]
    x = np.empty(k)
    d = np.empty((k, dof))
    for i in range(k):
        x[i] = times_s[n - 1 - i] - times_s[n - 1]
        for c in range(dof):
            d[i, c] = postures[n - 1 - i, c]
    for j in range(1, k):
        for i in range(k - 1, j - 1, -1):  # downwards: row i - 1 still holds the previous order
            den = x[i] - x[i - j]
            for c in range(dof):
                d[i, c] = (d[i, c] - d[i - 1, c]) / den
    t = t_s - times_s[n - 1]
    basis = 1.0
    for i in range(k):
        for c in range(dof):
            out[i, c] = (out[i - 1, c] if i > 0 else 0.0) + basis * d[i, c]
        basis = basis * (t - x[i])


def extrapolations(kernel, times_s: np.ndarray, postures: np.ndarray, t_s: float, k: int) -> np.ndarray:
    """prediction._extrapolations(times_s, postures, t_s) for a scalar t_s: (k, dof), k the
    number of orders (min(MAX_ORDER + 1, n))."""
    out = np.empty((k, postures.shape[1]))
    kernel(np.ascontiguousarray(times_s, float), np.ascontiguousarray(postures, float), float(t_s), out)
    return out


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    kernel(np.array([-0.1, 0.0]), np.zeros((2, 3)), 0.05, np.empty((2, 3)))
