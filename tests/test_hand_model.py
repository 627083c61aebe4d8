"""The 26-DOF hand model: the shipped default hand, the DOF layout, malformed hand files, limits."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError
from common.geometry import rot_x, rot_y, rot_z, rotvec_to_matrix
from common.hand_model import (
    DOF_NAMES,
    FINGERS,
    JOINT_DOF_NAMES,
    N_DOF,
    HandModel,
    check_hands,
    default_hand_path,
    finger_slice,
    hand_from_dict,
    load_default_hand,
    load_hand_model,
    load_hands,
    open_hand_pose,
    resolve_hand_arg,
    split_pose,
)

DEFAULT_TOML = Path(str(resources.files("common") / "data" / "default_hand.toml"))

# The documented order (common/hand_model.py docstring, docs/hand-model.md), written out.
EXPECTED_DOF_NAMES = [
    "root_tx_m", "root_ty_m", "root_tz_m", "root_rx_rad", "root_ry_rad", "root_rz_rad",
    "thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp", "thumb_ip",
    "index_mcp_abd", "index_mcp_flex", "index_pip", "index_dip",
    "middle_mcp_abd", "middle_mcp_flex", "middle_pip", "middle_dip",
    "ring_mcp_abd", "ring_mcp_flex", "ring_pip", "ring_dip",
    "little_mcp_abd", "little_mcp_flex", "little_pip", "little_dip",
]


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def default_text() -> str:
    return DEFAULT_TOML.read_text()


# --- the shipped default hand --------------------------------------------------------------


def test_default_hand_loads(hand):
    assert hand.name == "default-adult-right"
    assert hand.side == "right"
    assert hand.hand_length_m == pytest.approx(0.189)
    assert hand.dip_over_pip == pytest.approx(0.6667)
    assert hand.ring_fraction == pytest.approx(0.5)
    assert Path(hand.source_path).name == "default_hand.toml"
    assert hand.base2root.shape == (5, 4, 4)
    assert hand.link_lengths_m.shape == (5, 3)
    assert hand.link_radii_m.shape == (5, 3)
    assert hand.limits_rad.shape == (5, 4, 2)
    assert hand.ring_colors_rgb.shape == (5, 3) and hand.ring_colors_rgb.dtype == np.uint8
    assert np.all(hand.link_lengths_m > 0) and np.all(hand.link_radii_m > 0)
    assert np.all(hand.limits_rad[..., 0] <= hand.limits_rad[..., 1])
    # The open hand (all finger DOF zero) is a legal posture: the paper starts from it.
    assert np.all(hand.within_limits(np.zeros((5, 4))))


def test_default_hand_matches_the_toml_file(hand, default_text):
    raw = tomllib.loads(default_text)
    for i, name in enumerate(FINGERS):
        f = raw["finger"][name]
        np.testing.assert_array_equal(hand.link_lengths_m[i], f["link_lengths_m"])
        np.testing.assert_array_equal(hand.base2root[i, :3, 3], f["base_position_m"])
        roll, pitch, yaw = f["base_rpy_rad"]
        # R = Rz(yaw) Ry(pitch) Rx(roll), as the file's comment says.
        np.testing.assert_allclose(hand.base2root[i, :3, :3], rot_z(yaw) @ rot_y(pitch) @ rot_x(roll),
                                   atol=1e-15)
        np.testing.assert_array_equal(hand.base2root[i, 3], [0, 0, 0, 1])
        assert hand.ring_colors_rgb[i].tolist() == f["ring_color_rgb"]
        joints = list(f["limits_rad"])
        np.testing.assert_array_equal(hand.limits_rad[i], [f["limits_rad"][j] for j in joints])
    # Thumb joints and finger joints in the documented order.
    assert list(raw["finger"]["thumb"]["limits_rad"]) == ["cmc_abd", "cmc_flex", "mcp", "ip"]
    assert list(raw["finger"]["index"]["limits_rad"]) == ["mcp_abd", "mcp_flex", "pip", "dip"]


def test_default_hand_derived_quantities(hand):
    np.testing.assert_allclose(hand.finger_lengths_m, hand.link_lengths_m.sum(axis=1))
    np.testing.assert_allclose(hand.ring_offsets_m, 0.5 * hand.link_lengths_m[:, 2])
    # The middle finger is the longest finger, the little the shortest of index..little.
    assert np.argmax(hand.finger_lengths_m[1:]) == 1
    assert np.argmin(hand.finger_lengths_m[1:]) == 3
    lim = hand.dof_limits_rad
    assert lim.shape == (20, 2)
    np.testing.assert_array_equal(lim[4], hand.limits_rad[1, 0])  # index_mcp_abd
    np.testing.assert_array_equal(lim[19], hand.limits_rad[4, 3])  # little_dip
    np.testing.assert_allclose(hand.dof_range_rad, lim[:, 1] - lim[:, 0])
    assert np.all(hand.dof_range_rad > 0)


def test_default_palm_markers(hand):
    assert sorted(hand.palm_markers) == [0, 1]
    dorsal, palmar = hand.marker(0), hand.marker(1)
    assert (dorsal.face, palmar.face) == ("dorsal", "palmar")
    for m in (dorsal, palmar):
        assert m.side_m == pytest.approx(0.030)
        R = m.marker2root[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(m.marker2root[3], [0, 0, 0, 1])
    # The marker z axis (out of the printed face) points out of its face of the palm,
    # and each marker sits on its palm surface (z = +-thickness / 2).
    np.testing.assert_allclose(dorsal.marker2root[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(palmar.marker2root[:3, 2], [0, 0, -1], atol=1e-12)
    assert dorsal.marker2root[2, 3] == pytest.approx(hand.palm_thickness_m / 2)
    assert palmar.marker2root[2, 3] == pytest.approx(-hand.palm_thickness_m / 2)
    np.testing.assert_allclose(dorsal.marker2root[:3, :3], rotvec_to_matrix(np.array([0, 0, -np.pi / 2])))


def test_unknown_marker_id_raises_key_error_naming_known_ids(hand):
    with pytest.raises(KeyError, match=r"\[0, 1\]"):
        hand.marker(7)


def test_load_by_explicit_path_equals_default(hand):
    again = load_hand_model(DEFAULT_TOML)
    np.testing.assert_array_equal(again.base2root, hand.base2root)
    np.testing.assert_array_equal(again.limits_rad, hand.limits_rad)
    assert again.source_path == str(DEFAULT_TOML)


# --- the DOF layout ------------------------------------------------------------------------


def test_dof_names_documented_order():
    assert N_DOF == 26
    assert len(DOF_NAMES) == 26
    assert len(set(DOF_NAMES)) == 26
    assert list(DOF_NAMES) == EXPECTED_DOF_NAMES
    assert list(JOINT_DOF_NAMES) == EXPECTED_DOF_NAMES[6:]


def test_finger_slice_selects_each_fingers_names():
    for i, name in enumerate(FINGERS):
        names = DOF_NAMES[finger_slice(i)]
        assert len(names) == 4
        assert all(n.startswith(name + "_") for n in names)
    assert finger_slice(0) == slice(6, 10)
    assert finger_slice(4) == slice(22, 26)


def test_split_pose_and_open_hand():
    pose = np.arange(26.0)
    t, rv, fingers = split_pose(pose)
    np.testing.assert_array_equal(t, [0, 1, 2])
    np.testing.assert_array_equal(rv, [3, 4, 5])
    assert fingers.shape == (5, 4)
    np.testing.assert_array_equal(fingers[1], pose[finger_slice(1)])
    _, _, batch = split_pose(np.zeros((2, 3, 26)))
    assert batch.shape == (2, 3, 5, 4)
    with pytest.raises(ValueError, match="26"):
        split_pose(np.zeros(25))
    p = open_hand_pose((0.1, 0.2, 0.3), (1.0, 2.0, 3.0))
    assert p.shape == (26,)
    np.testing.assert_array_equal(p[:6], [1, 2, 3, 0.1, 0.2, 0.3])
    assert np.all(p[6:] == 0)


# --- within_limits / clip_fingers ----------------------------------------------------------


def test_within_limits_per_finger(hand):
    ang = np.zeros((5, 4))
    assert hand.within_limits(ang).tolist() == [True] * 5
    ang[2, 2] = hand.limits_rad[2, 2, 1] + 1e-3  # middle PIP over its limit
    ang[4, 0] = hand.limits_rad[4, 0, 0] - 1e-3  # little abduction under its limit
    assert hand.within_limits(ang).tolist() == [True, True, False, True, False]
    # Exactly at the limits is inside; the tolerance is honoured.
    at = hand.limits_rad[..., 1].copy()
    assert np.all(hand.within_limits(at))
    assert np.all(hand.within_limits(at + 1e-10))
    assert not np.any(hand.within_limits(at + 1e-8))
    assert np.all(hand.within_limits(at + 1e-3, tol_rad=2e-3))


def test_within_limits_batched(hand):
    rng = np.random.default_rng(3)
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]
    ang = rng.uniform(lo - 0.3, hi + 0.3, size=(7, 11, 5, 4))
    got = hand.within_limits(ang)
    assert got.shape == (7, 11, 5)
    expected = np.all((ang >= lo) & (ang <= hi), axis=-1)
    np.testing.assert_array_equal(got, expected)
    assert got.any() and not got.all()


def test_clip_fingers(hand):
    rng = np.random.default_rng(4)
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]
    ang = rng.uniform(lo - 1.0, hi + 1.0, size=(50, 5, 4))
    clipped = hand.clip_fingers(ang)
    assert clipped.shape == ang.shape
    assert np.all(hand.within_limits(clipped, tol_rad=0.0))
    inside = (ang >= lo) & (ang <= hi)
    np.testing.assert_array_equal(clipped[inside], ang[inside])  # untouched where legal
    np.testing.assert_array_equal(clipped[ang > hi], np.broadcast_to(hi, ang.shape)[ang > hi])
    np.testing.assert_array_equal(clipped[ang < lo], np.broadcast_to(lo, ang.shape)[ang < lo])
    np.testing.assert_array_equal(hand.clip_fingers(clipped), clipped)  # idempotent


# --- malformed hand files ------------------------------------------------------------------


def _variant(tmp_path: Path, text: str, old: str, new: str) -> Path:
    assert text.count(old) == 1, f"test setup: {old!r} must occur exactly once"
    path = tmp_path / "hand.toml"
    path.write_text(text.replace(old, new))
    return path


INDEX_LENGTHS = "link_lengths_m = [0.0501, 0.0270, 0.0183]\n"

MALFORMED = {
    "missing link length": (INDEX_LENGTHS, "", "finger.index.link_lengths_m"),
    "negative link length": (INDEX_LENGTHS, "link_lengths_m = [0.0501, -0.0270, 0.0183]\n",
                             "finger.index.link_lengths_m"),
    "zero link length": ("link_lengths_m = [0.0389, 0.0221, 0.0176]",
                         "link_lengths_m = [0.0389, 0.0, 0.0176]", "finger.little.link_lengths_m"),
    "wrong-length link array": (INDEX_LENGTHS, "link_lengths_m = [0.0501, 0.0270]\n",
                                "finger.index.link_lengths_m"),
    "wrong-length base position": ("base_position_m = [0.071, 0.004, 0.0]",
                                   "base_position_m = [0.071, 0.004]", "finger.middle.base_position_m"),
    "non-numeric array": ("base_rpy_rad = [0.0, 0.0, -0.08]", 'base_rpy_rad = [0.0, "a", -0.08]',
                          "finger.ring.base_rpy_rad"),
    "limits low > high": ("[finger.index.limits_rad]\nmcp_abd = [-0.35, 0.35]\nmcp_flex = [-0.35, 1.57]\n"
                          "pip = [0.0, 1.75]",
                          "[finger.index.limits_rad]\nmcp_abd = [-0.35, 0.35]\nmcp_flex = [-0.35, 1.57]\n"
                          "pip = [1.75, 0.0]", "finger.index.limits_rad.pip"),
    "missing thumb limit": ("ip = [-0.20, 1.40]\n", "", "finger.thumb.limits_rad.ip"),
    "duplicate palm marker id": ("id = 1\n", "id = 0\n", "palm_marker[1].id"),
    "bad face": ('face = "palmar"', 'face = "side"', "palm_marker[1].face"),
    "negative marker side": ("side_m = 0.030\nmarker2root_translation_m = [0.040, 0.0, 0.014]",
                             "side_m = -0.030\nmarker2root_translation_m = [0.040, 0.0, 0.014]",
                             "palm_marker[0].side_m"),
    "colour out of range": ("ring_color_rgb = [230, 30, 30]", "ring_color_rgb = [300, 30, 30]",
                            "finger.thumb.ring_color_rgb"),
    "coupling out of range": ("dip_over_pip = 0.6667", "dip_over_pip = -0.5", "coupling.dip_over_pip"),
    "unknown side": ('side = "right"', 'side = "both"', "side"),
    "bad hand id": ('hand_id = "right"', 'hand_id = "a/b"', "hand_id"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_hand_file_names_path_and_field(tmp_path, default_text, case):
    old, new, field = MALFORMED[case]
    path = _variant(tmp_path, default_text, old, new)
    with pytest.raises(ConfigError) as info:
        load_hand_model(path)
    err = info.value
    assert err.field == field
    assert err.path == str(path)
    assert str(path) in str(err)
    assert f"'{field}'" in str(err)


def test_variant_helper_leaves_a_valid_file_valid(tmp_path, default_text):
    # Guards the test above: an identity edit of the default must load.
    path = _variant(tmp_path, default_text, INDEX_LENGTHS, INDEX_LENGTHS)
    assert load_hand_model(path).name == "default-adult-right"


def test_missing_finger(tmp_path, default_text):
    start = default_text.index("[finger.little]")
    end = default_text.index("# Palm markers")
    path = tmp_path / "hand.toml"
    path.write_text(default_text[:start] + default_text[end:])
    with pytest.raises(ConfigError) as info:
        load_hand_model(path)
    assert info.value.field == "finger.little"
    assert str(path) in str(info.value) and "a value (field is missing)" in str(info.value)


def test_no_palm_markers(tmp_path, default_text):
    head = default_text[: default_text.index("[[palm_marker]]")]
    path = tmp_path / "hand.toml"
    path.write_text(head)
    with pytest.raises(ConfigError, match="palm_marker") as info:
        load_hand_model(path)
    assert str(path) in str(info.value)


def test_bad_toml_syntax(tmp_path, default_text):
    path = _variant(tmp_path, default_text, "hand_length_m = 0.189", "hand_length_m = = 0.189")
    with pytest.raises(ConfigError, match="valid TOML") as info:
        load_hand_model(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "no-such-hand.toml"
    with pytest.raises(ConfigError, match="existing TOML file") as info:
        load_hand_model(path)
    assert info.value.path == str(path)
    assert str(path) in str(info.value)


def test_config_error_is_a_value_error(tmp_path):
    with pytest.raises(ValueError):
        load_hand_model(tmp_path / "missing.toml")


def test_hand_from_dict_uses_given_path_in_errors(default_text):
    data = tomllib.loads(default_text)
    del data["finger"]["ring"]["link_radii_m"]
    with pytest.raises(ConfigError, match=r"my-hand\.toml: field 'finger\.ring\.link_radii_m'"):
        hand_from_dict(data, "my-hand.toml")


# --- the left hand, hand ids, several hands of one rig -------------------------------------

M3 = np.diag([1.0, -1.0, 1.0])


def test_shipped_left_hand_is_the_mirrored_right_hand(hand):
    left = load_default_hand("left")
    assert (left.side, left.hand_id, left.is_left, left.handedness) == ("left", "left", True, -1.0)
    assert (hand.side, hand.hand_id, hand.is_left, hand.handedness) == ("right", "right", False, 1.0)
    assert sorted(left.palm_markers) == [2, 3]
    assert (left.marker(2).face, left.marker(3).face) == ("dorsal", "palmar")
    np.testing.assert_array_equal(left.link_lengths_m, hand.link_lengths_m)
    np.testing.assert_array_equal(left.limits_rad, hand.limits_rad)
    # base2root = M @ right's: improper rotation blocks, mirrored origins.
    np.testing.assert_allclose(left.base2root[:, :3, :3], M3 @ hand.base2root[:, :3, :3], atol=0)
    np.testing.assert_allclose(np.linalg.det(left.base2root[:, :3, :3]), -1.0, atol=1e-12)
    np.testing.assert_allclose(left.base2root[:, :3, 3], hand.base2root[:, :3, 3] @ M3, atol=0)
    assert np.all(left.base2root[0, 1, 3] < 0)  # the thumb is on the -y side of a left hand
    lo_r, hi_r = hand.palm_box_root
    lo_l, hi_l = left.palm_box_root
    np.testing.assert_allclose([lo_l[1], hi_l[1]], [-hi_r[1], -lo_r[1]], atol=1e-15)


def test_left_palm_markers_are_proper_rotations_on_the_mirrored_palm(hand):
    left = load_default_hand("left")
    for mid_r, mid_l in ((0, 2), (1, 3)):
        r, m = hand.marker(mid_r), left.marker(mid_l)
        R = m.marker2root[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(m.marker2root[:3, 3], M3 @ r.marker2root[:3, 3], atol=1e-15)
        # the printed face points out of the same palm face as on the right hand
        np.testing.assert_allclose(R[:, 2], r.marker2root[:3, 2], atol=1e-12)
        assert m.side_m == r.side_m
    # the palmar marker sits towards the little finger: -y on a right hand, +y on a left one
    assert hand.marker(1).marker2root[1, 3] < 0 < left.marker(3).marker2root[1, 3]


def test_resolve_hand_arg_words_and_paths(tmp_path):
    assert resolve_hand_arg(None) is None
    assert resolve_hand_arg("right") == DEFAULT_TOML == default_hand_path("right")
    assert resolve_hand_arg("left").name == "default_left_hand.toml"
    assert resolve_hand_arg(tmp_path / "x.toml") == tmp_path / "x.toml"
    assert load_hand_model("left").hand_id == "left"
    assert load_hand_model(Path("left")).side == "left"  # argparse type=Path values too
    assert load_hand_model(None).hand_id == "right"
    with pytest.raises(ValueError, match="side"):
        default_hand_path("middle")


def test_hand_id_defaults_to_the_side(tmp_path, default_text):
    path = _variant(tmp_path, default_text, 'hand_id = "right"\n', "")
    assert load_hand_model(path).hand_id == "right"
    path = _variant(tmp_path, default_text.replace('side = "right"', 'side = "left"'),
                    'hand_id = "right"\n', "")
    assert load_hand_model(path).hand_id == "left"


def test_hand_model_refuses_an_unknown_side(hand):
    import dataclasses

    with pytest.raises(ValueError, match="side"):
        dataclasses.replace(hand, side="up")


def test_load_hands_words_and_checks(tmp_path):
    assert [h.hand_id for h in load_hands(None)] == ["right"]
    assert [h.hand_id for h in load_hands(["both"])] == ["right", "left"]
    assert [h.side for h in load_hands(["left", DEFAULT_TOML])] == ["left", "right"]
    with pytest.raises(ConfigError, match="hand_id"):
        load_hands(["right", "both"])


def test_check_hands_accepts_the_two_default_gloves(hand):
    check_hands([hand, load_default_hand("left")])
    check_hands([hand])


def test_check_hands_refuses_a_shared_hand_id_or_marker_id(hand, tmp_path, default_text):
    with pytest.raises(ConfigError, match="hand_id") as info:
        check_hands([hand, hand])
    assert info.value.field == "hand_id"
    # a left glove that reuses the right glove's marker ids (a left file with ids 0/1)
    path = tmp_path / "left01.toml"
    path.write_text(default_text.replace('side = "right"', 'side = "left"').replace('hand_id = "right"',
                                                                                      'hand_id = "left"'))
    left01 = load_hand_model(path)
    with pytest.raises(ConfigError, match=r"id 0 is also a marker of hand 'right'") as info:
        check_hands([hand, left01])
    assert info.value.field == "palm_marker.id" and info.value.path == str(path)


def test_left_hand_written_back_in_the_file_convention_round_trips():
    from sim.scene import hand_to_dict

    left = load_default_hand("left")
    data = hand_to_dict(left)
    assert data["side"] == "left" and data["hand_id"] == "left"
    raw = tomllib.loads(default_hand_path("left").read_text())
    np.testing.assert_allclose(data["finger"]["thumb"]["base_position_m"],
                               raw["finger"]["thumb"]["base_position_m"], atol=1e-15)
    back = hand_from_dict(data)
    np.testing.assert_allclose(back.base2root, left.base2root, atol=1e-12)
    for mid, m in left.palm_markers.items():
        np.testing.assert_allclose(back.marker(mid).marker2root, m.marker2root, atol=1e-12)
