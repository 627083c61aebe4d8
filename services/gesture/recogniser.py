"""Gesture recognition on the 26-DOF pose stream: pure state and math, no transport.

Fed one pose at a time (`Recogniser.step(t_ns, pose)`) by gesture-service, by
`handtrack-gesture record|train` and by `handtrack-eval gesture` alike (as the fusion
Tracker is). Two outputs per pose:

- the static posture (open, fist, point, two, three, four, pinch, ok, thumbs_up, or
  "none"), from per-finger flexion (the eq 11 major curvature, `common.kinematics`,
  scaled so 0 = the open hand and 1 = the fist) and the thumb-index tip distance, with
  hysteresis: a new posture must beat the current one by `switch_margin` for
  `switch_frames` poses in a row;
- dynamic gestures: the stream is cut into movement segments (root speed or finger
  flexion rate above a threshold, ended by `rest_frames` quiet poses); each segment's
  features (root trajectory in the gesture frame, relative to its start and divided by
  its extent, never less than `min_extent_m`; flexion and pinch closeness) are resampled
  to `n_samples` equal-time samples and matched by dynamic time warping against the
  templates of a `GestureSet` (nearest template; rejected above the gesture's threshold).

The gesture frame is the world of type2 (x right, z up, -y towards the cameras of the
sim rig); `world2gesture` rotates another one in.
"""

from __future__ import annotations

import bisect
import json
import math
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.hand_model import HandModel
from common.kinematics import curvatures_rad

GESTURE_SET_VERSION = 1
POSTURE_NONE = "none"

# Per-finger flexion targets (thumb, index, middle, ring, little; 0 open .. 1 fist) and the
# pinch closeness target (1 = thumb and index tips touching), each None where it does not matter.
POSTURES: dict[str, tuple[tuple[float | None, ...], float | None]] = {
    "open": ((0.0, 0.0, 0.0, 0.0, 0.0), 0.0),
    "fist": ((1.0, 1.0, 1.0, 1.0, 1.0), 0.0),
    "point": ((1.0, 0.0, 1.0, 1.0, 1.0), 0.0),
    "two": ((1.0, 0.0, 0.0, 1.0, 1.0), 0.0),
    "three": ((1.0, 0.0, 0.0, 0.0, 1.0), 0.0),
    "four": ((1.0, 0.0, 0.0, 0.0, 0.0), 0.0),
    "thumbs_up": ((0.0, 1.0, 1.0, 1.0, 1.0), 0.0),
    "pinch": ((None, None, 0.8, 0.8, 0.8), 1.0),
    "ok": ((None, None, 0.0, 0.0, 0.0), 1.0),
}
# Counting: the number a posture shows (point = 1 .. open = 5), 0 for the others.
POSTURE_COUNT = {"point": 1, "two": 2, "three": 3, "four": 4, "open": 5}


@dataclass(frozen=True)
class RecogniserConfig:
    """Thresholds (units in the names); each says where it comes from."""

    # Posture: a flexion within 0.3 of its target costs nothing (real hands and the tracker's
    # 0.03-0.14 rad joint errors move flexion by ~0.1); beyond, squared distance.
    flex_tolerance: float = 0.3
    touch_tolerance: float = 0.3
    posture_max_cost: float = 0.35  # above: "none" (about one finger 0.6 off its target)
    switch_margin: float = 0.04  # the new posture's cost must be this much lower ...
    switch_frames: int = 2  # ... for this many poses in a row (66 ms at 30 fps)
    touch_near_m: float = 0.02  # thumb-index tips this close: closeness 1
    touch_far_m: float = 0.05  # this far: closeness 0 (the open hand: 10 cm)
    # Segmentation: movement = max(root speed / on_speed_m_s, flexion rate / on_flex_per_s) > 1.
    # Rest drift and tracker noise are ~0.01 m/s; gestures peak at 0.3-1 m/s and 2.6-6 /s.
    # Chosen on validation seeds only (`handtrack-eval gesture --seed 1007 --instances 104
    # --parts dynamic --pose-cache DIR --config ...`, the chain's poses; README "Gestures"):
    # flexion onset 1.2 / 1.6 / 2.0 / 2.5 per s gave recall 0.942 / 0.933 / 0.952 / 0.942
    # (the chain's fingers, noisier in a fist, keep a slower onset's movements alive), with the
    # others as they were; then the template floor below, then off_ratio.
    on_speed_m_s: float = 0.10
    on_flex_per_s: float = 2.0
    # quiet below this share of the start threshold: 0.6 / 0.7 / 0.8 / 1.0 gave latency p90
    # 154 / 114 / 113 / 90 ms and precision 0.990 / 0.972 / 0.963 / 0.954 (validation, chain)
    off_ratio: float = 0.7
    rest_frames: int = 3  # ... for this many poses ends the segment (100 ms at 30 fps)
    min_segment_s: float = 0.15
    max_segment_s: float = 4.0
    pre_roll_frames: int = 2  # poses before the start threshold kept in the segment
    # A movement is a gesture candidate only if the root travels this far or a flexion (or the
    # pinch closeness) changes this much. On the validation chain (seed 1007, 192 s) the
    # movements that overlap no gesture travelled at most 0.039 m but for slow repositioning
    # drifts (0.05-0.09 m in 0.5-1.4 s, left to the matching) and changed a flexion by at most
    # 0.33; the smallest gestures scripted are a 0.045 m wave and a full (1.0) flexion change.
    min_motion_m: float = 0.04
    min_posture_change: float = 0.4
    min_extent_m: float = 0.10  # trajectories are divided by max(extent, this): a still hand stays still
    n_samples: int = 16  # equal-time samples per segment
    band: int = 4  # DTW Sakoe-Chiba band half-width (samples)
    root_weight: float = 1.0
    posture_weight: float = 0.7
    method: str = "dtw"  # "dtw" or "euclidean" (no warping)
    # A gesture's threshold (build_gesture_set): this factor x the largest leave-one-out
    # nearest-template distance among its templates, at least template_min_threshold.
    # The factor matters little: the templates of the simulated glove are so alike that the
    # floor sets nearly every threshold. Floor 0.06 / 0.10 / 0.15 / 0.20 gave recall 0.952 /
    # 0.971 / 0.990 / 0.990 at precision 1.000 / 1.000 / 0.990 / 0.990 (validation, chain).
    template_threshold_factor: float = 3.0
    template_min_threshold: float = 0.15


def _frame_world2gesture(world2gesture: np.ndarray | None) -> np.ndarray:
    return np.eye(3) if world2gesture is None else np.asarray(world2gesture, float)[:3, :3]


class PoseFeatures:
    """Per-pose features: flexion (5), pinch closeness, root position in the gesture frame."""

    def __init__(self, hand: HandModel, config: RecogniserConfig):
        self.hand, self.config = hand, config
        # C = 2 InvSinc(d / L) (eq 11, as common.kinematics.curvatures_rad) with InvSinc from a
        # table: its Newton iteration costs ~1.7 ms per call, the table 10 us (error < 1e-4 rad).
        x = np.linspace(0.0, np.pi, 4097)
        sinc = np.where(x > 0, np.sin(x) / np.maximum(x, 1e-12), 1.0)
        self._sinc_y, self._sinc_x = sinc[::-1].copy(), x[::-1].copy()
        self._palm_m = np.linalg.norm(hand.base2root[:, :3, 3], axis=-1)
        self._b2r_R = np.ascontiguousarray(hand.base2root[:, :3, :3])
        self._b2r_t = np.ascontiguousarray(hand.base2root[:, :3, 3])
        self._reach_m = hand.finger_lengths_m + self._palm_m
        a_open = np.zeros((5, 4))
        a_fist = np.array([[0.1, 0.7, 0.6, 0.8]] + [[0.0, 1.35, 1.5, 1.0]] * 4)  # sim.motion's fist
        lim = hand.limits_rad
        self._c_open = curvatures_rad(np.clip(a_open, lim[..., 0], lim[..., 1]), hand)[0]
        self._c_fist = curvatures_rad(np.clip(a_fist, lim[..., 0], lim[..., 1]), hand)[0]
        # the same constants as Python floats, per finger, for fingers_one
        self._sinc_y_list, self._sinc_x_list = self._sinc_y.tolist(), self._sinc_x.tolist()
        scale = 1.0 / (self._c_fist - self._c_open)
        self._per_finger = [
            (f, tuple(hand.link_lengths_m[f].tolist()), self._b2r_R[f].tolist(), self._b2r_t[f].tolist(),
             float(self._reach_m[f]), float(self._c_open[f]), float(scale[f])) for f in range(5)]

    def tips_root(self, a: np.ndarray) -> np.ndarray:
        """(..., 5, 4) angles -> (..., 5, 3) fingertips in the root frame: the chain of
        common.kinematics (base2root Rz(abd) Ry(f1) Tx(L1) Ry(f2) Tx(L2) Ry(f3) Tx(L3)) in
        closed form, 4x faster than the general chain_points for one pose."""
        phi = np.cumsum(a[..., 1:], axis=-1)
        L = self.hand.link_lengths_m
        x = np.sum(L * np.cos(phi), axis=-1)
        z = -np.sum(L * np.sin(phi), axis=-1)
        v = np.stack([x * np.cos(a[..., 0]), x * np.sin(a[..., 0]), z], axis=-1)
        b2r = self.hand.base2root
        return np.einsum("fij,...fj->...fi", b2r[:, :3, :3], v) + b2r[:, :3, 3]

    def fingers(self, finger_angles_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 20) -> flexion (..., 5) and closeness (...)."""
        a = np.asarray(finger_angles_rad, float).reshape(*np.shape(finger_angles_rad)[:-1], 5, 4)
        tips = self.tips_root(a)
        ratio = np.clip(np.linalg.norm(tips, axis=-1) / self._reach_m, 0.0, 1.0)
        major = 2.0 * np.interp(ratio, self._sinc_y, self._sinc_x)
        flex = (major - self._c_open) / (self._c_fist - self._c_open)
        d_m = np.linalg.norm(tips[..., 0, :] - tips[..., 1, :], axis=-1)
        c = self.config
        close = np.clip((c.touch_far_m - d_m) / (c.touch_far_m - c.touch_near_m), 0.0, 1.0)
        return flex, close

    def fingers_one(self, finger_angles_rad: np.ndarray) -> tuple[list[float], float]:
        """`fingers` for one pose ((20,) -> 5 flexions, closeness), the same numbers in scalar
        arithmetic over the 5 fingers: on 5-element arrays numpy's per-call overhead is the
        whole cost (28 calls, 50 us on the loaded test machine, against 15 us here), and this
        runs on every pose of the service."""
        a = np.asarray(finger_angles_rad, float).tolist()
        c = self.config
        cos, sin, sqrt = math.cos, math.sin, math.sqrt
        flex, tips = [], []
        for f, (L1, L2, L3), R, t, reach, c_open, c_scale in self._per_finger:
            abd, p1 = a[4 * f], a[4 * f + 1]
            p2 = p1 + a[4 * f + 2]
            p3 = p2 + a[4 * f + 3]
            x = L1 * cos(p1) + L2 * cos(p2) + L3 * cos(p3)
            z = -(L1 * sin(p1) + L2 * sin(p2) + L3 * sin(p3))
            vx, vy = x * cos(abd), x * sin(abd)
            tx = R[0][0] * vx + R[0][1] * vy + R[0][2] * z + t[0]
            ty = R[1][0] * vx + R[1][1] * vy + R[1][2] * z + t[1]
            tz = R[2][0] * vx + R[2][1] * vy + R[2][2] * z + t[2]
            tips.append((tx, ty, tz))
            flex.append((2.0 * self._inv_sinc(min(sqrt(tx * tx + ty * ty + tz * tz) / reach, 1.0)) - c_open)
                        * c_scale)
        (ax, ay, az), (bx, by, bz) = tips[0], tips[1]
        d_m = sqrt((ax - bx) ** 2 + (ay - by) ** 2 + (az - bz) ** 2)
        close = min(max((c.touch_far_m - d_m) / (c.touch_far_m - c.touch_near_m), 0.0), 1.0)
        return flex, close

    def _inv_sinc(self, y: float) -> float:
        """np.interp(y, self._sinc_y, self._sinc_x) for one number (the table is increasing in y)."""
        ys, xs = self._sinc_y_list, self._sinc_x_list
        k = bisect.bisect_right(ys, y)
        if k <= 0:
            return xs[0]
        if k >= len(ys):
            return xs[-1]
        y0, y1 = ys[k - 1], ys[k]
        return xs[k - 1] + (xs[k] - xs[k - 1]) * ((y - y0) / (y1 - y0)) if y1 > y0 else xs[k - 1]


def _posture_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    targets = np.array([[0.0 if t is None else t for t in f] + [0.0 if c is None else c]
                        for f, c in POSTURES.values()])
    used = np.array([[t is not None for t in f] + [c is not None] for f, c in POSTURES.values()], float)
    weight = np.array([1.0] * 5 + [2.0])  # the tips touching or not decides pinch / ok alone
    return targets, used * weight, np.array([1.0] * 5 + [0.0])


_TARGETS, _WEIGHTS, _IS_FLEX = _posture_tables()


def posture_costs(flex: np.ndarray, close: np.ndarray, config: RecogniserConfig) -> np.ndarray:
    """(..., 5), (...) -> (..., len(POSTURES)) costs (0 = within tolerance of every target)."""
    x = np.concatenate([flex, np.asarray(close)[..., None]], axis=-1)[..., None, :]  # (..., 1, 6)
    tol = np.where(_IS_FLEX > 0, config.flex_tolerance, config.touch_tolerance)
    excess = np.maximum(np.abs(x - _TARGETS) - tol, 0.0)
    return np.sum(_WEIGHTS * excess**2, axis=-1)


def posture_costs_one(flex: np.ndarray, close: float, tol: np.ndarray) -> np.ndarray:
    """`posture_costs` of one pose, `tol` = `posture_tolerances(config)` (the per-pose path)."""
    x = np.empty(6)
    x[:5] = flex
    x[5] = close
    excess = np.maximum(np.abs(x - _TARGETS) - tol, 0.0)
    return np.einsum("ij,ij->i", _WEIGHTS, excess * excess)


def posture_tolerances(config: RecogniserConfig) -> np.ndarray:
    return np.where(_IS_FLEX > 0, config.flex_tolerance, config.touch_tolerance)


POSTURE_NAMES: tuple[str, ...] = tuple(POSTURES)


@dataclass
class PostureState:
    name: str
    confidence: float
    count: int
    changed: bool


@dataclass
class GestureEvent:
    name: str
    t_start_ns: int
    t_end_ns: int
    t_detect_ns: int  # capture time of the pose that completed it
    confidence: float
    distance: float
    n_poses: int
    second: str = ""  # the runner-up gesture (diagnostics)


# --- gesture sets -------------------------------------------------------------------------------


@dataclass
class GestureSet:
    """Templates per gesture name: (n, n_samples, 9) feature sequences, and a threshold each."""

    templates: dict[str, np.ndarray] = field(default_factory=dict)
    thresholds: dict[str, float] = field(default_factory=dict)
    source: str = ""
    config: dict = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.templates)

    def group_starts(self) -> np.ndarray:
        """Index of each gesture's first template in `stacked()` (templates are grouped)."""
        self.stacked()
        return self._starts

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """All templates (M, n_samples, 9) and the index of each one's gesture (M,), cached."""
        key = tuple((n, id(t), len(t)) for n, t in self.templates.items())
        if getattr(self, "_stack_key", None) != key:
            names = self.names
            self._stack = (np.concatenate([self.templates[n] for n in names]),
                           np.concatenate([[i] * len(self.templates[n]) for i, n in enumerate(names)]))
            self._stack_key = key
            allt, owner = self._stack
            self._starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
            bounds = np.append(self._starts, len(owner))
            self._members = [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
            self._flat = allt.reshape(len(allt), -1)  # for the Euclidean distance as one product
            self._flat_sq = np.einsum("ij,ij->i", self._flat, self._flat)
            self._sample_sq = np.einsum("knd,knd->kn", allt, allt)  # for DTWRun
        return self._stack

    def save(self, path: str | Path) -> None:
        doc = {"kind": "handtrack-gesture-set", "version": GESTURE_SET_VERSION, "source": self.source,
               "config": self.config,
               "gestures": {n: {"threshold": float(self.thresholds[n]),
                                "templates": np.round(t, 5).tolist()} for n, t in self.templates.items()}}
        Path(path).write_text(json.dumps(doc) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> GestureSet:
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"gesture set {path}: {exc}") from None
        if not isinstance(doc, dict) or doc.get("kind") != "handtrack-gesture-set":
            raise ValueError(f"gesture set {path}: not a handtrack gesture set (kind)")
        if doc.get("version") != GESTURE_SET_VERSION:
            raise ValueError(f"gesture set {path}: version {doc.get('version')!r}, "
                             f"expected {GESTURE_SET_VERSION}")
        out = cls(source=str(doc.get("source", "")), config=dict(doc.get("config", {})))
        for name, g in dict(doc.get("gestures", {})).items():
            try:
                t = np.asarray(g["templates"], float)
                thr = float(g["threshold"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"gesture set {path}: gesture {name!r}: {exc}") from None
            if t.ndim != 3 or t.shape[0] == 0 or t.shape[2] != N_FEATURES or not np.all(np.isfinite(t)):
                raise ValueError(f"gesture set {path}: gesture {name!r}: templates must be "
                                 f"(n >= 1, samples, {N_FEATURES}) finite numbers, got {t.shape}")
            if not (math.isfinite(thr) and thr > 0):
                raise ValueError(f"gesture set {path}: gesture {name!r}: threshold must be > 0")
            out.templates[name], out.thresholds[name] = t, thr
        if not out.templates:
            raise ValueError(f"gesture set {path}: no gestures")
        return out


N_FEATURES = 9  # root x, y, z (normalised), flexion x 5, closeness


def segment_features(t_ns: np.ndarray, poses: np.ndarray, config: RecogniserConfig) -> np.ndarray:
    """A segment's (n,) stamps and (n, 9) per-pose features (root position in the gesture frame,
    flexion x 5, closeness) -> (n_samples, 9): equal-time resampled, the root relative to its
    start divided by max(extent, min_extent_m), then weighted for the DTW's squared distance.
    (Resampling, the shift and the weights are linear, so they are applied to the n_samples
    resampled rows, not the n poses: a third of the cost on the per-pose path.)"""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    t = (t_ns - t_ns[0]) * 1e-9
    x = np.asarray(poses, dtype=float)
    d = x[:, :3] - x[0, :3]
    extent = max(math.sqrt(float(np.einsum("ij,ij->i", d, d).max())), config.min_extent_m)
    n = config.n_samples
    # linear interpolation of every column at once (np.interp per column costs 9x); the stamps
    # increase strictly (the recogniser drops a pose not later than the last), so hi >= 1
    if len(t) > 1:
        ts = _unit_steps(n) * t[-1]
        hi = np.minimum(np.searchsorted(t, ts, side="right"), len(t) - 1)
        t_lo, x_lo = t[hi - 1], x[hi - 1]
        out = x_lo + (x[hi] - x_lo) * ((ts - t_lo) / (t[hi] - t_lo))[:, None]
    else:
        out = np.repeat(x[:1], n, axis=0)
    out[:, :3] -= x[0, :3]
    out[:, :3] *= config.root_weight / extent
    out[:, 3:] *= config.posture_weight
    return out


_UNIT_STEPS: dict[int, np.ndarray] = {}


def _unit_steps(n: int) -> np.ndarray:
    if n not in _UNIT_STEPS:
        _UNIT_STEPS[n] = np.linspace(0.0, 1.0, n)
    return _UNIT_STEPS[n]


def dtw_distances(query: np.ndarray, templates: np.ndarray, band: int, method: str = "dtw") -> np.ndarray:
    """(N, D) query against (K, N, D) templates -> (K,) mean squared distance along the best
    warping path. Each query sample i is matched to one template sample j(i), j advancing by
    0, 1 or 2 per step (local speed ratios 0..2) within a Sakoe-Chiba band |i - j| <= band, from
    (0, 0) to (N-1, N-1): one vectorised row per query sample, so about 0.1 ms for 100 templates."""
    if method == "euclidean":
        return np.sum((templates - query[None]) ** 2, axis=(1, 2)) / len(query)
    run = DTWRun(query, templates, band)
    run.advance(len(query))
    return run.result()


class DTWRun:
    """`dtw_distances` (method "dtw") one row of query samples at a time, so a caller can
    spread it over several calls (`advance(n_rows)`; `result()` when `done`)."""

    def __init__(self, query: np.ndarray, templates: np.ndarray, band: int,
                 templates_sq: np.ndarray | None = None):
        """`templates_sq`: (K, N) squared norms of the template samples, if known."""
        # |q - t|^2 = |q|^2 + |t|^2 - 2 q.t, the cross term as one (N, D) x (D, K N) product.
        K, N, D = templates.shape
        cross = (query @ templates.reshape(K * N, D).T).reshape(N, K, N)  # (i, K, j)
        if templates_sq is None:
            templates_sq = np.einsum("knd,knd->kn", templates, templates)
        cost = np.einsum("nd,nd->n", query, query)[:, None, None] + templates_sq[None] - 2.0 * cross
        cost += _band_inf(N, band)  # inf outside the band
        self.rows = cost  # (i, K, j): one contiguous row per step
        # prev[:, 2 + j]: the best path cost ending at template sample j (two inf columns in front)
        self.prev = np.full((K, N + 2), np.inf)
        self.prev[:, 2] = cost[0, :, 0]
        self._step = np.empty((K, N))
        self.i, self.n = 1, N

    @property
    def done(self) -> bool:
        return self.i >= self.n

    def advance(self, n_rows: int) -> None:
        prev, step = self.prev, self._step
        p2, p1, p0 = prev[:, 2:], prev[:, 1:-1], prev[:, :-2]  # views, updated in place
        for i in range(self.i, min(self.i + n_rows, self.n)):
            np.minimum(p2, p1, out=step)
            np.minimum(step, p0, out=step)
            np.add(self.rows[i], step, out=p2)
        self.i = min(self.i + n_rows, self.n)

    def result(self) -> np.ndarray:
        if not self.done:
            raise RuntimeError("DTWRun.result before every row is done")
        return np.maximum(self.prev[:, self.n + 1], 0.0) / self.n


_BAND_MASKS: dict[tuple[int, int], np.ndarray] = {}
_BAND_INF: dict[tuple[int, int], np.ndarray] = {}


def _band_inf(n: int, band: int) -> np.ndarray:
    """(n, 1, n): inf outside the Sakoe-Chiba band, 0 inside (added to an (i, K, j) cost)."""
    key = (n, band)
    if key not in _BAND_INF:
        _BAND_INF[key] = np.where(_band_mask(n, band), np.inf, 0.0)[:, None, :]
    return _BAND_INF[key]


def _band_mask(n: int, band: int) -> np.ndarray:
    """(n, n) True outside the Sakoe-Chiba band |i - j| <= band."""
    key = (n, band)
    if key not in _BAND_MASKS:
        idx = np.arange(n)
        _BAND_MASKS[key] = np.abs(idx[:, None] - idx[None, :]) > band
    return _BAND_MASKS[key]


def classify(features: np.ndarray, gestures: GestureSet, config: RecogniserConfig, shortlist: int = 3):
    """(name or None, distance, confidence, runner-up name) of one segment's features.

    The `shortlist` gestures nearest by Euclidean distance (an upper bound of the DTW distance)
    are then matched by DTW, every template of each (keeps the per-pose cost under 0.5 ms)."""
    per, sel = classify_shortlist(features, gestures, config, shortlist)
    return classify_decide(gestures, classify_dtw(features, gestures, config, per, sel))


def classify_shortlist(features: np.ndarray, gestures: GestureSet, config: RecogniserConfig,
                       shortlist: int = 3) -> tuple[np.ndarray, np.ndarray | None]:
    """`classify`'s first half: the Euclidean distance per gesture and the templates of the
    `shortlist` nearest gestures for the DTW (None with method "euclidean")."""
    gestures.stacked()
    q = features.reshape(-1)
    # the Euclidean distance of every template as |t|^2 + |q|^2 - 2 t.q: one product
    eu = np.maximum(gestures._flat_sq - 2.0 * (gestures._flat @ q) + float(q @ q), 0.0) / len(features)
    per = np.minimum.reduceat(eu, gestures._starts)
    if config.method == "euclidean":
        return per, None
    short = np.argsort(per)[:shortlist]
    return per, np.concatenate([gestures._members[k] for k in short])


def classify_dtw(features: np.ndarray, gestures: GestureSet, config: RecogniserConfig,
                 per: np.ndarray, sel: np.ndarray | None) -> list[float]:
    """`classify`'s second step: the distance per gesture, by DTW on the shortlisted templates
    (inf for the others); `per` itself with method "euclidean"."""
    if sel is None:
        return per.tolist()
    allt, _owner = gestures.stacked()
    return per_gesture(gestures, sel, dtw_distances(features, allt[sel], config.band, config.method))


def per_gesture(gestures: GestureSet, sel: np.ndarray, d: np.ndarray) -> list[float]:
    """The nearest of each gesture's templates `sel` (distances `d`), inf for the others."""
    _allt, owner = gestures.stacked()
    out = [math.inf] * len(gestures.names)
    for g, v in zip(owner[sel].tolist(), d.tolist(), strict=True):  # at most shortlist x 5 templates
        out[g] = min(out[g], v)
    return out


def classify_decide(gestures: GestureSet, per: list[float]):
    """`classify`'s last step: the nearest gesture if under its threshold, and the confidence."""
    names = gestures.names
    order = sorted(range(len(per)), key=per.__getitem__)
    best = order[0]
    second = order[1] if len(order) > 1 else best
    thr = gestures.thresholds[names[best]]
    ratio = per[second] / max(per[best], 1e-9) if len(order) > 1 and math.isfinite(per[second]) else 10.0
    # Confidence: half from the distance against the gesture's threshold, half from the margin
    # to the runner-up (a runner-up twice as far or more: full).
    confidence = (0.5 * min(max(1.0 - per[best] / thr, 0.0), 1.0)
                  + 0.5 * min(max(ratio - 1.0, 0.0), 1.0))
    name = names[best] if per[best] <= thr else None
    return name, float(per[best]), float(confidence), names[second]


# --- the streaming recogniser --------------------------------------------------------------------


class _Pending:
    """A movement being closed: its trimmed poses and the matching done so far. The rest that
    ends a movement is `rest_frames` poses long, and the movement's poses are fixed from its
    first quiet pose on, so the matching is spread over those poses (one stage each) instead
    of running all at once on the last: the per-pose cost stays under half a millisecond."""

    __slots__ = ("t", "X", "verdict", "feats", "per", "sel", "dtw", "result", "stage")

    def __init__(self, seg: list):
        self.t = np.array([s[0] for s in seg], dtype=np.int64)
        self.X = np.array([s[1] for s in seg])
        self.verdict: str | None = None  # "too_short", "too_small", "no_set" or None (a candidate)
        self.feats = self.per = self.sel = self.dtw = self.result = None
        self.stage = 0


class Recogniser:
    """One pose at a time: `step(t_ns, pose)` -> (PostureState, [GestureEvent])."""

    def __init__(self, hand: HandModel, gestures: GestureSet | None = None,
                 config: RecogniserConfig | None = None, world2gesture: np.ndarray | None = None):
        self.hand = hand
        self.config = config or RecogniserConfig()
        self.gestures = gestures
        self.features = PoseFeatures(hand, self.config)
        self._tol = posture_tolerances(self.config)
        self._R = _frame_world2gesture(world2gesture)
        self._R_identity = bool(np.array_equal(self._R, np.eye(3)))
        self.counters: dict[str, int] = {"poses": 0, "segments": 0, "events": 0, "rejected": 0,
                                         "too_long": 0, "too_short": 0, "too_small": 0,
                                         "gaps": 0}
        self.reset()

    def reset(self) -> None:
        self.posture = POSTURE_NONE
        self._candidate, self._candidate_n = POSTURE_NONE, 0
        n = max(self.config.pre_roll_frames, 2) + 1
        self._recent: deque = deque(maxlen=n)  # (t_ns, (9,) root + flexion + closeness) before a segment
        self._segment: list | None = None
        self._pending: _Pending | None = None
        self._quiet = 0
        self.last_features: tuple[list[float], float] = ([0.0] * 5, 0.0)  # flexion, closeness

    @property
    def moving(self) -> bool:
        """Inside a movement segment."""
        return self._segment is not None

    # posture ---------------------------------------------------------------------------------
    def _update_posture(self, flex: np.ndarray, close: float) -> PostureState:
        c = self.config
        costs = posture_costs_one(flex, close, self._tol).tolist()
        k = min(range(len(costs)), key=costs.__getitem__)
        best = POSTURE_NAMES[k] if costs[k] <= c.posture_max_cost else POSTURE_NONE
        best_cost = costs[k] if best != POSTURE_NONE else c.posture_max_cost
        cur_cost = (costs[POSTURE_NAMES.index(self.posture)] if self.posture != POSTURE_NONE
                    else c.posture_max_cost)
        changed = False
        if best != self.posture and best_cost < cur_cost - c.switch_margin:
            if best == self._candidate:
                self._candidate_n += 1
            else:
                self._candidate, self._candidate_n = best, 1
            if self._candidate_n >= c.switch_frames:
                self.posture, changed = best, True
                self._candidate, self._candidate_n = POSTURE_NONE, 0
        else:
            self._candidate, self._candidate_n = POSTURE_NONE, 0
        cost = costs[POSTURE_NAMES.index(self.posture)] if self.posture != POSTURE_NONE else best_cost
        conf = min(max(1.0 - cost / c.posture_max_cost, 0.0), 1.0)
        if self.posture == POSTURE_NONE:
            conf = 1.0 - conf
        return PostureState(self.posture, conf, POSTURE_COUNT.get(self.posture, 0), changed)

    # segments --------------------------------------------------------------------------------
    def _activity(self, item, prev) -> float:
        dt = (item[0] - prev[0]) / 1e9
        if dt <= 0:
            return 0.0
        d = (item[1] - prev[1]).tolist()
        speed = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / dt
        rate = max(abs(v) for v in d[3:]) / dt
        c = self.config
        return max(speed / c.on_speed_m_s, rate / c.on_flex_per_s)

    def _trimmed(self, seg: list, n_final: int) -> list:
        """The movement's poses without the rest that ended it (`n_final`: the segment's length
        when it ends, so the trim is the same whichever quiet pose asks)."""
        c = self.config
        return seg[: n_final - max(c.rest_frames - 1, 0)] if n_final > c.rest_frames + 2 else seg[:n_final]

    def _advance(self, p: _Pending) -> None:
        """One stage of closing a movement: 0 the checks and the features; 1 the Euclidean
        shortlist and the DTW's cost matrix; 2 the DTW's rows and the decision."""
        c = self.config
        if p.stage == 0:
            dur_s = (p.t[-1] - p.t[0]) / 1e9
            X = p.X
            if dur_s < c.min_segment_s:
                p.verdict = "too_short"
            else:
                d = X[:, :3] - X[0, :3]
                travel = math.sqrt(float(np.einsum("ij,ij->i", d, d).max()))
                change = float((X[:, 3:].max(axis=0) - X[:, 3:].min(axis=0)).max())
                if travel < c.min_motion_m and change < c.min_posture_change:
                    p.verdict = "too_small"
                elif self.gestures is None:
                    p.verdict = "no_set"
                else:
                    p.feats = segment_features(p.t, X, c)
        elif p.stage == 1:
            if p.verdict is None:
                p.per, p.sel = classify_shortlist(p.feats, self.gestures, c)
                if p.sel is not None:
                    gs = self.gestures
                    allt, _owner = gs.stacked()
                    p.dtw = DTWRun(p.feats, allt[p.sel], c.band, gs._sample_sq[p.sel])
        elif p.stage == 2:
            if p.verdict is None:
                if p.dtw is not None:
                    p.dtw.advance(c.n_samples)
                    per = per_gesture(self.gestures, p.sel, p.dtw.result())
                else:
                    per = p.per.tolist()
                p.result = classify_decide(self.gestures, per)
        p.stage += 1

    def _finish(self, t_detect_ns: int) -> list[GestureEvent]:
        seg, p = self._segment, self._pending
        self._segment, self._pending, self._quiet = None, None, 0
        n = len(seg)
        if p is None or len(p.t) != len(self._trimmed(seg, n)):
            p = _Pending(self._trimmed(seg, n))
        while p.stage < 3:
            self._advance(p)
        self.counters["segments"] += 1
        if p.verdict in ("too_short", "too_small"):
            self.counters[p.verdict] += 1
            return []
        if p.verdict == "no_set":
            return []
        name, dist, conf, second = p.result
        if name is None:
            self.counters["rejected"] += 1
            return []
        self.counters["events"] += 1
        t = p.t
        return [GestureEvent(name, int(t[0]), int(t[-1]), int(t_detect_ns), conf, dist, len(seg), second)]

    def last_segment_features(self, seg: list) -> np.ndarray:
        t = np.array([s[0] for s in seg], dtype=np.int64)
        return segment_features(t, np.array([s[1] for s in seg]), self.config)

    def step(self, t_ns: int, pose: np.ndarray, tracked: bool = True):
        """One pose (26-vector, root2world). `tracked` False (a lost hand) ends any segment
        without an event and resets the posture to none."""
        self.counters["poses"] += 1
        events: list[GestureEvent] = []
        if not tracked:
            if self._segment is not None:
                self.counters["gaps"] += 1
            self.reset()
            return PostureState(POSTURE_NONE, 0.0, 0, False), events
        pose = np.asarray(pose, float)
        flex, close = self.features.fingers_one(pose[6:])
        self.last_features = (flex, close)
        vec = np.empty(9)
        vec[:3] = pose[:3] if self._R_identity else self._R @ pose[:3]
        vec[3:8] = flex
        vec[8] = close
        item = (int(t_ns), vec)
        state = self._update_posture(flex, close)
        c = self.config
        if self._recent and item[0] <= self._recent[-1][0]:
            return state, events  # out of order or duplicate stamp: no motion information
        # over two poses: half the noise of one difference
        act = self._activity(item, self._recent[-2]) if len(self._recent) >= 2 else 0.0
        self._recent.append(item)
        if self._segment is None:
            if act > 1.0:
                self._segment = list(self._recent)[-(c.pre_roll_frames + 1):]
                self._quiet = 0
        else:
            self._segment.append(item)
            self._quiet = self._quiet + 1 if act < c.off_ratio else 0
            if (item[0] - self._segment[0][0]) / 1e9 > c.max_segment_s:
                self.counters["too_long"] += 1
                self._segment, self._pending, self._quiet = None, None, 0
            elif self._quiet >= c.rest_frames:
                events = self._finish(item[0])
            elif self._quiet == 0:
                self._pending = None  # moving again: the movement goes on
            else:
                # a quiet pose before the end: if the movement ends at rest_frames quiet poses,
                # its trimmed poses are these (the trim drops rest_frames - 1 of them)
                n_final = len(self._segment) + c.rest_frames - self._quiet
                if self._pending is None:
                    self._pending = _Pending(self._trimmed(self._segment, n_final))
                # one stage per quiet pose; the last stage runs with the event message
                if self._pending.stage < 2:
                    self._advance(self._pending)
        return state, events


# --- training -------------------------------------------------------------------------------------


def segments_of(hand: HandModel, t_ns: np.ndarray, poses: np.ndarray, config: RecogniserConfig,
                world2gesture: np.ndarray | None = None) -> list[tuple[int, int, np.ndarray]]:
    """Every movement segment the recogniser would cut from a pose stream:
    [(t_start_ns, t_end_ns, features (n_samples, 9))]."""
    rec = Recogniser(hand, None, config, world2gesture)
    out = []
    orig = rec._finish

    def capture(t_detect_ns):
        seg = rec._segment
        n_trim = max(config.rest_frames - 1, 0)
        trimmed = seg[: len(seg) - n_trim] if len(seg) > config.rest_frames + 2 else seg
        X = np.array([s[1] for s in trimmed])
        big = (np.sqrt(np.max(np.sum((X[:, :3] - X[0, :3]) ** 2, axis=1))) >= config.min_motion_m
               or np.max(X[:, 3:].max(axis=0) - X[:, 3:].min(axis=0)) >= config.min_posture_change)
        if (trimmed[-1][0] - trimmed[0][0]) / 1e9 >= config.min_segment_s and big:
            out.append((int(trimmed[0][0]), int(trimmed[-1][0]), rec.last_segment_features(trimmed)))
        return orig(t_detect_ns)

    rec._finish = capture  # type: ignore[method-assign]
    for t, p in zip(t_ns, poses, strict=True):
        rec.step(int(t), p)
    return out


def build_gesture_set(demos: dict[str, list[np.ndarray]], config: RecogniserConfig,
                      max_templates: int = 5, threshold_factor: float | None = None,
                      min_threshold: float | None = None, source: str = "") -> GestureSet:
    """Templates from demonstrations {name: [(n_samples, 9) features]}: up to `max_templates`
    per gesture (the medoid, then farthest-first by DTW), threshold = factor x the largest leave-one-out
    nearest-template distance among them (at least `min_threshold`; both default to the config's)."""
    gs = GestureSet(source=source, config=asdict(config))
    if threshold_factor is None:
        threshold_factor = config.template_threshold_factor
    if min_threshold is None:
        min_threshold = config.template_min_threshold
    for name, feats in demos.items():
        if not feats:
            continue
        X = np.stack(feats)
        n = len(X)
        D = np.stack([dtw_distances(X[i], X, config.band, config.method) for i in range(n)])
        # The medoid, then each time the demonstration farthest from those kept: a gesture
        # with several forms (a drag left or right) keeps one template of each.
        keep = [int(np.argmin(D.sum(axis=1)))]
        while len(keep) < min(max_templates, n):
            keep.append(int(np.argmax(np.min(D[:, keep], axis=1))))
        keep = np.array(keep)
        X = X[keep]
        Dk = D[np.ix_(keep, keep)] + np.diag(np.full(len(keep), np.inf))
        loo = float(np.max(np.min(Dk, axis=1))) if len(keep) > 1 else min_threshold
        gs.templates[name] = X
        gs.thresholds[name] = max(min_threshold, threshold_factor * loo)
    return gs
