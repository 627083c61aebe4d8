"""Development harness: the feature extractor on rendered frames under camera and glove
perturbations the renderer does not make (until the randomised scene of sim/ covers them).

Each rendered frame of the dollied sequence (`sim.sequence.render_sequence`) is perturbed,
seeded per frame, with:
Per camera (as a scene would be):
- a glove recolour (black as rendered, navy, dark grey, dark green): glove pixels (labels
  buffer) scaled per channel by target / rendered glove colour, so shading and noise stay;
- exposure x0.6..1.4 and white-balance gains 0.8..1.2 per channel, in linear light;
Per frame:
- a Gaussian blur sigma 0..1.4 px in linear light (as optics blur), or in gamma space;
- extra sensor noise sigma 0..3 grey levels and a JPEG round trip at quality 60..95.

`python -m sim.perturb --seed 300 --frames 60` prints the scores as JSON
(`marker_found_given_visible`, `marker_side_scale_error_median`, ring recall / precision /
class accuracy, extraction time). Development seeds only: never the test seeds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

GLOVE_HUES_RGB = {"black": (30, 30, 42), "navy": (24, 30, 66), "dark_grey": (44, 44, 46),
                  "dark_green": (26, 44, 32)}


def _srgb_to_linear_lut() -> np.ndarray:
    c = np.arange(256) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


SRGB_TO_LINEAR = _srgb_to_linear_lut()


def linear_to_srgb_u8(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(lin, 0.0, 1.0)
    c = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.clip(c * 255.0 + 0.5, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Perturbation:
    glove: str = "black"
    gain: float = 1.0
    wb_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    blur_sigma_px: float = 0.0
    blur_linear: bool = True
    noise_sigma: float = 0.0
    jpeg_quality: int = 0  # 0: none

    @classmethod
    def random(cls, rng: np.random.Generator, blur_linear: bool = True) -> Perturbation:
        return cls(
            glove=str(rng.choice(list(GLOVE_HUES_RGB))),
            gain=float(rng.uniform(0.6, 1.4)),
            wb_bgr=tuple(float(g) for g in rng.uniform(0.8, 1.2, 3)),
            blur_sigma_px=float(rng.uniform(0.0, 1.4)),
            blur_linear=blur_linear,
            noise_sigma=float(rng.uniform(0.0, 3.0)),
            jpeg_quality=int(rng.integers(60, 96)),
        )


def perturb(image_bgr: np.ndarray, labels: np.ndarray, p: Perturbation,
            rng: np.random.Generator) -> np.ndarray:
    """The perturbed copy of a rendered frame (uint8 BGR)."""
    from sim.render import LABEL_BACKGROUND, LABEL_RING_BASE

    img = image_bgr
    if p.glove != "black":
        src = np.array(GLOVE_HUES_RGB["black"][::-1], np.float32)
        dst = np.array(GLOVE_HUES_RGB[p.glove][::-1], np.float32)
        glove = (labels > LABEL_BACKGROUND) & (labels < LABEL_RING_BASE)
        img = img.copy()
        img[glove] = np.clip(img[glove].astype(np.float32) * (dst / src), 0, 255).astype(np.uint8)
    lin = SRGB_TO_LINEAR[img]
    if p.blur_sigma_px > 0.05 and not p.blur_linear:
        img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px)
        lin = SRGB_TO_LINEAR[img]
    elif p.blur_sigma_px > 0.05:
        lin = cv2.GaussianBlur(lin, (0, 0), p.blur_sigma_px)
    lin = lin * (p.gain * np.asarray(p.wb_bgr, np.float32))
    out = linear_to_srgb_u8(lin)
    if p.noise_sigma > 0:
        out = np.clip(out + rng.normal(0.0, p.noise_sigma, out.shape), 0, 255).astype(np.uint8)
    if p.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(p.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def _side_px(c: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


class DetectorScore:
    """Accumulates the detector-evaluation scores over frames."""

    def __init__(self, marker_ids):
        self.marker_ids = set(marker_ids)
        self.n_vis = self.n_found = 0
        self.scale_err: list[float] = []
        self.n_rings_visible = self.n_rings_found = 0
        self.n_det = self.n_on = self.n_correct = 0
        self.times_ms: list[float] = []
        self.by: dict[str, list[int]] = {}

    def add(self, res, obs, dbg, dt_ms: float, tag: str = "") -> None:
        from sim.sequence import blob_truth

        self.times_ms.append(dt_ms)
        for mid, vis in res.marker_visible.items():
            if mid in self.marker_ids and vis:
                self.n_vis += 1
                hit = mid in obs.markers
                self.n_found += int(hit)
                b = self.by.setdefault(tag, [0, 0])
                b[0] += 1
                b[1] += int(hit)
                if hit:
                    side = _side_px(obs.markers[mid]) / _side_px(res.marker_corners_px[mid])
                    self.scale_err.append(side - 1)
        visible = res.ring_visible_px >= 8
        self.n_rings_visible += int(visible.sum())
        truth = blob_truth(dbg, res.labels)[dbg.blob_kept] if len(dbg.blob_kept) else np.zeros(0, int)
        pred = np.argmax(obs.tip_probs, axis=1) if obs.n_tips else np.zeros(0, int)
        found = np.zeros(5, bool)
        for tr, pr in zip(truth.tolist(), pred.tolist(), strict=True):
            self.n_det += 1
            if tr < 5:
                self.n_on += 1
                found[tr] = True
                self.n_correct += int(pr == tr)
        self.n_rings_found += int((found & visible).sum())

    def result(self) -> dict:
        def ratio(a, b):
            return float(a / b) if b else float("nan")

        se = np.asarray(self.scale_err)
        return {
            "marker_found_given_visible": ratio(self.n_found, self.n_vis),
            "marker_side_scale_error_median": float(np.median(np.abs(se))) if len(se) else float("nan"),
            "marker_side_scale_error_signed_median": float(np.median(se)) if len(se) else float("nan"),
            "ring_recall": ratio(self.n_rings_found, self.n_rings_visible),
            "ring_precision": ratio(self.n_on, self.n_det),
            "ring_class_accuracy": ratio(self.n_correct, self.n_on),
            "n_markers_visible": self.n_vis,
            "n_rings_visible": self.n_rings_visible,
            "extract_ms_median": float(np.median(self.times_ms)) if self.times_ms else float("nan"),
            "marker_found_by_tag": {k: ratio(v[1], v[0]) for k, v in sorted(self.by.items())},
        }


def evaluate_perturbed(extractor, seed: int = 300, n_frames: int = 60, fixed: Perturbation | None = None,
                       blur_linear: bool = True, tag_by: str = "glove", rig=None) -> dict:
    """Render the dollied sequence (seed), perturb every image (random per frame, or `fixed`)
    and score `extractor`."""
    from common.rig import load_rig
    from sim.sequence import default_rig_path, render_sequence

    rig = rig or load_rig(default_rig_path())
    sc = DetectorScore(extractor.marker_ids)
    for ef in render_sequence(extractor.hand, seed, n_frames, rig):
        k = list(rig.cameras).index(ef.cam.cam_id)
        rng = np.random.default_rng([seed, 77, ef.frame, k])
        p = fixed
        if p is None:  # glove, exposure and white balance per camera; blur, noise, JPEG per frame
            cam_p = Perturbation.random(np.random.default_rng([seed, 78, k]), blur_linear)
            frame_p = Perturbation.random(rng, blur_linear)
            p = replace(cam_p, blur_sigma_px=frame_p.blur_sigma_px, noise_sigma=frame_p.noise_sigma,
                        jpeg_quality=frame_p.jpeg_quality)
        img = perturb(ef.render.image_bgr, ef.render.labels, p, rng)
        t0 = time.perf_counter()
        obs, dbg = extractor.extract(img, ef.cam.cam_id, ef.t_ns)
        dt = (time.perf_counter() - t0) * 1e3
        tag = getattr(p, tag_by) if tag_by else ""
        if tag_by == "gain":
            tag = f"{math.floor(p.gain * 5) / 5:.1f}"
        elif tag_by == "blur_sigma_px":
            tag = f"{math.floor(p.blur_sigma_px * 2.5) / 2.5:.1f}"
        sc.add(ef.render, obs, dbg, dt, str(tag))
    return sc.result()


def evaluate_randomised(extractor, seeds, frames_per_scene: int = 15, rig=None) -> dict:
    """The extractor on the randomised scenes `seeds` (sim.scene), each a fresh session
    (the extractor's per-camera colour memory is reset), scored overall and per camera."""
    from common.rig import load_rig
    from sim.sequence import default_rig_path, render_sequence

    rig = rig or load_rig(default_rig_path())
    overall = DetectorScore(extractor.marker_ids)
    per_cam = {c: DetectorScore(extractor.marker_ids) for c in rig.cameras}
    for seed in seeds:
        if hasattr(extractor, "reset"):
            extractor.reset()
        for ef in render_sequence(extractor.hand, int(seed), frames_per_scene, rig, scene="randomised"):
            t0 = time.perf_counter()
            obs, dbg = extractor.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
            dt = (time.perf_counter() - t0) * 1e3
            for sc in (overall, per_cam[ef.cam.cam_id]):
                sc.add(ef.render, obs, dbg, dt, ef.render.info.get("glove", ""))
    out = overall.result()
    out["per_camera"] = {c: {k: v for k, v in sc.result().items() if k != "marker_found_by_tag"}
                         for c, sc in per_cam.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    from common.hand_model import load_hand_model
    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=300)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--gamma-blur", action="store_true", help="blur gamma-encoded values instead")
    ap.add_argument("--tag", default="glove", help="split marker_found by this perturbation field")
    ap.add_argument("--scene", choices=("perturbed", "randomised"), default="perturbed")
    ap.add_argument("--split", choices=("validation", "test"), default="validation",
                    help="randomised: which seed range (sim/seeds.py); tune on validation only")
    ap.add_argument("--scenes", type=int, default=8, help="randomised: scenes (first seeds of the range)")
    ap.add_argument("--rig", type=str, default=None)
    ap.add_argument("--old", action="store_true", help="the extractor as before issue 12 (for comparison)")
    ap.add_argument("--classifier", type=str, default=None)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    hand = load_hand_model()
    cfg = FeatureConfig()
    if args.old:
        cfg = replace(cfg, marker_search="candidates", ls_linear_light=False, marker_colour_reference=False)
    ex = FeatureExtractor(hand, RingClassifier.load(args.classifier or default_classifier_path()), cfg)
    rig = None
    if args.rig:
        from common.rig import load_rig

        rig = load_rig(args.rig)
    if args.scene == "randomised":
        from sim.seeds import SEED_RANGES

        seeds = list(SEED_RANGES[args.split])[: args.scenes]
        out = evaluate_randomised(ex, seeds, args.frames, rig)
    else:
        out = evaluate_perturbed(ex, args.seed, args.frames, blur_linear=not args.gamma_blur, tag_by=args.tag,
                                 rig=rig)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
