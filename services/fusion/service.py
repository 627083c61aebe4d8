"""`fusion-service`: subscribes to every camera of a rig and publishes the hand's 26-DOF posture.

    fusion-service --mode type2                  # extrinsics from the cameras' info messages
    fusion-service --mode type2 --rig rig.toml   # ... or from a rig file (overrides info)
    fusion-service --mode type1                  # extrinsics unknown
    fusion-service --mode single --reference-cam cam0

Zenoh callbacks only decode and enqueue; frame-set sync, hypotheses and the observation
model run on the fusion thread. Output: handtrack/<rig>/fusion/pose and .../fusion/status
(docs/protocol.md).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common import keys
from common.camera import CameraModel
from common.config import ConfigError
from common.hand_model import load_hand_model
from common.messages import (
    CameraInfoMsg,
    FeaturesMsg,
    MsgType,
    PoseMsg,
    StatusMsg,
)
from common.obs_model import ObservationModel, PosturePrior, load_default_prior
from common.observation import CameraObservation
from common.rig import load_rig
from common.sync import FrameSetSync, PairingMonitor
from common.transport import (
    DropCounter,
    add_zenoh_args,
    declare_publisher,
    open_session,
    subscribe_alive,
    subscribe_messages,
    zenoh_config_from_args,
)
from services.cli import ArgumentParser, console_main, log_level, non_negative_float, positive_float
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from services.lifecycle import stop_on_signals

log = logging.getLogger("fusion-service")

DEFAULT_TOLERANCE_MS = 1e3 / 30 / 2  # half a 30 fps frame, until the cameras' period is measured


def observation_from_msg(msg: FeaturesMsg) -> CameraObservation:
    """Arrays for the math side: the adapter between the wire and the tracker."""
    n = len(msg.fingertips)
    centers = np.array([t.center_px for t in msg.fingertips], float).reshape(n, 2)
    probs = np.array([t.class_probs for t in msg.fingertips], float).reshape(n, 5)
    areas = np.array([t.area_px for t in msg.fingertips], float).reshape(n)
    return CameraObservation(
        cam_id=msg.cam_id, t_capture_ns=msg.t_capture_ns,
        markers={m.marker_id: np.asarray(m.corners_px, float) for m in msg.markers},
        tip_centers_px=centers, tip_probs=probs, tip_areas_px=areas, roi_xywh_px=msg.roi_xywh_px,
        hand_mask=msg.hand_mask(), edges=msg.edges(), ideal=msg.ideal)


class FusionService:
    def __init__(self, tracker: Tracker, mode: Mode, rig_name: str, sync: FrameSetSync,
                 rig_cameras: dict[str, CameraModel] | None = None, status_period_s: float = 1.0,
                 auto_tolerance: bool = False, reference_cam: str | None = None):
        self.tracker, self.mode, self.rig_name, self.sync = tracker, mode, rig_name, sync
        self.rig_cameras = rig_cameras or {}
        self.info_cameras: dict[str, CameraModel] = {}
        self.drops = DropCounter()
        self.counters = {"frame_sets": 0, "poses": 0, "skipped_sets": 0, "waiting_for_extrinsics": 0,
                         "errors": 0}
        self.status_period_s = status_period_s
        self.stop_event = threading.Event()
        self._wake = threading.Condition()
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._liveliness_seen: set[str] = set()
        self._warned: dict[str, float] = {}
        # Free-running cameras: measured rates and phases; the tolerance follows the period.
        self.monitor = PairingMonitor()
        self.auto_tolerance = auto_tolerance
        self.reference_cam = reference_cam  # None: the first camera id (sorted)
        self._source_kind: dict[str, str] = {}

    # --- callbacks: decode (done by the transport) and enqueue ---------------------------
    def on_features(self, _key: str, msg: FeaturesMsg) -> None:
        with self._lock:
            self.monitor.observe(msg.cam_id, msg.seq, msg.t_capture_ns)
            if self.reference_cam is None and (self.sync.reference_cam is None
                                               or msg.cam_id < self.sync.reference_cam):
                self.sync.set_reference_cam(msg.cam_id)
        self.sync.add(msg.cam_id, msg.t_capture_ns, msg, time.monotonic_ns())
        with self._wake:
            self._wake.notify()

    def on_info(self, _key: str, msg: CameraInfoMsg) -> None:
        try:
            cam = msg.to_camera_model()
        except ValueError as exc:
            self.drops.add("bad_info")
            log.warning("camera info from %s rejected: %s", msg.cam_id, exc)
            return
        with self._lock:
            self.info_cameras[msg.cam_id] = cam
            self._source_kind[msg.cam_id] = msg.source
            heard_alive = msg.cam_id in self._liveliness_seen
        # A camera known only from its info (a replayed recording carries no liveliness) is
        # waited for too; liveliness, when present, decides.
        if not heard_alive and msg.cam_id not in self.sync.expected_cameras():
            self.sync.camera_up(msg.cam_id)

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            cam_id = keys.parse_key(key).cam_id
        except ValueError:
            return
        if cam_id is None:
            return
        with self._lock:
            self._liveliness_seen.add(cam_id)
            (self._alive.add if alive else self._alive.discard)(cam_id)
        (self.sync.camera_up if alive else self.sync.camera_down)(cam_id)
        log.info("camera %s %s", cam_id, "up" if alive else "down")
        with self._wake:
            self._wake.notify()

    # --- the fusion thread ---------------------------------------------------------------
    def cameras(self) -> dict[str, CameraModel]:
        """Camera models: a rig file overrides the cameras' own info messages."""
        with self._lock:
            merged = dict(self.info_cameras)
        merged.update(self.rig_cameras)
        return merged

    def _warn(self, what: str, text: str, *args) -> None:
        now = time.monotonic()
        if now - self._warned.get(what, -1e9) > 5.0:
            self._warned[what] = now
            log.warning(text, *args)

    def process(self, frame_set) -> PoseMsg | None:
        """One frame set -> one pose message (None when the mode's needs are not met)."""
        cams = self.cameras()
        usable = {cid: cams[cid] for cid in frame_set.items if cid in cams}
        missing_info = sorted(set(frame_set.items) - set(usable))
        if missing_info:
            self._warn("info", "no camera info (intrinsics) yet for %s: waiting", ", ".join(missing_info))
        if self.mode == Mode.TYPE2:
            no_ext = sorted(cid for cid, c in usable.items() if c.cam2world is None)
            if no_ext:
                self.counters["waiting_for_extrinsics"] += 1
                self._warn("extrinsics", "type2 needs extrinsics (cam2world) for %s: pass --rig FILE or "
                           "publish them in camera info; waiting (use --mode type1 without them)",
                           ", ".join(no_ext))
                usable = {cid: c for cid, c in usable.items() if c.cam2world is not None}
        if not usable:
            return None
        observations = {cid: observation_from_msg(frame_set.items[cid]) for cid in usable}
        self._watch_pairing(frame_set)
        result = self.tracker.step(frame_set.t_capture_ns, observations, usable,
                                   t_capture_ns_by_cam=dict(frame_set.t_capture_ns_by_cam))
        self.counters["poses"] += 1
        timings = dict(result.timings_ms)
        timings["sync_wait_ms"] = (frame_set.emitted_ns - frame_set.opened_ns) / 1e6
        return PoseMsg.from_pose_vector(
            result.pose, t_capture_ns=result.t_capture_ns, t_publish_ns=time.time_ns(),
            mode=self.mode.value, frame_id=result.frame_id, seq=self.counters["poses"],
            status=result.status.value, cameras_used=result.cameras_used, hypotheses=result.hypotheses,
            log_score=float(result.log_score) if np.isfinite(result.log_score) else 0.0, timings_ms=timings)

    def _watch_pairing(self, frame_set) -> None:
        """Phase, rate and seq offsets of the paired cameras; the tolerance follows the
        measured frame period; a constant seq offset between file sources is warned about."""
        ref = self.sync.reference_cam
        seqs = {c: int(getattr(m, "seq", 0)) for c, m in frame_set.items.items()}
        with self._lock:
            if len(frame_set.items) > 1 and ref is not None:
                self.monitor.observe_set(frame_set.t_capture_ns_by_cam, seqs, ref)
            periods = [p for p in (self.monitor.frame_period_ns(c) for c in frame_set.items) if p]
            constant = self.monitor.constant_seq_offsets()
            kinds = dict(self._source_kind)
        if self.auto_tolerance and periods:
            tol = int(0.5 * min(periods))  # half a frame: each frame pairs with the nearest one
            if abs(tol - self.sync.tolerance_ns) > 0.02 * self.sync.tolerance_ns:
                self.sync.set_tolerance_ns(tol)
                log.info("pairing tolerance %.1f ms (half the measured frame period)", tol / 1e6)
        files = ("video", "folder")
        for cam_id, n in constant.items():
            if kinds.get(cam_id) in files and kinds.get(ref) in files:
                self._warn(f"seq_offset/{cam_id}", "frame k of %s always pairs with frame k%+d of %s: the "
                           "two files look started %d frames apart; replay them with one --start-at (or "
                           "give an offset when processing them)", ref, n, cam_id, abs(n))

    def status_msg(self) -> StatusMsg:
        cams = self.cameras()
        with self._lock:
            alive = set(self._alive)
        names = sorted(alive | set(cams))
        cam_state = {c: ("up" if c in alive else "down") + ("" if c in cams else ",no_info") for c in names}
        counters = dict(self.counters)
        counters.update({f"sync_{k}": v for k, v in self.sync.counters().items()})
        counters.update({f"drop_{k}": v for k, v in self.drops.counts().items()})
        detail: dict[str, float | int | str] = {"mode": self.mode.value,
                                                "tolerance_ms": round(self.sync.tolerance_ns / 1e6, 3)}
        if self.sync.reference_cam is not None:
            detail["reference_cam"] = self.sync.reference_cam
        with self._lock:
            phases, rates = self.monitor.phase_ms(), self.monitor.rate_fps()
            seq_offsets = self.monitor.seq_offsets()
        detail.update({f"phase_ms.{c}": round(v, 3) for c, v in sorted(phases.items())})
        detail.update({f"rate_fps.{c}": round(v, 4) for c, v in sorted(rates.items())})
        detail.update({f"seq_offset.{c}": v for c, v in sorted(seq_offsets.items())})
        return StatusMsg(time.time_ns(), "fusion", counters, cam_state, detail)

    def run_loop(self, pub_pose, pub_status) -> None:
        status_due = 0.0
        while not self.stop_event.is_set():
            now_ns = time.monotonic_ns()
            ready = self.sync.poll(now_ns)
            if ready:
                self.counters["frame_sets"] += len(ready)
                self.counters["skipped_sets"] += len(ready) - 1  # latest frame set wins
                try:
                    msg = self.process(ready[-1])
                except Exception:  # a bad frame set must not stop the service
                    self.counters["errors"] += 1
                    log.exception("fusion failed on the frame set at %d", ready[-1].t_capture_ns)
                    msg = None
                if msg is not None:
                    pub_pose.put(msg)
            if time.monotonic() >= status_due:
                pub_status.put(self.status_msg())
                status_due = time.monotonic() + self.status_period_s
            hint = self.sync.wait_hint_ns(time.monotonic_ns())
            timeout = 0.05 if hint is None else min(0.05, max(hint, 0) / 1e9)
            if not ready:
                with self._wake:
                    self._wake.wait(timeout)

    def run(self, session) -> int:
        rig = self.rig_name
        pub_pose = declare_publisher(session, keys.fusion_pose(rig))
        pub_status = declare_publisher(session, keys.fusion_status(rig))
        subs = [
            subscribe_messages(session, keys.cams_all(rig, "features"), self.on_features, self.drops, log,
                               MsgType.FEATURES),
            subscribe_messages(session, keys.cams_all(rig, "info"), self.on_info, self.drops, log,
                               MsgType.CAMERA_INFO),
        ]
        subs.append(subscribe_alive(session, keys.alive_cams(rig), self.on_alive, history=True))
        log.info("fusion %s on rig %r: waiting for cameras", self.mode.value, rig)
        try:
            self.run_loop(pub_pose, pub_status)
        finally:
            for s in subs:
                s.undeclare()
            log.info("fusion stopped: %s drops=%s", self.counters, self.drops.counts())
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="fusion-service", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.TYPE2.value,
                   help="single: one camera; type1: extrinsics unknown, every hypothesis scored on every "
                        "camera; type2: extrinsics known, shared world root pose (default)")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig file; its intrinsics and extrinsics override the cameras' info messages")
    p.add_argument("--hand", type=Path, default=None,
                   help="hand-model file (default: the shipped adult hand)")
    p.add_argument("--prior", type=Path, default=None,
                   help="canonical posture prior (JSON from `handtrack-eval fit-prior`; default: shipped)")
    p.add_argument("--reference-cam", default=None,
                   help="camera whose frames the others pair with and whose stamp poses carry; single/"
                        "type1: also the frame the pose is reported in (default: the first camera id)")
    p.add_argument("--tolerance-ms", type=non_negative_float, default=None,
                   help="a camera's frame joins the frame set of the reference camera's frame nearest "
                        "to it if their t_capture_ns differ by at most this (default: half the measured "
                        "frame period, 16.7 ms at 30 fps, so free-running cameras always pair)")
    p.add_argument("--deadline-ms", type=positive_float, default=40.0,
                   help="a frame set waits at most this long for late cameras (40 ms)")
    p.add_argument("--max-predict-s", type=positive_float, default=0.5,
                   help="marker lost: predict for this long, then report the hand lost (0.5 s)")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING (INFO)")
    add_zenoh_args(p)
    return p


@console_main("fusion-service")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        hand = load_hand_model(args.hand)
        prior = PosturePrior.load(args.prior) if args.prior else load_default_prior()
        rig_cameras = load_rig(args.rig).cameras if args.rig else {}
        zconf = zenoh_config_from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"fusion-service: error: {exc}", file=sys.stderr)
        return 2
    mode = Mode(args.mode)
    tracker = Tracker(hand, ObservationModel(hand, prior=prior),
                      TrackerConfig(mode=mode, max_predict_s=args.max_predict_s,
                                    reference_cam=args.reference_cam))
    auto = args.tolerance_ms is None
    tolerance_ms = DEFAULT_TOLERANCE_MS if auto else args.tolerance_ms
    if not (np.isfinite(tolerance_ms) and tolerance_ms >= 0):
        print(f"fusion-service: error: --tolerance-ms must be >= 0, got {tolerance_ms}", file=sys.stderr)
        return 2
    sync = FrameSetSync(tolerance_ns=int(tolerance_ms * 1e6), deadline_ns=int(args.deadline_ms * 1e6),
                        reference_cam=args.reference_cam)
    service = FusionService(tracker, mode, args.rig_name, sync, rig_cameras, auto_tolerance=auto,
                            reference_cam=args.reference_cam)

    stop_on_signals(service.stop_event, log)
    with open_session(zconf) as session:
        return service.run(session)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["FusionService", "Status", "main", "observation_from_msg"]
