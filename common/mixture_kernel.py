"""The posture prior's Gaussian mixture conditionals (obs_model.PosturePrior.conditional_mixture,
conditional_mixture_each, MixtureConditional.log_prob) as compiled loops (numba).

The numpy code in common/obs_model.py is the reference: a few hundred to a few thousand
multiply-adds per call on arrays of 16 components, so numpy's fixed cost per operation (tens
of operations per call) was most of the about 0.6 ms a type2 frame set spent on the mixture.
These loops do the data-dependent work only (the per-prior gains, precisions and log
normalisers stay cached in obs_model) in the reference's order of operations, so they match
it to rounding (tests/test_obs_model.py: 1e-9).

Like common/posture_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_build = jitted_build(globals(), ("_normalise_rows",), ("_each_loop", "_given_loop", "_log_prob_loop"))
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loops can be used
_load = _LOADER.get


def _normalise_rows(log_w):
    """Each row of log_w (R, K) minus its log-sum-exp, in place."""
    R, K = log_w.shape
    for r in range(R):
        top = log_w[r, 0]
        for k in range(1, K):
            if log_w[r, k] > top:
                top = log_w[r, k]
        s = 0.0
        for k in range(K):
            s += np.exp(log_w[r, k] - top)
        c = top + np.log(s)
        for k in range(K):
            log_w[r, k] = log_w[r, k] - c


def _each_loop(x, rest_idx, m_rest, p_rest_t, l_rest, gains_t, mu, l_own, out_log_w, out_mean, out_log_norm):
    """Finger f's mixture given the other fingers x (20,): per component k the log weight
    out_log_w[f, k] (normalised over k), conditional mean out_mean[f, k] (4,) and log weight +
    log normaliser out_log_norm[f, k]. Shapes as PosturePrior._mixture_each, with p_rest and
    gains transposed on their last two axes (each sum still runs in the reference's order; the
    inner loops run over independent sums, which vectorises)."""
    K = m_rest.shape[0]
    n = rest_idx.shape[1]
    dev = np.empty(n)
    pd = np.empty(n)
    acc = np.empty(4)
    for f in range(5):
        for k in range(K):
            for i in range(n):
                dev[i] = x[rest_idx[f, i]] - m_rest[k, f, i]
                pd[i] = 0.0
            for j in range(n):
                for i in range(n):
                    pd[i] += p_rest_t[k, f, j, i] * dev[j]
            quad = 0.0
            for i in range(n):
                quad += pd[i] * dev[i]
            out_log_w[f, k] = l_rest[k, f] - 0.5 * quad
            for a in range(4):
                acc[a] = 0.0
            for j in range(n):
                for a in range(4):
                    acc[a] += gains_t[k, f, j, a] * dev[j]
            for a in range(4):
                out_mean[f, k, a] = mu[k, 4 * f + a] + acc[a]
    _normalise_rows(out_log_w)
    for f in range(5):
        for k in range(K):
            out_log_norm[f, k] = out_log_w[f, k] + l_own[f, k]


def _given_loop(x, g_idx, h_idx, mu, log_w0, P_gg, gain_t, out_log_w, out_mean):
    """The components' log weights out_log_w (1, K) (normalised) given the DOF g_idx of x (20,),
    and their means out_mean (K, 20): x on g_idx, the conditional mean on h_idx (gain_t (K, G, H):
    the gain transposed)."""
    K = mu.shape[0]
    G, H = g_idx.shape[0], h_idx.shape[0]
    dev = np.empty(G)
    acc = np.empty(G)
    cm = np.empty(H)
    for k in range(K):
        for i in range(G):
            dev[i] = x[g_idx[i]] - mu[k, g_idx[i]]
            acc[i] = 0.0
        for i in range(G):
            for j in range(G):
                acc[j] += dev[i] * P_gg[k, i, j]
        quad = 0.0
        for j in range(G):
            quad += acc[j] * dev[j]
        out_log_w[0, k] = log_w0[k] - 0.5 * quad
        for i in range(G):
            out_mean[k, g_idx[i]] = x[g_idx[i]]
        for h in range(H):
            cm[h] = 0.0
        for i in range(G):
            for h in range(H):
                cm[h] += gain_t[k, i, h] * dev[i]
        for h in range(H):
            out_mean[k, h_idx[h]] = mu[k, h_idx[h]] + cm[h]
    _normalise_rows(out_log_w)


def _log_prob_loop(finger, angles, mean, precision, log_norm, out):
    """Per row h: the log density of finger[h]'s mixture (mean (5, K, 4), precision (5, K, 4, 4),
    log_norm (5, K)) at angles[h] (4,)."""
    K = mean.shape[1]
    lp = np.empty(K)
    d = np.empty(4)
    for h in range(finger.shape[0]):
        f = finger[h]
        for k in range(K):
            for i in range(4):
                d[i] = angles[h, i] - mean[f, k, i]
            quad = 0.0
            for i in range(4):
                pd = 0.0
                for j in range(4):
                    pd += precision[f, k, i, j] * d[j]
                quad += pd * d[i]
            lp[k] = log_norm[f, k] - 0.5 * quad
        top = lp[0]
        for k in range(1, K):
            if lp[k] > top:
                top = lp[k]
        s = 0.0
        for k in range(K):
            s += np.exp(lp[k] - top)
        out[h] = top + np.log(s)


def _warm_up(kernels) -> None:
    """One tiny call each, so that compiling (or loading the cached machine code) happens when
    the kernels are loaded, not in a tracker's first frame set."""
    each, given, log_prob = kernels
    each(np.zeros(20), np.zeros((5, 16), np.int64), np.zeros((1, 5, 16)), np.zeros((1, 5, 16, 16)),
         np.zeros((1, 5)), np.zeros((1, 5, 4, 16)), np.zeros((1, 20)), np.zeros((5, 1)), np.empty((5, 1)),
         np.empty((5, 1, 4)), np.empty((5, 1)))
    given(np.zeros(20), np.arange(4), np.arange(4, 20), np.zeros((1, 20)), np.zeros(1), np.zeros((1, 4, 4)),
          np.zeros((1, 16, 4)), np.empty((1, 1)), np.empty((1, 20)))
    log_prob(np.zeros(1, np.int64), np.zeros((1, 4)), np.zeros((5, 1, 4)), np.zeros((5, 1, 4, 4)),
             np.zeros((5, 1)), np.empty(1))
