"""SimSource rendering ahead (`--prerender-frames`, the demo): frames played on real time keep
their own truth, and the loop plays forwards and backwards so the motion never jumps."""

from __future__ import annotations

import numpy as np

from common.hand_model import load_hand_model
from common.rig import default_sim_rig_path, load_rig
from sim.motion import segment_start_ns
from sim.source import PRERENDER_START_NS, SimSource, prerender_index


def test_prerender_index_ping_pong():
    seq = [prerender_index(s, 4) for s in range(10)]
    assert seq == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    assert prerender_index(12345, 1) == 0
    assert all(abs(prerender_index(s + 1, 7) - prerender_index(s, 7)) == 1 for s in range(50))


def test_prerendered_frames_carry_their_truth():
    hand = load_hand_model()
    cam = load_rig(default_sim_rig_path()).cameras["cam0"]
    fps = 40.0
    src = SimSource(cam, hand, seed=5, fps=fps, prerender_frames=3, duration_s=0.3)
    assert src.prerendered
    period_ns = int(round(1e9 / fps))
    t0 = segment_start_ns(src.motion, "open", PRERENDER_START_NS)
    live = SimSource(cam, hand, seed=5, fps=fps)
    expected = [live.capture(t0 + k * period_ns) for k in range(3)]
    n = 0
    for cap in src.frames():
        k = prerender_index(cap.t_capture_ns // period_ns, 3)
        assert np.array_equal(cap.image_bgr, expected[k].image_bgr)
        assert np.array_equal(cap.truth["pose_world"], expected[k].truth["pose_world"])
        assert cap.truth["prerendered"]
        n += 1
    assert n >= 3


def test_drawn_hand_ids_draw_one_glove_of_a_two_hand_motion():
    import pytest

    from common.hand_model import load_default_hand
    from sim.source import SourceError

    hands = [load_default_hand("right"), load_default_hand("left")]
    cam = load_rig(default_sim_rig_path()).cameras["cam0"]
    both = SimSource(cam, hands[0], seed=3, hands=hands).capture(2_000_000_000)
    left = SimSource(cam, hands[0], seed=3, hands=hands, drawn_hand_ids=["left"]).capture(2_000_000_000)
    # the same poses and truth for both hands, but only the left glove in the image
    for a, b in zip(both.truth["hands"], left.truth["hands"], strict=True):
        assert np.array_equal(a["pose_world"], b["pose_world"])
    assert [h.hand_id for h in left.truth["render"].hands] == ["left"]
    assert [h.hand_id for h in both.truth["render"].hands] == ["right", "left"]
    assert not np.array_equal(both.image_bgr, left.image_bgr)
    with pytest.raises(SourceError, match="drawn_hand_ids"):
        SimSource(cam, hands[0], seed=3, hands=hands, drawn_hand_ids=["middle"])
