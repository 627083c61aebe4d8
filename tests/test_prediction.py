"""Tests for common.prediction: damped polynomial posture extrapolation (paper eq. 10)."""

from __future__ import annotations

import itertools
import sys
import threading

import numpy as np
import pytest

from common.prediction import (
    DEFAULT_CAPACITY,
    DEFAULT_DAMPING_S,
    PosturePredictor,
    combination_weights,
    damped_extrapolation,
    order_time_constants_s,
    polynomial_extrapolations,
)

FRAME_NS = 33_333_333  # 30 fps
FRAME_S = FRAME_NS * 1e-9
RNG = np.random.default_rng(20080601)


def _poly(coefs: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Per-DOF polynomial, coefs (order+1, dof) lowest first; t_s (m,) -> (m, dof)."""
    t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
    return sum(c[None, :] * t_s[:, None] ** k for k, c in enumerate(coefs))


def _filled(coefs: np.ndarray, t_ns: np.ndarray, **kw) -> PosturePredictor:
    pred = PosturePredictor(coefs.shape[1], **kw)
    for t, p in zip(t_ns, _poly(coefs, t_ns * 1e-9), strict=True):
        pred.push(int(t), p)
    return pred


def _literal_eq10(times_s, postures, t_s, damping_s) -> np.ndarray:
    """Eq. 10 written out: P_i from np.polyfit, tau_i = T_{3-i}, recursion from nu_0."""
    n = len(times_s)
    tau_s = np.asarray(damping_s)[::-1]
    t0 = times_s[-1]
    h = t_s - t0
    out = postures[-1].copy()
    for i in range(1, min(4, n)):
        x = times_s[-(i + 1):] - t0
        p_i = np.array([np.polyval(np.polyfit(x, postures[-(i + 1):, d], i), h)
                        for d in range(postures.shape[1])])
        w = np.exp(-h / tau_s[i])
        out = w * p_i + (1.0 - w) * out
    return out


# --- raw extrapolations -------------------------------------------------------------------


def test_raw_cubic_extrapolation_is_exact_for_a_cubic():
    dof = 5
    coefs = RNG.uniform(-2.0, 2.0, size=(4, dof))  # different cubic per DOF
    t_ns = np.cumsum(RNG.integers(25_000_000, 40_000_000, size=7))  # irregular frames
    pred = _filled(coefs, t_ns)
    for dt_ns in (0, 1, FRAME_NS, 3 * FRAME_NS, -2 * FRAME_NS, 10**9):
        t = int(t_ns[-1]) + dt_ns
        orders, raw, _ = pred.extrapolations(t)
        np.testing.assert_array_equal(orders, [0, 1, 2, 3])
        np.testing.assert_allclose(raw[3], _poly(coefs, np.array([t * 1e-9]))[0],
                                   rtol=1e-9, atol=1e-9)
    # The lower orders are not exact on a cubic (so the check above is not vacuous).
    t = int(t_ns[-1]) + 3 * FRAME_NS
    _, raw, _ = pred.extrapolations(t)
    truth = _poly(coefs, np.array([t * 1e-9]))[0]
    assert np.max(np.abs(raw[2] - truth)) > 1e-6


@pytest.mark.parametrize("order", [0, 1, 2])
def test_raw_order_i_is_exact_for_degree_i(order):
    coefs = RNG.uniform(-1.0, 1.0, size=(order + 1, 3))
    times_s = np.array([0.0, 0.031, 0.070, 0.101, 0.135])
    t_s = np.array([0.135, 0.170, 0.4])
    raw = polynomial_extrapolations(times_s, _poly(coefs, times_s), t_s)  # (m, K, dof)
    assert raw.shape == (3, 4, 3)
    for i in range(order, 4):
        np.testing.assert_allclose(raw[:, i, :], _poly(coefs, t_s), rtol=1e-9, atol=1e-9)


def test_raw_extrapolations_match_polyfit_on_noise():
    times_s = np.array([0.0, 0.03, 0.07, 0.1, 0.13, 0.17])
    y = RNG.normal(size=(6, 4))
    raw = polynomial_extrapolations(times_s, y, 0.2)
    for i in range(4):
        ref = [np.polyval(np.polyfit(times_s[-(i + 1):], y[-(i + 1):, d], i), 0.2)
               for d in range(4)]
        np.testing.assert_allclose(raw[i], ref, rtol=1e-9, atol=1e-9)


def test_extrapolation_periods_start_at_first_sample_used():
    t_ns = np.array([0, 30, 65, 100, 140, 170]) * 1_000_000
    pred = _filled(np.ones((1, 2)), t_ns)
    t = 200_000_000
    _, _, periods_s = pred.extrapolations(t)
    # order i uses samples n-1-i .. n-1; its first sample is t_ns[-1-i]
    np.testing.assert_allclose(periods_s, [0.030, 0.060, 0.100, 0.135], rtol=0, atol=1e-15)


# --- damped prediction (eq. 10) -----------------------------------------------------------


def test_prediction_at_latest_time_is_latest_posture():
    coefs = RNG.uniform(-3, 3, size=(4, 6))
    t_ns = np.arange(1, 6) * FRAME_NS
    pred = _filled(coefs, t_ns)
    _, latest = pred.last()
    np.testing.assert_array_equal(pred.predict(int(t_ns[-1])), latest)
    # ... but not one frame later (the cubic motion moves it).
    assert np.max(np.abs(pred.predict(int(t_ns[-1]) + FRAME_NS) - latest)) > 1e-3


def test_linear_motion_short_horizon_matches_analytic_bias():
    # On linear data every P_i (i >= 1) is the line L, so eq. 10 gives
    # L - wp_3 = b*h * prod_i (1 - exp(-h/tau_i)) <= |b| h^4 / (tau_1 tau_2 tau_3).
    damping_s = (1.0, 2.0, 4.0, 8.0)  # tau_3 = 1 s, tau_2 = 2 s, tau_1 = 4 s
    a, b = np.array([0.3, -1.0, 2.0]), np.array([1.5, -0.7, 4.0])  # rad, rad/s
    t_ns = np.arange(6) * FRAME_NS
    pred = _filled(np.stack([a, b]), t_ns, damping_s=damping_s)
    h = FRAME_S
    line = a + b * (t_ns[-1] * 1e-9 + h)
    got = pred.predict(int(t_ns[-1]) + FRAME_NS)
    shrink = np.prod([1.0 - np.exp(-h / tau) for tau in (4.0, 2.0, 1.0)])
    np.testing.assert_allclose(line - got, b * h * shrink, rtol=1e-6, atol=1e-13)
    bound = np.abs(b) * h**4 / (1.0 * 2.0 * 4.0)
    assert np.all(np.abs(got - line) <= bound)
    assert np.all(bound < 1e-6)
    # The latest posture alone would be far off: the prediction does use the motion.
    assert np.all(np.abs(got - pred.last()[1]) > 0.5 * np.abs(b) * h)


def test_prediction_matches_literal_eq10_with_reversed_constants():
    coefs = RNG.uniform(-2, 2, size=(4, 4))
    times_s = np.array([0.0, 0.033, 0.067, 0.1, 0.133])
    y = _poly(coefs, times_s) + RNG.normal(scale=0.01, size=(5, 4))
    damping_s = (0.02, 0.05, 0.11, 0.3)
    for h in (0.0, 0.01, 0.033, 0.1, 0.5):
        got = damped_extrapolation(times_s, y, times_s[-1] + h, damping_s)
        ref = _literal_eq10(times_s, y, times_s[-1] + h, damping_s)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_highest_order_is_dropped_first():
    d = (0.03, 0.07, 0.13, 0.27)
    np.testing.assert_array_equal(order_time_constants_s(d), [0.27, 0.13, 0.07, 0.03])
    h = np.array([0.0, 0.01, 0.05, 0.2, 0.5, 1.0])
    c = combination_weights(h, 4, d)
    assert c.shape == (6, 4)
    np.testing.assert_allclose(c.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all(c >= 0)
    np.testing.assert_array_equal(c[0], [0, 0, 0, 1])  # h = 0: pure top order
    # For long horizons each order's weight falls below the next lower one, and the
    # ratios c_3/c_2, c_2/c_1, c_1/c_0 shrink as the horizon grows.
    for row in c[3:]:
        assert row[3] < row[2] < row[1] < row[0]
    for i in (1, 2, 3):
        ratio = c[2:, i] / c[2:, i - 1]
        assert np.all(np.diff(ratio) < 0)


def test_T3_has_no_effect_but_T0_does():
    times_s = np.array([0.0, 0.033, 0.067, 0.1])
    y = RNG.normal(size=(4, 3))
    t_s = 0.15
    base = damped_extrapolation(times_s, y, t_s, (0.03, 0.07, 0.13, 0.27))
    np.testing.assert_array_equal(
        base, damped_extrapolation(times_s, y, t_s, (0.03, 0.07, 0.13, 50.0)))
    assert np.max(np.abs(base - damped_extrapolation(times_s, y, t_s,
                                                     (0.01, 0.07, 0.13, 0.27)))) > 1e-6


def test_prediction_tends_to_latest_posture_for_long_horizons():
    coefs = RNG.uniform(-5, 5, size=(4, 8))
    t_ns = np.arange(6) * FRAME_NS
    pred = _filled(coefs, t_ns)
    _, latest = pred.last()
    near = pred.predict(int(t_ns[-1]) + FRAME_NS)
    assert np.max(np.abs(near - latest)) > 1e-3
    for horizon_s in (30.0, 100.0, 1000.0):  # >> max constant 0.27 s
        far = pred.predict(int(t_ns[-1]) + int(horizon_s * 1e9))
        assert np.max(np.abs(far - latest)) < 1e-6


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7])
def test_orders_used_grow_with_sample_count(n):
    coefs = RNG.uniform(-2, 2, size=(4, 3))
    t_ns = np.arange(n) * FRAME_NS + 5 * FRAME_NS
    pred = _filled(coefs, t_ns)
    t = int(t_ns[-1]) + FRAME_NS
    orders, raw, periods_s = pred.extrapolations(t)
    k = min(n, 4)
    np.testing.assert_array_equal(orders, np.arange(k))
    assert raw.shape == (k, 3) and periods_s.shape == (k,)
    times_s, postures = t_ns * 1e-9, _poly(coefs, t_ns * 1e-9)
    ref = _literal_eq10(times_s, postures, t * 1e-9, DEFAULT_DAMPING_S)
    np.testing.assert_allclose(pred.predict(t), ref, rtol=1e-9, atol=1e-9)
    if n == 1:
        np.testing.assert_array_equal(pred.predict(t), postures[0])
        np.testing.assert_array_equal(pred.predict(t + 10**9), postures[0])


def test_two_samples_use_the_linear_term():
    pred = PosturePredictor(2, damping_s=(10.0, 20.0, 40.0, 80.0))
    pred.push(0, np.array([0.0, 1.0]))
    pred.push(FRAME_NS, np.array([1.0, 1.0]))
    got = pred.predict(2 * FRAME_NS)
    w = np.exp(-FRAME_S / 40.0)  # order 1 uses tau_1 = T2
    np.testing.assert_allclose(got, [w * 2.0 + (1 - w) * 1.0, 1.0], rtol=1e-12)
    assert got[0] > 1.99


def test_predict_batch_matches_predict_and_epoch_times_are_well_conditioned():
    coefs = RNG.uniform(-2, 2, size=(4, 3))
    rel_ns = np.arange(5) * FRAME_NS
    small = _filled(coefs, rel_ns)
    epoch = PosturePredictor(3)
    off_ns = 1_750_000_000 * 10**9  # a wall-clock epoch in ns
    for t, p in zip(rel_ns, _poly(coefs, rel_ns * 1e-9), strict=True):
        epoch.push(off_ns + int(t), p)
    dts = np.array([0, 1, FRAME_NS, 5 * FRAME_NS], dtype=np.int64)
    batch = small.predict_batch(rel_ns[-1] + dts)
    assert batch.shape == (4, 3)
    for row, dt in zip(batch, dts, strict=True):
        np.testing.assert_array_equal(row, small.predict(int(rel_ns[-1] + dt)))
    np.testing.assert_allclose(epoch.predict_batch(off_ns + rel_ns[-1] + dts), batch,
                               rtol=1e-12, atol=1e-12)


def test_predict_before_latest_sample_raises():
    pred = _filled(np.ones((2, 2)), np.arange(3) * FRAME_NS)
    with pytest.raises(ValueError, match="latest"):
        pred.predict(2 * FRAME_NS - 1)
    with pytest.raises(ValueError):
        damped_extrapolation(np.array([0.0, 1.0]), np.zeros((2, 1)), 0.5)
    pred.extrapolations(0)  # raw polynomials are allowed anywhere


def test_empty_predictor():
    pred = PosturePredictor(4)
    assert len(pred) == 0 and pred.last() is None
    assert pred.predict(123) is None
    assert pred.predict_batch([1, 2]) is None
    orders, raw, periods_s = pred.extrapolations(0)
    assert orders.shape == (0,) and raw.shape == (0, 4) and periods_s.shape == (0,)


# --- FIFO ---------------------------------------------------------------------------------


def test_fifo_is_bounded_and_keeps_latest():
    pred = PosturePredictor(2)
    assert pred.capacity == DEFAULT_CAPACITY
    for k in range(1000):
        pred.push(k * FRAME_NS, np.array([k, -k], dtype=float))
        assert len(pred) <= DEFAULT_CAPACITY
    assert len(pred) == DEFAULT_CAPACITY
    t_ns, postures = pred.samples()
    np.testing.assert_array_equal(t_ns, np.arange(992, 1000) * FRAME_NS)
    np.testing.assert_array_equal(postures[:, 0], np.arange(992, 1000))
    t, p = pred.last()
    assert t == 999 * FRAME_NS and p.tolist() == [999.0, -999.0]
    pred.clear()
    assert len(pred) == 0 and pred.predict(0) is None


def test_small_capacity_limits_orders():
    pred = _filled(RNG.normal(size=(4, 2)), np.arange(10) * FRAME_NS, capacity=2)
    orders, _, _ = pred.extrapolations(10 * FRAME_NS)
    np.testing.assert_array_equal(orders, [0, 1])


def test_non_increasing_times_rejected_and_fifo_unchanged():
    pred = PosturePredictor(3)
    pred.push(100, np.zeros(3))
    pred.push(200, np.ones(3))
    for bad in (200, 150, -5):
        with pytest.raises(ValueError, match="t_ns"):
            pred.push(bad, np.full(3, 7.0))
    t_ns, postures = pred.samples()
    assert t_ns.tolist() == [100, 200] and postures[-1].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(TypeError):
        pred.push(300.0, np.zeros(3))  # times are integer ns


@pytest.mark.parametrize(
    "posture",
    [np.zeros(4), np.zeros(2), np.zeros((1, 3)), np.array([0.0, np.nan, 0.0]),
     np.array([np.inf, 0.0, 0.0])],
)
def test_bad_postures_rejected(posture):
    pred = PosturePredictor(3)
    with pytest.raises(ValueError, match="posture"):
        pred.push(1, posture)
    assert len(pred) == 0


def test_stored_posture_is_a_copy():
    pred = PosturePredictor(2)
    p = np.array([1.0, 2.0])
    pred.push(1, p)
    p[:] = 9.0
    _, got = pred.last()
    got[:] = 5.0
    assert pred.last()[1].tolist() == [1.0, 2.0]


@pytest.mark.parametrize(
    "damping_s",
    [(0.1, 0.1, 0.2, 0.3), (0.3, 0.2, 0.1, 0.05), (0.0, 0.1, 0.2, 0.3), (0.1, 0.2, 0.3),
     (0.1, 0.2, np.inf, 1e9)],
)
def test_bad_damping_rejected(damping_s):
    with pytest.raises(ValueError, match="damping_s"):
        PosturePredictor(3, damping_s=damping_s)


def test_bad_constructor_args_rejected():
    with pytest.raises(ValueError):
        PosturePredictor(0)
    with pytest.raises(ValueError):
        PosturePredictor(3, capacity=0)


def test_damped_extrapolation_rejects_bad_samples():
    with pytest.raises(ValueError, match="increasing"):
        damped_extrapolation(np.array([0.0, 0.0]), np.zeros((2, 1)), 1.0)
    with pytest.raises(ValueError, match="postures"):
        damped_extrapolation(np.array([0.0, 1.0]), np.zeros((3, 1)), 1.0)


# --- thread safety ------------------------------------------------------------------------


def test_concurrent_push_and_predict_stay_consistent():
    dof, tick_ns = 4, 10_000_000
    a, b = np.array([0.1, -0.2, 0.3, 1.0]), np.array([1.0, 2.0, -0.5, 0.25])  # line per DOF

    def g(t_ns: int) -> np.ndarray:
        return a + b * (t_ns * 1e-9)

    pred = PosturePredictor(dof)
    clock = itertools.count(1)  # next() is atomic under the GIL
    n_push, n_read = 400, 300
    accepted, rejected, errors = [], [], []

    def pusher():
        try:
            for _ in range(n_push):
                t = next(clock) * tick_ns
                try:
                    pred.push(t, g(t))
                    accepted.append(t)
                except ValueError:
                    rejected.append(t)  # lost the race to a later tick: allowed
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def reader():
        try:
            for _ in range(n_read):
                last = pred.last()
                if last is None:
                    continue
                t_last, p_last = last
                np.testing.assert_allclose(p_last, g(t_last), rtol=0, atol=1e-12)
                t_q = t_last + 3 * tick_ns
                orders, raw, periods_s = pred.extrapolations(t_q)
                assert raw.shape == (len(orders), dof)
                assert np.all(np.diff(periods_s) > 0)
                # On a line every order >= 1 equals the line: a torn snapshot would not.
                np.testing.assert_allclose(raw[1:], np.broadcast_to(g(t_q), raw[1:].shape),
                                           rtol=0, atol=1e-6)
                p = pred.predict(10**13)  # beyond every push
                assert p.shape == (dof,) and np.all(np.isfinite(p))
                assert len(pred) <= pred.capacity
        except Exception as exc:
            errors.append(exc)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=pusher) for _ in range(4)]
        threads += [threading.Thread(target=reader) for _ in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=60)
    finally:
        sys.setswitchinterval(old)
    assert not errors, errors[:3]
    assert len(accepted) + len(rejected) == 4 * n_push
    assert len(accepted) >= pred.capacity
    t_ns, postures = pred.samples()
    assert len(t_ns) == pred.capacity
    assert np.all(np.diff(t_ns) > 0)
    assert t_ns[-1] == max(accepted)
    assert set(t_ns.tolist()) <= set(accepted)
    np.testing.assert_allclose(postures, np.stack([g(int(t)) for t in t_ns]), atol=1e-12)


def test_forecast_is_predict_and_extrapolations_in_one():
    pred = PosturePredictor(dof=3)
    assert pred.forecast(10) is None
    rng = np.random.default_rng(8)
    for k in range(6):
        pred.push(k * 33_333_333, rng.normal(size=3))
    t = 5 * 33_333_333 + 20_000_000
    damped, raw, periods = pred.forecast(t)
    orders, raw_ref, periods_ref = pred.extrapolations(t)
    assert np.array_equal(raw, raw_ref) and np.array_equal(periods, periods_ref)
    assert np.allclose(damped, pred.predict(t), atol=1e-12)
    with pytest.raises(ValueError, match="latest"):
        pred.forecast(4 * 33_333_333)


def test_compiled_extrapolations_match_numpy_reference_bit_for_bit():
    """common/prediction_kernel.py's table against PosturePredictor(kernel='numpy'): the same
    floats, for every FIFO length, irregular stamps and horizons (0, within and past a frame)."""
    from common import prediction_kernel

    if not prediction_kernel.available():
        pytest.skip(f"compiled loops off: {prediction_kernel._LOADER.error}")
    rng = np.random.default_rng(15)
    compiled, reference = PosturePredictor(dof=20), PosturePredictor(dof=20, kernel="numpy")
    t = 0
    for _ in range(12):
        t += int(rng.integers(20_000_000, 50_000_000))
        posture = rng.uniform(-1.5, 1.5, 20)
        compiled.push(t, posture)
        reference.push(t, posture)
        for horizon_ns in (0, 11_900_000, 33_333_333, 90_000_000):
            got, want = compiled.forecast(t + horizon_ns), reference.forecast(t + horizon_ns)
            for a, b in zip(got, want, strict=True):
                assert a.shape == b.shape and np.array_equal(a, b)
    with pytest.raises(ValueError, match="kernel"):
        PosturePredictor(dof=3, kernel="fast")


def test_forecast_weights_are_combination_weights_bit_for_bit():
    from common.prediction import _weights_at

    tau = order_time_constants_s(DEFAULT_DAMPING_S)
    for h in (0.0, 1e-3, 0.0119, 0.033, 0.2, 3.0):
        for k in range(1, 5):
            assert np.array_equal(_weights_at(h, k, tau), combination_weights(h, k))
