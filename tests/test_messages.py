"""Message codec: round trips of every type, every rejection with its reason, and the doc.

Sections: smoke round trips, conversions (camera model, pose vector, masks), bad input
(one test per failure class, each checking the MessageError reason), a mutation fuzz
(only MessageError may escape), hand-built payloads that follow docs/protocol.md, speed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import struct
import timeit
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest

from common import messages as M
from common.camera import CameraModel
from common.geometry import pose_to_transform
from common.hand_model import JOINT_DOF_NAMES

PROTOCOL_MD = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
T0_NS = 1_700_000_000_000_000_000
POSE26 = np.r_[0.05, -0.02, 0.45, 0.3, -0.2, 1.1, np.linspace(-0.5, 0.9, 20)]


# --- builders ------------------------------------------------------------------------------------


def mask_roi(h: int = 120, w: int = 90) -> np.ndarray:
    m = np.zeros((h, w), np.uint8)
    m[10:100, 15:70] = 1
    m[40:60, 70:85] = 1
    return m


def jpeg_bytes(w: int = 64, h: int = 48) -> bytes:
    img = np.full((h, w, 3), 80, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_frame(**kw: Any) -> M.FrameMsg:
    args = dict(cam_id="cam0", seq=7, t_capture_ns=T0_NS, t_publish_ns=T0_NS + 5_000_000, width_px=64,
                height_px=48, encoding="jpeg", data=jpeg_bytes())
    args.update(kw)
    return M.FrameMsg(**args)


def make_features(**kw: Any) -> M.FeaturesMsg:
    square = np.array([[300.0, 200.0], [340.5, 201.25], [339.75, 241.0], [299.5, 240.0]])
    markers = (M.MarkerObs(0, square), M.MarkerObs(1, square + 50.0))
    tips = tuple(
        M.FingertipObs(np.array([100.0 + 20 * i, 80.5]), 30.0 + i, np.eye(5)[i] * 0.9 + 0.02, i)
        for i in range(5)
    ) + (M.FingertipObs(np.array([5.0, 6.0]), 12.0, np.full(5, 0.2), -1),)
    mask = mask_roi()
    edges = (cv2.Canny(mask * 255, 50, 150) > 0).astype(np.uint8)
    args = dict(cam_id="cam0", seq=7, t_capture_ns=T0_NS, t_publish_ns=T0_NS + 9_000_000, width_px=640,
                height_px=480, markers=markers, fingertips=tips, roi_xywh_px=(250, 150, 90, 120),
                hand_mask_png=M.encode_mask_png(mask), edges_png=M.encode_mask_png(edges), ideal=False,
                timings_ms={"segment": 2.5, "markers": 1.25})
    args.update(kw)
    return M.FeaturesMsg(**args)


def make_camera_info(**kw: Any) -> M.CameraInfoMsg:
    args = dict(cam_id="cam1", t_publish_ns=T0_NS, width_px=640, height_px=480,
                K=np.array([[605.0, 0.0, 322.5], [0.0, 598.0, 237.0], [0.0, 0.0, 1.0]]),
                dist=np.array([-0.05, 0.01, 0.0008, -0.0005, 0.002]),
                cam2world=pose_to_transform(np.array([-1.9, 0.7, -0.45]), np.array([-0.4, -0.45, 0.3])),
                source="rig:common/data/sim-2cam.toml")
    args.update(kw)
    return M.CameraInfoMsg(**args)


def make_reference(**kw: Any) -> M.ReferencePoseMsg:
    args = dict(t_capture_ns=T0_NS, t_publish_ns=T0_NS + 1000, frame_id="world", pose=POSE26, source="sim")
    args.update(kw)
    return M.ReferencePoseMsg(**args)


def make_pose(**kw: Any) -> M.PoseMsg:
    base = M.PoseMsg.from_pose_vector(POSE26, t_capture_ns=T0_NS, t_publish_ns=T0_NS + 20_000_000,
                                      mode="type2", frame_id="world", seq=3, status="tracking",
                                      cameras_used=("cam0", "cam1"), hypotheses=1200, log_score=-321.5,
                                      timings_ms={"total": 18.0})
    return dataclasses.replace(base, **kw)


def make_status(**kw: Any) -> M.StatusMsg:
    args = dict(t_publish_ns=T0_NS, service="fusion", counters={"poses": 100, "drop.features.bad_field": 2},
                cameras={"cam0": "used", "cam1": "late"},
                detail={"rate_hz": 29.5, "version": "0.1.0", "n": 3})
    args.update(kw)
    return M.StatusMsg(**args)


BUILDERS = {
    "frame": make_frame, "features": make_features, "camera_info": make_camera_info,
    "reference_pose": make_reference, "pose": make_pose, "status": make_status,
}


def wire_of(msg: M._Message) -> dict[str, Any]:
    return copy.deepcopy(msg.to_wire())


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def reason_of(payload: bytes, expected_type: str | None = None) -> str:
    with pytest.raises(M.MessageError) as exc_info:
        M.decode(payload, expected_type)
    return exc_info.value.reason


def f8(values: Any, shape: tuple[int, ...] | None = None) -> dict[str, Any]:
    a = np.asarray(values, dtype="<f8")
    return {"dtype": "<f8", "shape": list(a.shape if shape is None else shape), "data": a.tobytes()}


# --- smoke: round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("type_name", sorted(BUILDERS))
def test_round_trip_every_type(type_name: str) -> None:
    msg = BUILDERS[type_name]()
    payload = msg.encode()
    back = M.decode(payload)
    assert type(back) is type(msg)
    assert back == msg
    assert back.encode() == payload
    assert M.decode(payload, type_name) == msg
    wire = msgpack.unpackb(payload, raw=False)
    assert wire["v"] == M.PROTOCOL_VERSION == 1
    assert wire["type"] == type_name


def test_features_round_trip_values() -> None:
    msg = make_features()
    back = M.decode(msg.encode(), M.MsgType.FEATURES)
    assert isinstance(back, M.FeaturesMsg)
    assert back.roi_xywh_px == (250, 150, 90, 120)
    np.testing.assert_array_equal(back.markers[1].corners_px, msg.markers[1].corners_px)
    assert back.markers[1].corners_px.dtype == np.float64
    assert not back.markers[0].corners_px.flags.writeable
    assert [t.label for t in back.fingertips] == [0, 1, 2, 3, 4, -1]
    np.testing.assert_array_equal(back.hand_mask(), mask_roi())
    assert back.edges().shape == (120, 90)
    assert back.timings_ms == {"segment": 2.5, "markers": 1.25}


def test_ideal_features_without_images() -> None:
    msg = make_features(roi_xywh_px=None, hand_mask_png=b"", edges_png=b"", ideal=True)
    back = M.decode(msg.encode())
    assert back.ideal and back.roi_xywh_px is None and back.hand_mask() is None and back.edges() is None


def test_messages_are_frozen() -> None:
    msg = make_pose()
    with pytest.raises(AttributeError):
        msg.seq = 4  # type: ignore[misc]
    assert not msg.root_position_m.flags.writeable


def test_png_frame_round_trip() -> None:
    ok, buf = cv2.imencode(".png", np.zeros((48, 64), np.uint8))
    msg = make_frame(encoding="png", data=buf.tobytes())
    assert M.decode(msg.encode()).encoding is M.ImageEncoding.PNG


# --- conversions -----------------------------------------------------------------------------------


def test_camera_info_camera_model_round_trip() -> None:
    cam2world = pose_to_transform(np.array([0.1, 0.2, 0.3]), np.array([1.0, 2, 3]))
    cam = CameraModel.from_intrinsics("cam2", 800, 600, 700.0, 701.0, 400.0, 300.0,
                                      dist=(0.1, -0.02, 0.0, 0.0), cam2world=cam2world)
    msg = M.CameraInfoMsg.from_camera_model(cam, t_publish_ns=T0_NS, source="test")
    assert msg.dist.shape == (4,)  # CameraModel pads to 8; the message keeps the shortest valid length
    back = M.decode(msg.encode()).to_camera_model()
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    np.testing.assert_array_equal(back.cam2world, cam.cam2world)
    assert (back.cam_id, back.width_px, back.height_px) == ("cam2", 800, 600)
    no_ext = M.CameraInfoMsg.from_camera_model(cam, T0_NS, include_extrinsics=False)
    assert no_ext.cam2world is None and M.decode(no_ext.encode()).to_camera_model().cam2world is None
    assert M.CameraInfoMsg.from_camera_model(CameraModel.from_intrinsics(
        "c", 10, 10, 5.0, 5.0, 5.0, 5.0), T0_NS).dist.shape == (0,)


def test_pose_vector_round_trip() -> None:
    msg = make_pose()
    assert list(msg.joints_rad) == list(JOINT_DOF_NAMES)
    np.testing.assert_allclose(M.decode(msg.encode()).to_pose_vector(), POSE26, atol=1e-12)
    assert msg.root_quat_xyzw[3] >= 0


def test_mask_png_round_trip_and_size() -> None:
    mask = mask_roi(480, 640)
    png = M.encode_mask_png(mask)
    assert len(png) < mask.size // 8  # 1-bit PNG, compressed
    np.testing.assert_array_equal(M.decode_mask_png(png, (480, 640)), mask)
    np.testing.assert_array_equal(M.decode_mask_png(M.encode_mask_png(mask.astype(bool))), mask)


def test_mask_png_bad_input() -> None:
    with pytest.raises(ValueError, match="values 0 and 1"):
        M.encode_mask_png(np.full((4, 4), 2, np.uint8))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        M.encode_mask_png(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        M.encode_mask_png(np.zeros((4, 4), np.float32))
    png = M.encode_mask_png(mask_roi())
    with pytest.raises(M.MessageError) as e:
        M.decode_mask_png(png, (90, 120))
    assert e.value.reason == "bad_field"
    with pytest.raises(M.MessageError):
        M.decode_mask_png(b"not a png at all, not at all, no")
    ok, colour = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(M.MessageError, match="grayscale"):
        M.decode_mask_png(colour.tobytes())


# --- bad input: each failure class with its reason ------------------------------------------------


def test_truncated_and_garbage_are_not_msgpack() -> None:
    payload = make_features().encode()
    for cut in (1, 10, len(payload) // 2, len(payload) - 1):
        assert reason_of(payload[:cut]) == "not_msgpack"
    assert reason_of(b"") == "not_msgpack"
    assert reason_of(b"\xc1garbage") == "not_msgpack"
    assert reason_of(payload + b"\x00") == "not_msgpack"  # trailing bytes
    assert reason_of(pack([1, 2, 3])) == "not_msgpack"  # not a map
    assert reason_of(pack({1: 2})) == "not_msgpack"  # non-string map key
    assert reason_of(b"\xa3\xff\xfe\xfd") == "not_msgpack"  # invalid UTF-8 in a str
    assert reason_of("text") == "not_msgpack"  # type: ignore[arg-type]


@pytest.mark.parametrize("version", [None, 0, 2, "1", 1.0, True])
def test_bad_version(version: Any) -> None:
    wire = wire_of(make_status())
    if version is None:
        del wire["v"]
    else:
        wire["v"] = version
    assert reason_of(pack(wire)) == "bad_version"


def test_wrong_type() -> None:
    payload = make_pose().encode()
    assert reason_of(payload, "features") == "wrong_type"
    for bad in ("Pose", "unknown", None, 5, [1]):
        wire = wire_of(make_pose())
        wire["type"] = bad
        assert reason_of(pack(wire)) == "wrong_type"
    wire = wire_of(make_pose())
    del wire["type"]
    assert reason_of(pack(wire)) == "wrong_type"


@pytest.mark.parametrize("type_name", sorted(BUILDERS))
def test_every_missing_field_is_bad_field(type_name: str) -> None:
    wire = wire_of(BUILDERS[type_name]())
    for name in [k for k in wire if k not in ("v", "type")]:
        broken = dict(wire)
        del broken[name]
        with pytest.raises(M.MessageError) as e:
            M.decode(pack(broken))
        assert e.value.reason == "bad_field", name
        assert name in e.value.detail


def test_missing_nested_field() -> None:
    wire = wire_of(make_features())
    del wire["fingertips"][2]["class_probs"]
    assert reason_of(pack(wire)) == "bad_field"
    wire = wire_of(make_features())
    wire["markers"][0] = [1, 2]
    assert reason_of(pack(wire)) == "bad_field"


def test_wrong_dtype_is_bad_array() -> None:
    for dtype in ("<f4", ">f8", "<i4", "float64", None):
        wire = wire_of(make_camera_info())
        k = np.asarray(make_camera_info().K, dtype="<f4" if dtype == "<f4" else "<f8")
        wire["K"] = {"dtype": dtype, "shape": [3, 3], "data": k.tobytes()}
        assert reason_of(pack(wire)) == "bad_array", dtype


def test_wrong_shape_is_bad_array() -> None:
    wire = wire_of(make_features())
    wire["markers"][0]["corners_px"] = f8(np.zeros((3, 2)) + 100)
    assert reason_of(pack(wire)) == "bad_array"
    wire = wire_of(make_features())
    wire["markers"][0]["corners_px"] = f8(np.zeros(8) + 100)  # right size, wrong shape
    assert reason_of(pack(wire)) == "bad_array"
    wire = wire_of(make_camera_info())
    wire["dist"] = f8([0.1, 0.2, 0.3])  # 3 coefficients: not an OpenCV length
    assert reason_of(pack(wire)) == "bad_array"
    wire = wire_of(make_pose())
    wire["root_quat_xyzw"] = f8([0.0, 0.0, 1.0])
    assert reason_of(pack(wire)) == "bad_array"


def test_array_map_structure_is_bad_array() -> None:
    good = f8(np.arange(26.0) * 0.01)
    cases = [
        [1.0] * 26,  # a plain list
        {**good, "data": good["data"][:-8]},  # data shorter than the shape
        {**good, "data": good["data"] + b"\x00"},  # longer
        {**good, "shape": "26"},
        {**good, "shape": [26, True]},
        {**good, "shape": [-26]},
        {**good, "data": "text"},
        {k: v for k, v in good.items() if k != "data"},
    ]
    for case in cases:
        wire = wire_of(make_reference())
        wire["pose"] = case
        assert reason_of(pack(wire)) == "bad_array", case


def test_oversized_payloads_are_too_large() -> None:
    big = make_frame().to_wire()
    big["data"] = b"\xff\xd8\xff" + bytes(8 * M.MIB)
    assert reason_of(pack(big)) == "too_large"
    status = wire_of(make_status())
    status["detail"] = {"pad": "x" * 200}
    status["junk"] = b"\x00" * (300 * M.KIB)  # unknown keys count towards the size limit
    assert reason_of(pack(status)) == "too_large"
    assert reason_of(pack(status), "status") == "too_large"
    features = wire_of(make_features())
    features["hand_mask_png"] = b"\x00" * (2 * M.MIB + 1)
    assert reason_of(pack(features)) == "too_large"
    assert reason_of(make_frame().encode(), "features") == "wrong_type"  # small: type checked first
    assert reason_of(big_frame := pack(big), "pose") == "too_large"  # big: size checked before unpacking
    assert len(big_frame) > 8 * M.MIB
    with pytest.raises(M.MessageError) as e:
        make_frame(data=b"\xff\xd8\xff" + bytes(8 * M.MIB - 10)).encode()
    assert e.value.reason == "too_large"


def test_nan_and_inf_are_bad_field() -> None:
    for value in (math.nan, math.inf, -math.inf):
        corners = np.full((4, 2), 100.0)
        corners[2, 1] = value
        wire = wire_of(make_features())
        wire["markers"][0]["corners_px"] = f8(corners)
        assert reason_of(pack(wire)) == "bad_field"
        wire = wire_of(make_features())
        wire["fingertips"][0]["area_px"] = value
        assert reason_of(pack(wire)) == "bad_field"
        wire = wire_of(make_pose())
        wire["joints_rad"]["index_pip"] = value
        assert reason_of(pack(wire)) == "bad_field"
        wire = wire_of(make_pose())
        wire["log_score"] = value
        assert reason_of(pack(wire)) == "bad_field"
        pose = POSE26.copy()
        pose[0] = value
        wire = wire_of(make_reference())
        wire["pose"] = f8(pose)
        assert reason_of(pack(wire)) == "bad_field"
        wire = wire_of(make_status())
        wire["detail"]["x"] = value
        assert reason_of(pack(wire)) == "bad_field"


# (message, field, bad value): wrong msgpack type or out of range -> bad_field
BAD_FIELDS = [
    ("frame", "cam_id", "cam/0"),
    ("frame", "cam_id", "cam*"),
    ("frame", "cam_id", ""),
    ("frame", "cam_id", "x" * 65),
    ("frame", "seq", -1),
    ("frame", "seq", 1.0),
    ("frame", "seq", True),
    ("frame", "seq", 2**63),
    ("frame", "t_capture_ns", "now"),
    ("frame", "width_px", 0),
    ("frame", "height_px", 16385),
    ("frame", "encoding", "bmp"),
    ("frame", "data", b""),
    ("frame", "data", b"\x89PNG not a jpeg"),
    ("frame", "data", "jpeg as text"),
    ("features", "markers", {"not": "a list"}),
    ("features", "markers", [{"marker_id": 0, "corners_px": f8(np.zeros((4, 2)) + 1)}] * 65),
    ("features", "roi_xywh_px", [600, 0, 100, 10]),  # x + w > width
    ("features", "roi_xywh_px", [0, 0, 0, 10]),
    ("features", "roi_xywh_px", [0, 0, 10]),
    ("features", "roi_xywh_px", [0.0, 0, 10, 10]),
    ("features", "hand_mask_png", b"\x89PNG\r\n\x1a\n but broken"),
    ("features", "edges_png", M.encode_mask_png(np.ones((10, 10), np.uint8))),  # not the ROI size
    ("features", "ideal", 1),
    ("features", "timings_ms", {"total": -1.0}),
    ("features", "timings_ms", {"": 1.0}),
    ("features", "timings_ms", [1.0]),
    ("camera_info", "K", f8([[605.0, 1.0, 322.5], [0.0, 598.0, 237.0], [0.0, 0.0, 1.0]])),  # skew
    ("camera_info", "K", f8([[-605.0, 0.0, 322.5], [0.0, 598.0, 237.0], [0.0, 0.0, 1.0]])),
    ("camera_info", "cam2world", f8(np.diag([1.0, 1.0, -1.0, 1.0]))),  # a reflection
    ("camera_info", "cam2world", f8(np.eye(4) * 2)),
    ("camera_info", "source", "line\nbreak"),
    ("camera_info", "source", "s" * 257),
    ("reference_pose", "frame_id", "world/x"),
    ("reference_pose", "pose", f8(np.r_[450.0, 0, 0, np.zeros(23)])),  # millimetres
    ("reference_pose", "pose", f8(np.r_[0.0, 0, 0, 90.0, 0, 0, np.zeros(20)])),  # degrees
    ("reference_pose", "pose", f8(np.r_[np.zeros(6), 4.0, np.zeros(19)])),
    ("pose", "mode", "type3"),
    ("pose", "status", "ok"),
    ("pose", "root_quat_xyzw", f8([0.0, 0.0, 0.0, 2.0])),
    ("pose", "root_position_m", f8([0.0, 0.0, 101.0])),
    ("pose", "joints_rad", {n: 0.0 for n in JOINT_DOF_NAMES[:-1]}),  # one missing
    ("pose", "joints_rad", {**{n: 0.0 for n in JOINT_DOF_NAMES}, "sixth_finger": 0.0}),
    ("pose", "cameras_used", ["cam0", "cam0"]),
    ("pose", "cameras_used", "cam0"),
    ("pose", "hypotheses", -5),
    ("status", "service", "fusion service"),
    ("status", "counters", {"poses": -1}),
    ("status", "counters", {"poses": 1.5}),
    ("status", "cameras", {"cam/0": "used"}),
    ("status", "detail", {"flag": True}),
    ("status", "detail", {"list": [1, 2]}),
]


@pytest.mark.parametrize(("type_name", "name", "value"), BAD_FIELDS)
def test_bad_field_values(type_name: str, name: str, value: Any) -> None:
    wire = wire_of(BUILDERS[type_name]())
    wire[name] = value
    assert reason_of(pack(wire)) == "bad_field"


BAD_NESTED = [
    ("marker_id", "markers", 0, -1),
    ("marker_id", "markers", 0, 1000),
    ("corners_px", "markers", 0, f8(np.full((4, 2), 700.0))),  # outside a 640 px image
    ("corners_px", "markers", 0, f8(np.full((4, 2), -17.0))),
    ("center_px", "fingertips", 0, f8([10.0, 500.0])),
    ("area_px", "fingertips", 0, -2.0),
    ("area_px", "fingertips", 0, 640.0 * 480 + 1),
    ("class_probs", "fingertips", 0, f8([0.5, 0.5, 0.5, 0.0, 0.0])),  # sums to 1.5
    ("class_probs", "fingertips", 0, f8([1.5, -0.5, 0.0, 0.0, 0.0])),
    ("label", "fingertips", 0, 5),
    ("label", "fingertips", 0, -2),
]


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_huge_rotation_and_quaternion_are_rejected_without_overflow_warnings() -> None:
    """|x| near the float max: the norm would overflow (numpy 2.4 warns on it)."""
    huge = np.array(POSE26, dtype=float)
    huge[3:6] = [1e200, 1e200, 0.0]
    with pytest.raises(M.MessageError) as e:
        make_reference(pose=huge)
    assert e.value.reason == "bad_field" and "rotation vector" in str(e.value)
    with pytest.raises(M.MessageError) as e:
        make_pose(root_quat_xyzw=np.array([1e200, 1e200, 0.0, 1.0]))
    assert e.value.reason == "bad_field" and "unit quaternion" in str(e.value)


@pytest.mark.parametrize(("name", "group", "index", "value"), BAD_NESTED)
def test_bad_nested_values(name: str, group: str, index: int, value: Any) -> None:
    wire = wire_of(make_features())
    wire[group][index][name] = value
    assert reason_of(pack(wire)) == "bad_field"


def test_constructor_validates_like_decode() -> None:
    with pytest.raises(M.MessageError) as e:
        make_pose(root_quat_xyzw=np.array([0.0, 0.0, 0.0, 0.5]))
    assert e.value.reason == "bad_field"
    with pytest.raises(M.MessageError) as e:
        M.MarkerObs(0, np.zeros((4, 3)))
    assert e.value.reason == "bad_array"
    with pytest.raises(M.MessageError):
        make_features(roi_xywh_px=None)  # masks without an ROI
    with pytest.raises(ValueError):  # MessageError is a ValueError
        make_status(service="a b")


def test_unknown_fields_are_ignored() -> None:
    wire = wire_of(make_pose())
    wire["future_field"] = {"anything": [1, 2, 3]}
    assert M.decode(pack(wire)) == make_pose()


def test_mutation_fuzz_raises_only_message_error() -> None:
    """Random byte flips, insertions and cuts of valid payloads: MessageError or a valid message."""
    rng = np.random.default_rng(20260101)
    payloads = [BUILDERS[name]().encode() for name in sorted(BUILDERS)]
    outcomes = {"ok": 0}
    for _ in range(3000):
        p = bytearray(payloads[rng.integers(len(payloads))])
        for _ in range(rng.integers(1, 4)):
            i = int(rng.integers(len(p)))
            op = rng.integers(3)
            if op == 0:
                p[i] = int(rng.integers(256))
            elif op == 1:
                p.insert(i, int(rng.integers(256)))
            else:
                del p[i:i + int(rng.integers(1, 8))]
        try:
            M.decode(bytes(p))
            outcomes["ok"] += 1
        except M.MessageError as exc:
            outcomes[exc.reason] = outcomes.get(exc.reason, 0) + 1
    assert set(outcomes) - {"ok"} <= {r.value for r in M.Reason}
    assert outcomes.get("not_msgpack", 0) > 0 and outcomes.get("bad_field", 0) > 0


def _leaf_paths(obj: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(obj, dict):
        return [path] + [p for k, v in obj.items() for p in _leaf_paths(v, path + (k,))]
    if isinstance(obj, list):
        return [path] + [p for i, v in enumerate(obj) for p in _leaf_paths(v, path + (i,))]
    return [path]


def test_field_fuzz_raises_only_message_error() -> None:
    """Every field, nested ones included, replaced by values of other msgpack types."""
    replacements = [None, True, -1, 2**64 - 1, -(2**63), 1e308, -0.0, math.nan, "", "x" * 300, b"\x00",
                    [], [1, "a"], {}, {"dtype": "<f8"}, msgpack.ExtType(5, b"zz"), msgpack.Timestamp(1, 0)]
    for name in sorted(BUILDERS):
        wire = wire_of(BUILDERS[name]())
        for path in _leaf_paths(wire):
            if not path:
                continue
            for value in replacements:
                broken = copy.deepcopy(wire)
                parent = broken
                for k in path[:-1]:
                    parent = parent[k]
                parent[path[-1]] = value
                try:
                    M.decode(pack(broken))
                except M.MessageError:
                    pass


# --- the protocol document matches the code --------------------------------------------------------


def test_hand_built_payloads_following_protocol_md_decode() -> None:
    """Built with msgpack + struct only, field by field as docs/protocol.md specifies."""

    def arr(values: list[float], shape: list[int]) -> dict[str, Any]:
        return {"dtype": "<f8", "shape": shape, "data": struct.pack(f"<{len(values)}d", *values)}

    mask = M.encode_mask_png(mask_roi(20, 30))
    features = {
        "v": 1, "type": "features", "cam_id": "thirdparty0", "seq": 0, "t_capture_ns": T0_NS,
        "t_publish_ns": T0_NS + 1, "width_px": 640, "height_px": 480,
        "markers": [{"marker_id": 0, "corners_px": arr([300, 200, 340, 200, 340, 240, 300, 240], [4, 2])}],
        "fingertips": [{"center_px": arr([360.0, 150.0], [2]), "area_px": 30,
                        "class_probs": arr([0.0, 1.0, 0.0, 0.0, 0.0], [5]), "label": 1}],
        "roi_xywh_px": [10, 20, 30, 20], "hand_mask_png": mask, "edges_png": b"", "ideal": False,
        "timings_ms": {"detect": 1},
    }
    msg = M.decode(pack(features), "features")
    assert msg.markers[0].corners_px[2].tolist() == [340.0, 240.0]
    assert msg.fingertips[0].area_px == 30.0 and msg.fingertips[0].label == 1
    assert msg.hand_mask().shape == (20, 30)

    frame = {"v": 1, "type": "frame", "cam_id": "thirdparty0", "seq": 0, "t_capture_ns": T0_NS,
             "t_publish_ns": T0_NS, "width_px": 64, "height_px": 48, "encoding": "jpeg", "data": jpeg_bytes()}
    assert M.decode(pack(frame)).width_px == 64

    info = {"v": 1, "type": "camera_info", "cam_id": "thirdparty0", "t_publish_ns": T0_NS, "width_px": 640,
            "height_px": 480, "K": arr([600, 0, 319.5, 0, 600, 239.5, 0, 0, 1], [3, 3]),
            "dist": arr([0.1, -0.05, 0, 0, 0.01], [5]),
            "cam2world": arr([1, 0, 0, 0.5, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], [4, 4]), "source": "calib"}
    cam = M.decode(pack(info)).to_camera_model()
    assert cam.fx == 600.0 and cam.cam2world[0, 3] == 0.5

    ref = {"v": 1, "type": "reference_pose", "t_capture_ns": T0_NS, "t_publish_ns": T0_NS,
           "frame_id": "world", "pose": arr([0.0, 0.0, 0.5, 0.0, 0.0, 0.0] + [0.1] * 20, [26]),
           "source": "cyberglove"}
    assert M.decode(pack(ref)).pose[2] == 0.5

    pose = {"v": 1, "type": "pose", "t_capture_ns": T0_NS, "t_publish_ns": T0_NS + 1, "mode": "type1",
            "frame_id": "cam0", "seq": 9, "root_position_m": arr([0.0, 0.1, 0.6], [3]),
            "root_quat_xyzw": arr([0.0, 0.0, 0.0, 1.0], [4]),
            "joints_rad": {name: 0.25 for name in [
                "thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp", "thumb_ip",
                *[f"{f}_{j}" for f in ("index", "middle", "ring", "little")
                  for j in ("mcp_abd", "mcp_flex", "pip", "dip")]]},
            "status": "predicted", "cameras_used": ["cam0"], "hypotheses": 0, "log_score": 0.0,
            "timings_ms": {}}
    p = M.decode(pack(pose))
    np.testing.assert_allclose(p.to_pose_vector(), [0.0, 0.1, 0.6, 0, 0, 0] + [0.25] * 20)

    status = {"v": 1, "type": "status", "t_publish_ns": T0_NS, "service": "fusion",
              "counters": {"poses": 3}, "cameras": {"cam0": "used"},
              "detail": {"rate_hz": 30.0, "note": "ok"}}
    assert M.decode(pack(status)).counters == {"poses": 3}


def _doc_exec_block() -> str:
    text = PROTOCOL_MD.read_text()
    match = re.search(r"<!-- test: exec[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "docs/protocol.md lost its tested example block"
    return match.group(1)


def test_protocol_md_example_helpers_produce_valid_messages() -> None:
    ns: dict[str, Any] = {}
    exec(compile(_doc_exec_block(), str(PROTOCOL_MD), "exec"), ns)  # our own, versioned doc
    corners = [(300.0, 200.0), (340.0, 200.0), (340.0, 240.0), (300.0, 240.0)]
    feats = M.decode(ns["features_payload"]("thirdparty0", 1, T0_NS, 640, 480, {0: corners},
                                            [(360.0, 150.0, 30.0)]), "features")
    assert feats.markers[0].corners_px.tolist() == [list(c) for c in corners]
    info = M.decode(ns["camera_info_payload"]("thirdparty0", 640, 480, 600.0, 600.0, 319.5, 239.5))
    assert info.to_camera_model().cx == 319.5
    t, status, position, quat, joints = ns["read_pose"](make_pose().encode())
    assert (t, status) == (T0_NS, "tracking")
    np.testing.assert_allclose(position, POSE26[:3])
    assert set(joints) == set(JOINT_DOF_NAMES)


def test_protocol_md_python_blocks_compile_and_names_match_code() -> None:
    text = PROTOCOL_MD.read_text()
    for i, block in enumerate(re.findall(r"```python\n(.*?)```", text, re.S)):
        compile(block, f"protocol.md block {i}", "exec")
    for t in M.MsgType:
        assert f"### {t.value}" in text
    for r in M.Reason:
        assert f"`{r.value}`" in text
    for n in JOINT_DOF_NAMES[:4]:
        assert n in text
    for d in M.ArrayDtype:
        assert d.value.replace("|", "\\|") in text


# --- speed -------------------------------------------------------------------------------------------


# --- issue 14: stamps, exact array maps, map keys, nil, the order of the checks ---------------------


def _reason(call) -> str:
    with pytest.raises(M.MessageError) as exc:
        call()
    return exc.value.reason.value


def test_a_fourth_key_or_a_missing_key_in_an_array_map_is_bad_array() -> None:
    for extra in ({"extra": 1}, {"dtype2": "<f8"}):
        wire = wire_of(make_reference())
        wire["pose"] = {**wire["pose"], **extra}
        assert reason_of(pack(wire)) == "bad_array"
    wire = wire_of(make_features())
    wire["markers"][0]["corners_px"] = {**wire["markers"][0]["corners_px"], "order": "C"}
    assert reason_of(pack(wire)) == "bad_array"


def test_nil_is_bad_array_for_an_array_and_bad_field_elsewhere() -> None:
    for make, name in ((make_reference, "pose"), (make_camera_info, "K"), (make_pose, "root_quat_xyzw")):
        wire = wire_of(make())
        wire[name] = None
        assert reason_of(pack(wire)) == "bad_array", name
    wire = wire_of(make_camera_info())
    wire["cam2world"] = None  # the one array that may be nil
    assert M.decode(pack(wire)).cam2world is None
    for make, name in ((make_features, "seq"), (make_frame, "data"), (make_status, "counters")):
        wire = wire_of(make())
        wire[name] = None
        assert reason_of(pack(wire)) == "bad_field", name


def test_non_string_map_keys_anywhere_are_not_msgpack() -> None:
    for key in (7, 1.5, None, True, b"bin"):
        top = {**wire_of(make_status()), key: 1}
        assert reason_of(pack(top)) == "not_msgpack", key
        nested = wire_of(make_features())
        nested["timings_ms"] = {key: 1.0}
        assert reason_of(pack(nested)) == "not_msgpack", key
        unknown = {**wire_of(make_pose()), "future_field": {key: 1}}  # even in an ignored field
        assert reason_of(pack(unknown)) == "not_msgpack", key


def test_t_publish_before_t_capture_is_bad_time() -> None:
    for make in (make_frame, make_features, make_reference, make_pose):
        wire = wire_of(make())
        wire["t_publish_ns"] = wire["t_capture_ns"] - 1
        assert reason_of(pack(wire)) == "bad_time", make.__name__
        assert _reason(lambda m=make: m(t_publish_ns=T0_NS - 1)) == "bad_time"
    assert M.decode(pack({**wire_of(make_frame()), "t_publish_ns": T0_NS})).t_publish_ns == T0_NS


def test_stamps_ahead_of_the_receiver_clock_are_bad_time_old_ones_are_not() -> None:
    now = T0_NS + 10**9
    skew = M.DEFAULT_MAX_FUTURE_NS
    payloads = {make.__name__: make for make in (make_frame, make_features, make_camera_info, make_reference,
                                                  make_pose, make_status)}
    for name, make in payloads.items():
        wire = wire_of(make())
        assert M.decode(pack(wire), now_ns=now) is not None  # stamps about 1 s old: fine
        assert M.decode(pack(wire), now_ns=now + 3600 * 10**9) is not None  # an hour old: fine
        for t in (now + skew + 1, now + 3600 * 10**9, M.INT63_MAX):
            w = {**wire, "t_publish_ns": t}
            assert _reason(lambda w=w: M.decode(pack(w), now_ns=now)) == "bad_time", (name, t)
            if "t_capture_ns" in wire:
                w = {**wire, "t_capture_ns": t, "t_publish_ns": t}
                assert _reason(lambda w=w: M.decode(pack(w), now_ns=now)) == "bad_time", (name, t)
        edge = {**wire, "t_publish_ns": now + skew}  # exactly at the bound: accepted
        assert M.decode(pack(edge), now_ns=now).t_publish_ns == now + skew
        # out of the int range is bad_field (a stamp must be an int in [0, 2^63-1]) before any clock
        huge = pack({**wire, "t_publish_ns": (1 << 64) - 1})
        assert _reason(lambda p=huge: M.decode(p, now_ns=now)) == "bad_field"
    # the bound is the receiver's: a larger one accepts the same stamp
    w = {**wire_of(make_features()), "t_publish_ns": now + 5 * 10**9}
    assert M.decode(pack(w), now_ns=now, max_future_ns=10 * 10**9) is not None


def test_checks_run_cheapest_first_and_name_the_first_failure() -> None:
    wire = wire_of(make_features())
    both = {**wire, "cam_id": "cam9", "t_capture_ns": M.INT63_MAX, "t_publish_ns": M.INT63_MAX, "seq": -1}
    assert _reason(lambda: M.decode(pack(both), key_cam_id="cam0", now_ns=T0_NS)) == "key_mismatch"
    assert _reason(lambda: M.decode(pack(both), key_cam_id="cam9", now_ns=T0_NS)) == "bad_time"
    assert _reason(lambda: M.decode(pack(both), key_cam_id="cam9")) == "bad_field"  # no clock: seq
    # a non-str cam_id is a field error, not a key mismatch
    assert _reason(lambda: M.decode(pack({**wire, "cam_id": 3}), key_cam_id="cam0")) == "bad_field"


def test_bad_samples_cost_less_to_reject_than_a_good_one_to_decode() -> None:
    """Issue 14 item 5: under fuzz, rejecting must be cheaper than accepting."""
    good_msg = make_features()
    good = good_msg.encode()
    wire = wire_of(good_msg)
    now = T0_NS + 10**9
    bad = {
        "bad_time": pack({**wire, "t_capture_ns": M.INT63_MAX, "t_publish_ns": M.INT63_MAX}),
        "key_mismatch": pack({**wire, "cam_id": "cam1"}),
        "bad_version": pack({**wire, "v": 2}),
        "not_msgpack": good[:-1],
    }

    def cost(payload: bytes) -> float:
        def once() -> None:
            try:
                M.decode(payload, "features", key_cam_id="cam0", now_ns=now)
            except M.MessageError:
                pass
        return min(timeit.repeat(once, number=20, repeat=7)) / 20

    good_s = cost(good)
    for reason, payload in bad.items():
        assert _reason(lambda p=payload: M.decode(p, "features", key_cam_id="cam0", now_ns=now)) == reason
        bad_s = cost(payload)
        # measured: good 390 us; these 30-60 us (one msgpack unpack, no field built)
        assert bad_s < 0.5 * good_s, (reason, bad_s * 1e6, good_s * 1e6)


# --- per-hand fields (docs/protocol.md, "Hands") ------------------------------------------------


def test_hand_fields_are_optional_round_trip_and_validated() -> None:
    plain = make_pose()
    assert "hand_id" not in plain.to_wire() and "side" not in plain.to_wire()
    assert M.decode(plain.encode()).hand_id is None
    left = make_pose(hand_id="left_glove", side="left")
    back = M.decode(left.encode())
    assert (back.hand_id, back.side) == ("left_glove", "left")
    ref = M.decode(make_reference(hand_id="h2", side="right").encode())
    assert (ref.hand_id, ref.side) == ("h2", "right")
    for field_name, bad in (("hand_id", "a b"), ("hand_id", 3), ("side", "both"), ("side", "")):
        wire = wire_of(left)
        wire[field_name] = bad
        assert reason_of(pack(wire)) == "bad_field", (field_name, bad)
    with pytest.raises(M.MessageError):
        make_pose(side="Left")
