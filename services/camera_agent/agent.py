"""`camera-agent`: one camera turned into Zenoh streams (frame, features, info, liveliness).

    camera-agent --id cam0 --source sim --rig rig.toml      # the simulated glove
    camera-agent --id cam0 --source /dev/video0 --rig rig.toml
    camera-agent --id cam0                                  # the first video device
    camera-agent --id cam0 --source /dev/video0 --calibration  # not calibrated yet: frames only

Image processing runs here, on the capture machine, so fusion's cost does not grow with
resolution. See docs/protocol.md for every message.

Several gloves (`--hand right --hand left`, one hand file per glove): the agent decodes every
glove's markers and fingertips (services/camera_agent/multi.py), a sim source renders every
glove, and the sim reference publishes each hand's truth (the first hand on reference/pose,
the others on reference/pose/<hand_id>).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys
from common.camera import CameraModel
from common.config import ConfigError
from common.hand_model import HandModel, load_hands
from common.messages import (
    CameraInfoMsg,
    FeaturesMsg,
    FingertipObs,
    FrameMsg,
    ImageEncoding,
    MarkerObs,
    ReferencePoseMsg,
    encode_mask_png,
)
from common.observation import CameraObservation, ideal_observation
from common.rig import Rig, default_sim_rig_path, load_rig
from common.transport import (
    add_zenoh_args,
    declare_alive_token,
    declare_frame_publisher,
    declare_publisher,
    open_session,
    zenoh_config_from_args,
)
from services.camera_agent.multi import MultiGloveExtractor, merge_features
from services.camera_agent.sources import (
    DeviceSource,
    ImageFolderSource,
    SourceError,
    SourceLost,
    VideoFileSource,
    first_video_device,
    parse_start_at,
)
from services.cli import (
    ArgumentParser,
    console_main,
    int_range,
    log_level,
    non_negative_float,
    non_negative_int,
    positive_float,
)
from services.lifecycle import stop_on_signals
from sim.motion import TWO_HAND_MOTIONS

log = logging.getLogger("camera-agent")


@dataclass
class AgentConfig:
    cam_id: str
    source: str
    rig_name: str
    rig: Rig | None
    hand: HandModel
    fps: float = 30.0
    seed: int = 0
    ideal: bool = False
    ideal_noise_px: float = 0.3
    jpeg_quality: int = 90
    frame_encoding: str = "jpeg"  # "png": lossless frames (training captures: the pixels the features see)
    publish_frames: bool = True
    info_period_s: float = 1.0
    publish_reference: bool = False
    duration_s: float | None = None
    loop: bool = False
    retry_s: float = 2.0
    calibration: bool = False  # frames only: no features, no camera info (no intrinsics yet)
    hands: tuple[HandModel, ...] = ()  # every glove of the rig (empty: `hand` alone)

    @property
    def all_hands(self) -> tuple[HandModel, ...]:
        return self.hands or (self.hand,)


def observation_to_msg(obs: CameraObservation, seq: int, width_px: int, height_px: int,
                       timings_ms: dict[str, float]) -> FeaturesMsg:
    """The features message of one observation (evidence maps as 1-bit PNGs)."""
    markers = tuple(MarkerObs(int(mid), np.asarray(c, float)) for mid, c in sorted(obs.markers.items()))
    probs = obs.tip_probs / np.maximum(obs.tip_probs.sum(axis=1, keepdims=True), 1e-12)
    tips = tuple(
        FingertipObs(np.asarray(obs.tip_centers_px[j], float),
                     float(obs.tip_areas_px[j]) if np.isfinite(obs.tip_areas_px[j]) else 0.0,
                     np.asarray(probs[j], float), int(np.argmax(probs[j])))
        for j in range(obs.n_tips)
    )
    return FeaturesMsg(
        cam_id=obs.cam_id, seq=seq, t_capture_ns=obs.t_capture_ns,
        t_publish_ns=max(time.time_ns(), obs.t_capture_ns),  # >= t_capture (offline eval: synthetic t)
        width_px=width_px, height_px=height_px, markers=markers, fingertips=tips,
        roi_xywh_px=obs.roi_xywh_px,
        hand_mask_png=b"" if obs.hand_mask is None else encode_mask_png(obs.hand_mask),
        edges_png=b"" if obs.edges is None else encode_mask_png(obs.edges),
        ideal=obs.ideal, timings_ms=timings_ms)


def _in_image_only(obs: CameraObservation, cam: CameraModel) -> CameraObservation:
    keep = cam.in_image(obs.tip_centers_px)
    markers = {k: v for k, v in obs.markers.items() if np.all(cam.in_image(v))}
    return CameraObservation(obs.cam_id, obs.t_capture_ns, markers, obs.tip_centers_px[keep],
                             obs.tip_probs[keep], obs.tip_areas_px[keep], ideal=True)


class CameraAgent:
    """The agent's loop: capture -> features -> publish, with liveliness and camera info."""

    def __init__(self, config: AgentConfig, cam: CameraModel, source, extractor=None):
        self.config, self.cam, self.source = config, cam, source
        self.extractor = extractor
        self.stop_event = threading.Event()
        self.counters = {"frames": 0, "published": 0, "feature_errors": 0, "source_lost": 0, "skipped": 0}
        self._rng = np.random.default_rng([config.seed, 17])

    def _features(self, capture) -> tuple[CameraObservation, dict[str, float]]:
        t0 = time.perf_counter()
        if capture.image_bgr is None:  # Phase 1: ideal projected features
            parts = [_in_image_only(ideal_observation(pose, self.cam, hand, capture.t_capture_ns,
                                                      self.config.ideal_noise_px, self._rng), self.cam)
                     for hand, pose in self._hand_poses(capture)]
            obs = parts[0] if len(parts) == 1 else merge_features(parts)
        else:
            obs, _ = self.extractor.extract(capture.image_bgr, self.cam.cam_id, capture.t_capture_ns)
        return obs, {"features_ms": (time.perf_counter() - t0) * 1e3}

    def _hand_poses(self, capture) -> list[tuple[HandModel, np.ndarray]]:
        """(hand, true world pose) of every glove of a sim capture, in the rig's hand order."""
        hands = self.config.all_hands
        if len(hands) == 1:
            return [(hands[0], capture.truth["pose_world"])]
        by_id = {h["hand_id"]: h["pose_world"] for h in capture.truth["hands"]}
        return [(h, by_id[h.hand_id]) for h in hands]

    def run(self, session) -> int:
        cfg = self.config
        rig = cfg.rig_name
        pub_frame = declare_frame_publisher(session, keys.cam_frame(rig, cfg.cam_id))
        pub_feat = declare_publisher(session, keys.cam_features(rig, cfg.cam_id))
        pub_info = declare_publisher(session, keys.cam_info(rig, cfg.cam_id))
        hands = cfg.all_hands
        # The first hand's reference on the bare key, each further hand's on .../<hand_id>.
        pub_ref = [declare_publisher(session, keys.reference_pose(rig, None if i == 0 else h.hand_id))
                   for i, h in enumerate(hands)] if cfg.publish_reference else None
        tag = len(hands) > 1 or hands[0].side != "right"  # a one-hand right rig: as before
        token = declare_alive_token(session, keys.alive_cam(rig, cfg.cam_id))
        info_due = 0.0
        seq = 0
        t_log = time.monotonic()
        log.info("%s publishing under %s (source %s)", cfg.cam_id, keys.cam_frame(rig, cfg.cam_id)[:-6] + "*",
                 cfg.source)
        try:
            while not self.stop_event.is_set():
                try:
                    for capture in self.source.frames():
                        if self.stop_event.is_set():
                            break
                        if token is None:
                            token = declare_alive_token(session, keys.alive_cam(rig, cfg.cam_id))
                            log.info("%s: source back, liveliness restored", cfg.cam_id)
                        now = time.monotonic()
                        if cfg.calibration:  # frames only, stamped with the image's own size
                            self._publish_calibration_frame(pub_frame, capture, seq)
                            seq += 1 + capture.skipped_before
                            continue
                        if now >= info_due:
                            pub_info.put(CameraInfoMsg.from_camera_model(
                                self.cam, time.time_ns(), source=self.source.kind))
                            info_due = now + cfg.info_period_s
                        self.counters["frames"] += 1
                        if capture.skipped_before:  # the source skipped frames to stay current
                            self.counters["skipped"] += capture.skipped_before
                            seq += capture.skipped_before  # consumers see the skip as a seq gap
                        try:
                            obs, timings = self._features(capture)
                        except Exception:  # a bad frame must not stop the camera
                            self.counters["feature_errors"] += 1
                            log.exception("%s: feature extraction failed on frame %d", cfg.cam_id, seq)
                            seq += 1  # a gap, as for a skipped frame: seq stays the source's index
                            continue
                        if pub_ref is not None:
                            for pub, (hand, pose) in zip(pub_ref, self._hand_poses(capture), strict=True):
                                pub.put(ReferencePoseMsg(
                                    capture.t_capture_ns, max(time.time_ns(), capture.t_capture_ns), "world",
                                    pose, source="sim", hand_id=hand.hand_id if tag else None,
                                    side=hand.side if tag else None))
                        # Features first: they are on fusion's latency path, the JPEG is not.
                        pub_feat.put(observation_to_msg(obs, seq, self.cam.width_px, self.cam.height_px,
                                                        timings))
                        if capture.image_bgr is not None and cfg.publish_frames:
                            enc, data = _encode_frame(capture.image_bgr, cfg)
                            pub_frame.put(FrameMsg(cfg.cam_id, seq, capture.t_capture_ns,
                                                   max(time.time_ns(), capture.t_capture_ns),
                                                   self.cam.width_px, self.cam.height_px, enc, data))
                        self.counters["published"] += 1
                        seq += 1
                        if now - t_log > 10.0:
                            log.info("%s: %s", cfg.cam_id, self.counters)
                            t_log = now
                    else:
                        if not cfg.loop:
                            return 0
                except SourceLost as exc:
                    self.counters["source_lost"] += 1
                    log.warning("%s: %s; liveliness withdrawn, retrying in %.1f s", cfg.cam_id, exc,
                                cfg.retry_s)
                    if token is not None:
                        token.undeclare()
                        token = None
                    self.stop_event.wait(cfg.retry_s)
                except SourceError as exc:
                    log.warning("%s: cannot reopen source (%s); retrying in %.1f s", cfg.cam_id, exc,
                                cfg.retry_s)
                    self.stop_event.wait(cfg.retry_s)
        finally:
            if token is not None:
                token.undeclare()
            self.source.close()
            log.info("%s stopped: %s", cfg.cam_id, self.counters)
        return 0

    def _publish_calibration_frame(self, pub_frame, capture, seq: int) -> None:
        self.counters["frames"] += 1
        self.counters["skipped"] += capture.skipped_before
        seq += capture.skipped_before
        if capture.image_bgr is None:
            return
        h, w = capture.image_bgr.shape[:2]
        enc, data = _encode_frame(capture.image_bgr, self.config)
        pub_frame.put(FrameMsg(self.config.cam_id, seq, capture.t_capture_ns,
                               max(time.time_ns(), capture.t_capture_ns), w, h, enc, data))
        self.counters["published"] += 1


def _size_arg(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w > 0 and h > 0:
            return w, h
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in px (e.g. 640x480), got {text!r}")


def _encode_frame(image_bgr: np.ndarray, cfg: AgentConfig) -> tuple[ImageEncoding, bytes]:
    if cfg.frame_encoding == "png":
        import cv2

        ok, buf = cv2.imencode(".png", image_bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise RuntimeError("PNG encoding failed")
        return ImageEncoding.PNG, buf.tobytes()
    return ImageEncoding.JPEG, _encode_jpeg(image_bgr, cfg.jpeg_quality)


def _encode_jpeg(image_bgr: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="camera-agent", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--id", dest="cam_id", required=True, help="camera id, as in the rig file (e.g. cam0)")
    p.add_argument("--source", default=None,
                   help="'sim' (simulated glove), a V4L2 device (/dev/video0 or an index), a video file "
                        "or a folder of images; default: the first video device")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig file with this camera's intrinsics (and extrinsics); default for --source sim: "
                        "the shipped two-camera sim rig")
    p.add_argument("--hand", action="append", default=None, metavar="FILE",
                   help="hand-model file, or `right` / `left` for the shipped hands, `both` for the two "
                        "(default: right); once per glove of the rig (their hand_id and palm-marker ids must "
                        "differ): every glove's features are published, a sim source renders every glove")
    p.add_argument("--two-hand-motion", choices=TWO_HAND_MOTIONS, default="independent",
                   help="sim with a right and a left hand: how the two gloves move (independent)")
    p.add_argument("--ring-classifier", type=Path, default=None,
                   help="fingertip ring classifier (from `handtrack-calibrate glove`; default: the shipped "
                        "model, trained on the simulated glove)")
    p.add_argument("--glove-colour", type=Path, default=None,
                   help="glove colour model (from `handtrack-calibrate glove-colour`; default: the "
                        "simulated glove's ranges)")
    p.add_argument("--fps", type=positive_float, default=None,
                   help="frame rate of sim and folders (30; 29.97 works); a video file: stamp frames by "
                        "index / fps instead of the file's own timestamps")
    p.add_argument("--phase-ms", type=float, default=0.0,
                   help="sim: free-running camera, its frame slots shifted by this much (0: the shared "
                        "wall-clock slots of 1/fps, all sim cameras in phase)")
    p.add_argument("--rate-ppm", type=float, default=0.0,
                   help="sim: clock rate error in parts per million (-1000 runs 30 fps at 29.97) (0)")
    p.add_argument("--jitter-ms", type=non_negative_float, default=0.0,
                   help="sim: Gaussian jitter (sigma) of each exposure instant; the image is rendered at "
                        "the jittered instant it is stamped with (0)")
    p.add_argument("--start-at", default=None,
                   help="video file or folder: the wall-clock instant of the file's first frame, as unix "
                        "seconds, an ISO time (2026-12-17T03:00:00Z) or now+5s; agents given the same "
                        "instant replay their files in step (clocks synchronised by NTP/PTP). "
                        "Frames whose instant has passed are skipped. Default: when the agent starts")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="sim: seed of the glove motion; every agent of a rig must use the same (0)")
    p.add_argument("--ideal", action="store_true",
                   help="sim: publish ideal projected features without images (the paper's Phase 1)")
    p.add_argument("--ideal-noise-px", type=non_negative_float, default=0.3,
                   help="sim --ideal: pixel noise sigma (0.3)")
    p.add_argument("--no-frames", action="store_true", help="publish features only, no JPEG frames")
    p.add_argument("--jpeg-quality", type=int_range(0, 100), default=90,
                   help="JPEG quality of published frames (90)")
    p.add_argument("--frame-encoding", choices=("jpeg", "png"), default="jpeg",
                   help="published frames: jpeg (default) or png, lossless: the pixels the features are "
                        "extracted from, for frames captured to train on (`handtrack-calibrate label`, "
                        "`glove`: JPEG's chroma subsampling changes the small rings' colours); about 9x "
                        "the bytes and 60 ms a 640x480 frame (the source then skips frames)")
    p.add_argument("--info-period-s", type=positive_float, default=1.0,
                   help="camera info re-publish period (1 s)")
    p.add_argument("--reference", dest="reference", action="store_true", default=None,
                   help="sim: publish the true pose on handtrack/<rig>/reference/pose (default: only the "
                        "rig's first camera does)")
    p.add_argument("--no-reference", dest="reference", action="store_false")
    p.add_argument("--duration-s", type=positive_float, default=None,
                   help="stop after this long (default: run)")
    p.add_argument("--prerender-frames", type=non_negative_int, default=0,
                   help="sim: render this many consecutive frames first, then play them on real time, "
                        "forwards and backwards (keeps the renderer's cost out of the pipeline's; the "
                        "reference pose is each played frame's truth)")
    p.add_argument("--loop", action="store_true", help="loop a video file or image folder")
    p.add_argument("--calibration", action="store_true",
                   help="calibration mode: publish JPEG frames only (no features, no camera info), and "
                        "start without --rig, for `handtrack-calibrate intrinsics --live` / "
                        "`extrinsics --live` on a camera not yet calibrated")
    p.add_argument("--size", type=_size_arg, default=None,
                   help="--calibration without --rig: the capture size a device is asked for (640x480)")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING (INFO)")
    add_zenoh_args(p)
    return p


def open_source(args, cam: CameraModel, hand: HandModel | list[HandModel]):
    source = args.source
    fps = args.fps or 30.0
    if args.fps is not None and not (np.isfinite(args.fps) and args.fps > 0):
        raise SourceError(f"--fps must be > 0, got {args.fps}")
    start_at = getattr(args, "start_at", None)
    if source == "sim":
        from sim.source import SimSource  # the simulated glove: not needed by a real camera

        if start_at is not None:
            raise SourceError("--start-at is for video files and image folders (sim cameras stamp the "
                              "wall clock)")
        hands = hand if isinstance(hand, (list, tuple)) else [hand]
        return SimSource(cam, hands[0], seed=args.seed, fps=fps, ideal=args.ideal,
                         duration_s=args.duration_s, prerender_frames=args.prerender_frames,
                         phase_ms=args.phase_ms, rate_ppm=args.rate_ppm, jitter_ms=args.jitter_ms,
                         hands=hands if len(hands) > 1 else None, two_hand_motion=args.two_hand_motion)
    if args.phase_ms or args.rate_ppm or args.jitter_ms:
        raise SourceError("--phase-ms, --rate-ppm and --jitter-ms are for --source sim")
    start_ns = None
    if start_at is not None:
        try:
            start_ns = parse_start_at(start_at)
        except ValueError as exc:
            raise SourceError(str(exc)) from None
    if source.isdigit() or source.startswith("/dev/video"):
        if start_ns is not None:
            raise SourceError("--start-at is for video files and image folders, not a live device")
        return DeviceSource(source, cam.width_px, cam.height_px, fps)
    if os.path.isdir(source):
        return ImageFolderSource(source, fps=fps, loop=args.loop, start_at_ns=start_ns)
    if os.path.isfile(source):
        return VideoFileSource(source, fps=args.fps, loop=args.loop, start_at_ns=start_ns)
    raise SourceError(f"source {source!r}: no such file or folder (expected 'sim', a V4L2 device, a video "
                      "file or a folder of images)")


@console_main("camera-agent")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.source is None:
            args.source = first_video_device()
            if args.source is None:
                raise SourceError("no video device found (/dev/video*); to run without a camera, "
                                  "use the simulated glove: camera-agent --id cam0 --source sim")
        hands = load_hands(args.hand)
        hand = hands[0]
        rig_path = args.rig or (default_sim_rig_path() if args.source == "sim" else None)
        rig = load_rig(rig_path) if rig_path else None
        if rig is not None and args.cam_id not in rig.cameras:
            raise ConfigError(rig_path, "camera", f"a [[camera]] with id = {args.cam_id!r} "
                              f"(the file has {', '.join(rig.camera_ids)})")
        if rig is None and not args.calibration:
            raise SourceError("a real camera needs its intrinsics: pass --rig FILE with a [[camera]] entry "
                              f"for {args.cam_id} (see handtrack-calibrate intrinsics), or run "
                              "--calibration (frames only) to calibrate it")
        if args.size is not None and not (args.calibration and rig is None):
            raise SourceError("--size is for --calibration without --rig (the rig gives the size)")
        if rig is None:  # --calibration: a nominal camera, only its size is used (to open a device)
            w, h = args.size or (640, 480)
            cam = CameraModel.from_intrinsics(args.cam_id, w, h, float(w), float(w), w / 2.0, h / 2.0)
            rig = Rig(name=args.rig_name, cameras={args.cam_id: cam})
        cam = rig.cameras[args.cam_id]
        source = open_source(args, cam, hands)
        extractor = None
        if args.calibration and args.ideal:
            raise SourceError("--calibration publishes frames; --ideal has none")
        if not (args.source == "sim" and args.ideal) and not args.calibration:
            from services.camera_agent.features import FeatureExtractor
            from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

            config = None
            if args.glove_colour is not None:
                from services.calibrate.glove_colour import feature_config_with, load_glove_colour
                from services.camera_agent.features import FeatureConfig

                config = feature_config_with(FeatureConfig(), load_glove_colour(args.glove_colour))
            classifier = RingClassifier.load(args.ring_classifier or default_classifier_path())
            extractor = FeatureExtractor(hand, classifier, config)
            if len(hands) > 1:
                extractor = MultiGloveExtractor([extractor] + [FeatureExtractor(h, classifier, config)
                                                               for h in hands[1:]])
        zconf = zenoh_config_from_args(args)
    except (ConfigError, SourceError, ValueError, OSError) as exc:
        print(f"camera-agent: error: {exc}", file=sys.stderr)
        return 2
    publish_reference = args.reference if args.reference is not None else (
        args.source == "sim" and rig.reference_camera_id == args.cam_id)
    config = AgentConfig(cam_id=args.cam_id, source=args.source or "device", rig_name=args.rig_name,
                         rig=rig, hand=hand, fps=args.fps or 30.0, seed=args.seed, ideal=args.ideal,
                         ideal_noise_px=args.ideal_noise_px, jpeg_quality=args.jpeg_quality,
                         frame_encoding=args.frame_encoding,
                         publish_frames=not args.no_frames, info_period_s=args.info_period_s,
                         publish_reference=publish_reference and not args.calibration,
                         duration_s=args.duration_s, loop=args.loop, calibration=args.calibration,
                         hands=tuple(hands) if len(hands) > 1 else ())
    agent = CameraAgent(config, cam, source, extractor)
    if args.calibration:
        log.info("%s: calibration mode: frames only, no features or camera info%s", args.cam_id,
                 "" if args.rig else " (no intrinsics yet)")

    stop_on_signals(agent.stop_event, log)
    with open_session(zconf) as session:
        return agent.run(session)


if __name__ == "__main__":
    raise SystemExit(main())
