"""The offline pipeline: per-camera feature extraction (the camera agent's code), frame sets by
nearest capture time, the fusion tracker (fusion-service's core), MCAP + pose table out.

Every frame of every file is processed: frame sets come from `FrameSetSync` driven by a
virtual clock (the capture times themselves), so no set waits, expires early or is
superseded the way a live one can; nothing is skipped for being late.
"""

from __future__ import annotations

import heapq
import logging
import multiprocessing as mp
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from common import keys
from common.camera import CameraModel
from common.hand_model import HandModel
from common.messages import CameraInfoMsg, FeaturesMsg, FrameMsg, ImageEncoding, PoseMsg
from common.sync import FrameSetSync
from services.process.inputs import CameraInput, InputError
from services.process.offsets import Track, marker_centre_cam_m, marker_rays_cam

log = logging.getLogger("handtrack-process")

QUEUE_BATCH = 8  # frames per message from a worker process (fewer pickling round trips)
QUEUE_DEPTH = 16  # batches in flight per camera: bounds memory, workers wait for the merge


def _mp_context():
    """fork where there is one: a spawned worker first re-imports numpy, OpenCV and the project
    (measured: 3.5 s more for a 1 s clip on this loaded 2-core machine). The children never
    touch the parent's threads' state (tqdm's monitor, queue feeders)."""
    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else "spawn")


@dataclass(frozen=True)
class ExtractorSpec:
    """What a worker process needs to build the camera agent's FeatureExtractor itself."""

    hand: HandModel
    ring_classifier: Path | None = None
    glove_colour: Path | None = None
    hands: tuple[HandModel, ...] = ()  # every glove of the rig (empty: `hand` alone)

    def build(self):
        from services.camera_agent.features import FeatureConfig, FeatureExtractor
        from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

        config = None
        if self.glove_colour is not None:
            from services.calibrate.glove_colour import feature_config_with, load_glove_colour

            config = feature_config_with(FeatureConfig(), load_glove_colour(self.glove_colour))
        classifier = RingClassifier.load(self.ring_classifier or default_classifier_path())
        extractor = FeatureExtractor(self.hand, classifier, config)
        if len(self.hands) <= 1:
            return extractor
        from services.camera_agent.multi import MultiGloveExtractor

        return MultiGloveExtractor([extractor] + [FeatureExtractor(h, classifier, config)
                                                  for h in self.hands[1:]])


@dataclass
class Item:
    """One frame of one camera after feature extraction (times on the file's own clock)."""

    cam_id: str
    index: int
    t_file_ns: int
    features: FeaturesMsg  # stamped t_file_ns until the offset is applied
    jpeg: bytes | None
    rays_cam: np.ndarray  # (M, 3) unit rays to the palm markers' centres (NaN: not seen)
    marker_cam_m: np.ndarray  # (3,)
    brightness: float
    features_ms: float


def extract_items(inp: CameraInput, cam: CameraModel, spec: ExtractorSpec, jpeg_quality: int | None
                  ) -> Iterator[Item]:
    """The camera agent's per-frame work on every frame of one recording."""
    from services.camera_agent.agent import observation_to_msg

    extractor = spec.build()
    for fr in inp.frames():
        h, w = fr.image_bgr.shape[:2]
        if (w, h) != (cam.width_px, cam.height_px):
            raise InputError(f"camera {inp.cam_id}: {inp.path} has {w}x{h} frames but the rig says "
                             f"{cam.width_px}x{cam.height_px}")
        t0 = time.perf_counter()
        obs, _ = extractor.extract(fr.image_bgr, inp.cam_id, fr.t_file_ns)
        ms = (time.perf_counter() - t0) * 1e3
        msg = observation_to_msg(obs, fr.index, cam.width_px, cam.height_px, {"features_ms": ms})
        jpeg = None
        if jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", fr.image_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            jpeg = buf.tobytes() if ok else None
        grey = cv2.cvtColor(fr.image_bgr, cv2.COLOR_BGR2GRAY)
        yield Item(inp.cam_id, fr.index, fr.t_file_ns, msg, jpeg,
                   marker_rays_cam(obs.markers, cam, spec.hand),
                   marker_centre_cam_m(obs.markers, cam, spec.hand), float(grey.mean()), ms)


def _worker(inp: CameraInput, cam: CameraModel, spec: ExtractorSpec, jpeg_quality: int | None,
            queue) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    try:
        batch = []
        for item in extract_items(inp, cam, spec, jpeg_quality):
            batch.append(item)
            if len(batch) >= QUEUE_BATCH:
                queue.put(("items", batch))
                batch = []
        queue.put(("items", batch))
        queue.put(("end", None))
    except InputError as exc:
        queue.put(("error", str(exc)))
    except Exception as exc:  # reported by the main process, which exits non-zero
        queue.put(("error", f"camera {inp.cam_id}: feature extraction failed: {type(exc).__name__}: {exc}"))


class CameraStream:
    """Items of one camera in file order, computed here or in a worker process."""

    def __init__(self, inp: CameraInput, cam: CameraModel, spec: ExtractorSpec, jpeg_quality: int | None,
                 use_process: bool):
        self.cam_id = inp.cam_id
        self._proc = None
        if use_process:
            ctx = _mp_context()
            self._queue = ctx.Queue(QUEUE_DEPTH)
            self._proc = ctx.Process(target=_worker, args=(inp, cam, spec, jpeg_quality, self._queue),
                                     name=f"features-{inp.cam_id}", daemon=True)
            self._proc.start()
            self._iter = self._from_queue()
        else:
            self._iter = extract_items(inp, cam, spec, jpeg_quality)

    def _from_queue(self) -> Iterator[Item]:
        while True:
            kind, payload = self._queue.get()
            if kind == "items":
                yield from payload
            elif kind == "end":
                return
            else:
                raise InputError(payload)

    def __iter__(self) -> Iterator[Item]:
        return self._iter

    def close(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)


def track_of(items: list[Item], offset_ns: int, cam: CameraModel, period_ns: float) -> Track | None:
    """The offset-estimation signals of a camera's items (None when there are fewer than 2)."""
    if len(items) < 2:
        return None
    rays = np.stack([it.rays_cam for it in items])
    world = None if cam.cam2world is None else rays @ np.asarray(cam.cam2world)[:3, :3].T
    centre = None if cam.cam2world is None else np.asarray(cam.cam2world)[:3, 3]
    return Track(np.array([it.t_file_ns + offset_ns for it in items], np.int64),
                 np.stack([it.marker_cam_m for it in items]), world, centre,
                 np.array([it.brightness for it in items]), period_ns)


def merge_by_time(streams: dict[str, Iterator[Item]], offsets_ns: dict[str, int]
                  ) -> Iterator[tuple[int, Item]]:
    """(t on the common timeline, item) of every camera, in time order (ties: camera order)."""
    order = {cid: k for k, cid in enumerate(streams)}

    def keyed(cid: str, it: Iterator[Item]):
        off = offsets_ns[cid]
        for item in it:
            yield (item.t_file_ns + off, order[cid], item)

    for t, _k, item in heapq.merge(*(keyed(cid, it) for cid, it in streams.items())):
        yield t, item


class FrameSets:
    """`FrameSetSync` on a virtual clock: each item is added at its own capture time, and a set
    is emitted once no later item can join it (its deadline is the pairing tolerance + 1 ns)."""

    def __init__(self, cameras: list[str], tolerance_ns: int):
        self.tolerance_ns = int(tolerance_ns)
        self.sync = FrameSetSync(tolerance_ns=self.tolerance_ns, deadline_ns=self.tolerance_ns + 1,
                                 max_pending=64)
        self.sync.set_cameras(cameras)
        self._last_t = 0

    def add(self, cam_id: str, t_ns: int, item) -> list:
        if t_ns < self._last_t:
            raise InputError(f"camera {cam_id}: timestamps go backwards at {t_ns} ns (the file's time base "
                             "is not monotonic; try --fps to use frame index / fps)")
        self._last_t = t_ns
        ready = self.sync.poll(t_ns)
        self.sync.add(cam_id, t_ns, item, t_ns)
        return ready + self.sync.poll(t_ns)

    def finish(self) -> list:
        return self.sync.poll(self._last_t + self.tolerance_ns + 2)


class OfflineRecording:
    """The recorder's MCAP (McapSink + FoxgloveView, services/recorder), written from here: raw
    msgpack channels at their (virtual) receive time and the Foxglove view of each message."""

    def __init__(self, path: Path, rig_name: str, hands: HandModel | list[HandModel], overwrite: bool,
                 metadata: dict[str, str]):
        from services.recorder.mcapio import McapSink
        from services.recorder.view import FoxgloveView

        self.rig = rig_name
        self.sink = McapSink(path, overwrite=overwrite, fsync=False)
        self.sink.add_metadata("handtrack.recording", {
            "rig": rig_name, "key_expr": keys.rig_all(rig_name), "started_ns": str(time.time_ns()),
            "protocol_version": "1", "raw_channels": "message encoding msgpack, topic = the Zenoh key",
            "written_by": "handtrack-process (offline, from recorded videos)", **metadata})
        self.view = FoxgloveView(hands)
        self.recorded = 0
        self.by_topic: dict[str, int] = {}

    def write(self, key: str, msg, t_log_ns: int) -> None:
        seq = getattr(msg, "seq", None)
        self.sink.write(self.sink.raw_channel(key, msg.TYPE.value), msg.encode(), t_log_ns,
                        getattr(msg, "t_publish_ns", t_log_ns), 0 if seq is None else seq)
        self.recorded += 1
        self.by_topic[key] = self.by_topic.get(key, 0) + 1
        self._outputs(self.view.on_message(msg, t_log_ns, keys.parse_key(key).hand_id))

    def _outputs(self, outputs) -> None:
        for out in outputs:
            if out.json_schema is None:
                self.sink.write_protobuf(out.topic, out.message, out.log_time_ns)
            else:
                self.sink.write_json(out.topic, out.json_schema, out.message, out.log_time_ns)

    def tick(self, now_ns: int, static: bool) -> None:
        """Annotations whose pose did not come (the view's hold, on the virtual clock)."""
        self._outputs(self.view.poll(now_ns))
        if static:
            self._outputs(self.view.static_outputs(now_ns))

    def close(self, stats_extra: dict[str, str]) -> None:
        from services.recorder.mcapio import STATS_METADATA, STATS_TOPIC, stats_to_metadata

        self._outputs(self.view.flush())
        stats = {"t_ns": time.time_ns(), "received": self.recorded, "recorded": self.recorded, "dropped": 0,
                 "invalid": 0, "dropped_by_topic": {}, "invalid_by_topic": {}, "invalid_by_reason": {},
                 "seq_gaps_by_topic": {}, "recorded_by_topic": dict(sorted(self.by_topic.items()))}
        self.sink.write_json(STATS_TOPIC, "handtrack.RecorderStats", stats, self.last_log_ns)
        self.sink.add_metadata(STATS_METADATA,
                               stats_to_metadata(stats, {"clean_shutdown": "true", **stats_extra}))
        self.sink.close()

    def abandon(self) -> None:
        """Close and delete the file (a run that failed part way)."""
        try:
            self.sink.close()
        finally:
            self.sink.path.unlink(missing_ok=True)

    last_log_ns = 0


class ProcessingError(RuntimeError):
    """The run failed part way (the MCAP could not be written); exit code 1."""


WRITER_BATCH = 32  # messages per queue put to the writer process
WRITER_DEPTH = 64  # batches in flight: bounds memory, the pipeline waits for the disk


def _writer_main(rec_args: tuple, inq, outq) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    try:
        rec = OfflineRecording(*rec_args)
    except Exception as exc:  # e.g. the output folder does not exist: reported by the main process
        outq.put(("error", str(exc)))
        return
    outq.put(("ready", None))
    try:
        while True:
            for op in inq.get():
                if op[0] == "write":
                    rec.write(op[1], op[2], op[3])
                elif op[0] == "tick":
                    rec.tick(op[1], op[2])
                elif op[0] == "close":
                    rec.last_log_ns = op[2]
                    rec.close(op[1])
                    outq.put(("closed", None))
                    return
                else:
                    rec.abandon()
                    outq.put(("closed", None))
                    return
    except Exception as exc:
        try:
            rec.abandon()
        finally:
            outq.put(("error", f"writing {rec_args[0]} failed: {type(exc).__name__}: {exc}"))


class RecordingProcess:
    """`OfflineRecording` in its own process (the Foxglove view and zstd take about a third of
    the main process's time), fed in batches; same interface."""

    def __init__(self, path: Path, rig_name: str, hands: HandModel | list[HandModel], overwrite: bool,
                 metadata: dict[str, str]):
        ctx = _mp_context()
        self._in, self._out = ctx.Queue(WRITER_DEPTH), ctx.Queue()
        self.path = path
        self._proc = ctx.Process(target=_writer_main, name="mcap-writer", daemon=True,
                                 args=((path, rig_name, hands, overwrite, metadata), self._in, self._out))
        self._proc.start()
        self._batch: list[tuple] = []
        self.last_log_ns = 0
        kind, payload = self._reply()
        if kind == "error":
            raise InputError(payload)

    def _reply(self, timeout_s: float | None = None):
        import queue as _queue

        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                return self._out.get(timeout=0.5)
            except _queue.Empty:
                if not self._proc.is_alive():
                    return ("error", f"the MCAP writer process stopped (exit code {self._proc.exitcode})")
                if deadline is not None and time.monotonic() > deadline:
                    return ("error", "the MCAP writer process does not answer")

    def _put(self, op: tuple) -> None:
        self._batch.append(op)
        if len(self._batch) >= WRITER_BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self._out.empty():
            kind, payload = self._out.get_nowait()
            if kind == "error":
                raise ProcessingError(payload)
        self._in.put(self._batch)
        self._batch = []

    def write(self, key: str, msg, t_log_ns: int) -> None:
        self._put(("write", key, msg, t_log_ns))

    def tick(self, now_ns: int, static: bool) -> None:
        self._put(("tick", now_ns, static))

    def close(self, stats_extra: dict[str, str]) -> None:
        self._batch.append(("close", stats_extra, self.last_log_ns))
        self._flush()
        kind, payload = self._reply()
        self._proc.join(10)
        if kind == "error":
            raise ProcessingError(payload)

    def abandon(self) -> None:
        try:
            self._batch.append(("abandon",))
            self._in.put(self._batch)
            self._reply(10.0)
        finally:
            if self._proc.is_alive():
                self._proc.terminate()
            self._proc.join(5)
            Path(self.path).unlink(missing_ok=True)


def info_msg(cam: CameraModel, t_ns: int, source: str) -> CameraInfoMsg:
    return CameraInfoMsg.from_camera_model(cam, t_ns, source=source)


def frame_msg(item: Item, t_ns: int, cam: CameraModel) -> FrameMsg:
    return FrameMsg(item.cam_id, item.index, t_ns, t_ns + int(item.features_ms * 1e6), cam.width_px,
                    cam.height_px, ImageEncoding.JPEG, item.jpeg)


def stamped_features(item: Item, t_ns: int) -> FeaturesMsg:
    return replace(item.features, t_capture_ns=t_ns, t_publish_ns=t_ns + int(item.features_ms * 1e6))


def restamp_pose(msg: PoseMsg, t_publish_ns: int) -> PoseMsg:
    return replace(msg, t_publish_ns=int(t_publish_ns))


__all__ = ["CameraStream", "ExtractorSpec", "FrameSets", "Item", "OfflineRecording", "ProcessingError",
           "RecordingProcess", "extract_items", "merge_by_time", "track_of"]
