"""The observation model's posture terms (obs_model.ObservationModel.score: the eq-10
prediction term and the canonical posture prior) as one compiled loop (numba).

The numpy code in common/obs_model.py is the reference: a handful of small arrays per
scoring, about 0.1 ms of numpy's fixed cost per call for the tens of hypotheses the tracker
scores three times a frame set. This loop walks each hypothesis once in the reference's
order of operations (the same sums in the same order; exp, log1p from the same libm), so the
terms match it to rounding (tests/test_score_kernel.py: 1e-12).

Like common/score_kernel.py: compiled on first use and cached next to this file;
`available()` is False when numba is missing or HANDTRACK_KERNEL=numpy.
"""

from __future__ import annotations

import numpy as np

from common.kernel_loader import KernelLoader, jitted_build

_LOG_2 = 0.6931471805599453  # numpy's NPY_LOGE2, logaddexp's value for equal arguments


_build = jitted_build(globals(), ("_logaddexp",), "_posture_loop")
_LOADER = KernelLoader(_build)


available = _LOADER.available  # True when the compiled loop can be used
_load = _LOADER.get


def _logaddexp(x, y):
    """np.logaddexp of two floats (numpy's npy_logaddexp)."""
    if x == y:
        return x + _LOG_2
    d = x - y
    if d > 0.0:
        return x + np.log1p(np.exp(-d))
    if d <= 0.0:
        return y + np.log1p(np.exp(d))
    return d  # NaN


def _posture_loop(finger, angles, has_prediction, mu, sigma2, log_sigma4, log_k, has_prior, mean, precision,
                  log_norm, out_prediction, out_prior):
    """Per hypothesis h (finger f): the prediction term (eq 10: the log of the mean of normals
    at the K extrapolations mu (K, 5, 4), variances sigma2 (K,), log_sigma4 = 4 log sigma)
    and the prior's log density (mean (5, 4), precision (5, 4, 4), log_norm (5,))."""
    K = sigma2.shape[0]
    for h in range(finger.shape[0]):
        f = finger[h]
        a0, a1, a2, a3 = angles[h, 0], angles[h, 1], angles[h, 2], angles[h, 3]
        if has_prediction:
            acc = 0.0
            for k in range(K):
                e0, e1 = a0 - mu[k, f, 0], a1 - mu[k, f, 1]
                e2, e3 = a2 - mu[k, f, 2], a3 - mu[k, f, 3]
                d2 = (((e0 * e0) + e1 * e1) + e2 * e2) + e3 * e3
                logn = -0.5 * (d2 / sigma2[k]) - log_sigma4[k]
                acc = logn if k == 0 else _logaddexp(acc, logn)
            out_prediction[h] = acc - log_k
        if has_prior:
            d = (a0 - mean[f, 0], a1 - mean[f, 1], a2 - mean[f, 2], a3 - mean[f, 3])
            quad = 0.0
            for i in range(4):
                for j in range(4):
                    quad += d[i] * precision[f, i, j] * d[j]
            out_prior[h] = log_norm[f] - 0.5 * quad


def posture_terms(kernel, finger: np.ndarray, angles_rad: np.ndarray, periods_s: np.ndarray | None,
                  postures_rad: np.ndarray | None, sigma0_rad: float, sigma_rate_rad_per_s: float,
                  prior) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(prediction term (H,) or None, prior term (H,) or None), as ObservationModel.score's
    numpy code computes them."""
    H = len(finger)
    has_prediction = periods_s is not None and len(periods_s) > 0
    if has_prediction:
        sigma = sigma0_rad + sigma_rate_rad_per_s * periods_s
        mu = np.ascontiguousarray(postures_rad, float)
        sigma2, log_sigma4, log_k = sigma**2, 4 * np.log(sigma), float(np.log(len(sigma)))
    else:
        mu, sigma2, log_sigma4, log_k = _NO_MU, _NO_K, _NO_K, 0.0
    has_prior = prior is not None
    mean, precision, log_norm = ((prior.mean_rad, prior.precision, prior.log_norm) if has_prior
                                 else (_NO_MEAN, _NO_PRECISION, _NO_NORM))
    out_prediction, out_prior = np.empty(H if has_prediction else 0), np.empty(H if has_prior else 0)
    kernel(np.ascontiguousarray(finger, np.int64), np.ascontiguousarray(angles_rad, float), has_prediction,
           mu, np.ascontiguousarray(sigma2, float), np.ascontiguousarray(log_sigma4, float), log_k, has_prior,
           np.ascontiguousarray(mean, float), np.ascontiguousarray(precision, float),
           np.ascontiguousarray(log_norm, float), out_prediction, out_prior)
    return (out_prediction if has_prediction else None), (out_prior if has_prior else None)


_NO_MU, _NO_K = np.zeros((0, 5, 4)), np.zeros(0)
_NO_MEAN, _NO_PRECISION, _NO_NORM = np.zeros((5, 4)), np.zeros((5, 4, 4)), np.zeros(5)


def _warm_up(kernel) -> None:
    """One tiny call, so that compiling (or loading the cached machine code) happens when the
    kernel is loaded, not in a tracker's first frame set."""
    kernel(np.zeros(1, np.int64), np.zeros((1, 4)), True, np.zeros((1, 5, 4)), np.ones(1), np.zeros(1), 0.0,
           True, np.zeros((5, 4)), np.zeros((5, 4, 4)), np.zeros(5), np.empty(1), np.empty(1))
