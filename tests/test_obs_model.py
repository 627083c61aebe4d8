"""The observation model (paper III-B-2, eqs 10, 12, 13): terms, prior, best-per-finger, batching."""

from __future__ import annotations

import dataclasses
import json
import re

import cv2
import numpy as np
import pytest

from common.geometry import pose_to_transform
from common.hand_model import HandModel, load_hand_model
from common.kinematics import POINT_RING
from common.obs_model import (
    CameraEvidence,
    ObservationModel,
    ObsModelConfig,
    PosturePrior,
    Prediction,
    best_per_finger,
    load_default_prior,
)
from common.observation import CameraObservation
from common.rig import default_sim_rig_path, load_rig
from sim.motion import GloveMotion, segment_start_ns

T0_NS = 1_800_000_000_000_000_000
INDEX = 1


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def cam():
    return load_rig(default_sim_rig_path()).cameras["cam0"]


@pytest.fixture(scope="module")
def scene(hand, cam):
    """A relaxed hand in front of cam0: (root2cam, (5, 4) true finger angles)."""
    m = GloveMotion(hand, seed=4)
    t = segment_start_ns(m, "relaxed", T0_NS) + 400_000_000
    pose = m.pose(t)
    root2cam = cam.world2cam @ pose_to_transform(pose[3:6], pose[0:3])
    return root2cam, pose[6:].reshape(5, 4)


@pytest.fixture(scope="module")
def model(hand) -> ObservationModel:
    """The terms exactly as eq 12 writes them (the occlusion-aware miss term off; tested below)."""
    return ObservationModel(hand, ObsModelConfig(occlusion_aware_tip=False))


def ring_px(model, cam, root2cam, finger, angles):
    pts = model.finger_points(np.atleast_1d(finger), np.atleast_2d(angles))
    cam_pts = pts @ root2cam[:3, :3].T + root2cam[:3, 3]
    return cam.project(cam_pts[:, POINT_RING])


def tip_obs(cam, centers, probs) -> CameraObservation:
    centers = np.asarray(centers, float).reshape(-1, 2)
    return CameraObservation(cam.cam_id, T0_NS, {}, centers, np.asarray(probs, float).reshape(-1, 5),
                             np.full(len(centers), np.nan))


def one_hot(f: int) -> np.ndarray:
    return np.eye(5)[f]


def flex_offsets(truth, offsets, dof: int = 1):
    """Hypotheses of the index finger: the truth with one DOF (default MCP flexion) changed by `offsets`."""
    a = np.repeat(truth[INDEX][None], len(offsets), axis=0)
    a[:, dof] += offsets
    return np.full(len(offsets), INDEX), a


# --- end effector ---------------------------------------------------------------------

def test_tip_term_peaks_at_the_feature_and_falls_with_distance(model, cam, scene):
    root2cam, truth = scene
    feature = ring_px(model, cam, root2cam, INDEX, truth[INDEX])[0]
    ev = CameraEvidence.build(cam, root2cam, tip_obs(cam, feature, one_hot(INDEX)))
    offsets = np.array([0.0, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32])
    finger, angles = flex_offsets(truth, offsets, dof=0)  # abduction: across the image here
    _, terms = model.score(finger, angles, [ev])
    tip = terms["tip"]
    d = np.linalg.norm(ring_px(model, cam, root2cam, finger, angles) - feature, axis=1)
    assert d[0] < 1e-9 and np.all(np.diff(d) > 0) and d[-1] > 4 * model.config.tip_sigma_px
    assert np.argmax(tip) == 0
    assert np.all(np.diff(tip) < 0)
    assert tip[-1] < 0.01 * tip[0]  # far from every feature: log(1 + ~0)


def test_tip_term_has_the_eq12_form(model, cam, scene):
    """log(1 + C sum_k w_k exp(-d_k^2 / 2 sigma^2)): exp(term) - 1 is Gaussian in d and additive."""
    root2cam, truth = scene
    sigma = model.config.tip_sigma_px
    base = ring_px(model, cam, root2cam, INDEX, truth[INDEX])[0]
    finger = np.array([INDEX])
    angles = truth[INDEX][None]

    def term(centers, probs):
        ev = CameraEvidence.build(cam, root2cam, tip_obs(cam, centers, probs))
        return model.score(finger, angles, [ev])[1]["tip"][0]

    d = np.array([0.0, 1.0, 2.0, 3.0, 5.0])
    g = np.array([np.expm1(term(base + [di, 0.0], one_hot(INDEX))) for di in d])
    C = g[0]
    assert C > 1.0
    assert np.allclose(g, C * np.exp(-d**2 / (2 * sigma**2)), rtol=1e-9)
    # The constant is the one eq 12 gives for the configured miss probability and clutter density.
    cfg = model.config
    assert C == pytest.approx(1.0 / (2 * np.pi * sigma**2 * cfg.tip_q * cfg.tip_lambda_per_px2), rel=1e-9)
    # Several features add inside the log.
    two = term(np.stack([base + [2.0, 0.0], base + [0.0, -3.0]]), np.stack([one_hot(INDEX)] * 2))
    assert np.expm1(two) == pytest.approx(np.expm1(term(base + [2.0, 0.0], one_hot(INDEX)))
                                          + np.expm1(term(base + [0.0, -3.0], one_hot(INDEX))), rel=1e-9)


def test_no_tip_features_no_tip_term(model, cam, scene):
    root2cam, truth = scene
    finger, angles = flex_offsets(truth, np.linspace(-0.3, 0.3, 7))
    total, terms = model.score(finger, angles, [CameraEvidence.build(cam, root2cam, tip_obs(cam, [], []))])
    assert "tip" not in terms
    assert total.shape == (7,) and np.all(total == total[0])  # nothing distinguishes the hypotheses


def test_tip_feature_of_another_finger_contributes_nothing(model, cam, scene):
    root2cam, truth = scene
    feature = ring_px(model, cam, root2cam, INDEX, truth[INDEX])[0]
    finger, angles = np.array([INDEX]), truth[INDEX][None]

    def tip_for(probs):
        ev = CameraEvidence.build(cam, root2cam, tip_obs(cam, feature, probs))
        return model.score(finger, angles, [ev])[1]["tip"][0]

    own = tip_for(one_hot(INDEX))
    other = tip_for(one_hot(2))  # labelled middle, lying exactly on the index ring
    half = tip_for(0.5 * one_hot(INDEX) + 0.5 * one_hot(2))
    assert own > 3.0
    assert abs(other) < 1e-12
    assert other < half < own
    assert np.expm1(half) == pytest.approx(0.5 * np.expm1(own), rel=1e-9)


# --- edges and silhouette ---------------------------------------------------------------

def projected_finger(model, cam, root2cam, finger, angles):
    """Per link: axis endpoints (2, 2) px, unit normal (2,), radius px at both ends (2,) —
    the same projection the model samples."""
    pts = model.finger_points(np.array([finger]), angles[None])[0]
    pc = pts @ root2cam[:3, :3].T + root2cam[:3, 3]
    out = []
    for link in range(3):
        a, b = pc[link], pc[link + 1]
        pa, pb = cam.project(a), cam.project(b)
        t = (pb - pa) / np.linalg.norm(pb - pa)
        normal = np.array([-t[1], t[0]])
        r = model.hand.link_radii_m[finger, link]
        radius = cam.fx * r / np.array([a[2], b[2]])
        out.append((np.stack([pa, pb]), normal, radius))
    return out


def draw_outline(model, cam, root2cam, finger, angles) -> np.ndarray:
    img = np.zeros((cam.height_px, cam.width_px), np.uint8)
    for (pa, pb), normal, radius in projected_finger(model, cam, root2cam, finger, angles):
        for side in (-1.0, 1.0):
            p0 = pa + side * radius[0] * normal
            p1 = pb + side * radius[1] * normal
            cv2.line(img, tuple(int(v) for v in np.rint(p0)), tuple(int(v) for v in np.rint(p1)), 1, 1)
    return img


def draw_silhouette(model, cam, root2cam, finger, angles) -> np.ndarray:
    img = np.zeros((cam.height_px, cam.width_px), np.uint8)
    for (pa, pb), normal, radius in projected_finger(model, cam, root2cam, finger, angles):
        quad = np.stack([pa + radius[0] * normal, pb + radius[1] * normal,
                         pb - radius[1] * normal, pa - radius[0] * normal])
        cv2.fillPoly(img, [np.rint(quad).astype(np.int32)], 1)
    return img


def shifted(cam, dx_px: float):
    """The same camera with the principal point moved: every projection moves dx px along x."""
    K = np.array(cam.K)
    K[0, 2] += dx_px
    return dataclasses.replace(cam, K=K)


def image_obs(cam, edges=None, mask=None) -> CameraObservation:
    return CameraObservation(cam.cam_id, T0_NS, roi_xywh_px=(0, 0, cam.width_px, cam.height_px),
                             hand_mask=mask, edges=edges)


def finger_runs_vertically(model, cam, root2cam, angles) -> bool:
    """The finger's first two links run mostly along the image y axis."""
    links = projected_finger(model, cam, root2cam, INDEX, angles)
    d = np.concatenate([(pb - pa)[None] for (pa, pb), _, _ in links[:2]])
    return bool(np.all(np.abs(d[:, 1]) > 2 * np.abs(d[:, 0])))


def test_edge_term_prefers_the_outline_on_the_drawn_edges(model, cam, scene):
    root2cam, truth = scene
    angles = truth[INDEX]
    assert finger_runs_vertically(model, cam, root2cam, angles)  # so an x shift is across the finger
    edges = draw_outline(model, cam, root2cam, INDEX, angles)
    assert edges.sum() > 50
    obs = image_obs(cam, edges=edges)
    finger = np.array([INDEX])
    score = {dx: model.score(finger, angles[None], [CameraEvidence.build(shifted(cam, dx), root2cam, obs)])[1]
             for dx in (-5.0, -2.0, 0.0, 2.0, 5.0)}
    assert "silhouette" not in score[0.0]
    edge = {dx: s["edge"][0] for dx, s in score.items()}
    assert edge[0.0] > edge[5.0] and edge[0.0] > edge[-5.0]
    assert edge[0.0] > edge[2.0] > edge[5.0]
    assert edge[0.0] > edge[-2.0] > edge[-5.0]
    # On an empty edge map every hypothesis scores log(1 + 0) = 0 per sample.
    blank = image_obs(cam, edges=np.zeros_like(edges))
    blank_ev = CameraEvidence.build(cam, root2cam, blank)
    assert model.score(finger, angles[None], [blank_ev])[1]["edge"][0] == 0.0
    # A wrong posture (5 px off at the fingertip or more) also scores lower.
    wrong = angles + np.array([0.0, 0.15, 0.0, 0.0])
    e_wrong = model.score(finger, wrong[None], [CameraEvidence.build(cam, root2cam, obs)])[1]["edge"][0]
    assert e_wrong < edge[0.0]


def test_silhouette_term_prefers_the_axis_inside_the_mask(model, cam, scene):
    root2cam, truth = scene
    angles = truth[INDEX]
    mask = draw_silhouette(model, cam, root2cam, INDEX, angles)
    obs = image_obs(cam, mask=mask)
    finger = np.array([INDEX])
    radius_px = min(float(r.min()) for _, _, r in projected_finger(model, cam, root2cam, INDEX, angles))

    def sil(dx):
        ev = CameraEvidence.build(shifted(cam, dx), root2cam, obs)
        total, terms = model.score(finger, angles[None], [ev])
        assert "edge" not in terms and "tip" not in terms
        return terms["silhouette"][0]

    cfg = model.config
    n = 3 * cfg.samples_per_link
    p = cfg.silhouette_inside_prob
    assert sil(0.0) == pytest.approx(n * np.log(p))  # every axis sample on the glove segment
    far = 2.0 * radius_px + 2.0
    assert sil(far) == pytest.approx(n * np.log(1 - p))  # none
    assert sil(-far) == pytest.approx(n * np.log(1 - p))
    assert sil(0.0) >= sil(5.0) >= sil(far)
    assert sil(0.0) > sil(radius_px + 1.5)


def test_edges_and_mask_are_read_inside_the_roi(model, cam, scene):
    """The maps cover only the ROI; pixel lookups subtract its origin."""
    root2cam, truth = scene
    angles = truth[INDEX]
    full = draw_silhouette(model, cam, root2cam, INDEX, angles)
    ys, xs = np.nonzero(full)
    x0, y0 = int(xs.min()) - 10, int(ys.min()) - 10
    w, h = int(xs.max()) + 10 - x0, int(ys.max()) + 10 - y0
    crop = full[y0:y0 + h, x0:x0 + w].copy()
    obs = CameraObservation(cam.cam_id, T0_NS, roi_xywh_px=(x0, y0, w, h), hand_mask=crop)
    ev = CameraEvidence.build(cam, root2cam, obs)
    sil = model.score(np.array([INDEX]), angles[None], [ev])[1]["silhouette"][0]
    cfg = model.config
    assert sil == pytest.approx(3 * cfg.samples_per_link * np.log(cfg.silhouette_inside_prob))


# --- prediction and prior -----------------------------------------------------------------

def test_prediction_term_peaks_at_the_prediction(model, cam, scene):
    root2cam, truth = scene
    predicted = truth.copy()
    offsets = np.linspace(-0.3, 0.3, 13)
    finger, angles = flex_offsets(truth, offsets)
    ev = CameraEvidence.build(cam, root2cam, tip_obs(cam, [], []))

    def pred_term(periods):
        pred = Prediction(np.repeat(predicted[None], len(periods), axis=0), np.asarray(periods, float))
        return model.score(finger, angles, [ev], pred)[1]["prediction"]

    for periods in ([0.0], [0.033, 0.066, 0.1, 0.133]):
        term = pred_term(periods)
        assert np.argmax(term) == 6
        assert np.all(np.diff(term[:7]) > 0) and np.all(np.diff(term[6:]) < 0)
        assert np.allclose(term, term[::-1])
    # One normal: -0.5 d^2 / sigma^2 + const, sigma = sigma0 at a zero period.
    t0 = pred_term([0.0])
    s0 = model.config.prediction_sigma_rad
    assert np.allclose(t0 - t0[6], -0.5 * offsets**2 / s0**2)
    # A longer extrapolation period is less sure: the term falls off more slowly.
    t_long = pred_term([0.3])
    assert (t_long[6] - t_long[0]) < (t0[6] - t0[0])
    # A mixture over the orders: one mode at each extrapolation (0 and +0.25 rad, 3 sigma apart).
    other = predicted.copy()
    other[INDEX, 1] += 0.25
    two_orders = Prediction(np.stack([predicted, other]), np.zeros(2))
    mix = model.score(finger, angles, [ev], two_orders)[1]["prediction"]
    at_0, at_025 = 6, 11
    assert mix[at_0] > mix[8] and mix[at_025] > mix[9]
    assert mix[at_0] == pytest.approx(mix[at_025])
    assert mix[at_0] > mix[0] and mix[at_025] > mix[12]


def test_no_prediction_no_prior_no_evidence_scores_zero(model, cam, scene):
    root2cam, truth = scene
    finger, angles = flex_offsets(truth, np.linspace(-0.2, 0.2, 5))
    total, terms = model.score(finger, angles, [])
    assert terms == {} and np.array_equal(total, np.zeros(5))
    empty = Prediction(np.zeros((0, 5, 4)), np.zeros(0))
    assert "prediction" not in model.score(finger, angles, [], empty)[1]


def gaussian_samples(rng, n=40000):
    mean = rng.uniform(-0.3, 0.8, (5, 4))
    A = rng.normal(0, 0.15, (5, 4, 4))
    cov = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(4)
    x = np.stack([rng.multivariate_normal(mean[f], cov[f], n) for f in range(5)], axis=1)  # (n, 5, 4)
    return mean, cov, x


def test_posture_prior_fit_recovers_mean_and_covariance():
    rng = np.random.default_rng(42)
    mean, cov, x = gaussian_samples(rng)
    floor = 0.02
    prior = PosturePrior.fit(x.reshape(-1, 20), source="synthetic", floor_rad=floor)
    assert prior.mean_rad.shape == (5, 4) and prior.precision.shape == (5, 4, 4)
    assert np.allclose(prior.mean_rad, mean, atol=0.01)
    est_cov = np.linalg.inv(prior.precision) - floor**2 * np.eye(4)
    assert np.allclose(est_cov, cov, atol=0.01 * np.abs(cov).max() + 0.003)
    # log_prob is the normalised Gaussian density of each finger.
    f = np.arange(5)
    pts = mean + 0.1
    c = cov + floor**2 * np.eye(4)
    d = pts - mean
    expected = [-0.5 * (4 * np.log(2 * np.pi) + np.linalg.slogdet(c[i])[1]
                        + d[i] @ np.linalg.solve(c[i], d[i])) for i in range(5)]
    assert np.allclose(prior.log_prob(f, pts), expected, atol=0.05)
    assert np.all(prior.log_prob(f, prior.mean_rad) > prior.log_prob(f, pts))
    with pytest.raises(ValueError, match="at least 10"):
        PosturePrior.fit(x[:5])


def test_posture_prior_save_load_round_trip(tmp_path):
    _, _, x = gaussian_samples(np.random.default_rng(1), n=500)
    prior = PosturePrior.fit(x, source="synthetic, seed 1")
    path = tmp_path / "prior.json"
    prior.save(path)
    back = PosturePrior.load(path)
    assert back.source == "synthetic, seed 1"
    assert np.array_equal(back.mean_rad, prior.mean_rad)
    assert np.array_equal(back.precision, prior.precision)
    assert np.array_equal(back.log_norm, prior.log_norm)
    q = np.random.default_rng(2).uniform(-0.2, 1.0, (30, 4))
    f = np.arange(30) % 5
    assert np.array_equal(back.log_prob(f, q), prior.log_prob(f, q))
    # Also loads from a str path.
    assert np.array_equal(PosturePrior.load(str(path)).mean_rad, prior.mean_rad)


def test_posture_prior_conditional_is_the_gaussian_regression_on_the_other_fingers():
    rng = np.random.default_rng(5)
    n = 4000
    base = rng.normal(0.5, 0.4, (n, 1))  # one shared curl drives every finger
    x = base[:, :, None] * np.linspace(0.6, 1.4, 4)[None, None] + rng.normal(0, 0.05, (n, 5, 4))
    prior = PosturePrior.fit(x.reshape(n, 20), floor_rad=0.02)
    assert prior.has_joint and prior.joint_cov.shape == (20, 20)
    # The per-finger Gaussians are the joint's diagonal blocks.
    for f in range(5):
        block = prior.joint_cov[4 * f:4 * f + 4, 4 * f:4 * f + 4]
        assert np.allclose(np.linalg.inv(prior.precision[f]), block)
    now = prior.mean_rad + 0.3  # every finger curled 0.3 rad past the mean
    cond = prior.conditional(now)
    assert not cond.has_joint
    C, mu = prior.joint_cov, prior.mean_rad.reshape(20)
    own, rest = np.arange(12, 16), np.r_[0:12, 16:20]
    dev_rest = now.reshape(20)[rest] - mu[rest]
    expected = mu[own] + C[np.ix_(own, rest)] @ np.linalg.solve(C[np.ix_(rest, rest)], dev_rest)
    assert np.allclose(cond.mean_rad[3], expected)
    # The others move the hidden finger with them, and pin it down far tighter than its own prior.
    assert np.all(cond.mean_rad - prior.mean_rad > 0.15)
    assert np.all(np.linalg.det(cond.precision) > 100 * np.linalg.det(prior.precision))
    f = np.arange(5)
    assert np.all(cond.log_prob(f, cond.mean_rad) > cond.log_prob(f, prior.mean_rad))


def test_posture_prior_joint_part_survives_save_and_load(tmp_path):
    _, _, x = gaussian_samples(np.random.default_rng(3), n=500)
    prior = PosturePrior.fit(x)
    path = tmp_path / "prior.json"
    prior.save(path)
    assert json.loads(path.read_text())["version"] == 2
    back = PosturePrior.load(path)
    assert np.array_equal(back.joint_cov, prior.joint_cov)
    now = prior.mean_rad - 0.1
    assert np.allclose(back.conditional(now).mean_rad, prior.conditional(now).mean_rad)
    # A version 1 file (per-finger Gaussians only) loads and says what it lacks.
    v1 = PosturePrior(prior.mean_rad, prior.precision, prior.log_norm, "v1")
    v1.save(path)
    assert json.loads(path.read_text())["version"] == 1
    old = PosturePrior.load(path)
    assert not old.has_joint
    with pytest.raises(ValueError, match="no joint covariance"):
        old.conditional(now)
    # A joint covariance that is no covariance is refused with the file's name.
    data = json.loads(json.dumps({**json.loads(path.read_text()), "version": 2,
                                  "joint_cov_rad2": (-np.eye(20)).tolist()}))
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="prior.json.*positive definite"):
        PosturePrior.load(path)


@pytest.mark.parametrize("text", ["{not json", json.dumps({"kind": "something else"}),
                                  json.dumps({"kind": "handtrack.posture_prior", "mean_rad": [1, 2]}),
                                  json.dumps({"kind": "handtrack.posture_prior", "version": 1,
                                              "mean_rad": [[0] * 4] * 5, "precision": [[1, 2]],
                                              "log_norm": [0] * 5}),
                                  json.dumps([1, 2, 3])])
def test_posture_prior_load_of_a_bad_file_names_the_file(tmp_path, text):
    path = tmp_path / "broken_prior.json"
    path.write_text(text)
    with pytest.raises(ValueError, match="broken_prior.json"):
        PosturePrior.load(path)


def test_posture_prior_load_of_a_missing_file_raises_value_error(tmp_path):
    with pytest.raises(ValueError, match="missing.json"):
        PosturePrior.load(tmp_path / "missing.json")


def test_default_prior_loads_and_is_not_fitted_on_the_evaluation_seed(hand):
    prior = load_default_prior()
    assert prior.mean_rad.shape == (5, 4)
    assert prior.source
    assert not re.search(r"seed\s*7(?!\d)", prior.source), prior.source
    assert prior.has_joint  # the tracker's coupled refinement needs it
    # A plausible posture prior: symmetric positive-definite precisions, means inside the limits.
    assert np.allclose(prior.precision, np.swapaxes(prior.precision, 1, 2))
    assert np.all(np.linalg.eigvalsh(prior.precision) > 0)
    lim = hand.limits_rad
    assert np.all(prior.mean_rad >= lim[..., 0]) and np.all(prior.mean_rad <= lim[..., 1])
    # The open hand (the start posture) and a fist are both plausible; an impossible bend is not.
    f = np.arange(5)
    open_hand = prior.log_prob(f, np.zeros((5, 4)))
    bent_back = prior.log_prob(f, np.tile([0.0, -1.5, 1.7, -1.4], (5, 1)))
    assert np.all(open_hand > bent_back + 10)


# --- best per finger, batching ---------------------------------------------------------------

def test_best_per_finger_picks_the_argmax_and_minus_one_for_missing():
    finger = np.array([3, 0, 0, 3, 1, 0, 3, 1])
    score = np.array([0.5, -2.0, 4.0, 7.0, -1.0, 3.9, -9.0, -0.5])
    best = best_per_finger(finger, score)
    assert best.tolist() == [2, 7, -1, 3, -1]
    rng = np.random.default_rng(0)
    for _ in range(20):
        finger = rng.integers(0, 5, 40)
        score = rng.normal(size=40)
        best = best_per_finger(finger, score)
        for f in range(5):
            rows = np.nonzero(finger == f)[0]
            if len(rows) == 0:
                assert best[f] == -1
            else:
                assert best[f] == rows[np.argmax(score[rows])]
    assert best_per_finger(np.zeros(0, np.int64), np.zeros(0)).tolist() == [-1] * 5


def test_score_is_vectorised_and_equals_row_by_row(hand, cam, scene):
    root2cam, truth = scene
    model = ObservationModel(hand, ObsModelConfig(), prior=load_default_prior())
    rig = load_rig(default_sim_rig_path())
    cam1 = rig.cameras["cam1"]
    root2cam1 = cam1.world2cam @ cam.cam2world @ root2cam
    rng = np.random.default_rng(5)
    H = 60
    finger = rng.integers(0, 5, H)
    angles = truth[finger] + rng.normal(0, 0.1, (H, 4))
    feats = ring_px(model, cam, root2cam, np.arange(5), truth) + rng.normal(0, 1.0, (5, 2))
    probs = 0.8 * np.eye(5) + 0.05
    edges = draw_outline(model, cam, root2cam, INDEX, truth[INDEX])
    mask = draw_silhouette(model, cam, root2cam, INDEX, truth[INDEX])
    obs0 = CameraObservation("cam0", T0_NS, {}, feats, probs, np.full(5, np.nan),
                             (0, 0, cam.width_px, cam.height_px), mask, edges)
    feats1 = ring_px(model, cam1, root2cam1, np.arange(5), truth)
    obs1 = tip_obs(cam1, feats1, np.eye(5))
    evidence = [CameraEvidence.build(cam, root2cam, obs0), CameraEvidence.build(cam1, root2cam1, obs1)]
    pred = Prediction(np.stack([truth, truth + 0.05, truth - 0.05]), np.array([0.033, 0.066, 0.1]))
    total, terms = model.score(finger, angles, evidence, pred)
    assert total.shape == (H,)
    assert set(terms) == {"tip", "edge", "silhouette", "prediction", "prior"}
    assert all(v.shape == (H,) for v in terms.values())
    assert np.all(np.isfinite(total))
    assert np.allclose(total, sum(terms.values()))  # unit weights: eq 13 in log space
    for i in (0, 17, 59):
        t_i, _ = model.score(finger[i:i + 1], angles[i:i + 1], evidence, pred)
        assert t_i.shape == (1,)
        assert t_i[0] == pytest.approx(total[i], rel=1e-10, abs=1e-10)
    # Weights scale their terms.
    heavy = ObservationModel(hand, ObsModelConfig().replace(weight_tip=3.0), prior=model.prior)
    t3, terms3 = heavy.score(finger, angles, evidence, pred)
    assert np.allclose(t3 - total, 2.0 * terms3["tip"])


def test_occlusion_aware_tip_term_penalises_a_shown_ring_that_was_not_detected(hand, cam, scene):
    root2cam, truth = scene
    aware = ObservationModel(hand, ObsModelConfig(occlusion_aware_tip=True))
    finger = np.array([INDEX, INDEX])
    shown = truth[INDEX].copy()
    curled = np.array([0.0, 1.5, 1.7, 1.1])  # the ring curls in towards the palm
    obs = CameraEvidence.build(cam, root2cam, tip_obs(cam, [], []))
    _, terms = aware.score(finger, np.stack([shown, curled]), [obs])
    pts = aware.finger_points(finger, np.stack([shown, curled]))
    from common.geometry import invert_transform
    from common.obs_model import _behind_palm

    hidden = _behind_palm(invert_transform(root2cam)[None, :3, 3], pts[:, 4], hand)[0]
    # No feature detected: a hypothesis that shows its ring pays log q, a hidden ring pays nothing.
    expected = np.where(hidden, 0.0, np.log(aware.config.tip_q))
    assert np.allclose(terms["tip"], expected)
    assert not hidden[0]


def test_behind_palm_line_of_sight(hand, cam, scene):
    from common.geometry import invert_transform
    from common.obs_model import _behind_palm

    root2cam, _ = scene
    lo, hi = hand.palm_box_root
    centre = (lo + hi) / 2
    cam_root = invert_transform(root2cam)[:3, 3]
    behind = centre + 0.5 * (centre - cam_root)  # beyond the palm, on the camera's line of sight
    in_front = centre + 0.5 * (cam_root - centre)  # between the camera and the palm
    beside = centre + np.array([0.0, 0.2, 0.0])
    points = np.stack([behind, in_front, beside])
    assert _behind_palm(cam_root[None], points, hand).tolist() == [[True, False, False]]
    # Several cameras at once: from the far side the palm hides what is in front of it.
    far_side = centre + 2 * (centre - cam_root)
    assert _behind_palm(np.stack([cam_root, far_side]), points, hand)[1].tolist() == [False, True, False]


def test_fit_prior_command_writes_a_joint_prior(tmp_path, capsys):
    from services.eval.cli import main

    out = tmp_path / "prior.json"
    assert main(["fit-prior", "--out", str(out), "--frames", "900", "--seed", "1000",
                 "--components", "4"]) == 0
    assert "seed 1000" in capsys.readouterr().out
    prior = PosturePrior.load(out)
    assert prior.has_joint and "seed 1000" in prior.source
    assert prior.mixture is not None and len(prior.mixture[0]) == 4
    # The simulated glove curls the ring with the middle and little fingers: given those two
    # curled, the ring's conditional mean is curled far beyond its own mean.
    fist = prior.mean_rad.copy()
    fist[2] = fist[4] = [0.0, 1.3, 1.5, 1.0]
    ring_pip = 2
    assert prior.conditional(fist).mean_rad[3, ring_pip] > prior.mean_rad[3, ring_pip] + 0.3
    assert main(["fit-prior", "--out", str(out), "--frames", "5"]) == 2  # too few postures: a clear error
    assert "at least 10" in capsys.readouterr().err


def _mixture_log_density(x: np.ndarray, w: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> float:
    """log sum_k w_k N(x; mu_k, cov_k), term by term (the reference for the mixture's conditionals)."""
    terms = [np.log(wk) - 0.5 * (len(x) * np.log(2 * np.pi) + np.linalg.slogdet(ck)[1]
                                 + (x - mk) @ np.linalg.solve(ck, x - mk))
             for wk, mk, ck in zip(w, mu, cov, strict=True)]
    return float(np.logaddexp.reduce(terms))


def test_posture_mixture_conditionals_are_the_joint_mixture_s(tmp_path):
    # Four postures the fingers take together: all open, all curled, "victory" (index and
    # middle open, ring and little curled), "call" (little open, the rest curled): no linear
    # function of the others gives the ring.
    rng = np.random.default_rng(11)
    open_, curled = np.zeros((5, 4)), np.tile([0.0, 1.3, 1.5, 1.0], (5, 1))
    victory = np.concatenate([curled[:1], open_[1:3], curled[3:]])
    call = np.concatenate([curled[:4], open_[4:]])
    x = np.concatenate([np.repeat(p[None], 600, axis=0) for p in (open_, curled, victory, call)])
    x = x.reshape(-1, 20) + rng.normal(0, 0.03, (2400, 20))
    prior = PosturePrior.fit(x, components=4, mixture_floor_rad=0.05)
    w, mu, cov = prior.mixture
    assert np.allclose(np.sort(w), 1 / 4, atol=0.01)
    assert min(np.abs(mu - victory.reshape(20)).max(axis=1)) < 0.02
    # The ring hidden, the others as in "victory": the heaviest mode is the curled ring, the
    # next one far behind (tests/test_tracker.py shows one Gaussian's conditional failing).
    ring = 3
    given = np.arange(5) != ring
    mix = prior.conditional_mixture(victory, given)
    assert np.abs(mix.modes(1)[ring, 0] - victory[ring]).max() < 0.03
    assert np.sort(mix.log_weight[ring])[-2] < np.log(1e-6)
    # Its density is the joint mixture's over the given fingers' marginal, to rounding.
    g = np.repeat(given, 4)
    for q in (victory[ring], open_[ring], victory[ring] + 0.2):
        full = victory.copy()
        full[ring] = q
        expected = (_mixture_log_density(full.reshape(20), w, mu, cov)
                    - _mixture_log_density(full.reshape(20)[g], w, mu[:, g], cov[:, g][:, :, g]))
        assert abs(mix.log_prob(np.array([ring]), q[None])[0] - expected) < 1e-9
    # Two fingers hidden: each one's rows are the block conditional's marginal (not conditioned
    # on the other hidden finger's guess); each finger given all others is the leave-one-out.
    given2 = given & (np.arange(5) != 4)
    mix2 = prior.conditional_mixture(victory, given2)
    each = prior.conditional_mixture_each(victory)
    g2 = np.repeat(given2, 4)
    keep = g2 | (np.repeat(np.arange(5), 4) == ring)
    for q in (victory[ring], open_[ring]):
        full = victory.copy()
        full[ring] = q
        expected = (_mixture_log_density(full.reshape(20)[keep], w, mu[:, keep], cov[:, keep][:, :, keep])
                    - _mixture_log_density(full.reshape(20)[g2], w, mu[:, g2], cov[:, g2][:, :, g2]))
        assert abs(mix2.log_prob(np.array([ring]), q[None])[0] - expected) < 1e-9
        f = np.array([ring])
        assert abs(each.log_prob(f, q[None])[0] - mix.log_prob(f, q[None])[0]) < 1e-9
    # Version 3 files keep the mixture; a broken one is refused with the file's name.
    path = tmp_path / "prior.json"
    prior.save(path)
    assert json.loads(path.read_text())["version"] == 3
    back = PosturePrior.load(path)
    assert all(np.allclose(a, b, rtol=1e-9, atol=0)  # the weights renormalised on loading
               for a, b in zip(back.mixture, prior.mixture, strict=True))
    data = json.loads(path.read_text())
    data["mixture"]["weights"][0] = -1.0
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="prior.json.*mixture"):
        PosturePrior.load(path)
    with pytest.raises(ValueError, match="no mixture"):
        PosturePrior.fit(x).conditional_mixture(victory, given)


def test_compiled_mixture_conditionals_match_the_numpy_reference():
    """common/mixture_kernel.py's loops give the numpy reference's conditionals and densities
    (the shipped prior's 16 components, random postures and given patterns) to 1e-9."""
    from common import mixture_kernel

    if not mixture_kernel.available():
        pytest.skip(f"mixture kernel unavailable: {mixture_kernel._LOADER.error}")
    prior = load_default_prior()
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = prior.mean_rad + 0.3 * rng.standard_normal((5, 4))
        given = rng.random(5) < 0.6
        finger = rng.integers(0, 5, 40)
        angles = x[finger] + 0.1 * rng.standard_normal((40, 4))
        for got, ref in ((prior.conditional_mixture_each(x), prior._conditional_mixture_each_numpy(x)),
                         (prior.conditional_mixture(x, given), prior._conditional_mixture_numpy(x, given))):
            for name in ("log_weight", "mean_rad", "precision", "log_norm"):
                a, b = getattr(got, name), getattr(ref, name)
                assert a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-9), name
            lp = got.log_prob(finger, angles)
            ref_lp = ref._log_prob_numpy(finger, angles)
            assert np.isfinite(lp).all() and np.allclose(lp, ref_lp, rtol=0, atol=1e-9)
            top = np.argsort(-got.log_weight, axis=1)[:, :2]
            assert np.array_equal(top, np.argsort(-ref.log_weight, axis=1)[:, :2])
            assert np.allclose(got.modes(2), ref.modes(2), rtol=0, atol=1e-12)
