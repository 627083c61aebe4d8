"""The compiled ring fit (common/ring_fit_kernel.py) against the numpy reference
(RingFit(kernel="numpy")): the same fitted angles to 1e-9 (1e-8 at the exact condition's
0.001 px) for the fits a type2 tracker asks
for on a motion sequence's noisy ideal features (some fingertip features dropped, extra
features of other classes, triangulated rings), with and without the posture prior."""

from __future__ import annotations

import numpy as np
import pytest

from common import ring_fit_kernel
from common.hand_model import load_hand_model
from common.obs_model import ObservationModel, load_default_prior
from common.observation import CameraObservation
from common.rig import default_sim_rig_path, load_rig
from common.ring_fit import RingFit, RingFitConfig
from services.eval.fusion_eval import generate_sequence
from services.fusion.tracker import Mode, Tracker, TrackerConfig

HAND = load_hand_model()
RIG = load_rig(default_sim_rig_path())
pytestmark = pytest.mark.skipif(not ring_fit_kernel.available(), reason="numba kernel unavailable")


def _degraded(obs: CameraObservation, rng) -> CameraObservation:
    """Some features dropped, and a stray feature of mixed classes added."""
    keep = rng.random(obs.n_tips) > 0.25
    centers = np.r_[obs.tip_centers_px[keep], rng.uniform(100, 500, (1, 2))]
    probs = np.r_[obs.tip_probs[keep], rng.dirichlet(np.ones(5), 1)]
    return CameraObservation(obs.cam_id, obs.t_capture_ns, obs.markers, centers, probs,
                             np.full(len(centers), np.nan), ideal=True)


# The exact condition's fit (sigma 0.001 px) scales the residuals by 1e6: its sums' rounding
# moves the converged angles by up to ~1.4e-9 (measured), so 1e-8 there.
@pytest.mark.parametrize("config, atol", [(RingFitConfig(), 1e-9),
                                          (RingFitConfig(sigma_px=0.001, iterations=6), 1e-8)])
def test_ring_fit_kernel_matches_numpy(config, atol):
    seq = generate_sequence(HAND, RIG, seed=5, frames=40, rendered=False, progress=False)
    tracker = Tracker(HAND, ObservationModel(HAND, prior=load_default_prior()),
                      TrackerConfig(mode=Mode.TYPE2, ring_fit=config))
    calls = []
    compiled, reference = tracker._ring_fit, RingFit(HAND, config, kernel="numpy")
    assert compiled._kernel is not None and reference._kernel is None

    def recording_fit(*args, **kw):
        calls.append((args, kw))
        return RingFit.fit(compiled, *args, **kw)

    tracker._ring_fit.fit = recording_fit
    rng = np.random.default_rng(8)
    for k in range(len(seq.t_ns)):
        obs = {c: _degraded(seq.ideal[c][k], rng) for c in RIG.cameras}
        tracker.step(int(seq.t_ns[k]), obs, RIG.cameras)
    assert len(calls) >= 30
    moved, with_targets = 0, 0
    for args, kw in calls:
        a, fa = RingFit.fit(compiled, *args, **kw)
        b, fb = reference.fit(*args, **kw)
        np.testing.assert_array_equal(fa, fb)
        np.testing.assert_allclose(a, b, rtol=0, atol=atol)
        moved += np.abs(b - args[0]).max() > 1e-4
        with_targets += kw.get("targets_root_m", args[5] if len(args) > 5 else None) is not None
        # Without the prior, too.
        a, fa = RingFit.fit(compiled, args[0], args[1])
        b, fb = reference.fit(args[0], args[1])
        np.testing.assert_array_equal(fa, fb)
        np.testing.assert_allclose(a, b, rtol=0, atol=atol)
    assert moved >= len(calls) // 2 and with_targets > 0  # the fits did something
