"""Zenoh key expressions of handtrack, in one place (see docs/protocol.md, "Key expressions").

Every stream of a rig lives under `handtrack/<rig>/`:

    handtrack/<rig>/cam/<cam_id>/frame       FrameMsg
    handtrack/<rig>/cam/<cam_id>/features    FeaturesMsg
    handtrack/<rig>/cam/<cam_id>/info        CameraInfoMsg
    handtrack/<rig>/alive/cam/<cam_id>       liveliness token (no payload)
    handtrack/<rig>/reference/pose[/<hand_id>]   ReferencePoseMsg
    handtrack/<rig>/fusion/pose[/<hand_id>]      PoseMsg
    handtrack/<rig>/fusion/status                StatusMsg
    handtrack/<rig>/gesture/event[/<hand_id>]    GestureEventMsg
    handtrack/<rig>/gesture/state[/<hand_id>]    GestureStateMsg

The per-hand streams: the rig's first hand (the only one in a one-hand rig) is on the bare
key; each further hand of a multi-hand rig is on the key with its `<hand_id>` chunk
(docs/protocol.md, "Hands"). `<stream>_all(rig)` (`.../fusion/pose/**`) matches both forms.

Rig and camera ids are one key chunk each: letters, digits, `_`, `-` and `.`, so they
can never contain the Zenoh wildcards or separators (`/`, `*`, `$`, `#`, `?`).
Pure string code: no zenoh import.
"""

from __future__ import annotations

import re
from enum import StrEnum
from typing import NamedTuple

ROOT = "handtrack"
ID_MAX_LEN = 64  # keeps keys short; ids are human-chosen names like "cam0" or "lab-rig.2"
_ID_RE = re.compile(r"[A-Za-z0-9_.\-]+")


class CamStream(StrEnum):
    """The per-camera streams: the last chunk of `handtrack/<rig>/cam/<cam_id>/<stream>`."""

    FRAME = "frame"
    FEATURES = "features"
    INFO = "info"


class KeyKind(StrEnum):
    """What a concrete key is, as returned by `parse_key`."""

    FRAME = "frame"
    FEATURES = "features"
    INFO = "info"
    ALIVE_CAM = "alive_cam"
    REFERENCE_POSE = "reference_pose"
    FUSION_POSE = "fusion_pose"
    FUSION_STATUS = "fusion_status"
    GESTURE_EVENT = "gesture_event"
    GESTURE_STATE = "gesture_state"


CAM_KINDS: frozenset[KeyKind] = frozenset({KeyKind.FRAME, KeyKind.FEATURES, KeyKind.INFO, KeyKind.ALIVE_CAM})
MESSAGE_KINDS: frozenset[KeyKind] = frozenset(KeyKind) - {KeyKind.ALIVE_CAM}  # keys that carry payloads


HAND_KINDS: frozenset[KeyKind] = frozenset(  # keys that may end in /<hand_id>
    {KeyKind.REFERENCE_POSE, KeyKind.FUSION_POSE, KeyKind.GESTURE_EVENT, KeyKind.GESTURE_STATE})


class ParsedKey(NamedTuple):
    rig: str
    kind: KeyKind
    cam_id: str | None
    hand_id: str | None = None  # the /<hand_id> chunk of a per-hand stream, None on the bare key


def id_problem(value: object) -> str | None:
    """Why `value` is not a valid rig / camera id, or None if it is."""
    if not isinstance(value, str):
        return f"expected a string, got {type(value).__name__}"
    if not value:
        return "expected a non-empty string"
    if len(value) > ID_MAX_LEN:
        return f"expected at most {ID_MAX_LEN} characters, got {len(value)}"
    if value in (".", ".."):
        return f"expected a name, got {value!r}"
    if _ID_RE.fullmatch(value) is None:
        return f"expected only letters, digits, '_', '-' and '.', got {value!r}"
    return None


def check_id(what: str, value: object) -> str:
    """Return `value` if it is a valid rig / camera id, else raise ValueError naming `what`."""
    problem = id_problem(value)
    if problem is not None:
        raise ValueError(f"{what}: {problem}")
    return value  # type: ignore[return-value]


def _rig(rig: str) -> str:
    return f"{ROOT}/{check_id('rig', rig)}"


def cam_key(rig: str, cam_id: str, stream: CamStream | str) -> str:
    """`handtrack/<rig>/cam/<cam_id>/<stream>` for one camera stream."""
    return f"{_rig(rig)}/cam/{check_id('cam_id', cam_id)}/{CamStream(stream).value}"


def cam_frame(rig: str, cam_id: str) -> str:
    return cam_key(rig, cam_id, CamStream.FRAME)


def cam_features(rig: str, cam_id: str) -> str:
    return cam_key(rig, cam_id, CamStream.FEATURES)


def cam_info(rig: str, cam_id: str) -> str:
    return cam_key(rig, cam_id, CamStream.INFO)


def cams_all(rig: str, stream: CamStream | str) -> str:
    """`handtrack/<rig>/cam/*/<stream>`: one stream of every camera of the rig."""
    return f"{_rig(rig)}/cam/*/{CamStream(stream).value}"


def alive_cam(rig: str, cam_id: str) -> str:
    """Liveliness token of one camera agent."""
    return f"{_rig(rig)}/alive/cam/{check_id('cam_id', cam_id)}"


def alive_cams(rig: str) -> str:
    """Liveliness tokens of every camera agent of the rig."""
    return f"{_rig(rig)}/alive/cam/*"


def _hand(base: str, hand_id: str | None) -> str:
    return base if hand_id is None else f"{base}/{check_id('hand_id', hand_id)}"


def reference_pose(rig: str, hand_id: str | None = None) -> str:
    """Ground-truth hand pose (simulated glove or a real data glove); `hand_id` for a further hand."""
    return _hand(f"{_rig(rig)}/reference/pose", hand_id)


def fusion_pose(rig: str, hand_id: str | None = None) -> str:
    """The fused pose of the rig's first hand, or with `hand_id` of a further hand."""
    return _hand(f"{_rig(rig)}/fusion/pose", hand_id)


def fusion_status(rig: str) -> str:
    return f"{_rig(rig)}/fusion/status"


def gesture_event(rig: str, hand_id: str | None = None) -> str:
    """One message per recognised dynamic gesture (gesture-service)."""
    return _hand(f"{_rig(rig)}/gesture/event", hand_id)


def gesture_state(rig: str, hand_id: str | None = None) -> str:
    """The current static posture, at the pose rate (gesture-service)."""
    return _hand(f"{_rig(rig)}/gesture/state", hand_id)


def reference_pose_all(rig: str) -> str:
    """Every hand's reference pose: `handtrack/<rig>/reference/pose/**` (the bare key included)."""
    return f"{reference_pose(rig)}/**"


def fusion_pose_all(rig: str) -> str:
    """Every hand's fused pose: `handtrack/<rig>/fusion/pose/**` (the bare key included)."""
    return f"{fusion_pose(rig)}/**"


def gesture_event_all(rig: str) -> str:
    return f"{gesture_event(rig)}/**"


def gesture_state_all(rig: str) -> str:
    return f"{gesture_state(rig)}/**"


def rig_all(rig: str) -> str:
    """`handtrack/<rig>/**`: everything of one rig (what the recorder subscribes to)."""
    return f"{_rig(rig)}/**"


_CAM_STREAMS: frozenset[str] = frozenset(s.value for s in CamStream)
_FIXED_TAILS: dict[tuple[str, str], KeyKind] = {
    ("reference", "pose"): KeyKind.REFERENCE_POSE,
    ("fusion", "pose"): KeyKind.FUSION_POSE,
    ("fusion", "status"): KeyKind.FUSION_STATUS,
    ("gesture", "event"): KeyKind.GESTURE_EVENT,
    ("gesture", "state"): KeyKind.GESTURE_STATE,
}


def parse_key(key: str) -> ParsedKey:
    """Split a concrete handtrack key into (rig, kind, cam_id or None).

    Raises ValueError for anything else (wildcards, foreign keys, bad ids).
    """
    if not isinstance(key, str):
        raise ValueError(f"key: expected a string, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ValueError(f"key {key!r}: expected 'handtrack/<rig>/...'")
    rig = parts[1]
    problem = id_problem(rig)
    if problem is not None:
        raise ValueError(f"key {key!r}: rig: {problem}")
    tail = parts[2:]
    if len(tail) == 3 and tail[0] == "cam" and tail[2] in _CAM_STREAMS:
        kind, cam_id = KeyKind(tail[2]), tail[1]
    elif len(tail) == 3 and tail[0] == "alive" and tail[1] == "cam":
        kind, cam_id = KeyKind.ALIVE_CAM, tail[2]
    elif len(tail) == 2 and tuple(tail) in _FIXED_TAILS:
        return ParsedKey(rig, _FIXED_TAILS[(tail[0], tail[1])], None)
    elif len(tail) == 3 and _FIXED_TAILS.get((tail[0], tail[1])) in HAND_KINDS:
        problem = id_problem(tail[2])
        if problem is not None:
            raise ValueError(f"key {key!r}: hand_id: {problem}")
        return ParsedKey(rig, _FIXED_TAILS[(tail[0], tail[1])], None, tail[2])
    else:
        raise ValueError(f"key {key!r}: not a handtrack stream key")
    problem = id_problem(cam_id)
    if problem is not None:
        raise ValueError(f"key {key!r}: cam_id: {problem}")
    return ParsedKey(rig, kind, cam_id)


def parse_stream_key(key: str) -> ParsedKey:
    """`parse_key` for a sample's key: also a ValueError for keys that carry no messages.

    The one key check of every consumer (fusion, recorder): a failure is `unknown_key`.
    """
    parsed = parse_key(key)
    if parsed.kind not in MESSAGE_KINDS:
        raise ValueError(f"key {key!r}: a {parsed.kind.value} key carries no messages")
    return parsed
