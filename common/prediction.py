"""Posture prediction by damped polynomial extrapolation (El-Sawah et al. 2008, eq. 10).

A bounded FIFO of past estimated postures is extrapolated with polynomials P_i of order
i = 0..3 through the last i+1 samples, and the orders are blended so that higher orders
fade out as the horizon h = t - t0 grows (t0 = latest sample time):

    wp_0(t) = nu_0                                    (latest posture)
    wp_i(t) = w_i(h) P_i(t) + (1 - w_i(h)) wp_{i-1}(t),   w_i(h) = exp(-h / tau_i)

Role of the damping constants (a deliberate reading of the paper). The paper states
T_i < T_{i+1} with w_i = exp(-h / T_i), but with that reading a LARGER constant keeps its
order LONGER, so the cubic would outlive the linear term, contradicting "we systematically
drop higher order extrapolating functions as the extrapolating period becomes longer".
Here `damping_s = (T0, T1, T2, T3)` is strictly increasing as in the paper, and T_k is the
lifetime of the k-th order counted from the TOP: order i is damped with
tau_i = T_{3-i}. So the cubic uses the shortest constant T0, the quadratic T1, the
linear term T2, and T3 belongs to order 0, which eq. 10 never damps (wp_0 = nu_0), so T3 has
no effect on the prediction; it is kept so the four constants map one-to-one onto the four
orders and must exceed T2. Expanding the recursion, order i has weight
c_i = w_i * prod_{j>i} (1 - w_j); for large h, c_i ~ exp(-h / tau_i), so the highest
order decays fastest and the prediction tends to nu_0.

Times are integer nanoseconds (`t_ns`) at the API and float seconds relative to the
latest sample inside, which keeps the polynomial arithmetic well conditioned.
"""

from __future__ import annotations

import operator
import threading
from collections import deque
from collections.abc import Sequence

import numpy as np

from common.kernel_loader import compiled_loops

MAX_ORDER = 3

# At 30 fps a frame is 33 ms. The cubic (4 samples, ~100 ms of history) is trusted for
# about one frame ahead, the quadratic about two, the linear term about four; T3 (order 0)
# has no effect and only keeps the constants ordered. Seconds.
DEFAULT_DAMPING_S: tuple[float, float, float, float] = (0.033, 0.067, 0.133, 0.267)

# Four samples suffice for the cubic; 8 (~0.27 s at 30 fps) leaves slack for readers.
DEFAULT_CAPACITY = 8


def _check_damping(damping_s: Sequence[float]) -> np.ndarray:
    d = np.asarray(damping_s, dtype=float)
    if d.shape != (MAX_ORDER + 1,):
        raise ValueError(f"damping_s: expected 4 values (T0, T1, T2, T3), got shape {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0) or np.any(np.diff(d) <= 0.0):
        raise ValueError(f"damping_s: expected finite 0 < T0 < T1 < T2 < T3 (s), got {d}")
    return d


def order_time_constants_s(damping_s: Sequence[float]) -> np.ndarray:
    """Time constant tau_i (s) of each order i = 0..3: tau_i = T_{3-i} (tau_0 unused)."""
    return _check_damping(damping_s)[::-1].copy()


def combination_weights(horizon_s: float | np.ndarray, n_orders: int,
                        damping_s: Sequence[float] = DEFAULT_DAMPING_S) -> np.ndarray:
    """Weights c_i of the raw extrapolations P_i, i = 0..n_orders-1, in eq. 10.

    The prediction is sum_i c_i P_i; the weights are non-negative and sum to 1.
    `horizon_s` scalar -> (n_orders,), shape (m,) -> (m, n_orders). Negative horizons
    raise ValueError.
    """
    if not 1 <= n_orders <= MAX_ORDER + 1:
        raise ValueError(f"n_orders: expected 1..{MAX_ORDER + 1}, got {n_orders}")
    tau_s = order_time_constants_s(damping_s)
    h = np.asarray(horizon_s, dtype=float)
    if not np.all(np.isfinite(h)) or np.any(h < 0.0):
        raise ValueError("horizon_s: expected finite values >= 0 (no prediction before t0)")
    return _weights(h, n_orders, tau_s)


def _weights(h: np.ndarray, n_orders: int, tau_s: np.ndarray) -> np.ndarray:
    """combination_weights on checked arguments (tau_s: order_time_constants_s)."""
    w = np.exp(-h[..., None] / tau_s[1:n_orders])  # (..., n_orders-1), orders 1..
    c = np.empty(h.shape + (n_orders,))
    keep = np.ones(h.shape)  # prod of (1 - w_j) over the orders above the current one
    for i in range(n_orders - 1, 0, -1):
        c[..., i] = w[..., i - 1] * keep
        keep = keep * (1.0 - w[..., i - 1])
    c[..., 0] = keep
    return c


def _weights_at(h_s: float, n_orders: int, tau_s: np.ndarray) -> np.ndarray:
    """_weights of one horizon: the same floats in the same order, in Python floats (numpy's
    fixed cost per call on 0-d arrays was most of a forecast)."""
    w = np.exp(-h_s / tau_s[1:n_orders]).tolist()
    c = [0.0] * n_orders
    keep = 1.0
    for i in range(n_orders - 1, 0, -1):
        c[i] = w[i - 1] * keep
        keep = keep * (1.0 - w[i - 1])
    c[0] = keep
    return np.array(c)


def _check_samples(times_s: np.ndarray, postures: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    times_s = np.asarray(times_s, dtype=float)
    postures = np.asarray(postures, dtype=float)
    if times_s.ndim != 1 or times_s.size == 0:
        raise ValueError(f"times_s: expected shape (n,), n >= 1, got {times_s.shape}")
    if postures.ndim != 2 or postures.shape[0] != times_s.size:
        raise ValueError(f"postures: expected shape ({times_s.size}, dof), got {postures.shape}")
    if not (np.all(np.isfinite(times_s)) and np.all(np.isfinite(postures))):
        raise ValueError("times_s/postures: expected finite values")
    if np.any(np.diff(times_s) <= 0.0):
        raise ValueError("times_s: expected strictly increasing times")
    return times_s, postures


def polynomial_extrapolations(times_s: np.ndarray, postures: np.ndarray,
                              t_s: float | np.ndarray) -> np.ndarray:
    """Raw extrapolations P_i(t), i = 0..min(3, n-1), through the last i+1 samples.

    Newton form with nodes ordered latest first, so every order comes from one table.
    times_s (n,), postures (n, dof); `t_s` scalar -> (K, dof), shape (m,) -> (m, K, dof).
    """
    times_s, postures = _check_samples(times_s, postures)
    return _extrapolations(times_s, postures, t_s)


def _extrapolations(times_s: np.ndarray, postures: np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
    """polynomial_extrapolations on checked samples (the predictor's FIFO is checked by push)."""
    k = min(MAX_ORDER + 1, times_s.size)
    x = times_s[::-1][:k] - times_s[-1]  # nodes, latest first, relative (s)
    d = postures[::-1][:k].copy()  # divided-difference table, (k, dof)
    for j in range(1, k):
        d[j:] = (d[j:] - d[j - 1:-1]) / (x[j:] - x[:-j])[:, None]
    t = np.asarray(t_s, dtype=float) - times_s[-1]
    out = np.empty(t.shape + d.shape)
    basis = np.ones(t.shape)
    acc = np.zeros(t.shape + d.shape[1:])
    for i in range(k):
        acc = acc + basis[..., None] * d[i]
        out[..., i, :] = acc
        basis = basis * (t - x[i])
    return out


def damped_extrapolation(times_s: np.ndarray, postures: np.ndarray, t_s: float | np.ndarray,
                         damping_s: Sequence[float] = DEFAULT_DAMPING_S) -> np.ndarray:
    """Damped prediction of eq. 10 at `t_s` from samples (times_s (n,), postures (n, dof)).

    Uses orders 0..min(3, n-1); the latest sample (times_s[-1]) is nu_0 at t0. `t_s` must
    be >= t0 (ValueError otherwise). Scalar `t_s` -> (dof,), shape (m,) -> (m, dof).
    """
    times_s, postures = _check_samples(times_s, postures)
    t = np.asarray(t_s, dtype=float)
    raw = polynomial_extrapolations(times_s, postures, t)  # (..., K, dof)
    c = combination_weights(t - times_s[-1], raw.shape[-2], damping_s)  # (..., K)
    return np.einsum("...k,...kd->...d", c, raw)


class PosturePredictor:
    """Bounded, thread-safe FIFO of estimated postures with damped extrapolation (eq. 10).

    Every method takes the lock only to read or update the FIFO; the arithmetic runs on a
    snapshot, so concurrent push/predict calls see consistent states. `predict` returns
    None while the FIFO is empty.
    """

    def __init__(self, dof: int, capacity: int = DEFAULT_CAPACITY,
                 damping_s: Sequence[float] = DEFAULT_DAMPING_S, kernel: str = "auto"):
        dof = operator.index(dof)
        capacity = operator.index(capacity)
        if dof < 1:
            raise ValueError(f"dof: expected >= 1, got {dof}")
        if capacity < 1:
            raise ValueError(f"capacity: expected >= 1, got {capacity}")
        self.dof = dof
        self.capacity = capacity
        self.damping_s = tuple(float(v) for v in _check_damping(damping_s))
        self._tau_s = order_time_constants_s(self.damping_s)
        # "auto": the extrapolation table compiled (common/prediction_kernel.py, the same numbers
        # bit for bit) when numba is there; "numpy": this module's arrays (the reference).
        self._kernel = compiled_loops(kernel, "prediction_kernel")
        self._fifo: deque[tuple[int, np.ndarray]] = deque(maxlen=capacity)
        self._lock = threading.Lock()

    def push(self, t_ns: int, posture: np.ndarray) -> None:
        """Append an estimated posture (dof,) at integer time `t_ns` (> the latest time)."""
        t_ns = operator.index(t_ns)
        p = np.array(posture, dtype=float)  # private copy
        if p.shape != (self.dof,):
            raise ValueError(f"posture: expected shape ({self.dof},), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("posture: expected finite values")
        p.flags.writeable = False
        with self._lock:
            if self._fifo and t_ns <= self._fifo[-1][0]:
                raise ValueError(
                    f"t_ns: expected > latest {self._fifo[-1][0]}, got {t_ns}"
                )
            self._fifo.append((t_ns, p))

    def clear(self) -> None:
        with self._lock:
            self._fifo.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._fifo)

    def last(self) -> tuple[int, np.ndarray] | None:
        """Latest (t_ns, posture), or None when empty."""
        with self._lock:
            if not self._fifo:
                return None
            t_ns, p = self._fifo[-1]
        return t_ns, p.copy()

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Copy of the FIFO, oldest first: (t_ns (n,) int64, postures (n, dof))."""
        snap = self._snapshot()
        if snap is None:
            return np.zeros(0, dtype=np.int64), np.zeros((0, self.dof))
        return snap[0], snap[2]

    def _snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(t_ns (n,) int64, times_s (n,) relative to latest, postures (n, dof)) or None."""
        with self._lock:
            items = list(self._fifo)
        if not items:
            return None
        t_ns = np.array([t for t, _ in items], dtype=np.int64)
        times_s = (t_ns - t_ns[-1]).astype(float) * 1e-9
        return t_ns, times_s, np.array([p for _, p in items])  # np.stack's per-array calls cost more

    def extrapolations(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw P_i(t) for i = 0..min(3, n-1): (orders (K,), postures (K, dof), periods_s (K,)).

        periods_s[i] = t - (time of the oldest of the i+1 samples used by P_i), the period
        the observation model scales its spread with. Any t is allowed (no damping). Empty
        FIFO -> K = 0.
        """
        t_ns = operator.index(t_ns)
        snap = self._snapshot()
        if snap is None:
            return np.zeros(0, dtype=int), np.zeros((0, self.dof)), np.zeros(0)
        ts_ns, times_s, postures = snap
        t_s = (t_ns - int(ts_ns[-1])) * 1e-9
        if self._kernel is not None:
            from common.prediction_kernel import extrapolations

            raw = extrapolations(self._kernel, times_s, postures, t_s, min(MAX_ORDER + 1, len(times_s)))
        else:
            raw = _extrapolations(times_s, postures, t_s)  # push checked the samples
        k = raw.shape[0]
        orders = np.arange(k)
        first_ns = ts_ns[::-1][:k]  # oldest sample used by order i is i steps back
        periods_s = np.array([(t_ns - int(f)) * 1e-9 for f in first_ns])
        return orders, raw, periods_s

    def forecast(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """`predict` and `extrapolations` from one snapshot and one extrapolation table:
        (damped prediction (dof,), raw P_i(t) (K, dof), periods_s (K,)); None when empty.
        `t_ns` must be >= the latest time."""
        orders, raw, periods_s = self.extrapolations(t_ns)
        if len(orders) == 0:
            return None
        t_s = periods_s[0]  # order 0 uses the latest sample only
        if t_s < 0.0:
            raise ValueError(f"t_ns: expected >= latest sample time, got {t_ns}")
        damped = _weights_at(float(t_s), len(orders), self._tau_s) @ raw
        return damped, raw, periods_s

    def predict(self, t_ns: int) -> np.ndarray | None:
        """Damped prediction (dof,) at `t_ns` >= latest time; None when the FIFO is empty."""
        out = self.predict_batch(np.array([operator.index(t_ns)], dtype=np.int64))
        return None if out is None else out[0]

    def predict_batch(self, t_ns: Sequence[int] | np.ndarray) -> np.ndarray | None:
        """Damped predictions (m, dof) at times `t_ns` (m,), all >= latest; None if empty."""
        t_ns = np.asarray(t_ns)
        if t_ns.ndim != 1 or not np.issubdtype(t_ns.dtype, np.integer):
            raise ValueError(f"t_ns: expected 1-D integer nanoseconds, got {t_ns.dtype} "
                             f"{t_ns.shape}")
        snap = self._snapshot()
        if snap is None:
            return None
        ts_ns, times_s, postures = snap
        t_s = (t_ns.astype(np.int64) - ts_ns[-1]).astype(float) * 1e-9
        if np.any(t_s < 0.0):
            raise ValueError(f"t_ns: expected >= latest sample time {int(ts_ns[-1])}")
        return damped_extrapolation(times_s, postures, t_s, self.damping_s)


__all__ = [
    "DEFAULT_CAPACITY",
    "DEFAULT_DAMPING_S",
    "MAX_ORDER",
    "PosturePredictor",
    "combination_weights",
    "damped_extrapolation",
    "order_time_constants_s",
    "polynomial_extrapolations",
]
