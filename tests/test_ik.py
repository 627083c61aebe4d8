"""Inverse kinematics (paper III-A-3): finger error-model IK, thumb lookup table, ray segments."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import invert_transform
from common.hand_model import HandModel, load_hand_model
from common.ik import (
    HandIK,
    ThumbIK,
    build_thumb_table,
    ray_shell_intervals,
    reachable_segment,
)
from common.kinematics import POINT_BASE, POINT_RING, chain_points

FINGER_IDS = [1, 2, 3, 4]  # index..little
FINGER_TOL_M = 1e-4  # 0.1 mm
THUMB_TOL_M = 1e-3  # 1 mm


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def hand_ik(hand) -> HandIK:
    return HandIK(hand)


def ring_of(hand, finger, angles):
    return chain_points(angles, hand.base2root[finger], hand.link_lengths_m[finger],
                        hand.ring_offsets_m[finger])[..., POINT_RING, :]


def coupled_limits(hand, finger):
    """(4, 2) limits of a finger under DIP = k PIP: PIP also bounded by DIP_max / k."""
    lim = hand.limits_rad[finger].copy()
    k = hand.dip_over_pip
    lim[2, 1] = min(lim[2, 1], lim[3, 1] / k)
    return lim


def random_coupled(rng, hand, finger, n, margin=0.0):
    """n postures uniform within the limits (shrunk by `margin` of each range), DIP = k PIP."""
    lim = coupled_limits(hand, finger)
    m = margin * (lim[:, 1] - lim[:, 0])
    a = rng.uniform(lim[:, 0] + m, lim[:, 1] - m, (n, 4))
    a[:, 3] = hand.dip_over_pip * a[:, 2]
    return a


def random_thumb(rng, hand, n, margin=0.0):
    lim = hand.limits_rad[0]
    m = margin * (lim[:, 1] - lim[:, 0])
    return rng.uniform(lim[:, 0] + m, lim[:, 1] - m, (n, 4))


# --- finger IK -----------------------------------------------------------------------------


@pytest.mark.parametrize("finger", FINGER_IDS)
def test_finger_ik_round_trip(hand_ik, hand, finger):
    rng = np.random.default_rng(100 + finger)
    truth = random_coupled(rng, hand, finger, 10_000)
    lim = hand.limits_rad[finger]
    assert np.all((truth >= lim[:, 0]) & (truth <= lim[:, 1]))  # the postures are feasible
    targets = ring_of(hand, finger, truth)
    res = hand_ik.fingers.solve(finger, targets)
    assert res.angles_rad.shape == (10_000, 4)
    assert res.feasible.shape == res.residual_m.shape == (10_000,)
    reached = ring_of(hand, finger, res.angles_rad)
    err = np.linalg.norm(reached - targets, axis=-1)
    assert err.max() <= FINGER_TOL_M
    np.testing.assert_allclose(res.residual_m, err, atol=1e-15)
    np.testing.assert_allclose(res.angles_rad, truth, rtol=0, atol=1e-6)
    assert res.feasible.all()
    # The coupling holds exactly in the solution.
    np.testing.assert_allclose(res.angles_rad[:, 3], hand.dip_over_pip * res.angles_rad[:, 2], atol=0)


def test_finger_ik_open_hand_is_all_zero(hand_ik, hand):
    for f in FINGER_IDS:
        target = ring_of(hand, f, np.zeros(4))
        res = hand_ik.fingers.solve(f, target)
        assert res.angles_rad.shape == (4,) and bool(res.feasible)
        np.testing.assert_allclose(res.angles_rad, 0.0, atol=1e-6)


def test_finger_ik_batch_shape(hand_ik, hand):
    rng = np.random.default_rng(7)
    truth = random_coupled(rng, hand, 2, 24).reshape(2, 3, 4, 4)
    res = hand_ik.fingers.solve(2, ring_of(hand, 2, truth))
    assert res.angles_rad.shape == (2, 3, 4, 4)
    assert res.feasible.shape == (2, 3, 4)
    np.testing.assert_allclose(res.angles_rad, truth, atol=1e-6)


def test_finger_reach(hand_ik, hand):
    for f in FINGER_IDS:
        r_min, r_max = hand_ik.fingers.reach_m(f)
        L1, L2, L3 = hand.link_lengths_m[f]
        assert r_max == pytest.approx(L1 + L2 + hand.ring_fraction * L3, abs=1e-15)
        pip_max = coupled_limits(hand, f)[2, 1]
        curled = ring_of(hand, f, np.array([0.0, 0.0, pip_max, hand.dip_over_pip * pip_max]))
        d = np.linalg.norm(curled - hand.base2root[f, :3, 3])
        assert r_min == pytest.approx(d, abs=1e-12)
        assert 0 < r_min < r_max
        assert hand_ik.reach_m(f) == (r_min, r_max)


@pytest.mark.parametrize("finger", FINGER_IDS)
def test_finger_ik_too_far_or_too_close_is_infeasible(hand_ik, hand, finger):
    rng = np.random.default_rng(200 + finger)
    r_min, r_max = hand_ik.fingers.reach_m(finger)
    base = hand.base2root[finger, :3, 3]
    # Directions a real posture points in (so only the distance is wrong).
    dirs = ring_of(hand, finger, random_coupled(rng, hand, finger, 500)) - base
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    for dist in (r_max + 0.003, 1.5 * r_max, r_min - 0.003, 0.3 * r_min):
        res = hand_ik.fingers.solve(finger, base + dist * dirs)
        assert not res.feasible.any(), dist
        assert np.all(res.residual_m > FINGER_TOL_M)
    # Far along the straight finger: unreachable, and the IK points the straight finger at it.
    far = hand.base2root[finger] @ np.array([2 * r_max, 0, 0, 1.0])
    res = hand_ik.fingers.solve(finger, far[:3])
    assert not res.feasible
    assert res.residual_m == pytest.approx(r_max, rel=1e-9)
    np.testing.assert_allclose(res.angles_rad, 0.0, atol=1e-9)


@pytest.mark.parametrize("finger", FINGER_IDS)
def test_finger_ik_outside_abduction_limits_is_infeasible(hand_ik, hand, finger):
    rng = np.random.default_rng(300 + finger)
    lo, hi = hand.limits_rad[finger, 0]
    for abd in (hi + 0.15, hi + 0.5, lo - 0.15, lo - 0.5):
        a = random_coupled(rng, hand, finger, 1000, margin=0.02)
        a[:, 0] = abd
        res = hand_ik.fingers.solve(finger, ring_of(hand, finger, a))
        assert not res.feasible.any(), abd
        # The target is still reached: only the limits reject it.
        assert np.median(res.residual_m) < 1e-9


@pytest.mark.parametrize("finger", FINGER_IDS)
def test_finger_ik_outside_mcp_limits_is_infeasible(hand_ik, hand, finger):
    rng = np.random.default_rng(400 + finger)
    lo = hand.limits_rad[finger, 1, 0]
    a = random_coupled(rng, hand, finger, 1000, margin=0.05)
    a[:, 1] = lo - 0.3  # hyperextended past the MCP limit
    res = hand_ik.fingers.solve(finger, ring_of(hand, finger, a))
    assert not res.feasible.any()


def test_finger_ik_rejects_bad_input(hand_ik):
    with pytest.raises(ValueError, match="1..4"):
        hand_ik.fingers.solve(0, np.zeros(3))
    with pytest.raises(ValueError, match="1..4"):
        hand_ik.fingers.solve(5, np.zeros(3))
    with pytest.raises(ValueError, match="targets_root_m"):
        hand_ik.fingers.solve(1, np.zeros((4, 2)))


# --- thumb IK ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def thumb_ik(hand_ik) -> ThumbIK:
    return hand_ik.thumb


def test_thumb_ik_round_trip(thumb_ik, hand):
    rng = np.random.default_rng(500)
    truth = random_thumb(rng, hand, 2500)
    targets = ring_of(hand, 0, truth)
    res = thumb_ik.solve(targets)
    assert res.angles_rad.shape == (2500, 4)
    reached = ring_of(hand, 0, res.angles_rad)
    err = np.linalg.norm(reached - targets, axis=-1)
    np.testing.assert_allclose(res.residual_m, err, atol=1e-15)
    assert np.mean(err <= THUMB_TOL_M) >= 0.99  # the bar
    assert np.median(err) < 1e-6  # refinement goes far below the table's granularity
    np.testing.assert_array_equal(res.feasible, err <= THUMB_TOL_M)
    lim = hand.limits_rad[0]
    assert np.all((res.angles_rad >= lim[:, 0]) & (res.angles_rad <= lim[:, 1]))


def test_thumb_ik_far_target_is_infeasible(thumb_ik, hand):
    base = hand.base2root[0, :3, 3]
    _, r_max = thumb_ik.table.reach_m
    rng = np.random.default_rng(501)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    res = thumb_ik.solve(base + (r_max + 0.01) * d)
    assert not res.feasible.any()
    assert np.all(res.residual_m >= 0.01 - 1e-9)  # nothing is closer than the excess


def test_thumb_table_sorted_and_on_the_grid(thumb_ik, hand):
    table = thumb_ik.table
    assert table.step_rad == 0.1
    assert np.all(np.diff(table.distance_m) >= 0)
    # distance_m is the ring marker's distance from the thumb base (CMC), ring_root_m its position.
    np.testing.assert_allclose(table.ring_root_m, ring_of(hand, 0, table.angles_rad), atol=1e-15)
    base = hand.base2root[0, :3, 3]
    np.testing.assert_allclose(table.distance_m, np.linalg.norm(table.ring_root_m - base, axis=-1),
                               atol=1e-15)
    lim = hand.limits_rad[0]
    sizes = []
    for j in range(4):
        values = np.unique(table.angles_rad[:, j])
        np.testing.assert_allclose(np.diff(values), 0.1, atol=1e-9)
        assert values[0] == pytest.approx(lim[j, 0], abs=1e-12)
        assert values[-1] <= lim[j, 1] + 1e-9 and values[-1] > lim[j, 1] - 0.1
        sizes.append(len(values))
    # Every feasible grid posture is in the table exactly once.
    assert len(table.angles_rad) == np.prod(sizes)
    assert len(np.unique(np.round(table.angles_rad, 6), axis=0)) == len(table.angles_rad)
    assert table.reach_m == (table.distance_m[0], table.distance_m[-1])


def test_thumb_table_other_step(hand):
    table = build_thumb_table(hand, step_rad=0.25)
    assert table.step_rad == 0.25
    values = np.unique(table.angles_rad[:, 3])
    steps = np.diff(values)
    # Constant step, except a shorter last one that lands exactly on the upper limit.
    np.testing.assert_allclose(steps[:-1], 0.25, atol=1e-9)
    assert 0 < steps[-1] <= 0.25 + 1e-9
    assert values[-1] == pytest.approx(hand.limits_rad[0, 3, 1], abs=1e-12)
    assert np.all(np.diff(table.distance_m) >= 0)


def test_thumb_lookup_returns_table_entries(thumb_ik, hand):
    table = thumb_ik.table
    rng = np.random.default_rng(502)
    targets = ring_of(hand, 0, random_thumb(rng, hand, 300))
    got = thumb_ik.lookup(targets, seeds=3)
    assert got.shape == (300, 3, 4)
    rows = {tuple(r) for r in table.angles_rad.tolist()}
    assert all(tuple(r) in rows for r in got.reshape(-1, 4).tolist())
    # A table posture's own ring position looks up that very posture.
    idx = rng.choice(len(table.angles_rad), 200, replace=False)
    own = thumb_ik.lookup(table.ring_root_m[idx])
    assert own.shape == (200, 1, 4)
    np.testing.assert_array_equal(own[:, 0], table.angles_rad[idx])
    # Lookup alone is coarse (0.1 rad grid) but near: within a couple of centimetres.
    near = ring_of(hand, 0, got[:, 0])
    assert np.median(np.linalg.norm(near - targets, axis=-1)) < 0.01


def window_lookup_reference(thumb_ik: ThumbIK, targets: np.ndarray, seeds: int) -> np.ndarray:
    """Table indices (n, seeds) of the paper's lookup, written plainly: binary search on the
    distance from the base, then the nearest (float32 squared distance) within the window."""
    table = thumb_ik.table
    n, w = len(table.distance_m), min(thumb_ik.window, len(table.distance_m))
    d = np.linalg.norm(targets - thumb_ik.hand.base2root[0, :3, 3], axis=-1)
    start = np.clip(np.searchsorted(table.distance_m, d) - w // 2, 0, n - w)
    idx = start[:, None] + np.arange(w)
    diff = table.ring_root_m.astype(np.float32)[idx] - targets[:, None, :].astype(np.float32)
    err = np.einsum("nwk,nwk->nw", diff, diff)
    return np.take_along_axis(idx, np.argsort(err, axis=1, kind="stable")[:, :seeds], axis=1)


@pytest.mark.parametrize("window, seeds", [(1024, 3), (200, 2), (50, 1)])
def test_thumb_lookup_is_the_nearest_within_the_window(hand, window, seeds):
    thumb_ik = ThumbIK(hand, window=window, seeds=seeds)
    rng = np.random.default_rng(504)
    targets = ring_of(hand, 0, random_thumb(rng, hand, 400)) + rng.normal(0, 0.003, (400, 3))
    expected = thumb_ik.table.angles_rad[window_lookup_reference(thumb_ik, targets, seeds)]
    got = thumb_ik.lookup(targets, seeds)
    assert got.shape == (400, seeds, 4)
    # The same postures, nearest first (the order only matters for exact ties).
    np.testing.assert_array_equal(got, expected)


def test_thumb_window_can_change_after_construction(hand):
    thumb_ik = ThumbIK(hand)
    targets = ring_of(hand, 0, random_thumb(np.random.default_rng(505), hand, 50))
    thumb_ik.window = 40
    np.testing.assert_array_equal(thumb_ik.lookup(targets, 2), ThumbIK(hand, window=40).lookup(targets, 2))


def test_thumb_refinement_matches_plain_damped_least_squares(hand):
    """The planar closed-form refinement against the textbook one: the 3x4 Jacobian from
    revolute-joint cross products in the root frame and a 3x3 solve, from the same seed."""
    thumb_ik = ThumbIK(hand, seeds=1, refine_iterations=4)
    rng = np.random.default_rng(506)
    targets = ring_of(hand, 0, random_thumb(rng, hand, 300)) + rng.normal(0, 0.002, (300, 3))
    angles = thumb_ik.lookup(targets, 1)[:, 0]
    B, lim = hand.base2root[0], hand.limits_rad[0]
    for _ in range(4):
        pts = chain_points(angles, B, hand.link_lengths_m[0], hand.ring_offsets_m[0])
        ring = pts[:, POINT_RING]
        c, s = np.cos(angles[:, 0:1]), np.sin(angles[:, 0:1])
        y_axis = B[:3, 1] * c - B[:3, 0] * s  # the flexion axis after abduction
        axes = np.stack([np.broadcast_to(B[:3, 2], y_axis.shape), y_axis, y_axis, y_axis], axis=1)
        joints = pts[:, [POINT_BASE, POINT_BASE, 1, 2]]
        J = np.swapaxes(np.cross(axes, ring[:, None] - joints), 1, 2)  # (n, 3, 4)
        A = J @ np.swapaxes(J, 1, 2) + thumb_ik.damping * np.eye(3)
        step = np.einsum("nji,nj->ni", J, np.linalg.solve(A, (targets - ring)[..., None])[..., 0])
        angles = np.clip(angles + step, lim[:, 0], lim[:, 1])
    res = thumb_ik.solve(targets)
    np.testing.assert_allclose(res.angles_rad, angles, atol=1e-9)
    reached = ring_of(hand, 0, res.angles_rad)
    np.testing.assert_allclose(res.residual_m, np.linalg.norm(reached - targets, axis=-1), atol=1e-15)


@pytest.mark.parametrize("shape", [(), (0,), (3, 5)])
def test_thumb_ik_batch_shapes(thumb_ik, hand, shape):
    n = int(np.prod(shape, dtype=int))
    targets = ring_of(hand, 0, random_thumb(np.random.default_rng(507), hand, n)).reshape(shape + (3,))
    res = thumb_ik.solve(targets)
    assert res.angles_rad.shape == shape + (4,)
    assert res.feasible.shape == res.residual_m.shape == shape


def test_finger_ik_residual_is_the_distance_for_any_target(hand_ik, hand):
    # The residual is computed in the finger's plane; it must still be the 3-D distance of the
    # reached ring marker, also for targets off every reachable posture.
    rng = np.random.default_rng(508)
    fingers = rng.integers(1, 5, 2000)
    targets = hand.base2root[fingers, :3, 3] + rng.normal(0, 0.06, (2000, 3))
    res = hand_ik.fingers.solve(fingers, targets)
    reached = chain_points(res.angles_rad, hand.base2root[fingers], hand.link_lengths_m[fingers],
                           hand.ring_offsets_m[fingers])[:, POINT_RING]
    np.testing.assert_allclose(res.residual_m, np.linalg.norm(reached - targets, axis=-1), atol=1e-15)
    assert 0 < res.feasible.sum() < 2000
    lim = hand.limits_rad[fingers]
    inside = np.all((res.angles_rad >= lim[..., 0] - 1e-9) & (res.angles_rad <= lim[..., 1] + 1e-9), axis=-1)
    np.testing.assert_array_equal(res.feasible, inside & (res.residual_m <= FINGER_TOL_M))


def test_hand_ik_dispatches(hand_ik, hand):
    rng = np.random.default_rng(503)
    t_thumb = ring_of(hand, 0, random_thumb(rng, hand, 20))
    np.testing.assert_array_equal(hand_ik.solve(0, t_thumb).angles_rad,
                                  hand_ik.thumb.solve(t_thumb).angles_rad)
    t_ring = ring_of(hand, 3, random_coupled(rng, hand, 3, 20))
    np.testing.assert_array_equal(hand_ik.solve(3, t_ring).angles_rad,
                                  hand_ik.fingers.solve(3, t_ring).angles_rad)
    assert hand_ik.reach_m(0) == hand_ik.thumb.table.reach_m
    np.testing.assert_array_equal(hand_ik.reach_table_m, [hand_ik.reach_m(f) for f in range(5)])


# --- ray / shell intervals -----------------------------------------------------------------


def test_ray_shell_intervals_analytic():
    c = np.zeros(3)
    x = np.array([1.0, 0, 0])

    def iv(origin, direction, r_min, r_max):
        return ray_shell_intervals(np.asarray(origin, float), np.asarray(direction, float), c, r_min, r_max)

    np.testing.assert_allclose(iv([-1, 0, 0], x, 0.2, 0.5), [(0.5, 0.8), (1.2, 1.5)], atol=1e-15)
    np.testing.assert_allclose(iv([-1, 0, 0], 5 * x, 0.2, 0.5), [(0.5, 0.8), (1.2, 1.5)], atol=1e-15)
    np.testing.assert_allclose(iv([-1, 0, 0], x, 0.0, 0.5), [(0.5, 1.5)], atol=1e-15)
    # Misses the inner sphere: one chord of the outer one, half-length sqrt(0.5^2 - 0.3^2).
    np.testing.assert_allclose(iv([-1, 0.3, 0], x, 0.2, 0.5), [(0.6, 1.4)], atol=1e-15)
    assert iv([-1, 0.6, 0], x, 0.2, 0.5) == []  # misses the shell
    assert iv([-1, 0.5, 0], x, 0.2, 0.5) == []  # tangent: zero length
    assert iv([-1, 0, 0], -x, 0.2, 0.5) == []  # points away
    np.testing.assert_allclose(iv([0, 0, 0], x, 0.2, 0.5), [(0.2, 0.5)], atol=1e-15)  # from the centre
    np.testing.assert_allclose(iv([0.3, 0, 0], x, 0.2, 0.5), [(0.0, 0.2)], atol=1e-15)  # from inside
    # Off-centre sphere.
    np.testing.assert_allclose(
        ray_shell_intervals(np.array([0, 0, 2.0]), np.array([0, 0, -1.0]), np.array([0, 0, 1.0]), 0.1, 0.4),
        [(0.6, 0.9), (1.1, 1.4)], atol=1e-15)


def test_ray_shell_intervals_random_rays():
    rng = np.random.default_rng(600)
    centre = np.array([0.1, -0.2, 0.3])
    for _ in range(200):
        origin = centre + rng.uniform(-0.6, 0.6, 3)
        direction = rng.normal(size=3)
        r_min, r_max = 0.15, 0.4
        parts = ray_shell_intervals(origin, direction, centre, r_min, r_max)
        u = direction / np.linalg.norm(direction)
        t = np.linspace(0, 2.0, 4001)
        r = np.linalg.norm(origin + t[:, None] * u - centre, axis=-1)
        in_shell = (r >= r_min) & (r <= r_max)
        in_parts = np.zeros_like(in_shell)
        for a, z in parts:
            assert 0 <= a < z
            in_parts |= (t >= a) & (t <= z)
        # Agree except within one sample spacing of an interval end.
        ends = np.array([e for p in parts for e in p] + [0.0])
        near_end = np.min(np.abs(t[:, None] - ends[None, :]), axis=1) < 1e-3
        np.testing.assert_array_equal(in_shell[~near_end], in_parts[~near_end])


# --- reachable segment ---------------------------------------------------------------------


def _well_conditioned_postures(hand, hand_ik, finger, rng, n):
    """Interior postures whose ring marker is >= 2 cm off the abduction axis and >= 3 mm inside
    the reach shell: at the abduction axis and at full extension the IK is singular, and a
    sample 1 mm away along the ray may legitimately be unreachable there."""
    root2base = invert_transform(hand.base2root[finger])
    r_min, r_max = hand_ik.reach_m(finger)
    out = []
    while len(out) < n:
        a = random_thumb(rng, hand, 1, 0.15)[0] if finger == 0 else \
            random_coupled(rng, hand, finger, 1, 0.15)[0]
        q = root2base[:3, :3] @ ring_of(hand, finger, a) + root2base[:3, 3]
        if np.hypot(q[0], q[1]) >= 0.02 and r_min + 0.003 < np.linalg.norm(q) < r_max - 0.003:
            out.append(a)
    return out


@pytest.mark.parametrize("finger", [0, 1, 2, 3, 4])
def test_reachable_segment_contains_the_true_marker(hand_ik, hand, finger):
    rng = np.random.default_rng(700 + finger)
    step = 0.002
    tol = THUMB_TOL_M if finger == 0 else FINGER_TOL_M
    centre = hand.base2root[finger, :3, 3]
    r_min, r_max = hand_ik.reach_m(finger)
    for truth in _well_conditioned_postures(hand, hand_ik, finger, rng, 6):
        marker = ring_of(hand, finger, truth)
        view = rng.normal(size=3)
        camera = marker + rng.uniform(0.3, 0.8) * view / np.linalg.norm(view)
        ray = marker - camera
        t_true = np.linalg.norm(ray)
        ray /= t_true
        seg = reachable_segment(hand_ik, finger, camera, ray, step_m=step)
        assert len(seg) > 0
        assert seg.range_m is not None and seg.range_m[0] <= t_true <= seg.range_m[1] + step
        np.testing.assert_allclose(seg.targets_root_m, camera + seg.t_m[:, None] * ray, atol=1e-15)
        # Constant step: every sample is a whole number of steps from the start of its interval.
        starts = np.array([a for a, _ in ray_shell_intervals(camera, ray, centre, r_min, r_max)])
        k = (seg.t_m[:, None] - starts[None, :]) / step
        on_grid = (np.abs(k - np.round(k)) < 1e-6) & (k > -1e-6)
        assert np.all(on_grid.any(axis=1))
        assert np.all(np.diff(seg.t_m) >= step - 1e-9)
        # One kept sample lies within step / 2 of the true marker along the ray ...
        j = np.argmin(np.abs(seg.t_m - t_true))
        assert abs(seg.t_m[j] - t_true) <= step / 2 + 1e-9
        # ... and its IK solution reproduces that sample within the solver's tolerance.
        reached = ring_of(hand, finger, seg.angles_rad[j])
        assert np.linalg.norm(reached - seg.targets_root_m[j]) <= tol
        # Every kept sample is a legal posture that reaches its sample.
        reached_all = ring_of(hand, finger, seg.angles_rad)
        err = np.linalg.norm(reached_all - seg.targets_root_m, axis=-1)
        assert np.all(err <= tol)
        np.testing.assert_allclose(seg.residual_m, err, atol=1e-15)
        lim = hand.limits_rad[finger]
        assert np.all((seg.angles_rad >= lim[:, 0] - 1e-9) & (seg.angles_rad <= lim[:, 1] + 1e-9))
        # The same ray pointing away from the hand reaches nothing.
        away = reachable_segment(hand_ik, finger, camera, -ray, step_m=step)
        assert len(away) == 0 and away.range_m is None
        assert away.angles_rad.shape == (0, 4)


def test_reachable_segment_other_step_and_bad_step(hand_ik, hand):
    rng = np.random.default_rng(800)
    truth = _well_conditioned_postures(hand, hand_ik, 1, rng, 1)[0]
    marker = ring_of(hand, 1, truth)
    camera = marker + np.array([0.0, 0.0, 0.5])  # above the back of the hand
    ray = (marker - camera) / 0.5
    seg = reachable_segment(hand_ik, 1, camera, ray, step_m=0.0005)
    assert len(seg) > 0
    assert np.min(np.abs(seg.t_m - 0.5)) <= 0.00025 + 1e-9
    with pytest.raises(ValueError, match="step_m"):
        reachable_segment(hand_ik, 1, camera, ray, step_m=0.0)


def test_reachable_segment_ray_missing_the_hand(hand_ik, hand):
    camera = np.array([0.0, 0.0, 0.5])
    ray = np.array([0.0, 1.0, 0.0])  # parallel to the hand, 0.5 m above it
    for f in range(5):
        assert len(reachable_segment(hand_ik, f, camera, ray)) == 0


def test_thumb_base_is_the_table_reference(hand, thumb_ik):
    # The lookup's binary search and the table use the same base point (the CMC joint).
    pts = chain_points(thumb_ik.table.angles_rad[:5], hand.base2root[0], hand.link_lengths_m[0],
                       hand.ring_offsets_m[0])
    np.testing.assert_allclose(pts[:, POINT_BASE], np.broadcast_to(hand.base2root[0, :3, 3], (5, 3)),
                               atol=1e-15)
