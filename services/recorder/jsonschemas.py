"""JSON schemas of the recorder's JSON channels (MCAP schema encoding `jsonschema`).

Every JSON channel of a recording stores its schema (draft 2020-12) in the file, so
Foxglove's Plot panel can list the fields and a third party can validate the messages.
Each entry below is `schema name -> schema`; `TOPIC_SCHEMAS` maps a topic (or a
per-camera topic pattern) to its schema name. Pure data: no I/O.
"""

from __future__ import annotations

from typing import Any

from common.hand_model import JOINT_DOF_NAMES
from common.messages import FusionMode, TrackStatus

DRAFT = "https://json-schema.org/draft/2020-12/schema"

_INT_NS = {"type": "integer", "minimum": 0, "description": "nanoseconds since the Unix epoch (UTC)"}


def _number(description: str, minimum: float | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "number", "description": description}
    if minimum is not None:
        out["minimum"] = minimum
    return out


def _object(properties: dict[str, Any], description: str,
            required: list[str] | None = None) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "properties": properties,
        "required": list(properties) if required is None else required,
        "additionalProperties": False,
    }


def _vec3(description: str, unit: str) -> dict[str, Any]:
    return _object({axis: _number(f"{axis} ({unit})") for axis in "xyz"}, description)


def _joints(description: str, unit: str, minimum: float | None = None) -> dict[str, Any]:
    return _object({name: _number(f"{name} ({unit})", minimum) for name in JOINT_DOF_NAMES}, description)


def _map_of(value: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "object", "description": description, "additionalProperties": value}


def _schema(title: str, description: str, properties: dict[str, Any],
            required: list[str] | None = None) -> dict[str, Any]:
    return {"$schema": DRAFT, "title": title, **_object(properties, description, required)}


_TIMINGS = _map_of(_number("milliseconds", 0.0), "processing time per stage (ms)")
_STATUS = {"type": "string", "enum": [s.value for s in TrackStatus], "description": "tracking status"}

HAND_JOINTS = _schema(
    "handtrack.HandJoints",
    "The fused hand pose (fusion/pose) as plottable numbers; log time = t_capture_ns.",
    {
        "t_capture_ns": _INT_NS,
        "seq": {"type": "integer", "minimum": 0},
        "status": _STATUS,
        "mode": {"type": "string", "enum": [m.value for m in FusionMode]},
        "frame_id": {"type": "string", "description": "frame of the root pose (world or a camera id)"},
        "root_position_m": _vec3("hand root position in frame_id", "m"),
        "root_rotvec_rad": _vec3("hand root rotation vector (root -> frame_id)", "rad"),
        "root_quat_xyzw": _object({k: _number(k) for k in "xyzw"}, "hand root orientation, unit quaternion"),
        "joints_rad": _joints("the 20 finger angles", "rad"),
    },
)

REFERENCE_JOINTS = _schema(
    "handtrack.ReferenceJoints",
    "The reference (ground-truth) hand pose (reference/pose); log time = t_capture_ns.",
    {
        "t_capture_ns": _INT_NS,
        "frame_id": {"type": "string"},
        "source": {"type": "string"},
        "root_position_m": _vec3("reference root position in frame_id", "m"),
        "root_rotvec_rad": _vec3("reference root rotation vector (root -> frame_id)", "rad"),
        "joints_rad": _joints("the 20 finger angles", "rad"),
    },
)

POSE_ERRORS = _schema(
    "handtrack.PoseErrors",
    "Fused pose minus reference pose, matched by t_capture_ns; log time = the pose's t_capture_ns.",
    {
        "t_capture_ns": _INT_NS,
        "reference_t_capture_ns": _INT_NS,
        "status": _STATUS,
        "joint_error_rad": _joints("fused minus reference, per finger DOF (signed)", "rad"),
        "joint_abs_error_normalized": _joints(
            "|fused - reference| divided by the DOF's dynamic range (paper Fig. 8)", "fraction of range",
            0.0),
        "mean_abs_joint_error_rad": _number("mean |error| over the 20 finger DOF (rad)", 0.0),
        "max_abs_joint_error_rad": _number("max |error| over the 20 finger DOF (rad)", 0.0),
        "mean_abs_joint_error_normalized": _number("mean normalised |error| over the 20 finger DOF", 0.0),
        "root_rotation_error_rad": {
            "type": ["number", "null"], "minimum": 0.0,
            "description": "angle between fused and reference root orientation (rad); null when the two "
                           "frames cannot be related (a camera frame without extrinsics)"},
        "root_position_error_m": {
            "type": ["number", "null"], "minimum": 0.0,
            "description": "distance between fused and reference root positions (m); null as above"},
    },
)

FUSION_STATUS = _schema(
    "handtrack.FusionStatus",
    "Health of the fusion service (fusion/status): monotonic counters, camera states, details.",
    {
        "t_publish_ns": _INT_NS,
        "service": {"type": "string"},
        "counters": _map_of({"type": "integer", "minimum": 0}, "monotonic totals since start"),
        "cameras": _map_of({"type": "string"}, "state of each camera"),
        "detail": _map_of({"type": ["number", "string"]}, "other diagnostics"),
    },
)

FUSION_DIAGNOSTICS = _schema(
    "handtrack.FusionDiagnostics",
    "Per-pose diagnostics of fusion (fusion/pose): latency, timings, hypotheses; log time = t_capture_ns.",
    {
        "t_capture_ns": _INT_NS,
        "seq": {"type": "integer", "minimum": 0},
        "status": _STATUS,
        "latency_ms": _number("t_publish_ns - t_capture_ns of the pose (ms)"),
        "hypotheses": {"type": "integer", "minimum": 0},
        "log_score": _number("log-probability of the chosen hypothesis"),
        "n_cameras": {"type": "integer", "minimum": 0},
        "cameras_used": {"type": "array", "items": {"type": "string"}},
        "timings_ms": _TIMINGS,
    },
)

CAMERA_DIAGNOSTICS = _schema(
    "handtrack.CameraDiagnostics",
    "Per-frame diagnostics of a camera agent (cam/<id>/features); log time = t_capture_ns.",
    {
        "cam_id": {"type": "string"},
        "seq": {"type": "integer", "minimum": 0},
        "t_capture_ns": _INT_NS,
        "latency_ms": _number("t_publish_ns - t_capture_ns of the features (ms)"),
        "markers": {"type": "integer", "minimum": 0},
        "fingertips": {"type": "integer", "minimum": 0},
        "hand_found": {"type": "boolean", "description": "a hand ROI was segmented"},
        "ideal": {"type": "boolean"},
        "timings_ms": _TIMINGS,
    },
)

_COUNTS = _map_of({"type": "integer", "minimum": 0}, "count per Zenoh key")

RECORDER_STATS = _schema(
    "handtrack.RecorderStats",
    "The recorder's own counters, cumulative since start, written about once a second.",
    {
        "t_ns": _INT_NS,
        "uptime_s": _number("seconds since the recorder started", 0.0),
        "received": {"type": "integer", "minimum": 0, "description": "samples received from Zenoh"},
        "recorded": {"type": "integer", "minimum": 0, "description": "raw messages written"},
        "dropped": {"type": "integer", "minimum": 0,
                    "description": "samples dropped because the write queue was full (slow disk)"},
        "invalid": {"type": "integer", "minimum": 0,
                    "description": "samples not written because they are not valid handtrack messages"},
        "queue_depth": {"type": "integer", "minimum": 0},
        "queue_max_depth": {"type": "integer", "minimum": 0},
        "queue_bytes": {"type": "integer", "minimum": 0},
        "file_bytes": {"type": "integer", "minimum": 0},
        "write_mb_per_s": _number("file bytes per second since start (MB/s)", 0.0),
        "view_errors": {"type": "integer", "minimum": 0,
                        "description": "messages whose Foxglove view could not be built (raw still written)"},
        "dropped_by_topic": _COUNTS,
        "invalid_by_topic": _COUNTS,
        "invalid_by_reason": _map_of({"type": "integer", "minimum": 0}, "count per drop reason"),
        "seq_gaps_by_topic": _map_of({"type": "integer", "minimum": 0},
                                     "samples missing from a stream's seq (lost before the recorder)"),
        "hands_by_topic": _map_of(_object({
            "key_hand_id": {"type": ["string", "null"],
                            "description": "the key's /<hand_id> chunk (null: the bare key, the first hand)"},
            "hand_id": {"type": ["string", "null"], "description": "the messages' hand_id (null: not said)"},
            "side": {"type": ["string", "null"], "description": "right / left (null: not said)"},
        }, "one hand's stream"), "every per-hand stream seen (pose, reference, gesture), by key"),
    },
)

LIVELINESS = _schema(
    "handtrack.Liveliness",
    "A camera agent's liveliness token appeared (alive true) or disappeared (alive false).",
    {"key": {"type": "string"}, "cam_id": {"type": ["string", "null"]}, "alive": {"type": "boolean"}},
)

GESTURE_STATE = _schema(
    "handtrack.GestureState",
    "The static posture of gesture-service (gesture/state), one per pose; log time = t_capture_ns.",
    {
        "t_capture_ns": _INT_NS,
        "pose_seq": {"type": "integer", "minimum": 0},
        "posture": {"type": "string", "description": "posture name, or none"},
        "posture_index": {"type": "integer", "minimum": -1,
                          "description": "index of the posture in the recogniser's list (-1: none), to plot"},
        "confidence": _number("0..1", 0.0),
        "count": {"type": "integer", "minimum": 0, "maximum": 5, "description": "the number shown (0: none)"},
        "flexion": _object({f: _number(f"{f} flexion (0 open, 1 fist)") for f in
                            ("thumb", "index", "middle", "ring", "little")}, "flexion per finger"),
        "pinch": _number("thumb-index closeness (0 apart, 1 touching)", 0.0),
        "moving": {"type": "boolean", "description": "inside a movement segment"},
    },
)

GESTURE_EVENT = _schema(
    "handtrack.GestureEvent",
    "A recognised dynamic gesture (gesture/event); log time = t_capture_ns of the pose that completed it.",
    {
        "t_capture_ns": _INT_NS,
        "seq": {"type": "integer", "minimum": 0},
        "name": {"type": "string"},
        "t_start_ns": _INT_NS,
        "t_end_ns": _INT_NS,
        "duration_s": _number("t_end_ns - t_start_ns (s)", 0.0),
        "confidence": _number("0..1", 0.0),
        "distance": _number("DTW distance to the nearest template", 0.0),
        "n_poses": {"type": "integer", "minimum": 1},
        "first_pose_seq": {"type": "integer", "minimum": 0},
        "last_pose_seq": {"type": "integer", "minimum": 0},
    },
)

SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s
    for s in (HAND_JOINTS, REFERENCE_JOINTS, POSE_ERRORS, FUSION_STATUS, FUSION_DIAGNOSTICS,
              CAMERA_DIAGNOSTICS, RECORDER_STATS, LIVELINESS, GESTURE_STATE, GESTURE_EVENT)
}

__all__ = ["SCHEMAS"]
