"""The simulated glove's motion: a deterministic function of (seed, time).

It plays the CyberGlove's role (the reference posture stream, paper III-A-5): a library of
named postures with smooth transitions, while the root moves and turns in front of the
cameras. Several processes on several machines evaluate it at the same `t_capture_ns` and
get the same hand, so their renderings agree without any communication.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_rotvec, rot_x, rot_y, rot_z
from common.hand_model import N_DOF, HandModel

# Finger angles (rad) in pose order: thumb cmc_abd, cmc_flex, mcp, ip; then per finger
# mcp_abd, mcp_flex, pip, dip (dip = 2/3 pip: the natural coupling, perturbed in time below).


def _finger(abd, mcp, pip):
    return [abd, mcp, pip, round(pip * 2.0 / 3.0, 4)]


POSTURES: dict[str, np.ndarray] = {
    name: np.asarray(thumb + index + middle + ring + little, dtype=float)
    for name, (thumb, index, middle, ring, little) in {
        "open": ([0.0, 0.0, 0.0, 0.0], _finger(0.0, 0.0, 0.0), _finger(0.0, 0.0, 0.0),
                 _finger(0.0, 0.0, 0.0), _finger(0.0, 0.0, 0.0)),
        "spread": ([0.5, -0.1, 0.0, 0.0], _finger(0.25, 0.05, 0.1), _finger(0.05, 0.05, 0.1),
                   _finger(-0.2, 0.05, 0.1), _finger(-0.3, 0.05, 0.1)),
        "relaxed": ([0.2, 0.2, 0.2, 0.3], _finger(0.05, 0.3, 0.4), _finger(0.0, 0.35, 0.45),
                    _finger(-0.05, 0.4, 0.5), _finger(-0.1, 0.45, 0.55)),
        "fist": ([0.1, 0.7, 0.6, 0.8], _finger(0.0, 1.3, 1.5), _finger(0.0, 1.35, 1.5),
                 _finger(0.0, 1.35, 1.5), _finger(0.0, 1.3, 1.45)),
        "point": ([0.1, 0.6, 0.5, 0.7], _finger(0.0, 0.05, 0.05), _finger(0.0, 1.3, 1.5),
                  _finger(0.0, 1.35, 1.5), _finger(0.0, 1.3, 1.45)),
        "pinch": ([0.45, 0.55, 0.35, 0.45], _finger(0.05, 0.75, 0.7), _finger(0.0, 0.2, 0.2),
                  _finger(-0.05, 0.2, 0.2), _finger(-0.1, 0.2, 0.2)),
        "ok": ([0.4, 0.6, 0.4, 0.6], _finger(0.0, 0.8, 0.95), _finger(0.0, 0.1, 0.1),
               _finger(-0.1, 0.1, 0.1), _finger(-0.2, 0.1, 0.1)),
        "victory": ([0.1, 0.65, 0.55, 0.75], _finger(0.2, 0.05, 0.05), _finger(-0.1, 0.05, 0.05),
                    _finger(0.0, 1.3, 1.5), _finger(0.0, 1.25, 1.45)),
        "thumbs_up": ([0.6, -0.2, 0.0, 0.0], _finger(0.0, 1.4, 1.5), _finger(0.0, 1.4, 1.5),
                      _finger(0.0, 1.4, 1.5), _finger(0.0, 1.35, 1.45)),
        "grasp": ([0.5, 0.4, 0.3, 0.4], _finger(0.05, 0.6, 0.8), _finger(0.0, 0.65, 0.85),
                  _finger(-0.05, 0.65, 0.85), _finger(-0.1, 0.6, 0.8)),
        "claw": ([0.3, 0.3, 0.5, 0.8], _finger(0.1, 0.2, 1.2), _finger(0.0, 0.2, 1.25),
                 _finger(-0.1, 0.2, 1.25), _finger(-0.2, 0.2, 1.2)),
        "call": ([0.7, -0.1, 0.0, 0.0], _finger(0.0, 1.3, 1.5), _finger(0.0, 1.35, 1.5),
                 _finger(0.0, 1.35, 1.5), _finger(-0.3, 0.0, 0.0)),
    }.items()
}


@dataclass(frozen=True)
class MotionConfig:
    """Timing and range of the simulated motion (units in the names)."""

    hold_s: float = 0.8  # time at each library posture
    transition_s: float = 0.7  # smooth (cosine) transition to the next one
    centre_world_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sway_m: tuple[float, float, float] = (0.06, 0.04, 0.05)  # amplitude per axis
    turn_rad: float = 1.05  # about the vertical axis, about +-60 deg
    tilt_rad: float = 0.35  # forward/back and sideways tilt
    facing_yaw_rad: float = -np.pi / 2  # dorsal side faces -y world, where the sim rig's cameras are
    coupling_noise_rad: float = 0.03  # slow deviation of DIP from the 2/3 PIP coupling
    speed: float = 1.0  # factor on the root's sway / turn / tilt frequencies (faster turns)


class GloveMotion:
    """Reference posture of the simulated glove at any time: `pose(t_ns) -> (26,)` root2world."""

    def __init__(self, hand: HandModel, seed: int = 0, config: MotionConfig | None = None):
        self.hand = hand
        self.seed = int(seed)
        self.config = config or MotionConfig()
        self._names = tuple(POSTURES)
        self._library = np.clip(np.stack([POSTURES[n] for n in self._names]).reshape(-1, 5, 4),
                                hand.limits_rad[..., 0], hand.limits_rad[..., 1]).reshape(-1, 20)
        phase_rng = np.random.default_rng([self.seed, 7919])
        self._phases = phase_rng.uniform(0, 2 * np.pi, size=8)
        self._freqs_hz = np.array([0.13, 0.17, 0.11, 0.07, 0.09, 0.05, 0.23, 0.19])

    @property
    def posture_names(self) -> tuple[str, ...]:
        return self._names

    def _segment_posture(self, k: np.ndarray) -> np.ndarray:
        """Library index of segment k: the library in a seeded order, re-shuffled every cycle,
        never the same posture twice in a row; stateless, so equal on every machine."""
        k = np.asarray(k, dtype=np.int64)
        n = len(self._names)
        cycles = np.floor_divide(k, n)
        out = np.empty_like(k)
        for c in np.unique(cycles):  # a handful of cycles per call, never per frame
            order = self._cycle_order(int(c))
            sel = cycles == c
            out[sel] = order[k[sel] - c * n]
        return out

    def _cycle_order(self, cycle: int) -> np.ndarray:
        order = np.random.default_rng([self.seed, cycle & 0x7FFFFFFF, 31]).permutation(len(self._names))
        prev_last = np.random.default_rng([self.seed, (cycle - 1) & 0x7FFFFFFF, 31]).permutation(
            len(self._names))[-1]
        if order[0] == prev_last:
            # Swap the first two (not a roll): the cycle's last posture stays the unmodified
            # permutation's last, which is what the next cycle compares against.
            order[[0, 1]] = order[[1, 0]]
        return order

    def posture_name(self, t_ns: int) -> str:
        period_s = self.config.hold_s + self.config.transition_s
        k = int(np.floor(t_ns / 1e9 / period_s))
        return self._names[int(self._segment_posture(np.array([k]))[0])]

    def finger_angles(self, t_ns: np.ndarray) -> np.ndarray:
        """(...) integer ns -> (..., 20) finger angles (rad)."""
        cfg = self.config
        t_s = np.asarray(t_ns, dtype=np.int64) / 1e9
        period_s = cfg.hold_s + cfg.transition_s
        k = np.floor(t_s / period_s).astype(np.int64)
        frac_s = t_s - k * period_s
        a = self._library[self._segment_posture(k)]
        b = self._library[self._segment_posture(k + 1)]
        blend = np.clip((frac_s - cfg.hold_s) / cfg.transition_s, 0.0, 1.0)
        blend = 0.5 - 0.5 * np.cos(np.pi * blend)
        angles = a + (b - a) * blend[..., None]
        # Slow deviation from the exact coupling on every DIP (a real hand is not exact).
        dip = np.arange(4) * 4 + 4 + 3  # indices of index..little DIP in the 20-vector
        wobble = cfg.coupling_noise_rad * np.sin(2 * np.pi * 0.31 * t_s[..., None] + np.arange(4) * 1.3)
        angles[..., dip] += wobble
        lim = self.hand.limits_rad.reshape(20, 2)
        return np.clip(angles, lim[:, 0], lim[:, 1])

    def root2world(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(...) ns -> rotation (..., 3, 3) and translation (..., 3) of the hand root in the world."""
        cfg = self.config
        t_s = np.asarray(t_ns, dtype=np.int64) / 1e9
        w = 2 * np.pi * self._freqs_hz * cfg.speed
        s = np.sin(w * t_s[..., None] + self._phases)  # (..., 8)
        t_world = np.asarray(cfg.centre_world_m) + np.asarray(cfg.sway_m) * s[..., 0:3]
        yaw = cfg.facing_yaw_rad + cfg.turn_rad * s[..., 3]
        pitch = cfg.tilt_rad * s[..., 4]
        roll = cfg.tilt_rad * s[..., 5]
        # Upright hand: root +x (fingers) up the world z, root +z (dorsal) horizontal at `yaw`.
        upright = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
        R = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll) @ upright
        return R, t_world

    def pose(self, t_ns) -> np.ndarray:
        """(...) integer ns -> (..., 26) reference poses, root2world."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        R, t = self.root2world(t_ns)
        out = np.zeros(t_ns.shape + (N_DOF,))
        out[..., 0:3] = t
        out[..., 3:6] = matrix_to_rotvec(R)
        out[..., 6:] = self.finger_angles(t_ns)
        return out


def frame_time_ns(now_ns: int, fps: float) -> int:
    """The capture instant of the frame slot containing `now_ns`: wall-clock slots of 1/fps,
    so agents started separately stamp the same instant identically."""
    period_ns = int(round(1e9 / fps))
    return (int(now_ns) // period_ns) * period_ns


def segment_start_ns(motion: GloveMotion, posture: str, after_ns: int) -> int:
    """Start of the first hold of `posture` at or after `after_ns` (so a sequence can begin
    from the paper's start posture, the open hand)."""
    cfg = motion.config
    period_ns = int(round((cfg.hold_s + cfg.transition_s) * 1e9))
    k0 = -(-int(after_ns) // period_ns)
    ks = np.arange(k0, k0 + 50 * len(motion.posture_names))
    hit = np.nonzero(motion._segment_posture(ks) == motion.posture_names.index(posture))[0]
    if len(hit) == 0:
        raise ValueError(f"posture {posture!r} does not occur")
    return int(ks[hit[0]] * period_ns)
