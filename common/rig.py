"""Camera rigs: a named set of calibrated cameras, read from and written to TOML.

File format (one `[[camera]]` table per camera)::

    name = "sim-2cam"                  # optional, default "default"
    [[camera]]
    id = "cam0"
    width_px = 640
    height_px = 480
    fx = 600.0                         # px, > 0
    fy = 600.0
    cx = 320.0                         # px
    cy = 240.0
    dist = [k1, k2, p1, p2, k3]        # optional, OpenCV order, 0/4/5/8 values
    # optional extrinsics, one of:
    cam2world = [[...4x4...]]          # rigid transform, camera frame -> world frame
    cam2world_rotvec_rad = [rx, ry, rz]
    cam2world_translation_m = [x, y, z]
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.camera import DIST_LENGTHS, CameraModel, rigid_transform_problem
from common.config import ConfigError, Fields, load_toml
from common.geometry import matrix_to_rotvec, pose_to_transform

DEFAULT_RIG_NAME = "default"
# Rig names and camera ids go into Zenoh key expressions: no '/', '*', '$', '?', '#'.
_ID_RE = re.compile(r"[A-Za-z0-9_.-]+")
_ID_EXPECTED = "a non-empty string of letters, digits, '_', '-', '.'"

_CAMERA_KEYS = (
    "id", "width_px", "height_px", "fx", "fy", "cx", "cy", "dist",
    "cam2world", "cam2world_rotvec_rad", "cam2world_translation_m",
)


@dataclass(frozen=True)
class Rig:
    """A named set of cameras, keyed by camera id in file order."""

    name: str
    cameras: dict[str, CameraModel]

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("a rig needs at least one camera")
        for key, cam in self.cameras.items():
            if key != cam.cam_id:
                raise ValueError(f"cameras[{key!r}] holds camera {cam.cam_id!r}")

    @property
    def has_extrinsics(self) -> bool:
        """True if every camera has a cam2world transform."""
        return all(cam.cam2world is not None for cam in self.cameras.values())

    @property
    def reference_camera_id(self) -> str:
        """The first camera in the file: the one other cameras are calibrated against."""
        return next(iter(self.cameras))

    @property
    def camera_ids(self) -> list[str]:
        return list(self.cameras)


def _identifier(f: Fields, key: str, default: Any = ...) -> str:
    value = f.raw(key, default)
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise f.error(key, _ID_EXPECTED, value)
    return value


def _camera_from_fields(f: Fields) -> CameraModel:
    for key in f.table:
        if key not in _CAMERA_KEYS:
            raise f.error(key, f"no unknown key (known: {', '.join(_CAMERA_KEYS)})", key)
    cam_id = _identifier(f, "id")
    width_px = f.integer("width_px", minimum=1)
    height_px = f.integer("height_px", minimum=1)
    fx = f.number("fx", positive=True)
    fy = f.number("fy", positive=True)
    cx = f.number("cx")
    cy = f.number("cy")
    dist = f.array("dist", default=[], lengths=DIST_LENGTHS)

    has_matrix = f.has("cam2world")
    has_rotvec = f.has("cam2world_rotvec_rad")
    has_trans = f.has("cam2world_translation_m")
    cam2world = None
    if has_matrix and (has_rotvec or has_trans):
        raise f.error(
            "cam2world",
            "either cam2world or cam2world_rotvec_rad + cam2world_translation_m, not both",
        )
    if has_matrix:
        cam2world = f.array("cam2world", shape=(4, 4))
        problem = rigid_transform_problem(cam2world)
        if problem is not None:
            raise f.error("cam2world", f"a rigid transform: {problem}")
    elif has_rotvec or has_trans:
        if not has_trans:
            raise f.error("cam2world_translation_m", "a value (cam2world_rotvec_rad needs it)")
        if not has_rotvec:
            raise f.error("cam2world_rotvec_rad", "a value (cam2world_translation_m needs it)")
        rotvec = f.array("cam2world_rotvec_rad", shape=(3,))
        t_m = f.array("cam2world_translation_m", shape=(3,))
        cam2world = pose_to_transform(rotvec, t_m)

    try:
        return CameraModel.from_intrinsics(
            cam_id, width_px, height_px, fx, fy, cx, cy, dist=dist, cam2world=cam2world
        )
    except ValueError as exc:  # not expected after the checks above; still name the camera
        raise ConfigError(f.path, f.prefix, f"a valid camera ({exc})") from None


def rig_from_dict(data: dict[str, Any], path: str | Path) -> Rig:
    """Build a Rig from parsed TOML `data`; `path` names the file in ConfigErrors."""
    root = Fields(str(path), data)
    name = _identifier(root, "name", default=DEFAULT_RIG_NAME)
    tables = root.subs("camera")
    if not tables:
        raise root.error("camera", "at least one [[camera]] table")
    cameras: dict[str, CameraModel] = {}
    for f in tables:
        cam = _camera_from_fields(f)
        if cam.cam_id in cameras:
            raise f.error("id", "a camera id not used by an earlier camera", cam.cam_id)
        cameras[cam.cam_id] = cam
    return Rig(name=name, cameras=cameras)


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig TOML file; any problem raises ConfigError."""
    return rig_from_dict(load_toml(path), path)


def _toml_float(x: float) -> str:
    return repr(float(x))  # shortest round-trip repr is valid TOML (1e-05, -0.0, 600.0)


def _toml_list(values: np.ndarray) -> str:
    return "[" + ", ".join(_toml_float(v) for v in np.asarray(values).ravel()) + "]"


def rig_to_toml(rig: Rig) -> str:
    """Rig file text that `load_rig` reads back to the same cameras (floats exact
    for intrinsics; extrinsics written as rotvec + translation, ~1e-15)."""
    lines = [
        "# Camera rig: intrinsics in px, OpenCV distortion order (k1, k2, p1, p2, k3, ...),",
        "# cam2world maps camera-frame points (x right, y down, z forward) to the world frame.",
        f"name = {json.dumps(rig.name, ensure_ascii=False)}",
    ]
    for cam in rig.cameras.values():
        # Shortest OpenCV length that keeps every nonzero coefficient.
        n_dist = 8 if np.any(cam.dist[5:]) else 5
        lines += [
            "",
            "[[camera]]",
            f"id = {json.dumps(cam.cam_id, ensure_ascii=False)}",
            f"width_px = {cam.width_px}",
            f"height_px = {cam.height_px}",
            f"fx = {_toml_float(cam.fx)}",
            f"fy = {_toml_float(cam.fy)}",
            f"cx = {_toml_float(cam.cx)}",
            f"cy = {_toml_float(cam.cy)}",
            f"dist = {_toml_list(cam.dist[:n_dist])}",
        ]
        if cam.cam2world is not None:
            rotvec = matrix_to_rotvec(cam.cam2world[:3, :3])
            lines += [
                f"cam2world_rotvec_rad = {_toml_list(rotvec)}",
                f"cam2world_translation_m = {_toml_list(cam.cam2world[:3, 3])}",
            ]
    return "\n".join(lines) + "\n"



def default_sim_rig_path() -> Path:
    """The shipped simulated rig (two VGA cameras about 75 deg apart, 0.67 m from the hand)."""
    from importlib import resources

    return Path(str(resources.files("common") / "data" / "sim-2cam.toml"))
