"""Rig files: the shipped rig, round trips through TOML, and malformed files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from common.camera import CameraModel
from common.config import ConfigError
from common.geometry import pose_to_transform
from common.rig import Rig, load_rig, rig_from_dict, rig_to_toml

SIM_RIG = Path(__file__).resolve().parents[1] / "common" / "data" / "sim-2cam.toml"

CAM0 = """
[[camera]]
id = "cam0"
width_px = 640
height_px = 480
fx = 600.0
fy = 600.0
cx = 320.0
cy = 240.0
"""

CAM1 = CAM0.replace('"cam0"', '"cam1"')


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


# --- the shipped simulated rig ------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_rig() -> Rig:
    return load_rig(SIM_RIG)


def test_sim_rig_loads_with_extrinsics(sim_rig):
    assert sim_rig.name == "sim-2cam"
    assert list(sim_rig.cameras) == ["cam0", "cam1"]
    assert sim_rig.reference_camera_id == "cam0"
    assert sim_rig.has_extrinsics
    for cam in sim_rig.cameras.values():
        assert (cam.width_px, cam.height_px) == (640, 480)
        assert cam.dist[:2].tolist() == [-0.05, 0.01]


def test_sim_rig_cameras_look_at_the_origin(sim_rig):
    for cam in sim_rig.cameras.values():
        uv = cam.project_world(np.zeros(3))
        np.testing.assert_allclose(uv, [cam.cx, cam.cy], atol=1e-3)
        assert np.hypot(uv[0] - 319.5, uv[1] - 239.5) < 5.0  # near the image centre
        # World up (+z) appears as image up (smaller v): no roll, not upside down.
        assert cam.project_world(np.array([0.0, 0.0, 0.05]))[1] < uv[1] - 20


def test_sim_rig_geometry(sim_rig):
    positions = [cam.cam2world[:3, 3] for cam in sim_rig.cameras.values()]
    axes = [cam.cam2world[:3, 2] for cam in sim_rig.cameras.values()]
    for pos in positions:
        assert 0.5 <= np.linalg.norm(pos) <= 0.8
        assert 0.2 <= pos[2] <= 0.4
    angle_deg = np.degrees(np.arccos(axes[0] @ axes[1]))
    assert 70.0 <= angle_deg <= 80.0
    # cam0 is on the left (-x), cam1 on the right, both on the -y side.
    assert positions[0][0] < 0 < positions[1][0]
    assert positions[0][1] < 0 and positions[1][1] < 0


def test_sim_rig_sees_a_hand_workspace(sim_rig):
    grid = np.stack(np.meshgrid(*[np.linspace(-0.1, 0.1, 5)] * 3), -1)  # 20 cm cube
    for cam in sim_rig.cameras.values():
        assert cam.in_image(cam.project_world(grid)).all()


# --- valid files and round trips ----------------------------------------------------------


def test_minimal_rig_defaults(tmp_path):
    rig = load_rig(write(tmp_path, CAM0 + CAM1))
    assert rig.name == "default"
    assert rig.camera_ids == ["cam0", "cam1"]
    assert not rig.has_extrinsics
    assert rig.cameras["cam0"].dist.tolist() == [0.0] * 8
    assert rig.cameras["cam1"].K[0, 0] == 600.0


def test_matrix_and_rotvec_extrinsics_agree(tmp_path):
    T = pose_to_transform(np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.0, 0.25]))
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in T)
    text = (
        CAM0 + f"cam2world = [{rows}]\n"
        + CAM1 + "cam2world_rotvec_rad = [0.1, -0.2, 0.3]\n"
        + "cam2world_translation_m = [0.5, 0.0, 0.25]\n"
    )
    rig = load_rig(write(tmp_path, text))
    assert rig.has_extrinsics
    np.testing.assert_allclose(rig.cameras["cam0"].cam2world, T, atol=1e-15)
    np.testing.assert_allclose(rig.cameras["cam1"].cam2world, T, atol=1e-15)


def test_partial_extrinsics_is_not_has_extrinsics(tmp_path):
    text = CAM0 + "cam2world = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n" + CAM1
    rig = load_rig(write(tmp_path, text))
    assert rig.cameras["cam0"].has_extrinsics and not rig.cameras["cam1"].has_extrinsics
    assert not rig.has_extrinsics


def assert_same_cameras(a: Rig, b: Rig) -> None:
    assert a.name == b.name
    assert list(a.cameras) == list(b.cameras)
    for ca, cb in zip(a.cameras.values(), b.cameras.values(), strict=True):
        assert (ca.cam_id, ca.width_px, ca.height_px) == (cb.cam_id, cb.width_px, cb.height_px)
        np.testing.assert_array_equal(ca.K, cb.K)
        np.testing.assert_array_equal(ca.dist, cb.dist)
        if ca.cam2world is None:
            assert cb.cam2world is None
        else:
            np.testing.assert_allclose(ca.cam2world, cb.cam2world, atol=1e-14)


def test_sim_rig_round_trips_through_toml(sim_rig, tmp_path):
    path = write(tmp_path, rig_to_toml(sim_rig))
    assert_same_cameras(sim_rig, load_rig(path))


def test_rig_to_toml_round_trips_odd_values(tmp_path):
    # 8 distortion coefficients, tiny floats, a rotation near pi, no extrinsics, odd id.
    near_pi = pose_to_transform(np.array([0.0, np.pi - 1e-9, 0.0]), np.array([1e-7, -2.5, 0]))
    rig = Rig(
        name="lab_3.b",
        cameras={
            "c-0": CameraModel.from_intrinsics(
                "c-0", 1280, 720, 912.345678901234, 910.1, 641.123456789, 359.9,
                dist=(-0.1, 1e-5, 3e-17, -0.0, 0.2, 0.01, -0.002, 0.0003), cam2world=near_pi,
            ),
            "c_1": CameraModel.from_intrinsics("c_1", 640, 480, 600, 600, 320, 240),
        },
    )
    text = rig_to_toml(rig)
    assert "dist = [-0.1, 1e-05" in text
    assert "cam2world" not in text.split('id = "c_1"')[1]
    assert_same_cameras(rig, rig_from_dict(tomllib.loads(text), "<memory>"))


def test_rig_rejects_mismatched_keys():
    cam = CameraModel.from_intrinsics("cam0", 640, 480, 600, 600, 320, 240)
    with pytest.raises(ValueError, match="cam0"):
        Rig(name="x", cameras={"other": cam})
    with pytest.raises(ValueError, match="at least one camera"):
        Rig(name="x", cameras={})


# --- malformed files ----------------------------------------------------------------------

NOT_ORTHONORMAL = "cam2world = [[1,0,0,0],[0,1.1,0,0],[0,0,1,0],[0,0,0,1]]\n"
MIRRORED = "cam2world = [[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
BAD_LAST_ROW = "cam2world = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]\n"

MALFORMED = {
    "missing fx": (CAM0.replace("fx = 600.0\n", ""), "camera[0].fx", "missing"),
    "negative width": (CAM0.replace("width_px = 640", "width_px = -640"),
                       "camera[0].width_px", ">= 1"),
    "zero height": (CAM0.replace("height_px = 480", "height_px = 0"),
                    "camera[0].height_px", ">= 1"),
    "float width": (CAM0.replace("width_px = 640", "width_px = 640.0"),
                    "camera[0].width_px", "integer"),
    "zero fy": (CAM0 + CAM1.replace("fy = 600.0", "fy = 0.0"), "camera[1].fy", "> 0"),
    "nan cx": (CAM0.replace("cx = 320.0", "cx = nan"), "camera[0].cx", "finite"),
    "string cy": (CAM0.replace("cy = 240.0", 'cy = "240"'), "camera[0].cy", "number"),
    "dist length 3": (CAM0 + "dist = [0.1, 0.2, 0.3]\n", "camera[0].dist", "0 or 4 or 5 or 8"),
    "non-orthonormal cam2world": (CAM0 + CAM1 + NOT_ORTHONORMAL, "camera[1].cam2world",
                                  "orthonormal"),
    "mirrored cam2world": (CAM0 + MIRRORED, "camera[0].cam2world", "det +1"),
    "bad last row": (CAM0 + BAD_LAST_ROW, "camera[0].cam2world", "last row"),
    "3x3 cam2world": (CAM0 + "cam2world = [[1,0,0],[0,1,0],[0,0,1]]\n",
                      "camera[0].cam2world", "shape (4, 4)"),
    "both extrinsics forms": (
        CAM0 + "cam2world = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
        + "cam2world_rotvec_rad = [0, 0, 0]\ncam2world_translation_m = [0, 0, 0]\n",
        "camera[0].cam2world", "not both",
    ),
    "rotvec without translation": (CAM0 + "cam2world_rotvec_rad = [0, 0, 0]\n",
                                   "camera[0].cam2world_translation_m", "needs it"),
    "translation of length 2": (
        CAM0 + "cam2world_rotvec_rad = [0, 0, 0]\ncam2world_translation_m = [0, 0]\n",
        "camera[0].cam2world_translation_m", "shape (3,)",
    ),
    "duplicate ids": (CAM0 + CAM1.replace('"cam1"', '"cam0"'), "camera[1].id", "not used"),
    "empty id": (CAM0.replace('"cam0"', '""'), "camera[0].id", "non-empty"),
    "slash in id": (CAM0.replace('"cam0"', '"cam/0"'), "camera[0].id", "letters"),
    "missing id": (CAM0.replace('id = "cam0"\n', ""), "camera[0].id", "missing"),
    "typo key": (CAM0 + "fxx = 600.0\n", "camera[0].fxx", "unknown key"),
    "no cameras": ('name = "x"\n', "camera", "missing"),
    "empty camera list": ("camera = []\n", "camera", "at least one"),
    "bad rig name": ('name = "a b"\n' + CAM0, "name", "letters"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_rig_raises_config_error_naming_file_and_field(case, tmp_path):
    text, field, expected = MALFORMED[case]
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_rig(path)
    msg = str(info.value)
    assert str(path) in msg
    assert f"'{field}'" in msg
    assert info.value.field == field
    assert expected in msg


def test_bad_toml_syntax_raises_config_error(tmp_path):
    path = write(tmp_path, CAM0.replace("fx = 600.0", "fx = = 600.0"))
    with pytest.raises(ConfigError, match="valid TOML") as info:
        load_rig(path)
    assert str(path) in str(info.value)
    assert "line" in str(info.value)  # the parser's position is kept


def test_missing_file_raises_config_error(tmp_path):
    path = tmp_path / "nope" / "rig.toml"
    with pytest.raises(ConfigError, match="existing TOML file") as info:
        load_rig(path)
    assert str(path) in str(info.value)


def test_rig_from_dict_names_the_given_path():
    with pytest.raises(ConfigError, match="from-calibration: field 'camera'"):
        rig_from_dict({"name": "x"}, "from-calibration")
