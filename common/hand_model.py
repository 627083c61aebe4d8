"""The 26-DOF hand model (paper III-A-1, Fig. 4): joint order, link lengths, limits, markers.

Pose vector layout (26,), see docs/hand-model.md:
  0..2   root translation in the parent frame (m)
  3..5   root rotation vector of root2parent (rad)
  6..9   thumb: cmc_abd, cmc_flex, mcp, ip
  10..25 index, middle, ring, little: mcp_abd, mcp_flex, pip, dip

A left hand (`side = "left"`) is built from parameters written as for a right hand, mirrored
through the root frame's x-z plane (MIRROR_Y): the same joint angles give the mirrored posture.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from common.config import ConfigError, Fields, load_toml
from common.geometry import make_transform, rot_x, rot_y, rot_z, rotvec_to_matrix
from common.keys import id_problem

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
THUMB_JOINTS: tuple[str, ...] = ("cmc_abd", "cmc_flex", "mcp", "ip")
FINGER_JOINTS: tuple[str, ...] = ("mcp_abd", "mcp_flex", "pip", "dip")
ROOT_DOF: tuple[str, ...] = ("root_tx_m", "root_ty_m", "root_tz_m", "root_rx_rad", "root_ry_rad",
                             "root_rz_rad")
N_DOF = 26
N_FINGERS = 5
DOF_PER_FINGER = 4
FINGER_DOF_OFFSET = 6
SIDES: tuple[str, ...] = ("right", "left")
# Mirror through the root frame's x-z plane: a left hand's base2root = MIRROR_Y @ right's
# (improper rotation blocks, used only as column axes and transposes), its marker2root
# = MIRROR_Y @ right's @ MIRROR_Y (proper: a printed marker is not mirrored).
MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])
_SHIPPED_HAND_FILES = {"right": "default_hand.toml", "left": "default_left_hand.toml"}


def joint_names(finger: str) -> tuple[str, ...]:
    return THUMB_JOINTS if finger == "thumb" else FINGER_JOINTS


JOINT_DOF_NAMES: tuple[str, ...] = tuple(
    f"{f}_{j}" for f in FINGERS for j in joint_names(f)
)
DOF_NAMES: tuple[str, ...] = ROOT_DOF + JOINT_DOF_NAMES


def finger_slice(finger_index: int) -> slice:
    """Slice of one finger's 4 DOF in the 26-vector."""
    start = FINGER_DOF_OFFSET + DOF_PER_FINGER * finger_index
    return slice(start, start + DOF_PER_FINGER)


@dataclass(frozen=True)
class PalmMarker:
    marker_id: int
    face: str
    side_m: float
    marker2root: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class HandModel:
    """Immutable hand geometry. Per-finger arrays are stacked in FINGERS order."""

    name: str
    side: str
    hand_length_m: float
    dip_over_pip: float
    ring_fraction: float
    palm_width_m: float
    palm_thickness_m: float
    palm_length_m: float
    base2root: np.ndarray  # (5, 4, 4) finger rest frame at the MCP / CMC joint
    link_lengths_m: np.ndarray  # (5, 3)
    link_radii_m: np.ndarray  # (5, 3)
    limits_rad: np.ndarray  # (5, 4, 2) low, high per joint
    ring_colors_rgb: np.ndarray  # (5, 3) uint8
    palm_markers: dict[int, PalmMarker] = field(default_factory=dict)
    source_path: str = ""
    hand_id: str = ""  # the hand's id in a rig (common.keys.id_problem); "" = the side

    def __post_init__(self):
        if self.side not in SIDES:
            raise ValueError(f"HandModel.side: expected one of {SIDES}, got {self.side!r}")
        if not self.hand_id:
            object.__setattr__(self, "hand_id", self.side)

    @property
    def is_left(self) -> bool:
        return self.side == "left"

    @property
    def handedness(self) -> float:
        """+1 for a right hand, -1 for a left one: the sign of root y towards the thumb."""
        return -1.0 if self.is_left else 1.0

    @property
    def finger_lengths_m(self) -> np.ndarray:
        """Total link length per finger, (5,)."""
        return self.link_lengths_m.sum(axis=1)

    @property
    def ring_offsets_m(self) -> np.ndarray:
        """Ring marker distance from the DIP (IP) joint along the distal link, (5,)."""
        return self.ring_fraction * self.link_lengths_m[:, 2]

    @property
    def palm_box_root(self) -> tuple[np.ndarray, np.ndarray]:
        """Palm box in the root frame, (lo (3,), hi (3,)): x from the wrist (0) to the palm
        length, y centred on the four MCP bases, z within +- half the thickness."""
        base_y = self.base2root[1:, 1, 3]
        yc = 0.5 * (float(base_y.min()) + float(base_y.max()))
        lo = np.array([0.0, yc - self.palm_width_m / 2, -self.palm_thickness_m / 2])
        hi = np.array([self.palm_length_m, yc + self.palm_width_m / 2, self.palm_thickness_m / 2])
        return lo, hi

    @property
    def dof_limits_rad(self) -> np.ndarray:
        """(20, 2) limits of the finger DOF in pose-vector order."""
        return self.limits_rad.reshape(20, 2)

    @property
    def dof_range_rad(self) -> np.ndarray:
        """(20,) dynamic range of each finger DOF, for normalised errors (paper Fig. 8)."""
        lim = self.dof_limits_rad
        return lim[:, 1] - lim[:, 0]

    def clip_fingers(self, finger_angles: np.ndarray) -> np.ndarray:
        """Clip (..., 5, 4) finger angles to the joint limits."""
        return np.clip(finger_angles, self.limits_rad[..., 0], self.limits_rad[..., 1])

    def within_limits(self, finger_angles: np.ndarray, tol_rad: float = 1e-9) -> np.ndarray:
        """(..., 5, 4) -> (..., 5) bool: every joint of the finger inside its limits."""
        lo, hi = self.limits_rad[..., 0], self.limits_rad[..., 1]
        return np.all((finger_angles >= lo - tol_rad) & (finger_angles <= hi + tol_rad), axis=-1)

    def marker(self, marker_id: int) -> PalmMarker:
        try:
            return self.palm_markers[marker_id]
        except KeyError:
            raise KeyError(f"hand model {self.name!r} has no palm marker with id {marker_id}; "
                           f"known ids: {sorted(self.palm_markers)}") from None


def _rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    return rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])


def mirror_for_side(side: str, T: np.ndarray, *, both_sides: bool) -> np.ndarray:
    """A right-hand-convention transform (..., 4, 4) as the `side` hand's: unchanged for a right
    hand; for a left one MIRROR_Y @ T (both_sides False: base2root) or MIRROR_Y @ T @ MIRROR_Y
    (both_sides True: marker2root, a proper rotation). Each is its own inverse, so the same call
    turns a left hand's transform back into the file's right-hand convention."""
    T = np.asarray(T, dtype=float)
    if side != "left":
        return T.copy()
    out = MIRROR_Y @ T
    return out @ MIRROR_Y if both_sides else out


def hand_from_dict(data: dict, path: str | Path = "<hand model>") -> HandModel:
    """Build and validate a HandModel from a parsed TOML table.

    `side = "left"` mirrors the right-hand-convention frames (mirror_for_side)."""
    top = Fields(str(path), data)
    side = top.string("side", "right")
    if side not in SIDES:
        raise top.error("side", "'right' or 'left'", side)
    hand_id = top.string("hand_id", side)
    problem = id_problem(hand_id)
    if problem is not None:
        raise top.error("hand_id", f"a hand id ({problem})", hand_id)
    coupling = top.sub("coupling")
    ring = top.sub("ring_marker")
    palm = top.sub("palm")
    fingers = top.sub("finger")
    base2root, lengths, radii, limits, colors = [], [], [], [], []
    for name in FINGERS:
        f = fingers.sub(name)
        pos = f.array("base_position_m", shape=(3,))
        rpy = f.array("base_rpy_rad", shape=(3,))
        base2root.append(mirror_for_side(side, make_transform(_rpy_to_matrix(rpy), pos),
                                         both_sides=False))
        ll = f.array("link_lengths_m", shape=(3,))
        if np.any(ll <= 0):
            raise f.error("link_lengths_m", "three lengths > 0 (m)", ll.tolist())
        lengths.append(ll)
        rr = f.array("link_radii_m", shape=(3,))
        if np.any(rr <= 0):
            raise f.error("link_radii_m", "three radii > 0 (m)", rr.tolist())
        radii.append(rr)
        lim_table = f.sub("limits_rad")
        limits.append([lim_table.limits(j) for j in joint_names(name)])
        rgb = f.array("ring_color_rgb", shape=(3,))
        if np.any(rgb < 0) or np.any(rgb > 255):
            raise f.error("ring_color_rgb", "three integers in 0..255", rgb.tolist())
        colors.append(rgb)
    markers: dict[int, PalmMarker] = {}
    for m in top.subs("palm_marker"):
        mid = m.integer("id", minimum=0)
        if mid in markers:
            raise m.error("id", "a marker id used once", mid)
        face = m.string("face")
        if face not in ("dorsal", "palmar"):
            raise m.error("face", "'dorsal' or 'palmar'", face)
        markers[mid] = PalmMarker(
            marker_id=mid,
            face=face,
            side_m=m.number("side_m", positive=True),
            marker2root=mirror_for_side(side, make_transform(
                rotvec_to_matrix(m.array("marker2root_rotvec_rad", shape=(3,))),
                m.array("marker2root_translation_m", shape=(3,)),
            ), both_sides=True),
        )
    if not markers:
        raise top.error("palm_marker", "at least one [[palm_marker]]")
    return HandModel(
        name=top.string("name"),
        side=side,
        hand_length_m=top.number("hand_length_m", positive=True),
        dip_over_pip=coupling.number("dip_over_pip", minimum=0.0, maximum=1.5),
        ring_fraction=ring.number("fraction_of_distal", minimum=0.0, maximum=1.0),
        palm_width_m=palm.number("width_m", positive=True),
        palm_thickness_m=palm.number("thickness_m", positive=True),
        palm_length_m=palm.number("length_m", positive=True),
        base2root=np.stack(base2root),
        link_lengths_m=np.stack(lengths),
        link_radii_m=np.stack(radii),
        limits_rad=np.asarray(limits, dtype=float),
        ring_colors_rgb=np.stack(colors).astype(np.uint8),
        palm_markers=markers,
        source_path=str(path),
        hand_id=hand_id,
    )


def default_hand_path(side: str = "right") -> Path:
    """Path of the shipped default hand file of `side` ("right" or "left")."""
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES}, got {side!r}")
    return Path(str(resources.files("common") / "data" / _SHIPPED_HAND_FILES[side]))


def resolve_hand_arg(value: str | Path | None) -> Path | None:
    """A `--hand` value: the words "right" / "left" name the shipped default hands (a file
    called so is given as ./left); None stays None (the default right hand); else a path."""
    if value is None:
        return None
    if str(value) in SIDES:
        return default_hand_path(str(value))
    return Path(value)


def load_hand_model(path: str | Path | None = None) -> HandModel:
    """Load a hand-model TOML file; None loads the shipped default adult right hand, the
    words "right" / "left" the shipped default hands (resolve_hand_arg)."""
    p = resolve_hand_arg(path) or default_hand_path("right")
    return hand_from_dict(load_toml(p), p)


def load_default_hand(side: str = "right") -> HandModel:
    """The shipped default hand of `side` ("right": ids 0/1, "left": ids 2/3)."""
    return load_hand_model(default_hand_path(side))


def load_hands(values) -> list[HandModel]:
    """The hands of a rig from `--hand` values (paths or the words of resolve_hand_arg; "both"
    = the shipped right and left hands; None or [] = the default right hand), checked with
    check_hands."""
    values = list(values or [None])
    out: list[HandModel] = []
    for v in values:
        if v is not None and str(v) == "both":
            out += [load_default_hand("right"), load_default_hand("left")]
        else:
            out.append(load_hand_model(v))
    check_hands(out)
    return out


def check_hands(hands) -> None:
    """Raise ConfigError if two hands of one rig share a hand_id or a palm-marker id."""
    ids: dict[str, HandModel] = {}
    markers: dict[int, HandModel] = {}

    def where(h: HandModel) -> str:
        return h.source_path or h.name

    for h in hands:
        if h.hand_id in ids:
            raise ConfigError(where(h), "hand_id",
                              f"a hand_id unique in the rig (also used by {where(ids[h.hand_id])})",
                              h.hand_id)
        ids[h.hand_id] = h
        for mid in h.palm_markers:
            if mid in markers:
                other = markers[mid]
                raise ConfigError(where(h), "palm_marker.id",
                                  f"palm-marker ids unique in the rig (id {mid} is also a marker of hand "
                                  f"{other.hand_id!r}, {where(other)})", mid)
            markers[mid] = h


def open_hand_pose(root2parent_rotvec_rad=(0.0, 0.0, 0.0), root_t_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The paper's start posture: all finger DOF zero (straight fingers)."""
    pose = np.zeros(N_DOF)
    pose[0:3] = root_t_m
    pose[3:6] = root2parent_rotvec_rad
    return pose


def split_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 26) -> root translation (..., 3), rotation vector (..., 3), fingers (..., 5, 4)."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape[-1:] != (N_DOF,):
        raise ValueError(f"pose: expected shape (..., {N_DOF}), got {pose.shape}")
    return pose[..., 0:3], pose[..., 3:6], pose[..., 6:].reshape(pose.shape[:-1] + (5, 4))


__all__ = [
    "ConfigError", "DOF_NAMES", "FINGERS", "HandModel", "JOINT_DOF_NAMES", "MIRROR_Y", "N_DOF",
    "PalmMarker", "SIDES", "check_hands", "default_hand_path", "finger_slice", "hand_from_dict",
    "joint_names", "load_default_hand", "load_hand_model", "load_hands", "mirror_for_side",
    "open_hand_pose", "resolve_hand_arg", "split_pose",
]
