"""The Foxglove view of handtrack messages: what a person sees when opening a recording.

`FoxgloveView` turns decoded handtrack messages (common.messages) into `Output`s:
protobuf messages with the `foxglove.*` schemas and JSON documents with a JSON schema
(services/recorder/jsonschemas.py). Pure: no zenoh, no file; the recorder writes them.

Topics (`<cam>` is a camera id):
  /<cam>/image         foxglove.CompressedImage    log time = the frame's t_capture_ns
  /<cam>/annotations   foxglove.ImageAnnotations   log time = the frame's t_capture_ns: palm-marker
                       corners (polygons), fingertip candidates (circles in their class colour), hand
                       ROI, and the fused model (and the reference) projected into this camera
  /<cam>/calibration   foxglove.CameraCalibration  on camera_info, at the latest at the camera's first
                       frame's t_capture_ns, and repeated ~1/s
  /<cam>/diagnostics   JSON handtrack.CameraDiagnostics
  /tf                  foxglove.FrameTransforms    world -> <cam> (cam2world, repeated ~1/s),
                       <pose frame> -> hand (fused root), <reference frame> -> hand_reference
  /hand/skeleton       foxglove.SceneUpdate        entities "fused" and "reference": bones + joints
  /hand/joints, /hand/reference/joints, /hand/errors, /fusion/diagnostics, /fusion/status   JSON
  /gesture/state       JSON handtrack.GestureState     log time = t_capture_ns (one per pose)
  /gesture/event       JSON handtrack.GestureEvent     log time = t_capture_ns of the completing pose
  /gesture/marker      foxglove.SceneUpdate        the gesture's name above the hand for 1 s

Several hands (docs/protocol.md, "Hands"): the hand on the bare key (the rig's first or only
hand) has the topics, entities and frames above, so a one-hand rig and an older recording
look as they always did; a further hand, on a key ending in `/<hand_id>`, has the same
ones with `/<hand_id>` appended: entities "fused/<hand_id>" and "reference/<hand_id>" on
/hand/skeleton (so one 3D panel shows every hand), frames hand/<hand_id> and
hand_reference/<hand_id> on /tf, /hand/joints/<hand_id>, /hand/reference/joints/<hand_id>,
/hand/errors/<hand_id>, /fusion/diagnostics/<hand_id>, /gesture/state/<hand_id>,
/gesture/event/<hand_id>, the marker entity "gesture/<hand_id>". Each hand has its own
colours (HAND_PALETTES, by order of appearance) and is drawn with its own hand model
(`HandModels`: the --hand file of its hand_id, else of its side, else the shipped hand of its
side); every hand's model is projected into every camera's annotations.

The annotations of a frame wait (at most `annotation_hold_ns`) for the fused pose of the
same capture time, which fusion publishes after the features; they are then written
with that frame's t_capture_ns, so image and annotations line up in Foxglove.

One timeline: every output is stamped on the capture clock (the cameras' t_capture_ns).
Messages without a capture time (camera info, fusion status, the periodic calibration and
camera /tf) are stamped with their receive time mapped onto that clock by `CaptureClock`
(receive time + the capture-minus-receive offset of the least delayed recent camera
message), never before the first capture time; those that arrive before any timed message
wait for it. So a
replayed session, received minutes after it was captured, lies on one timeline.

`encode` and `schema_of` give an output's bytes and schema, the same for every sink (the
MCAP writer and the live Foxglove server).

Not foxglove-sdk's own message classes and MCAP writer, by measurement (bench/bench_live.py):
the SDK encodes a skeleton 4-5x faster and writes MCAP about 2x faster, but its
foxglove.* descriptors are a newer revision (not the same schema bytes as
foxglove-schemas-protobuf's), so switching changes every view channel of the recording
format, and its messages are write-only (no fields to read back), which the tests and the
offline processor rely on. Building the view costs the live server about 11 % of a core
(two cameras at 30 fps, no viewer); the SDK carries the WebSocket side.
"""

from __future__ import annotations

import json
import logging
import math
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.schema import build_file_descriptor_set

from common.camera import CameraModel
from common.geometry import matrix_to_quat_xyzw, rotation_angle_rad
from common.hand_model import (
    FINGERS,
    JOINT_DOF_NAMES,
    SIDES,
    HandModel,
    check_hands,
    load_default_hand,
    load_hand_model,
)
from common.kinematics import POINT_BASE, POINT_J1, POINT_J2, POINT_RING, POINT_TIP, forward_kinematics
from common.messages import (
    CameraInfoMsg,
    FeaturesMsg,
    FrameMsg,
    GestureEventMsg,
    GestureStateMsg,
    Message,
    PoseMsg,
    ReferencePoseMsg,
    StatusMsg,
)
from services.recorder.jsonschemas import SCHEMAS

log = logging.getLogger("view")

WORLD = "world"
HAND_FRAME = "hand"
REFERENCE_FRAME = "hand_reference"
TF_TOPIC = "/tf"
SKELETON_TOPIC = "/hand/skeleton"
JOINTS_TOPIC = "/hand/joints"
REFERENCE_JOINTS_TOPIC = "/hand/reference/joints"
ERRORS_TOPIC = "/hand/errors"
FUSION_STATUS_TOPIC = "/fusion/status"
FUSION_DIAGNOSTICS_TOPIC = "/fusion/diagnostics"
GESTURE_STATE_TOPIC = "/gesture/state"
GESTURE_EVENT_TOPIC = "/gesture/event"
GESTURE_MARKER_TOPIC = "/gesture/marker"
GESTURE_MARKER_NS = 1_000_000_000  # the event's name stays in the 3D view this long

# OpenCV pixel centres are integers; Foxglove's image origin is the top-left pixel's corner.
FOXGLOVE_PIXEL_OFFSET = 0.5

RGBA = tuple[float, float, float, float]
FUSED_COLORS: dict[str, RGBA] = {
    "tracking": (0.10, 0.85, 1.00, 1.0),  # cyan
    "predicted": (0.55, 0.60, 1.00, 1.0),  # pale blue: extrapolated
    "lost": (0.55, 0.55, 0.55, 1.0),  # grey: stale
}
REFERENCE_COLOR: RGBA = (1.00, 0.45, 0.00, 1.0)  # orange
# (fused colours by status, reference colour) per hand, by order of appearance (the bare-key
# hand always the first); beyond the list they repeat. Hues far from each other and from the
# marker yellow, so two hands' skeletons and projections are told apart at a glance.
HAND_PALETTES: tuple[tuple[dict[str, RGBA], RGBA], ...] = (
    (FUSED_COLORS, REFERENCE_COLOR),
    ({"tracking": (0.30, 1.00, 0.35, 1.0),  # green
      "predicted": (0.65, 0.90, 0.55, 1.0),  # pale green
      "lost": (0.45, 0.45, 0.45, 1.0)},
     (1.00, 0.30, 0.70, 1.0)),  # pink
    ({"tracking": (0.85, 0.35, 1.00, 1.0),  # violet
      "predicted": (0.80, 0.65, 1.00, 1.0),
      "lost": (0.50, 0.50, 0.50, 1.0)},
     (0.95, 0.80, 0.45, 1.0)),  # sand
)
MARKER_COLOR: RGBA = (1.00, 1.00, 0.20, 1.0)
ROI_COLOR: RGBA = (0.75, 0.75, 0.75, 0.8)
UNDECIDED_COLOR: RGBA = (1.0, 1.0, 1.0, 1.0)
TEXT_BACKGROUND: RGBA = (0.0, 0.0, 0.0, 0.55)
JOINT_SPHERE_M = 0.010
RING_SPHERE_M = 0.014
BONE_THICKNESS_M = 0.004
MIN_CIRCLE_DIAMETER_PX = 8.0
STATUS_LINE_PX = 18.0  # one "fused: tracking" line per hand, at the 14 px font
# A frame without a fused pose of its own shows the latest earlier pose, if at most this old.
MAX_POSE_AGE_NS = 1_000_000_000
# Hands the view keeps state for: a rig has two (or a few); the cap bounds what a peer inventing
# per-hand keys can make the recorder and the live server hold (further ones are not drawn).
MAX_HANDS = 8


def cam_topic(cam_id: str, what: str) -> str:
    """`/<cam_id>/<what>`: image, annotations, calibration, diagnostics."""
    return f"/{cam_id}/{what}"


def hand_name(base: str, key_hand_id: str | None) -> str:
    """A per-hand topic, entity or frame: `base` for the bare-key hand, else `base/<hand_id>`."""
    return base if key_hand_id is None else f"{base}/{key_hand_id}"


HAND_HELP = ("hand-model file (or right / left: the shipped hands) for the skeletons and the "
             "projected models; once per hand of a multi-hand rig. Each hand is drawn with the "
             "file of its hand_id, else the first of its side, else the shipped hand of its side "
             "(a hand that says no side: the first file, else the shipped right hand)")
# (hand_id, side) pairs whose choice is remembered: hand_id comes from the messages, so the
# cache is bounded; beyond it the (cheap) choice is made again for each message.
MAX_CHOICES = 64


class HandModels:
    """The hand model that draws each hand: given hand files (`--hand`, any number) and the
    shipped defaults.

    A pose of hand `hand_id` (the message's, else its key's `/<hand_id>` chunk) with `side`
    (the message's, None when not said) is drawn with, in this order:
    1. the given model whose `hand_id` is `hand_id` (and whose side is not another one);
    2. when `side` is not said (older producers, a one-hand rig): the first given model, else
       the shipped right hand: exactly as before hands had ids;
    3. the first given model of `side`;
    4. the shipped hand of `side` (common/data/default_hand.toml, default_left_hand.toml).
    The default hand file's hand_id is its side, so a pose of hand "left" finds `--hand left`.
    """

    def __init__(self, hands: HandModel | Sequence[HandModel] = ()):
        self.given: list[HandModel] = [hands] if isinstance(hands, HandModel) else list(hands)
        self._shipped: dict[str, HandModel] = {}
        self._chosen: dict[tuple[str | None, str | None], HandModel] = {}

    @classmethod
    def load(cls, paths: Sequence[str | Path] | None) -> HandModels:
        """Models from `--hand` values (files, or "right" / "left" for the shipped hands;
        ConfigError / OSError as load_hand_model, and for two hands of one hand_id or marker id)."""
        hands = [load_hand_model(p) for p in paths or ()]
        check_hands(hands)
        return cls(hands)

    @property
    def first(self) -> HandModel:
        """The model of a hand that says nothing about itself (rule 2)."""
        return self.given[0] if self.given else self._shipped_of("right")

    def _shipped_of(self, side: str) -> HandModel:
        if side not in self._shipped:
            self._shipped[side] = load_default_hand(side)
        return self._shipped[side]

    def model_for(self, hand_id: str | None, side: str | None) -> HandModel:
        key = (hand_id, side)
        model = self._chosen.get(key)
        if model is None:
            model = self._choose(hand_id, side)
            if len(self._chosen) < MAX_CHOICES:
                self._chosen[key] = model
        return model

    def _choose(self, hand_id: str | None, side: str | None) -> HandModel:
        if hand_id is not None:
            for m in self.given:
                if m.hand_id == hand_id and side in (None, m.side):
                    return m
        if side is None:
            return self.first
        for m in self.given:
            if m.side == side:
                return m
        if side not in SIDES:  # (the codec admits only SIDES)
            return self.first
        return self._shipped_of(side)


@dataclass(frozen=True)
class Output:
    """One message to write: protobuf (`json_schema` None) or a JSON document of that schema."""

    topic: str
    log_time_ns: int
    message: Any
    json_schema: str | None = None


@dataclass(frozen=True)
class SchemaInfo:
    """How an output is written: MCAP / Foxglove WebSocket message encoding and schema record."""

    message_encoding: str  # "protobuf" or "json"
    name: str
    encoding: str  # schema encoding: "protobuf" (a FileDescriptorSet) or "jsonschema"
    data: bytes


_SCHEMA_CACHE: dict[Any, SchemaInfo] = {}


def schema_of(out: Output) -> SchemaInfo:
    """The schema of `out`'s topic (cached: the protobuf FileDescriptorSet is built once per type)."""
    key = out.json_schema if out.json_schema is not None else type(out.message)
    info = _SCHEMA_CACHE.get(key)
    if info is None:
        if out.json_schema is not None:
            info = SchemaInfo("json", out.json_schema, "jsonschema",
                              json.dumps(SCHEMAS[out.json_schema], sort_keys=True).encode())
        else:
            cls = type(out.message)
            info = SchemaInfo("protobuf", cls.DESCRIPTOR.full_name, "protobuf",
                              build_file_descriptor_set(cls).SerializeToString())
        _SCHEMA_CACHE[key] = info
    return info


def encode(out: Output) -> bytes:
    """The message bytes of `out`: serialized protobuf, or compact JSON (no NaN)."""
    if out.json_schema is None:
        return out.message.SerializeToString()
    return json.dumps(out.message, separators=(",", ":"), allow_nan=False).encode()


class CaptureClock:
    """Maps receive times (any local clock) onto the capture clock of the session.

    `observe` a camera-side message's (t_capture_ns, t_recv_ns); `map(t_recv_ns)` is then
    t_recv_ns + the largest capture-minus-receive offset seen in the last `window_ns` (the
    least delayed message: a frame delivered late keeps its lateness), never before the
    first capture time seen; None while no timed message has been seen.
    """

    def __init__(self, window_ns: int = 2_000_000_000):  # > a frame period, < a typical replay delay
        self.window_ns = int(window_ns)
        self.first_capture_ns: int | None = None
        self._recent: deque[tuple[int, int]] = deque()  # (t_recv_ns, offset_ns), offsets decreasing

    @property
    def known(self) -> bool:
        return bool(self._recent)

    @property
    def offset_ns(self) -> int | None:
        return self._recent[0][1] if self._recent else None

    def observe(self, t_capture_ns: int, t_recv_ns: int) -> None:
        if self.first_capture_ns is None:
            self.first_capture_ns = int(t_capture_ns)
        t_recv, offset = int(t_recv_ns), int(t_capture_ns) - int(t_recv_ns)
        recent = self._recent
        while recent and recent[-1][1] <= offset:  # a sliding-window maximum
            recent.pop()
        recent.append((t_recv, offset))
        while len(recent) > 1 and recent[0][0] < t_recv - self.window_ns:
            recent.popleft()

    def map(self, t_recv_ns: int) -> int | None:
        if not self._recent or self.first_capture_ns is None:
            return None
        return max(int(t_recv_ns) + self._recent[0][1], self.first_capture_ns)


@dataclass(frozen=True)
class HandState:
    """A hand pose (fused or reference) with its forward kinematics, in `frame_id`."""

    t_capture_ns: int
    frame_id: str
    pose: np.ndarray  # (26,)
    root2frame: np.ndarray  # (4, 4)
    points_m: np.ndarray  # (5, 5, 3) fingers x POINT_* in frame_id
    status: str  # tracking / predicted / lost, "reference" for the reference
    hand: HandModel | None = field(default=None, compare=False)  # the model of the FK
    hand_id: str | None = None  # the message's hand_id, else its key's /<hand_id> chunk
    side: str | None = None  # the message's side, None when not said

    def skeleton_points(self) -> np.ndarray:
        """(21, 3): the root, then per finger its base, J1, J2 and tip (the skeleton's vertices)."""
        chain = self.points_m[:, [POINT_BASE, POINT_J1, POINT_J2, POINT_TIP], :].reshape(20, 3)
        return np.concatenate([self.root2frame[None, :3, 3], chain])


def _ts(t_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


def _color(rgba: RGBA) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _finger_rgba(hand: HandModel, index: int, alpha: float = 1.0) -> RGBA:
    r, g, b = (float(c) / 255.0 for c in hand.ring_colors_rgb[index])
    return (r, g, b, alpha)


def _label(what: str, state: HandState) -> str:
    """"fused" / "reference", with the hand's id when it has one ("fused left")."""
    return what if state.hand_id is None else f"{what} {state.hand_id}"


def _vec3(p: np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _joints_map(values: np.ndarray) -> dict[str, float]:
    return {name: float(v) for name, v in zip(JOINT_DOF_NAMES, values, strict=True)}


def _bone_segments(joints: np.ndarray) -> np.ndarray:
    """(21, 3) skeleton vertices -> (N, 2, 3) segments: palm rays, finger links, knuckle line."""
    segs = []
    for f in range(5):
        base = 1 + 4 * f
        segs.append((0, base))
        segs.extend((base + k, base + k + 1) for k in range(3))
    segs.extend((1 + 4 * f, 1 + 4 * (f + 1)) for f in range(1, 4))  # index..little bases
    idx = np.array(segs)
    return joints[idx]


def calibration_message(info: CameraInfoMsg, t_ns: int) -> CameraCalibration:
    """foxglove.CameraCalibration of a camera_info (OpenCV model: plumb_bob or rational_polynomial)."""
    cam = info.to_camera_model()
    K = cam.K
    if np.any(cam.dist[5:]):
        model, D = "rational_polynomial", cam.dist[:8]
    else:
        model, D = "plumb_bob", cam.dist[:5]
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraCalibration(
        timestamp=_ts(t_ns), frame_id=info.cam_id, width=info.width_px, height=info.height_px,
        distortion_model=model, D=[float(x) for x in D], K=[float(x) for x in K.ravel()],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], P=[float(x) for x in P.ravel()])


def _transform(parent: str, child: str, T: np.ndarray, t_ns: int) -> FrameTransform:
    """child -> parent transform `T` (p_parent = T p_child) as a foxglove.FrameTransform."""
    q = matrix_to_quat_xyzw(T[:3, :3])
    tr = FrameTransform(timestamp=_ts(t_ns), parent_frame_id=parent, child_frame_id=child)
    tr.translation.x, tr.translation.y, tr.translation.z = (float(v) for v in T[:3, 3])
    tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = (float(v) for v in q)
    return tr


def hand_state(pose: PoseMsg | ReferencePoseMsg, hand: HandModel,
               key_hand_id: str | None = None) -> HandState:
    if isinstance(pose, PoseMsg):
        vec, status = pose.to_pose_vector(), pose.status.value
    else:
        vec, status = np.asarray(pose.pose, float), "reference"
    fk = forward_kinematics(vec, hand)
    hand_id = pose.hand_id if pose.hand_id is not None else key_hand_id
    return HandState(pose.t_capture_ns, pose.frame_id, vec, fk.root2parent, fk.points_m, status, hand,
                     hand_id, pose.side)


@dataclass
class _Hand:
    """What the view keeps of one hand: one per key (the bare key, or one `/<hand_id>` chunk)."""

    key_hand_id: str | None
    fused_colors: dict[str, RGBA]
    reference_color: RGBA
    fused: deque[HandState]
    references: deque[HandState]
    unmatched_poses: deque[HandState]  # fused poses whose reference may still come

    def name(self, base: str) -> str:
        return hand_name(base, self.key_hand_id)


class FoxgloveView:
    """Stateful converter: remembers calibrations, recent poses and frames awaiting their pose."""

    def __init__(self, hand: HandModel | HandModels | Sequence[HandModel], *,
                 annotation_hold_ns: int = 500_000_000, match_tolerance_ns: int = 1_000_000,
                 history: int = 256, clock: CaptureClock | None = None, defer_annotations: bool = False):
        self.models = hand if isinstance(hand, HandModels) else HandModels(hand)
        self.hand = self.models.first  # fingertip classes' colours; a hand that says nothing of itself
        # True: a pose's outputs come first and the annotations it completes at the next poll()
        # (the live server: the pose reaches viewers before the model is projected into images)
        self.defer_annotations = defer_annotations
        self._ready_up_to_ns: int | None = None
        self.clock = clock or CaptureClock()
        self._static_ns: dict[str, int] = {}  # cam_id -> log time of its latest calibration output
        self._untimed: deque[tuple[str, int, dict[str, Any], str]] = deque(maxlen=history)
        self.annotation_hold_ns = int(annotation_hold_ns)
        self.match_tolerance_ns = int(match_tolerance_ns)
        self.history = int(history)
        self.infos: dict[str, CameraInfoMsg] = {}
        self.cams: dict[str, CameraModel] = {}
        self.hands: dict[str | None, _Hand] = {}  # by key_hand_id (None: bare key), in order of appearance
        self.hands_over_cap = 0  # messages of a hand beyond MAX_HANDS: not drawn
        # (cam_id, seq, t_capture_ns) -> (features, t_recv_ns): annotations waiting for their pose
        self._pending: OrderedDict[tuple[str, int, int], tuple[FeaturesMsg, int]] = OrderedDict()

    @property
    def fused(self) -> deque[HandState]:
        """Recent fused poses of the bare-key hand (the rig's first or only hand)."""
        return self._hand_of(None).fused  # type: ignore[union-attr]

    @property
    def references(self) -> deque[HandState]:
        """Recent reference poses of the bare-key hand."""
        return self._hand_of(None).references  # type: ignore[union-attr]

    def _hand_of(self, key_hand_id: str | None) -> _Hand | None:
        """The hand of a key (created at its first message); None beyond MAX_HANDS hands."""
        h = self.hands.get(key_hand_id)
        if h is None:
            if len(self.hands) >= MAX_HANDS:
                self.hands_over_cap += 1
                if self.hands_over_cap == 1 or self.hands_over_cap % 1000 == 0:
                    log.warning("more than %d hands: hand %r not drawn [%d messages]", MAX_HANDS, key_hand_id,
                                self.hands_over_cap)
                return None
            # the bare-key hand has the first palette; further hands the next ones, in order of appearance
            index = 0 if key_hand_id is None else 1 + sum(k is not None for k in self.hands)
            colors, ref = HAND_PALETTES[index % len(HAND_PALETTES)]
            n = self.history
            h = _Hand(key_hand_id, colors, ref, deque(maxlen=n), deque(maxlen=n), deque(maxlen=n))
            self.hands[key_hand_id] = h
        return h

    # -- entry points -------------------------------------------------------------------------
    def on_message(self, msg: Message, t_recv_ns: int, key_hand_id: str | None = None) -> list[Output]:
        """The outputs of one message; `key_hand_id`: the `/<hand_id>` chunk of its key (None on
        the bare key), which names the hand's topics (the message's own hand_id labels it)."""
        if isinstance(msg, (FrameMsg, FeaturesMsg, ReferencePoseMsg)) or \
                (isinstance(msg, PoseMsg) and not self.clock.known):
            self.clock.observe(msg.t_capture_ns, t_recv_ns)
        t_capture = getattr(msg, "t_capture_ns", None)
        out = self._catch_up(t_capture if t_capture is not None else self.clock.map(t_recv_ns))
        if isinstance(msg, FrameMsg):
            out.append(self._image(msg))
        elif isinstance(msg, FeaturesMsg):
            self._pending[(msg.cam_id, msg.seq, msg.t_capture_ns)] = (msg, t_recv_ns)
            out.append(self._camera_diagnostics(msg))
        elif isinstance(msg, CameraInfoMsg):
            self.infos[msg.cam_id] = msg
            self.cams[msg.cam_id] = msg.to_camera_model()
            t = self.clock.map(t_recv_ns)
            if t is not None:  # else at the camera's first timed message (_catch_up)
                out.extend(self.static_outputs(t, only_cam=msg.cam_id))
        elif isinstance(msg, (PoseMsg, ReferencePoseMsg, GestureStateMsg, GestureEventMsg)):
            hand = self._hand_of(key_hand_id)
            if hand is None:
                pass
            elif isinstance(msg, PoseMsg):
                out.extend(self._on_pose(msg, hand))
            elif isinstance(msg, ReferencePoseMsg):
                out.extend(self._on_reference(msg, hand))
            elif isinstance(msg, GestureStateMsg):
                out.append(self._gesture_state(msg, hand))
            else:
                out.extend(self._gesture_event(msg, hand))
        elif isinstance(msg, StatusMsg):
            self._untimed.append((FUSION_STATUS_TOPIC, t_recv_ns, {
                "t_publish_ns": msg.t_publish_ns, "service": msg.service, "counters": dict(msg.counters),
                "cameras": dict(msg.cameras), "detail": dict(msg.detail)}, "handtrack.FusionStatus"))
            out.extend(self._catch_up(self.clock.map(t_recv_ns)))
        return out

    def _catch_up(self, t_ns: int | None) -> list[Output]:
        """Once the clock is known: calibrations not yet written (at `t_ns`, the current message's
        capture time, so they are valid at it) and the untimed outputs that waited for the clock."""
        if not self.clock.known or t_ns is None:
            return []
        out: list[Output] = []
        for cid in [c for c in sorted(self.infos) if c not in self._static_ns]:
            out.extend(self.static_outputs(int(t_ns), only_cam=cid))
        while self._untimed:
            topic, t_recv, doc, schema = self._untimed.popleft()
            out.append(Output(topic, int(self.clock.map(t_recv)), doc, schema))
        return out

    def poll(self, now_ns: int) -> list[Output]:
        """Annotations whose pose came (with `defer_annotations`), and those whose pose did not
        come within the hold time (drawn without it)."""
        out = []
        if self._ready_up_to_ns is not None:
            out.extend(self._release_annotations(self._ready_up_to_ns))
            self._ready_up_to_ns = None
        while self._pending:
            key, (feat, t_recv) = next(iter(self._pending.items()))
            if now_ns - t_recv < self.annotation_hold_ns:
                break
            del self._pending[key]
            out.append(self._annotations(feat))
        return out

    def flush(self) -> list[Output]:
        """Every pending annotation now (end of the recording); untimed outputs that never saw
        the capture clock at their receive time."""
        out = [self._annotations(feat) for feat, _ in self._pending.values()]
        self._pending.clear()
        while self._untimed:
            topic, t_recv, doc, schema = self._untimed.popleft()
            t = self.clock.map(t_recv)
            out.append(Output(topic, t_recv if t is None else t, doc, schema))
        return out

    def static_outputs(self, t_ns: int, only_cam: str | None = None) -> list[Output]:
        """Calibrations of every known camera (or of `only_cam`) and the world -> camera transforms."""
        out = [Output(cam_topic(cid, "calibration"), t_ns, calibration_message(info, t_ns))
               for cid, info in sorted(self.infos.items()) if only_cam in (None, cid)]
        for cid in self.infos:
            if only_cam in (None, cid):
                self._static_ns[cid] = int(t_ns)
        transforms = [_transform(WORLD, cid, cam.cam2world, t_ns)
                      for cid, cam in sorted(self.cams.items()) if cam.cam2world is not None]
        if transforms:
            out.append(Output(TF_TOPIC, t_ns, FrameTransforms(transforms=transforms)))
        return out

    # -- frames ----------------------------------------------------------------------------------
    @staticmethod
    def _image(msg: FrameMsg) -> Output:
        img = CompressedImage(timestamp=_ts(msg.t_capture_ns), frame_id=msg.cam_id, data=msg.data,
                              format=msg.encoding.value)
        return Output(cam_topic(msg.cam_id, "image"), msg.t_capture_ns, img)

    @staticmethod
    def _camera_diagnostics(msg: FeaturesMsg) -> Output:
        return Output(cam_topic(msg.cam_id, "diagnostics"), msg.t_capture_ns, {
            "cam_id": msg.cam_id, "seq": msg.seq, "t_capture_ns": msg.t_capture_ns,
            "latency_ms": (msg.t_publish_ns - msg.t_capture_ns) / 1e6, "markers": len(msg.markers),
            "fingertips": len(msg.fingertips), "hand_found": msg.roi_xywh_px is not None, "ideal": msg.ideal,
            "timings_ms": dict(msg.timings_ms)}, "handtrack.CameraDiagnostics")

    # -- frames of reference ---------------------------------------------------------------------
    def frame_to_world(self, frame_id: str) -> np.ndarray | None:
        if frame_id == WORLD:
            return np.eye(4)
        cam = self.cams.get(frame_id)
        return None if cam is None or cam.cam2world is None else np.asarray(cam.cam2world)

    def frame_to_cam(self, frame_id: str, cam: CameraModel) -> np.ndarray | None:
        """Transform from `frame_id` into `cam`'s frame, or None if they cannot be related."""
        if frame_id == cam.cam_id:
            return np.eye(4)
        if cam.cam2world is None:
            return None
        to_world = self.frame_to_world(frame_id)
        return None if to_world is None else np.asarray(cam.world2cam) @ to_world

    def project(self, state: HandState, cam_id: str) -> np.ndarray | None:
        """(21, 2) Foxglove pixel coordinates of the skeleton vertices in `cam_id` (NaN behind it)."""
        cam = self.cams.get(cam_id)
        if cam is None:
            return None
        T = self.frame_to_cam(state.frame_id, cam)
        if T is None:
            return None
        pts = state.skeleton_points() @ T[:3, :3].T + T[:3, 3]
        return cam.project(pts) + FOXGLOVE_PIXEL_OFFSET

    # -- annotations -----------------------------------------------------------------------------
    def _pose_for(self, states: deque[HandState], t_ns: int, newest_only_before: bool) -> HandState | None:
        """The state matching `t_ns`: within tolerance, or (fused) the latest one before it."""
        tol = self.match_tolerance_ns
        best = None
        for s in reversed(states):
            if abs(s.t_capture_ns - t_ns) <= tol:
                return s
            if newest_only_before and best is None and t_ns - MAX_POSE_AGE_NS <= s.t_capture_ns < t_ns:
                best = s
        return best

    def _model_annotations(self, state: HandState, cam_id: str, t_ns: int, rgba: RGBA,
                           thickness: float) -> list[PointsAnnotation]:
        px = self.project(state, cam_id)
        if px is None:
            return []
        out = []
        segs = _bone_segments(px)  # (N, 2, 2)
        ok = np.all(np.isfinite(segs), axis=(1, 2))
        if ok.any():
            ann = PointsAnnotation(timestamp=_ts(t_ns), type=PointsAnnotation.LINE_LIST,
                                   outline_color=_color(rgba), thickness=thickness)
            ann.points.extend(Point2(x=float(x), y=float(y)) for x, y in segs[ok].reshape(-1, 2))
            out.append(ann)
        tips = px[[1 + 4 * f + 3 for f in range(5)]]
        visible = np.all(np.isfinite(tips), axis=1)
        if visible.any():
            ann = PointsAnnotation(timestamp=_ts(t_ns), type=PointsAnnotation.POINTS,
                                   outline_color=_color(rgba), thickness=thickness * 3)
            model = state.hand or self.hand
            for f in np.flatnonzero(visible):
                ann.points.append(Point2(x=float(tips[f, 0]), y=float(tips[f, 1])))
                ann.outline_colors.append(_color(_finger_rgba(model, int(f))))
            out.append(ann)
        return out

    def _annotations(self, feat: FeaturesMsg) -> Output:
        t = feat.t_capture_ns
        ann = ImageAnnotations()
        ts = _ts(t)
        for m in feat.markers:
            poly = PointsAnnotation(timestamp=ts, type=PointsAnnotation.LINE_LOOP,
                                    outline_color=_color(MARKER_COLOR), thickness=2.0)
            corners = np.asarray(m.corners_px) + FOXGLOVE_PIXEL_OFFSET
            poly.points.extend(Point2(x=float(x), y=float(y)) for x, y in corners)
            ann.points.append(poly)
            ann.texts.append(TextAnnotation(
                timestamp=ts, position=Point2(x=float(corners[0, 0]), y=float(corners[0, 1]) - 4.0),
                text=f"marker {m.marker_id}", font_size=12.0, text_color=_color(MARKER_COLOR),
                background_color=_color(TEXT_BACKGROUND)))
        for tip in feat.fingertips:
            probs = np.asarray(tip.class_probs)
            k = int(tip.label) if tip.label >= 0 else int(np.argmax(probs))
            rgba = _finger_rgba(self.hand, k) if tip.label >= 0 else UNDECIDED_COLOR
            c = np.asarray(tip.center_px) + FOXGLOVE_PIXEL_OFFSET
            diameter = max(2.0 * math.sqrt(tip.area_px / math.pi), MIN_CIRCLE_DIAMETER_PX)
            ann.circles.append(CircleAnnotation(
                timestamp=ts, position=Point2(x=float(c[0]), y=float(c[1])), diameter=diameter, thickness=2.0,
                outline_color=_color(rgba), fill_color=_color((rgba[0], rgba[1], rgba[2], 0.25))))
            name = FINGERS[k] if tip.label >= 0 else f"{FINGERS[k]}?"
            ann.texts.append(TextAnnotation(
                timestamp=ts, position=Point2(x=float(c[0]) + diameter / 2 + 2, y=float(c[1])),
                text=f"{name} {probs[k]:.2f}", font_size=11.0, text_color=_color(rgba),
                background_color=_color(TEXT_BACKGROUND)))
        if feat.roi_xywh_px is not None:
            x, y, w, h = (float(v) for v in feat.roi_xywh_px)
            roi = PointsAnnotation(timestamp=ts, type=PointsAnnotation.LINE_LOOP,
                                   outline_color=_color(ROI_COLOR), thickness=1.0)
            roi.points.extend([Point2(x=x, y=y), Point2(x=x + w, y=y), Point2(x=x + w, y=y + h),
                               Point2(x=x, y=y + h)])
            ann.points.append(roi)
        line = 0
        for hand in self.hands.values():
            reference = self._pose_for(hand.references, t, newest_only_before=False)
            if reference is not None:
                ann.points.extend(self._model_annotations(reference, feat.cam_id, t, hand.reference_color,
                                                          1.5))
            fused = self._pose_for(hand.fused, t, newest_only_before=True)
            if fused is not None:
                rgba = hand.fused_colors[fused.status]
                ann.points.extend(self._model_annotations(fused, feat.cam_id, t, rgba, 2.5))
                label = fused.status if fused.t_capture_ns == t else \
                    f"{fused.status} ({(t - fused.t_capture_ns) / 1e6:.0f} ms old)"
                ann.texts.append(TextAnnotation(
                    timestamp=ts, position=Point2(x=8.0, y=20.0 + STATUS_LINE_PX * line),
                    text=f"{_label('fused', fused)}: {label}", font_size=14.0, text_color=_color(rgba),
                    background_color=_color(TEXT_BACKGROUND)))
                line += 1
        return Output(cam_topic(feat.cam_id, "annotations"), t, ann)

    def _release_annotations(self, up_to_ns: int) -> list[Output]:
        ready = [k for k in self._pending if k[2] <= up_to_ns + self.match_tolerance_ns]
        return [self._annotations(self._pending.pop(k)[0]) for k in ready]

    # -- hand ---------------------------------------------------------------------------------
    def _skeleton(self, state: HandState, entity_id: str, rgba: RGBA, label: str) -> SceneUpdate:
        joints = state.skeleton_points()
        ts = _ts(state.t_capture_ns)
        entity = SceneEntity(timestamp=ts, frame_id=state.frame_id, id=entity_id)
        entity.metadata.extend([KeyValuePair(key="status", value=state.status),
                                KeyValuePair(key="t_capture_ns", value=str(state.t_capture_ns))])
        entity.metadata.extend(KeyValuePair(key=k, value=v) for k, v in
                               (("hand_id", state.hand_id), ("side", state.side)) if v is not None)
        line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=BONE_THICKNESS_M, color=_color(rgba))
        line.pose.orientation.w = 1.0
        line.points.extend(Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                           for p in _bone_segments(joints).reshape(-1, 3))
        entity.lines.append(line)
        for p in joints:
            s = SpherePrimitive(color=_color(rgba))
            s.pose.position.x, s.pose.position.y, s.pose.position.z = (float(v) for v in p)
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = JOINT_SPHERE_M
            entity.spheres.append(s)
        for f in range(5):
            s = SpherePrimitive(color=_color(_finger_rgba(state.hand or self.hand, f)))
            s.pose.position.x, s.pose.position.y, s.pose.position.z = (float(v) for v in
                                                                         state.points_m[f, POINT_RING])
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = RING_SPHERE_M
            entity.spheres.append(s)
        text = TextPrimitive(billboard=True, font_size=14.0, scale_invariant=True, color=_color(rgba),
                             text=label)
        text.pose.position.x, text.pose.position.y, text.pose.position.z = (float(v) for v in joints[0])
        text.pose.orientation.w = 1.0
        entity.texts.append(text)
        return SceneUpdate(entities=[entity])

    def _root_json(self, state: HandState) -> dict[str, Any]:
        return {"root_position_m": _vec3(state.pose[0:3]), "root_rotvec_rad": _vec3(state.pose[3:6])}

    def _state(self, msg: PoseMsg | ReferencePoseMsg, hand: _Hand) -> HandState:
        hand_id = msg.hand_id if msg.hand_id is not None else hand.key_hand_id
        return hand_state(msg, self.models.model_for(hand_id, msg.side), hand.key_hand_id)

    def _on_pose(self, msg: PoseMsg, hand: _Hand) -> list[Output]:
        state = self._state(msg, hand)
        hand.fused.append(state)
        t = msg.t_capture_ns
        q = msg.root_quat_xyzw
        out = [
            Output(SKELETON_TOPIC, t, self._skeleton(state, hand.name("fused"),
                                                     hand.fused_colors[state.status],
                                                     f"{_label('fused', state)} ({state.status})")),
            Output(TF_TOPIC, t, FrameTransforms(transforms=[
                _transform(msg.frame_id, hand.name(HAND_FRAME), state.root2frame, t)])),
            Output(hand.name(JOINTS_TOPIC), t, {
                "t_capture_ns": t, "seq": msg.seq, "status": state.status, "mode": msg.mode.value,
                "frame_id": msg.frame_id, **self._root_json(state),
                "root_quat_xyzw": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
                "joints_rad": _joints_map(state.pose[6:])}, "handtrack.HandJoints"),
            Output(hand.name(FUSION_DIAGNOSTICS_TOPIC), t, {
                "t_capture_ns": t, "seq": msg.seq, "status": state.status,
                "latency_ms": (msg.t_publish_ns - t) / 1e6, "hypotheses": msg.hypotheses,
                "log_score": msg.log_score, "n_cameras": len(msg.cameras_used),
                "cameras_used": list(msg.cameras_used), "timings_ms": dict(msg.timings_ms)},
                "handtrack.FusionDiagnostics"),
        ]
        reference = self._pose_for(hand.references, t, newest_only_before=False)
        if reference is not None:
            out.append(self._errors(state, reference, hand))
        else:
            hand.unmatched_poses.append(state)
        ready = self._poses_up_to_ns()
        if self.defer_annotations:
            self._ready_up_to_ns = max(ready, self._ready_up_to_ns or ready)
        else:
            out.extend(self._release_annotations(ready))
        return out

    def _poses_up_to_ns(self) -> int:
        """Capture time up to which every current hand's pose has come: the frames up to it can
        be annotated. A hand silent for MAX_POSE_AGE_NS behind the newest pose does not hold
        them back (its frames show its latest pose, as with one hand)."""
        latest = [h.fused[-1].t_capture_ns for h in self.hands.values() if h.fused]
        newest = max(latest)
        return min(t for t in latest if t >= newest - MAX_POSE_AGE_NS)

    @staticmethod
    def _gesture_state(msg: GestureStateMsg, hand: _Hand) -> Output:
        from services.gesture.recogniser import POSTURE_NAMES

        return Output(hand.name(GESTURE_STATE_TOPIC), msg.t_capture_ns, {
            "t_capture_ns": msg.t_capture_ns, "pose_seq": msg.pose_seq, "posture": msg.posture,
            "posture_index": POSTURE_NAMES.index(msg.posture) if msg.posture in POSTURE_NAMES else -1,
            "confidence": msg.confidence, "count": msg.count,
            "flexion": dict(zip(FINGERS, msg.flexion, strict=True)), "pinch": msg.pinch,
            "moving": msg.moving},
            "handtrack.GestureState")

    def _gesture_event(self, msg: GestureEventMsg, hand: _Hand) -> list[Output]:
        t = msg.t_capture_ns
        event = Output(hand.name(GESTURE_EVENT_TOPIC), t, {
            "t_capture_ns": t, "seq": msg.seq, "name": msg.name, "t_start_ns": msg.t_start_ns,
            "t_end_ns": msg.t_end_ns, "duration_s": (msg.t_end_ns - msg.t_start_ns) / 1e9,
            "confidence": msg.confidence, "distance": msg.distance, "n_poses": msg.n_poses,
            "first_pose_seq": msg.first_pose_seq, "last_pose_seq": msg.last_pose_seq},
            "handtrack.GestureEvent")
        state = self._pose_for(hand.fused, t, newest_only_before=True)
        frame = state.frame_id if state is not None else WORLD
        entity = SceneEntity(timestamp=_ts(t), frame_id=frame, id=hand.name("gesture"),
                             lifetime=Duration(seconds=GESTURE_MARKER_NS // 10**9,
                                               nanos=GESTURE_MARKER_NS % 10**9))
        text = TextPrimitive(text=f"{msg.name} ({msg.confidence:.2f})", billboard=True, font_size=18.0,
                             scale_invariant=True, color=_color((1.0, 1.0, 0.3, 1.0)))
        if state is not None:
            p = state.root2frame[:3, 3]
            text.pose.position.x, text.pose.position.y, text.pose.position.z = float(p[0]), float(p[1]), \
                float(p[2]) + 0.25
        text.pose.orientation.w = 1.0
        entity.texts.append(text)
        return [event, Output(GESTURE_MARKER_TOPIC, t, SceneUpdate(entities=[entity]))]

    def _on_reference(self, msg: ReferencePoseMsg, hand: _Hand) -> list[Output]:
        state = self._state(msg, hand)
        hand.references.append(state)
        t = msg.t_capture_ns
        out = [
            Output(SKELETON_TOPIC, t, self._skeleton(state, hand.name("reference"), hand.reference_color,
                                                     _label("reference", state))),
            Output(TF_TOPIC, t, FrameTransforms(transforms=[
                _transform(msg.frame_id, hand.name(REFERENCE_FRAME), state.root2frame, t)])),
            Output(hand.name(REFERENCE_JOINTS_TOPIC), t, {
                "t_capture_ns": t, "frame_id": msg.frame_id, "source": msg.source, **self._root_json(state),
                "joints_rad": _joints_map(state.pose[6:])}, "handtrack.ReferenceJoints"),
        ]
        tol = self.match_tolerance_ns
        keep: deque[HandState] = deque(maxlen=hand.unmatched_poses.maxlen)
        for pose in hand.unmatched_poses:
            if abs(pose.t_capture_ns - t) <= tol:
                out.append(self._errors(pose, state, hand))
            elif pose.t_capture_ns > t - tol:
                keep.append(pose)  # its reference may still come; older ones never will
        hand.unmatched_poses = keep
        return out

    def _errors(self, fused: HandState, reference: HandState, hand: _Hand) -> Output:
        d = fused.pose[6:] - reference.pose[6:]
        d = (d + math.pi) % (2 * math.pi) - math.pi
        norm = np.abs(d) / (fused.hand or self.hand).dof_range_rad
        rot_err = pos_err = None
        if fused.frame_id == reference.frame_id:
            a, b = np.eye(4), np.eye(4)
        else:
            a, b = self.frame_to_world(fused.frame_id), self.frame_to_world(reference.frame_id)
        if a is not None and b is not None:
            Ta, Tb = a @ fused.root2frame, b @ reference.root2frame
            rot_err = float(rotation_angle_rad(Ta[:3, :3], Tb[:3, :3]))
            pos_err = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))
        return Output(hand.name(ERRORS_TOPIC), fused.t_capture_ns, {
            "t_capture_ns": fused.t_capture_ns, "reference_t_capture_ns": reference.t_capture_ns,
            "status": fused.status, "joint_error_rad": _joints_map(d),
            "joint_abs_error_normalized": _joints_map(norm),
            "mean_abs_joint_error_rad": float(np.mean(np.abs(d))),
            "max_abs_joint_error_rad": float(np.max(np.abs(d))),
            "mean_abs_joint_error_normalized": float(np.mean(norm)),
            "root_rotation_error_rad": rot_err, "root_position_error_m": pos_err}, "handtrack.PoseErrors")


__all__ = ["CaptureClock", "FoxgloveView", "HandModels", "HandState", "Output", "SchemaInfo",
           "calibration_message", "cam_topic", "encode", "hand_name", "hand_state", "schema_of"]
