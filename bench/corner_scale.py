"""Marker side-length scale error against the truth per blur level (linear-light and gamma-space
Gaussian blur of default-scene renders), for the old edge fit on encoded values and the
current corners (edge fit, linear light on wide edges, the quiet zone's centre line).

`python -m bench.corner_scale --seed 300 --frames 40` prints JSON: per (blur space, sigma,
fit) the median signed and absolute side scale error and the median range error (mm) that
scale error gives a marker at 0.5 m.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np


def corner_scale_table(seed: int = 300, n_frames: int = 40, sigmas=(0.0, 0.5, 1.0, 1.5, 2.0)) -> dict:
    from common.hand_model import load_hand_model
    from common.rig import load_rig
    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from sim.perturb import Perturbation, perturb
    from sim.sequence import default_rig_path, render_sequence

    hand = load_hand_model()
    rig = load_rig(default_rig_path())
    fits = {"old_edge_fit": FeatureExtractor(hand, None, replace(FeatureConfig(), ls_linear_light=False,
                                                                 band_refine=False)),
            "new": FeatureExtractor(hand, None, FeatureConfig())}
    frames = [ef.render for ef in render_sequence(hand, seed, n_frames, rig)]
    out: dict = {}
    for space in ("linear_blur", "gamma_blur"):
        for sigma in sigmas:
            p = Perturbation(blur_sigma_px=sigma, blur_linear=space == "linear_blur")
            imgs = [perturb(r.image_bgr, r.labels, p, np.random.default_rng(0)) for r in frames]
            for name, ex in fits.items():
                err = []
                for img, r in zip(imgs, frames, strict=True):
                    found = ex.detect_markers(img)[0]
                    for mid, c in found.items():
                        if r.marker_visible.get(mid):
                            t = r.marker_corners_px[mid]
                            side = np.mean(np.linalg.norm(c - np.roll(c, -1, 0), axis=1))
                            side_t = np.mean(np.linalg.norm(t - np.roll(t, -1, 0), axis=1))
                            err.append(side / side_t - 1)
                e = np.asarray(err)
                out[f"{space}/sigma{sigma}/{name}"] = {
                    "n": len(e), "scale_err_median": float(np.median(e)) if len(e) else None,
                    "abs_scale_err_median": float(np.median(np.abs(e))) if len(e) else None,
                    "range_err_mm_at_0.5m": (float(-np.median(e) / (1 + np.median(e)) * 500)
                                             if len(e) else None)}
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=300)
    ap.add_argument("--frames", type=int, default=40)
    a = ap.parse_args()
    print(json.dumps(corner_scale_table(a.seed, a.frames), indent=1))
