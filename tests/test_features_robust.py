"""The feature extractor on rendered frames perturbed the way cameras and other gloves do
(sim.perturb: linear-light blur, exposure, white balance, glove hue): full-frame marker
search, linear-light corner fit and the colour reference from the decoded marker."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from sim_poses import facing_pose

from common.hand_model import load_hand_model
from common.rig import load_rig
from services.camera_agent.features import FeatureConfig, FeatureExtractor
from sim import render as R
from sim.motion import POSTURES
from sim.perturb import Perturbation, perturb
from sim.sequence import blob_truth, default_rig_path, dolly_camera, render_sequence

OLD = dict(marker_search="candidates", ls_linear_light=False, marker_colour_reference=False,
           band_refine=False,
           reread_rejected=False, aruco_cell_margin=0.13)


@pytest.fixture(scope="module")
def hand():
    return load_hand_model()


@pytest.fixture(scope="module")
def frame(hand):
    rig = load_rig(default_rig_path())
    cam = dolly_camera(rig.cameras["cam0"], 0.45)
    pose = facing_pose(cam.cam2world[:3, 3], POSTURES["spread"])
    return cam, R.Scene(seed=5).render(pose, cam, hand, rng=3)


def side_px(c: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


@pytest.mark.parametrize("gain", [0.6, 1.4])
def test_marker_found_on_a_dark_green_glove_under_blur_and_light(hand, frame, gain):
    cam, res = frame
    assert res.marker_visible[0]
    p = Perturbation(glove="dark_green", gain=gain, wb_bgr=(1.15, 1.0, 0.85), blur_sigma_px=1.0)
    img = perturb(res.image_bgr, res.labels, p, np.random.default_rng(0))
    new = FeatureExtractor(hand, None).detect_markers(img)[0]
    old = FeatureExtractor(hand, None, replace(FeatureConfig(), **OLD)).detect_markers(img)[0]
    assert 0 in new
    if gain > 1:
        assert 0 not in old  # the glove-colour candidates hid it
    err = np.linalg.norm(new[0] - res.marker_corners_px[0], axis=1)
    assert np.all(err < 0.6), err


def test_side_scale_error_under_linear_light_blur(hand, frame):
    cam, res = frame
    truth = side_px(res.marker_corners_px[0])
    img = perturb(res.image_bgr, res.labels, Perturbation(blur_sigma_px=1.2), np.random.default_rng(0))
    new = FeatureExtractor(hand, None).detect_markers(img)[0]
    old_cfg = replace(FeatureConfig(), ls_linear_light=False, band_refine=False)
    old = FeatureExtractor(hand, None, old_cfg).detect_markers(img)[0]
    e_new = side_px(new[0]) / truth - 1
    e_old = side_px(old[0]) / truth - 1
    assert abs(e_new) < 0.005, e_new
    assert e_old < -0.01, e_old  # the encoded-value fit puts blurred edges inside the border
    # sharp edges (the renderer's gamma-space anti-aliasing) keep the encoded-value fit
    sharp = FeatureExtractor(hand, None).detect_markers(res.image_bgr)[0]
    assert abs(side_px(sharp[0]) / truth - 1) < 0.003


def test_ring_candidates_on_a_navy_glove_with_a_white_balance_shift(hand, frame):
    cam, res = frame
    visible = int(np.sum(res.ring_visible_px >= 8))
    assert visible == 5
    p = Perturbation(glove="navy", gain=0.8, wb_bgr=(0.85, 1.0, 1.2))
    img = perturb(res.image_bgr, res.labels, p, np.random.default_rng(1))

    def rings_found(cfg):
        _obs, dbg = FeatureExtractor(hand, None, cfg).extract(img, cam.cam_id, 0)
        truth = blob_truth(dbg, res.labels) if len(dbg.blob_areas_px) else np.zeros(0, int)
        return len(set(truth[truth < 5].tolist())), dbg

    n_new, dbg = rings_found(FeatureConfig())
    n_old, _ = rings_found(replace(FeatureConfig(), **OLD))
    assert dbg.marker_colour  # white balance and glove ranges from the marker
    assert n_new >= 4 and n_new > n_old, (n_new, n_old)
    # the default scene keeps the configured colours (no colour reference there)
    _obs, dbg0 = FeatureExtractor(hand, None).extract(res.image_bgr, cam.cam_id, 0)
    assert not dbg0.marker_colour


def test_colour_memory_serves_a_frame_without_marker(hand, frame):
    cam, res = frame
    p = Perturbation(glove="dark_green", gain=1.2)
    img = perturb(res.image_bgr, res.labels, p, np.random.default_rng(2))
    hidden = img.copy()
    x0, y0 = np.floor(res.marker_corners_px[0].min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(res.marker_corners_px[0].max(axis=0)).astype(int) + 6
    hidden[y0:y1, x0:x1] = 30  # the marker covered

    def glove_iou(dbg):
        if dbg.roi0_xywh_px is None:
            return 0.0
        x, y, w, h = dbg.roi0_xywh_px
        t = res.glove_mask[y:y + h, x:x + w]
        m = dbg.glove_roi0 > 0
        return float((t & m).sum() / max((t | m).sum(), 1))

    ex = FeatureExtractor(hand, None)
    _obs, dbg = ex.extract(img, cam.cam_id, 0)  # marker in view: the colour model is learned
    assert dbg.marker_colour
    _obs, remembered = ex.extract(hidden, cam.cam_id, 1)
    ex.reset()
    _obs, forgotten = ex.extract(hidden, cam.cam_id, 2)
    assert remembered.marker_source == "held"  # near where the marker was a frame ago
    assert glove_iou(remembered) > 0.6 > glove_iou(forgotten), (glove_iou(remembered), glove_iou(forgotten))

    # a larger thing in the glove's colour out of the hand's reach: the held hand is kept
    glove_bgr = np.median(img[res.glove_mask], axis=0).astype(np.uint8)
    h = hidden.shape[0]
    gap = np.full((h, 400, 3), 128, np.uint8)  # further than the reach from the marker
    patch = np.broadcast_to(glove_bgr, (h, 300, 3))
    decoy = np.ascontiguousarray(np.concatenate([hidden, gap, patch], axis=1))
    assert patch.shape[0] * patch.shape[1] > 2 * res.glove_mask.sum()
    # without the held place, the hand is found by its rings (`ring_search`), else the decoy wins
    hold0 = FeatureConfig().hold_frames
    for hold, rings, better in ((hold0, True, True), (0, True, True), (0, False, False)):
        ex = FeatureExtractor(hand, None, replace(FeatureConfig(), hold_frames=hold, ring_search=rings))
        ex.extract(img, cam.cam_id, 0)
        _obs, dbg = ex.extract(decoy, cam.cam_id, 1)
        on_hand = dbg.roi0_xywh_px is not None and dbg.roi0_xywh_px[0] < hidden.shape[1]
        assert (on_hand and glove_iou(dbg) > 0.6) == better, (hold, rings, dbg.roi0_xywh_px)
        assert dbg.marker_source == ("held" if hold else "rings" if rings else "glove_estimate")


def test_small_blurred_marker_is_read_again_and_sized_by_its_quiet_zone(hand):
    """A 20 px marker blurred by sigma 1.2 px in linear light: ArUco alone cannot read its
    bits (the re-read of its rejected quads can), and the edge fit makes it > 4 % small
    where the quiet zone's centre line gives its side within 0.5 %."""
    rig = load_rig(default_rig_path())
    cam = dolly_camera(rig.cameras["cam0"], 0.9)
    pose = facing_pose(cam.cam2world[:3, 3], POSTURES["spread"])
    res = R.Scene(seed=5).render(pose, cam, hand, rng=3)
    truth = side_px(res.marker_corners_px[0])
    assert 18 < truth < 23
    img = perturb(res.image_bgr, res.labels, Perturbation(blur_sigma_px=1.2), np.random.default_rng(0))
    no_reread = replace(FeatureConfig(), reread_rejected=False, aruco_second_window_px=0)
    assert 0 not in FeatureExtractor(hand, None, no_reread).detect_markers(img)[0]
    new = FeatureExtractor(hand, None).detect_markers(img)[0]
    edge_cfg = replace(FeatureConfig(), band_refine=False)
    edge_only = FeatureExtractor(hand, None, edge_cfg).detect_markers(img)[0]
    assert abs(side_px(new[0]) / truth - 1) < 0.005
    assert side_px(edge_only[0]) / truth - 1 < -0.04


def test_frames_on_the_marker_colour_model_use_the_adapted_classifier(hand, frame):
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

    cam, res = frame
    p = Perturbation(glove="navy", gain=0.8, wb_bgr=(0.85, 1.0, 1.2))
    img = perturb(res.image_bgr, res.labels, p, np.random.default_rng(1))
    clf = RingClassifier.load(default_classifier_path())
    obs, dbg = FeatureExtractor(hand, clf).extract(img, cam.cam_id, 0)
    obs0, dbg0 = FeatureExtractor(hand, clf, adapted_classifier=None).extract(img, cam.cam_id, 0)
    assert dbg.marker_colour and len(dbg.blob_proba) == len(dbg0.blob_proba) > 0
    assert not np.allclose(dbg.blob_proba, dbg0.blob_proba)
    truth = blob_truth(dbg, res.labels)[dbg.blob_kept]
    pred = np.argmax(obs.tip_probs, axis=1)
    assert len(set(truth[truth < 5].tolist())) >= 3  # rings kept
    assert np.all(pred[truth < 5] == truth[truth < 5])  # and classified right


def test_blurred_marker_is_read_by_correlation(hand):
    """A ~18 px marker blurred by sigma 1.5 px: its isolated bit cells stay below the
    half-way level (the bit reading of the rejected quads fails), but the cells still
    correlate with the marker's code; the corners come out within 0.5 px."""
    rig = load_rig(default_rig_path())
    cam = dolly_camera(rig.cameras["cam0"], 1.0)
    pose = facing_pose(cam.cam2world[:3, 3], POSTURES["spread"])
    res = R.Scene(seed=5).render(pose, cam, hand, rng=3)
    img = perturb(res.image_bgr, res.labels, Perturbation(blur_sigma_px=1.5), np.random.default_rng(0))
    bits_only = replace(FeatureConfig(), reread_min_corr=0.0, reread_quiet_zone=False)  # rejected quads only
    assert 0 not in FeatureExtractor(hand, None, bits_only).detect_markers(img)[0]
    found = FeatureExtractor(hand, None).detect_markers(img)[0]
    assert 0 in found
    assert np.abs(found[0] - res.marker_corners_px[0]).max() < 0.5


def test_ring_candidates_from_colour_without_the_glove_segment(hand, frame):
    cam, res = frame
    p = Perturbation(glove="navy", gain=0.8, wb_bgr=(0.85, 1.0, 1.2))
    img = perturb(res.image_bgr, res.labels, p, np.random.default_rng(1))
    cfg = replace(FeatureConfig(), ring_colour_candidates=True)
    ex = FeatureExtractor(hand, None, cfg)
    _obs, dbg = ex.extract(img, cam.cam_id, 0)
    assert dbg.marker_colour
    lut, ranges = ex._colour_memory[cam.cam_id]
    H, W = img.shape[:2]
    rings = [np.argwhere(res.labels == 100 + f).mean(axis=0)[::-1] for f in range(5)]  # (x, y)

    def covered(boxes):
        return sum(any(b[0] <= x < b[2] and b[1] <= y < b[3] for b in boxes) for x, y in rings)

    area = dbg.marker_area_px
    mc, reach = res.marker_corners_px[0].mean(axis=0), cfg.hand_reach_rel * side_px(res.marker_corners_px[0])
    box = (max(int(mc[0] - reach), 0), max(int(mc[1] - reach), 0), min(int(mc[0] + reach), W),
           min(int(mc[1] + reach), H))  # the hand's reach from its marker, as extract searches
    boxes = ex._ring_boxes(img, box, lut, ranges[2], ranges[3], area)
    assert covered(boxes) >= 4, boxes
    no_dark = ranges[3] * 0  # no pixel dark enough to be glove next to them
    assert ex._ring_boxes(img, box, lut, ranges[2], no_dark, area) == []
    # a ring-coloured patch on grey, away from dark pixels: no candidate
    grey = np.full_like(img, 128)
    grey[200:215, 300:315] = img[res.labels == 100].mean(axis=0).astype(np.uint8)
    assert ex._ring_boxes(grey, (0, 0, W, H), lut, ranges[2], ranges[3], area) == []

    # the marker covered and no usable glove candidate (as when a dark glove merges with
    # dark clutter): the held place's colour candidates still give the rings
    hidden = img.copy()
    x0, y0 = np.floor(res.marker_corners_px[0].min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(res.marker_corners_px[0].max(axis=0)).astype(int) + 6
    hidden[y0:y1, x0:x1] = 30
    found = {}
    for on in (True, False):
        c = replace(cfg, ring_colour_candidates=on, fallback_min_area_px=1e9)
        ex = FeatureExtractor(hand, None, c)
        ex.extract(img, cam.cam_id, 0)
        _obs, d = ex.extract(hidden, cam.cam_id, 1)
        truth = blob_truth(d, res.labels) if len(d.blob_areas_px) else np.zeros(0, int)
        found[on] = len(set(truth[truth < 5].tolist()))
        assert d.marker_source == ("held" if on else "none")
    assert found[True] >= 3 and found[False] == 0, found


def test_marker_with_a_broken_quiet_zone_is_read_from_its_outline(hand, frame):
    """A knuckle across the white margin (glove colour from the border out, on an eighth of
    one side: as the rendered two-hand frames' metacarpals at 45-50 deg) opens the black border's
    contour into the glove: ArUco has no quad there at all. The quiet zone's outline is still
    one, read and fitted to within 0.5 px."""
    cam, res = frame
    c = res.marker_corners_px[0]
    img = res.image_bgr.copy()
    glove_bgr = np.median(img[res.glove_mask], axis=0)
    a, b = c[0] + (c[1] - c[0]) * 7 / 16, c[0] + (c[1] - c[0]) * 9 / 16  # mid-eighth of the top side
    out = (c[0] + c[1] - c[2] - c[3]) / 2 * 0.4  # outwards, past the margin (0.13 side)
    cv2.fillConvexPoly(img, np.round(np.array([a, b, b + out, a + out]) * 16).astype(np.int32),
                       glove_bgr.tolist(), cv2.LINE_AA, 4)
    off = replace(FeatureConfig(), reread_quiet_zone=False)
    assert 0 not in FeatureExtractor(hand, None, off).detect_markers(img)[0]
    found = FeatureExtractor(hand, None).detect_markers(img)[0]
    assert 0 in found
    assert np.abs(found[0] - c).max() < 0.5


def test_quiet_zone_read_marker_is_looked_for_around_it_next_frame(hand, frame):
    """A camera whose quiet-zone search read its marker searches a box of about three marker
    sides around it first in the next frame: the same corners (to 0.001 px) as a fresh search;
    a marker gone from that box is still found by the boxes' full search."""
    cam, res = frame
    c = res.marker_corners_px[0]
    img = res.image_bgr.copy()
    glove_bgr = np.median(img[res.glove_mask], axis=0)
    a, b = c[0] + (c[1] - c[0]) * 7 / 16, c[0] + (c[1] - c[0]) * 9 / 16
    out = (c[0] + c[1] - c[2] - c[3]) / 2 * 0.4
    cv2.fillConvexPoly(img, np.round(np.array([a, b, b + out, a + out]) * 16).astype(np.int32),
                       glove_bgr.tolist(), cv2.LINE_AA, 4)
    ex = FeatureExtractor(hand, None)
    first = ex.extract(img, "cam0", 0)[0].markers
    assert 0 in first
    x0, y0, x1, y1 = ex._quiet_zone_last["cam0"]
    side = side_px(c)
    assert (x1 - x0) * (y1 - y0) < (4 * side) ** 2 < img.shape[0] * img.shape[1] / 4
    assert x0 <= c[:, 0].min() and c[:, 0].max() <= x1 and y0 <= c[:, 1].min() and c[:, 1].max() <= y1
    again = ex.extract(img, "cam0", 1)[0].markers
    assert np.abs(again[0] - first[0]).max() < 1e-3
    shift = int(3 * side)  # the marker out of the remembered box
    moved = np.roll(img, shift, axis=1)
    found = ex.extract(moved, "cam0", 2)[0].markers
    assert 0 in found and np.abs(found[0] - (first[0] + (shift, 0))).max() < 0.5


def test_other_gloves_codes_compete_in_the_re_read():
    """A two-glove extractor gives each glove the rig's other ids: the left glove's re-read
    scores the right glove's codes too and takes none of their quads, and still reads its own
    marker in ArUco's corner order."""
    from common.hand_model import load_default_hand
    from services.camera_agent.multi import MultiGloveExtractor

    right, left = load_default_hand("right"), load_default_hand("left")
    multi = MultiGloveExtractor([FeatureExtractor(right, None), FeatureExtractor(left, None)])
    ex_r, ex_l = multi.extractors
    assert ex_l._reread_ids == [2, 3, 0, 1] and ex_r._reread_ids == [0, 1, 2, 3]
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = np.full((160, 320), 40, np.uint8)
    for mid, x in ((0, 30), (2, 190)):
        img[30:130, x:x + 100] = 200  # quiet zone
        img[40:120, x + 10:x + 90] = cv2.aruco.generateImageMarker(d, mid, 80)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    corners, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(img)
    assert sorted(ids.ravel().tolist()) == [0, 2]
    left_read = ex_l._reread(img, corners, set())
    assert list(left_read) == [2]
    k = int(np.flatnonzero(ids.ravel() == 2)[0])
    assert np.allclose(left_read[2].reshape(4, 2), corners[k].reshape(4, 2))
    assert list(ex_r._reread(img, corners, set())) == [0]


def test_ring_like_lookup_tables_match_the_colour_ranges(hand):
    """`_ring_like` (lookup tables) is the widest colour range of the ring colour nearest
    the hue, written out: every H x S at the V edges of the range, and each nested range."""
    ex = FeatureExtractor(hand, None)
    H, S = np.meshgrid(np.arange(180), np.arange(256), indexing="ij")
    for k, (half, ds_max, v_min) in enumerate(ex.config.ring_ranges):
        for v in (0, v_min - 1, v_min, 255):
            hsv = np.stack([H, S, np.full_like(H, v)], axis=-1).astype(np.uint8)
            cls = ex._hue_class[H]
            dh = np.abs(H - ex._ring_hsv[np.maximum(cls, 0), 0])
            dh = np.minimum(dh, 180 - dh)
            want = ((cls >= 0) & (dh <= half) & (v >= v_min)
                    & (np.abs(S - ex._ring_hsv[np.maximum(cls, 0), 1]) <= ds_max))
            got = ex._ring_like(hsv, k)
            assert got.dtype == np.uint8 and set(np.unique(got)) <= {0, 1}
            assert np.array_equal(got.astype(bool), want), (k, v)
    for shape in ((1, 1), (1, 7), (7, 1)):  # single pixels and lines (the calibration's reads)
        hsv = np.full(shape + (3,), 255, np.uint8)
        hsv[..., 0] = ex._ring_hsv[0, 0]
        hsv[..., 1] = ex._ring_hsv[0, 1]
        assert ex._ring_like(hsv).shape == shape and ex._ring_like(hsv).all()


def test_one_blob_per_finger_on_a_randomised_frame(hand):
    """A randomised validation frame (scene 2010, frame 2, cam0) where the adapted classifier
    keeps a clutter blob as a second index ring: only the least clutter-like blob of each
    finger class is kept; the rings stay, the duplicate clutter goes."""
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

    rig = load_rig(default_rig_path())
    seq = render_sequence(hand, 2010, 15, rig, scene="randomised")  # lazy: 5 of its 30 images
    ef = [next(seq) for _ in range(5)][4]
    assert (ef.frame, ef.cam.cam_id) == (2, "cam0")
    clf = RingClassifier.load(default_classifier_path())
    found = {}
    for one in (False, True):
        ex = FeatureExtractor(ef.hand, clf, replace(FeatureConfig(), one_blob_per_finger=one))
        obs, dbg = ex.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
        truth = blob_truth(dbg, ef.render.labels)[dbg.blob_kept]
        found[one] = (np.argmax(obs.tip_probs, axis=1), truth)
    pred0, truth0 = found[False]
    assert len(set(pred0.tolist())) < len(pred0) and np.any(truth0 == 5)  # a duplicate class, clutter
    pred, truth = found[True]
    assert len(set(pred.tolist())) == len(pred) and set(pred.tolist()) == set(pred0.tolist())
    assert np.all(truth[truth < 5] == pred[truth < 5])
    assert sorted(truth[truth < 5].tolist()) == sorted(truth0[truth0 < 5].tolist())  # every ring stays
    assert np.count_nonzero(truth == 5) < np.count_nonzero(truth0 == 5)


def test_glove_candidate_holding_ring_colours_is_kept_over_a_ring_group_with_background(hand):
    """The default scene's camera that sees no marker: the rings' group takes in ring-coloured
    background 400 px away; with 3 ring colours in the configured glove's candidate box
    (`ring_search_glove_colours`) the glove is the hand, its ROI a fraction of the group's,
    and no finger found there is lost."""
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.motion import GloveMotion
    from sim.sequence import FRAME_STEP_NS

    rig = load_rig(default_rig_path())
    clf = RingClassifier.load(default_classifier_path())
    res = R.Scene(seed=11).render(GloveMotion(hand, seed=11).pose(3 * FRAME_STEP_NS), rig.cameras["cam1"],
                                  hand, rng=np.random.default_rng([11, 3, 1]))
    ys, xs = np.nonzero(res.glove_mask)
    out = {}
    for k in (0, 3):
        ex = FeatureExtractor(hand, clf, replace(FeatureConfig(), ring_search_glove_colours=k))
        obs, dbg = ex.extract(res.image_bgr, "cam1", 0)
        x, y, w, h = dbg.roi0_xywh_px
        inside = (xs >= x) & (xs < x + w) & (ys >= y) & (ys < y + h)
        assert inside.mean() > 0.98, (k, inside.mean())  # the glove
        tips = obs.tip_centers_px
        on_glove = ((tips[:, 0] >= xs.min()) & (tips[:, 0] <= xs.max())
                    & (tips[:, 1] >= ys.min()) & (tips[:, 1] <= ys.max()))
        out[k] = (dbg.marker_source, w * h, int(on_glove.sum()))
    assert out[0][0] == "rings" and out[3][0] == "glove_estimate", out
    assert out[3][1] < 0.3 * out[0][1], out
    assert out[3][2] >= out[0][2] >= 2, out
