"""The compiled image terms (common/score_kernel.py) against the numpy reference
(ObservationModel(kernel="numpy")): the same scores to 1e-9 on rendered frames of the
evaluation's motion through the real feature extractor, with the distortion terms, cameras
without images or fingertip features, points behind the camera and the occlusion-aware term."""

from __future__ import annotations

import numpy as np
import pytest

from common import score_kernel
from common.camera import CameraModel
from common.geometry import make_transform, pose_to_transform, rot_x
from common.hand_model import load_hand_model
from common.kernel_loader import KernelLoader
from common.obs_model import CameraEvidence, ObservationModel, ObsModelConfig, Prediction, load_default_prior
from common.observation import CameraObservation
from common.rig import default_sim_rig_path, load_rig
from services.eval.fusion_eval import generate_sequence

HAND = load_hand_model()
RIG = load_rig(default_sim_rig_path())
pytestmark = pytest.mark.skipif(not score_kernel.available(), reason="numba kernel unavailable")


@pytest.fixture(scope="module")
def frames():
    seq = generate_sequence(HAND, RIG, seed=7, frames=40, progress=False)
    return [(seq.poses_world[k], {c: seq.rendered[c][k] for c in RIG.cameras}) for k in (5, 20, 39)]


def _hypotheses(rng, truth_fingers: np.ndarray, n: int = 300):
    finger = rng.integers(0, 5, n)
    lim = HAND.limits_rad[finger]
    angles = rng.uniform(lim[..., 0], lim[..., 1])
    finger[:5], angles[:5] = np.arange(5), truth_fingers.reshape(5, 4)
    return finger, angles


def _distorted(cam: CameraModel, dist) -> CameraModel:
    return CameraModel(cam.cam_id, cam.width_px, cam.height_px, cam.K, np.asarray(dist, float), cam.cam2world)


@pytest.mark.parametrize("occlusion", [False, True])
def test_kernel_matches_numpy_reference(frames, occlusion):
    cfg = ObsModelConfig(occlusion_aware_tip=occlusion)
    prior = load_default_prior()
    compiled = ObservationModel(HAND, cfg, prior)
    reference = ObservationModel(HAND, cfg, prior, kernel="numpy")
    assert compiled._kernel is not None and reference._kernel is None
    rng = np.random.default_rng(15)
    cams = dict(RIG.cameras)
    # Same images, other lens models: the rational and tangential branches of the projection.
    cams["cam1"] = _distorted(cams["cam1"], [-0.05, 0.01, 0.001, -0.002, 0.003, 0.01, 0.002, 0.001])
    checked, edge_spread = 0, []
    for pose, obs in frames:
        root2world = pose_to_transform(pose[3:6], pose[0:3])
        evidence = [CameraEvidence.build(cams[c], cams[c].world2cam @ root2world, obs[c])
                    for c in sorted(obs)]
        bare = [CameraEvidence(e.cam, e.root2cam, e.obs) for e in evidence]  # tips only
        no_tips = [CameraEvidence.build(e.cam, e.root2cam, CameraObservation(
            e.obs.cam_id, e.obs.t_capture_ns, roi_xywh_px=e.obs.roi_xywh_px, hand_mask=e.obs.hand_mask,
            edges=e.obs.edges)) for e in evidence]
        # The camera 12 cm further along its axis: part of every chain behind it.
        near = [CameraEvidence.build(e.cam, make_transform(e.root2cam[:3, :3] @ rot_x(0.3),
                                                          e.root2cam[:3, 3] - [0.0, 0.0, 0.62]), e.obs)
                for e in evidence]
        finger, angles = _hypotheses(rng, pose[6:])
        for ev in (evidence, bare, no_tips, near, evidence[:1]):
            total_c, terms_c = compiled.score(finger, angles, ev)
            total_r, terms_r = reference.score(finger, angles, ev)
            assert terms_c.keys() == terms_r.keys()
            for name in terms_r:
                np.testing.assert_allclose(terms_c[name], terms_r[name], rtol=0, atol=1e-9, err_msg=name)
            np.testing.assert_allclose(total_c, total_r, rtol=0, atol=1e-9)
            checked += 1
        edge_spread.append(np.ptp(reference.score(finger, angles, evidence)[1]["edge"]))
    assert checked == 15
    assert min(edge_spread) > 1.0  # the images matter: the edge term tells hypotheses apart


def test_scoring_without_image_terms_is_scoring_the_bare_cameras(frames):
    """score(image_terms=False) on the frame set's evidence: the same totals, bit for bit, as
    scoring the cameras with their images removed (one stack, and mixed stacks)."""
    prior = load_default_prior()
    rng = np.random.default_rng(16)
    pose, obs = frames[1]
    root2world = pose_to_transform(pose[3:6], pose[0:3])
    evidence = [CameraEvidence.build(RIG.cameras[c], RIG.cameras[c].world2cam @ root2world, obs[c])
                for c in sorted(obs)]
    mixed = [evidence[0], CameraEvidence(evidence[1].cam, evidence[1].root2cam, evidence[1].obs)]
    finger, angles = _hypotheses(rng, pose[6:])
    for model in (ObservationModel(HAND, prior=prior), ObservationModel(HAND, prior=prior, kernel="numpy")):
        for ev in (evidence, mixed):
            bare = [CameraEvidence(e.cam, e.root2cam, e.obs) for e in ev]
            total, terms = model.score(finger, angles, ev, image_terms=False)
            assert terms.keys() == {"tip", "prior"}
            np.testing.assert_array_equal(total, model.score(finger, angles, bare)[0])
            assert np.ptp(model.score(finger, angles, ev)[0] - total) > 1.0  # the images were left out


@pytest.mark.parametrize("orders", [1, 2, 4])
def test_posture_kernel_matches_numpy_reference(orders):
    """The prediction (eq 10) and prior terms of common/posture_kernel.py: the numpy
    reference's values to 1e-12, with the model's prior, a conditional one and none."""
    prior = load_default_prior()
    compiled = ObservationModel(HAND, prior=prior)
    reference = ObservationModel(HAND, prior=prior, kernel="numpy")
    assert compiled._posture_kernel is not None and reference._posture_kernel is None
    rng = np.random.default_rng(orders)
    finger, angles = _hypotheses(rng, prior.mean_rad, n=500)
    lim = HAND.limits_rad
    postures = rng.uniform(lim[..., 0], lim[..., 1], (orders, 5, 4))
    periods = np.linspace(0.0, 0.1, orders)
    if orders == 2:  # two equal extrapolations: logaddexp's equal-argument branch
        postures[1], periods[1] = postures[0], periods[0]
    prediction = Prediction(postures, periods)
    angles[5] = postures[0, finger[5]]  # on an extrapolation
    cond = prior.conditional(postures[0])
    both = {"prediction", "prior"}
    for pred, pri, keys in ((prediction, None, both), (prediction, cond, both), (None, None, {"prior"})):
        total_c, terms_c = compiled.score(finger, angles, [], pred, prior=pri)
        total_r, terms_r = reference.score(finger, angles, [], pred, prior=pri)
        assert terms_c.keys() == terms_r.keys() == keys
        for name in keys:
            np.testing.assert_allclose(terms_c[name], terms_r[name], rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(total_c, total_r, rtol=0, atol=1e-12)
        assert np.ptp(terms_r["prior"]) > 1.0  # the terms tell hypotheses apart
    bare_c, bare_r = ObservationModel(HAND), ObservationModel(HAND, kernel="numpy")
    assert bare_c.score(finger, angles, [], prediction)[1].keys() == {"prediction"}
    np.testing.assert_allclose(bare_c.score(finger, angles, [], prediction)[0],
                               bare_r.score(finger, angles, [], prediction)[0], rtol=0, atol=1e-12)


def test_switch_off_by_environment(monkeypatch):
    loader = KernelLoader(score_kernel._build, error_model=None)  # not loaded yet
    monkeypatch.setattr(score_kernel, "available", loader.available)
    monkeypatch.setattr(score_kernel, "_load", loader.get)
    monkeypatch.setenv("HANDTRACK_KERNEL", "numpy")
    assert not score_kernel.available()
    assert loader.error == "switched off by HANDTRACK_KERNEL=numpy"
    assert ObservationModel(HAND)._kernel is None
    with pytest.raises(ValueError, match="kernel"):
        ObservationModel(HAND, kernel="fortran")
