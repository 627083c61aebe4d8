"""Printable calibration targets at true size (`handtrack-calibrate print board|markers`).

Both pages are drawn from the definitions the detectors use: the ChArUco board from
`BoardSpec` (the same `cv2.aruco.CharucoBoard` that `detect_board` searches for) and the palm
markers from the hand model's `[[palm_marker]]` entries (ids, side) in the agent's ArUco
dictionary (`FeatureConfig.aruco_dictionary`), plus the hand calibration's root marker.
A page is a matplotlib figure laid out in millimetres on A4 or Letter; PDF keeps the
targets as images placed at their exact size (print at 100 %, no "fit to page"); PNG is
rasterised at `--dpi` with that resolution stored in the file. Each page carries a 100 mm
scale bar to check the print with a ruler.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.hand_model import HandModel
from services.calibrate.board import BoardSpec, CalibrationError

PAPERS_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}  # portrait width, height
PRINT_MARGIN_MM = 6.35  # a quarter inch: the unprintable border of most office printers
CAPTION_MM = 16.0  # caption lines and the scale bar under the board
SCALE_BAR_MM = 100.0
BOARD_PX_PER_MM = 10  # board raster: 0.1 mm per texel (30 mm square = 300 texels)
MARKER_PX_PER_BIT = 24


@dataclass(frozen=True)
class PrintedMarker:
    marker_id: int
    side_mm: float
    label: str


def palm_marker_list(hand: HandModel, root_id: int | None, root_mm: float) -> list[PrintedMarker]:
    """The glove's palm markers (from the hand model) and the root marker of `calibrate hand`."""
    out = [PrintedMarker(m.marker_id, m.side_m * 1000.0,
                         f"palm marker id {m.marker_id}: {m.face} face "
                         f"({'back of the hand' if m.face == 'dorsal' else 'palm side'})")
           for m in sorted(hand.palm_markers.values(), key=lambda m: m.marker_id)]
    if root_id is not None:
        if root_id in hand.palm_markers:
            raise CalibrationError(f"root marker id {root_id} is also a palm marker id; pick another "
                                   "--root-marker-id")
        out.append(PrintedMarker(root_id, root_mm, f"root marker id {root_id}: on the T2 fixture "
                                                   "(calibrate hand; docs/glove.md)"))
    return out


def _figure(paper: str, landscape: bool):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    w, h = PAPERS_MM[paper]
    if landscape:
        w, h = h, w
    fig = Figure(figsize=(w / 25.4, h / 25.4))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, w)
    ax.set_ylim(h, 0.0)  # millimetres, y down like the page
    ax.set_axis_off()
    return fig, ax, w, h


def _scale_bar(ax, x_mm: float, y_mm: float) -> None:
    ax.add_patch(_rect(x_mm, y_mm, SCALE_BAR_MM, 1.5, "black"))
    for k in range(0, int(SCALE_BAR_MM) + 1, 10):
        ax.plot([x_mm + k, x_mm + k], [y_mm, y_mm - (3.0 if k % 50 == 0 else 1.8)], color="black", lw=0.5)
    ax.text(x_mm + SCALE_BAR_MM + 3, y_mm + 0.8, f"{SCALE_BAR_MM:.0f} mm: measure it; printed at 100 % "
            "(no 'fit to page') this bar is exactly 100 mm", fontsize=6.5, va="center")


def _rect(x, y, w, h, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, facecolor=colour, edgecolor="none")


def _image(ax, img: np.ndarray, x_mm: float, y_mm: float, w_mm: float, h_mm: float) -> None:
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(x_mm, x_mm + w_mm, y_mm + h_mm, y_mm),
              interpolation="none", resample=False)


def board_page(spec: BoardSpec, paper: str = "a4"):
    """The board centred on a landscape page, with caption and scale bar; (figure, layout)."""
    fig, ax, W, H = _figure(paper, landscape=True)
    bw, bh = (v * 1000.0 for v in spec.size_m)
    free_w, free_h = W - 2 * PRINT_MARGIN_MM, H - 2 * PRINT_MARGIN_MM - CAPTION_MM
    if bw > free_w + 1e-9 or bh > free_h + 1e-9:
        sq = np.floor(min(free_w / spec.squares_x, free_h / spec.squares_y) * 2) / 2
        mk = np.floor(sq * spec.marker_m / spec.square_m * 2) / 2
        raise CalibrationError(
            f"the {spec.squares_x}x{spec.squares_y} board of {spec.square_m * 1000:g} mm squares is "
            f"{bw:.1f} x {bh:.1f} mm; {paper.upper()} prints at most {free_w:.1f} x {free_h:.1f} mm "
            f"next to its caption: use --square-mm {sq:g} --marker-mm {mk:g} (here and in every "
            "calibrate command), or fewer squares (--board)")
    x0 = (W - bw) / 2
    y0 = PRINT_MARGIN_MM + (free_h - bh) / 2
    px = BOARD_PX_PER_MM
    img = spec.board.generateImage((int(round(bw * px)), int(round(bh * px))), marginSize=0, borderBits=1)
    _image(ax, img, x0, y0, bw, bh)
    yc = H - PRINT_MARGIN_MM - CAPTION_MM + 4.0
    n_markers = len(spec.board.getIds())
    ax.text(x0, yc, f"ChArUco board {spec.squares_x}x{spec.squares_y}: squares {spec.square_m * 1000:g} mm, "
            f"markers {spec.marker_m * 1000:g} mm, {spec.dictionary} ids 0..{n_markers - 1}. Glue it flat "
            "on card or glass.", fontsize=7)
    flags = (f"--board {spec.squares_x}x{spec.squares_y} --square-mm {spec.square_m * 1000:g} "
             f"--marker-mm {spec.marker_m * 1000:g} --dict {spec.dictionary}")
    ax.text(x0, yc + 4.0, f"handtrack-calibrate intrinsics|extrinsics {flags}", fontsize=7,
            family="monospace")
    _scale_bar(ax, x0, yc + 9.5)
    return fig, {"paper_mm": (W, H), "board_mm": (x0, y0, bw, bh)}


def markers_page(markers: list[PrintedMarker], dictionary: int, paper: str = "a4",
                 dictionary_name: str = "DICT_4X4_50"):
    """The markers in a column on a portrait page, each with its quiet zone, cut line and label."""
    fig, ax, W, H = _figure(paper, landscape=False)
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    bits = d.markerSize + 2  # data bits plus the black border
    x = PRINT_MARGIN_MM + 8.0
    y = PRINT_MARGIN_MM + 16.0
    ax.text(PRINT_MARGIN_MM, PRINT_MARGIN_MM + 1.0,
            f"handtrack glove markers (ArUco {dictionary_name}), true size. Cut on the grey line: "
            "keep the white border, the detector needs it.", fontsize=7)
    placed = {}
    for m in markers:
        if m.marker_id >= d.bytesList.shape[0]:
            raise CalibrationError(f"marker id {m.marker_id} is not in the dictionary "
                                   f"(ids 0..{d.bytesList.shape[0] - 1})")
        quiet = m.side_mm / bits  # one bit of white all round
        if y + m.side_mm + 2 * quiet + 14.0 > H - PRINT_MARGIN_MM - 10.0:
            raise CalibrationError(f"the markers do not fit one {paper.upper()} page; print fewer or smaller")
        img = cv2.aruco.generateImageMarker(d, m.marker_id, bits * MARKER_PX_PER_BIT, borderBits=1)
        from matplotlib.patches import Rectangle

        ax.add_patch(Rectangle((x - quiet, y - quiet), m.side_mm + 2 * quiet, m.side_mm + 2 * quiet,
                               facecolor="none", edgecolor="0.6", lw=0.4, ls="--"))
        _image(ax, img, x, y, m.side_mm, m.side_mm)
        tx = x + m.side_mm + quiet + 6.0
        ax.text(tx, y + 3.0, m.label, fontsize=8, weight="bold")
        ax.text(tx, y + 8.0, f"{m.side_mm:g} mm black square, id {m.marker_id}; the arrow points to "
                "marker +y (the hand model's marker frame: x right, y up, z out of the face)", fontsize=6.5)
        ax.annotate("", xy=(x + m.side_mm / 2, y - quiet - 4.5), xytext=(x + m.side_mm / 2, y - quiet - 0.5),
                    arrowprops={"arrowstyle": "->", "lw": 0.6})
        placed[m.marker_id] = (x, y, m.side_mm)
        y += m.side_mm + 2 * quiet + 12.0
    _scale_bar(ax, PRINT_MARGIN_MM, H - PRINT_MARGIN_MM - 4.0)
    return fig, {"paper_mm": (W, H), "markers_mm": placed}


def save_page(fig, out: Path, dpi: int) -> None:
    suffix = out.suffix.lower()
    if suffix not in (".pdf", ".png"):
        raise CalibrationError(f"--out {out}: expected a .pdf or .png file")
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".pdf":
        fig.savefig(out, format="pdf")
    else:
        fig.savefig(out, format="png", dpi=dpi)
