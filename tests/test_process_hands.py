"""`handtrack-process --hand both` on two rendered videos of a right and a left glove: one pose
per hand and frame set, on the hands' keys, in the pose tables with a hand_id column, and each
hand's fingers near its own truth (a swap of the hands would put them far off)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from common.hand_model import JOINT_DOF_NAMES, load_default_hand
from common.rig import default_sim_rig_path, load_rig
from services.process import cli
from services.recorder.mcapio import inspect_file

FRAMES = 24
FPS = 30.0
START_NS = 1_800_000_000_000_000_000
SEED = 11  # a check seed (7 and 21 are the reported fusion seeds)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from sim import render as R
    from sim.motion import TwoHandMotion

    d = tmp_path_factory.mktemp("two_hand_videos")
    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    motion = TwoHandMotion(hands[0], hands[1], seed=SEED, kind="independent")
    t_ns = 2_000_000_000 + int(round(1e9 / FPS)) * np.arange(FRAMES, dtype=np.int64)
    poses = motion.poses(t_ns)  # (frames, 2, 26): [:, 0] right, [:, 1] left
    scene = R.Scene(seed=SEED)
    looks = [R.GloveAppearance.from_hand(h) for h in hands]
    for cid, cam in rig.cameras.items():
        background = scene.background(cam)
        writer = cv2.VideoWriter(str(d / f"{cid}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS,
                                 (cam.width_px, cam.height_px))
        assert writer.isOpened()
        for i in range(FRAMES):
            writer.write(R.render_hands(poses[i], cam, hands, background, looks,
                                        rng=np.random.default_rng([SEED, i])).image_bgr)
        writer.release()
    return d, poses


def test_two_hands_tracked_apart(session, tmp_path):
    d, truth = session
    out = tmp_path / "two.mcap"
    rc = cli.main(["--rig", str(default_sim_rig_path()), "--out", str(out), "--start-ns", str(START_NS),
                   "--no-progress", "--jobs", "0", "--hand", "both",
                   "--camera", f"cam0={d / 'cam0.avi'}", "--camera", f"cam1={d / 'cam1.avi'}"])
    assert rc == 0
    doc = json.loads(out.with_suffix(".poses.json").read_text())
    assert "hand_id" in doc["columns"]
    hands = doc["summary"]["hands"]
    assert set(hands) == {"right", "left"} and hands["left"]["side"] == "left"
    for hid in ("right", "left"):
        assert hands[hid]["poses"] == FRAMES
        assert hands[hid]["status"]["tracking"] >= 0.9 * FRAMES, hands
    names = [f"{n}_rad" for n in JOINT_DOF_NAMES]
    for k, hid in enumerate(("right", "left")):
        rows = [r for r in doc["poses"] if r["hand_id"] == hid and r["status"] == "tracking"]
        est = np.array([[r[n] for n in names] for r in rows])
        own = np.median(np.abs(est - truth[[r["frame_cam0"] for r in rows], k, 6:]))
        other = np.median(np.abs(est - truth[[r["frame_cam0"] for r in rows], 1 - k, 6:]))
        assert own < 0.08, (hid, own)  # the one-hand process test's figure is about 0.03
        assert own < other, (hid, own, other)
        root = np.array([[r["root_tx_m"], r["root_ty_m"], r["root_tz_m"]] for r in rows])
        root_err_m = np.linalg.norm(root - truth[[r["frame_cam0"] for r in rows], k, :3], axis=1)
        assert np.median(root_err_m) < 0.01, (hid, np.median(root_err_m))
    csv_header = out.with_suffix(".poses.csv").read_text().splitlines()[0].split(",")
    assert csv_header[:3] == ["t_capture_ns", "t_s", "hand_id"]
    by_topic = {c["topic"]: c for c in inspect_file(out)["channels"]}
    assert by_topic["handtrack/default/fusion/pose"]["count"] == FRAMES
    assert by_topic["handtrack/default/fusion/pose/left"]["count"] == FRAMES
