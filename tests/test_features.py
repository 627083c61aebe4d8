"""Camera-agent feature extraction on real rendered frames (renderer + OpenCV, no mocks)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from sim_poses import facing_pose

from common.geometry import matrix_to_rotvec
from common.hand_model import FINGERS, load_hand_model
from common.messages import decode_mask_png, encode_mask_png
from common.rig import load_rig
from services.camera_agent.features import (
    BLOB_FEATURE_NAMES,
    FeatureConfig,
    FeatureExtractor,
    refine_corners_ls,
)
from services.camera_agent.ring_classifier import (
    N_CLASSES,
    ModelFileError,
    RingClassifier,
    default_classifier_path,
)
from sim import render as R
from sim.motion import POSTURES
from sim.sequence import blob_truth, default_rig_path, dolly_camera, render_sequence


@pytest.fixture(scope="module")
def hand():
    return load_hand_model()


@pytest.fixture(scope="module")
def rig():
    return load_rig(default_rig_path())


@pytest.fixture(scope="module")
def classifier():
    return RingClassifier.load(default_classifier_path())


@pytest.fixture(scope="module")
def extractor(hand, classifier):
    return FeatureExtractor(hand, classifier)


@pytest.fixture(scope="module")
def scene():
    return R.Scene(seed=5)


def frontal_frame(rig, hand, scene, distance_m: float, posture: str = "spread", rng: int = 3):
    cam = dolly_camera(rig.cameras["cam0"], distance_m)
    pose = facing_pose(cam.cam2world[:3, 3], POSTURES[posture])
    return cam, scene.render(pose, cam, hand, rng=rng)


def side_px(corners: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))


# ----------------------------------------------------------------------------- markers


def test_marker_corners_close_frontal_view(rig, hand, scene, extractor):
    cam, res = frontal_frame(rig, hand, scene, 0.35)
    assert res.marker_visible[0] and side_px(res.marker_corners_px[0]) > 40
    obs, _dbg = extractor.extract(res.image_bgr, cam.cam_id, 123)
    assert set(obs.markers) == {0}
    err = np.linalg.norm(obs.markers[0] - res.marker_corners_px[0], axis=1)
    assert np.all(err < 0.5), err
    assert obs.t_capture_ns == 123 and obs.cam_id == cam.cam_id


def test_paper_least_squares_corners_close_view(rig, hand, scene):
    cam, res = frontal_frame(rig, hand, scene, 0.4, posture="open", rng=4)
    truth = res.marker_corners_px[0]
    ex = FeatureExtractor(hand, None, FeatureConfig(corner_refinement="paper_ls"))
    refined, rough = ex.detect_markers(res.image_bgr)
    assert np.all(np.linalg.norm(refined[0] - truth, axis=1) < 0.3)
    # the refinement itself, from OpenCV's unrefined polygon corners on the full grey image
    grey = cv2.cvtColor(res.image_bgr, cv2.COLOR_BGR2GRAY)
    own = refine_corners_ls(grey, rough[0], ex.config)
    assert own is not None
    assert np.all(np.linalg.norm(own - truth, axis=1) < 0.3)
    assert np.linalg.norm(rough[0] - truth, axis=1).max() > np.linalg.norm(own - truth, axis=1).max()


@pytest.mark.parametrize("method", ["subpix", "contour", "apriltag", "none"])
def test_opencv_refinements_selectable(rig, hand, scene, method):
    cam, res = frontal_frame(rig, hand, scene, 0.4, posture="open", rng=4)
    ex = FeatureExtractor(hand, None, FeatureConfig(corner_refinement=method))
    found, _ = ex.detect_markers(res.image_bgr)
    assert np.all(np.linalg.norm(found[0] - res.marker_corners_px[0], axis=1) < 1.5)


def test_bad_corner_refinement_name():
    with pytest.raises(ValueError, match="corner_refinement"):
        FeatureConfig(corner_refinement="magic")


# ----------------------------------------------------------------------------- rings


def test_open_hand_rings_detected_and_classified(rig, hand, scene, extractor):
    cam, res = frontal_frame(rig, hand, scene, 0.45, posture="spread", rng=6)
    assert np.all(res.ring_visible_px >= 30), res.ring_visible_px
    obs, _dbg = extractor.extract(res.image_bgr, cam.cam_id, 0)
    assert obs.n_tips == len(FINGERS)
    assert obs.tip_probs.shape == (5, 5) and np.allclose(obs.tip_probs.sum(axis=1), 1.0)
    pred = np.argmax(obs.tip_probs, axis=1)
    assert sorted(pred.tolist()) == list(range(5))
    for k, f in enumerate(pred):
        assert np.linalg.norm(obs.tip_centers_px[k] - res.ring_centroid_px[f]) < 2.0
        assert obs.tip_probs[k, f] > 0.8
        assert 0.5 * res.ring_visible_px[f] < obs.tip_areas_px[k] < 2.0 * res.ring_visible_px[f]


def test_background_only_frame_has_no_features(rig, extractor):
    cam = rig.cameras["cam1"]
    for seed in (5, 9):
        bg = R.make_background(cam.width_px, cam.height_px, R.background_seed(seed, cam.cam_id))
        img = R._add_noise(bg, 2.0, np.random.default_rng(seed))
        obs, _dbg = extractor.extract(img, cam.cam_id, 0)
        assert obs.markers == {}
        assert obs.n_tips == 0


def test_clutter_robustness_precision(hand, rig, extractor):
    """A short dollied sequence on unseen backgrounds (seed 23): detections are rings."""
    n_det = n_on_ring = n_visible = n_found = 0
    for ef in render_sequence(hand, 23, 8, rig):
        obs, dbg = extractor.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
        truth = blob_truth(dbg, ef.render.labels)[dbg.blob_kept] if len(dbg.blob_kept) else np.zeros(0, int)
        n_det += len(truth)
        n_on_ring += int(np.sum(truth < 5))
        visible = ef.render.ring_visible_px >= 8
        n_visible += int(visible.sum())
        n_found += len(set(truth[truth < 5].tolist()) & set(np.flatnonzero(visible).tolist()))
    assert n_det >= 20
    assert n_on_ring / n_det >= 0.9
    assert n_found / n_visible >= 0.85


# ----------------------------------------------------------------------------- evidence


def test_evidence_maps_are_binary_roi_sized(rig, hand, scene, extractor):
    cam, res = frontal_frame(rig, hand, scene, 0.5, posture="relaxed", rng=8)
    obs, _dbg = extractor.extract(res.image_bgr, cam.cam_id, 0)
    x, y, w, h = obs.roi_xywh_px
    assert 0 <= x and 0 <= y and x + w <= cam.width_px and y + h <= cam.height_px
    for m in (obs.hand_mask, obs.edges):
        assert m.dtype == np.uint8 and m.shape == (h, w)
        assert set(np.unique(m).tolist()) <= {0, 1}
        assert np.array_equal(decode_mask_png(encode_mask_png(m), (h, w)), m)  # what gets published
    truth = res.hand_mask
    assert truth[y:y + h, x:x + w].sum() > 0.99 * truth.sum()  # the ROI holds the hand
    t = truth[y:y + h, x:x + w]
    inter = np.count_nonzero(t & (obs.hand_mask > 0))
    assert inter / t.sum() > 0.85 and inter / obs.hand_mask.sum() > 0.85
    assert 0.01 < obs.edges.mean() < 0.5


# ----------------------------------------------------------------------------- classifier


def test_classifier_save_load_round_trip(tmp_path, classifier, rig, hand, scene):
    cam, res = frontal_frame(rig, hand, scene, 0.45, posture="spread", rng=6)
    _obs, dbg = FeatureExtractor(hand, None).extract(res.image_bgr, cam.cam_id, 0)
    feats = dbg.blob_features
    assert feats.shape[1] == len(BLOB_FEATURE_NAMES) and len(feats) >= 5
    path = tmp_path / "model.yml.gz"
    classifier.save(path)
    again = RingClassifier.load(path)
    p0, p1 = classifier.predict_proba(feats), again.predict_proba(feats)
    assert p0.shape == (len(feats), N_CLASSES)
    assert np.array_equal(p0, p1)
    assert np.allclose(p0.sum(axis=1), 1.0)
    # a freshly trained small model too, plain YAML
    rng = np.random.default_rng(0)
    X = rng.normal(size=(120, len(BLOB_FEATURE_NAMES))).astype(np.float32)
    y = (np.arange(120) % N_CLASSES).astype(np.int32)
    X[:, 0] += y
    small = RingClassifier(n_trees=10, max_depth=5).train(X, y)
    small.save(tmp_path / "small.yml")
    loaded = RingClassifier.load(tmp_path / "small.yml")
    assert np.array_equal(small.predict_proba(X), loaded.predict_proba(X))


def test_corrupt_or_missing_model_file(tmp_path, classifier):
    missing = tmp_path / "nope.yml"
    with pytest.raises(FileNotFoundError, match="nope.yml"):
        RingClassifier.load(missing)
    garbage = tmp_path / "garbage.yml"
    garbage.write_bytes(b"\x00\x01 this is not a model {{{")
    with pytest.raises(ModelFileError, match="garbage.yml"):
        RingClassifier.load(garbage)
    good = tmp_path / "good.yml"
    classifier.save(good)
    text = good.read_text()
    truncated = tmp_path / "truncated.yml"
    truncated.write_text(text[: len(text) // 2])
    with pytest.raises(ModelFileError, match="truncated.yml"):
        RingClassifier.load(truncated)
    other = tmp_path / "other.yml"
    fs = cv2.FileStorage(str(other), cv2.FILE_STORAGE_WRITE)
    fs.write("something", 1)
    fs.release()
    with pytest.raises(ModelFileError, match="not a handtrack-ring-classifier"):
        RingClassifier.load(other)


def test_extractor_without_marker_uses_the_glove(rig, hand, scene, extractor):
    """Palm away from the camera (no dorsal marker): the largest glove segment is used."""
    cam = dolly_camera(rig.cameras["cam0"], 0.5)
    pose = facing_pose(cam.cam2world[:3, 3], POSTURES["spread"])
    rot = cv2.Rodrigues(pose[3:6])[0] @ cv2.Rodrigues(np.array([np.pi / 2.5, 0.0, 0.0]))[0]
    p = pose.copy()
    p[3:6] = matrix_to_rotvec(rot)
    res = scene.render(p, cam, hand, rng=2)
    obs, dbg = extractor.extract(res.image_bgr, cam.cam_id, 0)
    if not obs.markers:
        assert dbg.marker_source == "glove_estimate"
    assert obs.roi_xywh_px is not None
    assert obs.hand_mask.sum() > 0.5 * res.hand_mask.sum()


def test_config_is_replaceable(hand):
    cfg = replace(FeatureConfig(), closing_iters_per_side_px=0.25)
    assert FeatureExtractor(hand, None, cfg).config.closing_iters_per_side_px == 0.25


def test_default_model_loads_through_importlib_resources(classifier):
    clf = RingClassifier.load_default()
    assert clf.is_trained and clf.feature_names == classifier.feature_names
    assert default_classifier_path().name.endswith(".yml.gz")


def test_markers_facing_away_end_the_search(hand):
    """The shipped glove's dorsal and palmar markers face away from each other: once one is
    decoded no search looks for the other (never in one view); markers facing the same way
    are still looked for."""
    ex = FeatureExtractor(hand, None)
    assert ex._facing_away == {0: frozenset({1}), 1: frozenset({0})}
    assert ex._all_seen({0}) and ex._all_seen({1}) and ex._all_seen({0, 7})
    assert not ex._all_seen(set()) and not ex._all_seen({7})
    dorsal = hand.palm_markers[0].marker2root
    same = {m: replace(pm, marker2root=dorsal) for m, pm in hand.palm_markers.items()}
    ex2 = FeatureExtractor(replace(hand, palm_markers=same), None)
    assert not ex2._all_seen({0}) and ex2._all_seen({0, 1})


def test_row_median_matches_numpy():
    from services.camera_agent.features import _median_rows

    rng = np.random.default_rng(4)
    for k in (3, 20, 24):
        for dtype in (np.float32, np.float64):
            x = (rng.random((30, k)) * 255).astype(dtype)
            m = _median_rows(x)
            assert m.dtype == np.median(x, axis=1).dtype
            assert np.array_equal(m, np.median(x, axis=1))


def test_classifier_on_a_subset_of_the_attributes(tmp_path):
    """A model names the attributes it uses; it classifies the extractor's full vector."""
    names = BLOB_FEATURE_NAMES[:27]
    rng = np.random.default_rng(1)
    X = rng.normal(size=(150, len(BLOB_FEATURE_NAMES))).astype(np.float32)
    y = (np.arange(150) % N_CLASSES).astype(np.int32)
    X[:, 0] += 2 * y
    sub = RingClassifier(n_trees=10, max_depth=5, feature_names=names).train(X, y)
    assert sub.n_features == 27
    p_full, p_own = sub.predict_proba(X), sub.predict_proba(X[:, :27])
    assert np.array_equal(p_full, p_own) and (np.argmax(p_full, axis=1) == y).mean() > 0.8
    sub.save(tmp_path / "sub.yml")
    again = RingClassifier.load(tmp_path / "sub.yml")
    assert again.feature_names == names and np.array_equal(again.predict_proba(X), p_full)
    with pytest.raises(ValueError, match="expected"):
        sub.predict_proba(X[:, :30])
    text = (tmp_path / "sub.yml").read_text().replace(names[0], "ring9_range9_per_marker_area", 1)
    (tmp_path / "renamed.yml").write_text(text)
    with pytest.raises(ModelFileError, match="does not compute"):
        RingClassifier.load(tmp_path / "renamed.yml")


def _linear_cast(image_bgr: np.ndarray, gains_bgr) -> np.ndarray:
    lin = (image_bgr.astype(np.float64) / 255.0)
    lin = np.where(lin <= 0.04045, lin / 12.92, ((lin + 0.055) / 1.055) ** 2.4) * np.asarray(gains_bgr)
    enc = np.where(lin <= 0.0031308, lin * 12.92, 1.055 * np.maximum(lin, 1e-12) ** (1 / 2.4) - 0.055)
    return np.clip(np.round(enc * 255.0), 0, 255).astype(np.uint8)


def test_white_balanced_ring_colour_holds_under_coloured_dim_light(rig, hand, scene):
    """The blob colour over the quiet zone's white against the ring's print colour
    (`wb_*`) stays where it was when the light turns dim and warm; the raw mean hue and
    value (`hue_cos`, `val_mean`) move. Ring blobs are bounded by glove: little of their
    colour lies beyond their holes (`colour_beyond_per_px`)."""
    cam, res = frontal_frame(rig, hand, scene, 0.45, posture="spread", rng=6)
    names = list(BLOB_FEATURE_NAMES)
    cols = [names.index(n) for n in ("wb_chroma_r", "wb_chroma_g", "wb_chroma_b", "wb_log_shading")]
    per_ring = []
    for img in (res.image_bgr, _linear_cast(res.image_bgr, (0.35, 0.55, 0.7))):
        _obs, dbg = FeatureExtractor(hand, None).extract(img, cam.cam_id, 0)
        truth = blob_truth(dbg, res.labels)
        rows = [np.flatnonzero(truth == f) for f in range(len(FINGERS))]
        assert all(len(r) for r in rows), truth
        best = [r[np.argmax(dbg.blob_areas_px[r])] for r in rows]
        per_ring.append(dbg.blob_features[best])
    plain, cast = per_ring
    assert np.all(plain[:, names.index("colour_beyond_per_px")] < 0.5)
    assert np.all(np.abs(cast[:, cols] - plain[:, cols]) < 0.15), (plain[:, cols], cast[:, cols])
    assert np.mean(np.abs(cast[:, names.index("val_mean")] - plain[:, names.index("val_mean")])) > 0.1
