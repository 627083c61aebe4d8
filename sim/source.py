"""The simulated glove as a camera source (`camera-agent --source sim`): rendered images of
`sim.render` or the paper's Phase-1 ideal features, with the same interface as the agent's
real sources (`services.camera_agent.sources`)."""

from __future__ import annotations

import time
import zlib
from collections.abc import Iterator

import numpy as np

from common.camera import CameraModel
from common.hand_model import HandModel
from services.camera_agent.sources import Capture, SourceError, sleep_until
from sim.motion import GloveMotion, frame_time_ns, segment_start_ns

PRERENDER_START_NS = 1_800_000_000_000_000_000  # the evaluation sequence's start instant


def prerender_index(slot: int, n_frames: int) -> int:
    """Which of `n_frames` pre-rendered frames plays in wall-clock slot `slot`: forwards, then
    backwards, and so on (0 1 .. n-1 n-2 .. 1 0 1 ..), so the motion never jumps; every agent
    computes the same index for the same slot."""
    if n_frames <= 1:
        return 0
    period = 2 * n_frames - 2
    k = int(slot) % period
    return k if k < n_frames else period - k


class SimSource:
    """The simulated glove seen by one rig camera: rendered images, or ideal features only.

    Frames are stamped on wall-clock slots of 1/fps (`frame_time_ns`), so sim agents started
    separately render the same hand at the same `t_capture_ns`.
    """

    kind = "sim"

    def __init__(self, cam: CameraModel, hand: HandModel, seed: int = 0, fps: float = 30.0,
                 ideal: bool = False, noise_sigma: float = 2.0, duration_s: float | None = None,
                 prerender_frames: int = 0):
        if cam.cam2world is None:
            raise SourceError(f"--source sim needs extrinsics (cam2world) for {cam.cam_id} in the rig file")
        self.cam, self.hand, self.fps, self.ideal = cam, hand, fps, ideal
        self.seed, self.noise_sigma, self.duration_s = seed, noise_sigma, duration_s
        self.motion = GloveMotion(hand, seed=seed)
        if not ideal:
            from sim import render

            self._render = render
            self._background = render.make_background(cam.width_px, cam.height_px,
                                                      seed=zlib.crc32(f"{seed}/{cam.cam_id}".encode()))
            self._appearance = render.GloveAppearance.from_hand(hand)
        # Render ahead: `prerender_frames` consecutive frames of the motion rendered at start,
        # then played on real time (the latency benchmark, the demo), so the renderer's cost
        # stays out of the pipeline's. Each published frame keeps its own truth (its pose).
        self._cache: list[tuple[np.ndarray, np.ndarray]] = []  # (image, pose_world)
        if prerender_frames > 0 and not ideal:
            period_ns = int(round(1e9 / fps))
            t0 = segment_start_ns(self.motion, "open", PRERENDER_START_NS)  # the same frames every run
            for k in range(prerender_frames):
                cap = self.capture(t0 + k * period_ns)
                self._cache.append((cap.image_bgr, cap.truth["pose_world"]))

    @property
    def prerendered(self) -> bool:
        return bool(self._cache)

    def close(self) -> None:
        pass

    def capture(self, t_ns: int) -> Capture:
        pose = self.motion.pose(t_ns)
        truth = {"pose_world": pose}
        if self.ideal:
            return Capture(t_ns, None, truth)
        rng = np.random.default_rng([self.seed, t_ns % (1 << 62), zlib.crc32(self.cam.cam_id.encode())])
        result = self._render.render(pose, self.cam, self.hand, self._background, self._appearance,
                                     rng=rng, noise_sigma=self.noise_sigma)
        truth["render"] = result
        return Capture(t_ns, result.image_bgr, truth)

    def frames(self) -> Iterator[Capture]:
        period_ns = int(round(1e9 / self.fps))
        t_end = None if self.duration_s is None else time.time_ns() + int(self.duration_s * 1e9)
        t_ns = frame_time_ns(time.time_ns(), self.fps) + period_ns
        while t_end is None or t_ns <= t_end:
            sleep_until(t_ns)
            now = time.time_ns()
            if now - t_ns > period_ns:  # fell behind: skip to the current slot, never queue
                t_ns = frame_time_ns(now, self.fps)
            if self._cache:
                image, pose = self._cache[prerender_index(t_ns // period_ns, len(self._cache))]
                yield Capture(t_ns, image, {"pose_world": pose, "prerendered": True})
            else:
                yield self.capture(t_ns)
            t_ns += period_ns
