"""`gesture-service`: static postures and dynamic gestures from a rig's pose stream.

    gesture-service                          # the shipped gesture set, rig "default"
    gesture-service --gestures mine.json     # a set built by `handtrack-gesture train`

Subscribes to handtrack/<rig>/fusion/pose/** (every hand); publishes
handtrack/<rig>/gesture/state (one per pose: the posture, its confidence, the count it shows,
flexion, pinch closeness) and handtrack/<rig>/gesture/event (one per recognised gesture) for
the rig's first hand (the bare pose key), and .../gesture/state/<hand_id> and
.../gesture/event/<hand_id> for each further hand, one recogniser per hand. It is a process
of its own: the pose stream never waits for it. The Zenoh callback only decodes and enqueues
(the queue holds 128 poses; when it is full the oldest is dropped and counted); the
recogniser runs on the service's thread.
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
QUEUE_POSES = 128  # 2 s of two hands at 30 fps: a longer stall is a fault; the oldest poses go first
SEQ_MEMORY = 512  # pose stamps remembered to name an event's first and last pose seq
MAX_HANDS = 8  # recogniser states kept; poses of further hand ids are dropped and counted


def default_gesture_set_path() -> Path:
    return Path(__file__).resolve().parent / "data" / "gestures.json"


class _Hand:
    """One hand's recogniser and bookkeeping (the service keeps one per pose key)."""

    def __init__(self, recogniser: Recogniser):
        self.recogniser = recogniser
        self.seq_by_t: dict[int, int] = {}
        self.seq_order: deque[int] = deque()
        self.last_t = -1
        self.event_seq = 0
        self.hand_id: str | None = None  # from the key chunk, else the messages' hand_id


class GestureService:
    """The pose of every hand in (`fusion/pose/**`), one recogniser per hand, each hand's
    state and events out on that hand's keys: the bare key's hand (the rig's first or only
    hand) on the bare gesture keys, a further hand `<hand_id>` on `gesture/state/<hand_id>`
    and `gesture/event/<hand_id>` (docs/protocol.md, Hands).

    Trajectories are matched in the world (gesture) frame, never in the hand's own frame, so a
    gesture means the same world direction for either hand: a left hand's `swipe_left` moves
    towards -x as a right hand's does, nothing is mirrored. The finger features need no
    mirroring either: a left hand's joint angles are the mirrored posture of the same angles
    on a right hand, with the same flexion and the same thumb-index distance."""

    def __init__(self, recogniser: Recogniser, rig_name: str):
        self.recogniser = recogniser  # the first hand's; further hands get a copy of its setup
        self.rig_name = rig_name
        self.queue: deque[tuple[str | None, PoseMsg]] = deque()
        self.drops = DropCounter()
        self.counters = {"poses": 0, "states": 0, "events": 0, "queue_overflow": 0, "reordered": 0,
                         "errors": 0, "too_many_hands": 0}
        self.stop_event = threading.Event()
        self._wake = threading.Condition()
        self.hands: dict[str | None, _Hand] = {None: _Hand(recogniser)}
        self._joint_names = list(JOINT_DOF_NAMES)

    def _hand(self, key_hand_id: str | None) -> _Hand | None:
        h = self.hands.get(key_hand_id)
        if h is None:
            if len(self.hands) >= MAX_HANDS:
                self.counters["too_many_hands"] += 1
                return None
            r = self.recogniser
            h = self.hands[key_hand_id] = _Hand(Recogniser(r.hand, r.gestures, r.config, r._R))
            h.hand_id = key_hand_id
            log.info("gesture service: new hand %r", key_hand_id)
        return h

    def on_pose(self, key: str, msg: PoseMsg) -> None:
        try:
            hand_id = keys.parse_stream_key(key).hand_id
        except ValueError:  # subscribe_messages has parsed it already; a direct caller may not have
            hand_id = None
        with self._wake:
            if len(self.queue) >= QUEUE_POSES:
                self.queue.popleft()
                self.counters["queue_overflow"] += 1
            self.queue.append((hand_id, msg))
            self._wake.notify()

    def process(self, msg: PoseMsg, key_hand_id: str | None = None
                ) -> tuple[GestureStateMsg | None, list[GestureEventMsg]]:
        """One pose message of the hand on key `key_hand_id` (None: the bare key) -> its state
        message and any events (the pure part of the service)."""
        self.counters["poses"] += 1
        h = self._hand(key_hand_id)
        if h is None:
            return None, []
        if msg.t_capture_ns <= h.last_t:
            self.counters["reordered"] += 1  # an older pose than the last one: no motion information
            return None, []
        h.last_t = msg.t_capture_ns
        if key_hand_id is None:
            h.hand_id = msg.hand_id  # the first hand: its id if the producer says it
        h.seq_by_t[msg.t_capture_ns] = msg.seq
        h.seq_order.append(msg.t_capture_ns)
        if len(h.seq_order) > SEQ_MEMORY:
            h.seq_by_t.pop(h.seq_order.popleft(), None)
        tracked = msg.status != TrackStatus.LOST
        # The recogniser uses the root position and the finger angles, not the root rotation.
        pose = np.zeros(26)
        pose[:3] = msg.root_position_m
        j = msg.joints_rad
        pose[6:] = [j[k] for k in self._joint_names]
        rec = h.recogniser
        state, events = rec.step(msg.t_capture_ns, pose, tracked)
        flex, close = rec.last_features
        now = max(time.time_ns(), msg.t_capture_ns)
        smsg = GestureStateMsg(msg.t_capture_ns, now, msg.seq, state.name, state.confidence, state.count,
                               tuple(flex), float(close), rec.moving, h.hand_id)
        out = []
        for e in events:
            h.event_seq += 1
            first = h.seq_by_t.get(e.t_start_ns, msg.seq)
            out.append(GestureEventMsg(msg.t_capture_ns, now, h.event_seq, e.name, e.t_start_ns, e.t_end_ns,
                                       e.confidence, e.distance, e.n_poses, first,
                                       max(h.seq_by_t.get(e.t_end_ns, msg.seq), first), h.hand_id))
            log.info("gesture %s (confidence %.2f, %d poses%s)", e.name, e.confidence, e.n_poses,
                     "" if h.hand_id is None else f", hand {h.hand_id}")
        self.counters["states"] += 1
        self.counters["events"] += len(out)
        return smsg, out

    def run_loop(self, publishers) -> None:
        """`publishers(key_hand_id)` -> (state publisher, event publisher) of that hand."""
        last_log, logged_drops = time.monotonic(), 0
        while not self.stop_event.is_set():
            with self._wake:
                if not self.queue:
                    self._wake.wait(0.05)
                batch = list(self.queue)
                self.queue.clear()
            for hand_id, msg in batch:
                try:
                    smsg, events = self.process(msg, hand_id)
                except Exception:  # one bad pose must not stop the service
                    self.counters["errors"] += 1
                    log.exception("recogniser failed on the pose at %d", msg.t_capture_ns)
                    continue
                if smsg is None:
                    continue
                pub_state, pub_event = publishers(hand_id)
                for e in events:
                    pub_event.put(e)
                pub_state.put(smsg)
            if time.monotonic() - last_log > 10.0 and self.counters["queue_overflow"] > logged_drops:
                log.warning("gesture service behind the pose stream: %d poses dropped so far",
                            self.counters["queue_overflow"])
                last_log, logged_drops = time.monotonic(), self.counters["queue_overflow"]

    def run(self, session) -> int:
        rig = self.rig_name
        pubs: dict[str | None, tuple] = {}

        def publishers(hand_id):
            if hand_id not in pubs:
                pubs[hand_id] = (declare_publisher(session, keys.gesture_state(rig, hand_id)),
                                 declare_publisher(session, keys.gesture_event(rig, hand_id)))
            return pubs[hand_id]

        publishers(None)
        # the bare key and every further hand's key
        sub = subscribe_messages(session, keys.fusion_pose_all(rig), self.on_pose, self.drops, log,
                                 MsgType.POSE)
        log.info("gesture service on rig %r: %d gestures (%s)", rig, len(self.recogniser.gestures.names),
                 ", ".join(self.recogniser.gestures.names))
        try:
            self.run_loop(publishers)
        finally:
            sub.undeclare()
            log.info("gesture service stopped: %s hands=%s recogniser=%s drops=%s", self.counters,
                     list(self.hands), {str(k): h.recogniser.counters for k, h in self.hands.items()},
                     self.drops.counts())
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
