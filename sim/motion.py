"""The simulated glove's motion: a deterministic function of (seed, time).

It plays the CyberGlove's role (the reference posture stream, paper III-A-5): a library of
named postures with smooth transitions, while the root moves and turns in front of the
cameras. Several processes on several machines evaluate it at the same `t_capture_ns` and
get the same hand, so their renderings agree without any communication.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_rotvec, rot_x, rot_y, rot_z, rotvec_to_matrix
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


# ----------------------------------------------------------------------------- two hands

TWO_HAND_MOTIONS = ("independent", "clap", "crossing", "grasp")
# World mirror of the two-hand motions: the plane x = 0 (the sim rig looks along +y, so the
# user's right hand is on +x, the left on -x).
MIRROR_WORLD_X = np.diag([-1.0, 1.0, 1.0])
_M_ROOT = np.diag([1.0, -1.0, 1.0])  # common.hand_model.MIRROR_Y's rotation block


def mirror_pose_world(pose: np.ndarray) -> np.ndarray:
    """(..., 26) pose of a right hand -> the left hand's pose (in the left hand's own
    convention, docs/hand-model.md) whose every point is the right hand's mirrored through the
    world plane x = 0: root2world_left = W @ root2world_right @ M (a proper rotation), t' = W t,
    the same joint angles."""
    pose = np.asarray(pose, dtype=float)
    out = pose.copy()
    R = rotvec_to_matrix(pose[..., 3:6])
    out[..., 0:3] = pose[..., 0:3] @ MIRROR_WORLD_X
    out[..., 3:6] = matrix_to_rotvec(MIRROR_WORLD_X @ R @ _M_ROOT)
    return out


def _upright(dorsal_yaw_rad) -> np.ndarray:
    """(..., 3, 3) root2world of an upright right hand (fingers up the world z) whose dorsal
    side faces the horizontal direction at `dorsal_yaw_rad` (0 = +x)."""
    upright = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # dorsal +x
    return rot_z(dorsal_yaw_rad) @ upright


def _blend(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * np.asarray(w)[..., None]


@dataclass(frozen=True)
class TwoHandConfig:
    """Geometry and timing of the two-hand motions (units in the names)."""

    centre_world_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    separation_m: float = 0.22  # "independent": between the two roots (x)
    clap_period_s: float = 1.6  # one close-and-open
    clap_open_m: float = 0.16  # widest gap between the palms' little-finger edges
    clap_dorsal_yaw_rad: float = 0.7  # each palm turned this far towards the cameras (a V clap)
    cross_period_s: float = 4.0  # right hand from +x to -x and back
    cross_amplitude_m: float = 0.14
    cross_depth_m: float = 0.05  # the right hand this far nearer the cameras (-y), the left farther
    grasp_period_s: float = 3.0  # grasp and release
    sway_m: float = 0.02  # slow common sway of the pair (clap, grasp)
    turn_rad: float = 0.25  # slow common turn of the pair about the world z (clap, grasp)


class TwoHandMotion:
    """Reference poses of a right and a left glove moving together: `poses(t_ns) -> (..., 2, 26)`
    ([0] the right hand, [1] the left; each root2world in its own hand's convention).

    kinds (TWO_HAND_MOTIONS), each deterministic in (seed, time):
    - "independent": two library motions (GloveMotion with seeds derived from `seed`), the
      left one mirrored through the world plane x = 0, roots `separation_m` apart;
    - "clap": the palms facing each other (opened by `clap_dorsal_yaw_rad` towards the cameras,
      so each sim camera sees one dorsal marker nearly face-on) close until their little-finger
      edges meet and open again; fingers open to relaxed; the open thumbs cross in front of the
      palms (they pass through each other: the renderer draws solids, no collision);
    - "crossing": the hands pass each other in front of the cameras, the right hand nearer, so
      each hides the other in turn; postures from two library motions;
    - "grasp": the left hand held out flat towards +x, the right hand in front of its fingers,
      pointing down, closing around the left's fingers and releasing.
    The pair sways and turns slowly ("clap", "grasp"); the left hand's motion is the mirror of a
    right-hand motion plus offsets.
    """

    def __init__(self, right: HandModel, left: HandModel, seed: int = 0, kind: str = "independent",
                 config: TwoHandConfig | None = None):
        if kind not in TWO_HAND_MOTIONS:
            raise ValueError(f"kind: expected one of {', '.join(TWO_HAND_MOTIONS)}, got {kind!r}")
        if right.side != "right" or left.side != "left":
            raise ValueError(f"TwoHandMotion: expected a right and a left hand, got {right.side!r} and "
                             f"{left.side!r}")
        self.hands = (right, left)
        self.seed, self.kind = int(seed), kind
        self.config = config or TwoHandConfig()
        cfg = self.config
        self._single = (GloveMotion(right, seed=self.seed * 2 + 1,
                                    config=MotionConfig(sway_m=(0.04, 0.03, 0.04), turn_rad=0.6)),
                        GloveMotion(left, seed=self.seed * 2 + 2,
                                    config=MotionConfig(sway_m=(0.04, 0.03, 0.04), turn_rad=0.6)))
        self._phases = np.random.default_rng([self.seed, 0x2A4D]).uniform(0, 2 * np.pi, 6)
        self._centre = np.asarray(cfg.centre_world_m, float)

    def _pair2world(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg, ph = self.config, self._phases
        yaw = cfg.turn_rad * np.sin(2 * np.pi * 0.09 * t_s + ph[0])
        sway = cfg.sway_m * np.stack([np.sin(2 * np.pi * f * t_s + p)
                                      for f, p in ((0.11, ph[1]), (0.07, ph[2]), (0.13, ph[3]))], -1)
        return rot_z(yaw), self._centre + sway

    def _fingers(self, t_s: np.ndarray, a: str, b: str, period_s: float, phase: float) -> np.ndarray:
        """(..., 20) a smooth swing between library postures a and b."""
        w = 0.5 - 0.5 * np.cos(2 * np.pi * t_s / period_s + phase)
        return _blend(POSTURES[a], POSTURES[b], w)

    def _right_and_left(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Right-hand-convention poses (..., 26) of both hands in the pair frame before the
        left one is mirrored (the left one as the right hand it mirrors), and the pair sway."""
        cfg = self.config
        t_s = np.asarray(t_ns, dtype=np.int64) / 1e9
        r = np.zeros(t_s.shape + (N_DOF,))
        m = np.zeros(t_s.shape + (N_DOF,))
        right, left = self.hands
        if self.kind in ("independent", "crossing"):
            r = self._single[0].pose(t_ns)
            m = self._single[1].pose(t_ns)  # a right-hand motion, mirrored below
            if self.kind == "independent":
                r[..., 0] += cfg.separation_m / 2
                m[..., 0] += cfg.separation_m / 2
            else:
                x = cfg.cross_amplitude_m * np.cos(2 * np.pi * t_s / cfg.cross_period_s + self._phases[4])
                r[..., 0] += x
                m[..., 0] += x  # mirrored below: the left hand at -x
                r[..., 1] -= cfg.cross_depth_m
                m[..., 1] += cfg.cross_depth_m
            return r, m
        if self.kind == "clap":
            phi = cfg.clap_dorsal_yaw_rad
            gap = cfg.clap_open_m * (0.5 - 0.5 * np.cos(2 * np.pi * t_s / cfg.clap_period_s))
            # right hand: dorsal towards +x turned by phi towards the cameras (-y)
            R = _upright(-phi)
            lo, hi = right.palm_box_root
            edge_root = np.array([0.5 * (lo[0] + hi[0]), lo[1], lo[2]])  # little-finger edge, palmar
            x0 = -float((R @ edge_root)[0])  # root x that puts that edge on the plane x = 0
            fingers = self._fingers(t_s, "open", "relaxed", 2.9 * cfg.clap_period_s, self._phases[5])
            for out in (r, m):
                out[..., 0] = x0 + gap / 2
                out[..., 2] = -0.09  # the palms' centre near the workspace centre
                out[..., 3:6] = matrix_to_rotvec(R)
                out[..., 6:] = fingers
            return r, m
        # grasp: the left hand (as a right hand mirrored: built here in world terms, then
        # un-mirrored) flat towards +x, dorsal towards the cameras; the right hand in front.
        wl = 0.5 - 0.5 * np.cos(2 * np.pi * t_s / cfg.grasp_period_s)  # 0 released .. 1 closed
        # left root2world: x -> +x world, z (dorsal) -> -y world, y = z x x -> +z world
        R_left = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        t_left = np.array([-0.12, 0.0, -0.01])
        left_pose = np.zeros(t_s.shape + (N_DOF,))
        left_pose[..., 0:3] = t_left
        left_pose[..., 3:6] = matrix_to_rotvec(R_left)
        left_pose[..., 6:] = _blend(POSTURES["open"], POSTURES["relaxed"], np.full(t_s.shape, 0.25))
        m = mirror_pose_world(left_pose)  # the right-hand pose it mirrors (mirroring is an involution)
        # right root2world: fingers (x) down -z, dorsal (z) towards the cameras -y, y = z x x = +x
        R_right = np.array([[0.0, 1.0, 0], [0, 0, -1.0], [-1.0, 0, 0]])
        grip_x = t_left[0] + 0.115  # over the left's proximal phalanges
        palm_half = 0.5 * right.palm_thickness_m
        finger_r = float(left.link_radii_m[1:3, 0].max())
        r[..., 0] = grip_x
        r[..., 1] = t_left[1] - palm_half - finger_r - 0.004  # the palm just in front of the fingers
        r[..., 2] = t_left[2] + 0.072 + 0.01 * (1 - wl)  # the MCPs level with them, a little higher open
        r[..., 3:6] = matrix_to_rotvec(R_right)
        r[..., 6:] = _blend(POSTURES["relaxed"], POSTURES["grasp"], wl)
        return r, m

    def poses(self, t_ns) -> np.ndarray:
        """(...) integer ns -> (..., 2, 26): the right hand's and the left hand's poses."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        r, m = self._right_and_left(t_ns)
        left = mirror_pose_world(m)
        out = np.stack([r, left], axis=-2)
        if self.kind in ("clap", "grasp"):  # the pair's slow common sway and turn
            R_pw, t_pw = self._pair2world(t_ns / 1e9)
            R = rotvec_to_matrix(out[..., 3:6])
            out[..., 3:6] = matrix_to_rotvec(R_pw[..., None, :, :] @ R)
            out[..., 0:3] = np.einsum("...ij,...hj->...hi", R_pw, out[..., 0:3]) + t_pw[..., None, :]
        return out

    def pose(self, t_ns, hand_index: int) -> np.ndarray:
        """(...) ns -> (..., 26) poses of hand `hand_index` (0 right, 1 left)."""
        return self.poses(t_ns)[..., hand_index, :]
