"""FrameSetSync on explicit call sequences: grouping, deadlines, liveliness, drops, order."""

from __future__ import annotations

import itertools
import random
import sys
import threading

import pytest

from common.sync import COUNTER_NAMES, FrameSet, FrameSetSync

MS = 1_000_000
TOL = 5 * MS
DEADLINE = 50 * MS


def make(cams=("cam0", "cam1"), tol=TOL, deadline=DEADLINE, max_pending=8) -> FrameSetSync:
    s = FrameSetSync(tolerance_ns=tol, deadline_ns=deadline, max_pending=max_pending)
    if cams is not None:
        s.set_cameras(cams)
    return s


def test_equal_stamps_give_one_complete_set_immediately():
    s = make()
    s.add("cam0", 100 * MS, "a0", now_ns=0)
    assert s.poll(0) == []  # cam1 still expected, deadline far
    s.add("cam1", 100 * MS, "a1", now_ns=1)
    out = s.poll(1)
    assert len(out) == 1
    fs = out[0]
    assert isinstance(fs, FrameSet)
    assert fs.complete and fs.missing == ()
    assert fs.items == {"cam0": "a0", "cam1": "a1"}
    assert fs.t_capture_ns == 100 * MS
    assert fs.t_capture_ns_by_cam == {"cam0": 100 * MS, "cam1": 100 * MS}
    assert (fs.opened_ns, fs.emitted_ns) == (0, 1)
    assert fs.cameras == ("cam0", "cam1")
    assert s.poll(2) == []
    c = s.counters()
    assert set(c) == set(COUNTER_NAMES)
    assert c["emitted_complete"] == 1 and c["emitted_partial"] == 0
    assert s.pending_count() == 0


def test_jitter_within_tolerance_groups_and_reference_is_first_item():
    s = make()
    s.add("cam1", 104 * MS, "b", now_ns=0)
    s.add("cam0", 100 * MS, "a", now_ns=0)  # 4 ms earlier than the reference: still grouped
    (fs,) = s.poll(0)
    assert fs.complete
    assert fs.t_capture_ns == 104 * MS
    assert fs.t_capture_ns_by_cam == {"cam0": 100 * MS, "cam1": 104 * MS}


def test_tolerance_boundary_is_inclusive():
    s = make()
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.add("cam1", 100 * MS + TOL, "b", now_ns=0)
    (fs,) = s.poll(0)
    assert fs.complete


def test_jitter_beyond_tolerance_splits():
    s = make()
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.add("cam1", 100 * MS + TOL + 1, "b", now_ns=0)
    assert s.pending_count() == 2
    assert s.poll(DEADLINE - 1) == []  # neither set is complete nor expired
    out = s.poll(DEADLINE)
    assert [f.t_capture_ns for f in out] == [100 * MS, 100 * MS + TOL + 1]
    assert [f.missing for f in out] == [("cam1",), ("cam0",)]
    assert not any(f.complete for f in out)
    assert s.counters()["emitted_partial"] == 2


def test_item_joins_nearest_pending_set():
    s = make(cams=("cam0", "cam1", "cam2"))
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.add("cam0", 108 * MS, "b", now_ns=0)  # > TOL apart: second set
    s.add("cam1", 105 * MS, "c", now_ns=0)  # within TOL of both, nearer to 108
    s.add("cam2", 104 * MS, "d", now_ns=0)  # within TOL of both, exactly in the middle: earlier
    out = s.poll(DEADLINE)
    assert [sorted(f.items) for f in out] == [["cam0", "cam2"], ["cam0", "cam1"]]


def test_dead_camera_sets_emitted_exactly_at_deadline():
    s = make()
    period = 33 * MS
    emitted: list[FrameSet] = []
    frames = 10
    for now in range(0, frames * period + DEADLINE + 1, MS):  # poll every millisecond
        if now % period == 0 and now // period < frames:
            s.add("cam0", 1_000 * MS + now, now, now_ns=now)  # capture stamp on a different clock
        emitted += s.poll(now)
    assert len(emitted) == frames
    for fs in emitted:
        assert fs.missing == ("cam1",) and not fs.complete
        assert set(fs.items) == {"cam0"}
        assert fs.emitted_ns - fs.opened_ns == DEADLINE
    c = s.counters()
    assert c["emitted_partial"] == frames and c["emitted_complete"] == 0 and c["superseded"] == 0


def test_camera_down_completes_pending_set_at_once():
    s = make()
    s.add("cam0", 100 * MS, "a", now_ns=0)
    assert s.poll(1) == []
    s.camera_down("cam1")
    (fs,) = s.poll(2)
    assert fs.complete and fs.missing == () and fs.emitted_ns == 2
    # later sets complete on cam0 alone, without waiting
    s.add("cam0", 133 * MS, "b", now_ns=3)
    (fs,) = s.poll(3)
    assert fs.complete and fs.items == {"cam0": "b"}


def test_down_camera_items_accepted_but_do_not_resurrect_it():
    s = make()
    s.camera_down("cam1")
    s.add("cam1", 100 * MS, "straggler", now_ns=0)
    assert s.expected_cameras() == frozenset({"cam0"})
    s.add("cam0", 101 * MS, "a", now_ns=0)
    (fs,) = s.poll(0)
    assert fs.items == {"cam0": "a", "cam1": "straggler"} and fs.complete
    s.add("cam0", 133 * MS, "b", now_ns=1)
    (fs,) = s.poll(1)  # not waited for cam1
    assert fs.complete and fs.missing == ()


def test_camera_up_again_is_waited_for_again():
    s = make()
    s.camera_down("cam1")
    s.camera_up("cam1")
    s.add("cam0", 100 * MS, "a", now_ns=0)
    assert s.poll(DEADLINE - 1) == []
    (fs,) = s.poll(DEADLINE)
    assert fs.missing == ("cam1",)


def test_camera_up_makes_pending_sets_wait():
    s = make(cams=("cam0",))
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.camera_up("cam1")  # before the poll: the set now waits for cam1
    assert s.poll(0) == []
    s.add("cam1", 100 * MS, "b", now_ns=1)
    (fs,) = s.poll(1)
    assert fs.complete


def test_unknown_camera_is_learned_from_data():
    s = make(cams=None)
    s.add("cam0", 100 * MS, "a", now_ns=0)
    assert s.expected_cameras() == frozenset({"cam0"})
    s.add("cam1", 100 * MS, "b", now_ns=0)
    assert s.expected_cameras() == frozenset({"cam0", "cam1"})
    (fs,) = s.poll(0)
    assert fs.complete and len(fs.items) == 2
    s.add("cam0", 133 * MS, "c", now_ns=1)
    assert s.poll(1) == []  # cam1 is now expected


def test_set_cameras_marks_unlisted_cameras_down():
    s = make(cams=("cam0", "cam1", "cam2"))
    s.set_cameras(["cam0", "cam1"])
    s.add("cam2", 100 * MS, "x", now_ns=0)  # straggler from a camera that went away
    assert s.expected_cameras() == frozenset({"cam0", "cam1"})
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.add("cam1", 100 * MS, "b", now_ns=0)
    (fs,) = s.poll(0)
    assert fs.complete and set(fs.items) == {"cam0", "cam1", "cam2"}


def test_late_items_dropped_and_counted():
    s = make()
    s.add("cam0", 100 * MS, "a", now_ns=0)
    (fs,) = s.poll(DEADLINE)
    assert fs.missing == ("cam1",)
    s.add("cam1", 100 * MS, "late-exact", now_ns=DEADLINE + 1)
    s.add("cam1", 103 * MS, "late-jitter", now_ns=DEADLINE + 1)  # within TOL of the emitted set
    s.add("cam0", 90 * MS, "older", now_ns=DEADLINE + 1)
    assert s.counters()["late"] == 3
    assert s.pending_count() == 0
    assert s.poll(10 * DEADLINE) == []
    s.add("cam1", 100 * MS + TOL + 1, "new", now_ns=DEADLINE + 2)  # beyond TOL: a new set
    assert s.pending_count() == 1
    assert s.counters()["late"] == 3


def test_item_nearer_to_pending_set_than_emitted_set_is_not_late():
    s = make()
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.poll(DEADLINE)  # emitted at 100 ms
    s.add("cam0", 106 * MS, "b", now_ns=DEADLINE)  # new pending set at 106 ms
    s.add("cam1", 105 * MS, "c", now_ns=DEADLINE)  # within TOL of both, nearer to 106
    assert s.counters()["late"] == 0
    (fs,) = s.poll(DEADLINE)
    assert fs.complete and fs.t_capture_ns == 106 * MS
    s.add("cam0", 150 * MS, "d", now_ns=DEADLINE)
    s.add("cam1", 109 * MS, "e", now_ns=DEADLINE)  # nearer to the emitted 106 than to pending 150
    assert s.counters()["late"] == 1
    s.add("cam0", 116 * MS, "f", now_ns=DEADLINE)  # pending set 10 ms after the emitted 106
    s.add("cam1", 111 * MS, "g", now_ns=DEADLINE)  # tie (5 ms to both): goes to the emitted set
    assert s.counters()["late"] == 2
    s.add("cam1", 112 * MS, "h", now_ns=DEADLINE)  # nearer to the pending 116
    assert s.counters()["late"] == 2
    (fs,) = s.poll(DEADLINE)
    assert fs.t_capture_ns == 116 * MS and fs.items == {"cam0": "f", "cam1": "h"}


def test_superseding_latest_ready_set_wins():
    s = make()
    s.add("cam0", 100 * MS, "old", now_ns=0)  # cam1's frame for 100 ms is delayed
    s.add("cam0", 133 * MS, "n0", now_ns=10 * MS)
    s.add("cam1", 133 * MS, "n1", now_ns=11 * MS)
    out = s.poll(11 * MS)
    assert [f.t_capture_ns for f in out] == [133 * MS]
    assert out[0].complete
    c = s.counters()
    assert c["superseded"] == 1 and c["emitted_complete"] == 1 and c["emitted_partial"] == 0
    assert s.pending_count() == 0
    s.add("cam1", 100 * MS, "delayed", now_ns=12 * MS)
    assert s.counters()["late"] == 1
    assert s.poll(100 * DEADLINE) == []


def test_older_ready_sets_emitted_in_order_newer_unready_kept():
    s = make(cams=("cam0", "cam1", "cam2"))
    s.add("cam0", 100 * MS, "a", now_ns=0)  # will expire
    s.add("cam0", 200 * MS, "b", now_ns=20 * MS)  # not expired, incomplete: superseded
    for cam in ("cam0", "cam1", "cam2"):
        s.add(cam, 300 * MS, cam, now_ns=30 * MS)  # complete
    s.add("cam0", 400 * MS, "d", now_ns=40 * MS)  # newer, not ready: stays pending
    out = s.poll(DEADLINE)
    assert [f.t_capture_ns for f in out] == [100 * MS, 300 * MS]
    assert [f.complete for f in out] == [False, True]
    assert s.counters()["superseded"] == 1
    assert s.pending_count() == 1
    (fs,) = s.poll(40 * MS + DEADLINE)
    assert fs.t_capture_ns == 400 * MS


def test_overflow_drops_oldest():
    s = make(max_pending=3)
    for k in range(5):
        s.add("cam0", (100 + 40 * k) * MS, k, now_ns=k)
    assert s.pending_count() == 3
    assert s.counters()["overflow"] == 2
    s.add("cam1", 140 * MS, "for-dropped-set", now_ns=5)  # its set was dropped: late, not reopened
    assert s.counters()["late"] == 1
    assert s.pending_count() == 3
    out = s.poll(10 + DEADLINE)
    assert [f.items["cam0"] for f in out] == [2, 3, 4]


def test_overflow_when_new_item_is_oldest_drops_it():
    s = make(max_pending=2)
    s.add("cam0", 200 * MS, "a", now_ns=0)
    s.add("cam0", 300 * MS, "b", now_ns=0)
    s.add("cam0", 100 * MS, "old", now_ns=0)
    assert s.counters()["overflow"] == 1
    out = s.poll(DEADLINE)
    assert [f.items["cam0"] for f in out] == ["a", "b"]


def test_duplicate_replaces_and_counts():
    s = make()
    s.add("cam0", 100 * MS, "first", now_ns=0)
    s.add("cam0", 102 * MS, "second", now_ns=1)
    assert s.counters()["duplicate"] == 1
    assert s.pending_count() == 1
    s.add("cam1", 101 * MS, "c1", now_ns=2)
    (fs,) = s.poll(2)
    assert fs.items == {"cam0": "second", "cam1": "c1"}
    assert fs.t_capture_ns_by_cam["cam0"] == 102 * MS
    assert fs.t_capture_ns == 100 * MS and fs.opened_ns == 0


def test_wait_hint():
    s = make()
    assert s.wait_hint_ns(0) is None
    s.add("cam0", 100 * MS, "a", now_ns=0)
    assert s.wait_hint_ns(10 * MS) == DEADLINE - 10 * MS
    s.add("cam0", 133 * MS, "b", now_ns=20 * MS)
    assert s.wait_hint_ns(30 * MS) == DEADLINE - 30 * MS  # earliest deadline
    assert s.wait_hint_ns(DEADLINE + 5) == 0
    s.add("cam1", 133 * MS, "c", now_ns=31 * MS)  # completes the second set
    assert s.wait_hint_ns(31 * MS) == 0
    s.poll(31 * MS)
    assert s.wait_hint_ns(32 * MS) is None


def test_emission_strictly_increasing_on_random_sequence():
    rng = random.Random(1234)
    cams = [f"cam{i}" for i in range(3)]
    s = make(cams=cams, max_pending=4)
    period = 33 * MS
    events = []
    for k in range(400):
        for cam in cams:
            if rng.random() < 0.15:
                continue  # frame lost
            t = 10_000 * MS + k * period + rng.randint(-4 * MS, 4 * MS)
            arrival = k * period + rng.randint(0, 120 * MS)  # out of order, sometimes very late
            events.append((arrival, cam, t, (cam, k)))
    events.sort()
    emitted: list[FrameSet] = []
    for arrival, cam, t, item in events:
        s.add(cam, t, item, now_ns=arrival)
        if rng.random() < 0.5:
            emitted += s.poll(arrival + rng.randint(0, 5 * MS))
    emitted += s.poll(events[-1][0] + 10 * DEADLINE)
    assert s.pending_count() == 0
    refs = [f.t_capture_ns for f in emitted]
    assert all(a < b for a, b in itertools.pairwise(refs))
    seen = set()
    for fs in emitted:
        assert fs.items and set(fs.missing).isdisjoint(fs.items)
        assert fs.complete == (fs.missing == ())
        for cam, item in fs.items.items():
            assert item[0] == cam and item not in seen
            seen.add(item)
            assert abs(fs.t_capture_ns_by_cam[cam] - fs.t_capture_ns) <= TOL
    c = s.counters()
    assert c["emitted_complete"] + c["emitted_partial"] == len(emitted)
    assert c["late"] > 0 and c["superseded"] > 0  # the sequence exercises the drop paths
    assert len(seen) + c["late"] + c["duplicate"] <= len(events)


def test_thread_safety_smoke():
    cams = [f"cam{i}" for i in range(4)]
    n_frames = 1500
    # max_pending so large that a starved poller cannot cause overflow: the accounting below is exact
    s = make(cams=cams, deadline=200, max_pending=n_frames + 1)
    clock = itertools.count()  # shared fake monotonic clock
    emitted: list[FrameSet] = []
    done = threading.Event()

    barrier = threading.Barrier(len(cams))

    def producer(cam: str) -> None:
        for k in range(n_frames):
            s.add(cam, k * 33 * MS, (cam, k), now_ns=next(clock))
            barrier.wait()  # cameras in lockstep, the poller runs freely in between

    def consumer() -> None:
        while not done.is_set():
            emitted.extend(s.poll(next(clock)))
            s.wait_hint_ns(next(clock))

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=producer, args=(c,)) for c in cams]
        poller = threading.Thread(target=consumer)
        poller.start()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        done.set()
        poller.join()
    finally:
        sys.setswitchinterval(old)
    emitted.extend(s.poll(next(clock) + 10_000))
    assert s.pending_count() == 0
    refs = [f.t_capture_ns for f in emitted]
    assert all(a < b for a, b in itertools.pairwise(refs))
    items = [i for f in emitted for i in f.items.values()]
    assert len(items) == len(set(items))
    for f in emitted:
        assert all(k * 33 * MS == f.t_capture_ns for _, k in f.items.values())
    c = s.counters()
    assert c["emitted_complete"] + c["emitted_partial"] == len(emitted)
    assert c["duplicate"] == 0  # every camera stamps each frame once
    # Lockstep cameras: a newer set is complete only once the older one is complete too, and it expires
    # after the older one; so nothing is superseded and every item is either emitted or late.
    assert c["superseded"] == 0 and c["overflow"] == 0
    assert len(items) + c["late"] == len(cams) * n_frames
    assert c["emitted_complete"] > 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"tolerance_ns": -1, "deadline_ns": 1},
        {"tolerance_ns": 0, "deadline_ns": -1},
        {"tolerance_ns": 0, "deadline_ns": 1, "max_pending": 0},
    ],
)
def test_invalid_parameters(kwargs):
    with pytest.raises(ValueError):
        FrameSetSync(**kwargs)


def test_reset_forgets_horizon_and_pending_keeps_counters():
    s = make()
    s.add("cam0", 500 * MS, "a", now_ns=0)
    s.poll(DEADLINE)
    s.add("cam0", 100 * MS, "b", now_ns=DEADLINE)
    assert s.counters()["late"] == 1
    s.add("cam0", 600 * MS, "c", now_ns=DEADLINE)
    s.reset()  # replay looped back in time
    assert s.pending_count() == 0
    s.add("cam0", 100 * MS, "d", now_ns=DEADLINE)
    s.add("cam1", 100 * MS, "e", now_ns=DEADLINE)
    (fs,) = s.poll(DEADLINE)
    assert fs.complete and fs.items == {"cam0": "d", "cam1": "e"}
    assert s.counters()["late"] == 1 and s.counters()["emitted_partial"] == 1
