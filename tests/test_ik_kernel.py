"""The compiled IK loops (common/ik_kernel.py) against the numpy reference (kernel="numpy"):
the same angles, residuals and feasibility to 1e-9 on targets across and beyond the reach,
for the hypothesis search's thumb settings and the default ones."""

from __future__ import annotations

import numpy as np
import pytest

from common import ik_kernel
from common.hand_model import load_hand_model
from common.ik import FingerIK, HandIK, ThumbIK, ray_samples_batch
from common.kinematics import POINT_RING, chain_points

HAND = load_hand_model()
pytestmark = pytest.mark.skipif(not ik_kernel.available(), reason="numba kernel unavailable")


def _targets(rng, finger: int, n: int) -> np.ndarray:
    """Ring positions of random postures within the limits, some moved off by up to 5 mm."""
    lim = HAND.limits_rad[finger]
    a = rng.uniform(lim[:, 0], lim[:, 1], (n, 4))
    if finger:
        a[:, 3] = np.minimum(HAND.dip_over_pip * a[:, 2], lim[3, 1])
    ring = chain_points(a, HAND.base2root[finger], HAND.link_lengths_m[finger],
                        HAND.ring_offsets_m[finger])[:, POINT_RING]
    off = rng.normal(0.0, 0.002, (n, 3)) * (rng.random((n, 1)) < 0.5)
    return ring + off


@pytest.mark.parametrize("settings", [{}, {"window": 384, "seeds": 2, "refine_iterations": 3}])
def test_thumb_kernel_matches_numpy(settings):
    rng = np.random.default_rng(3)
    targets = np.concatenate([_targets(rng, 0, 400), rng.uniform(-0.15, 0.15, (50, 3))])
    compiled = ThumbIK(HAND, **settings)
    reference = ThumbIK(HAND, **settings, kernel="numpy")
    assert compiled._kernel is not None and reference._kernel is None
    a, b = compiled.solve(targets), reference.solve(targets)
    np.testing.assert_allclose(a.angles_rad, b.angles_rad, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.residual_m, b.residual_m, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    assert 0.3 < b.feasible.mean() < 1.0  # both reachable and unreachable targets


def test_finger_kernel_matches_numpy():
    rng = np.random.default_rng(4)
    fingers = np.repeat(np.arange(1, 5), 300)
    targets = np.concatenate([_targets(rng, f, 300) for f in range(1, 5)])
    far = rng.uniform(-0.2, 0.2, (len(fingers), 3))
    fingers, targets = np.r_[fingers, fingers], np.r_[targets, far]
    a = FingerIK(HAND).solve(fingers, targets)
    b = FingerIK(HAND, kernel="numpy").solve(fingers, targets)
    np.testing.assert_allclose(a.angles_rad, b.angles_rad, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.residual_m, b.residual_m, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    assert 0.3 < b.feasible.mean() < 1.0


def test_ray_samples_kernel_matches_numpy():
    """Rays from cameras and from inside the hand, through, past and away from every finger's
    reach shell: the same samples (ray, t, point) as the numpy reference."""
    rng = np.random.default_rng(5)
    m = 3000
    fingers = rng.integers(0, 5, m)
    origins = np.concatenate([rng.normal(0.0, 0.5, (m // 2, 3)), rng.normal(0.0, 0.03, (m - m // 2, 3))])
    aim = HAND.base2root[fingers, :3, 3] + rng.normal(0.0, 0.06, (m, 3))
    dirs = (aim - origins) * rng.uniform(0.5, 3.0, (m, 1)) * np.where(rng.random((m, 1)) < 0.1, -1.0, 1.0)
    compiled, reference = HandIK.for_hypotheses(HAND), HandIK.for_hypotheses(HAND, kernel="numpy")
    for step_m in (0.002, 0.0007):
        a = ray_samples_batch(compiled, fingers, origins, dirs, step_m)
        b = ray_samples_batch(reference, fingers, origins, dirs, step_m)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(a[2], b[2], rtol=0, atol=1e-12)
        assert 0 < len(np.unique(b[0])) < m  # rays that reach a shell and rays that miss


def test_hand_ik_kernel_switch():
    assert HandIK.for_hypotheses(HAND, kernel="numpy").thumb._kernel is None
    assert HandIK.for_hypotheses(HAND).fingers._kernel is not None
    with pytest.raises(ValueError, match="kernel"):
        FingerIK(HAND, kernel="c")
