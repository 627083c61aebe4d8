"""`fusion-service`: subscribes to every camera of a rig and publishes the hand's 26-DOF posture.

    fusion-service --mode type2                  # extrinsics from the cameras' info messages
    fusion-service --mode type2 --rig rig.toml   # ... or from a rig file (overrides info)
    fusion-service --mode type1                  # extrinsics unknown
    fusion-service --mode single --reference-cam cam0

Zenoh callbacks only check, decode and enqueue (cheapest checks first: key, camera table,
size, stamps, then the fields); frame-set sync, hypotheses and the observation model run on
the fusion thread. Fusion knows at most 64 cameras (docs/protocol.md, "Consumers"); a sample
of a camera beyond that is dropped as too_many_cameras. Output: handtrack/<rig>/fusion/pose
and .../fusion/status, with drops counted as drop.<stream>.<reason>.

Several hands (`--hand right --hand left`, one hand file per glove): one tracker per hand
(services/fusion/hands.py); the first hand's pose on .../fusion/pose, each further hand's on
.../fusion/pose/<hand_id> (docs/protocol.md, "Hands").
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
from common.hand_model import load_hands
from common.kernel_loader import load_all
from common.messages import (
    DEFAULT_MAX_FUTURE_NS,
    MAX_CAMERAS,
    CameraInfoMsg,
    FeaturesMsg,
    MsgType,
    PoseMsg,
    Reason,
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
from services.fusion.hands import MultiHandTracker
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig
from services.lifecycle import stop_on_signals

log = logging.getLogger("fusion-service")

DEFAULT_TOLERANCE_MS = 1e3 / 30 / 2  # half a 30 fps frame, until the cameras' period is measured
# A camera without a liveliness token is waited for while it sent features or info within
# this long: agents send info every second, so 2 s survives one lost info message.
DATA_TIMEOUT_S = 2.0
# A full camera table forgets the camera heard least recently, if it has no live token and
# was silent this long (a restarted agent within 10 s keeps its slot and its state).
EVICT_AFTER_S = 10.0
STREAMS = ("features", "info", "alive")  # the drop.<stream>.<reason> counters of status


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
    def __init__(self, tracker: Tracker | MultiHandTracker, mode: Mode, rig_name: str, sync: FrameSetSync,
                 rig_cameras: dict[str, CameraModel] | None = None, status_period_s: float = 1.0,
                 auto_tolerance: bool = False, reference_cam: str | None = None,
                 max_future_ns: int = DEFAULT_MAX_FUTURE_NS, max_cameras: int = MAX_CAMERAS):
        # One hand (a Tracker) or several (a MultiHandTracker); self.tracker is the first hand's.
        self.hands = tracker if isinstance(tracker, MultiHandTracker) else MultiHandTracker(
            [tracker.hand], [tracker])
        tracker = self.hands.trackers[0]
        self.tracker, self.mode, self.rig_name, self.sync = tracker, mode, rig_name, sync
        # A one-hand rig of a right hand publishes poses as before (no hand_id / side fields).
        self._tag_hands = len(self.hands) > 1 or self.hands.hands[0].side != "right"
        self._hand_seq = [0] * len(self.hands)
        self.rig_cameras = rig_cameras or {}
        if len(self.rig_cameras) > max_cameras:
            raise ValueError(f"the rig has {len(self.rig_cameras)} cameras; fusion takes at most "
                             f"{max_cameras}")
        self.max_future_ns, self.max_cameras = int(max_future_ns), int(max_cameras)
        self.info_cameras: dict[str, CameraModel] = {}
        self.drops = {stream: DropCounter() for stream in STREAMS}
        self.counters = {"frame_sets": 0, "poses": 0, "skipped_sets": 0, "waiting_for_info": 0,
                         "waiting_for_extrinsics": 0, "errors": 0, "cameras_forgotten": 0,
                         "reference_changes": 0}
        self.status_period_s = status_period_s
        self.stop_event = threading.Event()
        self._wake = threading.Condition()
        self._lock = threading.Lock()
        # The camera table: every per-camera state hangs off these ids (at most max_cameras).
        self._heard: dict[str, float] = dict.fromkeys(self.rig_cameras, time.monotonic())
        self._alive: set[str] = set()
        self._liveliness_seen: set[str] = set()
        self._stale: set[str] = set()  # no token, silent for DATA_TIMEOUT_S: not waited for
        self._forget: list[str] = []  # evicted ids, forgotten by the fusion thread
        self._warned: dict[str, float] = {}
        # Free-running cameras: measured rates and phases; the tolerance follows the period.
        self.monitor = PairingMonitor()
        self.auto_tolerance = auto_tolerance
        self.reference_cam = reference_cam  # None: the first camera id (sorted)
        self._source_kind: dict[str, str] = {}

    # --- the camera table (Zenoh threads) ------------------------------------------------
    def _room_for(self, cam_id: str) -> bool:
        """Cheap check before decoding: is `cam_id` known, or is there room for it?"""
        with self._lock:
            return cam_id in self._heard or len(self._heard) < self.max_cameras or \
                self._evictable_locked(time.monotonic()) is not None

    def _evictable_locked(self, now: float) -> str | None:
        old = [(t, c) for c, t in self._heard.items()
               if c not in self._alive and c not in self.rig_cameras and now - t > EVICT_AFTER_S]
        return min(old)[1] if old else None

    def _register(self, cam_id: str, stream: str) -> bool:
        """Note that `cam_id` was heard; False (counted too_many_cameras) if the table is full."""
        now = time.monotonic()
        with self._lock:
            if cam_id not in self._heard and len(self._heard) >= self.max_cameras:
                victim = self._evictable_locked(now)
                if victim is None:
                    full = True
                else:
                    full = False
                    self._drop_camera_locked(victim)
            else:
                full = False
            if not full:
                self._heard[cam_id] = now
                was_stale = cam_id in self._stale
                self._stale.discard(cam_id)
        if full:
            self.drops[stream].add(Reason.TOO_MANY_CAMERAS)
            self._warn("cap", "camera table full (%d cameras): dropping samples of %s (%s)",
                       self.max_cameras, cam_id, stream)
            return False
        if was_stale:
            self.sync.camera_up(cam_id)
        return True

    def _drop_camera_locked(self, cam_id: str) -> None:
        del self._heard[cam_id]
        self.info_cameras.pop(cam_id, None)
        self._liveliness_seen.discard(cam_id)
        self._stale.discard(cam_id)
        self._forget.append(cam_id)
        self.counters["cameras_forgotten"] += 1
        log.info("camera %s forgotten (silent for over %.0f s; the camera table is full)", cam_id,
                 EVICT_AFTER_S)

    def admit(self, parsed) -> str | None:
        """Before a sample's payload is read: a drop reason, "" (refused, counted here), or None."""
        cam_id = parsed.cam_id
        if cam_id is None:
            return None
        if not self._room_for(cam_id):
            return Reason.TOO_MANY_CAMERAS
        if parsed.kind is keys.KeyKind.FEATURES and cam_id not in self.rig_cameras:
            with self._lock:
                calibrated = cam_id in self.info_cameras
                if not calibrated:  # fusion cannot use them: not worth a decode (or a wait in sync)
                    self.counters["waiting_for_info"] += 1
            if not calibrated:
                self._warn("info", "no camera info (intrinsics) yet for %s: waiting", cam_id)
                return ""
        return None

    # --- callbacks: decode (done by the transport) and enqueue ---------------------------
    def on_features(self, _key: str, msg: FeaturesMsg) -> None:
        if not self._register(msg.cam_id, "features"):
            return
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
            self.drops["info"].add(Reason.BAD_FIELD)
            log.warning("camera info from %s rejected: %s", msg.cam_id, exc)
            return
        if not self._register(msg.cam_id, "info"):
            return
        with self._lock:
            self.info_cameras[msg.cam_id] = cam
            self._source_kind[msg.cam_id] = msg.source
            heard_alive = msg.cam_id in self._liveliness_seen
            alive = msg.cam_id in self._alive
        # Waited for once calibrated: while its token is alive, or, known only from its info
        # (a replayed recording carries no liveliness), while it sends (housekeeping).
        if (alive or not heard_alive) and msg.cam_id not in self.sync.expected_cameras():
            self.sync.camera_up(msg.cam_id)

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            cam_id = keys.parse_key(key).cam_id
        except ValueError:
            cam_id = None
        if cam_id is None:
            self.drops["alive"].add(Reason.UNKNOWN_KEY)
            self._warn("alive_key", "ignored a liveliness token on %r: not handtrack/<rig>/alive/cam/<id>",
                       key)
            return
        if alive:
            if not self._register(cam_id, "alive"):
                return
        else:
            with self._lock:
                if cam_id not in self._heard:
                    return  # a token of a camera this service never took (the table was full)
        with self._lock:
            self._liveliness_seen.add(cam_id)
            (self._alive.add if alive else self._alive.discard)(cam_id)
            calibrated = cam_id in self.info_cameras or cam_id in self.rig_cameras
        if not alive:
            self.sync.camera_down(cam_id)
        elif calibrated:  # else waited for once its info arrives (on_info)
            self.sync.camera_up(cam_id)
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
        """One frame set -> the first hand's pose message (None when the mode's needs are not met)."""
        msgs = self.process_all(frame_set)
        return msgs[0] if msgs else None

    def process_all(self, frame_set) -> list[PoseMsg]:
        """One frame set -> one pose message per hand, in hand order ([] when the mode's needs
        are not met)."""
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
            return []
        observations = {cid: observation_from_msg(frame_set.items[cid]) for cid in usable}
        self._watch_pairing(frame_set)
        results = self.hands.step(frame_set.t_capture_ns, observations, usable,
                                  t_capture_ns_by_cam=dict(frame_set.t_capture_ns_by_cam))
        self.counters["poses"] += 1
        msgs = []
        for i, result in enumerate(results):
            hand = self.hands.hands[i]
            if result.reference_changed:
                self.counters["reference_changes"] += 1
                log.warning("reference camera of hand %s changed to %s (the previous one has not seen the "
                            "palm marker for over --max-predict-s): poses are now in %s's frame (frame_id); "
                            "pass --reference-cam to keep one", hand.hand_id, result.frame_id,
                            result.frame_id)
            self._hand_seq[i] += 1
            timings = dict(result.timings_ms)
            timings["sync_wait_ms"] = (frame_set.emitted_ns - frame_set.opened_ns) / 1e6
            msgs.append(PoseMsg.from_pose_vector(
                # t_publish >= t_capture even when a camera's clock is ahead of ours (within the skew)
                result.pose, t_capture_ns=result.t_capture_ns,
                t_publish_ns=max(time.time_ns(), result.t_capture_ns),
                mode=self.mode.value, frame_id=result.frame_id, seq=self._hand_seq[i],
                status=result.status.value, cameras_used=result.cameras_used, hypotheses=result.hypotheses,
                log_score=float(result.log_score) if np.isfinite(result.log_score) else 0.0,
                timings_ms=timings, hand_id=hand.hand_id if self._tag_hands else None,
                side=hand.side if self._tag_hands else None))
        return msgs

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

    def housekeeping(self) -> None:
        """Fusion thread: stop waiting for silent token-less cameras; forget evicted ones."""
        now = time.monotonic()
        with self._lock:
            newly_stale = [c for c, t in self._heard.items() if c not in self._liveliness_seen
                           and c not in self._stale and now - t > DATA_TIMEOUT_S]
            self._stale.update(newly_stale)
            forget, self._forget = self._forget, []
        for c in newly_stale:
            self.sync.camera_down(c)
        for c in forget:
            self.sync.forget_camera(c)
            self.hands.forget_camera(c)

    def status_msg(self) -> StatusMsg:
        cams = self.cameras()
        with self._lock:
            alive, stale, tokens = set(self._alive), set(self._stale), set(self._liveliness_seen)
            names = sorted(set(self._heard) | set(cams))[: self.max_cameras]  # the table bounds it

        def state(c: str) -> str:  # docs/protocol.md, status
            word = "up" if c in alive else "down" if c in tokens else "stale" if c in stale else "sending"
            return word + ("" if c in cams else ",no_info")

        cam_state = {c: state(c) for c in names}
        counters = dict(self.counters)
        counters.update({f"sync_{k}": v for k, v in self.sync.counters().items()})
        for stream, drops in self.drops.items():
            counters.update({f"drop.{stream}.{k}": v for k, v in drops.counts().items()})
        detail: dict[str, float | int | str] = {"mode": self.mode.value, "max_cameras": self.max_cameras,
                                                "max_future_ms": self.max_future_ns / 1e6,
                                                "tolerance_ms": round(self.sync.tolerance_ns / 1e6, 3)}
        ref = self.tracker.reference_cam or self.sync.reference_cam
        if ref:
            detail["reference_cam"] = ref
        if self.sync.reference_cam is not None:
            detail["pairing_cam"] = self.sync.reference_cam
        with self._lock:
            phases, rates = self.monitor.phase_ms(), self.monitor.rate_fps()
            seq_offsets = self.monitor.seq_offsets()
        detail.update({f"phase_ms.{c}": round(v, 3) for c, v in sorted(phases.items())})
        detail.update({f"rate_fps.{c}": round(v, 4) for c, v in sorted(rates.items())})
        detail.update({f"seq_offset.{c}": v for c, v in sorted(seq_offsets.items())})
        detail["hands"] = len(self.hands)
        mh = self.hands
        for hand, tracker, hand_counters, last in zip(mh.hands, mh.trackers, mh.counters, mh.last_status,
                                                      strict=True):
            prefix = f"hand.{hand.hand_id}."  # docs/protocol.md, status: the per-hand section
            counters.update({prefix + k: v for k, v in hand_counters.items()})
            detail[prefix + "side"] = hand.side
            detail[prefix + "state"] = last.value if last is not None else "waiting"
            ref = tracker.reference_cam or self.sync.reference_cam
            if ref:
                detail[prefix + "reference_cam"] = ref
        return StatusMsg(time.time_ns(), "fusion", counters, cam_state, detail)

    def run_loop(self, pub_pose, pub_status) -> None:
        """`pub_pose`: one publisher, or a list of one per hand (in hand order)."""
        pubs = pub_pose if isinstance(pub_pose, list) else [pub_pose]
        status_due = 0.0
        while not self.stop_event.is_set():
            now_ns = time.monotonic_ns()
            ready = self.sync.poll(now_ns)
            if ready:
                self.counters["frame_sets"] += len(ready)
                self.counters["skipped_sets"] += len(ready) - 1  # latest frame set wins
                try:
                    msgs = self.process_all(ready[-1])
                except Exception:  # a bad frame set must not stop the service
                    self.counters["errors"] += 1
                    log.exception("fusion failed on the frame set at %d", ready[-1].t_capture_ns)
                    msgs = []
                for pub, msg in zip(pubs, msgs, strict=False):
                    pub.put(msg)
            if time.monotonic() >= status_due:
                self.housekeeping()
                pub_status.put(self.status_msg())
                status_due = time.monotonic() + self.status_period_s
            hint = self.sync.wait_hint_ns(time.monotonic_ns())
            timeout = 0.05 if hint is None else min(0.05, max(hint, 0) / 1e9)
            if not ready:
                with self._wake:
                    self._wake.wait(timeout)

    def run(self, session) -> int:
        rig = self.rig_name
        # The first hand on the bare key, each further hand on .../fusion/pose/<hand_id>.
        pub_pose = [declare_publisher(session, keys.fusion_pose(rig, None if i == 0 else h.hand_id))
                    for i, h in enumerate(self.hands.hands)]
        pub_status = declare_publisher(session, keys.fusion_status(rig))
        subs = [
            subscribe_messages(session, keys.cams_all(rig, "features"), self.on_features,
                               self.drops["features"], log, MsgType.FEATURES, self.max_future_ns,
                               admit=self.admit),
            subscribe_messages(session, keys.cams_all(rig, "info"), self.on_info, self.drops["info"], log,
                               MsgType.CAMERA_INFO, self.max_future_ns, admit=self.admit),
        ]
        subs.append(subscribe_alive(session, keys.alive_cams(rig), self.on_alive, history=True))
        log.info("fusion %s on rig %r, hands %s: waiting for cameras", self.mode.value, rig,
                 ", ".join(self.hands.ids))
        try:
            self.run_loop(pub_pose, pub_status)
        finally:
            for s in subs:
                s.undeclare()
            log.info("fusion stopped: %s drops=%s", self.counters,
                     {s: d.counts() for s, d in self.drops.items() if d.total})
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="fusion-service", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.TYPE2.value,
                   help="single: one camera; type1: extrinsics unknown, every hypothesis scored on every "
                        "camera; type2: extrinsics known, shared world root pose (default)")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig file; its intrinsics and extrinsics override the cameras' info messages")
    p.add_argument("--hand", action="append", default=None, metavar="FILE",
                   help="hand-model file, or `right` / `left` for the shipped hands, `both` for the two "
                        "(default: right); once per glove to track several hands (their hand_id and "
                        "palm-marker ids must differ): the first on .../fusion/pose, the others on "
                        ".../fusion/pose/<hand_id>")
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
    p.add_argument("--max-clock-skew-ms", type=non_negative_float, default=DEFAULT_MAX_FUTURE_NS / 1e6,
                   help="drop samples stamped more than this far ahead of this machine's clock as "
                        f"bad_time ({DEFAULT_MAX_FUTURE_NS / 1e6:g} ms); keep clocks in sync with NTP/PTP")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING (INFO)")
    add_zenoh_args(p)
    return p


@console_main("fusion-service")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        hands = load_hands(args.hand)
        prior = PosturePrior.load(args.prior) if args.prior else load_default_prior()
        rig_cameras = load_rig(args.rig).cameras if args.rig else {}
        zconf = zenoh_config_from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"fusion-service: error: {exc}", file=sys.stderr)
        return 2
    mode = Mode(args.mode)
    config = TrackerConfig(mode=mode, max_predict_s=args.max_predict_s, reference_cam=args.reference_cam)
    tracker = MultiHandTracker(hands, [Tracker(h, ObservationModel(h, prior=prior), config) for h in hands])
    auto = args.tolerance_ms is None
    tolerance_ms = DEFAULT_TOLERANCE_MS if auto else args.tolerance_ms
    sync = FrameSetSync(tolerance_ns=int(tolerance_ms * 1e6), deadline_ns=int(args.deadline_ms * 1e6),
                        reference_cam=args.reference_cam)
    try:
        service = FusionService(tracker, mode, args.rig_name, sync, rig_cameras, auto_tolerance=auto,
                                reference_cam=args.reference_cam,
                                max_future_ns=int(args.max_clock_skew_ms * 1e6))
    except ValueError as exc:
        print(f"fusion-service: error: --rig: {exc}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    off = {name: why for name, why in load_all().items() if why is not None}
    log.debug("compiled loops ready in %.1f s%s", time.perf_counter() - t0,
             f"; on numpy: {off}" if off else "")
    stop_on_signals(service.stop_event, log)
    with open_session(zconf) as session:
        return service.run(session)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["FusionService", "Status", "main", "observation_from_msg"]
