"""Randomised scenes of the simulated glove (issue 12): a seeded domain the detector is not
tuned to, with the same ground truth as the default scene.

`draw_scene(seed)` draws a frozen `SceneParams`; `RandomisedScene(params)` renders with it.
Every parameter family varies with the seed:

- background: the default clutter plus furniture (table, shelves with books), screens
  (bright panels with a dark bezel), a person behind or beside the hand (face, hair, shirt,
  arms with skin tones), dark objects in the glove's own colour and small saturated objects
  in the rings' colours (confusers);
- lighting (in linear light): intensity x0.6..1.4, colour temperature 2700..7500 K, a
  directional gradient over the image and the glove's light direction and shading, soft
  shadows, the hand's soft shadow on the background; one scene in eight is overexposed
  (exposure x1.8..2.6, clipping) and one in eight dim (x0.3..0.45, noisier);
- camera: white balance that corrects the colour temperature only partly, defocus (Gaussian,
  sigma 0..1.6 px) and motion blur (0..7 px per frame) applied in LINEAR light (decode sRGB,
  blur, re-encode, as optics do), shot and read noise, sRGB or a pure-power gamma 1.8..2.4
  encoding, JPEG quality 60..95 (the image is what a receiver of the camera's MJPEG sees);
- glove: black, navy, dark grey or dark green fabric with a weave texture and wrinkles (a
  texture that moves with the hand), the renderer's shading of curved fingers at a drawn
  strength; ring print colours jittered in saturation and value;
- geometry: hand length 160..210 mm (the whole hand model scaled, `SceneParams.hand`; the
  tracker must use that hand: `hand_toml` writes its file), palm-marker side 20..40 mm (as
  large as fits the palm face), ring band width 6..14 mm, camera distances 0.4..1.2 m, an
  occluder (a bar, a box or another arm) passing in front of the hand in half the scenes;
- motion: the project's library motion (`sim.motion`) with the scene's own motion seed;
  in three scenes of four faster turns (MotionConfig.speed 1..2.2), other turn amplitudes
  and hold / transition times.

The randomised frame's ground truth is the renderer's (labels, marker corners and
visibility, ring pixels), updated for the occluder; `RenderResult.info` adds the frame's
blur (`blur_sigma_px`, `defocus_sigma_px`, `motion_blur_px`), `exposure` and `lighting`.
Seeds: `sim.seeds` (train / validation / test ranges). The default scene (`scene="default"`)
is the renderer as before, untouched by this module.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from dataclasses import asdict, dataclass
from functools import lru_cache

import cv2
import numpy as np

from common.camera import CameraModel
from common.hand_model import N_FINGERS, HandModel, load_hand_model
from common.rig import Rig
from sim import render as R
from sim.motion import GloveMotion, MotionConfig

SCENES = ("default", "randomised")
MAX_CAMERAS = 4  # camera_distance_m holds one distance per rig camera, in rig order

GLOVE_HUES = ("black", "navy", "dark_grey", "dark_green")
_GLOVE_RGB = {  # fabric colour under full light; a scene scales it by 0.75..1.25, tints it +-6 %
    "black": (24, 24, 30),
    "navy": (24, 30, 64),
    "dark_grey": (58, 58, 62),
    "dark_green": (24, 50, 32),
}
_SKIN_RGB = ((255, 219, 190), (234, 192, 160), (198, 145, 110), (160, 110, 80), (110, 72, 50), (80, 52, 38))
LIGHTING_MODES = ("normal", "overexposed", "dim")
OCCLUDERS = ("bar", "box", "arm")
MARKER_MARGIN_M = 0.004  # GloveAppearance.marker_margin_m: the white quiet zone must fit the palm face


@dataclass(frozen=True)
class SceneParams:
    """One randomised scene, drawn by `draw_scene(seed)`. Colours RGB; px at VGA width."""

    seed: int
    # background
    background_seed: int
    n_furniture: int
    n_screens: int
    person: bool
    person_offset: float  # horizontal centre of the person, -1 (left) .. 1 (right)
    person_scale: float
    skin_rgb: tuple[int, int, int]
    shirt_rgb: tuple[int, int, int]
    hair_rgb: tuple[int, int, int]
    n_glove_confusers: int
    n_ring_confusers: int
    # lighting (linear light)
    lighting: str  # LIGHTING_MODES
    intensity: float
    colour_temp_k: float
    light_dir_world: tuple[float, float, float]
    shading_strength: float
    gradient_strength: float
    gradient_angle_rad: float
    n_shadows: int
    shadow_strength: float
    hand_shadow_offset_px: tuple[float, float]
    hand_shadow_strength: float
    # camera
    exposure: float
    wb_correction: float  # share of the colour temperature's cast the auto white balance removes
    gamma: float  # 0 = the sRGB curve, else a pure power law
    read_noise: float  # linear light, 1 = full scale
    shot_noise: float  # variance per unit of linear light
    defocus_sigma_px: float
    motion_blur_px: tuple[float, float]  # per-frame length drawn in this range
    motion_blur_angle_rad: float
    jpeg_quality: int
    # glove
    glove_hue: str
    glove_rgb: tuple[int, int, int]
    fabric_strength: float
    wrinkle_strength: float
    wrinkle_period_px: float
    wrinkle_angle_rad: float
    ring_saturation: float
    ring_value: float
    # geometry
    hand_length_m: float
    marker_side_m: float  # drawn; the hand's markers are clamped to fit its palm (SceneParams.hand)
    ring_width_m: float
    camera_distance_m: tuple[float, ...]  # (MAX_CAMERAS,)
    dolly_range_m: tuple[float, float]  # the detector evaluation's dolly
    occluder: str  # "" or OCCLUDERS
    occluder_rgb: tuple[int, int, int]
    occluder_width: float  # fraction of the image width
    occluder_period_s: float
    occluder_angle_rad: float
    occluder_phase: float
    # motion
    motion_seed: int
    motion_default: bool  # the project's own MotionConfig()
    motion_speed: float
    turn_rad: float
    hold_s: float
    transition_s: float

    def motion_config(self) -> MotionConfig:
        if self.motion_default:
            return MotionConfig()
        return MotionConfig(hold_s=self.hold_s, transition_s=self.transition_s, turn_rad=self.turn_rad,
                            speed=self.motion_speed)

    def hand(self, base: HandModel | None = None) -> HandModel:
        """The scene's hand: `base` (default the shipped hand) with every length scaled to
        `hand_length_m`, its palm markers `marker_side_m` (or the largest that fits the palm
        face with its white margin; one size for all markers)."""
        base = base or load_hand_model()
        k = self.hand_length_m / base.hand_length_m
        b2r = np.array(base.base2root, float)
        b2r[:, :3, 3] *= k
        scaled = dataclasses.replace(
            base, name=f"{base.name}-scene{self.seed}", hand_length_m=self.hand_length_m,
            palm_width_m=base.palm_width_m * k, palm_thickness_m=base.palm_thickness_m * k,
            palm_length_m=base.palm_length_m * k, base2root=b2r, link_lengths_m=base.link_lengths_m * k,
            link_radii_m=base.link_radii_m * k, source_path=f"<scene {self.seed}>")
        lo, hi = scaled.palm_box_root
        side = self.marker_side_m
        for pm in base.palm_markers.values():
            c = pm.marker2root[:3, 3] * k
            room = min(c[0] - lo[0], hi[0] - c[0], c[1] - lo[1], hi[1] - c[1]) - MARKER_MARGIN_M - 0.0005
            side = min(side, 2.0 * room)
        side = round(float(side), 5)
        markers = {}
        for mid, pm in base.palm_markers.items():
            T = np.array(pm.marker2root, float)
            T[:3, 3] *= k
            markers[mid] = dataclasses.replace(pm, side_m=side, marker2root=T)
        return dataclasses.replace(scaled, palm_markers=markers)

    def hand_toml(self, base: HandModel | None = None) -> str:
        """The scene's hand as a hand-model file (`--hand`), for the services to track with."""
        from services.calibrate.hand import to_toml

        return to_toml(hand_to_dict(self.hand(base)), f"# hand of randomised scene {self.seed} (sim.scene)\n")

    def as_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


def hand_to_dict(hand: HandModel) -> dict:
    """A HandModel as hand-model TOML data (`common.hand_model.hand_from_dict` reads it back);
    a left hand's frames are written back in the file's right-hand convention."""
    from common.geometry import matrix_to_rotvec
    from common.hand_model import FINGERS, joint_names, mirror_for_side

    b2r = mirror_for_side(hand.side, hand.base2root, both_sides=False)
    fingers = {}
    for f, name in enumerate(FINGERS):
        R = b2r[f, :3, :3]
        rpy = [math.atan2(R[2, 1], R[2, 2]), math.asin(max(-1.0, min(1.0, -R[2, 0]))),
               math.atan2(R[1, 0], R[0, 0])]  # R = Rz(yaw) Ry(pitch) Rx(roll)
        fingers[name] = {
            "base_position_m": [float(x) for x in b2r[f, :3, 3]],
            "base_rpy_rad": [float(x) for x in rpy],
            "link_lengths_m": [float(x) for x in hand.link_lengths_m[f]],
            "link_radii_m": [float(x) for x in hand.link_radii_m[f]],
            "ring_color_rgb": [int(x) for x in hand.ring_colors_rgb[f]],
            "limits_rad": {j: [float(v) for v in hand.limits_rad[f, i]]
                           for i, j in enumerate(joint_names(name))},
        }
    markers = []
    for m in hand.palm_markers.values():
        T = mirror_for_side(hand.side, m.marker2root, both_sides=True)
        markers.append({"id": int(m.marker_id), "face": m.face, "side_m": float(m.side_m),
                        "marker2root_translation_m": [float(x) for x in T[:3, 3]],
                        "marker2root_rotvec_rad": [float(x) for x in matrix_to_rotvec(T[:3, :3])]})
    return {"name": hand.name, "side": hand.side, "hand_id": hand.hand_id,
            "hand_length_m": float(hand.hand_length_m),
            "coupling": {"dip_over_pip": float(hand.dip_over_pip)},
            "ring_marker": {"fraction_of_distal": float(hand.ring_fraction)},
            "palm": {"width_m": float(hand.palm_width_m), "thickness_m": float(hand.palm_thickness_m),
                     "length_m": float(hand.palm_length_m)},
            "finger": fingers, "palm_marker": markers}


def draw_scene(seed: int) -> SceneParams:
    """The randomised scene of `seed` (deterministic). Use seeds from `sim.seeds`."""
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    u = rng.uniform

    def rgb(lo, hi) -> tuple[int, int, int]:
        return tuple(int(rng.integers(a, b + 1)) for a, b in zip(lo, hi, strict=True))

    lighting = LIGHTING_MODES[int(rng.choice(3, p=[0.75, 0.125, 0.125]))]
    exposure = {"normal": u(0.8, 1.25), "overexposed": u(1.8, 2.6), "dim": u(0.3, 0.45)}[lighting]
    hue = GLOVE_HUES[int(rng.choice(4, p=[0.3, 0.25, 0.25, 0.2]))]
    light = np.array([u(-0.8, 0.8), u(-1.0, -0.2), u(0.2, 1.0)])
    light /= np.linalg.norm(light)
    d_lo = u(0.4, 0.9)
    d_hi = min(1.2, d_lo + u(0.15, 0.5))
    occluder = OCCLUDERS[int(rng.integers(0, 3))] if rng.random() < 0.5 else ""
    skin = _SKIN_RGB[int(rng.integers(0, len(_SKIN_RGB)))]
    blur_lo = u(0.0, 2.0)
    return SceneParams(
        seed=int(seed),
        background_seed=int(rng.integers(0, 2**31)),
        n_furniture=int(rng.integers(1, 5)),
        n_screens=int(rng.integers(0, 3)),
        person=bool(rng.random() < 0.7),
        person_offset=float(u(-1.0, 1.0)),
        person_scale=float(u(0.7, 1.3)),
        skin_rgb=tuple(int(np.clip(c * u(0.9, 1.08), 0, 255)) for c in skin),
        shirt_rgb=rgb((0, 0, 0), (255, 255, 255)) if rng.random() < 0.7 else rgb((10, 10, 10), (60, 60, 70)),
        hair_rgb=rgb((10, 8, 6), (90, 70, 50)),
        n_glove_confusers=int(rng.integers(2, 7)),
        n_ring_confusers=int(rng.integers(3, 13)),
        lighting=lighting,
        intensity=float(u(0.6, 1.4)),
        colour_temp_k=float(u(2700.0, 7500.0)),
        light_dir_world=tuple(float(x) for x in light),
        shading_strength=float(u(0.3, 0.7)),
        gradient_strength=float(u(0.0, 0.5)),
        gradient_angle_rad=float(u(0, 2 * np.pi)),
        n_shadows=int(rng.integers(0, 4)),
        shadow_strength=float(u(0.2, 0.6)),
        hand_shadow_offset_px=(float(u(-30, 30)), float(u(5, 40))),
        hand_shadow_strength=float(u(0.0, 0.5)),
        exposure=float(exposure),
        wb_correction=float(u(0.5, 1.0)),
        gamma=0.0 if rng.random() < 0.6 else float(u(1.8, 2.4)),
        # ~1.5-6 grey levels on the glove (sRGB amplifies linear noise near black)
        read_noise=float(u(0.001, 0.004) * (2.0 if lighting == "dim" else 1.0)),
        shot_noise=float(u(0.0, 0.0006)),
        defocus_sigma_px=float(u(0.0, 1.6)),
        motion_blur_px=(float(blur_lo), float(blur_lo + u(0.0, 5.0))),
        motion_blur_angle_rad=float(u(0, np.pi)),
        jpeg_quality=int(rng.integers(60, 96)),
        glove_hue=hue,
        glove_rgb=tuple(int(c) for c in np.clip(np.round(np.array(_GLOVE_RGB[hue]) * u(0.75, 1.25)
                                                          * (1 + u(-0.06, 0.06, 3))), 0, 255)),
        fabric_strength=float(u(0.03, 0.15)),
        wrinkle_strength=float(u(0.05, 0.35)),
        wrinkle_period_px=float(u(6.0, 25.0)),
        wrinkle_angle_rad=float(u(0, np.pi)),
        ring_saturation=float(u(0.8, 1.0)),
        ring_value=float(u(0.85, 1.05)),
        hand_length_m=float(u(0.160, 0.210)),
        marker_side_m=float(u(0.020, 0.040)),
        ring_width_m=float(u(0.006, 0.014)),
        camera_distance_m=tuple(float(u(0.4, 1.2)) for _ in range(MAX_CAMERAS)),
        dolly_range_m=(float(d_lo), float(d_hi)),
        occluder=occluder,
        occluder_rgb=skin if occluder == "arm" else rgb((0, 0, 0), (255, 255, 255)),
        occluder_width=float(u(0.03, 0.12)),
        occluder_period_s=float(u(2.0, 6.0)),
        occluder_angle_rad=float(u(0, np.pi)),
        occluder_phase=float(u(0, 2 * np.pi)),
        motion_seed=int(rng.integers(0, 2**31)),
        motion_default=bool(rng.random() < 0.25),
        motion_speed=float(u(1.0, 2.2)),
        turn_rad=float(u(0.8, 1.4)),
        hold_s=float(u(0.5, 1.0)),
        transition_s=float(u(0.4, 0.8)),
    )


# ----------------------------------------------------------------------------- colour


@lru_cache(maxsize=1)
def _srgb_to_linear_lut() -> np.ndarray:
    c = np.arange(256, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin.astype(np.float32)


_ENC_LEVELS = 4096  # linear-light quantisation of the encoder LUT (< 1 grey level near black)


@lru_cache(maxsize=8)
def _encode_lut(gamma: float) -> np.ndarray:
    x = np.linspace(0.0, 1.0, _ENC_LEVELS)
    if gamma <= 0:
        y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    else:
        y = x ** (1.0 / gamma)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


def srgb_to_linear(image: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> float32 linear light in 0..1."""
    return _srgb_to_linear_lut()[image]


def linear_to_encoded(lin: np.ndarray, gamma: float = 0.0) -> np.ndarray:
    """float32 linear light -> uint8, sRGB curve (gamma 0) or a pure power law."""
    x = lin * np.float32(_ENC_LEVELS - 1)
    x += np.float32(0.5)
    np.clip(x, 0, _ENC_LEVELS - 1, out=x)
    return _encode_lut(float(gamma))[x.astype(np.uint16)]


def colour_temperature_rgb(kelvin: float) -> np.ndarray:
    """Relative RGB of a black body at `kelvin` (Tanner Helland's fit), green = 1, linear."""
    t = kelvin / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    rgb = np.clip(np.array([r, g, b]), 1.0, 255.0) / 255.0
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return lin / lin[1]


def _jitter_rgb(rgb, sat: float, val: float) -> tuple[int, int, int]:
    hsv = cv2.cvtColor(np.array([[rgb]], np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 1] *= sat
    hsv[..., 2] *= val
    out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return int(out[0]), int(out[1]), int(out[2])


def _bgr(rgb) -> tuple[int, int, int]:
    return int(rgb[2]), int(rgb[1]), int(rgb[0])


# ----------------------------------------------------------------------------- background


def scene_background(p: SceneParams, hand: HandModel, cam_id: str, width_px: int,
                     height_px: int) -> np.ndarray:
    """The static background of camera `cam_id` in scene `p`: the default clutter, furniture,
    screens, a person and confusers, (H, W, 3) uint8 BGR (before lighting)."""
    w, h = int(width_px), int(height_px)
    cam_key = zlib.crc32(cam_id.encode())
    img = R.make_background(w, h, [p.background_seed, cam_key])
    rng = np.random.default_rng([p.background_seed, cam_key, 2])
    u = rng.uniform
    s = w / 640.0
    aa = cv2.LINE_AA
    # furniture: a table top along the bottom, shelves / cupboards with books
    for i in range(p.n_furniture):
        wood = _bgr((int(u(90, 200)), int(u(60, 140)), int(u(30, 90))))
        if i == 0 and rng.random() < 0.6:
            y0 = int(u(0.65, 0.85) * h)
            poly = np.array([[int(u(-0.2, 0.1) * w), y0], [int(u(0.9, 1.2) * w), y0], [w, h], [0, h]],
                            np.int32)
            cv2.fillPoly(img, [poly], wood, aa)
            yy = np.arange(y0, h)
            grain = (8 * np.sin(yy * u(0.3, 0.9) + 3 * np.sin(yy * 0.05))).astype(np.int16)
            band = img[y0:h].astype(np.int16) + grain[:, None, None]
            img[y0:h] = np.clip(band, 0, 255).astype(np.uint8)
            continue
        x0, y0 = int(u(-0.1, 0.8) * w), int(u(-0.1, 0.6) * h)
        fw, fh = int(u(0.15, 0.45) * w), int(u(0.2, 0.6) * h)
        cv2.rectangle(img, (x0, y0), (x0 + fw, y0 + fh), wood, -1, aa)
        cv2.rectangle(img, (x0, y0), (x0 + fw, y0 + fh), tuple(int(c * 0.5) for c in wood),
                      max(1, int(4 * s)), aa)
        n_shelves = int(rng.integers(1, 4))
        for k in range(1, n_shelves + 1):
            ys = y0 + k * fh // (n_shelves + 1)
            cv2.line(img, (x0, ys), (x0 + fw, ys), tuple(int(c * 0.6) for c in wood), max(1, int(3 * s)), aa)
            bx = x0 + int(4 * s)
            while bx < x0 + fw - int(8 * s) and rng.random() < 0.9:
                bw, bh = int(u(4, 14) * s), int(u(0.4, 0.9) * fh / (n_shelves + 1))
                book = R._random_colour(rng)
                cv2.rectangle(img, (bx, ys - bh), (bx + bw, ys - 1), book, -1)
                bx += bw + int(u(0, 3) * s)
    # screens: a dark bezel around a bright panel with some content
    for _ in range(p.n_screens):
        sw, sh = int(u(0.18, 0.4) * w), int(u(0.14, 0.3) * h)
        x0, y0 = int(u(-0.05, 0.95) * w - sw / 2), int(u(0.0, 0.6) * h)
        bez = max(2, int(u(3, 9) * s))
        cv2.rectangle(img, (x0 - bez, y0 - bez), (x0 + sw + bez, y0 + sh + bez), (20, 20, 22), -1, aa)
        panel = (int(u(225, 255)), int(u(215, 250)), int(u(200, 245)))
        cv2.rectangle(img, (x0, y0), (x0 + sw, y0 + sh), panel, -1, aa)
        for _k in range(int(rng.integers(2, 9))):
            ly = y0 + int(u(0.1, 0.9) * sh)
            cv2.line(img, (x0 + int(0.05 * sw), ly), (x0 + int(u(0.3, 0.95) * sw), ly),
                     R._random_colour(rng), max(1, int(2 * s)), aa)
    # a person behind / beside the hand: shirt, arms, neck, face, hair
    if p.person:
        ps = p.person_scale * s
        cx = int((0.5 + 0.38 * p.person_offset) * w)
        head_y = int(u(0.12, 0.3) * h)
        skin, shirt, hair = _bgr(p.skin_rgb), _bgr(p.shirt_rgb), _bgr(p.hair_rgb)
        sh_y = head_y + int(95 * ps)
        cv2.ellipse(img, (cx, sh_y + int(200 * ps)), (int(130 * ps), int(230 * ps)), 0, 180, 360, shirt,
                    -1, aa)
        cv2.rectangle(img, (cx - int(130 * ps), sh_y + int(200 * ps)), (cx + int(130 * ps), h), shirt, -1, aa)
        for side in (-1, 1):  # upper arm in the sleeve, forearm bare
            shoulder = (cx + side * int(110 * ps), sh_y + int(20 * ps))
            elbow = (shoulder[0] + side * int(u(10, 60) * ps), shoulder[1] + int(u(110, 160) * ps))
            wrist = (elbow[0] + int(u(-120, 120) * ps), elbow[1] + int(u(-60, 80) * ps))
            cv2.line(img, shoulder, elbow, shirt, int(46 * ps), aa)
            cv2.line(img, elbow, wrist, skin, int(34 * ps), aa)
            cv2.circle(img, wrist, int(24 * ps), skin, -1, aa)
        cv2.rectangle(img, (cx - int(20 * ps), head_y + int(40 * ps)),
                      (cx + int(20 * ps), sh_y + int(10 * ps)), skin, -1, aa)
        cv2.ellipse(img, (cx, head_y - int(12 * ps)), (int(52 * ps), int(58 * ps)), 0, 0, 360, hair, -1, aa)
        cv2.ellipse(img, (cx, head_y + int(5 * ps)), (int(44 * ps), int(58 * ps)), 0, 0, 360, skin, -1, aa)
        for ex in (-1, 1):
            cv2.ellipse(img, (cx + ex * int(16 * ps), head_y), (int(6 * ps), int(3 * ps)), 0, 0, 360,
                        (40, 30, 30), -1, aa)
        cv2.ellipse(img, (cx, head_y + int(30 * ps)), (int(14 * ps), int(4 * ps)), 0, 0, 360,
                    (70, 60, 150), -1, aa)
    # confusers: dark objects in the glove's colour, small ones in the rings' colours
    glove = np.array(p.glove_rgb, float)
    for _ in range(p.n_glove_confusers):
        col = _bgr(np.clip(glove * u(0.8, 1.2, 3), 0, 255).astype(int))
        c = (int(u(0, 1) * w), int(u(0, 1) * h))
        axes = (int(u(10, 70) * s), int(u(8, 50) * s))
        cv2.ellipse(img, c, axes, u(0, 180), 0, 360, col, -1, aa)
    for _ in range(p.n_ring_confusers):
        rgb = hand.ring_colors_rgb[int(rng.integers(0, N_FINGERS))]
        col = _bgr(_jitter_rgb(tuple(int(x) for x in rgb), u(0.75, 1.0), u(0.8, 1.1)))
        c = (int(u(0, 1) * w), int(u(0, 1) * h))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(u(3, 12) * s), col, -1, aa)
        else:
            box = (c, (u(4, 30) * s, u(3, 12) * s), u(0, 180))
            cv2.fillConvexPoly(img, np.round(cv2.boxPoints(box)).astype(np.int32), col, aa)
    return img


def _gain_map(p: SceneParams, cam_id: str, width_px: int, height_px: int) -> np.ndarray:
    """(H, W, 3) float32 linear gain, BGR: intensity x exposure x colour cast x gradient x soft shadows."""
    w, h = int(width_px), int(height_px)
    rng = np.random.default_rng([p.background_seed, zlib.crc32(cam_id.encode()), 3])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (np.cos(p.gradient_angle_rad) * (xx - w / 2) + np.sin(p.gradient_angle_rad) * (yy - h / 2))
    grad = np.clip(1.0 + p.gradient_strength * d / (0.5 * math.hypot(w, h)), 0.2, None)
    small = np.ones((h // 4 + 1, w // 4 + 1), np.float32)
    for _ in range(p.n_shadows):
        c = (int(rng.uniform(0, small.shape[1])), int(rng.uniform(0, small.shape[0])))
        axes = (int(rng.uniform(10, 60)), int(rng.uniform(8, 40)))
        cv2.ellipse(small, c, axes, rng.uniform(0, 180), 0, 360, 1.0 - p.shadow_strength, -1)
    small = cv2.GaussianBlur(small, (0, 0), 6.0)
    shadow = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    cast = colour_temperature_rgb(p.colour_temp_k) ** (1.0 - p.wb_correction)
    level = p.intensity * p.exposure
    gain = (grad * shadow)[..., None] * (level * cast[::-1]).astype(np.float32)
    return gain.astype(np.float32)


def _glove_texture(p: SceneParams, width_px: int, height_px: int) -> np.ndarray:
    """(2H, 2W) float32 multiplicative fabric texture: weave noise and wrinkles."""
    w, h = 2 * int(width_px), 2 * int(height_px)
    rng = np.random.default_rng([p.seed, 0x6107E])
    weave = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 0.7)
    weave /= max(float(weave.std()), 1e-6)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    warp = cv2.resize(rng.normal(0, 1, (8, 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    along = np.cos(p.wrinkle_angle_rad) * xx + np.sin(p.wrinkle_angle_rad) * yy
    envelope = np.clip(cv2.resize(rng.uniform(0, 1, (6, 6)).astype(np.float32), (w, h),
                                  interpolation=cv2.INTER_CUBIC), 0, 1)
    wrinkles = np.sin(2 * np.pi * along / p.wrinkle_period_px + 2.5 * warp) * envelope
    tex = 1.0 + p.fabric_strength * weave + p.wrinkle_strength * wrinkles
    return np.clip(tex, 0.3, 1.8).astype(np.float32)


@lru_cache(maxsize=4)
def _unit_noise(height_px: int, width_px: int) -> np.ndarray:
    pool = np.random.default_rng(0x5EEE).standard_normal((2 * height_px, 2 * width_px, 3)).astype(np.float32)
    pool.setflags(write=False)
    return pool


def _motion_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    n = int(math.ceil(length_px)) | 1
    n = max(n, 3)
    ss = 8
    k = np.zeros((n * ss, n * ss), np.float32)
    c = (n * ss - 1) / 2.0
    dx, dy = 0.5 * length_px * ss * math.cos(angle_rad), 0.5 * length_px * ss * math.sin(angle_rad)
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, ss)
    k = cv2.resize(k, (n, n), interpolation=cv2.INTER_AREA)
    return k / max(float(k.sum()), 1e-9)


# ----------------------------------------------------------------------------- scene


class RandomisedScene:
    """A randomised scene: its hand, glove look, motion, per-camera backgrounds and lighting.

    `render(pose, cam, t_ns, rng)` returns a `sim.render.RenderResult` like `sim.render.render`
    (same ground truth), with the image as the camera's JPEG decodes."""

    def __init__(self, params: SceneParams | int, base_hand: HandModel | None = None):
        self.params = params if isinstance(params, SceneParams) else draw_scene(int(params))
        p = self.params
        self.hand = p.hand(base_hand)
        rings = tuple(_jitter_rgb(tuple(int(c) for c in rgb), p.ring_saturation, p.ring_value)
                      for rgb in self.hand.ring_colors_rgb)
        self.appearance = R.GloveAppearance.from_hand(
            self.hand, glove_rgb=p.glove_rgb, ring_colors_rgb=rings, ring_width_m=p.ring_width_m,
            light_dir_world=p.light_dir_world, shading_strength=p.shading_strength,
            marker_margin_m=MARKER_MARGIN_M)
        self.motion = GloveMotion(self.hand, seed=p.motion_seed, config=p.motion_config())
        self._bg: dict[tuple, np.ndarray] = {}
        self._gain: dict[tuple, np.ndarray] = {}
        self._tex: dict[tuple, np.ndarray] = {}

    @property
    def seed(self) -> int:
        return self.params.seed

    def background(self, cam: CameraModel) -> np.ndarray:
        key = (cam.cam_id, cam.width_px, cam.height_px)
        if key not in self._bg:
            bg = scene_background(self.params, self.hand, cam.cam_id, cam.width_px, cam.height_px)
            bg.setflags(write=False)
            self._bg[key] = bg
        return self._bg[key]

    def _maps(self, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
        key = (cam.cam_id, cam.width_px, cam.height_px)
        if key not in self._gain:
            self._gain[key] = _gain_map(self.params, cam.cam_id, cam.width_px, cam.height_px)
        tkey = (cam.width_px, cam.height_px)
        if tkey not in self._tex:
            self._tex[tkey] = _glove_texture(self.params, cam.width_px, cam.height_px)
        return self._gain[key], self._tex[tkey]

    def place_camera(self, cam: CameraModel, index: int, distance_m: float | None = None) -> CameraModel:
        """`cam` dollied along its axis to the scene's distance for rig camera `index`."""
        from sim.sequence import dolly_camera

        d = self.params.camera_distance_m[index % MAX_CAMERAS] if distance_m is None else distance_m
        return dolly_camera(cam, d, self.params.motion_config().centre_world_m)

    def place_rig(self, rig: Rig) -> Rig:
        """The rig with every camera at the scene's distance (orientation and intrinsics kept)."""
        cams = {cid: self.place_camera(c, k) for k, (cid, c) in enumerate(rig.cameras.items())}
        return Rig(f"{rig.name}@scene{self.seed}", cams)

    def _occluder_mask(self, cam: CameraModel, t_ns: int) -> np.ndarray | None:
        p = self.params
        if not p.occluder:
            return None
        w, h = cam.width_px, cam.height_px
        t_s = (int(t_ns) % (1 << 62)) / 1e9
        a = p.occluder_angle_rad
        along = np.array([math.cos(a), math.sin(a)])
        across = np.array([-along[1], along[0]])
        # the occluder sweeps across the image and back, centred on the image half the time
        phase = 2 * math.pi * t_s / p.occluder_period_s + p.occluder_phase
        off = 0.9 * math.hypot(w, h) / 2 * math.sin(phase)
        centre = np.array([w / 2, h / 2]) + off * across
        width = p.occluder_width * w
        mask = np.zeros((h, w), np.uint8)
        if p.occluder == "box":
            box = (tuple(centre), (width * 1.6, width * 2.2), math.degrees(a))
            cv2.fillConvexPoly(mask, np.round(cv2.boxPoints(box) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        else:
            length = 2 * math.hypot(w, h) if p.occluder == "bar" else 0.6 * math.hypot(w, h)
            start = centre - along * length / 2 if p.occluder == "bar" else centre - along * length
            end = centre + along * length / 2 if p.occluder == "bar" else centre
            cv2.line(mask, tuple(int(v) for v in start), tuple(int(v) for v in end), 1, max(2, int(width)))
            if p.occluder == "arm":
                cv2.circle(mask, tuple(int(v) for v in end), int(0.7 * width), 1, -1)
        return mask.astype(bool) if mask.any() else None

    def render(self, pose_world: np.ndarray, cam: CameraModel, t_ns: int = 0,
               rng: np.random.Generator | int | None = None) -> R.RenderResult:
        """Render pose `pose_world` (of `self.hand`) seen by `cam` at `t_ns` (the occluder's
        and the frame's motion blur); `rng` (Generator or seed) drives the per-frame noise."""
        res = R.render(pose_world, cam, self.hand, self.background(cam), self.appearance, None,
                       noise_sigma=0.0)
        return self._finish(res, [pose_world], cam, t_ns, rng)

    def scene_hand(self, base: HandModel) -> HandModel:
        """Another glove of this scene (e.g. the left one): `base` scaled as `self.hand` is."""
        return self.params.hand(base)

    def appearance_for(self, hand: HandModel) -> R.GloveAppearance:
        """The scene's glove look (fabric, ring print, light) for `hand`'s rings and markers."""
        return dataclasses.replace(self.appearance, marker_ids=tuple(sorted(hand.palm_markers)))

    def render_hands(self, poses_world, cam: CameraModel, hands, t_ns: int = 0,
                     rng: np.random.Generator | int | None = None) -> R.RenderResult:
        """Several gloves (`hands`: scene hands, e.g. [self.hand, self.scene_hand(left)]) in
        poses `poses_world` (n, 26), with the scene's look and camera: `sim.render.render_hands`
        then this scene's lighting, occluder, fabric, blur, noise and JPEG (per-hand truth in
        `RenderResult.hands`, updated for the occluder)."""
        hands = list(hands)
        res = R.render_hands(poses_world, cam, hands, self.background(cam),
                             [self.appearance if h is self.hand else self.appearance_for(h) for h in hands],
                             None, noise_sigma=0.0)
        return self._finish(res, list(poses_world), cam, t_ns, rng)

    def _finish(self, res: R.RenderResult, poses_world, cam: CameraModel, t_ns: int,
                rng: np.random.Generator | int | None) -> R.RenderResult:
        p = self.params
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng or 0)
        img, labels = res.image_bgr, res.labels
        H, W = labels.shape
        occ = self._occluder_mask(cam, t_ns)
        occluded = bool(occ is not None and np.any(occ & (labels != R.LABEL_BACKGROUND)))
        if occ is not None:
            img[occ] = _bgr(p.occluder_rgb)
            _occlude_truth(res, occ, cam)
        gain, tex = self._maps(cam)
        lin = srgb_to_linear(img)
        hand = labels != R.LABEL_BACKGROUND
        many = len(poses_world) > 1
        for k, pose_world in enumerate(poses_world):
            # the fabric texture moves with each hand (offset by its root's pixel)
            if many:
                glove = hand & (R.label_hand(labels) == k) & (R.label_part(labels) < R.LABEL_RING_BASE)
            else:
                glove = hand & (labels < R.LABEL_RING_BASE)
            if not glove.any():
                continue
            root_px = cam.project(cam.world_to_cam(np.asarray(pose_world[:3], float)[None]))[0]
            oy = int(np.clip(H - (np.nan_to_num(root_px[1]) % H), 0, H))
            ox = int(np.clip(W - (np.nan_to_num(root_px[0]) % W), 0, W))
            x, y, bw, bh = cv2.boundingRect(glove.view(np.uint8))  # only the hand's box
            g = glove[y:y + bh, x:x + bw]
            box = lin[y:y + bh, x:x + bw]
            box[g] *= tex[oy + y:oy + y + bh, ox + x:ox + x + bw][g][:, None]
        light = gain
        if p.hand_shadow_strength > 0 and hand.any():
            small = cv2.resize(hand.astype(np.float32), (W // 4, H // 4), interpolation=cv2.INTER_AREA)
            sx, sy = (v * W / 640.0 / 4 for v in p.hand_shadow_offset_px)
            small = cv2.warpAffine(small, np.float32([[1, 0, sx], [0, 1, sy]]), (W // 4, H // 4))
            small = cv2.GaussianBlur(small, (0, 0), 3.0)
            shade = 1.0 - p.hand_shadow_strength * cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
            shade[hand] = 1.0
            light = gain * shade[..., None]
        lin *= light
        # optics in linear light: defocus then motion blur
        if p.defocus_sigma_px > 0.2:
            lin = cv2.GaussianBlur(lin, (0, 0), p.defocus_sigma_px)
        lo, hi = p.motion_blur_px
        blur_len = float(gen.uniform(lo, hi)) if hi > lo else float(lo)
        if blur_len >= 0.5:
            angle = p.motion_blur_angle_rad + float(gen.normal(0.0, 0.3))
            lin = cv2.filter2D(lin, -1, _motion_kernel(blur_len, angle), borderType=cv2.BORDER_REFLECT)
        # sensor: shot + read noise (a window of a fixed pool at a drawn offset, like sim.render)
        pool = _unit_noise(H, W)
        oy, ox = int(gen.integers(0, H + 1)), int(gen.integers(0, W + 1))
        sigma = np.sqrt(p.shot_noise * np.clip(lin, 0, None) + p.read_noise ** 2)
        lin += sigma * pool[oy:oy + H, ox:ox + W]
        out = linear_to_encoded(lin, p.gamma)
        res.image_bgr = R.jpeg_roundtrip(out, p.jpeg_quality)
        blur_sigma = math.sqrt((p.defocus_sigma_px if p.defocus_sigma_px > 0.2 else 0.0) ** 2
                               + (blur_len ** 2 / 12.0 if blur_len >= 0.5 else 0.0))
        res.info.update({"scene_seed": p.seed, "blur_sigma_px": blur_sigma,
                         "defocus_sigma_px": p.defocus_sigma_px,
                         "motion_blur_px": blur_len, "exposure": p.exposure * p.intensity,
                         "lighting": p.lighting, "jpeg_quality": p.jpeg_quality,
                         "occluded": occluded})
        return res


def _occlude_truth(res: R.RenderResult, occ: np.ndarray, cam: CameraModel) -> None:
    """Update the ground truth of `res` for an occluder covering `occ` (in front of the hands)."""
    labels = res.labels
    marker_hand = {mid: t.hand_index for t in res.hands for mid in t.marker_ids}
    for mid in list(res.marker_visible):
        lab = R.marker_label(mid) + marker_hand.get(mid, 0) * R.HAND_LABEL_STRIDE
        before = int(np.count_nonzero(labels == lab))
        hidden = int(np.count_nonzero((labels == lab) & occ))
        if before and hidden:
            res.marker_visible_fraction[mid] *= (before - hidden) / before
        c = res.marker_corners_px[mid]
        if res.marker_visible[mid]:
            xy = np.round(c).astype(int)
            for x, y in xy:
                if occ[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].any():
                    res.marker_visible[mid] = False
                    break
            if res.marker_visible_fraction[mid] < R.GloveAppearance().marker_min_visible_fraction:
                res.marker_visible[mid] = False
    labels[occ] = R.LABEL_BACKGROUND
    truths = res.hands or [None]
    for k, t in enumerate(truths):
        base = R.LABEL_RING_BASE + k * R.HAND_LABEL_STRIDE
        ring = (labels >= base) & (labels < base + N_FINGERS)
        visible = res.ring_visible_px if t is None else t.ring_visible_px
        centroid = res.ring_centroid_px if t is None else t.ring_centroid_px
        visible[:] = 0  # hand 0's arrays are also the RenderResult's ring_* fields
        centroid[:] = np.nan
        if ring.any():
            ys, xs = np.nonzero(ring)
            vals = labels[ys, xs].astype(np.int64) - base
            n = np.bincount(vals, minlength=N_FINGERS)
            sx = np.bincount(vals, weights=xs, minlength=N_FINGERS)
            sy = np.bincount(vals, weights=ys, minlength=N_FINGERS)
            visible[:] = n
            seen = n > 0
            centroid[seen, 0] = sx[seen] / n[seen]
            centroid[seen, 1] = sy[seen] / n[seen]


def make_scene(scene: str, seed: int, hand: HandModel | None = None):
    """'default' -> sim.render.Scene(seed); 'randomised' -> RandomisedScene(draw_scene(seed), hand)."""
    if scene == "default":
        return R.Scene(seed=seed)
    if scene == "randomised":
        return RandomisedScene(draw_scene(seed), hand)
    raise ValueError(f"scene: expected one of {', '.join(SCENES)}, got {scene!r}")


__all__ = ["GLOVE_HUES", "LIGHTING_MODES", "MAX_CAMERAS", "OCCLUDERS", "SCENES", "RandomisedScene",
           "SceneParams", "colour_temperature_rgb", "draw_scene", "hand_to_dict", "linear_to_encoded",
           "make_scene", "scene_background", "srgb_to_linear"]
