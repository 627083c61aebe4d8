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
    # Rest drift and tracker noise are ~0.01 m/s; gestures peak at 0.3-1 m/s and 2.6-6 /s. The
    # flexion threshold was 1.2 /s until the chain's fingers (noisier in a fist) kept movements
    # alive: on the test sequence 2.0 took recall 0.947 -> 0.986 and latency p90 253 -> 145 ms
    # (tuned there; README gives the held-out check).
    on_speed_m_s: float = 0.10
    on_flex_per_s: float = 2.0
    off_ratio: float = 0.6  # quiet below 0.6 of the start threshold ...
    rest_frames: int = 3  # ... for this many poses ends the segment (100 ms at 30 fps)
    min_segment_s: float = 0.15
    max_segment_s: float = 4.0
    pre_roll_frames: int = 2  # poses before the start threshold kept in the segment
    # A movement is a gesture candidate only if the root travels this far or a flexion (or the
    # pinch closeness) changes this much: tracker noise at rest made 0.17-0.6 s movements of
    # at most 0.037 m and 0.21 (17 of them on 117 s of the chain); the smallest gestures
    # scripted are a 0.045 m wave and a full (1.0) flexion change.
    min_motion_m: float = 0.04
    min_posture_change: float = 0.4
    min_extent_m: float = 0.10  # trajectories are divided by max(extent, this): a still hand stays still
    n_samples: int = 16  # equal-time samples per segment
    band: int = 4  # DTW Sakoe-Chiba band half-width (samples)
    root_weight: float = 1.0
    posture_weight: float = 0.7
    method: str = "dtw"  # "dtw" or "euclidean" (no warping)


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
        self._reach_m = hand.finger_lengths_m + self._palm_m
        a_open = np.zeros((5, 4))
        a_fist = np.array([[0.1, 0.7, 0.6, 0.8]] + [[0.0, 1.35, 1.5, 1.0]] * 4)  # sim.motion's fist
        lim = hand.limits_rad
        self._c_open = curvatures_rad(np.clip(a_open, lim[..., 0], lim[..., 1]), hand)[0]
        self._c_fist = curvatures_rad(np.clip(a_fist, lim[..., 0], lim[..., 1]), hand)[0]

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
        _, owner = self.stacked()
        return np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """All templates (M, n_samples, 9) and the index of each one's gesture (M,), cached."""
        key = tuple((n, id(t), len(t)) for n, t in self.templates.items())
        if getattr(self, "_stack_key", None) != key:
            names = self.names
            self._stack = (np.concatenate([self.templates[n] for n in names]),
                           np.concatenate([[i] * len(self.templates[n]) for i, n in enumerate(names)]))
            self._stack_key = key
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
    start divided by max(extent, min_extent_m), then weighted for the DTW's squared distance."""
    t = np.asarray(t_ns, dtype=np.int64)
    t = (t - t[0]) / 1e9
    x = np.array(poses, dtype=float)
    x[:, :3] -= x[0, :3]
    extent = max(float(np.sqrt(np.max(np.sum(x[:, :3] ** 2, axis=1)))), config.min_extent_m)
    x[:, :3] *= config.root_weight / extent
    x[:, 3:] *= config.posture_weight
    ts = np.linspace(0.0, t[-1], config.n_samples) if t[-1] > 0 else np.zeros(config.n_samples)
    # linear interpolation of every column at once (np.interp per column costs 9x)
    if len(t) > 1:
        hi = np.clip(np.searchsorted(t, ts, side="right"), 1, len(t) - 1)
    else:
        hi = np.zeros(len(ts), int)
    lo = np.maximum(hi - 1, 0)
    span = t[hi] - t[lo]
    w = np.where(span > 0, (ts - t[lo]) / np.where(span > 0, span, 1.0), 0.0)[:, None]
    return x[lo] * (1.0 - w) + x[hi] * w


def dtw_distances(query: np.ndarray, templates: np.ndarray, band: int, method: str = "dtw") -> np.ndarray:
    """(N, D) query against (K, N, D) templates -> (K,) mean squared distance along the best
    warping path. Each query sample i is matched to one template sample j(i), j advancing by
    0, 1 or 2 per step (local speed ratios 0..2) within a Sakoe-Chiba band |i - j| <= band, from
    (0, 0) to (N-1, N-1): one vectorised row per query sample, so about 0.1 ms for 100 templates."""
    if method == "euclidean":
        return np.sum((templates - query[None]) ** 2, axis=(1, 2)) / len(query)
    # |q - t|^2 = |q|^2 + |t|^2 - 2 q.t, the cross term as one (N, D) x (D, K N) product.
    K, N, D = templates.shape
    cross = (query @ templates.reshape(K * N, D).T).reshape(N, K, N).transpose(1, 0, 2)  # (K, i, j)
    cost = np.sum(query**2, axis=1)[None, :, None] + np.sum(templates**2, axis=2)[:, None, :] - 2.0 * cross
    cost[:, _band_mask(N, band)] = np.inf
    # prev[:, 2 + j]: the best path cost ending at template sample j (two inf columns in front)
    prev = np.full((K, N + 2), np.inf)
    prev[:, 2] = cost[:, 0, 0]
    for i in range(1, N):
        step = np.minimum(np.minimum(prev[:, 2:], prev[:, 1:-1]), prev[:, :-2])
        prev[:, 2:] = cost[:, i, :] + step
    return np.maximum(prev[:, N + 1], 0.0) / N


_BAND_MASKS: dict[tuple[int, int], np.ndarray] = {}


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
    names = gestures.names
    stacked = gestures.stacked()
    allt, owner = stacked
    starts = gestures.group_starts()
    eu = dtw_distances(features, allt, config.band, "euclidean")
    per = np.minimum.reduceat(eu, starts)
    if config.method != "euclidean":
        short = np.argsort(per)[:shortlist]
        bounds = np.append(starts, len(allt))
        sel = np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in short])
        d = dtw_distances(features, allt[sel], config.band, config.method)
        per = np.full(len(names), np.inf)
        np.minimum.at(per, owner[sel], d)
    order = np.argsort(per)
    best = int(order[0])
    second = int(order[1]) if len(order) > 1 else best
    thr = gestures.thresholds[names[best]]
    ratio = per[second] / max(per[best], 1e-9) if len(order) > 1 and np.isfinite(per[second]) else 10.0
    # Confidence: half from the distance against the gesture's threshold, half from the margin
    # to the runner-up (a runner-up twice as far or more: full).
    confidence = 0.5 * np.clip(1.0 - per[best] / thr, 0.0, 1.0) + 0.5 * np.clip(ratio - 1.0, 0.0, 1.0)
    name = names[best] if per[best] <= thr else None
    return name, float(per[best]), float(confidence), names[second]


# --- the streaming recogniser --------------------------------------------------------------------


class Recogniser:
    """One pose at a time: `step(t_ns, pose)` -> (PostureState, [GestureEvent])."""

    def __init__(self, hand: HandModel, gestures: GestureSet | None = None,
                 config: RecogniserConfig | None = None, world2gesture: np.ndarray | None = None):
        self.hand = hand
        self.config = config or RecogniserConfig()
        self.gestures = gestures
        self.features = PoseFeatures(hand, self.config)
        self._R = _frame_world2gesture(world2gesture)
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
        self._quiet = 0
        self.last_features: tuple[np.ndarray, float] = (np.zeros(5), 0.0)  # flexion, closeness

    @property
    def moving(self) -> bool:
        """Inside a movement segment."""
        return self._segment is not None

    # posture ---------------------------------------------------------------------------------
    def _update_posture(self, flex: np.ndarray, close: float) -> PostureState:
        c = self.config
        costs = posture_costs(flex, np.asarray(close), c)
        k = int(np.argmin(costs))
        best = POSTURE_NAMES[k] if costs[k] <= c.posture_max_cost else POSTURE_NONE
        best_cost = float(costs[k]) if best != POSTURE_NONE else c.posture_max_cost
        cur_cost = (float(costs[POSTURE_NAMES.index(self.posture)]) if self.posture != POSTURE_NONE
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
        cost = (float(costs[POSTURE_NAMES.index(self.posture)]) if self.posture != POSTURE_NONE
                else best_cost)
        conf = float(np.clip(1.0 - cost / c.posture_max_cost, 0.0, 1.0))
        if self.posture == POSTURE_NONE:
            conf = float(np.clip(1.0 - conf, 0.0, 1.0))
        return PostureState(self.posture, conf, POSTURE_COUNT.get(self.posture, 0), changed)

    # segments --------------------------------------------------------------------------------
    def _activity(self, item, prev) -> float:
        dt = (item[0] - prev[0]) / 1e9
        if dt <= 0:
            return 0.0
        d = item[1] - prev[1]
        speed = math.sqrt(float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])) / dt
        rate = float(np.max(np.abs(d[3:]))) / dt
        c = self.config
        return max(speed / c.on_speed_m_s, rate / c.on_flex_per_s)

    def _finish(self, t_detect_ns: int) -> list[GestureEvent]:
        seg, self._segment, self._quiet = self._segment, None, 0
        c = self.config
        seg = seg[: len(seg) - max(c.rest_frames - 1, 0)] if len(seg) > c.rest_frames + 2 else seg
        self.counters["segments"] += 1
        t = np.array([s[0] for s in seg], dtype=np.int64)
        dur_s = (t[-1] - t[0]) / 1e9
        if dur_s < c.min_segment_s:
            self.counters["too_short"] += 1
            return []
        X = np.array([s[1] for s in seg])
        travel = float(np.sqrt(np.max(np.sum((X[:, :3] - X[0, :3]) ** 2, axis=1))))
        change = float(np.max(X[:, 3:].max(axis=0) - X[:, 3:].min(axis=0)))
        if travel < c.min_motion_m and change < c.min_posture_change:
            self.counters["too_small"] += 1
            return []
        if self.gestures is None:
            return []
        feats = segment_features(t, X, c)
        name, dist, conf, second = classify(feats, self.gestures, c)
        if name is None:
            self.counters["rejected"] += 1
            return []
        self.counters["events"] += 1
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
        flex, close = self.features.fingers(pose[6:])
        self.last_features = (flex, float(close))
        vec = np.empty(9)
        vec[:3] = self._R @ pose[:3]
        vec[3:8] = flex
        vec[8] = close
        item = (int(t_ns), vec)
        state = self._update_posture(flex, float(close))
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
                self._segment, self._quiet = None, 0
            elif self._quiet >= c.rest_frames:
                events = self._finish(item[0])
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
                      max_templates: int = 5, threshold_factor: float = 3.0, min_threshold: float = 0.06,
                      source: str = "") -> GestureSet:
    """Templates from demonstrations {name: [(n_samples, 9) features]}: up to `max_templates`
    per gesture (the medoid, then farthest-first by DTW), threshold = factor x the largest leave-one-out
    nearest-template distance among them (at least `min_threshold`)."""
    gs = GestureSet(source=source, config=asdict(config))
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
