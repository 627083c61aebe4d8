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

`reset()` forgets pending sets and the late horizon (keeps cameras and counters): use it
when the capture timeline restarts (a replay loops back), or every item would be late.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field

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

    def __init__(self, tolerance_ns: int, deadline_ns: int, max_pending: int = 8):
        if int(tolerance_ns) < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        if int(deadline_ns) < 0:
            raise ValueError(f"deadline_ns must be >= 0, got {deadline_ns}")
        if int(max_pending) < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.tolerance_ns = int(tolerance_ns)
        self.deadline_ns = int(deadline_ns)
        self.max_pending = int(max_pending)
        self._lock = threading.Lock()
        self._expected: set[str] = set()
        self._down: set[str] = set()  # declared down: items do not make them expected
        self._pending: list[_Pending] = []  # sorted by t_ref_ns
        self._refs: list[int] = []  # t_ref_ns of _pending, for bisect
        self._horizon_ns: int | None = None  # newest set emitted or dropped by overflow
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)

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
                target = _Pending(t_ref_ns=t, opened_ns=now)
                i = bisect.bisect_left(self._refs, t)
                self._refs.insert(i, t)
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
            target.items[cam_id] = item
            target.t_by_cam[cam_id] = t

    def _nearest(self, t: int) -> _Pending | None:
        """Pending set nearest to t within tolerance (ties to the earlier), or None."""
        i = bisect.bisect_left(self._refs, t)
        best: _Pending | None = None
        best_d = self.tolerance_ns + 1
        for j in (i - 1, i):  # refs are > tolerance apart: only the neighbours can match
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
