"""`gesture-service`: static postures and dynamic gestures from a rig's pose stream.

    gesture-service                          # the shipped gesture set, rig "default"
    gesture-service --gestures mine.json     # a set built by `handtrack-gesture train`

Subscribes to handtrack/<rig>/fusion/pose; publishes handtrack/<rig>/gesture/state (one per
pose: the posture, its confidence, the count it shows, flexion, pinch closeness) and
handtrack/<rig>/gesture/event (one per recognised gesture). It is a process of its own: the
pose stream never waits for it. The Zenoh callback only decodes and enqueues (the queue
holds 64 poses; when it is full the oldest is dropped and counted); the recogniser runs on
the service's thread.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from common import keys
from common.config import ConfigError
from common.hand_model import JOINT_DOF_NAMES, load_hand_model
from common.messages import GestureEventMsg, GestureStateMsg, MsgType, PoseMsg, TrackStatus
from common.transport import (
    DropCounter,
    add_zenoh_args,
    declare_publisher,
    open_session,
    subscribe_messages,
    zenoh_config_from_args,
)
from services.cli import ArgumentParser, console_main, log_level
from services.gesture.recogniser import GestureSet, Recogniser
from services.lifecycle import stop_on_signals

log = logging.getLogger("gesture-service")
QUEUE_POSES = 64  # 2 s at 30 fps: a longer stall is a fault; the oldest poses go first
SEQ_MEMORY = 512  # pose stamps remembered to name an event's first and last pose seq


def default_gesture_set_path() -> Path:
    return Path(__file__).resolve().parent / "data" / "gestures.json"


class GestureService:
    def __init__(self, recogniser: Recogniser, rig_name: str):
        self.recogniser = recogniser
        self.rig_name = rig_name
        self.queue: deque[PoseMsg] = deque()
        self.drops = DropCounter()
        self.counters = {"poses": 0, "states": 0, "events": 0, "queue_overflow": 0, "reordered": 0,
                         "errors": 0}
        self.stop_event = threading.Event()
        self._wake = threading.Condition()
        self._seq_by_t: dict[int, int] = {}
        self._seq_order: deque[int] = deque()
        self._last_t = -1
        self._event_seq = 0

    def on_pose(self, _key: str, msg: PoseMsg) -> None:
        with self._wake:
            if len(self.queue) >= QUEUE_POSES:
                self.queue.popleft()
                self.counters["queue_overflow"] += 1
            self.queue.append(msg)
            self._wake.notify()

    def process(self, msg: PoseMsg) -> tuple[GestureStateMsg | None, list[GestureEventMsg]]:
        """One pose message -> its state message and any events (the pure part of the service)."""
        self.counters["poses"] += 1
        if msg.t_capture_ns <= self._last_t:
            self.counters["reordered"] += 1  # an older pose than the last one: no motion information
            return None, []
        self._last_t = msg.t_capture_ns
        self._seq_by_t[msg.t_capture_ns] = msg.seq
        self._seq_order.append(msg.t_capture_ns)
        while len(self._seq_order) > SEQ_MEMORY:
            self._seq_by_t.pop(self._seq_order.popleft(), None)
        tracked = msg.status != TrackStatus.LOST
        # The recogniser uses the root position and the finger angles, not the root rotation.
        pose = np.zeros(26)
        pose[:3] = msg.root_position_m
        pose[6:] = [msg.joints_rad[k] for k in JOINT_DOF_NAMES]
        state, events = self.recogniser.step(msg.t_capture_ns, pose, tracked)
        feats = self.recogniser.last_features
        now = max(time.time_ns(), msg.t_capture_ns)
        smsg = GestureStateMsg(msg.t_capture_ns, now, msg.seq, state.name, state.confidence, state.count,
                               tuple(float(v) for v in feats[0]), float(feats[1]), self.recogniser.moving)
        out = []
        for e in events:
            self._event_seq += 1
            out.append(GestureEventMsg(msg.t_capture_ns, now, self._event_seq, e.name, e.t_start_ns,
                                       e.t_end_ns,
                                       e.confidence, e.distance, e.n_poses,
                                       self._seq_by_t.get(e.t_start_ns, msg.seq),
                                       max(self._seq_by_t.get(e.t_end_ns, msg.seq),
                                           self._seq_by_t.get(e.t_start_ns, msg.seq))))
            log.info("gesture %s (confidence %.2f, %d poses)", e.name, e.confidence, e.n_poses)
        self.counters["states"] += 1
        self.counters["events"] += len(out)
        return smsg, out

    def run_loop(self, pub_state, pub_event) -> None:
        while not self.stop_event.is_set():
            with self._wake:
                if not self.queue:
                    self._wake.wait(0.05)
                batch = list(self.queue)
                self.queue.clear()
            for msg in batch:
                try:
                    smsg, events = self.process(msg)
                except Exception:  # one bad pose must not stop the service
                    self.counters["errors"] += 1
                    log.exception("recogniser failed on the pose at %d", msg.t_capture_ns)
                    continue
                for e in events:
                    pub_event.put(e)
                if smsg is not None:
                    pub_state.put(smsg)

    def run(self, session) -> int:
        rig = self.rig_name
        pub_state = declare_publisher(session, keys.gesture_state(rig))
        pub_event = declare_publisher(session, keys.gesture_event(rig))
        sub = subscribe_messages(session, keys.fusion_pose(rig), self.on_pose, self.drops, log, MsgType.POSE)
        log.info("gesture service on rig %r: %d gestures (%s)", rig, len(self.recogniser.gestures.names),
                 ", ".join(self.recogniser.gestures.names))
        try:
            self.run_loop(pub_state, pub_event)
        finally:
            sub.undeclare()
            log.info("gesture service stopped: %s recogniser=%s drops=%s", self.counters,
                     self.recogniser.counters, self.drops.counts())
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="gesture-service", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--gestures", type=Path, default=None,
                   help="gesture set JSON (`handtrack-gesture train`; default: the shipped set of "
                        "13 gestures trained on the simulated glove)")
    p.add_argument("--hand", type=Path, default=None,
                   help="hand-model file (default: the shipped adult hand)")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING (INFO)")
    add_zenoh_args(p)
    return p


@console_main("gesture-service")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        hand = load_hand_model(args.hand)
        gestures = GestureSet.load(args.gestures or default_gesture_set_path())
        zconf = zenoh_config_from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"gesture-service: error: {exc}", file=sys.stderr)
        return 2
    service = GestureService(Recogniser(hand, gestures), args.rig_name)
    stop_on_signals(service.stop_event, log)
    with open_session(zconf) as session:
        return service.run(session)


if __name__ == "__main__":
    raise SystemExit(main())
