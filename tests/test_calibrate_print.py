"""`handtrack-calibrate print`: the pages carry the detector's own targets at true size."""

from __future__ import annotations

import re
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from common.hand_model import load_hand_model
from services.calibrate import cli
from services.calibrate.board import BoardSpec, detect_board

MM_PER_IN = 25.4


def _px_per_mm(path) -> float:
    with Image.open(path) as im:
        dpi = im.info["dpi"]
    assert abs(dpi[0] - dpi[1]) < 1e-6
    return float(dpi[0]) / MM_PER_IN


def test_board_png_is_true_size_and_detected_as_the_calibration_board(tmp_path):
    out = tmp_path / "board.png"
    assert cli.main(["print", "board", "--out", str(out), "--dpi", "150"]) == 0
    px_mm = _px_per_mm(out)
    image = cv2.imread(str(out))
    spec = BoardSpec()
    det = detect_board(image, spec)
    assert len(det) == spec.n_corners  # every inner corner, by the detector calibrate uses
    # Scale of board mm -> page px: least-squares similarity of the corners.
    board_mm = spec.corners_board[det.ids, :2] * 1000.0
    a, b = board_mm - board_mm.mean(0), det.corners_px - det.corners_px.mean(0)
    scale = float(np.sqrt((b ** 2).sum() / (a ** 2).sum()))
    assert scale / px_mm == pytest.approx(1.0, abs=0.004), (scale, px_mm)


def test_markers_png_has_the_hand_models_ids_at_their_side(tmp_path):
    out = tmp_path / "markers.png"
    assert cli.main(["print", "markers", "--out", str(out), "--dpi", "200"]) == 0
    px_mm = _px_per_mm(out)
    hand = load_hand_model(None)
    grey = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(grey)
    found = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    assert set(found) == set(hand.palm_markers) | {10}  # the palm markers and the root marker
    for mid, c in found.items():
        side_px = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean()
        want_mm = hand.palm_markers[mid].side_m * 1000 if mid in hand.palm_markers else 30.0
        assert side_px / px_mm == pytest.approx(want_mm, rel=0.01), (mid, side_px / px_mm)


def test_board_pdf_places_the_board_at_its_size_on_a4(tmp_path):
    out = tmp_path / "board.pdf"
    assert cli.main(["print", "board", "--out", str(out), "--square-mm", "25", "--marker-mm", "18"]) == 0
    raw = out.read_bytes()
    box = [float(v) for v in re.search(rb"/MediaBox \[([^\]]*)\]", raw).group(1).split()]
    assert box[2] * MM_PER_IN / 72 == pytest.approx(297.0, abs=0.01)  # A4 landscape
    assert box[3] * MM_PER_IN / 72 == pytest.approx(210.0, abs=0.01)
    placed = []
    for m in re.finditer(rb"stream\r?\n(.*?)endstream", raw, re.S):
        try:
            text = b" ".join(zlib.decompress(m.group(1)).split())
        except zlib.error:
            continue
        placed += re.findall(rb"([-\d.]+) 0 0 ([-\d.]+) 0 [-\d.]+ cm /I\d+ Do", text)
    assert len(placed) == 1
    w_mm, h_mm = (abs(float(v)) * MM_PER_IN / 72 for v in placed[0])
    assert (w_mm, h_mm) == (pytest.approx(9 * 25.0, abs=0.01), pytest.approx(6 * 25.0, abs=0.01))


def test_a_board_too_large_for_letter_is_refused_with_sizes_that_fit(tmp_path, capsys):
    out = tmp_path / "b.pdf"
    assert cli.main(["print", "board", "--paper", "letter", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--square-mm 29.5" in err and not out.exists()
    assert cli.main(["print", "board", "--paper", "letter", "--square-mm", "29.5", "--marker-mm", "21.5",
                     "--out", str(out)]) == 0


def test_board_defaults_show_in_help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["intrinsics", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 30)" in text and "(default: 22)" in text and "(default: 9x6)" in text
