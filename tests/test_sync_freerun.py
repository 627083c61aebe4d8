"""Free-running cameras: FrameSetSync with a reference camera and a half-period tolerance on
arrays of stamps (phases, 29.97 against 30 fps drift over 60 s, jitter), and the pairing
monitor's rates, phases and constant seq offsets."""

from __future__ import annotations

import numpy as np
import pytest

from common.sync import FrameSetSync, PairingMonitor
from sim.source import FreeRunClock

MS = 1_000_000
PERIOD_30 = 1e9 / 30
T0 = 1_800_000_000_000_000_000
LATENCY = 4 * MS


def _stamps(fps: float, seconds: float, phase_ms: float = 0.0, jitter_ms: float = 0.0, seed: int = 0,
            rate_ppm: float = 0.0) -> np.ndarray:
    clock = FreeRunClock(fps, phase_ms=phase_ms, rate_ppm=rate_ppm, jitter_ms=jitter_ms, seed=seed)
    k0 = clock.slot(T0) + 1
    n = int(seconds * clock.rate_fps)
    return np.array([clock.slot_time_ns(k0 + k) for k in range(n)], dtype=np.int64)


def _pair(stamps: dict[str, np.ndarray], ref: str = "cam0", deadline_ms: float = 40.0):
    """Feed every frame in arrival order (capture + a fixed latency) on a virtual clock."""
    sync = FrameSetSync(tolerance_ns=int(PERIOD_30 / 2), deadline_ns=int(deadline_ms * MS), reference_cam=ref)
    sync.set_cameras(stamps)
    events = sorted((int(t) + LATENCY, c, k, int(t)) for c, ts in stamps.items() for k, t in enumerate(ts))
    sets = []
    for now, c, k, t in events:
        sets += sync.poll(now)
        sync.add(c, t, (c, k), now)
        sets += sync.poll(now)
    sets += sync.poll(events[-1][0] + 10**12)
    return sets, sync


def _check_nearest(sets, stamps, ref="cam0", slack_ns=0):
    """Every frame in at most one set; every paired frame is within half a period of its set's
    reference frame and is the nearest one (within `slack_ns`: with jitter, a frame half a
    period from two reference frames may join the first before the second is exposed); sets
    carry the reference camera's stamp. Returns the share of reference frames paired."""
    used = set()
    ref_ts = stamps[ref]
    paired = 0
    for fs in sets:
        for item in fs.items.values():
            assert item not in used, f"frame {item} in two sets"
            used.add(item)
        if ref in fs.items:
            assert fs.t_capture_ns == fs.t_capture_ns_by_cam[ref]
            for c, t in fs.t_capture_ns_by_cam.items():
                nearest = ref_ts[np.argmin(np.abs(ref_ts - t))]
                assert abs(t - fs.t_capture_ns) <= PERIOD_30 / 2 + slack_ns
                assert abs(t - fs.t_capture_ns) - abs(t - nearest) <= slack_ns, (c, t, nearest, fs)
            paired += len(fs.items) == len(stamps)
    return paired / len(ref_ts)


@pytest.mark.parametrize("phase_ms", [0.0, 5.0, 12.0, 16.0, 17.5, 25.0, 32.9])
def test_any_phase_pairs_every_frame_with_the_nearest(phase_ms):
    stamps = {"cam0": _stamps(30, 10), "cam1": _stamps(30, 10, phase_ms=phase_ms)}
    sets, sync = _pair(stamps)
    share = _check_nearest(sets, stamps)
    assert share >= 0.99, share
    assert sync.counters()["late"] == 0


def test_2997_against_30_fps_over_60_s_drifts_through_every_phase():
    stamps = {"cam0": _stamps(30, 60), "cam1": _stamps(29.97, 60, phase_ms=3.0)}
    d = stamps["cam1"][:1790] - stamps["cam0"][:1790]
    drift_ms = (d[-1] - d[0]) / MS
    assert 59 < drift_ms < 60.5  # 1000 ppm of 60 s: the phase wraps almost twice
    sets, _ = _pair(stamps)
    share = _check_nearest(sets, stamps)
    # 29.97 fps leaves one reference frame in 1000 without a partner; the rest pair.
    assert share >= 0.99, share


def test_jitter_and_three_cameras():
    stamps = {"cam0": _stamps(30, 20, jitter_ms=1.0, seed=1),
              "cam1": _stamps(30, 20, phase_ms=9.0, jitter_ms=1.0, seed=2, rate_ppm=-1000),
              "cam2": _stamps(30, 20, phase_ms=24.0, jitter_ms=1.0, seed=3, rate_ppm=200)}
    sets, _ = _pair(stamps)
    share = _check_nearest(sets, stamps, slack_ns=4 * MS)  # 1 ms sigma, two cameras
    # Measured 0.955: a frame half a period (+- jitter) from two reference frames may take the
    # later one's place before that one is exposed, and its neighbour then arrives late.
    assert share >= 0.93, share


def test_a_set_opened_by_another_camera_moves_to_the_reference_stamp():
    s = FrameSetSync(tolerance_ns=16 * MS, deadline_ns=40 * MS, reference_cam="cam0")
    s.set_cameras(["cam0", "cam1"])
    s.add("cam1", 110 * MS, "b", now_ns=0)  # arrives first
    s.add("cam0", 100 * MS, "a", now_ns=1)
    (fs,) = s.poll(1)
    assert fs.t_capture_ns == 100 * MS and fs.items == {"cam0": "a", "cam1": "b"}
    # The horizon is the reference stamp: a cam0 frame one period on is not late.
    s.add("cam0", 133 * MS, "c", now_ns=2)
    s.add("cam1", 143 * MS, "d", now_ns=3)
    (fs2,) = s.poll(3)
    assert fs2.items == {"cam0": "c", "cam1": "d"} and s.counters()["late"] == 0


def test_without_a_reference_camera_the_first_item_keeps_the_stamp():
    s = FrameSetSync(tolerance_ns=16 * MS, deadline_ns=40 * MS)
    s.set_cameras(["cam0", "cam1"])
    s.add("cam1", 110 * MS, "b", now_ns=0)
    s.add("cam0", 100 * MS, "a", now_ns=1)
    (fs,) = s.poll(1)
    assert fs.t_capture_ns == 110 * MS


def test_monitor_measures_rates_phases_and_constant_seq_offsets():
    n = 300
    stamps = {"cam0": (T0 + np.round(np.arange(n) * PERIOD_30)).astype(np.int64),
              "cam1": (T0 + 2 * MS + np.round(np.arange(n) * 1e9 / 29.97)).astype(np.int64)}
    sets, _ = _pair(stamps)
    mon = PairingMonitor(window=60)
    for c, ts in stamps.items():
        for k, t in enumerate(ts):
            mon.observe(c, k + (26 if c == "cam1" else 0), int(t))
    for fs in sets:
        if len(fs.items) == 2:
            seqs = {c: k + (26 if c == "cam1" else 0) for c, (_, k) in fs.items.items()}
            mon.observe_set(fs.t_capture_ns_by_cam, seqs, "cam0")
    rates = mon.rate_fps()
    assert rates["cam0"] == pytest.approx(30.0, abs=1e-3) and rates["cam1"] == pytest.approx(29.97, abs=1e-3)
    # After 10 s at 1000 ppm, cam1 lags 2 ms + 8..10 ms over the last 60 sets.
    assert 10.0 < mon.phase_ms()["cam1"] < 12.0
    assert mon.constant_seq_offsets() == {"cam1": 26}
    mon2 = PairingMonitor(window=60)
    for fs in sets:
        if len(fs.items) == 2:
            mon2.observe_set(fs.t_capture_ns_by_cam, {c: k for c, (_, k) in fs.items.items()}, "cam0")
    assert mon2.constant_seq_offsets() == {}  # paired frame k with k: no start error


def test_tolerance_can_change():
    s = FrameSetSync(tolerance_ns=5 * MS, deadline_ns=40 * MS, reference_cam="cam0")
    s.set_cameras(["cam0", "cam1"])
    s.add("cam0", 100 * MS, "a", now_ns=0)
    s.add("cam1", 110 * MS, "b", now_ns=0)
    assert s.pending_count() == 2
    s.set_tolerance_ns(16 * MS)
    s.add("cam0", 200 * MS, "c", now_ns=1)
    s.add("cam1", 210 * MS, "d", now_ns=1)
    assert any(fs.items == {"cam0": "c", "cam1": "d"} for fs in s.poll(2))
    with pytest.raises(ValueError):
        s.set_tolerance_ns(-1)


def test_free_run_clock_slots():
    from sim.motion import frame_time_ns

    now = T0 + 123_456_789
    for fps in (30.0, 29.97, 20.0):
        c = FreeRunClock(fps)  # no phase, rate error or jitter: the shared wall-clock slots
        assert c.slot_time_ns(c.slot(now)) == frame_time_ns(now, fps)
    c = FreeRunClock(29.97)
    assert c.slot_time_ns(c.slot(now) + 1) - c.slot_time_ns(c.slot(now)) == round(1e9 / 29.97)
    shifted = FreeRunClock(30.0, phase_ms=12.5)
    assert (shifted.slot_time_ns(shifted.slot(now)) - frame_time_ns(now, 30.0)) % int(PERIOD_30) == 12_500_000
    slow = FreeRunClock(30.0, rate_ppm=-1000)
    assert slow.rate_fps == pytest.approx(29.97)
    ts = np.array([slow.slot_time_ns(slow.slot(now) + k) for k in range(301)])
    assert np.allclose(np.diff(ts), 1e9 / 29.97, atol=1)
    jit = FreeRunClock(30.0, jitter_ms=2.0, seed=5)
    k0 = jit.slot(now)
    dev = np.array([jit.slot_time_ns(k0 + k) - (k0 + k) * int(PERIOD_30) for k in range(500)])
    assert 1.5e6 < dev.std() < 2.5e6 and np.abs(dev).max() <= PERIOD_30 / 4
    assert jit.slot_time_ns(k0) == FreeRunClock(30.0, jitter_ms=2.0, seed=5).slot_time_ns(k0)  # seeded
