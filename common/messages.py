"""Every handtrack message and its one wire codec: msgpack maps, version `v`, type `type`.

The wire format is specified field by field in docs/protocol.md; this module is its
reference implementation. Layers: the frozen dataclasses below are the data model
(validated on construction, so a message that exists is a valid message); `to_wire()`
gives the msgpack map, `encode()` its bytes; `decode(payload)` is the only way back.

Rules shared by all messages:
- top-level map with `v` (int, == PROTOCOL_VERSION) and `type` (a MsgType string);
  unknown extra keys are ignored (a newer producer may add optional fields without
  bumping `v`); removing, renaming or changing the meaning of a field bumps `v`.
- timestamps are integer nanoseconds, wall clock (UTC, Unix epoch), meaning in the name.
- arrays travel as `{"dtype": "<f8", "shape": [...], "data": <raw little-endian bytes>}`.
- floats must be finite everywhere (no NaN, no inf).
- every failure raises MessageError(reason, detail), `reason` a short code (Reason)
  that services use as a drop-counter key.

No zenoh here: the codec runs offline (recorder replay, tests, re-processing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

import cv2
import msgpack
import numpy as np

from common.camera import DIST_LENGTHS, CameraModel, rigid_transform_problem
from common.geometry import matrix_to_quat_xyzw, matrix_to_rotvec, quat_xyzw_to_matrix, rotvec_to_matrix
from common.hand_model import FINGERS, JOINT_DOF_NAMES, N_DOF
from common.keys import id_problem

PROTOCOL_VERSION = 1


# --- closed sets of wire strings -----------------------------------------------------------


class Reason(StrEnum):
    """Why a payload was rejected; the keys of drop counters."""

    TOO_LARGE = "too_large"  # payload (or a field) bigger than its limit
    NOT_MSGPACK = "not_msgpack"  # not bytes, not msgpack, trailing bytes, or not a map
    BAD_VERSION = "bad_version"  # `v` missing or not PROTOCOL_VERSION
    WRONG_TYPE = "wrong_type"  # `type` missing, unknown, or not the expected one
    BAD_FIELD = "bad_field"  # a field missing, of the wrong type or out of range
    BAD_ARRAY = "bad_array"  # an array map with a bad dtype, shape or data length
    BAD_TIME = "bad_time"  # a stamp too far ahead of the receiver's clock, or t_publish < t_capture
    KEY_MISMATCH = "key_mismatch"  # (transport) a camera's message on another camera's key
    UNKNOWN_KEY = "unknown_key"  # (transport) a key that is not a handtrack stream key (bad id chunk)
    TOO_MANY_CAMERAS = "too_many_cameras"  # (consumer) a new camera id while the camera table is full


class MsgType(StrEnum):
    FRAME = "frame"
    FEATURES = "features"
    CAMERA_INFO = "camera_info"
    REFERENCE_POSE = "reference_pose"
    POSE = "pose"
    STATUS = "status"
    GESTURE_EVENT = "gesture_event"
    GESTURE_STATE = "gesture_state"


class ImageEncoding(StrEnum):
    JPEG = "jpeg"
    PNG = "png"


class FusionMode(StrEnum):
    SINGLE = "single"
    TYPE1 = "type1"
    TYPE2 = "type2"


class TrackStatus(StrEnum):
    TRACKING = "tracking"  # estimated from this frame set's observations
    PREDICTED = "predicted"  # marker lost: extrapolated by the predictor (paper eq 10)
    LOST = "lost"  # marker lost for longer than the prediction horizon; pose is stale


class ArrayDtype(StrEnum):
    """The dtypes an array map may carry (numpy `dtype.str` spelling, little endian)."""

    F8 = "<f8"
    F4 = "<f4"
    I4 = "<i4"
    U2 = "<u2"
    U1 = "|u1"
    B1 = "|b1"


_NP_DTYPES: dict[str, np.dtype] = {d.value: np.dtype(d.value) for d in ArrayDtype}

MIB = 1 << 20
KIB = 1 << 10
# A VGA JPEG is ~50-150 KiB and a 4K one ~1-3 MiB: 8 MiB leaves room and bounds memory.
MAX_PAYLOAD_BYTES: dict[MsgType, int] = {
    MsgType.FRAME: 8 * MIB,
    # ROI mask + edge PNGs of a full 1080p frame are < 600 KiB; the rest is a few KiB.
    MsgType.FEATURES: 2 * MIB,
    MsgType.CAMERA_INFO: 256 * KIB,
    MsgType.REFERENCE_POSE: 256 * KIB,
    MsgType.POSE: 256 * KIB,
    MsgType.STATUS: 256 * KIB,
    MsgType.GESTURE_EVENT: 16 * KIB,  # a name, four stamps and a few numbers: < 1 KiB
    MsgType.GESTURE_STATE: 16 * KIB,
}
MAX_ANY_PAYLOAD_BYTES = max(MAX_PAYLOAD_BYTES.values())

# Bounds on sizes (a malicious or buggy peer must not make a service allocate unboundedly).
MAX_IMAGE_SIDE_PX = 16384  # larger than any camera sensor we expect (16K)
MAX_MARKERS = 64  # the glove carries 2 palm markers; 64 leaves room for calibration boards
MAX_FINGERTIPS = 64  # fingertip candidates after blob filtering; 5 real ones plus clutter
MAX_MAP_ENTRIES = 256  # timings, counters, status details, cameras
MAX_CAMERAS = 64
NAME_MAX_LEN = 64  # map keys and short names
TEXT_MAX_LEN = 256  # free text (`source`, status detail strings)
MAX_ARRAY_NDIM = 8
_SMALL_ARRAY = 64  # arrays up to this size are checked element-wise in Python (decode speed)
INT63_MAX = (1 << 63) - 1  # timestamps and sequence numbers fit a signed 64-bit integer
# The largest OpenCV predefined ArUco dictionary (DICT_7X7_1000) has 1000 ids.
MARKER_ID_MAX = 999
# Feature pixels may fall slightly outside the image: sub-pixel corner fits at the border.
PIXEL_MARGIN_PX = 16.0
# Hands are tracked in a room; 100 m catches unit mistakes (a pose sent in mm instead of m).
MAX_POSITION_M = 100.0
# Rotation vectors longer than 2 pi are a unit mistake (degrees sent as radians).
MAX_ROTVEC_RAD = 2.0 * math.pi
# Quaternion norm tolerance: float32 producers normalise to ~1e-7; 1e-4 flags real errors.
QUAT_NORM_TOL = 1e-4
# Class probabilities must sum to 1; 1e-3 accepts float32 classifiers' rounding.
PROB_SUM_TOL = 1e-3
# Timings are informational; 1 hour bounds unit mistakes (ns sent as ms).
MAX_TIMING_MS = 3.6e6
# Clock skew a receiver accepts: a stamp later than its own clock + this is `bad_time`. NTP
# keeps LAN clocks within milliseconds, and frames whose clocks differ by more than the 5 ms
# sync tolerance cannot pair anyway; each second allowed is a second one bad stamp can hold
# up frame sets (fusion pairs on t_capture_ns), so 1 s. Old stamps are never bad_time.
DEFAULT_MAX_FUTURE_NS = 1_000_000_000
ARRAY_KEYS = frozenset({"dtype", "shape", "data"})

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"


class MessageError(ValueError):
    """A payload or a message field is invalid. `reason` is a Reason code, `detail` text."""

    def __init__(self, reason: Reason | str, detail: str):
        self.reason = Reason(reason)
        self.detail = detail
        super().__init__(f"{self.reason.value}: {detail}")


# --- field validators (raise MessageError naming the field) --------------------------------


def _bad(name: str, expected: str, got: Any = None) -> MessageError:
    got_txt = "" if got is None else f", got {_short(got)}"
    return MessageError(Reason.BAD_FIELD, f"{name}: expected {expected}{got_txt}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _int(name: str, value: Any, lo: int = 0, hi: int = INT63_MAX) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise _bad(name, "an integer", type(value).__name__)
    value = int(value)
    if not lo <= value <= hi:
        raise _bad(name, f"an integer in [{lo}, {hi}]", value)
    return value


def _float(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _bad(name, "a number", type(value).__name__)
    value = float(value)
    if not math.isfinite(value):
        raise _bad(name, "a finite number", value)
    if not lo <= value <= hi:
        raise _bad(name, f"a number in [{lo:g}, {hi:g}]", value)
    return value


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise _bad(name, "a boolean", type(value).__name__)
    return bool(value)


def _text(name: str, value: Any, max_len: int = TEXT_MAX_LEN, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise _bad(name, "a string", type(value).__name__)
    if len(value) > max_len:
        raise _bad(name, f"at most {max_len} characters", f"{len(value)} characters")
    if not value and not allow_empty:
        raise _bad(name, "a non-empty string", value)
    if not value.isprintable():
        raise _bad(name, "printable characters", value)
    return value


def _id(name: str, value: Any) -> str:
    problem = id_problem(value)
    if problem is not None:
        raise MessageError(Reason.BAD_FIELD, f"{name}: {problem}")
    return value


def _enum(name: str, value: Any, enum: type[StrEnum]) -> Any:
    try:
        return enum(value)
    except ValueError:
        raise _bad(name, f"one of {[e.value for e in enum]}", value) from None


def _bytes(name: str, value: Any, max_len: int, allow_empty: bool = True) -> bytes:
    if isinstance(value, bytearray | memoryview):
        value = bytes(value)
    if not isinstance(value, bytes):
        raise _bad(name, "bytes (msgpack bin)", type(value).__name__)
    if len(value) > max_len:
        raise MessageError(Reason.TOO_LARGE, f"{name}: {len(value)} bytes > {max_len}")
    if not value and not allow_empty:
        raise _bad(name, "non-empty bytes", value)
    return value


def _array(
    name: str,
    value: Any,
    dtype: ArrayDtype,
    shape: tuple[int | None, ...],
    lo: float = -math.inf,
    hi: float = math.inf,
) -> np.ndarray:
    """A read-only array of `dtype` and `shape` (None: any length); floats finite, in [lo, hi]."""
    want = _NP_DTYPES[dtype]
    if isinstance(value, np.ndarray) and value.dtype == want and not value.flags.writeable:
        arr = value
    else:
        try:
            arr = np.array(value, dtype=want)
        except (TypeError, ValueError) as exc:
            raise MessageError(Reason.BAD_ARRAY, f"{name}: expected an array of {dtype.value}: {exc}") \
                from None
        arr.setflags(write=False)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        txt = ", ".join("n" if s is None else str(s) for s in shape)
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected shape ({txt}), got {arr.shape}")
    if arr.dtype.kind == "f" and arr.size:
        if arr.size <= _SMALL_ARRAY:  # plain Python is ~5x faster than numpy reductions here
            values = arr.ravel().tolist()
            a_min, a_max = min(values), max(values)
            finite = all(map(math.isfinite, values))
        else:
            finite = bool(np.isfinite(arr).all())
            a_min, a_max = (float(arr.min()), float(arr.max())) if finite else (0.0, 0.0)
        if not finite:
            raise _bad(name, "finite values")
        if a_min < lo or a_max > hi:
            raise _bad(name, f"values in [{lo:g}, {hi:g}]", [a_min, a_max])
    return arr


def _float_map(name: str, value: Any, lo: float, hi: float) -> dict[str, float]:
    if not isinstance(value, dict):
        raise _bad(name, "a map of name -> number", type(value).__name__)
    if len(value) > MAX_MAP_ENTRIES:
        raise _bad(name, f"at most {MAX_MAP_ENTRIES} entries", len(value))
    return {
        _text(f"{name} key", k, NAME_MAX_LEN, allow_empty=False): _float(f"{name}[{k!r}]", v, lo, hi)
        for k, v in value.items()
    }


def _sequence(name: str, value: Any, max_len: int) -> tuple:
    if not isinstance(value, list | tuple):
        raise _bad(name, "a list", type(value).__name__)
    if len(value) > max_len:
        raise _bad(name, f"at most {max_len} entries", len(value))
    return tuple(value)


def _check_in_image(name: str, points_px: np.ndarray, width_px: int, height_px: int) -> None:
    lo = -0.5 - PIXEL_MARGIN_PX
    flat = points_px.reshape(-1, 2).tolist()  # a handful of points: Python beats numpy reductions
    us = [p[0] for p in flat]
    vs = [p[1] for p in flat]
    if flat and (
        min(us) < lo or min(vs) < lo or max(us) > width_px - 0.5 + PIXEL_MARGIN_PX
        or max(vs) > height_px - 0.5 + PIXEL_MARGIN_PX
    ):
        raise _bad(name, f"pixels inside the {width_px}x{height_px} image (+{PIXEL_MARGIN_PX:g} px)",
                   points_px.tolist())


def png_header(data: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR; ValueError if not a PNG."""
    if len(data) < 33 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ValueError("not a PNG (bad signature or missing IHDR)")
    return (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"), data[24], data[25])


def _check_binary_png(name: str, data: bytes, roi: tuple[int, int, int, int] | None) -> None:
    """A non-empty mask PNG must be grayscale (1 or 8 bit) and exactly the ROI's size."""
    if not data:
        return
    if roi is None:
        raise _bad(name, "empty bytes when roi_xywh_px is nil")
    try:
        w, h, depth, colour = png_header(data)
    except ValueError as exc:
        raise _bad(name, "a PNG", str(exc)) from None
    if colour != 0 or depth not in (1, 8):
        raise _bad(name, "a grayscale PNG of bit depth 1 or 8", f"colour type {colour}, depth {depth}")
    if (w, h) != (roi[2], roi[3]):
        raise _bad(name, f"the ROI size {roi[2]}x{roi[3]} px", f"{w}x{h} px")


def _image_size(cls_name: str, width_px: Any, height_px: Any) -> tuple[int, int]:
    return (_int(f"{cls_name}.width_px", width_px, 1, MAX_IMAGE_SIDE_PX),
            _int(f"{cls_name}.height_px", height_px, 1, MAX_IMAGE_SIDE_PX))


def _check_camera_header(msg: Any, n: str) -> tuple[int, int]:
    """The fields every per-frame camera message starts with; returns the image size."""
    _set(msg, "cam_id", _id(f"{n}.cam_id", msg.cam_id))
    _set(msg, "seq", _int(f"{n}.seq", msg.seq))
    _set(msg, "t_capture_ns", _int(f"{n}.t_capture_ns", msg.t_capture_ns))
    _set(msg, "t_publish_ns", _int(f"{n}.t_publish_ns", msg.t_publish_ns))
    _check_publish_after_capture(n, msg.t_capture_ns, msg.t_publish_ns)
    w, h = _image_size(n, msg.width_px, msg.height_px)
    _set(msg, "width_px", w)
    _set(msg, "height_px", h)
    return w, h


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _check_publish_after_capture(n: str, t_capture_ns: int, t_publish_ns: int) -> None:
    if t_publish_ns < t_capture_ns:
        raise MessageError(Reason.BAD_TIME, f"{n}.t_publish_ns: expected >= t_capture_ns {t_capture_ns}, "
                                            f"got {t_publish_ns}")


def _stamp(value: Any) -> int | None:
    """An int timestamp in range, else None (left to the field checks: bad_field)."""
    if type(value) is int and 0 <= value <= INT63_MAX:
        return value
    return None


def check_header(obj: dict, key_cam_id: str | None = None, now_ns: int | None = None,
                 max_future_ns: int = DEFAULT_MAX_FUTURE_NS) -> None:
    """The cheap checks of a decoded top-level map, before its fields are built.

    `key_cam_id`: a str `cam_id` that differs is `key_mismatch`. Stamps (`t_capture_ns`,
    `t_publish_ns`, when ints in range) later than `now_ns + max_future_ns` (the receiver's
    wall clock; None: no clock check) or `t_publish_ns < t_capture_ns` are `bad_time`.
    Anything else wrong is left to the field checks.
    """
    if key_cam_id is not None:
        got = obj.get("cam_id")
        if isinstance(got, str) and got != key_cam_id:
            raise MessageError(Reason.KEY_MISMATCH,
                               f"cam_id {_short(got)} published on camera {key_cam_id!r}")
    t_cap, t_pub = _stamp(obj.get("t_capture_ns")), _stamp(obj.get("t_publish_ns"))
    if now_ns is not None:
        limit = now_ns + max_future_ns
        for name, t in (("t_capture_ns", t_cap), ("t_publish_ns", t_pub)):
            if t is not None and t > limit:
                raise MessageError(Reason.BAD_TIME, f"{name}: {(t - now_ns) / 1e9:.3g} s ahead of this "
                                                    f"receiver's clock (at most {max_future_ns / 1e9:g} s); "
                                                    f"synchronise the clocks (NTP/PTP)")
    if t_cap is not None and t_pub is not None and t_pub < t_cap:
        raise MessageError(Reason.BAD_TIME, f"t_publish_ns {t_pub} < t_capture_ns {t_cap}")


# --- array maps ------------------------------------------------------------------------------


def array_to_wire(arr: np.ndarray, dtype: ArrayDtype) -> dict[str, Any]:
    """The array map of `arr` converted to `dtype`: {"dtype", "shape", "data"}."""
    a = np.ascontiguousarray(arr, dtype=_NP_DTYPES[dtype])
    return {"dtype": dtype.value, "shape": list(a.shape), "data": a.tobytes()}


def array_from_wire(name: str, obj: Any, dtype: ArrayDtype) -> np.ndarray:
    """Read-only array from an array map; MessageError(bad_array) unless it is exactly `dtype`."""
    if not isinstance(obj, dict):
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected an array map {{dtype, shape, data}}, "
                                             f"got {type(obj).__name__}")
    if len(obj) != 3 or not ARRAY_KEYS.issuperset(obj):
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected exactly the keys dtype, shape, data, "
                                             f"got {_short(sorted(map(str, obj)))}")
    got_dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if got_dtype != dtype.value:
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected dtype {dtype.value!r}, "
                                             f"got {_short(got_dtype)}")
    if (
        not isinstance(shape, list) or len(shape) > MAX_ARRAY_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= INT63_MAX for s in shape)
    ):
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected shape as a list of at most "
                                             f"{MAX_ARRAY_NDIM} non-negative integers, got {_short(shape)}")
    if not isinstance(data, bytes):
        raise MessageError(Reason.BAD_ARRAY, f"{name}: expected data as bytes (msgpack bin), "
                                             f"got {type(data).__name__}")
    np_dtype = _NP_DTYPES[dtype]
    want = math.prod(shape) * np_dtype.itemsize
    if len(data) != want:
        raise MessageError(Reason.BAD_ARRAY, f"{name}: shape {shape} of {dtype.value} needs {want} bytes, "
                                             f"got {len(data)}")
    if dtype is ArrayDtype.B1 and data and max(data) > 1:
        raise MessageError(Reason.BAD_ARRAY, f"{name}: booleans must be bytes 0 or 1")
    return np.frombuffer(data, dtype=np_dtype).reshape(shape)


class _Wire:
    """Field access on a decoded msgpack map; errors name the field."""

    __slots__ = ("m", "where")

    def __init__(self, m: Any, where: str):
        if not isinstance(m, dict):
            raise _bad(where, "a map", type(m).__name__)
        self.m = m
        self.where = where

    def __getitem__(self, key: str) -> Any:
        try:
            return self.m[key]
        except KeyError:
            raise MessageError(Reason.BAD_FIELD, f"{self.where}.{key}: missing") from None

    def get(self, key: str, default: Any = None) -> Any:
        """An optional field (added compatibly): `default` when absent."""
        return self.m.get(key, default)

    def array(self, key: str, dtype: ArrayDtype, optional: bool = False) -> np.ndarray | None:
        value = self[key]
        if value is None and optional:
            return None
        return array_from_wire(f"{self.where}.{key}", value, dtype)


# --- mask PNG helpers ---------------------------------------------------------------------------


def encode_mask_png(mask: np.ndarray) -> bytes:
    """Binary mask (H, W) uint8 or bool of 0/1 -> 1-bit grayscale PNG bytes (lossless)."""
    m = np.asarray(mask)
    if m.ndim != 2 or m.size == 0:
        raise ValueError(f"mask: expected a non-empty (H, W) array, got shape {m.shape}")
    if m.dtype == np.bool_:
        m = m.view(np.uint8)
    elif m.dtype != np.uint8:
        raise ValueError(f"mask: expected dtype uint8 or bool, got {m.dtype}")
    elif m.max() > 1:
        raise ValueError(f"mask: expected values 0 and 1, got max {int(m.max())}")
    ok, buf = cv2.imencode(".png", m * np.uint8(255), [cv2.IMWRITE_PNG_BILEVEL, 1])
    if not ok:
        raise ValueError(f"mask: cv2.imencode failed for shape {m.shape}")
    return buf.tobytes()


def decode_mask_png(data: bytes, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """PNG bytes -> (H, W) uint8 array of 0/1 (any nonzero pixel is 1).

    Raises MessageError(bad_field) if the bytes are not a grayscale PNG or its shape is
    not `expected_shape` (H, W).
    """
    try:
        w, h, depth, colour = png_header(data)
    except ValueError as exc:
        raise _bad("mask PNG", "a PNG", str(exc)) from None
    if colour != 0 or depth not in (1, 8):
        raise _bad("mask PNG", "a grayscale PNG of bit depth 1 or 8", f"colour type {colour}, depth {depth}")
    if expected_shape is not None and (h, w) != tuple(expected_shape):
        raise _bad("mask PNG", f"shape {tuple(expected_shape)}", (h, w))
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != (h, w):
        raise _bad("mask PNG", "a decodable PNG")
    return (img > 0).view(np.uint8)


# --- messages ------------------------------------------------------------------------------------


class _Message:
    """Shared wire behaviour. Subclasses set TYPE and implement `_fields` / `_from_fields`."""

    TYPE: ClassVar[MsgType]

    def _fields(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def _from_fields(cls, w: _Wire) -> _Message:
        raise NotImplementedError

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map: {"v": 1, "type": ..., fields...}; only msgpack-native values."""
        return {"v": PROTOCOL_VERSION, "type": self.TYPE.value, **self._fields()}

    def encode(self) -> bytes:
        payload = msgpack.packb(self.to_wire(), use_bin_type=True)
        limit = MAX_PAYLOAD_BYTES[self.TYPE]
        if len(payload) > limit:
            raise MessageError(Reason.TOO_LARGE, f"{self.TYPE.value}: {len(payload)} bytes > {limit}")
        return payload

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_wire() == other.to_wire()  # type: ignore[attr-defined]

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class FrameMsg(_Message):
    """One compressed camera image (`handtrack/<rig>/cam/<cam_id>/frame`)."""

    TYPE: ClassVar[MsgType] = MsgType.FRAME
    cam_id: str
    seq: int
    t_capture_ns: int
    t_publish_ns: int
    width_px: int
    height_px: int
    encoding: ImageEncoding
    data: bytes

    def __post_init__(self) -> None:
        n = "frame"
        w, h = _check_camera_header(self, n)
        enc = _enum(f"{n}.encoding", self.encoding, ImageEncoding)
        _set(self, "encoding", enc)
        data = _bytes(f"{n}.data", self.data, MAX_PAYLOAD_BYTES[MsgType.FRAME], allow_empty=False)
        _set(self, "data", data)
        if enc is ImageEncoding.JPEG and not data.startswith(JPEG_SIGNATURE):
            raise _bad(f"{n}.data", "JPEG bytes (starting FF D8 FF)", data[:8])
        if enc is ImageEncoding.PNG:
            try:
                pw, ph, _, _ = png_header(data)
            except ValueError as exc:
                raise _bad(f"{n}.data", "PNG bytes", str(exc)) from None
            if (pw, ph) != (w, h):
                raise _bad(f"{n}.data", f"a {w}x{h} px PNG", f"{pw}x{ph} px")

    def _fields(self) -> dict[str, Any]:
        return {
            "cam_id": self.cam_id, "seq": self.seq, "t_capture_ns": self.t_capture_ns,
            "t_publish_ns": self.t_publish_ns, "width_px": self.width_px, "height_px": self.height_px,
            "encoding": self.encoding.value, "data": self.data,
        }

    @classmethod
    def _from_fields(cls, w: _Wire) -> FrameMsg:
        return cls(w["cam_id"], w["seq"], w["t_capture_ns"], w["t_publish_ns"], w["width_px"],
                   w["height_px"], w["encoding"], w["data"])


@dataclass(frozen=True, eq=False)
class MarkerObs:
    """One decoded square palm marker: ArUco id and its 4 corners (px), ArUco corner order."""

    marker_id: int
    corners_px: np.ndarray  # (4, 2) f8

    def __post_init__(self) -> None:
        _set(self, "marker_id", _int("marker.marker_id", self.marker_id, 0, MARKER_ID_MAX))
        _set(self, "corners_px", _array("marker.corners_px", self.corners_px, ArrayDtype.F8, (4, 2)))

    __eq__ = _Message.__eq__
    __hash__ = None  # type: ignore[assignment]

    def to_wire(self) -> dict[str, Any]:
        return {"marker_id": self.marker_id, "corners_px": array_to_wire(self.corners_px, ArrayDtype.F8)}

    @classmethod
    def from_wire(cls, obj: Any, where: str = "marker") -> MarkerObs:
        w = _Wire(obj, where)
        return cls(w["marker_id"], w.array("corners_px", ArrayDtype.F8))


@dataclass(frozen=True, eq=False)
class FingertipObs:
    """One fingertip-marker candidate: blob centre (px), area (px^2), class probabilities.

    `class_probs` (5,) in FINGERS order (thumb, index, middle, ring, little), sums to 1;
    `label` is the decided finger index 0..4, or -1 when undecided.
    """

    center_px: np.ndarray  # (2,) f8
    area_px: float
    class_probs: np.ndarray  # (5,) f8
    label: int = -1

    def __post_init__(self) -> None:
        _set(self, "center_px", _array("fingertip.center_px", self.center_px, ArrayDtype.F8, (2,)))
        _set(self, "area_px", _float("fingertip.area_px", self.area_px, 0.0, float(MAX_IMAGE_SIDE_PX) ** 2))
        probs = _array("fingertip.class_probs", self.class_probs, ArrayDtype.F8, (len(FINGERS),), 0.0, 1.0)
        total = math.fsum(probs.tolist())
        if abs(total - 1.0) > PROB_SUM_TOL:
            raise _bad("fingertip.class_probs", f"a sum of 1 (+-{PROB_SUM_TOL:g})", total)
        _set(self, "class_probs", probs)
        _set(self, "label", _int("fingertip.label", self.label, -1, len(FINGERS) - 1))

    __eq__ = _Message.__eq__
    __hash__ = None  # type: ignore[assignment]

    def to_wire(self) -> dict[str, Any]:
        return {
            "center_px": array_to_wire(self.center_px, ArrayDtype.F8), "area_px": self.area_px,
            "class_probs": array_to_wire(self.class_probs, ArrayDtype.F8), "label": self.label,
        }

    @classmethod
    def from_wire(cls, obj: Any, where: str = "fingertip") -> FingertipObs:
        w = _Wire(obj, where)
        return cls(w.array("center_px", ArrayDtype.F8), w["area_px"], w.array("class_probs", ArrayDtype.F8),
                   w["label"])


def _roi(name: str, value: Any, width_px: int, height_px: int) -> tuple[int, int, int, int] | None:
    if value is None:
        return None
    if not isinstance(value, list | tuple) or len(value) != 4:
        raise _bad(name, "nil or [x, y, w, h]", value)
    x = _int(f"{name}[0]", value[0], 0, width_px - 1)
    y = _int(f"{name}[1]", value[1], 0, height_px - 1)
    w = _int(f"{name}[2]", value[2], 1, width_px - x)
    h = _int(f"{name}[3]", value[3], 1, height_px - y)
    return (x, y, w, h)


@dataclass(frozen=True, eq=False)
class FeaturesMsg(_Message):
    """Per-frame image features of one camera (`.../cam/<cam_id>/features`), paper III-B-1.

    `hand_mask_png` and `edges_png` are binary PNGs cropped to `roi_xywh_px` (empty when
    not computed, always empty when `roi_xywh_px` is None). `ideal` marks the paper's
    Phase 1: features projected from the simulated glove, without images.
    """

    TYPE: ClassVar[MsgType] = MsgType.FEATURES
    cam_id: str
    seq: int
    t_capture_ns: int
    t_publish_ns: int
    width_px: int
    height_px: int
    markers: tuple[MarkerObs, ...] = ()
    fingertips: tuple[FingertipObs, ...] = ()
    roi_xywh_px: tuple[int, int, int, int] | None = None
    hand_mask_png: bytes = b""
    edges_png: bytes = b""
    ideal: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = "features"
        w, h = _check_camera_header(self, n)
        markers = _sequence(f"{n}.markers", self.markers, MAX_MARKERS)
        for i, m in enumerate(markers):
            if not isinstance(m, MarkerObs):
                raise _bad(f"{n}.markers[{i}]", "a MarkerObs", type(m).__name__)
            _check_in_image(f"{n}.markers[{i}].corners_px", m.corners_px, w, h)
        _set(self, "markers", markers)
        tips = _sequence(f"{n}.fingertips", self.fingertips, MAX_FINGERTIPS)
        for i, t in enumerate(tips):
            if not isinstance(t, FingertipObs):
                raise _bad(f"{n}.fingertips[{i}]", "a FingertipObs", type(t).__name__)
            _check_in_image(f"{n}.fingertips[{i}].center_px", t.center_px, w, h)
            if t.area_px > w * h:
                raise _bad(f"{n}.fingertips[{i}].area_px", f"at most the image area {w * h}", t.area_px)
        _set(self, "fingertips", tips)
        roi = _roi(f"{n}.roi_xywh_px", self.roi_xywh_px, w, h)
        _set(self, "roi_xywh_px", roi)
        limit = MAX_PAYLOAD_BYTES[MsgType.FEATURES]
        for name in ("hand_mask_png", "edges_png"):
            data = _bytes(f"{n}.{name}", getattr(self, name), limit)
            _check_binary_png(f"{n}.{name}", data, roi)
            _set(self, name, data)
        _set(self, "ideal", _bool(f"{n}.ideal", self.ideal))
        _set(self, "timings_ms", _float_map(f"{n}.timings_ms", self.timings_ms, 0.0, MAX_TIMING_MS))

    def _fields(self) -> dict[str, Any]:
        return {
            "cam_id": self.cam_id, "seq": self.seq, "t_capture_ns": self.t_capture_ns,
            "t_publish_ns": self.t_publish_ns, "width_px": self.width_px, "height_px": self.height_px,
            "markers": [m.to_wire() for m in self.markers],
            "fingertips": [t.to_wire() for t in self.fingertips],
            "roi_xywh_px": None if self.roi_xywh_px is None else list(self.roi_xywh_px),
            "hand_mask_png": self.hand_mask_png, "edges_png": self.edges_png, "ideal": self.ideal,
            "timings_ms": dict(self.timings_ms),
        }

    @classmethod
    def _from_fields(cls, w: _Wire) -> FeaturesMsg:
        markers = _sequence("features.markers", w["markers"], MAX_MARKERS)
        tips = _sequence("features.fingertips", w["fingertips"], MAX_FINGERTIPS)
        return cls(
            w["cam_id"], w["seq"], w["t_capture_ns"], w["t_publish_ns"], w["width_px"], w["height_px"],
            tuple(MarkerObs.from_wire(m, f"features.markers[{i}]") for i, m in enumerate(markers)),
            tuple(FingertipObs.from_wire(t, f"features.fingertips[{i}]") for i, t in enumerate(tips)),
            w["roi_xywh_px"], w["hand_mask_png"], w["edges_png"], w["ideal"], w["timings_ms"],
        )

    def hand_mask(self) -> np.ndarray | None:
        """The decoded ROI hand mask (h, w) of 0/1, or None if not sent."""
        if not self.hand_mask_png or self.roi_xywh_px is None:
            return None
        return decode_mask_png(self.hand_mask_png, (self.roi_xywh_px[3], self.roi_xywh_px[2]))

    def edges(self) -> np.ndarray | None:
        """The decoded ROI edge map (h, w) of 0/1, or None if not sent."""
        if not self.edges_png or self.roi_xywh_px is None:
            return None
        return decode_mask_png(self.edges_png, (self.roi_xywh_px[3], self.roi_xywh_px[2]))


def _trim_dist(dist: np.ndarray) -> np.ndarray:
    """Shortest OpenCV-valid length (0, 4, 5, 8) that keeps every nonzero coefficient."""
    nonzero = np.flatnonzero(dist)
    last = int(nonzero[-1]) + 1 if nonzero.size else 0
    n = next(k for k in DIST_LENGTHS if k >= last)
    return dist[:n]


@dataclass(frozen=True, eq=False)
class CameraInfoMsg(_Message):
    """Calibration of one camera (`.../cam/<cam_id>/info`), sent on start and periodically.

    `K` (3, 3) has no skew; `dist` has 0, 4, 5 or 8 OpenCV coefficients
    (k1, k2, p1, p2[, k3[, k4, k5, k6]]); `cam2world` (4, 4) or None when unknown.
    """

    TYPE: ClassVar[MsgType] = MsgType.CAMERA_INFO
    cam_id: str
    t_publish_ns: int
    width_px: int
    height_px: int
    K: np.ndarray
    dist: np.ndarray
    cam2world: np.ndarray | None = None
    source: str = ""

    def __post_init__(self) -> None:
        n = "camera_info"
        _set(self, "cam_id", _id(f"{n}.cam_id", self.cam_id))
        _set(self, "t_publish_ns", _int(f"{n}.t_publish_ns", self.t_publish_ns))
        w, h = _image_size(n, self.width_px, self.height_px)
        _set(self, "width_px", w)
        _set(self, "height_px", h)
        K = _array(f"{n}.K", self.K, ArrayDtype.F8, (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 \
                or K[2, 2] != 1:
            raise _bad(f"{n}.K", "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", K.tolist())
        _set(self, "K", K)
        dist = _array(f"{n}.dist", self.dist, ArrayDtype.F8, (None,))
        if dist.shape[0] not in DIST_LENGTHS:
            raise MessageError(Reason.BAD_ARRAY, f"{n}.dist: expected 0, 4, 5 or 8 coefficients, "
                                                 f"got {dist.shape[0]}")
        _set(self, "dist", dist)
        if self.cam2world is not None:
            T = _array(f"{n}.cam2world", self.cam2world, ArrayDtype.F8, (4, 4))
            with np.errstate(over="ignore", invalid="ignore"):  # huge entries: reported, not warned
                problem = rigid_transform_problem(T)
            if problem is not None:
                raise _bad(f"{n}.cam2world", problem)
            _set(self, "cam2world", T)
        _set(self, "source", _text(f"{n}.source", self.source))

    def _fields(self) -> dict[str, Any]:
        return {
            "cam_id": self.cam_id, "t_publish_ns": self.t_publish_ns, "width_px": self.width_px,
            "height_px": self.height_px, "K": array_to_wire(self.K, ArrayDtype.F8),
            "dist": array_to_wire(self.dist, ArrayDtype.F8),
            "cam2world": None if self.cam2world is None else array_to_wire(self.cam2world, ArrayDtype.F8),
            "source": self.source,
        }

    @classmethod
    def _from_fields(cls, w: _Wire) -> CameraInfoMsg:
        return cls(w["cam_id"], w["t_publish_ns"], w["width_px"], w["height_px"], w.array("K", ArrayDtype.F8),
                   w.array("dist", ArrayDtype.F8), w.array("cam2world", ArrayDtype.F8, optional=True),
                   w["source"])

    def to_camera_model(self) -> CameraModel:
        return CameraModel(self.cam_id, self.width_px, self.height_px, self.K, self.dist, self.cam2world)

    @classmethod
    def from_camera_model(cls, cam: CameraModel, t_publish_ns: int, source: str = "",
                          include_extrinsics: bool = True) -> CameraInfoMsg:
        """Message for `cam`; `dist` trimmed to the shortest OpenCV length that keeps its values."""
        return cls(cam.cam_id, t_publish_ns, cam.width_px, cam.height_px, cam.K, _trim_dist(cam.dist),
                   cam.cam2world if include_extrinsics else None, source)


HAND_SIDES = ("right", "left")


def _hand_id(name: str, value: Any) -> str | None:
    return None if value is None else _id(name, value)


def _side(name: str, value: Any) -> str | None:
    if value is not None and value not in HAND_SIDES:
        raise _bad(name, "'right' or 'left'", value)
    return value


def _hand_fields(msg: Any, with_side: bool = True) -> dict[str, Any]:
    """The optional per-hand fields, sent only when set (docs/protocol.md, "Hands")."""
    out = {} if msg.hand_id is None else {"hand_id": msg.hand_id}
    if with_side and msg.side is not None:
        out["side"] = msg.side
    return out


def _check_pose_vector(name: str, value: Any) -> np.ndarray:
    pose = _array(name, value, ArrayDtype.F8, (N_DOF,))
    if np.abs(pose[:3]).max() > MAX_POSITION_M:
        raise _bad(f"{name}[0:3]", f"a root translation within {MAX_POSITION_M:g} m", pose[:3].tolist())
    # A component beyond the bound is checked first: the norm of a huge one overflows (numpy 2.4 warns).
    if np.abs(pose[3:6]).max() > MAX_ROTVEC_RAD or float(np.linalg.norm(pose[3:6])) > MAX_ROTVEC_RAD:
        raise _bad(f"{name}[3:6]", "a rotation vector of norm <= 2 pi rad", pose[3:6].tolist())
    if np.abs(pose[6:]).max() > math.pi:
        raise _bad(f"{name}[6:26]", "finger angles in [-pi, pi] rad", pose[6:].tolist())
    return pose


@dataclass(frozen=True, eq=False)
class ReferencePoseMsg(_Message):
    """Ground-truth hand pose (`handtrack/<rig>/reference/pose`): simulated or data glove.

    `pose` (26,) is the hand-model vector (common.hand_model): root translation (m),
    root rotation vector (rad) of root2<frame_id>, then the 20 finger angles (rad).
    """

    TYPE: ClassVar[MsgType] = MsgType.REFERENCE_POSE
    t_capture_ns: int
    t_publish_ns: int
    frame_id: str
    pose: np.ndarray
    source: str = ""
    hand_id: str | None = None  # None: the rig's only / first hand (older producers)
    side: str | None = None  # "right" / "left", None when not said

    def __post_init__(self) -> None:
        n = "reference_pose"
        _set(self, "t_capture_ns", _int(f"{n}.t_capture_ns", self.t_capture_ns))
        _set(self, "t_publish_ns", _int(f"{n}.t_publish_ns", self.t_publish_ns))
        _check_publish_after_capture(n, self.t_capture_ns, self.t_publish_ns)
        _set(self, "frame_id", _id(f"{n}.frame_id", self.frame_id))
        _set(self, "pose", _check_pose_vector(f"{n}.pose", self.pose))
        _set(self, "source", _text(f"{n}.source", self.source))
        _set(self, "hand_id", _hand_id(f"{n}.hand_id", self.hand_id))
        _set(self, "side", _side(f"{n}.side", self.side))

    def _fields(self) -> dict[str, Any]:
        return {"t_capture_ns": self.t_capture_ns, "t_publish_ns": self.t_publish_ns,
                "frame_id": self.frame_id, "pose": array_to_wire(self.pose, ArrayDtype.F8),
                "source": self.source, **_hand_fields(self)}

    @classmethod
    def _from_fields(cls, w: _Wire) -> ReferencePoseMsg:
        return cls(w["t_capture_ns"], w["t_publish_ns"], w["frame_id"], w.array("pose", ArrayDtype.F8),
                   w["source"], w.get("hand_id"), w.get("side"))


_JOINT_SET = frozenset(JOINT_DOF_NAMES)


@dataclass(frozen=True, eq=False)
class PoseMsg(_Message):
    """The fused hand pose (`handtrack/<rig>/fusion/pose`).

    Root pose is root2<frame_id> (`frame_id` "world" in type2, the reference camera's id
    in single / type1). `joints_rad` has exactly the 20 JOINT_DOF_NAMES.
    """

    TYPE: ClassVar[MsgType] = MsgType.POSE
    t_capture_ns: int
    t_publish_ns: int
    mode: FusionMode
    frame_id: str
    seq: int
    root_position_m: np.ndarray
    root_quat_xyzw: np.ndarray
    joints_rad: dict[str, float]
    status: TrackStatus
    cameras_used: tuple[str, ...] = ()
    hypotheses: int = 0
    log_score: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)
    hand_id: str | None = None  # None: the rig's only / first hand (older producers)
    side: str | None = None  # "right" / "left", None when not said

    def __post_init__(self) -> None:
        n = "pose"
        _set(self, "t_capture_ns", _int(f"{n}.t_capture_ns", self.t_capture_ns))
        _set(self, "t_publish_ns", _int(f"{n}.t_publish_ns", self.t_publish_ns))
        _check_publish_after_capture(n, self.t_capture_ns, self.t_publish_ns)
        _set(self, "mode", _enum(f"{n}.mode", self.mode, FusionMode))
        _set(self, "frame_id", _id(f"{n}.frame_id", self.frame_id))
        _set(self, "seq", _int(f"{n}.seq", self.seq))
        position = _array(f"{n}.root_position_m", self.root_position_m, ArrayDtype.F8, (3,),
                          -MAX_POSITION_M, MAX_POSITION_M)
        _set(self, "root_position_m", position)
        q = _array(f"{n}.root_quat_xyzw", self.root_quat_xyzw, ArrayDtype.F8, (4,))
        if np.abs(q).max() > 1.0 + QUAT_NORM_TOL or abs(float(np.linalg.norm(q)) - 1.0) > QUAT_NORM_TOL:
            raise _bad(f"{n}.root_quat_xyzw", f"a unit quaternion (+-{QUAT_NORM_TOL:g})", q.tolist())
        _set(self, "root_quat_xyzw", q)
        joints = self.joints_rad
        if not isinstance(joints, dict) or set(joints) != _JOINT_SET:
            got = sorted(joints) if isinstance(joints, dict) else type(joints).__name__
            raise _bad(f"{n}.joints_rad", "a map with exactly the 20 JOINT_DOF_NAMES", got)
        _set(self, "joints_rad", {k: _float(f"{n}.joints_rad[{k!r}]", joints[k], -math.pi, math.pi)
                                  for k in JOINT_DOF_NAMES})
        _set(self, "status", _enum(f"{n}.status", self.status, TrackStatus))
        cams = _sequence(f"{n}.cameras_used", self.cameras_used, MAX_CAMERAS)
        cams = tuple(_id(f"{n}.cameras_used[{i}]", c) for i, c in enumerate(cams))
        if len(set(cams)) != len(cams):
            raise _bad(f"{n}.cameras_used", "distinct camera ids", list(cams))
        _set(self, "cameras_used", cams)
        _set(self, "hypotheses", _int(f"{n}.hypotheses", self.hypotheses, 0, 1 << 31))
        _set(self, "log_score", _float(f"{n}.log_score", self.log_score))
        _set(self, "timings_ms", _float_map(f"{n}.timings_ms", self.timings_ms, 0.0, MAX_TIMING_MS))
        _set(self, "hand_id", _hand_id(f"{n}.hand_id", self.hand_id))
        _set(self, "side", _side(f"{n}.side", self.side))

    def _fields(self) -> dict[str, Any]:
        return {
            **_hand_fields(self),
            "t_capture_ns": self.t_capture_ns, "t_publish_ns": self.t_publish_ns, "mode": self.mode.value,
            "frame_id": self.frame_id, "seq": self.seq,
            "root_position_m": array_to_wire(self.root_position_m, ArrayDtype.F8),
            "root_quat_xyzw": array_to_wire(self.root_quat_xyzw, ArrayDtype.F8),
            "joints_rad": dict(self.joints_rad), "status": self.status.value,
            "cameras_used": list(self.cameras_used), "hypotheses": self.hypotheses,
            "log_score": self.log_score, "timings_ms": dict(self.timings_ms),
        }

    @classmethod
    def _from_fields(cls, w: _Wire) -> PoseMsg:
        return cls(
            w["t_capture_ns"], w["t_publish_ns"], w["mode"], w["frame_id"], w["seq"],
            w.array("root_position_m", ArrayDtype.F8), w.array("root_quat_xyzw", ArrayDtype.F8),
            w["joints_rad"], w["status"], w["cameras_used"], w["hypotheses"], w["log_score"],
            w["timings_ms"], w.get("hand_id"), w.get("side"),
        )

    def to_pose_vector(self) -> np.ndarray:
        """The 26-vector: root translation (m), root rotation vector (rad), 20 finger angles."""
        rotvec = matrix_to_rotvec(quat_xyzw_to_matrix(self.root_quat_xyzw))
        joints = np.array([self.joints_rad[k] for k in JOINT_DOF_NAMES])
        return np.concatenate([self.root_position_m, rotvec, joints])

    @classmethod
    def from_pose_vector(
        cls,
        pose: np.ndarray,
        *,
        t_capture_ns: int,
        t_publish_ns: int,
        mode: FusionMode | str,
        frame_id: str,
        seq: int,
        status: TrackStatus | str,
        cameras_used: tuple[str, ...] = (),
        hypotheses: int = 0,
        log_score: float = 0.0,
        timings_ms: dict[str, float] | None = None,
        hand_id: str | None = None,
        side: str | None = None,
    ) -> PoseMsg:
        """Message from a 26-vector (see `to_pose_vector`); the quaternion has w >= 0."""
        p = _check_pose_vector("pose", pose)
        quat = matrix_to_quat_xyzw(rotvec_to_matrix(p[3:6]))
        joints = {k: float(v) for k, v in zip(JOINT_DOF_NAMES, p[6:], strict=True)}
        return cls(t_capture_ns, t_publish_ns, mode, frame_id, seq, p[:3], quat, joints, status,
                   tuple(cameras_used), hypotheses, log_score, dict(timings_ms or {}), hand_id, side)


def _detail_value(name: str, value: Any) -> float | int | str:
    if isinstance(value, str):
        return _text(name, value)
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        return _int(name, value, -INT63_MAX - 1, INT63_MAX)
    if isinstance(value, float | np.floating):
        return _float(name, value)
    raise _bad(name, "a number or a string", type(value).__name__)


@dataclass(frozen=True, eq=False)
class StatusMsg(_Message):
    """Health of a service (`handtrack/<rig>/fusion/status`, and other services' status).

    `counters` are monotonic totals since start (drops by reason, frames, poses);
    `cameras` maps camera id -> a short state word (e.g. "used", "late", "dead");
    `detail` carries other diagnostics (rates, latencies, versions).
    """

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    t_publish_ns: int
    service: str
    counters: dict[str, int] = field(default_factory=dict)
    cameras: dict[str, str] = field(default_factory=dict)
    detail: dict[str, float | int | str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = "status"
        _set(self, "t_publish_ns", _int(f"{n}.t_publish_ns", self.t_publish_ns))
        _set(self, "service", _id(f"{n}.service", self.service))
        for name, max_entries in (("counters", MAX_MAP_ENTRIES), ("cameras", MAX_CAMERAS),
                                  ("detail", MAX_MAP_ENTRIES)):
            value = getattr(self, name)
            if not isinstance(value, dict):
                raise _bad(f"{n}.{name}", "a map", type(value).__name__)
            if len(value) > max_entries:
                raise _bad(f"{n}.{name}", f"at most {max_entries} entries", len(value))
        counters = {_text(f"{n}.counters key", k, NAME_MAX_LEN, False): _int(f"{n}.counters[{k!r}]", v)
                    for k, v in self.counters.items()}
        cameras = {_id(f"{n}.cameras key", k): _text(f"{n}.cameras[{k!r}]", v, NAME_MAX_LEN)
                   for k, v in self.cameras.items()}
        detail = {_text(f"{n}.detail key", k, NAME_MAX_LEN, False): _detail_value(f"{n}.detail[{k!r}]", v)
                  for k, v in self.detail.items()}
        _set(self, "counters", counters)
        _set(self, "cameras", cameras)
        _set(self, "detail", detail)

    def _fields(self) -> dict[str, Any]:
        return {"t_publish_ns": self.t_publish_ns, "service": self.service, "counters": dict(self.counters),
                "cameras": dict(self.cameras), "detail": dict(self.detail)}

    @classmethod
    def _from_fields(cls, w: _Wire) -> StatusMsg:
        return cls(w["t_publish_ns"], w["service"], w["counters"], w["cameras"], w["detail"])


@dataclass(frozen=True, eq=False)
class GestureEventMsg(_Message):
    """One recognised dynamic gesture (`handtrack/<rig>/gesture/event`).

    `t_start_ns`..`t_end_ns`: capture times of the first and last pose of the movement it
    matched; `t_capture_ns`: capture time of the pose that completed it (the end of the rest
    that closed the movement), so `t_capture_ns >= t_end_ns >= t_start_ns`.
    """

    TYPE: ClassVar[MsgType] = MsgType.GESTURE_EVENT
    t_capture_ns: int
    t_publish_ns: int
    seq: int
    name: str
    t_start_ns: int
    t_end_ns: int
    confidence: float
    distance: float
    n_poses: int
    first_pose_seq: int
    last_pose_seq: int
    hand_id: str | None = None  # the pose stream's hand_id, None for a hand without one

    def __post_init__(self) -> None:
        n = "gesture_event"
        for f in ("t_capture_ns", "t_publish_ns", "seq", "t_start_ns", "t_end_ns", "first_pose_seq",
                  "last_pose_seq"):
            _set(self, f, _int(f"{n}.{f}", getattr(self, f)))
        _check_publish_after_capture(n, self.t_capture_ns, self.t_publish_ns)
        if not self.t_start_ns <= self.t_end_ns <= self.t_capture_ns:
            raise _bad(f"{n}.t_end_ns", "t_start_ns <= t_end_ns <= t_capture_ns",
                       [self.t_start_ns, self.t_end_ns, self.t_capture_ns])
        if self.last_pose_seq < self.first_pose_seq:
            raise _bad(f"{n}.last_pose_seq", f">= first_pose_seq {self.first_pose_seq}", self.last_pose_seq)
        _set(self, "name", _id(f"{n}.name", self.name))
        _set(self, "confidence", _float(f"{n}.confidence", self.confidence, 0.0, 1.0))
        _set(self, "distance", _float(f"{n}.distance", self.distance, 0.0))
        _set(self, "n_poses", _int(f"{n}.n_poses", self.n_poses, 1, 1 << 20))
        _set(self, "hand_id", _hand_id(f"{n}.hand_id", self.hand_id))

    def _fields(self) -> dict[str, Any]:
        return {"t_capture_ns": self.t_capture_ns, "t_publish_ns": self.t_publish_ns, "seq": self.seq,
                "name": self.name, "t_start_ns": self.t_start_ns, "t_end_ns": self.t_end_ns,
                "confidence": self.confidence, "distance": self.distance, "n_poses": self.n_poses,
                "first_pose_seq": self.first_pose_seq, "last_pose_seq": self.last_pose_seq,
                **_hand_fields(self, with_side=False)}

    @classmethod
    def _from_fields(cls, w: _Wire) -> GestureEventMsg:
        return cls(w["t_capture_ns"], w["t_publish_ns"], w["seq"], w["name"], w["t_start_ns"], w["t_end_ns"],
                   w["confidence"], w["distance"], w["n_poses"], w["first_pose_seq"], w["last_pose_seq"],
                   w.get("hand_id"))


@dataclass(frozen=True, eq=False)
class GestureStateMsg(_Message):
    """The current static posture (`handtrack/<rig>/gesture/state`), one per pose.

    `posture` is an id ("none" when no posture fits or the hand is lost); `count` the number
    it shows (point 1 .. open 5, else 0); `flexion` per finger (thumb..little, 0 open,
    1 fist), `pinch` the thumb-index closeness (0..1); `moving` True inside a movement segment.
    """

    TYPE: ClassVar[MsgType] = MsgType.GESTURE_STATE
    t_capture_ns: int
    t_publish_ns: int
    pose_seq: int
    posture: str
    confidence: float
    count: int
    flexion: tuple[float, ...]
    pinch: float
    moving: bool
    hand_id: str | None = None  # the pose stream's hand_id, None for a hand without one

    def __post_init__(self) -> None:
        n = "gesture_state"
        _set(self, "t_capture_ns", _int(f"{n}.t_capture_ns", self.t_capture_ns))
        _set(self, "t_publish_ns", _int(f"{n}.t_publish_ns", self.t_publish_ns))
        _check_publish_after_capture(n, self.t_capture_ns, self.t_publish_ns)
        _set(self, "pose_seq", _int(f"{n}.pose_seq", self.pose_seq))
        _set(self, "posture", _id(f"{n}.posture", self.posture))
        _set(self, "confidence", _float(f"{n}.confidence", self.confidence, 0.0, 1.0))
        _set(self, "count", _int(f"{n}.count", self.count, 0, 5))
        flex = _sequence(f"{n}.flexion", self.flexion, len(FINGERS))
        if len(flex) != len(FINGERS):
            raise _bad(f"{n}.flexion", f"{len(FINGERS)} numbers (thumb..little)", len(flex))
        # Flexion is 0 for the open hand and 1 for the fist; joint limits keep it within [-1, 3].
        _set(self, "flexion", tuple(_float(f"{n}.flexion[{i}]", v, -1.0, 3.0) for i, v in enumerate(flex)))
        _set(self, "pinch", _float(f"{n}.pinch", self.pinch, 0.0, 1.0))
        _set(self, "moving", _bool(f"{n}.moving", self.moving))
        _set(self, "hand_id", _hand_id(f"{n}.hand_id", self.hand_id))

    def _fields(self) -> dict[str, Any]:
        return {"t_capture_ns": self.t_capture_ns, "t_publish_ns": self.t_publish_ns,
                "pose_seq": self.pose_seq,
                "posture": self.posture, "confidence": self.confidence, "count": self.count,
                "flexion": list(self.flexion), "pinch": self.pinch, "moving": self.moving,
                **_hand_fields(self, with_side=False)}

    @classmethod
    def _from_fields(cls, w: _Wire) -> GestureStateMsg:
        return cls(w["t_capture_ns"], w["t_publish_ns"], w["pose_seq"], w["posture"], w["confidence"],
                   w["count"], w["flexion"], w["pinch"], w["moving"], w.get("hand_id"))


Message = (FrameMsg | FeaturesMsg | CameraInfoMsg | ReferencePoseMsg | PoseMsg | StatusMsg | GestureEventMsg
           | GestureStateMsg)
MESSAGE_CLASSES: dict[MsgType, type[_Message]] = {
    cls.TYPE: cls for cls in (FrameMsg, FeaturesMsg, CameraInfoMsg, ReferencePoseMsg, PoseMsg, StatusMsg,
                              GestureEventMsg, GestureStateMsg)
}


# --- decoding ------------------------------------------------------------------------------------


def _str_keys(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """msgpack map hook: every key of every map must be a str (a bin key is not_msgpack too)."""
    for k, _ in pairs:
        if type(k) is not str:
            raise ValueError(f"map key {_short(k)}: expected a str")
    return dict(pairs)


def decode(payload: bytes, expected_type: MsgType | str | None = None, *, key_cam_id: str | None = None,
           now_ns: int | None = None, max_future_ns: int = DEFAULT_MAX_FUTURE_NS) -> Message:
    """Bytes -> validated message. Raises MessageError (never anything else) if invalid.

    `expected_type`: reject any other type (reason `wrong_type`) and apply that type's
    size limit before unpacking. `key_cam_id`, `now_ns`, `max_future_ns`: see
    `check_header`. Checks run cheapest first and the first failure is the reason: size,
    msgpack, `v`, `type`, key, stamps, then every field (docs/protocol.md, drop reasons).
    """
    expected = None
    if expected_type is not None:
        expected = MsgType(expected_type)  # a programming error here is a ValueError, not a drop
    if isinstance(payload, bytearray | memoryview):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        raise MessageError(Reason.NOT_MSGPACK, f"expected bytes, got {type(payload).__name__}")
    limit = MAX_ANY_PAYLOAD_BYTES if expected is None else MAX_PAYLOAD_BYTES[expected]
    if len(payload) > limit:
        raise MessageError(Reason.TOO_LARGE, f"{len(payload)} bytes > {limit}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, object_pairs_hook=_str_keys)
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise MessageError(Reason.NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(Reason.NOT_MSGPACK, f"expected a msgpack map, got {type(obj).__name__}")
    version = obj.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise MessageError(Reason.BAD_VERSION, f"v: expected {PROTOCOL_VERSION}, got {_short(version)}")
    wire_type = obj.get("type")
    try:
        msg_type = MsgType(wire_type)
    except ValueError:
        raise MessageError(Reason.WRONG_TYPE, f"type: expected one of {[t.value for t in MsgType]}, "
                                              f"got {_short(wire_type)}") from None
    if expected is not None and msg_type is not expected:
        raise MessageError(Reason.WRONG_TYPE, f"type: expected {expected.value!r}, got {msg_type.value!r}")
    if len(payload) > MAX_PAYLOAD_BYTES[msg_type]:
        raise MessageError(Reason.TOO_LARGE, f"{msg_type.value}: {len(payload)} bytes > "
                                             f"{MAX_PAYLOAD_BYTES[msg_type]}")
    check_header(obj, key_cam_id, now_ns, max_future_ns)
    return MESSAGE_CLASSES[msg_type]._from_fields(_Wire(obj, msg_type.value))  # type: ignore[return-value]
