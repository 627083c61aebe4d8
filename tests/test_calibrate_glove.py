"""Ring classifier trained from frames with user-given ring positions (here: rendered frames
labelled with the renderer's visible ring centroids), tested on frames of another seed."""

from __future__ import annotations

import json

import cv2
import numpy as np

from common.hand_model import load_hand_model
from common.rig import default_sim_rig_path, load_rig
from services.calibrate import cli
from services.camera_agent.features import CLUTTER_CLASS, FeatureExtractor
from services.camera_agent.ring_classifier import RingClassifier
from sim.sequence import blob_truth, render_sequence

MIN_VISIBLE_PX = 8


def test_glove_model_from_user_labels_classifies_another_seed(tmp_path, capsys):
    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    frames = tmp_path / "frames"
    frames.mkdir()
    labels = {}
    for k, ef in enumerate(render_sequence(hand, 31, 80, rig, n_backgrounds=8)):
        name = f"f{k:04d}.png"
        cv2.imwrite(str(frames / name), ef.render.image_bgr)
        seen = ef.render.ring_visible_px >= MIN_VISIBLE_PX
        labels[name] = [[float(x), float(y), int(f)] for f, (x, y) in enumerate(ef.render.ring_centroid_px)
                        if seen[f]]
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    model = tmp_path / "glove.yml.gz"
    rc = cli.main(["glove", "--images", str(frames), "--labels", str(tmp_path / "labels.json"),
                   "--out", str(model)])
    assert rc == 0, capsys.readouterr().err
    clf = RingClassifier.load(model)
    extractor = FeatureExtractor(hand, clf)
    right = total = kept_rings = 0
    wrong: list = []
    for ef in render_sequence(hand, 77, 30, rig, n_backgrounds=4):
        _obs, dbg = extractor.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
        if not len(dbg.blob_areas_px):
            continue
        truth = blob_truth(dbg, ef.render.labels)
        ring = truth != CLUTTER_CLASS
        kept = ring & dbg.blob_kept  # what the agent publishes (the detector eval's definition)
        pred = np.argmax(dbg.blob_proba[kept, :CLUTTER_CLASS], axis=1)
        right += int(np.sum(pred == truth[kept]))
        miss = pred != truth[kept]
        wrong.extend(zip(truth[kept][miss].tolist(), pred[miss].tolist(), strict=True))
        total += int(ring.sum())
        kept_rings += int(kept.sum())
    assert total >= 100, total
    assert kept_rings / total >= 0.9, (kept_rings, total)  # ring blobs not dropped as clutter
    assert right / kept_rings >= 0.98, (right, kept_rings, wrong)


def test_glove_labels_errors(tmp_path, capsys):
    bad = tmp_path / "labels.json"
    bad.write_text(json.dumps({"a.png": [[1, 2, 9]]}))
    rc = cli.main(["glove", "--images", str(tmp_path), "--labels", str(bad), "--out", str(tmp_path / "m")])
    assert rc == 2 and "finger 0..4" in capsys.readouterr().err
    rc = cli.main(["glove", "--images", str(tmp_path), "--out", str(tmp_path / "m")])
    assert rc == 2 and "--labels" in capsys.readouterr().err


def test_glove_labels_that_match_nothing_say_why(tmp_path, capsys):
    """Labels 25 px off the rings: the command refuses and names the likely cause; with the
    glove colour model given (--glove-colour) it reads that file."""
    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    frames = tmp_path / "frames"
    frames.mkdir()
    labels = {}
    for k, ef in enumerate(render_sequence(hand, 31, 4, rig)):
        name = f"f{k:04d}.png"
        cv2.imwrite(str(frames / name), ef.render.image_bgr)
        seen = ef.render.ring_visible_px >= MIN_VISIBLE_PX
        labels[name] = [[float(x) + 25.0, float(y), int(f)]
                        for f, (x, y) in enumerate(ef.render.ring_centroid_px) if seen[f]]
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    args = ["glove", "--images", str(frames), "--labels", str(tmp_path / "labels.json"),
            "--out", str(tmp_path / "m.yml.gz")]
    rc = cli.main(args)
    err = capsys.readouterr().err
    assert rc == 2 and "had no candidate blob" in err and "most likely" in err, err
    rc = cli.main([*args, "--glove-colour", str(tmp_path / "missing.json")])
    assert rc == 2 and "glove colour" in capsys.readouterr().err
