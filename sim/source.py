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
from sim.motion import GloveMotion, segment_start_ns

PRERENDER_START_NS = 1_800_000_000_000_000_000  # the evaluation sequence's start instant


class FreeRunClock:
    """Exposure instants of a free-running camera: slot k (counted from the Unix epoch) at
    `phase_ns + k * period`, period = 1 / (fps * (1 + rate_ppm * 1e-6)), plus a seeded
    Gaussian jitter per slot (clipped to a quarter period, so frames stay in order).

    With phase, rate error and jitter 0 the slots are `frame_time_ns`'s wall-clock slots of
    1/fps, so cameras with equal settings stamp the same instants on any machine.
    29.97 fps is `fps=29.97` or `fps=30, rate_ppm=-1000`.
    """

    def __init__(self, fps: float = 30.0, phase_ms: float = 0.0, rate_ppm: float = 0.0,
                 jitter_ms: float = 0.0, seed: int = 0):
        rate_fps = float(fps) * (1.0 + float(rate_ppm) * 1e-6)
        if not (np.isfinite(rate_fps) and rate_fps > 0):
            raise SourceError(f"frame rate must be > 0 (fps {fps}, rate error {rate_ppm} ppm)")
        if not (np.isfinite(jitter_ms) and jitter_ms >= 0):
            raise SourceError(f"--jitter-ms must be >= 0, got {jitter_ms}")
        self.rate_fps = rate_fps
        self.period_ns = 1e9 / rate_fps  # float: 29.97 fps has no integer period
        self.phase_ns = int(round(float(phase_ms) * 1e6))
        self.jitter_ns = float(jitter_ms) * 1e6
        self.seed = int(seed)
        # Without a rate error the period is frame_time_ns's integer one (its exact slots).
        self._int_period = rate_ppm == 0
        if self._int_period:
            self.period_ns = float(int(round(1e9 / float(fps))))

    def slot(self, t_ns: int) -> int:
        """Index of the last slot starting at or before t_ns (ignoring jitter)."""
        if self._int_period:
            return (int(t_ns) - self.phase_ns) // int(self.period_ns)
        return int(np.floor((int(t_ns) - self.phase_ns) / self.period_ns))

    def slot_time_ns(self, k: int) -> int:
        """Exposure instant of slot k (with its jitter)."""
        if self._int_period:
            t = self.phase_ns + int(k) * int(self.period_ns)
        else:
            t = self.phase_ns + int(round(int(k) * self.period_ns))
        if self.jitter_ns > 0:
            rng = np.random.default_rng([self.seed, int(k) & ((1 << 62) - 1), 0x71]).standard_normal()
            t += int(round(float(np.clip(rng * self.jitter_ns, -self.period_ns / 4, self.period_ns / 4))))
        return t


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

    Frames are exposed on the slots of a `FreeRunClock`. By default (no phase, rate error or
    jitter) these are the wall-clock slots of 1/fps (`frame_time_ns`), so sim agents started
    separately render the same hand at the same `t_capture_ns`; with `phase_ms`, `rate_ppm`
    or `jitter_ms` the camera runs free, like a real webcam. Every frame is rendered at the
    instant it is stamped with (the truth at `t_capture_ns`).

    Several gloves: `hands=[right, left]` (one right and one left HandModel, ids and marker
    ids unique, `check_hands`) renders both in every image with `TwoHandMotion(right, left,
    seed, two_hand_motion)`; `hand` is then ignored for rendering and `self.hand` is hands[0].
    Every capture's truth has "pose_world" (the first hand's (26,) pose) and "hands": one
    {"hand_id", "side", "pose_world"} dict per hand, in the order given (one entry without
    `hands`), for the agent to publish per-hand reference poses. `drawn_hand_ids`: only these
    gloves are drawn (the others still move and keep their truth): one hand of a two-hand
    motion seen alone, the evaluation's one-hand figure on the same poses.
    """

    kind = "sim"

    def __init__(self, cam: CameraModel, hand: HandModel, seed: int = 0, fps: float = 30.0,
                 ideal: bool = False, noise_sigma: float = 2.0, duration_s: float | None = None,
                 prerender_frames: int = 0, phase_ms: float = 0.0, rate_ppm: float = 0.0,
                 jitter_ms: float = 0.0, hands=None, two_hand_motion: str = "independent",
                 drawn_hand_ids=None):
        if cam.cam2world is None:
            raise SourceError(f"--source sim needs extrinsics (cam2world) for {cam.cam_id} in the rig file")
        self.hands: tuple[HandModel, ...] = (hand,) if not hands else tuple(hands)
        hand = self.hands[0]
        self.cam, self.hand, self.fps, self.ideal = cam, hand, fps, ideal
        self.seed, self.noise_sigma, self.duration_s = seed, noise_sigma, duration_s
        self.motion = GloveMotion(hand, seed=seed)
        self.two_hand_motion = None
        if len(self.hands) > 1:
            from common.hand_model import check_hands
            from sim.motion import TwoHandMotion

            try:
                check_hands(self.hands)
                sides = [h.side for h in self.hands]
                if sorted(sides) != ["left", "right"]:
                    raise ValueError(f"expected a right and a left hand, got sides {sides}")
                by_side = {h.side: h for h in self.hands}
                self.two_hand_motion = TwoHandMotion(by_side["right"], by_side["left"], seed=seed,
                                                     kind=two_hand_motion)
            except ValueError as e:
                raise SourceError(f"--source sim with several hands: {e}") from None
            self._order = [0 if h.side == "right" else 1 for h in self.hands]
        ids = [h.hand_id for h in self.hands]
        unknown = sorted(set(drawn_hand_ids or ()) - set(ids))
        if unknown or (drawn_hand_ids is not None and not drawn_hand_ids):
            raise SourceError(f"drawn_hand_ids: expected some of {ids}, got {drawn_hand_ids}")
        self._drawn = [i for i, h in enumerate(self.hands)
                       if drawn_hand_ids is None or h.hand_id in drawn_hand_ids]
        self.clock = FreeRunClock(fps, phase_ms, rate_ppm, jitter_ms,
                                  seed=zlib.crc32(f"{seed}/{cam.cam_id}/clock".encode()))
        self.skipped = 0  # slots not rendered because the agent fell behind
        if not ideal:
            from sim import render

            self._render = render
            self._background = render.make_background(cam.width_px, cam.height_px,
                                                      seed=zlib.crc32(f"{seed}/{cam.cam_id}".encode()))
            self._appearance = render.GloveAppearance.from_hand(hand)
            self._appearances = [render.GloveAppearance.from_hand(h) for h in self.hands]
        # Render ahead: `prerender_frames` consecutive frames of the motion rendered at start,
        # then played on real time (the latency benchmark, the demo), so the renderer's cost
        # stays out of the pipeline's. Each published frame keeps its own truth (its pose).
        self._cache: list[tuple[np.ndarray, dict]] = []  # (image, truth)
        if prerender_frames > 0 and not ideal:
            period_ns = int(round(1e9 / fps))
            t0 = segment_start_ns(self.motion, "open", PRERENDER_START_NS)  # the same frames every run
            for k in range(prerender_frames):
                cap = self.capture(t0 + k * period_ns)
                self._cache.append((cap.image_bgr, {key: cap.truth[key] for key in ("pose_world", "hands")}))

    @property
    def prerendered(self) -> bool:
        return bool(self._cache)

    def close(self) -> None:
        pass

    def poses_world(self, t_ns: int) -> np.ndarray:
        """(n_hands, 26) root2world of every hand at `t_ns`, in `self.hands` order."""
        if self.two_hand_motion is None:
            return self.motion.pose(t_ns)[None]
        return self.two_hand_motion.poses(t_ns)[self._order]

    def capture(self, t_ns: int) -> Capture:
        poses = self.poses_world(t_ns)
        truth = {"pose_world": poses[0],
                 "hands": [{"hand_id": h.hand_id, "side": h.side, "pose_world": p}
                           for h, p in zip(self.hands, poses, strict=True)]}
        if self.ideal:
            return Capture(t_ns, None, truth)
        rng = np.random.default_rng([self.seed, t_ns % (1 << 62), zlib.crc32(self.cam.cam_id.encode())])
        if len(self.hands) == 1:
            result = self._render.render(poses[0], self.cam, self.hand, self._background, self._appearance,
                                         rng=rng, noise_sigma=self.noise_sigma)
        else:
            d = self._drawn
            result = self._render.render_hands(poses[d], self.cam, [self.hands[i] for i in d],
                                               self._background, [self._appearances[i] for i in d],
                                               rng=rng, noise_sigma=self.noise_sigma)
        truth["render"] = result
        return Capture(t_ns, result.image_bgr, truth)

    def frames(self) -> Iterator[Capture]:
        clock = self.clock
        t_end = None if self.duration_s is None else time.time_ns() + int(self.duration_s * 1e9)
        k = clock.slot(time.time_ns()) + 1
        while True:
            t_ns = clock.slot_time_ns(k)
            if t_end is not None and t_ns > t_end:
                return
            sleep_until(t_ns)
            now_k = clock.slot(time.time_ns())
            skipped = 0
            if now_k > k:  # fell behind (a newer slot is exposed): skip to the current slot, never queue
                skipped = now_k - k
                self.skipped += skipped
                k = now_k
                t_ns = clock.slot_time_ns(k)
            if self._cache:
                image, truth = self._cache[prerender_index(k, len(self._cache))]
                yield Capture(t_ns, image, {**truth, "prerendered": True}, skipped_before=skipped)
            else:
                cap = self.capture(t_ns)
                cap.skipped_before = skipped
                yield cap
            k += 1
