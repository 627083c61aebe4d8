"""Frame-set synchronisation across cameras on `t_capture_ns`, with a tolerance and a deadline.

Pure logic: no I/O, no zenoh, no clock reads. Every method that depends on time takes
`now_ns` explicitly, so the behaviour is a function of the call sequence and can be
tested on plain sequences. Thread-safe: one lock guards all state (the fusion service
calls `add` from Zenoh callback threads and `poll` from its math thread).

Two clocks, never mixed:
- `t_capture_ns` (from the message): when the camera exposed the frame, wall clock, UTC.
  Only used to group items and to order frame sets.
- `now_ns` (from the caller): when the item arrived / when we poll, on any monotonic
  clock of the consumer (use `time.monotonic_ns()`). Only used for deadlines, so clock
  offsets between cameras and the fusion machine do not move deadlines.

Grouping (`add`):
- A pending frame set has a reference time: the `t_capture_ns` of its first item (fixed;
  later items do not move it). An item joins the pending set whose reference time is
  nearest to its `t_capture_ns` and within `tolerance_ns` (|t - ref| <= tolerance_ns;
  ties go to the earlier set); otherwise it opens a new set, with `opened_ns` = the
  `now_ns` of that `add`. Reference times of pending sets are therefore more than
  `tolerance_ns` apart.
- A second item from the same camera for the same set replaces the first (the newest
  data wins) and is counted as `duplicate`.
- Late items are dropped and counted as `late`: an item is late if its `t_capture_ns` is
  not newer than the newest frame set already given up on (emitted, or dropped by
  overflow), or if that set is the nearest one within tolerance. A set is never
  reopened once emitted or dropped, so emission stays strictly increasing in time.
- Items from any camera are accepted, also from cameras not (yet) expected: a camera
  may publish before its liveliness token is seen, and a replayed recording may carry
  no liveliness at all. An item from a camera that was never declared makes it
  expected (learned from data). An item from a camera explicitly declared down
  (`camera_down`, or left out of `set_cameras`) is filed into its set but does NOT make
  the camera expected again: a dead camera's last in-flight frames must not resurrect
  it (only `camera_up`/`set_cameras` does), or every later set would wait the deadline.

Expected cameras (`set_cameras`, `camera_up`, `camera_down`), from liveliness:
- Only expected cameras are waited for; a down camera is not. The expected set is
  evaluated at `poll` time, so `camera_down` lets pending sets that only lack that
  camera complete at once, and `camera_up` makes pending sets wait for it again (up to
  their deadline).
- `set_cameras(ids)` makes exactly `ids` expected; previously known cameras not listed
  are marked down.

Emission (`poll`):
- A pending set is ready when it is complete (every expected camera present) or
  expired (`now_ns - opened_ns >= deadline_ns`). An expired set is emitted with the
  cameras it has; `missing` lists the expected cameras it lacks.
- Latest frame set wins: when a set is ready, every older pending set that is not ready
  is dropped (`superseded`); older sets that are ready are emitted too. Sets are
  returned in strictly increasing `t_capture_ns`, and never out of order across polls.
  Pending sets newer than the newest ready one stay pending.
- `complete` and `missing` are against the expected set at emission time. Items from
  non-expected cameras are included in `items` but are never `missing`.

Bounds: at most `max_pending` pending sets; opening one more drops the oldest (by
reference time; that may be the new one if it is the oldest), counted as `overflow`.

`wait_hint_ns(now_ns)`: how long until the next `poll` can return something without a
new `add`: 0 if a pending set is ready now, else the time to the earliest deadline;
None if nothing is pending. A new `add` may make a set complete sooner, so the waiter
should also be woken on `add`.

Reference camera (`reference_cam`, optional): free-running cameras are paired with the
reference camera's frames. When the reference camera's item joins a set, the set's reference
time becomes that item's `t_capture_ns` (a set opened by another camera's item gets a
provisional reference time until then: the predicted stamp of the reference frame nearest to
that item, from the reference camera's last stamp and measured period), so emitted sets
carry the reference camera's stamp, and with `tolerance_ns` = half a frame period every
other camera's frame joins the set of the reference frame nearest to it. Each item joins at most one set.

`set_tolerance_ns(ns)` changes the tolerance for later items (the fusion service derives it
from the measured frame period).

`reset()` forgets pending sets and the late horizon (keeps cameras and counters): use it
when the capture timeline restarts (a replay loops back), or every item would be late.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

COUNTER_NAMES = ("emitted_complete", "emitted_partial", "late", "duplicate", "superseded", "overflow")


@dataclass(frozen=True)
class FrameSet:
    """One synchronised set of items, at most one per camera."""

    t_capture_ns: int  # reference time: t_capture_ns of the set's first item
    items: dict[str, object]  # cam_id -> item
    t_capture_ns_by_cam: dict[str, int]  # cam_id -> that item's own t_capture_ns
    missing: tuple[str, ...]  # expected cameras without an item, sorted
    complete: bool  # every expected camera present at emission
    opened_ns: int  # now_ns of the add that opened the set
    emitted_ns: int  # now_ns of the poll that emitted it

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras this set has an item from, sorted (what fusion used)."""
        return tuple(sorted(self.items))


@dataclass
class _Pending:
    t_ref_ns: int
    opened_ns: int
    items: dict[str, object] = field(default_factory=dict)
    t_by_cam: dict[str, int] = field(default_factory=dict)


class FrameSetSync:
    """Groups per-camera items into frame sets; see the module docstring for semantics."""

    def __init__(self, tolerance_ns: int, deadline_ns: int, max_pending: int = 8,
                 reference_cam: str | None = None):
        if int(tolerance_ns) < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        if int(deadline_ns) < 0:
            raise ValueError(f"deadline_ns must be >= 0, got {deadline_ns}")
        if int(max_pending) < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.tolerance_ns = int(tolerance_ns)
        self.deadline_ns = int(deadline_ns)
        self.max_pending = int(max_pending)
        self.reference_cam = reference_cam
        self._ref_last_ns: int | None = None  # newest reference-camera stamp
        self._ref_period_ns: float | None = None  # its measured frame period
        self._lock = threading.Lock()
        self._expected: set[str] = set()
        self._down: set[str] = set()  # declared down: items do not make them expected
        self._pending: list[_Pending] = []  # sorted by t_ref_ns
        self._refs: list[int] = []  # t_ref_ns of _pending, for bisect
        self._horizon_ns: int | None = None  # newest set emitted or dropped by overflow
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)

    def set_tolerance_ns(self, tolerance_ns: int) -> None:
        if int(tolerance_ns) < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        with self._lock:
            self.tolerance_ns = int(tolerance_ns)

    def set_reference_cam(self, cam_id: str | None) -> None:
        with self._lock:
            self.reference_cam = cam_id

    # --- expected cameras -------------------------------------------------------------

    def set_cameras(self, cam_ids: Iterable[str]) -> None:
        """Expect exactly `cam_ids`; previously known cameras not listed become down."""
        ids = {str(c) for c in cam_ids}
        with self._lock:
            self._down = (self._down | self._expected) - ids
            self._expected = ids

    def camera_up(self, cam_id: str) -> None:
        with self._lock:
            self._expected.add(cam_id)
            self._down.discard(cam_id)

    def camera_down(self, cam_id: str) -> None:
        with self._lock:
            self._expected.discard(cam_id)
            self._down.add(cam_id)

    def forget_camera(self, cam_id: str) -> None:
        """Forget `cam_id` entirely (neither expected nor down): bounds the camera sets when a
        consumer evicts a camera from its table. A later item makes it expected again."""
        with self._lock:
            self._expected.discard(cam_id)
            self._down.discard(cam_id)

    def expected_cameras(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._expected)

    # --- input ------------------------------------------------------------------------

    def add(self, cam_id: str, t_capture_ns: int, item: object, now_ns: int) -> None:
        """File `item` (camera `cam_id`, exposed at `t_capture_ns`) arriving at `now_ns`."""
        t = int(t_capture_ns)
        now = int(now_ns)
        with self._lock:
            if cam_id not in self._expected and cam_id not in self._down:
                self._expected.add(cam_id)  # learned from data (liveliness not seen yet)
            horizon = self._horizon_ns
            if horizon is not None and t <= horizon:
                self._counters["late"] += 1
                return
            target = self._nearest(t)
            if horizon is not None and t - horizon <= self.tolerance_ns:
                # Within tolerance of a set already given up on: late unless a pending set is
                # strictly nearer (ties go to the earlier set, i.e. the given-up one).
                if target is None or abs(t - target.t_ref_ns) >= t - horizon:
                    self._counters["late"] += 1
                    return
            if target is None:
                target = _Pending(t_ref_ns=self._snap(cam_id, t), opened_ns=now)
                i = bisect.bisect_left(self._refs, target.t_ref_ns)
                self._refs.insert(i, target.t_ref_ns)
                self._pending.insert(i, target)
                if len(self._pending) > self.max_pending:
                    dropped = self._pending.pop(0)
                    self._refs.pop(0)
                    self._counters["overflow"] += 1
                    self._horizon_ns = dropped.t_ref_ns  # pending refs are all > horizon
                    if dropped is target:
                        return
            elif cam_id in target.items:
                self._counters["duplicate"] += 1
                if (self.reference_cam is not None and cam_id != self.reference_cam
                        and abs(t - target.t_ref_ns) >= abs(target.t_by_cam[cam_id] - target.t_ref_ns)):
                    return  # free-running: the frame nearer the reference frame stays
            target.items[cam_id] = item
            target.t_by_cam[cam_id] = t
            if cam_id == self.reference_cam:
                self._observe_ref(t)
                if target.t_ref_ns != t:
                    self._move_ref(target, t)

    def _observe_ref(self, t: int) -> None:
        """The reference camera's frame period (EMA of its stamp steps, a lost frame counting
        as several steps), to place sets its frames will anchor."""
        last = self._ref_last_ns
        self._ref_last_ns = t if last is None else max(last, t)
        if last is None or t <= last:
            return
        d = t - last
        est = self._ref_period_ns
        if est is None:
            self._ref_period_ns = float(d)
            return
        n = max(1, round(d / est))
        if n <= 4:
            self._ref_period_ns = 0.9 * est + 0.1 * d / n

    def _snap(self, cam_id: str, t: int) -> int:
        """Where a set opened by another camera's frame goes: at the predicted stamp of the
        reference frame nearest to it, so every camera's frame for that reference frame joins
        the same set before the reference frame arrives (and the set is re-anchored on it)."""
        if self.reference_cam is None or cam_id == self.reference_cam or self._ref_period_ns is None:
            return t
        period, last = self._ref_period_ns, self._ref_last_ns
        n = round((t - last) / period)
        if abs(n) > 30:  # a stale estimate (the reference camera stopped): no prediction
            return t
        snapped = int(last + n * period)
        return snapped if abs(snapped - t) <= self.tolerance_ns else t

    def _move_ref(self, p: _Pending, t: int) -> None:
        """Re-anchor a pending set on its reference camera's stamp (kept sorted)."""
        i = self._pending.index(p)
        del self._pending[i], self._refs[i]
        p.t_ref_ns = t
        j = bisect.bisect_left(self._refs, t)
        self._refs.insert(j, t)
        self._pending.insert(j, p)

    def _nearest(self, t: int) -> _Pending | None:
        """Pending set nearest to t within tolerance (ties to the earlier), or None."""
        i = bisect.bisect_left(self._refs, t)
        best: _Pending | None = None
        best_d = self.tolerance_ns + 1
        # Refs are > tolerance apart (re-anchored ones nearly so): the neighbours can match.
        for j in (i - 2, i - 1, i, i + 1):
            if 0 <= j < len(self._refs):
                d = abs(t - self._refs[j])
                if d < best_d:
                    best, best_d = self._pending[j], d
        return best

    # --- output -----------------------------------------------------------------------

    def _is_complete(self, p: _Pending) -> bool:
        return self._expected.issubset(p.items)

    def _is_ready(self, p: _Pending, now: int) -> bool:
        return self._is_complete(p) or now - p.opened_ns >= self.deadline_ns

    def poll(self, now_ns: int) -> list[FrameSet]:
        """The frame sets ready at `now_ns`, in increasing t_capture_ns (see module doc)."""
        now = int(now_ns)
        with self._lock:
            ready = [self._is_ready(p, now) for p in self._pending]
            if not any(ready):
                return []
            k = len(ready) - 1 - ready[::-1].index(True)  # newest ready set
            out: list[FrameSet] = []
            for p, r in zip(self._pending[: k + 1], ready[: k + 1], strict=True):
                if not r:
                    self._counters["superseded"] += 1
                    continue
                missing = tuple(sorted(self._expected - p.items.keys()))
                complete = not missing
                self._counters["emitted_complete" if complete else "emitted_partial"] += 1
                out.append(
                    FrameSet(
                        t_capture_ns=p.t_ref_ns,
                        items=dict(p.items),
                        t_capture_ns_by_cam=dict(p.t_by_cam),
                        missing=missing,
                        complete=complete,
                        opened_ns=p.opened_ns,
                        emitted_ns=now,
                    )
                )
            newest = self._pending[k].t_ref_ns
            self._horizon_ns = newest if self._horizon_ns is None else max(self._horizon_ns, newest)
            del self._pending[: k + 1]
            del self._refs[: k + 1]
            return out

    def wait_hint_ns(self, now_ns: int) -> int | None:
        """ns until a poll can return a set without new input (0 = now); None if none pending."""
        now = int(now_ns)
        with self._lock:
            if not self._pending:
                return None
            if any(self._is_complete(p) for p in self._pending):
                return 0
            return max(0, min(p.opened_ns for p in self._pending) + self.deadline_ns - now)

    # --- bookkeeping ------------------------------------------------------------------

    def pending_count(self) -> int:
        with self._lock:
            return len(self._pending)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def reset(self) -> None:
        """Forget pending sets and the late horizon; cameras and counters are kept."""
        with self._lock:
            self._pending.clear()
            self._refs.clear()
            self._horizon_ns = None


class PairingMonitor:
    """What free-running cameras are doing, from the frame sets fusion forms (pure, no clock).

    `observe(cam, seq, t_capture_ns)` every frame: the measured frame period and rate of each
    camera from its (seq, stamp) history (seq counts skipped and lost frames, so gaps do not
    bias the rate). `observe_set(frame_set_stamps, seqs, ref_cam)` every set with several
    cameras: each camera's phase offset to the reference camera (median of t_cam - t_ref over
    the last `window` sets) and the seq offset of paired frames. A seq offset that stays the
    same over the whole window and is at least `min_seq_offset` frames is what two files that
    start at different moments give (issue 13: frame N of cam1 always with N+26 of cam0);
    `constant_seq_offsets()` returns them.
    """

    def __init__(self, window: int = 60, min_seq_offset: int = 2):
        self.window, self.min_seq_offset = int(window), int(min_seq_offset)
        self._frames: dict[str, list[tuple[int, int]]] = {}  # cam -> [(seq, t_ns)]
        self._phase: dict[str, list[int]] = {}  # cam -> [t_cam - t_ref]
        self._seq_off: dict[str, list[int]] = {}  # cam -> [seq_cam - seq_ref]

    def observe(self, cam_id: str, seq: int, t_capture_ns: int) -> None:
        hist = self._frames.setdefault(cam_id, [])
        if hist and (seq <= hist[-1][0] or t_capture_ns <= hist[-1][1]):
            hist.clear()  # a restarted camera or a looped file: a new timeline
        hist.append((int(seq), int(t_capture_ns)))
        del hist[:-10 * self.window]

    def observe_set(self, t_by_cam: dict[str, int], seq_by_cam: dict[str, int], ref_cam: str) -> None:
        if ref_cam not in t_by_cam:
            return
        for cam_id, t in t_by_cam.items():
            if cam_id == ref_cam:
                continue
            ph = self._phase.setdefault(cam_id, [])
            ph.append(int(t) - int(t_by_cam[ref_cam]))
            del ph[:-self.window]
            if cam_id in seq_by_cam and ref_cam in seq_by_cam:
                so = self._seq_off.setdefault(cam_id, [])
                so.append(int(seq_by_cam[cam_id]) - int(seq_by_cam[ref_cam]))
                del so[:-self.window]

    def frame_period_ns(self, cam_id: str) -> float | None:
        """Measured frame period (ns) of a camera: stamps over seq, None below 3 frames."""
        hist = self._frames.get(cam_id, [])
        if len(hist) < 3:
            return None
        (s0, t0), (s1, t1) = hist[0], hist[-1]
        return (t1 - t0) / (s1 - s0)

    def rate_fps(self) -> dict[str, float]:
        out = {}
        for cam_id in self._frames:
            period = self.frame_period_ns(cam_id)
            if period:
                out[cam_id] = 1e9 / period
        return out

    def phase_ms(self) -> dict[str, float]:
        return {c: float(np.median(v)) / 1e6 for c, v in self._phase.items() if v}

    def seq_offsets(self) -> dict[str, int]:
        """The latest seq offset (seq_cam - seq_ref) of each camera's paired frames."""
        return {c: v[-1] for c, v in self._seq_off.items() if v}

    def constant_seq_offsets(self) -> dict[str, int]:
        """Cameras whose paired frames were the same >= min_seq_offset frames apart over a
        full window of sets."""
        return {c: v[-1] for c, v in self._seq_off.items()
                if len(v) >= self.window and len(set(v)) == 1 and abs(v[-1]) >= self.min_seq_offset}

    def forget(self) -> None:
        self._frames.clear()
        self._phase.clear()
        self._seq_off.clear()
