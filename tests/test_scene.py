"""Randomised scenes (sim.scene) and the seed ranges (sim.seeds)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from common.hand_model import load_hand_model
from common.rig import default_sim_rig_path, load_rig
from sim import scene as S
from sim.seeds import SEED_RANGES, TEST_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS, require_split, seed_split
from sim.sequence import render_sequence
from sim.source import SimSource

# Checksums of default-scene renders: the default scene must stay bit-for-bit what the existing
# bars were measured on. They hold for the pinned numpy and OpenCV: moving from numpy 2.2.6 /
# OpenCV 4.12 to 2.4.6 / 4.14 changed 2.2 % of the pixels (labels identical; was 4a1f8db87ab3576e
# and ac01e938c4d1398d), and the default-scene detector tests were rerun on the new pins.
DEFAULT_SEQUENCE_SHA = "57541d1e8c161980"  # render_sequence(hand, 7, 3, sim rig): images + labels
DEFAULT_SOURCE_SHA = "a9a8f5971ad82997"  # SimSource(cam0, seed 3) at two instants

N_DRAWS = 200


@pytest.fixture(scope="module")
def hand():
    return load_hand_model()


@pytest.fixture(scope="module")
def rig():
    return load_rig(default_sim_rig_path())


@pytest.fixture(scope="module")
def draws():
    return [S.draw_scene(s) for s in TEST_SEEDS[:N_DRAWS]]


def test_default_scene_unchanged(hand, rig):
    h = hashlib.sha256()
    for ef in render_sequence(hand, 7, 3, rig):
        h.update(ef.render.image_bgr.tobytes())
        h.update(ef.render.labels.tobytes())
    assert h.hexdigest()[:16] == DEFAULT_SEQUENCE_SHA
    h = hashlib.sha256()
    src = SimSource(rig.cameras["cam0"], hand, seed=3)
    for t in (1_800_000_000_000_000_000, 1_800_000_000_500_000_000):
        h.update(src.capture(t).image_bgr.tobytes())
    assert h.hexdigest()[:16] == DEFAULT_SOURCE_SHA


def test_seed_ranges_disjoint():
    names = list(SEED_RANGES)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not set(SEED_RANGES[a]) & set(SEED_RANGES[b]), (a, b)
    assert seed_split(TRAIN_SEEDS[0]) == "train"
    assert seed_split(VALIDATION_SEEDS[-1]) == "validation"
    assert seed_split(TEST_SEEDS[5]) == "test"
    assert seed_split(7) is None
    with pytest.raises(ValueError, match="outside the train range"):
        require_split([TRAIN_SEEDS[0], TEST_SEEDS[0]], "train", "classifier")


def test_draw_is_deterministic_and_seeds_differ():
    assert S.draw_scene(3001) == S.draw_scene(3001)
    assert S.draw_scene(3001) != S.draw_scene(3002)


def test_every_family_varies(draws):
    def rng_of(name):
        v = np.array([getattr(p, name) for p in draws], float)
        return v.min(), v.max()

    lo, hi = rng_of("intensity")
    assert 0.6 <= lo < 0.7 and 1.3 < hi <= 1.4
    lo, hi = rng_of("colour_temp_k")
    assert lo < 3200 and hi > 7000
    assert {p.lighting for p in draws} == set(S.LIGHTING_MODES)
    over = [p.exposure for p in draws if p.lighting == "overexposed"]
    dim = [p.exposure for p in draws if p.lighting == "dim"]
    assert min(over) >= 1.8 and max(dim) <= 0.45
    lo, hi = rng_of("jpeg_quality")
    assert lo <= 62 and hi >= 93 and lo >= 60 and hi <= 95
    lo, hi = rng_of("defocus_sigma_px")
    assert lo < 0.1 and hi > 1.4
    assert max(p.motion_blur_px[1] for p in draws) > 5.0
    assert {p.glove_hue for p in draws} == set(S.GLOVE_HUES)
    for p in draws:  # dark, and of the named hue
        r, g, b = p.glove_rgb
        assert max(p.glove_rgb) <= 90
        if p.glove_hue == "navy":
            assert b > 1.6 * max(r, g)
        elif p.glove_hue == "dark_green":
            assert g > 1.3 * max(r, b)
        elif p.glove_hue == "dark_grey":
            assert max(p.glove_rgb) - min(p.glove_rgb) < 0.2 * max(p.glove_rgb) and min(p.glove_rgb) > 35
    lo, hi = rng_of("hand_length_m")
    assert 0.160 <= lo < 0.165 and 0.205 < hi <= 0.210
    lo, hi = rng_of("marker_side_m")
    assert 0.020 <= lo < 0.022 and 0.038 < hi <= 0.040
    d = np.array([p.camera_distance_m for p in draws])
    assert d.min() >= 0.4 and d.max() <= 1.2 and d.min() < 0.45 and d.max() > 1.15
    assert {p.occluder for p in draws} == {"", *S.OCCLUDERS}
    assert any(p.person for p in draws) and not all(p.person for p in draws)
    assert any(p.motion_default for p in draws) and max(p.motion_speed for p in draws) > 2.0
    assert {p.gamma == 0 for p in draws} == {True, False}
    assert len({p.motion_seed for p in draws}) == N_DRAWS


def test_scene_hand_is_scaled_and_markers_fit(draws):
    base = load_hand_model()
    for p in draws[:20]:
        h = p.hand(base)
        assert h.hand_length_m == pytest.approx(p.hand_length_m)
        k = p.hand_length_m / base.hand_length_m
        np.testing.assert_allclose(h.link_lengths_m, base.link_lengths_m * k)
        assert h.palm_width_m == pytest.approx(base.palm_width_m * k)
        sides = {m.side_m for m in h.palm_markers.values()}
        assert len(sides) == 1 and 0.019 < sides.pop() <= p.marker_side_m + 1e-5
        lo, hi = h.palm_box_root
        for m in h.palm_markers.values():  # marker and its white margin inside the palm face
            c = m.marker2root[:3, 3]
            half = m.side_m / 2 + S.MARKER_MARGIN_M
            assert lo[0] <= c[0] - half and c[0] + half <= hi[0]
            assert lo[1] <= c[1] - half and c[1] + half <= hi[1]
    # the hand file round-trips
    import tomllib

    from common.hand_model import hand_from_dict

    h1 = draws[0].hand(base)
    h2 = hand_from_dict(tomllib.loads(draws[0].hand_toml(base)))
    for field in ("link_lengths_m", "link_radii_m", "base2root", "limits_rad", "ring_colors_rgb"):
        np.testing.assert_allclose(getattr(h2, field), getattr(h1, field), atol=1e-9)
    for mid, m in h1.palm_markers.items():
        np.testing.assert_allclose(h2.marker(mid).marker2root, m.marker2root, atol=1e-9)
        assert h2.marker(mid).side_m == m.side_m
    assert h2.palm_length_m == pytest.approx(h1.palm_length_m)


def test_randomised_render_is_deterministic_with_truth(hand, rig):
    frames_a = list(render_sequence(hand, TEST_SEEDS[0], 2, rig, scene="randomised"))
    frames_b = list(render_sequence(hand, TEST_SEEDS[0], 2, rig, scene="randomised"))
    for a, b in zip(frames_a, frames_b, strict=True):
        assert np.array_equal(a.render.image_bgr, b.render.image_bgr)
        assert np.array_equal(a.render.labels, b.render.labels)
    ef = frames_a[0]
    assert ef.scene_seed == TEST_SEEDS[0] and ef.hand.hand_length_m == pytest.approx(
        S.draw_scene(TEST_SEEDS[0]).hand_length_m)
    assert {"blur_sigma_px", "exposure", "lighting", "jpeg_quality"} <= set(ef.render.info)
    lo, hi = S.draw_scene(TEST_SEEDS[0]).dolly_range_m
    assert all(lo - 1e-9 <= f.distance_m <= hi + 1e-9 for f in frames_a)
    other = next(iter(render_sequence(hand, TEST_SEEDS[1], 1, rig, scene="randomised")))
    assert not np.array_equal(other.render.image_bgr, ef.render.image_bgr)


def test_occluder_updates_truth(hand, rig):
    seed = next(s for s in TEST_SEEDS if S.draw_scene(s).occluder == "bar")
    sc = S.RandomisedScene(seed, hand)
    cam = sc.place_camera(rig.cameras["cam0"], 0, 0.5)
    pose = sc.motion.pose(0)
    clean = S.R.render(pose, cam, sc.hand, sc.background(cam), sc.appearance, None, 0.0)
    hit = None
    for t in range(0, 6_000_000_000, 100_000_000):  # find an instant where the bar crosses the hand
        occ = sc._occluder_mask(cam, t)
        if occ is not None and np.any(occ & clean.hand_mask) and not np.all(occ[clean.hand_mask]):
            hit = t
            break
    assert hit is not None
    res = sc.render(pose, cam, hit, 0)
    assert res.info["occluded"]
    assert np.count_nonzero(res.hand_mask) < np.count_nonzero(clean.hand_mask)
    assert np.all(res.ring_visible_px <= clean.ring_visible_px)


def test_linear_light_blur_helpers():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)[..., None].repeat(3, axis=2)
    assert np.array_equal(S.linear_to_encoded(S.srgb_to_linear(img)), img)
    warm, cold = S.colour_temperature_rgb(2700), S.colour_temperature_rgb(7500)
    assert warm[0] > 1.0 > warm[2] and cold[2] > cold[0]


def test_make_scene_rejects_unknown():
    with pytest.raises(ValueError, match="scene"):
        S.make_scene("fancy", 1)
