"""Camera-agent cost per VGA frame: feature extraction + JPEG encoding (no rendering).

Frames are rendered once up front: the simulated glove (`GloveMotion`, seed 11, a frame
every 0.1 s) seen by both cameras of the sim rig as deployed (0.67 m), plus, for
information, the detector-evaluation dolly (cameras 0.3..0.7 m from the hand, where the
hand and its ROI are up to five times larger), and randomised test scenes (`sim.scene`:
clutter, people, lighting, blur, JPEG; `agent_ms_per_frame_vga_randomised`). Timed on one
core (`cv2.setNumThreads(1)`, restored afterwards), after a warm-up pass; median and 90th
percentile over the frames.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

N_FRAMES = 20  # per camera: 40 VGA images per sequence
N_RANDOMISED_SCENES = 10  # randomised test scenes, N_FRAMES / 10 frames each per camera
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


def _randomised_frames(hand, rig, classifier) -> tuple[list, list[np.ndarray]]:
    """(extractors, images): N_RANDOMISED_SCENES randomised test scenes (sim.scene), a few
    frames each on every rig camera, each with an extractor for the scene's own hand."""
    from services.camera_agent.features import FeatureExtractor
    from sim.seeds import TEST_SEEDS
    from sim.sequence import render_sequence

    extractors, images = [], []
    per_scene = max(1, N_FRAMES // N_RANDOMISED_SCENES)
    for s in TEST_SEEDS[:N_RANDOMISED_SCENES]:
        ex = None
        for ef in render_sequence(hand, s, per_scene, rig, scene="randomised"):
            ex = ex or FeatureExtractor(ef.hand, classifier)
            extractors.append(ex)
            images.append(ef.render.image_bgr)
    return extractors, images


def _time_frames(extractor, frames: list[np.ndarray], cam_ids: list[str],
                 cpu_ms: list[float] | None = None) -> np.ndarray:
    """Per-frame wall ms of extraction + JPEG (and this thread's CPU ms appended to `cpu_ms`);
    `extractor` is one extractor or one per frame; `cam_ids` each frame's camera (an agent's
    state -- track box, held place, quiet-zone wait -- is per camera: one id for all the
    rig's cameras mixes their states)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    exs = extractor if isinstance(extractor, list) else [extractor] * len(frames)
    for ex, img in list(zip(exs, frames, strict=True))[:5]:  # warm-up
        ex.extract(img, "warm-up", 0)
        cv2.imencode(".jpg", img, params)
    times_ms = []
    for i, (ex, img, cam) in enumerate(zip(exs, frames, cam_ids, strict=True)):
        t0, c0 = time.perf_counter(), time.thread_time()
        ex.extract(img, cam, i)
        ok, _buf = cv2.imencode(".jpg", img, params)
        times_ms.append((time.perf_counter() - t0) * 1e3)
        if cpu_ms is not None:
            cpu_ms.append((time.thread_time() - c0) * 1e3)
        assert ok
    return np.asarray(times_ms)


def _cam_ids(rig, n_images: int) -> list[str]:
    """The camera of each of `n_images` rendered for every rig camera in turn (rig order)."""
    ids = list(rig.cameras)
    return [ids[i % len(ids)] for i in range(n_images)]


def bench_agent() -> dict:
    """`agent_ms_per_frame_vga` (median) and its p90 on the deployed sim rig; the same on
    the close-up dolly sequence and on randomised test scenes (`_randomised`, each scene's
    own dolly, 0.4..1.2 m); and the JPEG alone."""
    from common.hand_model import load_hand_model
    from common.rig import load_rig
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.sequence import default_rig_path

    hand = load_hand_model()
    rig = load_rig(default_rig_path())
    classifier = RingClassifier.load(default_classifier_path())
    extractor = FeatureExtractor(hand, classifier)
    frames = _rig_frames(hand, rig, N_FRAMES, dolly=False)
    frames_close = _rig_frames(hand, rig, N_FRAMES, dolly=True)
    rand_extractors, frames_rand = _randomised_frames(hand, rig, classifier)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cpu: list[float] = []
        cpu_rand: list[float] = []
        t = _time_frames(extractor, frames, _cam_ids(rig, len(frames)), cpu)
        t_close = _time_frames(extractor, frames_close, _cam_ids(rig, len(frames_close)))
        t_rand = _time_frames(rand_extractors, frames_rand, _cam_ids(rig, len(frames_rand)), cpu_rand)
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
        "agent_ms_per_frame_vga_randomised": float(np.median(t_rand)),
        "agent_cpu_ms_per_frame_vga": float(np.median(cpu)),  # CPU time: robust to a busy machine
        "agent_cpu_ms_per_frame_vga_randomised": float(np.median(cpu_rand)),
        "agent_ms_per_frame_vga_randomised_p90": float(np.percentile(t_rand, 90)),
        "agent_jpeg_ms_vga": float(np.median(t_jpeg)),
        "agent_frames": len(frames),
    }


if __name__ == "__main__":
    print(bench_agent())
