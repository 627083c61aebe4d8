"""Camera-agent cost per VGA frame: feature extraction + JPEG encoding (no rendering).

Frames are rendered once up front: the simulated glove (`GloveMotion`, seed 11, a frame
every 0.1 s) seen by both cameras of the sim rig as deployed (0.67 m), plus, for
information, the detector-evaluation dolly (cameras 0.3..0.7 m from the hand, where the
hand and its ROI are up to five times larger). Timed on one core (`cv2.setNumThreads(1)`,
restored afterwards), after a warm-up pass; median and 90th percentile over the frames.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

N_FRAMES = 20  # per camera: 40 VGA images per sequence
SEED = 11
JPEG_QUALITY = 90


def _rig_frames(hand, rig, n_frames: int, dolly: bool) -> list[np.ndarray]:
    from sim import render as R
    from sim.motion import GloveMotion
    from sim.sequence import FRAME_STEP_NS, render_sequence

    if dolly:
        return [ef.render.image_bgr for ef in render_sequence(hand, SEED, n_frames, rig)]
    motion = GloveMotion(hand, seed=SEED)
    scene = R.Scene(seed=SEED)
    out = []
    for i in range(n_frames):
        pose = motion.pose(i * FRAME_STEP_NS)
        for k, cam in enumerate(rig.cameras.values()):
            out.append(scene.render(pose, cam, hand, rng=np.random.default_rng([SEED, i, k])).image_bgr)
    return out


def _time_frames(extractor, frames: list[np.ndarray]) -> np.ndarray:
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    for img in frames[:5]:  # warm-up
        extractor.extract(img, "bench", 0)
        cv2.imencode(".jpg", img, params)
    times_ms = []
    for i, img in enumerate(frames):
        t0 = time.perf_counter()
        extractor.extract(img, "bench", i)
        ok, _buf = cv2.imencode(".jpg", img, params)
        times_ms.append((time.perf_counter() - t0) * 1e3)
        assert ok
    return np.asarray(times_ms)


def bench_agent() -> dict:
    """`agent_ms_per_frame_vga` (median) and its p90 on the deployed sim rig; the same on
    the close-up dolly sequence; and the extraction alone."""
    from common.hand_model import load_hand_model
    from common.rig import load_rig
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.sequence import default_rig_path

    hand = load_hand_model()
    rig = load_rig(default_rig_path())
    extractor = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
    frames = _rig_frames(hand, rig, N_FRAMES, dolly=False)
    frames_close = _rig_frames(hand, rig, N_FRAMES, dolly=True)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        t = _time_frames(extractor, frames)
        t_close = _time_frames(extractor, frames_close)
        t_jpeg = []
        for img in frames:
            t0 = time.perf_counter()
            cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            t_jpeg.append((time.perf_counter() - t0) * 1e3)
    finally:
        cv2.setNumThreads(threads)
    return {
        "agent_ms_per_frame_vga": float(np.median(t)),
        "agent_ms_per_frame_vga_p90": float(np.percentile(t, 90)),
        "agent_ms_per_frame_vga_close": float(np.median(t_close)),
        "agent_ms_per_frame_vga_close_p90": float(np.percentile(t_close, 90)),
        "agent_jpeg_ms_vga": float(np.median(t_jpeg)),
        "agent_frames": len(frames),
    }


if __name__ == "__main__":
    print(bench_agent())
