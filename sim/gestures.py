"""Scripted gestures of the simulated glove, with ground-truth labels: a motion source like
`sim.motion.GloveMotion` (`pose(t_ns) -> (..., 26)` root2world), so `SimSource` renders it
(set `source.motion`) and the evaluation scores against its labels.

Two kinds of script, both a deterministic function of a seed:
- `dynamic`: gestures separated by rests (open hand, small drift), each with a random speed
  factor and size factor; built in blocks of every kind once (grab and release as one
  unit: the hand stays a fist in between) so the hand's offset stays within the workspace;
- `postures`: static postures held 1.0-1.6 s with 0.3-0.5 s transitions (frame labels).

Seeds: training 0-999, validation 1000-1999, test 2000-2999 (`SEED_RANGES`); which ones each
figure used: README "Gestures".
Directions are in the world of the sim rig: x right, z up, -y towards the cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_rotvec, rot_x, rot_z
from common.hand_model import N_DOF, HandModel

SEED_RANGES = {"train": range(0, 1000), "validation": range(1000, 2000), "test": range(2000, 3000)}
T0_NS = 1_800_000_000_000_000_000
FACING_YAW_RAD = -np.pi / 2  # the dorsal side faces -y, where the sim rig's cameras are
_UPRIGHT = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _finger(abd, mcp, pip):
    return [abd, mcp, pip, round(pip * 2.0 / 3.0, 4)]


_TOUCH_THUMB = [0.2, 0.1, 0.7, 1.0]  # thumb tip on the index tip of _TOUCH_INDEX (grid search, < 1 mm)
_TOUCH_INDEX = [0.0, 0.85, 0.95, 0.63]
_CURLED = _finger(0.0, 1.35, 1.5)
HAND_POSTURES: dict[str, np.ndarray] = {n: np.asarray(sum(v, []), float) for n, v in {
    "open": ([0.0, 0.0, 0.0, 0.0], _finger(0.05, 0.05, 0.05), _finger(0.0, 0.05, 0.05),
             _finger(-0.05, 0.05, 0.05), _finger(-0.1, 0.05, 0.05)),
    "fist": ([0.1, 0.7, 0.6, 0.8], _finger(0.0, 1.3, 1.5), _CURLED, _CURLED, _finger(0.0, 1.3, 1.45)),
    "point": ([0.1, 0.6, 0.5, 0.7], _finger(0.0, 0.05, 0.05), _CURLED, _CURLED, _finger(0.0, 1.3, 1.45)),
    "two": ([0.1, 0.65, 0.55, 0.75], _finger(0.2, 0.05, 0.05), _finger(-0.1, 0.05, 0.05), _CURLED,
            _finger(0.0, 1.25, 1.45)),
    "three": ([0.1, 0.65, 0.55, 0.75], _finger(0.2, 0.05, 0.05), _finger(0.0, 0.05, 0.05),
              _finger(-0.15, 0.05, 0.05), _finger(0.0, 1.25, 1.45)),
    "four": ([0.1, 0.7, 0.6, 0.8], _finger(0.15, 0.05, 0.05), _finger(0.0, 0.05, 0.05),
             _finger(-0.1, 0.05, 0.05), _finger(-0.2, 0.05, 0.05)),
    "thumbs_up": ([0.6, -0.2, 0.0, 0.0], _finger(0.0, 1.4, 1.5), _finger(0.0, 1.4, 1.5),
                  _finger(0.0, 1.4, 1.5), _finger(0.0, 1.35, 1.45)),
    "pinch": (_TOUCH_THUMB, _TOUCH_INDEX, _finger(0.0, 1.1, 1.3), _finger(0.0, 1.15, 1.3),
              _finger(0.0, 1.1, 1.25)),
    "ok": (_TOUCH_THUMB, _TOUCH_INDEX, _finger(0.0, 0.1, 0.1), _finger(-0.1, 0.1, 0.1),
           _finger(-0.2, 0.1, 0.1)),
    "tap": (_TOUCH_THUMB, _TOUCH_INDEX, _finger(0.0, 0.05, 0.05), _finger(-0.05, 0.05, 0.05),
            _finger(-0.1, 0.05, 0.05)),  # the open hand with thumb and index touching
}.items()}

BUILTIN_KINDS: tuple[str, ...] = (
    "swipe_left", "swipe_right", "swipe_up", "swipe_down", "circle_cw", "circle_ccw", "wave",
    "push", "pull", "grab", "release", "pinch_drag", "tap")
USER_KINDS: tuple[str, ...] = ("check",)  # not built in: the "new gesture from 5 demonstrations"
# Nominal duration (s) and size (m) of each kind; scaled per instance by 1/speed and size.
NOMINAL: dict[str, tuple[float, float]] = {
    "swipe_left": (0.5, 0.2), "swipe_right": (0.5, 0.2), "swipe_up": (0.45, 0.14),
    "swipe_down": (0.45, 0.14), "circle_cw": (1.0, 0.07), "circle_ccw": (1.0, 0.07),
    "wave": (1.1, 0.06), "push": (0.55, 0.14), "pull": (0.55, 0.14), "grab": (0.5, 0.0),
    "release": (0.5, 0.0), "pinch_drag": (1.4, 0.15), "tap": (0.45, 0.0), "check": (0.8, 0.12),
}
SPEED_RANGE = (0.7, 1.4)
HOME_WORLD_M = (0.0, 0.0, -0.03)  # the fingers point up (+z): 3 cm low keeps them in the sim rig's images
SIZE_RANGE = (0.75, 1.3)
REST_S = (0.6, 1.1)
# Offsets from home the hand stays within (else it is repositioned): the sim rig's images
# hold the upright hand there (fingertips 12 px from the top edge at the highest).
WORKSPACE_M = ((-0.14, -0.1, -0.22), (0.14, 0.1, 0.07))
# Repositioning between gestures: this slowly (peak 0.084 m/s: below the recogniser's 0.1 m/s onset).
RETURN_SPEED_M_S = 0.045


def _minjerk(u):
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)


@dataclass(frozen=True)
class Segment:
    kind: str  # a gesture kind, "rest" or "posture:<name>" / "transition"
    t0_ns: int
    t1_ns: int
    start_m: np.ndarray  # root offset at the start
    size: float
    direction: float = 1.0  # pinch_drag: +1 right, -1 left
    posture_a: str = "open"
    posture_b: str = "open"
    end_m: np.ndarray | None = None  # "return": where the slow drift back ends

    @property
    def duration_s(self) -> float:
        return (self.t1_ns - self.t0_ns) / 1e9


def _offset(kind: str, u: np.ndarray, size: float, direction: float) -> np.ndarray:
    """(n,) phase in [0, 1] -> (n, 3) root offset from the segment's start (m)."""
    s = _minjerk(u)
    z = np.zeros_like(u)
    if kind in ("swipe_left", "swipe_right", "swipe_up", "swipe_down", "push", "pull"):
        axis, sign = {"swipe_left": (0, -1), "swipe_right": (0, 1), "swipe_up": (2, 1),
                      "swipe_down": (2, -1), "push": (1, -1), "pull": (1, 1)}[kind]
        out = np.stack([z, z, z], axis=1)
        out[:, axis] = sign * size * s
        return out
    if kind in ("circle_cw", "circle_ccw"):
        # From the top of the circle; clockwise as the cameras see it (they look along +y: x to
        # their left, so clockwise in the x-z plane seen from -y turns from +z towards -x).
        a = 2 * np.pi * s
        sx = -1.0 if kind == "circle_cw" else 1.0
        return np.stack([sx * size * np.sin(a), z, size * (np.cos(a) - 1.0)], axis=1)
    if kind == "wave":
        return np.stack([size * np.sin(4 * np.pi * s) * np.sin(np.pi * u) ** 0.5, z, z], axis=1)
    if kind == "pinch_drag":
        d = _minjerk((u - 0.15) / 0.7)  # pinch closes in the first quarter, opens in the last
        return np.stack([direction * size * d, z, 0.02 * np.sin(np.pi * d)], axis=1)
    if kind == "check":  # a tick: down-right, then up-right twice as far
        a = _minjerk(u / 0.35)
        b = _minjerk((u - 0.25) / 0.75)  # starts before the first stroke ends: one movement
        return np.stack([size * (0.35 * a + 0.9 * b), z, size * (-0.45 * a + 1.1 * b)], axis=1)
    return np.stack([z, z, z], axis=1)


def _fingers(kind: str, u: np.ndarray, seg: Segment) -> np.ndarray:
    """(n,) phase -> (n, 20) finger angles."""
    P = HAND_POSTURES
    if kind == "grab":
        w = _minjerk(u)[:, None]
        return P["open"] + (P["fist"] - P["open"]) * w
    if kind == "release":
        w = _minjerk(u)[:, None]
        return P["fist"] + (P["open"] - P["fist"]) * w
    if kind == "pinch_drag":
        w = (_minjerk(u / 0.25) - _minjerk((u - 0.75) / 0.25))[:, None]
        return P["open"] + (P["pinch"] - P["open"]) * w
    if kind == "tap":
        w = (_minjerk(u / 0.45) - _minjerk((u - 0.55) / 0.45))[:, None]
        return P["open"] + (P["tap"] - P["open"]) * w
    if kind == "transition":
        w = _minjerk(u)[:, None]
        return P[seg.posture_a] + (P[seg.posture_b] - P[seg.posture_a]) * w
    if kind.startswith("posture:"):
        return np.broadcast_to(P[kind.split(":", 1)[1]], (len(u), 20)).copy()
    return np.broadcast_to(P[seg.posture_a], (len(u), 20)).copy()  # rest, trajectories


class GestureScript:
    """A scripted sequence: `segments` (the timeline), `labels` (gesture instances) and
    `pose(t_ns)`. The hand rests at `home_world_m` plus the gestures' net offsets."""

    def __init__(self, hand: HandModel, seed: int, kinds: tuple[str, ...] = BUILTIN_KINDS,
                 n_instances: int = 50, mode: str = "dynamic", t0_ns: int = T0_NS,
                 home_world_m=HOME_WORLD_M, rest_s: tuple[float, float] = REST_S):
        if mode not in ("dynamic", "postures"):
            raise ValueError(f"mode {mode!r}: expected dynamic or postures")
        unknown = [k for k in kinds if k not in NOMINAL]
        if unknown:
            raise ValueError(f"unknown gesture kinds {unknown}; known: {', '.join(NOMINAL)}")
        self.hand, self.seed, self.mode = hand, int(seed), mode
        self.home = np.asarray(home_world_m, float)
        self.rest_s = tuple(rest_s)
        self._rng = np.random.default_rng([self.seed, 0x6E57])
        lim = hand.limits_rad.reshape(20, 2)
        self._lim = lim
        self.segments: list[Segment] = []
        t = int(t0_ns)
        self.t0_ns = t
        if mode == "dynamic":
            self._build_dynamic(tuple(kinds), int(n_instances), t)
        else:
            self._build_postures(int(n_instances), t)
        self._starts = np.array([s.t0_ns for s in self.segments], dtype=np.int64)
        self._phase = self._rng.uniform(0, 2 * np.pi, 6)

    @property
    def t_end_ns(self) -> int:
        return self.segments[-1].t1_ns

    def _add(self, kind, t, dur_s, start, size=0.0, direction=1.0, a="open", b="open") -> int:
        t1 = t + int(round(dur_s * 1e9))
        self.segments.append(Segment(kind, t, t1, np.array(start, float), size, direction, a, b))
        return t1

    def _net(self, kind: str, size: float, direction: float) -> np.ndarray:
        return _offset(kind, np.array([1.0]), size, direction)[0]

    def _start(self, kind: str, size: float, direction: float, pos: np.ndarray) -> np.ndarray:
        """Where a gesture starts: where the hand is if the whole gesture stays in WORKSPACE_M,
        else centred on the home position (release: always where the grab left the fist)."""
        path = _offset(kind, np.linspace(0.0, 1.0, 21), size, direction)
        lo, hi = np.asarray(WORKSPACE_M[0]), np.asarray(WORKSPACE_M[1])
        if kind == "release" or (np.all(pos + path >= lo) and np.all(pos + path <= hi)):
            return pos
        return -(path.min(axis=0) + path.max(axis=0)) / 2

    def _build_dynamic(self, kinds: tuple[str, ...], n: int, t: int) -> None:
        """Blocks of every kind once, in the order (of 50 random ones) that needs the least
        repositioning: each gesture is centred on the home position, and the hand drifts slowly
        (RETURN_SPEED_M_S, below the recogniser's onset) from one's end to the next's start."""
        rng = self._rng
        pos = np.zeros(3)
        t = self._add("rest", t, 1.0, pos)
        singles = [(k,) for k in kinds if k not in ("grab", "release")]
        if "grab" in kinds and "release" in kinds:
            singles.append(("grab", "release"))
        else:
            singles += [(k,) for k in kinds if k in ("grab", "release")]
        count = 0
        while count < n:
            best = None
            for _ in range(50):
                order = [singles[i] for i in rng.permutation(len(singles))]
                plan = [(k, NOMINAL[k][1] * rng.uniform(*SIZE_RANGE), float(rng.choice([-1.0, 1.0])))
                        for unit in order for k in unit]
                p, cost = pos.copy(), 0.0
                for k, sz, d in plan:
                    net = self._net(k, sz, d)
                    start = self._start(k, sz, d, p)
                    cost += float(np.linalg.norm(start - p))
                    p = start + net
                if best is None or cost < best[0]:
                    best = (cost, plan)
            for k, sz, d in best[1]:
                if count >= n:
                    break
                net = self._net(k, sz, d)
                hold = "fist" if k == "release" else "open"
                start = self._start(k, sz, d, pos)
                dist = float(np.linalg.norm(start - pos))
                if dist > 1e-4:
                    t1 = t + int(round(max(dist / RETURN_SPEED_M_S, 0.1) * 1e9))
                    self.segments.append(Segment("return", t, t1, pos.copy(), 0.0, 1.0, hold, hold,
                                                 start.copy()))
                    t = self._add("rest", t1, 0.25, start, a=hold, b=hold)
                pos = start
                speed = rng.uniform(*SPEED_RANGE)
                t = self._add(k, t, NOMINAL[k][0] / speed, pos, sz, d, a=hold,
                              b="fist" if k == "grab" else "open")
                pos = pos + net
                after = "fist" if k == "grab" else "open"
                t = self._add("rest", t, rng.uniform(*self.rest_s), pos, a=after, b=after)
                count += 1

    def _build_postures(self, n: int, t: int) -> None:
        rng = self._rng
        names = [p for p in HAND_POSTURES if p != "tap"]
        cur = "open"
        t = self._add("posture:open", t, 1.0, np.zeros(3), a="open", b="open")
        for _ in range(n):
            nxt = str(rng.choice([p for p in names if p != cur]))
            t = self._add("transition", t, rng.uniform(0.3, 0.5), np.zeros(3), a=cur, b=nxt)
            t = self._add(f"posture:{nxt}", t, rng.uniform(1.0, 1.6), np.zeros(3), a=nxt, b=nxt)
            cur = nxt

    @property
    def labels(self) -> list[tuple[str, int, int]]:
        """Gesture instances [(kind, t_start_ns, t_end_ns)] (dynamic scripts)."""
        return [(s.kind, s.t0_ns, s.t1_ns) for s in self.segments if s.kind in NOMINAL]

    def posture_labels(self, t_ns: np.ndarray, margin_ns: int = 100_000_000) -> np.ndarray:
        """(N,) true static posture at each instant, "" within `margin_ns` of a transition."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        out = np.full(t_ns.shape, "", dtype=object)
        for s in self.segments:
            if s.kind.startswith("posture:"):
                sel = (t_ns >= s.t0_ns + margin_ns) & (t_ns < s.t1_ns - margin_ns)
                if s is self.segments[0]:
                    sel = (t_ns >= s.t0_ns) & (t_ns < s.t1_ns - margin_ns)
                out[sel] = s.kind.split(":", 1)[1]
        return out

    def pose(self, t_ns) -> np.ndarray:
        """(...) integer ns -> (..., 26) poses, root2world."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        flat = t_ns.reshape(-1)
        idx = np.clip(np.searchsorted(self._starts, flat, side="right") - 1, 0, len(self.segments) - 1)
        offset = np.zeros((len(flat), 3))
        fingers = np.zeros((len(flat), 20))
        for k in np.unique(idx):
            seg = self.segments[int(k)]
            sel = idx == k
            u = (flat[sel] - seg.t0_ns) / max(seg.t1_ns - seg.t0_ns, 1)
            if seg.end_m is not None:
                offset[sel] = seg.start_m + (seg.end_m - seg.start_m) * _minjerk(u)[:, None]
            else:
                offset[sel] = seg.start_m + _offset(seg.kind, u, seg.size, seg.direction)
            fingers[sel] = _fingers(seg.kind, u, seg)
        t_s = (flat - self.t0_ns) / 1e9
        ph = self._phase
        drift = 0.003 * np.stack([np.sin(2 * np.pi * 0.21 * t_s + ph[0]),
                                  np.sin(2 * np.pi * 0.17 * t_s + ph[1]),
                                  np.sin(2 * np.pi * 0.13 * t_s + ph[2])], axis=1)  # 3 mm: a hand at rest
        fingers = fingers + 0.02 * np.sin(2 * np.pi * 0.3 * t_s[:, None] + np.arange(20) * 0.7)
        fingers = np.clip(fingers, self._lim[:, 0], self._lim[:, 1])
        yaw = FACING_YAW_RAD + 0.15 * np.sin(2 * np.pi * 0.07 * t_s + ph[3])
        roll = 0.1 * np.sin(2 * np.pi * 0.09 * t_s + ph[4])
        R = rot_z(yaw) @ rot_x(roll) @ _UPRIGHT
        out = np.zeros((len(flat), N_DOF))
        out[:, 0:3] = self.home + offset + drift
        out[:, 3:6] = matrix_to_rotvec(R)
        out[:, 6:] = fingers
        return out.reshape(t_ns.shape + (N_DOF,))


def frame_times_ns(script: GestureScript, fps: float = 30.0) -> np.ndarray:
    """Capture instants over the whole script at `fps`."""
    period_ns = int(round(1e9 / fps))
    return np.arange(script.t0_ns, script.t_end_ns, period_ns, dtype=np.int64)
