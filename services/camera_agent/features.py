"""2-D feature extraction of the camera agent (paper III-B-1): palm markers, fingertip rings,
hand ROI and the evidence maps of the observation model.

Pipeline of `FeatureExtractor.extract` (one BGR frame -> `CameraObservation`, `FeatureDebug`):

1. Candidates: every `coarse_scale`-th pixel, segmented by a wide glove HSV range;
   connected components of plausible size are the places a hand can be. Everything after
   this works inside boxes, so the cost hardly grows with the resolution.
2. Palm markers: ArUco (DICT_4X4_50, only the hand's ids) on the grey crop of each
   candidate box; if none of the hand's markers is there (another glove colour, other
   light: the glove candidates fail), around where this camera last saw one (its reach
   box), else on the whole frame at most every `frame_search_every` frames, with a second
   threshold window (the candidate boxes come from the camera's remembered colour model
   when it has one). ArUco's rejected quads are read again (`_reread`: cell means
   thresholded between the border and the quiet zone, or correlated with the hand's codes
   when blur keeps isolated cells from the half-way level; also shrunk to where the border
   is when ArUco outlined the white margin); where no search finds one of the hand's
   markers, the quads the white quiet zone outlines (`_quiet_zone_quads`: a knuckle across
   the margin keeps them from ArUco) are read the same way (first around where this read
   found the camera's marker last frame). Once one of the hand's markers is decoded, none
   facing away from it (the dorsal and the palmar one) is looked for. Corners to sub-pixel accuracy as
   the paper does (`refine_corners_ls`): the outer contour of the black border is cut at its four
   corners, each side is fitted by least squares to many sub-pixel grey-level edge points
   along it, and adjacent sides are intersected; where the quiet zone's centre line
   (`refine_corners_band`: the light centroid in linear light, minus half the printed
   margin) gives a side more than 1.5 % apart, the edge is blurred and that holds (a
   blurred narrow quiet zone pulls edge points into the border: markers 2-7 % small).
   OpenCV's refinements are selectable (`corner_refinement`) and compared in
   `detector_eval.compare_corner_refinements`.
   Colour reference: the quiet zone is white paper, the band around the marker face is
   palm (glove). Where the configured glove colour no longer fits that band, the frame is
   white-balanced on the quiet zone and segmented with glove ranges taken from the band
   (`_marker_colour_model`); the camera keeps that model for frames without a marker
   (`colour_memory`), and ring candidates also come from ring-coloured pixels next to
   glove-coloured ones, without their blurred rim.
3. Glove segment: inside the marker candidate's box (grown for fingertips, bounded by the
   hand's reach from the marker) the glove mask at full resolution -- a tight HSV range on
   the 3x3-blurred image (sensor noise spreads the dark glove's hue), grown by hysteresis
   into wide-range pixels next to it -- with the marker face (black border + white quiet
   zone, which interrupts the glove) filled in. Without a marker, the largest
   glove-coloured candidate of plausible size is taken -- within the hand's reach of where
   this camera last saw its marker, if that was at most `hold_frames` frames ago, and
   not one next to another glove's marker (`extract(claimed=...)`). Without that held
   place, the hand is looked for by its rings on the whole frame (`ring_search`: groups of
   ring-coloured blobs next to dark pixels, the group with the most ring colours; its blob
   sizes give the palm-marker area) unless the configured glove's largest candidate holds
   most of them -- or no hand is reported.
4. Fingertip rings: holes of the glove segment that an iterated 3x3 closing fills (dilate
   N times, erode N times; N proportional to the marker side in px, as the paper says);
   the hand is the closed component holding the marker; holes = closed & ~glove. The
   closing also fills concavities of the silhouette with background, so the hole pixels
   are grouped by ring colour (widest colour range of each ring) before the connected
   components, with area limits relative to the palm-marker area. Each blob gets colour
   attributes -- pixel counts in nested, overlapping HSV ranges around its ring colour
   (the paper's multiple thresholds on the 3-D colour histogram), NORMALISED BY THE
   PALM-MARKER AREA -- plus mean hue (cos, sin), saturation, value and a few shape and
   context terms (`BLOB_FEATURE_NAMES`), and a `RingClassifier` gives the five finger
   classes and clutter. Blobs with P(clutter) > `clutter_max_prob` are dropped, the
   others carry their finger probabilities renormalised over the five fingers; on frames of
   the adapted classifier only the least clutter-like blob of each finger class is kept
   (`one_blob_per_finger`: each ring colour is on one finger).
5. Evidence maps inside the hand ROI (bounding box of the hand segment + margin): the hand
   mask (glove + accepted rings + marker face) and a Canny edge map, both uint8 0/1.

Pixel coordinates are OpenCV's (centre of the top-left pixel at (0, 0)). The extractor keeps
per camera id only where it last saw a marker and the last marker-confirmed colour model
(`reset()` forgets them); `detect_markers` alone is stateless.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.hand_model import FINGERS, HandModel
from common.observation import CameraObservation

N_FINGER_CLASSES = len(FINGERS)
CLUTTER_CLASS = N_FINGER_CLASSES  # class index 5

CORNER_REFINEMENTS = ("paper_ls", "subpix", "contour", "apriltag", "none")
_ARUCO_REFINE = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "paper_ls": cv2.aruco.CORNER_REFINE_NONE,  # ArUco's polygon corners seed the LS fit
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}
_K3 = np.ones((3, 3), np.uint8)
MARKER_SEARCHES = ("candidates_then_frame", "frame", "candidates")
_CONFIGURED = object()  # the configured glove colours fit the marker's palm band


def _srgb_to_linear_255() -> np.ndarray:
    c = np.arange(256) / 255.0
    return (255.0 * np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)).astype(np.float32)


_SRGB_TO_LINEAR_255 = _srgb_to_linear_255()  # uint8 sRGB -> linear light, 0..255 float32
_SRGB_TO_LINEAR_01 = (_SRGB_TO_LINEAR_255 / 255.0).astype(np.float32)


@dataclass(frozen=True)
class FeatureConfig:
    """Thresholds of the feature extractor. Units in the names; HSV is OpenCV's 8-bit HSV
    (H 0..179 in 2-degree steps, S and V 0..255). `_rel` sizes are relative to the palm
    marker's black-border side (lengths) or area (areas) in px."""

    # -- glove colour: the renderer's glove is RGB (30, 30, 42) shaded x0.5..1.5 -> H 120,
    # S 0.29 (shading keeps it), V 0.06..0.25; sensor noise at these low values spreads the
    # hue a lot (0.5..99.5 % of glove pixels: H 94..145, S 28..133, V 18..66), a 3x3 box blur
    # brings it back (H 111..129, S 57..96, V 20..64). Full resolution: blurred, tight range
    # (99.8 % of glove pixels, 0.7 % of cluttered background pixels: a wide range lets dark
    # background objects merge into the hand). Candidate search: unblurred, wide range.
    glove_blur_px: int = 3
    glove_hsv_lo: tuple[int, int, int] = (108, 50, 14)
    glove_hsv_hi: tuple[int, int, int] = (132, 100, 75)  # V < 0.3
    glove_coarse_hsv_lo: tuple[int, int, int] = (94, 28, 10)
    glove_coarse_hsv_hi: tuple[int, int, int] = (146, 136, 80)
    # hysteresis: unblurred pixels in the wide range within this many px of the tight-range
    # glove are glove too (thin fingertip pieces the blur mixes with rings and background)
    glove_grow_px: int = 4
    # -- candidates
    coarse_scale: int = 4  # subsampling of the candidate search (every 4th pixel: 0.03 ms)
    candidate_min_area_px: float = 500.0  # full-res glove px; a hand at 0.7 m has > 2500
    max_candidates: int = 4  # largest candidate boxes searched for markers
    candidate_margin_px: int = 6  # box margin for the ArUco crop (quiet zone, corner windows)
    # -- markers
    aruco_dictionary: int = cv2.aruco.DICT_4X4_50
    corner_refinement: str = "paper_ls"  # one of CORNER_REFINEMENTS
    # "frame": ArUco on the whole grey frame (1.8 ms VGA, one core), so a glove segmentation
    # that fails (other glove colour, light) cannot hide a marker; "candidates": only inside
    # glove-coloured candidate boxes (the old way); "candidates_then_frame": the boxes first,
    # the whole frame (and the second window) only if they hold none of the hand's markers
    marker_search: str = "candidates_then_frame"
    # a camera that saw no marker in its last frame searches the whole frame only every this
    # many frames (the cost of a palm turned away; 1: every frame)
    frame_search_every: int = 2
    # the candidate boxes of the marker search in the camera's remembered colour model
    # (`colour_memory`) when it has one, so they hold the glove there too (randomised
    # validation: found given visible 0.750 -> 0.763 on 2000-2019, 0.871 both on 2020-2039)
    memory_candidates: bool = True
    # threshold windows tried on the whole frame (2: the second only if the first finds none;
    # randomised validation 2000-2019: 1 window found 0.72 against 0.75, and searching every
    # frame with 1 window 0.75: the cost of a second window buys as much as searching twice
    # as often)
    frame_windows: int = 2
    # threshold windows tried in the tracked box (randomised validation: 1 finds as many as 2)
    track_windows: int = 1
    # corner fit on linearised intensities (sRGB decoded): a blurred edge's half-light point
    # is the true edge only in linear light (gamma-encoded values put it inside the black
    # border: the marker came out 0.2-7.5 % small)
    ls_linear_light: bool = True
    # ... for sides whose edge is wider than this (contrast / steepest slope, px; a step
    # blurred by sigma: 2.5 sigma, so sigma >= 1 px). Sharper edges are fitted on the encoded
    # values: the renderer anti-aliases in gamma space (default scene, all sides linear:
    # 0.77 % too big; threshold 1.6 px: corner RMS 0.025 -> 0.082 px)
    ls_linear_min_edge_width_px: float = 2.5
    # DICT_4X4_50 corrects 1 bit; OpenCV's default rate 0.6 corrects none, which loses ~1 in 8
    # small or oblique markers. Only the hand's ids inside glove candidates are accepted.
    aruco_error_correction_rate: float = 1.0
    # Adaptive-threshold windows (min, max, step px). OpenCV's default 3..23 step 10 runs three
    # thresholds; one 13 px window finds as many markers of 20..130 px side at 0.45 x the cost.
    aruco_threshold_windows_px: tuple[int, int, int] = (13, 13, 10)
    # share of each bit cell ignored at its edges when reading the bits (OpenCV 0.13): blurred
    # small markers (16-20 px, sigma ~0.9 px) read with 0.3: found 0.17 -> 0.35 on
    # randomised validation scenes 2000-2009
    aruco_cell_margin: float = 0.3
    # a second adaptive-threshold window, run only when the first finds none of the hand's
    # markers (randomised validation 2000-2011: 7 of 29 missed markers found; 5..33 tried)
    aruco_second_window_px: int = 23
    # ArUco's rejected quads read again (`FeatureExtractor._reread`): blurred, low-contrast
    # markers whose contour ArUco found but whose bits it could not read
    reread_rejected: bool = True
    reread_min_side_px: float = 8.0
    reread_quiet_offset_cells: float = 0.4  # quiet zone samples outside the border (zone: 0.78 cell)
    reread_min_contrast: float = 10.0  # grey levels between quiet zone and border
    reread_max_border_errors: int = 2  # of the 20 border cells
    reread_max_bit_errors: int = 1  # of 16 (DICT_4X4_50 corrects 1)
    # ... or read by correlation: the 36 cell means and 24 quiet-zone samples against the
    # hand's codes in 4 rotations (black border, white zone); a blurred isolated cell misses
    # the half-way threshold but keeps its sign. Accepted at correlation >= this with the
    # best code and this much ahead of the next (randomised validation 2000-2019: rejected
    # quads within 2.5 px of a true marker vs > 6 px from any, 0.7 / 0.1 keep 207 of 341
    # against 14 of 12079 before the corner-fit check; found given visible 0.65 -> 0.75,
    # no detection > 3 px off; 0.8: 0.71, 0.6: 0.77; 0: off)
    reread_min_corr: float = 0.7
    reread_corr_margin: float = 0.1
    # quad scales tried (the white margin's outline -> the border: 1 / (1 + 2 margin / side)
    # for margins of 0.1..0.2 side)
    reread_shrink: tuple[float, ...] = (0.83, 0.79, 0.75, 0.71)
    # ... and, where no search found one of the hand's markers, the quads the white quiet zone
    # outlines (`_quiet_zone_quads`): a knuckle or the glove's edge across the margin opens the
    # black border's contour into the glove, so ArUco has no quad there at all (rendered
    # two-hand seed 17: 119 of 132 lost frame-hand pairs, markers 24-29 px at 45-51 deg, 94-96 %
    # unoccluded); the convex hull of the bright margin still is its outline, read shrunk to
    # the border by `reread_shrink` and kept only if the corner fit confirms it (randomised
    # validation 2000-2019, 15 frames each: found given visible 0.766 -> 0.957, partly covered
    # markers 9 -> 24 of 65, reads > 3 px off 0 -> 2; extraction CPU +35 % there, where the
    # glove segment fails and the whole frame is searched; the detector's dollied default
    # sequence, 100 frames: 0.926 -> 0.992, 7 -> 16 of 35, CPU mean +28 %, median +10 %)
    reread_quiet_zone: bool = True
    reread_quiet_zone_c: float = 7.0  # grey levels above the local mean (ArUco's constant)
    reread_quiet_zone_frame: bool = True  # also on the whole-frame search (not only in boxes)
    # after a quiet-zone search of a camera found nothing, the next ones are skipped until this
    # many frames have passed (a hand turned away costs the search on every frame otherwise:
    # bench_agent's default frames, paired: +5.3 ms per frame at 1, a read delayed by at most
    # this many frames - 1 when a cut margin comes into view; once read, searched every frame)
    reread_quiet_zone_every: int = 3
    # a camera whose quiet-zone search read its marker looks first within this many marker sides
    # around it in the next frame (the marker 1 + 2 x this wide: motion and the margin's hull),
    # then in the boxes as before (bench_agent's default camera with a cut margin: the search
    # ~15x fewer pixels; 0: off)
    reread_quiet_zone_box_rel: float = 1.0
    marker_quiet_zone_rel: float = 0.13  # white margin / side (4 mm on 30 mm); bridged into the glove
    ls_profile_spacing_px: float = 0.75  # between edge profiles along a side
    ls_side_trim: float = 0.12  # fraction of each side near the corners left out of the fit
    ls_profile_step_px: float = 0.2  # sampling step along a profile
    ls_inner_extent_rel: float = 0.7  # profile reach into the black border, x cell (side / 6)
    ls_outer_extent_rel: float = 0.7  # profile reach into the quiet zone, x its width
    ls_min_contrast: float = 12.0  # grey levels between quiet zone and border for a usable side
    ls_iterations: int = 1  # re-sample along the refined sides (a 2nd pass: 0.03 -> 0.02 px RMS, +0.6 ms)
    ls_robust_c_px: float = 1.0  # Tukey biweight width: edge points this far from the line get weight 0
    ls_robust_iterations: int = 2
    ls_max_shift_px: float = 2.5  # refined corner further than this from ArUco's: keep ArUco's
    # -- colour reference from the decoded markers (white balance, this frame's glove colour)
    marker_colour_reference: bool = True
    # a frame without a marker uses the camera's last marker-confirmed colour model (the
    # extractor then keeps that much state per camera id)
    colour_memory: bool = True
    glove_band_rel: tuple[float, float] = (1.4, 1.9)  # palm band around the marker (x the black border)
    glove_max_v_per_white: float = 0.6  # band pixels darker than this x the quiet zone's V are glove
    glove_band_min_px: int = 40
    glove_band_percentiles: tuple[float, float] = (3.0, 97.0)  # of the band's dark pixels
    glove_band_v_scale: float = 1.3  # V range widened by this factor down and up
    glove_band_s_margin: float = 12.0  # S range widened by this
    # the configured ranges are kept while this share of the palm band is in them (default
    # scene seed 7: 5th percentile 0.91, 3 of 600 frames below 0.6, none below 0.3;
    # randomised validation scenes 2000-2005: 95th percentile 0.08). 0.3 kept the configured
    # ranges on black gloves with a blue cast (randomised validation 2000-2019: 39 marker
    # frames, rings found 14 of 109); 0.6: ring recall 0.31 -> 0.35 there, default unchanged
    glove_band_fit_frac: float = 0.6
    glove_neutral_max_s: float = 40.0  # median S below this: near-neutral glove, hue left open
    glove_coarse_margin_hsv: tuple[tuple[int, int, int], tuple[int, int, int]] = ((14, 22, 4), (14, 36, 5))
    # -- corners from the quiet zone's centre line (`refine_corners_band`)
    band_refine: bool = True
    band_inner_cells: float = 0.6  # profile start inside the black border (cells of side / 6)
    band_outer_rel: float = 2.0  # profile end beyond the border, x the quiet zone width
    band_iterations: int = 2
    band_profile_spacing_px: float = 1.5  # between profiles along a side
    band_profile_step_px: float = 0.3  # sampling step along a profile
    band_max_shift_px: float = 4.0  # from ArUco's corners; further: not used
    # used instead of the edge fit when their side lengths differ by more than this (randomised
    # validation 2000-2011: |scale error| median 4.2 % -> 0.47 %; default scene: 2 of 49
    # markers switch, median unchanged); inner 0.6 cell / outer 2 quiet zones chosen there
    band_switch_rel: float = 0.015
    marker_margin_m: float = 0.004  # printed white quiet zone around the black border
    # larger markers keep the edge fit: their quiet zone is wide against any blur here, and the
    # centroid is disturbed by fingers over the zone (default scene, >= 40 px: corner RMS
    # 0.03 -> 0.15 px with the band on every marker)
    band_max_side_px: float = 36.0
    # ring-coloured pixels within this many px of the hand's glove are ring candidates when
    # the colour reference is in use (randomised validation 2000-2009, frames with a marker:
    # rings with a candidate blob 0.59 -> 0.61; with the rim dropped below: 0.72)
    ring_touch_px: int = 3
    # ... and their pixels darker than this x the brightest within 2 px are left out (the
    # blur's blend of ring and glove, which made blobs mostly not ring)
    ring_core_v_rel: float = 0.7
    # -- glove segment and ROI
    tip_margin_rel: float = 0.9  # candidate box growth for fingertips cut off by their rings
    # search box at most this many (longest) marker sides from the marker centre: on renders
    # of the default hand no hand pixel is further than 5.9 (99 %: 5.7)
    hand_reach_rel: float = 7.0
    roi_margin_px: int = 8  # hand ROI = segment bounding box + this (edge search band)
    # no marker, but this camera saw one at most this many frames ago: the hand is the
    # largest glove candidate (camera's colour model) within `hold_reach_rel` x the last
    # marker's longest side of where it was, and the last marker's area is the normaliser
    # (a larger dark thing elsewhere is not taken for the hand; 0: off)
    # (randomised validation 2000-2019, 10 frames at 10 Hz per scene: 10 frames gave ring
    # recall 0.299 -> 0.311, precision 0.733 -> 0.761; default scene unchanged)
    hold_frames: int = 10
    # ring candidates from colour, beside the segment's holes (frames on the marker's colour
    # model): ring-coloured pixels next to dark ones in the hand's reach (from the marker,
    # else the held place), found on a 1/`ring_colour_scale` image, then read at full
    # resolution (randomised validation 2000-2019 / 2020-2039, with the adapted classifier
    # retrained with them and `adapted_clutter_max_prob` 0.4: ring recall 0.33 -> 0.37 /
    # 0.32 -> 0.38, precision 0.76 -> 0.70 / 0.63 -> 0.63)
    ring_colour_candidates: bool = True
    ring_colour_scale: int = 2
    ring_dark_touch_px: int = 3  # a ring candidate has a dark (glove) pixel this near
    ring_colour_grow_rel: float = 0.6  # ROI grown around a colour candidate, x marker side
    ring_colour_max_boxes: int = 24  # largest colour candidates; as many more blobs are classified
    ring_colour_configured: bool = False  # also where the configured colours fit (the default scene: off)
    ring_colour_clutter_max_prob: float = 0.2  # stricter clutter cut for blobs of the colour candidates only
    hold_reach_rel: float = 7.0
    # no marker and no held place: the hand is looked for by its rings on the whole frame
    # (1/`ring_colour_scale`): ring-coloured blobs next to dark pixels, grouped by distance
    # (`ring_search_reach_rel` x the blob's sqrt(area), clipped to `ring_search_reach_px`;
    # validation truth: thumb-to-little spread / sqrt(ring px) 4..18, 5..95 %); the group
    # with the most ring colours (>= `ring_search_min_colours`) is the hand, the palm-marker
    # area its median blob area / `ring_area_per_marker_area` (validation truth: median 0.16)
    ring_search: bool = True
    ring_search_configured: bool = True  # also without a colour model from the marker
    ring_search_adapted: bool = True  # ... classified by the adapted classifier there too
    # the ROI within this x the marker side of the search box (3: default scene recall 0.972 -> 0.967)
    ring_search_clip_rel: float = 6.0
    ring_search_min_area_px: float = 8.0
    ring_search_max_area_px: float = 600.0
    ring_search_max_blobs: int = 48
    ring_search_reach_rel: float = 10.0
    ring_search_reach_px: tuple[float, float] = (30.0, 160.0)
    ring_search_area_ratio: float = 6.0  # a group's blobs are within this factor of its centre's area
    ring_search_min_colours: int = 2
    ring_search_range: int = -1  # colour range (`ring_ranges`) of the blobs' pixels
    # the configured glove's largest candidate holds the rings' hand also when this many of the
    # group's ring colours are in its box (0: only when half its blobs are; the default scene's
    # group takes in ring-coloured background up to 400 px away, and its ROI costs 2.5x the
    # glove's: bench_agent's camera without a marker 26 -> 15 ms; detector, default scene:
    # ring recall 0.972 unchanged, precision 0.9772 -> 0.9777; randomised validation 2000-2009,
    # 200 frames: recall 0.542 -> 0.538, precision 0.794 -> 0.795; at 2: more recall lost)
    ring_search_glove_colours: int = 3
    ring_search_pad_rel: float = 3.0  # search box = group box + this x sqrt(median blob area)
    ring_area_per_marker_area: float = 0.16
    fallback_min_area_px: float = 1500.0  # no marker: largest candidate if at least this big
    fallback_max_area_frac: float = 0.35  # ... and at most this fraction of the image
    # no marker: palm-marker area estimated from the glove area (median ratio on renders 0.061,
    # 10..90 %: 0.027..0.087)
    marker_area_per_glove_px: float = 0.06
    # -- closing (paper: 3x3 kernel iterated, iterations in proportion to the marker size)
    # N per px of the marker's longest side; a ring band is 8 mm = 0.27 side long at the
    # marker's depth, fingers nearer the camera show it longer: 2 N = 0.64 side bridges it
    closing_iters_per_side_px: float = 0.32
    closing_min_iters: int = 2
    closing_max_iters: int = 24
    # -- blobs
    blob_min_area_px: float = 4.0
    blob_min_area_rel: float = 0.004  # x marker area (a side-on ring is ~0.15)
    blob_max_area_rel: float = 3.0  # x marker area (a ring much nearer than the marker is big)
    max_blobs: int = 24  # largest blobs classified per frame
    clutter_max_prob: float = 0.5  # a blob with P(clutter) above this is dropped
    # frames on the adapted classifier: of the kept blobs of one finger class only the least
    # clutter-like (each ring colour is on one finger; randomised validation 2000-2019 with the
    # retrained adapted classifier: ring recall 0.54 -> 0.52, precision 0.69 -> 0.80)
    one_blob_per_finger: bool = True
    # the same for the adapted classifier (its model of the light-free attributes, validation
    # 2000-2009 / 2010-2029: 0.4: recall 0.560 / 0.590 at precision 0.859 / 0.828; 0.45: 0.568 /
    # 0.601 at 0.848 / 0.816; 0.5: 0.574 / 0.607 at 0.838 / 0.802)
    adapted_clutter_max_prob: float = 0.45
    # Overlapping colour ranges around each ring colour (the paper's multiple thresholds on
    # the 3-D colour histogram), nested: (hue half-width, |S - S_ring| max, V min). The widest
    # one also decides which hole pixels can belong to a ring blob (the closing fills
    # concavities of the silhouette with background too; a ring next to one would merge).
    ring_ranges: tuple[tuple[int, int, int], ...] = ((2, 20, 100), (5, 50, 70), (10, 100, 50))
    # -- evidence maps
    canny_lo: float = 30.0  # grey levels (Sobel 3x3, L2 gradient)
    canny_hi: float = 80.0

    def __post_init__(self) -> None:
        if self.corner_refinement not in CORNER_REFINEMENTS:
            raise ValueError(f"corner_refinement: expected one of {CORNER_REFINEMENTS}, "
                             f"got {self.corner_refinement!r}")
        if self.marker_search not in MARKER_SEARCHES:
            raise ValueError(f"marker_search: expected one of {MARKER_SEARCHES}, got {self.marker_search!r}")
        if self.coarse_scale < 1:
            raise ValueError(f"coarse_scale: expected >= 1, got {self.coarse_scale}")


def blob_feature_names(n_rings: int = N_FINGER_CLASSES, n_ranges: int = 3) -> tuple[str, ...]:
    """Names of the blob attribute vector, in order."""
    names = [f"ring{f}_range{k}_per_marker_area" for f in range(n_rings) for k in range(n_ranges)]
    names += ["area_per_marker_area", "hue_cos", "hue_sin", "sat_mean", "val_mean", "hue_spread",
              "val_std", "glove_boundary_frac", "glove_around_frac", "fill_ratio", "axis_ratio",
              "marker_dist_per_side"]
    names += [f"range{k}_frac" for k in range(n_ranges)]
    names += ["wb_log_shading", "wb_chroma_r", "wb_chroma_g", "wb_chroma_b", "same_colour_rank",
              "same_colour_count", "colour_beyond_per_px"]
    return tuple(names)


BLOB_FEATURE_NAMES = blob_feature_names()
N_BLOB_FEATURES = len(BLOB_FEATURE_NAMES)
# the attributes before the scale- and light-free ones (the shipped default-scene model's)
BASE_BLOB_FEATURE_NAMES = BLOB_FEATURE_NAMES[: BLOB_FEATURE_NAMES.index("marker_dist_per_side") + 1]


@dataclass
class FeatureDebug:
    """Intermediate results of one `extract` call (for evaluation, training and display).
    Arrays named `_roi0` are in the search box `roi0_xywh_px`, blob arrays are per candidate
    blob (before the clutter filter)."""

    timings_ms: dict[str, float] = field(default_factory=dict)
    candidate_boxes_xywh_px: list[tuple[int, int, int, int]] = field(default_factory=list)
    # "marker" | "held" (last marker's place) | "rings" (`FeatureConfig.ring_search`) |
    # "glove_estimate" | "none"
    marker_source: str = "none"
    marker_area_px: float = float("nan")  # normaliser of the blob attributes
    closing_iterations: int = 0
    roi0_xywh_px: tuple[int, int, int, int] | None = None
    glove_roi0: np.ndarray | None = None  # uint8 0/1
    hand_region_roi0: np.ndarray | None = None  # uint8 0/1 (closed hand segment)
    blob_labels_roi0: np.ndarray | None = None  # int32: 0 none, k + 1 = blob k
    blob_features: np.ndarray = field(default_factory=lambda: np.zeros((0, N_BLOB_FEATURES), np.float32))
    blob_centroids_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    blob_areas_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    blob_proba: np.ndarray = field(default_factory=lambda: np.zeros((0, N_FINGER_CLASSES + 1)))
    blob_kept: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    aruco_corners_px: dict[int, np.ndarray] = field(default_factory=dict)  # before refinement
    marker_colour: bool = False  # white balance and glove ranges from the marker this frame
    blob_adapted: bool = False  # the blobs are the adapted classifier's (`adapted_classifier`)
    # per blob: share of its pixels from the colour candidates (`ring_colour_candidates`)
    blob_colour_cand_frac: np.ndarray = field(default_factory=lambda: np.zeros(0))


# ----------------------------------------------------------------------------- corners


_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])
_NEXT2 = np.array([2, 3, 0, 1])


def _side_normals(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per side j (corner j -> j + 1): start (4, 2), vector (4, 2), outward unit normal."""
    d = corners[_NEXT] - corners
    length = np.sqrt((d * d).sum(axis=1))
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) / np.maximum(length, 1e-9)[:, None]
    mid = corners + 0.5 * d - corners.mean(axis=0)
    n *= np.where((mid * n).sum(axis=1) < 0, -1.0, 1.0)[:, None]
    return corners, d, n


def _sample_crop(grey: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(float32 crop of `grey`, `pts` (..., 2) float32 in it) holding every sample's bilinear
    neighbours (the whole image when a sample is not finite)."""
    flat = pts.reshape(-1, 2)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return (grey if grey.dtype == np.float32 else grey.astype(np.float32)), pts
    x0, y0 = max(int(math.floor(lo[0])) - 1, 0), max(int(math.floor(lo[1])) - 1, 0)
    x1, y1 = min(int(math.ceil(hi[0])) + 2, grey.shape[1]), min(int(math.ceil(hi[1])) + 2, grey.shape[0])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return (grey if grey.dtype == np.float32 else grey.astype(np.float32)), pts
    crop = grey[y0:y1, x0:x1].astype(np.float32)
    return crop, pts - np.array([x0, y0], np.float32)


def _median_rows(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=1) of an (m, k) array, the same values without its overhead."""
    k = x.shape[1]
    h = k // 2
    if k % 2:
        return np.partition(x, h, axis=1)[:, h]
    p = np.partition(x, (h - 1, h), axis=1)
    return (p[:, h - 1] + p[:, h]) / 2


def _robust_level(x: np.ndarray) -> np.ndarray:
    """Per row of (m, k): the mean of the middle half (a cheap robust level)."""
    k = x.shape[1]
    q = k // 4
    return np.sort(x, axis=1)[:, q:k - q].mean(axis=1)


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def refine_corners_ls(grey: np.ndarray, corners: np.ndarray, cfg: FeatureConfig,
                      offset_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray | None:
    """The paper's sub-pixel corners: least-squares lines through the black border's outer
    edge, one per side, intersected.

    `grey` is a uint8 (or float32) image whose pixel (0, 0) is at image position
    `offset_xy`; `corners` (4, 2) the rough corners in image coordinates (ArUco order).
    Each side, minus `ls_side_trim` at either end (the contour is cut at the corners), is
    sampled by profiles along its outward normal from `ls_inner_extent_rel` cells inside the
    black border to `ls_outer_extent_rel` quiet-zone widths outside it (bilinear; cell and
    quiet zone foreshortened as the marker's extent along that normal). The edge point of
    a profile is where its integral balances between the side's dark and bright levels
    (the moment / area edge estimator: unbiased for a blurred step, far less noisy than a
    gradient peak). Each side's edge offsets e(t) along the side (t in 0..1) are fitted by
    least squares with a line e = alpha + beta t (the side's line in its own frame), then
    reweighted by Tukey's biweight (`ls_robust_c_px`, `ls_robust_iterations`: a finger over
    the quiet zone bends the edge), and adjacent lines are intersected. Returns (4, 2)
    corners, or None if a side has too little contrast or too few points.
    """
    off = np.asarray(offset_xy, dtype=np.float64)
    c = np.asarray(corners, dtype=np.float64) - off
    dc = c[_NEXT] - c
    side_px = float(np.sqrt((dc * dc).sum(axis=1)).mean())
    if not np.isfinite(side_px) or side_px < 6:
        return None
    n_s = max(8, int(round((1.0 / 6.0 * cfg.ls_inner_extent_rel + cfg.marker_quiet_zone_rel
                            * cfg.ls_outer_extent_rel) * side_px / cfg.ls_profile_step_px)) + 1)
    u = np.linspace(0.0, 1.0, n_s)
    n_end = max(2, n_s // 8)  # samples averaged for the levels at each end
    k = max(6, int(side_px * (1 - 2 * cfg.ls_side_trim) / cfg.ls_profile_spacing_px))
    t = np.linspace(cfg.ls_side_trim, 1 - cfg.ls_side_trim, k)
    for _ in range(max(1, cfg.ls_iterations)):
        a, d, n = _side_normals(c)
        # extent of the marker along each side's normal (foreshortened cell and quiet zone)
        height = np.abs(((c[_NEXT2] + c[_PREV]) * 0.5 - a) * n).sum(axis=1)
        r_in = np.maximum(cfg.ls_inner_extent_rel * height / 6.0, 1.0)  # (4,)
        r_out = np.maximum(cfg.ls_outer_extent_rel * cfg.marker_quiet_zone_rel * height, 1.0)
        s = -r_in[:, None] + (r_in + r_out)[:, None] * u[None, :]  # (4, S) offsets along the normal
        step = (r_in + r_out) / (n_s - 1)
        base = a[:, None, :] + t[None, :, None] * d[:, None, :]  # (4, k, 2)
        pts = (base[:, :, None, :] + s[:, None, :, None] * n[:, None, None, :]).astype(np.float32)
        # only the samples' neighbourhood as float (bilinear reads floor(x) and floor(x) + 1;
        # an integer offset leaves float32 coordinates exact): the values of the whole image's
        img, pts = _sample_crop(grey, pts)
        prof = cv2.remap(img, pts[..., 0].reshape(4 * k, -1), pts[..., 1].reshape(4 * k, -1),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(4, k, -1)
        if cfg.ls_linear_light:
            # edge width (contrast / steepest slope of the side's mean profile): sharp edges are
            # the renderer's gamma-space anti-aliasing, fitted as encoded; blurred ones in light
            mp = prof.mean(axis=1)
            slope = np.abs(np.diff(mp, axis=1)).max(axis=1) / np.maximum(step, 1e-9)
            width = np.abs(mp[:, -n_end:].mean(axis=1) - mp[:, :n_end].mean(axis=1)) / np.maximum(slope, 1e-9)
            lin = width > cfg.ls_linear_min_edge_width_px
            if lin.any():
                x = np.clip(prof[lin] / 255.0, 0.0, 1.0)
                prof = prof.copy()
                prof[lin] = 255.0 * np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
        dark = _robust_level(prof[:, :, :n_end].mean(axis=2))  # (4,)
        bright = _robust_level(prof[:, :, -n_end:].mean(axis=2))
        contrast = bright - dark
        if np.any(contrast < cfg.ls_min_contrast):
            return None
        frac = np.clip((prof - dark[:, None, None]) / contrast[:, None, None], 0.0, 1.0)
        integral = step[:, None] * (frac.sum(axis=2) - 0.5 * (frac[:, :, 0] + frac[:, :, -1]))
        e = r_out[:, None] - integral  # (4, k) edge offset along the normal
        w = ((e > -r_in[:, None] + 0.3) & (e < r_out[:, None] - 0.3)).astype(np.float64)
        c = _corners_from_edges(e, w, t, a, d, n, side_px, cfg)
        if c is None:
            return None
    return c + off


def refine_corners_band(grey: np.ndarray, corners: np.ndarray, cfg: FeatureConfig, quiet_rel: float,
                        offset_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray | None:
    """Corners of a blurred marker from the centre line of its white quiet zone.

    In linear light (sRGB decoded) the quiet zone is a bright band between the black
    border and the dark glove, both near zero; any symmetric blur (defocus, motion) keeps
    the centroid of the band's light where it was, however much it lowers and widens the
    band, while edge points at a half level or by the moment estimator move into the
    border once the band is about as narrow as the blur. Each profile along a side's
    normal (from `band_inner_cells` cells inside the border to `band_outer_rel` quiet-zone
    widths beyond it) gives the centroid of its light above the side's dark level; the
    border's edge is that minus half the quiet zone (`quiet_rel` x the side). Lines through
    the edge points (least squares, Tukey reweighting, as `refine_corners_ls`) are
    intersected; `band_iterations` times, resampling along the refined sides."""
    off = np.asarray(offset_xy, dtype=np.float64)
    c = np.asarray(corners, dtype=np.float64) - off
    dc = c[_NEXT] - c
    side_px = float(np.sqrt((dc * dc).sum(axis=1)).mean())
    if not np.isfinite(side_px) or side_px < 6:
        return None
    # the marker's neighbourhood only, linearised by a lookup table (values 0..1)
    reach = side_px * (cfg.band_inner_cells / 6 + cfg.band_outer_rel * quiet_rel) + 4
    x0, y0 = (max(int(v - reach), 0) for v in c.min(axis=0))
    x1 = min(int(c[:, 0].max() + reach) + 2, grey.shape[1])
    y1 = min(int(c[:, 1].max() + reach) + 2, grey.shape[0])
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    crop = grey[y0:y1, x0:x1]
    if crop.dtype != np.uint8:
        crop = np.clip(crop + 0.5, 0, 255).astype(np.uint8)
    img = _SRGB_TO_LINEAR_01[crop]
    c = c - (x0, y0)
    off = off + (x0, y0)
    k = max(6, int(side_px * (1 - 2 * cfg.ls_side_trim) / cfg.band_profile_spacing_px))
    t = np.linspace(cfg.ls_side_trim, 1 - cfg.ls_side_trim, k)
    step = cfg.band_profile_step_px
    for _ in range(max(1, cfg.band_iterations)):
        a, d, n = _side_normals(c)
        height = np.abs(((c[_NEXT2] + c[_PREV]) * 0.5 - a) * n).sum(axis=1)  # (4,) foreshortened
        q = quiet_rel * height
        s_in = cfg.band_inner_cells * height / 6.0
        s_out = cfg.band_outer_rel * q
        n_s = max(8, int(np.ceil((s_in + s_out).max() / step)) + 1)
        u = np.linspace(0.0, 1.0, n_s)
        s = -s_in[:, None] + (s_in + s_out)[:, None] * u[None, :]  # (4, S)
        ds = (s_in + s_out) / (n_s - 1)
        base = a[:, None, :] + t[None, :, None] * d[:, None, :]
        pts = (base[:, :, None, :] + s[:, None, :, None] * n[:, None, None, :]).astype(np.float32)
        lin = cv2.remap(img, pts[..., 0].reshape(4 * k, -1), pts[..., 1].reshape(4 * k, -1),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(4, k, -1)
        dark = np.minimum(_robust_level(lin[:, :, :3].mean(axis=2)),
                          _robust_level(lin[:, :, -3:].mean(axis=2)))
        wgt = np.clip(lin - dark[:, None, None], 0.0, None)
        mass = wgt.sum(axis=2) * ds[:, None]  # (4, k) light of the band x px
        peak = lin.max(axis=2) - dark[:, None]
        if np.any(_median_rows(peak) * 255.0 < cfg.ls_min_contrast / 4):
            return None
        centre = (wgt * s[:, None, :]).sum(axis=2) * ds[:, None] / np.maximum(mass, 1e-9)
        e = centre - 0.5 * q[:, None]
        w = ((mass > 0.25 * _median_rows(mass)[:, None])
             & (e > -s_in[:, None] + 0.3) & (e < s_out[:, None])).astype(np.float64)
        c = _corners_from_edges(e, w, t, a, d, n, side_px, cfg)
        if c is None:
            return None
    return c + off


def _corners_from_edges(e: np.ndarray, w: np.ndarray, t: np.ndarray, a: np.ndarray, d: np.ndarray,
                        n: np.ndarray, side_px: float, cfg: FeatureConfig) -> np.ndarray | None:
    """(4, 2) corners from the edge offsets e (4, k) with weights w along each side's normal:
    lines fitted per side, then intersected; None with fewer than 4 edge samples on a side, or
    when a fit or an intersection fails."""
    if np.any(w.sum(axis=1) < 4):
        return None
    fit = _lines_from_edges(e, w, t, cfg)
    if fit is None:
        return None
    return _corners_from_lines(a, d, n, *fit, side_px)


def _corners_from_lines(a: np.ndarray, d: np.ndarray, n: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
                        side_px: float) -> np.ndarray | None:
    """(4, 2) corners where the fitted sides meet: side j is x = P_j + v D_j with P = a + alpha n,
    D = d + beta n, and corner i joins side i - 1 and side i; None for near-parallel sides."""
    P = a + alpha[:, None] * n
    D = d + beta[:, None] * n
    Pa, Da = P[_PREV], D[_PREV]
    den = _cross2(D, Da)
    if np.any(np.abs(den) < 1e-6 * side_px * side_px):
        return None
    v = _cross2(Pa - P, Da) / den  # from P + v D = Pa + u Da
    return P + v[:, None] * D


def _lines_from_edges(e: np.ndarray, w: np.ndarray, t: np.ndarray, cfg: FeatureConfig):
    """Per side: the line e = alpha + beta t through the edge offsets e (4, k) with weights
    w (4, k), reweighted by Tukey's biweight. (alpha, beta) or None."""
    T2 = np.stack([np.ones(len(t)), t, t * t], axis=1)  # (k, 3): S = w @ T2 sums w, w t, w t^2
    wk = w
    alpha = beta = None
    for it in range(cfg.ls_robust_iterations + 1):
        S = wk @ T2
        Se = (wk * e) @ T2[:, :2]
        det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
        if np.any(det < 1e-9):
            return None
        alpha = (S[:, 2] * Se[:, 0] - S[:, 1] * Se[:, 1]) / det
        beta = (S[:, 0] * Se[:, 1] - S[:, 1] * Se[:, 0]) / det
        if it == cfg.ls_robust_iterations:
            break
        r = (e - alpha[:, None] - beta[:, None] * t[None, :]) / cfg.ls_robust_c_px
        w2 = w * np.square(np.clip(1.0 - r * r, 0.0, None))
        if np.any(w2.sum(axis=1) < 2.0):
            break
        wk = w2
    return alpha, beta


# ----------------------------------------------------------------------------- helpers


def _square_to_quads(q: np.ndarray) -> np.ndarray:
    """Homographies (m, 3, 3) taking the unit square's corners (0, 0), (1, 0), (1, 1), (0, 1)
    to the quads q (m, 4, 2) (Heckbert's closed form, all quads at once)."""
    x, y = q[..., 0], q[..., 1]
    dx1, dx2, dx3 = x[:, 1] - x[:, 2], x[:, 3] - x[:, 2], x[:, 0] - x[:, 1] + x[:, 2] - x[:, 3]
    dy1, dy2, dy3 = y[:, 1] - y[:, 2], y[:, 3] - y[:, 2], y[:, 0] - y[:, 1] + y[:, 2] - y[:, 3]
    den = dx1 * dy2 - dy1 * dx2
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    g = (dx3 * dy2 - dy3 * dx2) / den
    h = (dx1 * dy3 - dy1 * dx3) / den
    H = np.empty((len(q), 3, 3))
    H[:, 0, 0] = x[:, 1] - x[:, 0] + g * x[:, 1]
    H[:, 0, 1] = x[:, 3] - x[:, 0] + h * x[:, 3]
    H[:, 0, 2] = x[:, 0]
    H[:, 1, 0] = y[:, 1] - y[:, 0] + g * y[:, 1]
    H[:, 1, 1] = y[:, 3] - y[:, 0] + h * y[:, 3]
    H[:, 1, 2] = y[:, 0]
    H[:, 2, 0], H[:, 2, 1], H[:, 2, 2] = g, h, 1.0
    return H


def _quiet_zone_quads(grey: np.ndarray, window_px: int, c: float, min_side_px: float,
                      decoded=(), cut_edges: tuple[bool, bool, bool, bool] | None = None) -> list[np.ndarray]:
    """Quads (1, 4, 2) outlined by bright regions of `grey` (adaptive mean threshold, `c`
    above the `window_px` mean): each outer contour's convex hull simplified to 4 vertices,
    in ArUco's corner order (clockwise on the image), except those around a `decoded`
    marker's corners (any id: that quiet zone is that marker's). A marker's quiet zone cut
    by the glove is a broken ring, whose hull is still the margin's outline. `cut_edges`
    (left, top, right, bottom): edges of a crop inside the image; a region touching one may
    go on beyond it (its hull is not the whole region's) and is left out."""
    bright = cv2.adaptiveThreshold(grey, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, window_px, -c)
    contours, _ = cv2.findContours(bright, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    # a margin's outline is at least the border's side (quads under min_side_px the re-read
    # drops) and at most 4:1 (the re-read's limit): most of a cluttered frame's ~900 bright
    # specks are out before their hulls are taken
    starts = np.zeros(len(contours), np.int64)
    np.cumsum(np.fromiter(map(len, contours[:-1]), np.int64, len(contours) - 1), out=starts[1:])
    pts = np.concatenate(contours).reshape(-1, 2)
    lo, hi = np.minimum.reduceat(pts, starts), np.maximum.reduceat(pts, starts)
    wh = hi - lo + 1  # boundingRect's w, h
    big, small = wh.max(axis=1), wh.min(axis=1)
    keep = (big >= min_side_px / 0.83) & (4 * small >= big)
    if cut_edges is not None:
        h, w = grey.shape
        touches = (lo[:, 0] <= 0, lo[:, 1] <= 0, hi[:, 0] >= w - 1, hi[:, 1] >= h - 1)
        for edge, touch in zip(cut_edges, touches, strict=True):
            if edge:
                keep &= ~touch
    four = []
    for i in np.flatnonzero(keep):
        hull = cv2.convexHull(contours[i])
        q = cv2.approxPolyDP(hull, 0.06 * cv2.arcLength(hull, True), True)
        if len(q) == 4:
            four.append(q.reshape(4, 2))
    if not four:
        return []
    q = np.asarray(four)  # (m, 4, 2): every simplified hull's turn signs at once
    d = q[:, _NEXT] - q
    turn = d[:, :, 0] * d[:, _NEXT, 1] - d[:, :, 1] * d[:, _NEXT, 0]
    cw, ccw = np.all(turn > 0, axis=1), np.all(turn < 0, axis=1)
    q = np.where(ccw[:, None, None], q[:, ::-1], q)
    out = [qi.reshape(1, 4, 2).astype(np.float32) for qi in q[cw | ccw]]
    if out and len(decoded):
        known = np.asarray([np.asarray(d, np.float64).reshape(4, 2) for d in decoded])
        centres = np.asarray(out, np.float64).reshape(-1, 4, 2).mean(axis=1)
        off = np.linalg.norm(centres[:, None] - known.mean(axis=1)[None], axis=2)  # (quads, decoded)
        side = np.linalg.norm(known - np.roll(known, -1, axis=1), axis=2).mean(axis=1)
        out = [q for q, near in zip(out, np.any(off < 0.5 * side[None], axis=1), strict=True) if not near]
    return out


_K5 = np.ones((5, 5), np.uint8)
_CORE_V_LUTS: dict[float, np.ndarray] = {}


def _core_v_lut(rel: float) -> np.ndarray:
    """uint8 LUT of d: the least v (0..255) not below rel x d in float32, so that
    v < lut[d] is v < rel * float32(d) without the float image."""
    lut = _CORE_V_LUTS.get(rel)
    if lut is None:
        t = np.float32(rel) * np.arange(256, dtype=np.float32)
        lut = _CORE_V_LUTS[rel] = (np.arange(256)[None, :] < t[:, None]).sum(axis=1).astype(np.uint8)
    return lut


def _components(mask: np.ndarray):
    """cv2.connectedComponentsWithStats(mask, connectivity=8) by Grana's block-based scan: the
    same labels and stats (checked on the bench's frames), ~1.6x faster with stats than the
    default (Spaghetti) in OpenCV 4.14 on one thread."""
    return cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_BBDT)


def _fx(quad: np.ndarray) -> np.ndarray:
    """Quad corners for cv2 fills with 4 fractional bits."""
    return np.round(quad * 16).astype(np.int32)


def _linear_to_srgb_u8(lin255: np.ndarray) -> np.ndarray:
    x = np.clip(lin255 / 255.0, 0.0, 1.0)
    c = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(c * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _mean_side_px(corners: np.ndarray) -> float:
    d = corners[_NEXT] - corners
    return float(np.sqrt((d * d).sum(axis=1)).mean())


def _max_side_px(corners: np.ndarray) -> float:
    """Longest side of a quad: the marker's scale, least affected by foreshortening."""
    d = corners[_NEXT] - corners
    return float(np.sqrt((d * d).sum(axis=1)).max())


def _expand_quad(corners: np.ndarray, factor: float) -> np.ndarray:
    centre = corners.mean(axis=0)
    return centre + (corners - centre) * factor


def _box_union(boxes: list[list[int]]) -> list[list[int]]:
    """Merge overlapping [x0, y0, x1, y1] boxes."""
    boxes = [list(b) for b in boxes]
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] <= o[2] and o[0] <= b[2] and b[1] <= o[3] and o[1] <= b[3]:
                    o[0], o[1] = min(o[0], b[0]), min(o[1], b[1])
                    o[2], o[3] = max(o[2], b[2]), max(o[3], b[3])
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return boxes


def _hsv_of_rgb(rgb) -> tuple[float, float, float]:
    px = np.array([[[rgb[2], rgb[1], rgb[0]]]], np.uint8)
    h, s, v = cv2.cvtColor(px, cv2.COLOR_BGR2HSV)[0, 0]
    return float(h), float(s), float(v)


# ----------------------------------------------------------------------------- extractor


class FeatureExtractor:
    """Per-camera 2-D feature extraction (per-camera state: the marker track and colour model).

    `classifier`: a `RingClassifier` (or anything with `predict_proba((n, D)) -> (n, 6)`);
    None keeps every candidate blob with uniform finger probabilities (training data).
    `adapted_classifier`: the one for frames segmented with a colour model from the marker
    (another glove or light; trained on randomised scenes); "default": the shipped one
    (`ring_classifier.default_adapted_classifier_path`) when `classifier` is given, loaded on
    first use; None: `classifier` for every frame."""

    def __init__(self, hand: HandModel, classifier=None, config: FeatureConfig | None = None,
                 adapted_classifier="default"):
        self.hand = hand
        self.classifier = classifier
        self._adapted = adapted_classifier if classifier is not None else None
        self.config = cfg = config or FeatureConfig()
        self.marker_ids = frozenset(int(m) for m in hand.palm_markers)
        # the hand's markers facing away from each one (the dorsal and the palmar one: marker
        # normals, root frame, more than 90 deg apart): never in one view with it
        normals = {int(m): np.asarray(pm.marker2root, np.float64)[:3, 2]
                   for m, pm in hand.palm_markers.items()}
        self._facing_away = {m: frozenset(o for o, no in normals.items() if float(n @ no) < 0.0)
                             for m, n in normals.items()}
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _ARUCO_REFINE[cfg.corner_refinement]
        params.errorCorrectionRate = cfg.aruco_error_correction_rate
        (params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax,
         params.adaptiveThreshWinSizeStep) = cfg.aruco_threshold_windows_px
        params.perspectiveRemoveIgnoredMarginPerCell = cfg.aruco_cell_margin
        dictionary = cv2.aruco.getPredefinedDictionary(cfg.aruco_dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        self._detectors = [self._detector]
        if cfg.aruco_second_window_px:
            p2 = cv2.aruco.DetectorParameters()
            for name in ("cornerRefinementMethod", "errorCorrectionRate",
                         "perspectiveRemoveIgnoredMarginPerCell"):
                setattr(p2, name, getattr(params, name))
            p2.adaptiveThreshWinSizeMin = p2.adaptiveThreshWinSizeMax = cfg.aruco_second_window_px
            self._detectors.append(cv2.aruco.ArucoDetector(dictionary, p2))
        # re-reading rejected quads: the hand's codes in 4 rotations (`set_rig_marker_ids`: and
        # the other gloves'), the sample points
        self._dictionary = dictionary
        self._reread_codes_of(sorted(self.marker_ids))
        o = np.array([-0.22, 0.0, 0.22])
        cy, cx, oy, ox = np.meshgrid(np.arange(6), np.arange(6), o, o, indexing="ij")
        cells = np.stack([(cx + 0.5 + ox).ravel(), (cy + 0.5 + oy).ravel(), np.ones(cx.size)], axis=1)
        self._reread_cells = cells  # (36 x 9, 3): cell-major, 9 samples each, in grid units
        t = np.linspace(0.5, 5.5, 6)
        a, b = -cfg.reread_quiet_offset_cells, 6 + cfg.reread_quiet_offset_cells
        quiet = np.concatenate([np.stack([t, np.full(6, a)], 1), np.stack([t, np.full(6, b)], 1),
                                np.stack([np.full(6, a), t], 1), np.stack([np.full(6, b), t], 1)])
        self._reread_quiet = np.concatenate([quiet, np.ones((24, 1))], axis=1)
        self._reread_pts = np.concatenate([self._reread_cells, self._reread_quiet]) * (1 / 6, 1 / 6, 1)
        u0, u1 = self._reread_pts[:, :2].min(), self._reread_pts[:, :2].max()  # the samples' square
        self._reread_extent = np.array([[u0, u0, 1], [u1, u0, 1], [u1, u1, 1], [u0, u1, 1]])
        self._lo = np.array(cfg.glove_hsv_lo, np.uint8)
        self._hi = np.array(cfg.glove_hsv_hi, np.uint8)
        self._coarse_lo = np.array(cfg.glove_coarse_hsv_lo, np.uint8)
        self._coarse_hi = np.array(cfg.glove_coarse_hsv_hi, np.uint8)
        self._colour_memory: dict[str, tuple] = {}  # cam_id -> last marker-confirmed colour model
        # cam_id -> (reach box of the markers of its last frame or None, frames since a full search)
        self._track: dict[str, tuple[list[int] | None, int]] = {}
        self._quiet_zone_wait: dict[str | None, int] = {}  # cam_id -> frames until the next search
        self._quiet_zone_last: dict[str, tuple[int, int, int, int]] = {}  # cam_id -> box it read one in
        # cam_id -> (centre px, longest side px, area px, frames since) of its last markers
        self._last_seen: dict[str, tuple[np.ndarray, float, float, int]] = {}
        self._ring_hsv = np.array([_hsv_of_rgb(c) for c in hand.ring_colors_rgb])  # (5, 3)
        # ring print colours in linear light, BGR, 0..1 (the white-balanced blob colour's reference)
        rings_bgr = np.asarray(hand.ring_colors_rgb, np.uint8)[:, ::-1]
        self._ring_lin_bgr = _SRGB_TO_LINEAR_01[rings_bgr].astype(np.float64)
        self._white_memory: dict[str | None, np.ndarray] = {}  # cam_id -> last quiet-zone white (linear BGR)
        self._frame_white_lin = None
        # hue -> nearest ring colour within the widest range's hue half-width (-1: none)
        dh_max = cfg.ring_ranges[-1][0]
        hue = np.arange(180)[:, None]
        dh = np.abs(hue - self._ring_hsv[None, :, 0])
        dh = np.minimum(dh, 180 - dh)
        self._hue_class = np.where(dh.min(axis=1) <= dh_max, np.argmin(dh, axis=1), -1).astype(np.int64)
        self._hue_class = np.concatenate([self._hue_class, np.full(76, -1)])  # H is < 180
        self._hue_code = (self._hue_class + 1).astype(np.uint8)  # the same, + 1 (0: none), for cv2.LUT
        # `_ring_like` as lookup tables of the hue, per colour range: the S range of the hue's
        # ring colour (empty: none, or the hue outside that range's half-width)
        s_ring = self._ring_hsv[np.maximum(self._hue_class, 0), 1]
        dh_hue = np.min(np.minimum(dh, 180 - dh), axis=1)
        dh_hue = np.concatenate([dh_hue, np.full(76, 255)])
        self._ring_luts = []
        for half, ds_max, v_min in cfg.ring_ranges:
            has = (self._hue_class >= 0) & (dh_hue <= half)
            s_lo = np.where(has, np.clip(np.ceil(s_ring - ds_max), 0, 255), 255).astype(np.uint8)
            s_hi = np.where(has, np.clip(np.floor(s_ring + ds_max), 0, 255), 0).astype(np.uint8)
            self._ring_luts.append((s_lo, s_hi, float(v_min)))

    def _reread_codes_of(self, ids: list[int]) -> None:
        """The re-read's codes of `ids` (the hand's first) in 4 rotations and its correlation
        templates: 6 x 6 cells (border black, bits) then the 24 quiet samples (white), centred
        and of unit norm."""
        d = self._dictionary
        bits = [cv2.aruco.Dictionary.getBitsFromByteList(d.bytesList[m:m + 1], d.markerSize) for m in ids]
        codes = [np.rot90(b, k).ravel() for b in bits for k in range(4)]
        self._reread_ids = list(ids)
        self._reread_codes = np.array(codes, bool).reshape(-1, 16)
        grid = np.zeros((len(codes), 6, 6))
        grid[:, 1:5, 1:5] = self._reread_codes.reshape(-1, 4, 4)
        tpl = np.concatenate([grid.reshape(len(codes), 36), np.ones((len(codes), 24))], axis=1)
        tpl -= tpl.mean(axis=1, keepdims=True)
        self._reread_templates = tpl / np.linalg.norm(tpl, axis=1, keepdims=True)

    def set_rig_marker_ids(self, ids) -> None:
        """Every palm-marker id of the rig (all gloves): the other gloves' codes compete in the
        re-read, so a quad that reads best as another glove's marker is not this hand's (the
        codes of ids 2 and 3 correlate up to 0.77 with those of 0 and 1)."""
        rivals = sorted(int(m) for m in set(ids) - self.marker_ids)
        self._reread_codes_of(sorted(self.marker_ids) + rivals)

    def reset(self) -> None:
        """Forget the per-camera colour models (a new session, another glove or room)."""
        self._colour_memory.clear()
        self._track.clear()
        self._last_seen.clear()
        self._quiet_zone_wait.clear()
        self._quiet_zone_last.clear()
        self._white_memory.clear()

    # -- stage 1 and 2
    def _candidates(self, image: np.ndarray, lut: np.ndarray | None = None, lo=None, hi=None):
        cfg = self.config
        s = cfg.coarse_scale
        H, W = image.shape[:2]
        small = image if s == 1 else cv2.resize(image, (W // s, H // s), interpolation=cv2.INTER_NEAREST)
        if lut is not None:
            small = cv2.LUT(small, lut)
        glove_s = cv2.inRange(cv2.cvtColor(small, cv2.COLOR_BGR2HSV),
                              self._coarse_lo if lo is None else lo, self._coarse_hi if hi is None else hi)
        n, lab, stats, _ = _components(glove_s)
        areas = stats[1:, cv2.CC_STAT_AREA] * (s * s)
        order = np.argsort(-areas, kind="stable")
        order = order[areas[order] >= cfg.candidate_min_area_px][: cfg.max_candidates] + 1
        return lab, stats, order

    def _detect_markers(self, image: np.ndarray, boxes: list[list[int]], cam_id: str | None = None):
        """The hand's markers: in the candidate boxes, else (`candidates_then_frame`) around
        where this camera last saw one (its reach box), else on the whole frame, at most
        every `frame_search_every` frames of the camera (`cam_id` None: every time); if none
        of these finds one, the quads the quiet zone outlines in the boxes searched
        (`reread_quiet_zone`: the last resort, so it never replaces another path's reading)."""
        cfg = self.config
        H, W = image.shape[:2]
        pending: list | None = [] if cfg.reread_rejected and cfg.reread_quiet_zone else None
        if cfg.marker_search != "frame":
            found, rough = self._search(image, boxes, self._detectors[:1], pending)
            if found or cfg.marker_search == "candidates":
                return self._last_resort(cam_id, found, rough, pending, W, H, image)
        track = self._track.get(cam_id) if cam_id is not None else None
        if track is not None and track[0] is not None:
            found, rough = self._search(image, [track[0]], self._detectors[: cfg.track_windows], pending)
            if found:
                self._note_markers(cam_id, found, W, H)
                return found, rough
        if (cfg.marker_search == "frame" or cam_id is None or track is None
                or track[1] + 1 >= cfg.frame_search_every):
            found, rough = self._search(image, [[0, 0, W, H]], self._detectors[: cfg.frame_windows],
                                        pending if cfg.reread_quiet_zone_frame else None)
            return self._last_resort(cam_id, found, rough, pending, W, H, image)
        self._track[cam_id] = (None, track[1] + 1)
        found, rough = self._quiet_zone_search(pending, cam_id, image)
        if found:
            self._note_markers(cam_id, found, W, H)
        return found, rough

    def _last_resort(self, cam_id, found, rough, pending, W: int, H: int, image=None):
        if not found:
            found, rough = self._quiet_zone_search(pending, cam_id, image)
        self._note_markers(cam_id, found, W, H)
        return found, rough

    def _quiet_zone_search(self, pending, cam_id: str | None = None, image=None
                           ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """The hand's markers among the quads the quiet zone outlines (`_quiet_zone_quads`) in
        the boxes `_search` found none in: (grey crop, ArUco's decoded quads, offset) each;
        on a camera whose last search found nothing, only every `reread_quiet_zone_every` frames.
        Where this search found the camera's marker last frame, first only around it
        (`reread_quiet_zone_box_rel`); the boxes if not there."""
        cfg = self.config
        found: dict[int, np.ndarray] = {}
        rough: dict[int, np.ndarray] = {}
        if not pending:
            return found, rough
        if cam_id is not None:
            wait = self._quiet_zone_wait.get(cam_id, 0)
            if wait > 0:
                self._quiet_zone_wait[cam_id] = wait - 1
                return found, rough
        last = self._quiet_zone_last.pop(cam_id, None) if cam_id is not None else None
        if last is not None and image is not None:
            x0, y0, x1, y1 = last
            grey = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
            decoded = [np.asarray(d, np.float64).reshape(4, 2) + (o[0] - x0, o[1] - y0)
                       for _, dec, o in pending for d in dec]
            H, W = image.shape[:2]  # regions cut by the box: not as in the boxes' search
            self._quiet_zone_read(grey, decoded, (x0, y0), found, rough, (x0 > 0, y0 > 0, x1 < W, y1 < H))
            if found:
                self._quiet_zone_note(cam_id, found, image.shape)
                return found, rough
        # a box inside another pending box (a glove candidate in the track box, any in the
        # frame) holds no quad the larger one misses
        boxes = [(o[0], o[1], o[0] + g.shape[1], o[1] + g.shape[0]) for g, _, o in pending]
        inner = [any(j != i and b[0] <= a[0] and b[1] <= a[1] and b[2] >= a[2] and b[3] >= a[3]
                     and (b != a or j < i) for j, b in enumerate(boxes)) for i, a in enumerate(boxes)]
        for (grey, decoded, offset), skip in zip(pending, inner, strict=True):
            if skip:
                continue
            self._quiet_zone_read(grey, decoded, offset, found, rough)
            if found:
                break
        if cam_id is not None:
            self._quiet_zone_wait[cam_id] = 0 if found else max(int(cfg.reread_quiet_zone_every) - 1, 0)
            if found and image is not None:
                self._quiet_zone_note(cam_id, found, image.shape)
        return found, rough

    def _quiet_zone_read(self, grey, decoded, offset, found, rough, cut_edges=None) -> None:
        """The hand's markers of one grey crop's quiet-zone quads into `found`, `rough`."""
        cfg = self.config
        quads = _quiet_zone_quads(grey, cfg.aruco_threshold_windows_px[0], cfg.reread_quiet_zone_c,
                                  cfg.reread_min_side_px, decoded, cut_edges)
        more = self._reread(grey, quads, set()) if quads else {}
        self._confirm(grey, list(more.values()), list(more), [True] * len(more), offset, found, rough)

    def _quiet_zone_note(self, cam_id, found, shape) -> None:
        """The box the next frame's quiet-zone search of this camera looks in first."""
        r = self.config.reread_quiet_zone_box_rel
        if r <= 0:
            return
        pts = np.concatenate([_expand_quad(c, 1.0 + 2.0 * r) for c in found.values()])
        x0, y0 = (max(int(v), 0) for v in pts.min(axis=0))
        x1, y1 = min(int(pts[:, 0].max()) + 2, shape[1]), min(int(pts[:, 1].max()) + 2, shape[0])
        if x1 - x0 >= 16 and y1 - y0 >= 16:
            self._quiet_zone_last[cam_id] = (x0, y0, x1, y1)

    def _note_markers(self, cam_id: str | None, found: dict[int, np.ndarray], W: int, H: int) -> None:
        """Remember the reach box of the markers found (the next frame's first place to look)."""
        if cam_id is None:
            return
        if not found:
            self._track[cam_id] = (None, 0)
            return
        self._quiet_zone_wait[cam_id] = 0  # seen: a miss next frame is searched at once
        side = max(_max_side_px(c) for c in found.values())
        reach = self.config.hand_reach_rel * side
        mc = np.mean([c.mean(axis=0) for c in found.values()], axis=0)
        box = [max(int(mc[0] - reach), 0), max(int(mc[1] - reach), 0),
               min(int(mc[0] + reach) + 1, W), min(int(mc[1] + reach) + 1, H)]
        self._track[cam_id] = (box, 0)

    def _search(self, image: np.ndarray, boxes: list[list[int]], detectors, pending: list | None = None):
        """ArUco and the re-read of its rejected quads in each box; `pending` collects the boxes
        where none of the hand's markers was confirmed (`_quiet_zone_search`)."""
        cfg = self.config
        found: dict[int, np.ndarray] = {}
        rough: dict[int, np.ndarray] = {}
        for x0, y0, x1, y1 in boxes:
            if found and self._all_seen(found):  # the other boxes cannot add one
                break
            grey = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
            corners, ids, reread = [], [], []
            for det in detectors:  # a further window only if the first found none of the hand's
                cs_, ids_, rejected = det.detectMarkers(grey)
                corners += list(cs_)
                ids += [] if ids_ is None else ids_.ravel().tolist()
                reread += [False] * len(cs_)
                if cfg.reread_rejected and len(rejected) and not self._all_seen(found.keys() | set(ids)):
                    for mid, cs in self._reread(grey, rejected, set(ids)).items():
                        corners.append(cs)
                        ids.append(mid)
                        reread.append(True)
                if self.marker_ids & set(ids):
                    break
            self._confirm(grey, corners, ids, reread, (x0, y0), found, rough)
            if pending is not None and not found:  # for the quiet-zone search, if all else fails
                pending.append((grey, [cs for cs, again in zip(corners, reread, strict=True) if not again],
                                (x0, y0)))
        return found, rough

    def _all_seen(self, ids) -> bool:
        """True when every marker of the hand is among `ids` or faces away from one of them (no
        search can add one of its markers to this view)."""
        seen = self.marker_ids & set(ids)
        if not seen:
            return False
        away = set().union(*(self._facing_away.get(m, ()) for m in seen))
        return self.marker_ids <= seen | away

    def _confirm(self, grey, corners, ids, reread, offset_xy, found, rough) -> None:
        """The hand's markers of one box into `found` (refined) and `rough`; a re-read quad
        whose sides no fit confirms is not trusted."""
        for cs, mid, again in zip(corners, ids, reread, strict=True):
            if mid not in self.marker_ids or mid in found:
                continue
            c = cs.reshape(4, 2).astype(np.float64) + offset_xy
            refined = True
            if self.config.corner_refinement == "paper_ls":
                c, refined = self._refine(grey, c, mid, offset_xy)
            if again and not refined:
                continue
            rough[mid] = cs.reshape(4, 2).astype(np.float64) + offset_xy
            found[mid] = c

    def _refine(self, grey: np.ndarray, c: np.ndarray, mid: int, offset_xy) -> np.ndarray:
        """Sub-pixel corners of marker `mid` from ArUco's `c`: the edge fit
        (`refine_corners_ls`); where the quiet zone's centre line (`refine_corners_band`)
        gives a side more than `band_switch_rel` apart, the edge is blurred and the latter
        holds. (corners, refined): ArUco's corners and False if neither fits within its
        shift limit."""
        cfg = self.config
        ls = refine_corners_ls(grey, c, cfg, offset_xy)
        if ls is not None and np.max(np.linalg.norm(ls - c, axis=1)) > cfg.ls_max_shift_px:
            ls = None
        if cfg.band_refine and _mean_side_px(c) <= cfg.band_max_side_px:
            quiet_rel = cfg.marker_margin_m / self.hand.marker(mid).side_m
            band = refine_corners_band(grey, c, cfg, quiet_rel, offset_xy)
            if band is not None and np.max(np.linalg.norm(band - c, axis=1)) <= cfg.band_max_shift_px:
                # blur shrinks the edge fit's marker: switch only when the band's is larger
                if ls is None or _mean_side_px(band) / _mean_side_px(ls) - 1 > cfg.band_switch_rel:
                    return band, True
        return (c, False) if ls is None else (ls, True)

    def _reread(self, grey: np.ndarray, rejected, have: set[int]) -> dict[int, np.ndarray]:
        """The hand's markers among ArUco's rejected quads, read again for blur and low
        contrast: each of the 6 x 6 cells is the mean of 3 x 3 samples in its middle (bilinear
        through the quad's homography), thresholded half-way between the black border's
        median and the white quiet zone's (samples `reread_quiet_offset_cells` outside the
        border); a quad with more than `reread_max_border_errors` light border cells is
        not a marker; the 4 x 4 bits must be within `reread_max_bit_errors` of one of the
        hand's ids in some rotation, and of only one -- or, for blur that keeps an isolated
        cell from the half-way level, the cells and quiet-zone samples must correlate with one
        code and rotation by `reread_min_corr`, `reread_corr_margin` ahead of the next. The
        rig's other gloves' codes (`set_rig_marker_ids`) compete too: a quad read as one of
        them is not this hand's. Returns {id: (1, 4, 2) corners} in ArUco's order."""
        cfg = self.config
        quads = np.asarray([r.reshape(4, 2) for r in rejected], np.float64)
        d = quads[:, _NEXT] - quads
        side = np.sqrt((d * d).sum(axis=2))
        ok = (side.min(axis=1) >= cfg.reread_min_side_px) & (side.max(axis=1) <= 4.0 * side.min(axis=1))
        quads = quads[ok]
        if not len(quads):
            return {}
        # a blurred quiet zone makes ArUco outline the white margin instead of the black
        # border: read each quad also shrunk to where the border would be
        shrink = np.asarray(cfg.reread_shrink, np.float64)
        cen = quads.mean(axis=1, keepdims=True)
        quads = np.concatenate([quads] + [cen + (quads - cen) * f for f in shrink])
        Hs = _square_to_quads(quads)  # (m, 3, 3): unit square -> quad
        pts = self._reread_pts  # (P, 3)
        img = Hs @ pts.T  # (m, 3, P)
        xy = (img[:, :2] / img[:, 2:3]).transpose(0, 2, 1).astype(np.float32)  # (m, P, 2)
        # only the samples' bounding box as float (a whole VGA frame's conversion cost more
        # than the reading); the same values, the crop keeps 2 px around every sample. The
        # box: of the images of the samples' bounding square's corners where every quad's
        # homography keeps w > 0 there (w is affine: > 0 over the square, whose image is then
        # convex and holds every sample; ~10x cheaper than the min / max over the samples)
        ext = Hs @ self._reread_extent.T  # (m, 3, 4)
        if np.all(ext[:, 2] > 1e-9):
            exy = ext[:, :2] / ext[:, 2:3]
            lo = np.floor(exy.min(axis=(0, 2))).astype(int) - 2
            hi = np.ceil(exy.max(axis=(0, 2))).astype(int) + 3
        else:
            lo = np.floor(np.nan_to_num(xy.reshape(-1, 2).min(axis=0), nan=0.0)).astype(int) - 2
            hi = np.ceil(np.nan_to_num(xy.reshape(-1, 2).max(axis=0), nan=0.0)).astype(int) + 3
        cx0, cy0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        cx1, cy1 = min(int(hi[0]), grey.shape[1]), min(int(hi[1]), grey.shape[0])
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            cx0, cy0, cx1, cy1 = 0, 0, grey.shape[1], grey.shape[0]
        xy = xy - np.array([cx0, cy0], np.float32)
        v = cv2.remap(grey[cy0:cy1, cx0:cx1].astype(np.float32), xy[..., 0], xy[..., 1], cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
        nc = self._reread_cells.shape[0]
        cells = v[:, :nc].reshape(len(quads), 36, 9).mean(axis=2).reshape(-1, 6, 6)
        quiet = _median_rows(v[:, nc:])
        border = np.concatenate([cells[:, 0], cells[:, 5], cells[:, 1:5, 0], cells[:, 1:5, 5]], axis=1)
        dark = _median_rows(border)
        thr = 0.5 * (dark + quiet)
        good = (quiet - dark) >= cfg.reread_min_contrast
        good &= (border > thr[:, None]).sum(axis=1) <= cfg.reread_max_border_errors
        bits = (cells[:, 1:5, 1:5] > thr[:, None, None]).reshape(len(quads), 1, 16)
        dist = (bits != self._reread_codes[None]).sum(axis=2)  # (m, ids x 4 rotations)
        best = dist.argmin(axis=1)
        n_close = (dist <= cfg.reread_max_bit_errors).sum(axis=1)
        accept = good & (n_close == 1)
        score = dist[np.arange(len(best)), best].astype(np.float64)
        if cfg.reread_min_corr > 0:
            x = np.concatenate([cells.reshape(len(quads), 36), v[:, nc:]], axis=1)
            x = x - x.mean(axis=1, keepdims=True)
            r = (x @ self._reread_templates.T) / np.maximum(np.linalg.norm(x, axis=1), 1e-9)[:, None]
            top = np.sort(r, axis=1)
            by_corr = ((quiet - dark) >= cfg.reread_min_contrast) & ~accept
            by_corr &= top[:, -1] >= cfg.reread_min_corr
            by_corr &= top[:, -1] - top[:, -2] >= cfg.reread_corr_margin
            best = np.where(by_corr, r.argmax(axis=1), best)
            score = np.where(by_corr, 2.0 - top[:, -1], score)  # after every bit reading
            accept |= by_corr
        out: dict[int, np.ndarray] = {}
        order = np.argsort(score, kind="stable")  # best readings first
        for i in order[accept[order]]:
            mid, k = self._reread_ids[best[i] // 4], int(best[i] % 4)
            if mid not in self.marker_ids or mid in have or mid in out:  # another glove's, or read
                continue
            out[mid] = np.roll(quads[i], k, axis=0).reshape(1, 4, 2).astype(np.float32)
        return out

    def _claimed_labels(self, lab_s: np.ndarray, claimed: dict) -> np.ndarray:
        """Labels of the coarse glove components next to the faces of the `claimed` markers
        (the seeds another glove's segment starts from)."""
        s = self.config.coarse_scale
        poly = np.zeros(lab_s.shape, np.uint8)
        for c in claimed.values():
            grow = 1.0 + 2.0 * self.config.marker_quiet_zone_rel
            f = _expand_quad(np.asarray(c, np.float64).reshape(4, 2), grow)
            cv2.fillConvexPoly(poly, np.round(f / s).astype(np.int32), 1)
        labels = np.unique(lab_s[cv2.dilate(poly, _K3) > 0])
        return labels[labels > 0]

    def _boxes(self, image: np.ndarray, lab_s, stats_s, cand) -> list[list[int]]:
        cfg = self.config
        s, m = cfg.coarse_scale, cfg.candidate_margin_px
        H, W = image.shape[:2]
        boxes = []
        for i in cand:
            x, y, w, h = (int(v) for v in stats_s[i, :4])
            boxes.append([max(x * s - m, 0), max(y * s - m, 0),
                          min((x + w) * s + m, W), min((y + h) * s + m, H)])
        return _box_union(boxes)

    def detect_markers(self, image_bgr: np.ndarray) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Stages 1-2 only: {id: (4, 2) refined corners}, {id: ArUco's corners}."""
        lab_s, stats_s, cand = self._candidates(image_bgr)
        return self._detect_markers(image_bgr, self._boxes(image_bgr, lab_s, stats_s, cand))

    # -- the whole frame
    def extract(self, image_bgr: np.ndarray, cam_id: str, t_capture_ns: int, claimed=None
                ) -> tuple[CameraObservation, FeatureDebug]:
        """`claimed`: other gloves' markers in this image ({id: (4, 2) corners}, several gloves:
        services/camera_agent/multi.py); without a marker of its own, this glove never takes a
        glove candidate that holds one of them."""
        cfg = self.config
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"image_bgr: expected (H, W, 3) uint8, got {image_bgr.shape} {image_bgr.dtype}")
        dbg = FeatureDebug()
        tm = dbg.timings_ms
        t0 = time.perf_counter()
        H, W = image_bgr.shape[:2]
        s = cfg.coarse_scale
        remembered = self._colour_memory.get(cam_id) if cfg.memory_candidates and cfg.colour_memory else None
        if remembered is not None:  # the marker search's boxes in this camera's glove colour
            lab_s, stats_s, cand = self._candidates(image_bgr, remembered[0], *remembered[1][2:])
        else:
            lab_s, stats_s, cand = self._candidates(image_bgr)
        boxes = self._boxes(image_bgr, lab_s, stats_s, cand)
        dbg.candidate_boxes_xywh_px = [(b[0], b[1], b[2] - b[0], b[3] - b[1]) for b in boxes]
        t1 = time.perf_counter()
        tm["candidates"] = (t1 - t0) * 1e3

        markers, rough = self._detect_markers(image_bgr, boxes, cam_id)
        dbg.aruco_corners_px = rough
        t2 = time.perf_counter()
        tm["markers"] = (t2 - t1) * 1e3

        empty = CameraObservation(cam_id, int(t_capture_ns), markers)
        # -- this frame's colour model: from the markers, else the camera's last one
        colour = None
        self._frame_white_lin = None
        if cfg.marker_colour_reference:
            colour = self._marker_colour_model(image_bgr, markers) if markers else None
            if colour is _CONFIGURED:  # the configured colours fit this camera's glove again
                self._colour_memory.pop(cam_id, None)
                colour = None
            elif colour is not None:
                self._colour_memory[cam_id] = colour
                dbg.marker_colour = True
            elif cfg.colour_memory:
                colour = self._colour_memory.get(cam_id)
        white_lin = self._frame_white_lin  # the quiet zone's white (blob colour reference)
        if white_lin is not None and white_lin.min() >= 4.0:
            self._white_memory[cam_id] = white_lin
        else:
            white_lin = self._white_memory.get(cam_id) if cfg.colour_memory else None
        lut = None
        lo, hi, clo, chi = self._lo, self._hi, self._coarse_lo, self._coarse_hi
        if colour is not None:
            lut, (lo, hi, clo, chi) = colour
            if not markers and colour is not remembered:  # candidates in this camera's glove colour
                lab_s, stats_s, cand = self._candidates(image_bgr, lut, clo, chi)
        ring_hand = None  # no marker: the hand found by its rings (`_ring_hand_search`)
        # -- seed of the hand segment
        faces = {mid: _expand_quad(c, 1.0 + 2.0 * cfg.marker_quiet_zone_rel) for mid, c in markers.items()}
        if markers:
            side_px = max(_max_side_px(c) for c in markers.values())  # least foreshortened
            marker_area = float(np.mean([abs(cv2.contourArea(c.astype(np.float32)))
                                         for c in markers.values()]))
            reach = cfg.hand_reach_rel * side_px
            mc = np.mean([mc.mean(axis=0) for mc in markers.values()], axis=0)
            if colour is not None:  # glove components near the marker, in this frame's colours
                rx0, ry0 = max(int(mc[0] - reach), 0), max(int(mc[1] - reach), 0)
                rx1, ry1 = min(int(mc[0] + reach) + 1, W), min(int(mc[1] + reach) + 1, H)
                lab_s, stats_s, _ = self._candidates(image_bgr[ry0:ry1, rx0:rx1], lut, clo, chi)
                stats_s = stats_s.copy()
                stats_s[:, 0] += rx0 // s
                stats_s[:, 1] += ry0 // s
                off_s = np.array([rx0, ry0], np.float64)
            else:
                off_s = np.zeros(2)
            poly = np.zeros(lab_s.shape, np.uint8)
            for f in faces.values():
                cv2.fillConvexPoly(poly, np.round((f - off_s) / s).astype(np.int32), 1)
            poly = cv2.dilate(poly, _K3)
            seeds = np.unique(lab_s[poly > 0])
            seeds = seeds[seeds > 0]
            pts = np.concatenate(list(faces.values()))
            bx0, by0 = pts.min(axis=0)
            bx1, by1 = pts.max(axis=0) + 1
            for sid in seeds.tolist():
                x, y, w, h = (int(v) for v in stats_s[sid, :4])
                bx0, by0 = min(bx0, x * s), min(by0, y * s)
                bx1, by1 = max(bx1, (x + w) * s), max(by1, (y + h) * s)
            dbg.marker_source = "marker"
            self._last_seen[cam_id] = (mc, side_px, marker_area, 0)
            held_area = False
            best = None
            search = (max(int(mc[0] - reach), 0), max(int(mc[1] - reach), 0),
                      min(int(mc[0] + reach) + 1, W), min(int(mc[1] + reach) + 1, H))
        else:
            if claimed and len(cand):  # another glove's segment, not this one's
                cand = cand[~np.isin(cand, self._claimed_labels(lab_s, claimed))]
            held = self._last_seen.get(cam_id)
            if held is not None:
                held = (*held[:3], held[3] + 1)
                self._last_seen[cam_id] = held
                if held[3] > cfg.hold_frames:
                    held = None
            if held is not None and len(cand):  # candidates near where the marker was
                r = cfg.hold_reach_rel * held[1]
                st = stats_s[cand].astype(np.float64) * s
                near = ((st[:, 0] <= held[0][0] + r) & (st[:, 0] + st[:, 2] >= held[0][0] - r)
                        & (st[:, 1] <= held[0][1] + r) & (st[:, 1] + st[:, 3] >= held[0][1] - r))
                cand = cand[near]
            if cfg.ring_search and held is None and (colour is not None or cfg.ring_search_configured):
                ring_hand = self._ring_hand_search(image_bgr, lut, clo, chi)
                if ring_hand is not None and len(cand):  # glove candidates meeting the rings' box
                    qx0, qy0, qx1, qy1 = ring_hand[0]
                    st = stats_s[cand].astype(np.int64) * s
                    meet = ((st[:, 0] <= qx1) & (st[:, 0] + st[:, 2] >= qx0)
                            & (st[:, 1] <= qy1) & (st[:, 1] + st[:, 3] >= qy0))
                    area0 = float(stats_s[cand[0], cv2.CC_STAT_AREA] * s * s)
                    gx_, gy_, gw_, gh_ = (float(v) for v in st[0, :4])
                    g_ = 0.25 * max(gw_, gh_)  # fingertips cut off by their rings
                    rc = ring_hand[2]
                    inside = ((rc[:, 0] >= gx_ - g_) & (rc[:, 0] <= gx_ + gw_ + g_)
                              & (rc[:, 1] >= gy_ - g_) & (rc[:, 1] <= gy_ + gh_ + g_))
                    n_in = int(np.count_nonzero(inside))
                    k_in = len(np.unique(ring_hand[4][inside]))  # ring colours there
                    holds = 2 * n_in >= len(rc) or (cfg.ring_search_glove_colours > 0
                                                    and k_in >= cfg.ring_search_glove_colours)
                    if colour is None and holds and (
                            cfg.fallback_min_area_px <= area0 <= cfg.fallback_max_area_frac * W * H):
                        ring_hand = None  # the configured glove's largest candidate holds the rings
                    else:
                        cand = cand[meet]
            best = int(cand[0]) if len(cand) else None
            if best is not None:
                area = float(stats_s[best, cv2.CC_STAT_AREA] * s * s)
                if not (cfg.fallback_min_area_px <= area <= cfg.fallback_max_area_frac * W * H):
                    best = None
            search = None
            if held is not None and colour is not None and cfg.ring_colour_candidates:
                r = cfg.hold_reach_rel * held[1]
                search = (max(int(held[0][0] - r), 0), max(int(held[0][1] - r), 0),
                          min(int(held[0][0] + r) + 1, W), min(int(held[0][1] + r) + 1, H))
            elif ring_hand is not None:
                search = ring_hand[0]
            if best is None and search is None:
                return empty, dbg
            if best is not None:
                x, y, w, h = (int(v) for v in stats_s[best, :4])
                bx0, by0, bx1, by1 = x * s, y * s, (x + w) * s, (y + h) * s  # multiples of s
            # the last marker's area where the colour model is the marker's (randomised
            # validation: precision 0.73 -> 0.76); the configured glove keeps the glove estimate
            # the shipped classifier was trained with (default scene: held, recall 0.971 -> 0.968)
            held_area = held is not None and colour is not None
            if held_area:
                marker_area = held[2]
            elif ring_hand is not None:  # from the rings' size; the glove here may be another thing
                marker_area = ring_hand[1]
                held_area = True
            else:
                marker_area = max(cfg.marker_area_per_glove_px * area, 16.0)
            side_px = math.sqrt(marker_area)
            dbg.marker_source = ("rings" if ring_hand is not None else "glove_estimate" if held is None
                                 else "held")
        # ring candidates from colour in the hand's reach (another glove or light)
        cboxes = []
        if search is not None and cfg.ring_colour_candidates and (
                colour is not None or cfg.ring_colour_configured or ring_hand is not None):
            cboxes = self._ring_boxes(image_bgr, search, lut, clo, chi, marker_area,
                                      ring_hand[3] if ring_hand is not None else None)
        if cboxes:
            cb = np.array(cboxes)
            g2 = cfg.ring_colour_grow_rel * side_px + cfg.roi_margin_px
            ex0, ey0 = max(cb[:, 0].min() - g2, search[0]), max(cb[:, 1].min() - g2, search[1])
            ex1, ey1 = min(cb[:, 2].max() + g2, search[2]), min(cb[:, 3].max() + g2, search[3])
            if best is None and not markers:  # no glove candidate: the colour candidates alone
                bx0, by0, bx1, by1 = ex0, ey0, ex1, ey1
            else:
                bx0, by0, bx1, by1 = min(bx0, ex0), min(by0, ey0), max(bx1, ex1), max(by1, ey1)
        elif best is None and not markers:
            return empty, dbg
        grow = cfg.tip_margin_rel * side_px + cfg.roi_margin_px
        x0 = int(max(math.floor(bx0 - grow), 0))
        y0 = int(max(math.floor(by0 - grow), 0))
        x1 = int(min(math.ceil(bx1 + grow), W))
        y1 = int(min(math.ceil(by1 + grow), H))
        if markers:  # no part of the hand is further from its palm marker than the hand's reach
            x0, y0 = max(x0, int(mc[0] - reach)), max(y0, int(mc[1] - reach))
            x1, y1 = min(x1, int(mc[0] + reach) + 1), min(y1, int(mc[1] + reach) + 1)
        elif ring_hand is not None:  # near the rings, not all of a dark thing the glove touches
            g3 = cfg.ring_search_clip_rel * side_px + cfg.roi_margin_px
            x0, y0 = max(x0, int(search[0] - g3)), max(y0, int(search[1] - g3))
            x1, y1 = min(x1, int(search[2] + g3)), min(y1, int(search[3] + g3))
        dbg.roi0_xywh_px = (x0, y0, x1 - x0, y1 - y0)
        dbg.marker_area_px = marker_area

        # -- glove segment at full resolution
        roi_img = image_bgr[y0:y1, x0:x1]
        if lut is not None:  # white-balanced
            roi_img = cv2.LUT(roi_img, lut)
        b = cfg.glove_blur_px
        smooth = cv2.blur(roi_img, (b, b)) if b > 1 else roi_img
        glove = cv2.inRange(cv2.cvtColor(smooth, cv2.COLOR_BGR2HSV), lo, hi)
        hsv = cv2.cvtColor(roi_img, cv2.COLOR_BGR2HSV)  # unblurred: ring colours, thin glove parts
        wide = cv2.inRange(hsv, clo, chi)  # the wide glove range (also the colour candidates' cut)
        if cfg.glove_grow_px > 0:  # hysteresis: wide-range pixels next to the tight-range glove
            near = cv2.dilate(glove, _K3, iterations=cfg.glove_grow_px)
            glove |= wide & near
        glove //= 255
        face_mask = np.zeros_like(glove)
        for f in faces.values():
            cv2.fillConvexPoly(face_mask, np.round((f - (x0, y0)) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        solid = glove | face_mask
        n_it = int(np.clip(round(cfg.closing_iters_per_side_px * side_px), cfg.closing_min_iters,
                           cfg.closing_max_iters))
        dbg.closing_iterations = n_it
        closed = self._close(solid, roi_img, n_it, (y0 == 0, y1 == H, x0 == 0, x1 == W))
        # the hand: the component of the closed segment holding the marker (or the candidate)
        hh, ww = closed.shape
        seed = None
        if markers:
            c = np.mean([mc.mean(axis=0) for mc in markers.values()], axis=0) - (x0, y0)
            seed = (int(round(c[0])), int(round(c[1])))
            if not (0 <= seed[0] < ww and 0 <= seed[1] < hh) or not closed[seed[1], seed[0]]:
                seed = None
        elif best is not None:  # a pixel of the candidate that is in the closed segment
            bx0, by0, bx1, by1 = x * s, y * s, (x + w) * s, (y + h) * s
            ys_, xs_ = np.nonzero(lab_s[by0 // s:by1 // s, bx0 // s:bx1 // s] == best)
            yy, xx = ys_ * s + by0 - y0, xs_ * s + bx0 - x0
            inside = (yy >= 0) & (yy < hh) & (xx >= 0) & (xx < ww)
            yy, xx = yy[inside], xx[inside]
            hit = np.flatnonzero(closed[yy, xx])
            if len(hit):
                seed = (int(xx[hit[0]]), int(yy[hit[0]]))
        if seed is None and not cboxes:
            return empty, dbg
        if seed is not None:
            ff = np.zeros((hh + 2, ww + 2), np.uint8)
            cv2.floodFill(closed, ff, seed, 0, 0, 0, 8 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
            region = ff[1:-1, 1:-1]
        else:
            region = np.zeros_like(closed)
        glove_hand = glove & region
        ring_like = None
        if colour is not None and cfg.ring_touch_px > 0:
            # another glove or light: the segment may not close around a ring, so ring-coloured
            # pixels next to the hand's glove are candidates too (the classifier sorts them)
            touch = cv2.dilate(glove, _K3, iterations=cfg.ring_touch_px)
            ring_like = self._ring_like(hsv)
            region = region | (ring_like & touch & (1 - solid))
        if cboxes:  # the colour candidates: ring-coloured pixels next to dark ones, in their boxes
            if ring_like is None:
                ring_like = self._ring_like(hsv)
            dark = cv2.inRange(hsv[..., 2], 0, int(chi[2]))
            near = cv2.dilate(dark, _K3, iterations=cfg.ring_dark_touch_px) & ~wide
            inbox = np.zeros_like(glove)
            for bxa, bya, bxb, byb in cboxes:
                inbox[max(bya - y0, 0):max(byb - y0, 0), max(bxa - x0, 0):max(bxb - x0, 0)] = 1
            extra = ring_like & near & inbox & (1 - solid) & (1 - region)
            region = region | extra
        if not region.any():
            return empty, dbg
        gx, gy, gw, gh = cv2.boundingRect(region)
        sub = (slice(gy, gy + gh), slice(gx, gx + gw))
        if not cboxes:
            extra = None
        holes = region[sub] & (1 - solid[sub])
        t3 = time.perf_counter()
        tm["segment"] = (t3 - t2) * 1e3
        dbg.glove_roi0 = glove_hand
        dbg.hand_region_roi0 = region
        if not markers and not held_area:  # refine the normaliser with the glove actually in the segment
            marker_area = max(cfg.marker_area_per_glove_px * float(cv2.countNonZero(glove_hand)), 16.0)
            dbg.marker_area_px = marker_area

        # -- fingertip blobs: the holes, split into parts of one ring colour each
        # the adapted classifier's blobs (`ring_search_adapted`: also the rings' hand without one)
        adapt = colour is not None or (ring_hand is not None and cfg.ring_search_adapted)
        blobs = self._colour_blobs(hsv[sub], holes, glove_hand[sub], cfg.ring_core_v_rel if adapt else 0.0)
        areas = blobs.stats[:, cv2.CC_STAT_AREA].astype(np.float64)
        min_area = max(cfg.blob_min_area_px, cfg.blob_min_area_rel * marker_area)
        idx = np.flatnonzero((areas >= min_area) & (areas <= cfg.blob_max_area_rel * marker_area))
        cap = cfg.max_blobs + (cfg.ring_colour_max_boxes if cboxes else 0)
        if len(idx) > cap:
            idx = np.sort(idx[np.argsort(-areas[idx], kind="stable")[:cap]])
        blobs = blobs.select(idx)
        blob_lab = np.zeros(glove.shape, np.int32)
        blob_lab[blobs.ys + gy, blobs.xs + gx] = blobs.label
        dbg.blob_labels_roi0 = blob_lab
        off_sub = (x0 + gx, y0 + gy)
        feats = self._blob_features(blobs, glove_hand[sub], marker_area, markers, off_sub, n_it,
                                    image_bgr, white_lin, hsv[sub], holes)
        centroids = blobs.centroids + off_sub
        blob_areas = areas[idx]
        dbg.blob_features = feats
        dbg.blob_centroids_px = centroids
        dbg.blob_areas_px = blob_areas
        t4 = time.perf_counter()
        tm["blobs"] = (t4 - t3) * 1e3

        clf = self.classifier
        if adapt and self._adapted is not None:
            if isinstance(self._adapted, str):
                from services.camera_agent.ring_classifier import load_default_adapted

                self._adapted = load_default_adapted()
            clf = self._adapted
        if len(idx) and clf is not None:
            proba = clf.predict_proba(feats)
        else:
            proba = np.full((len(idx), N_FINGER_CLASSES + 1), 1.0 / N_FINGER_CLASSES)
            proba[:, CLUTTER_CLASS] = 0.0
        adapted = clf is not None and clf is self._adapted
        dbg.blob_adapted = adapt and self._adapted is not None
        cut = cfg.adapted_clutter_max_prob if adapted else cfg.clutter_max_prob
        kept = proba[:, CLUTTER_CLASS] <= cut
        if extra is not None and blobs.n:  # blobs mostly of the colour candidates' pixels
            lb = blobs.label - 1
            frac = (np.bincount(lb, weights=extra[sub][blobs.ys, blobs.xs], minlength=blobs.n)
                    / np.maximum(np.bincount(lb, minlength=blobs.n), 1))
            kept &= (frac <= 0.5) | (proba[:, CLUTTER_CLASS] <= cfg.ring_colour_clutter_max_prob)
            dbg.blob_colour_cand_frac = frac
        if cfg.one_blob_per_finger and adapted and np.count_nonzero(kept) > 1:
            # each ring colour is on one finger: of the blobs of one class the least clutter-like
            ki = np.flatnonzero(kept)
            fc = np.argmax(proba[ki, :N_FINGER_CLASSES], axis=1)
            order = np.lexsort((proba[ki, CLUTTER_CLASS], fc))
            first = np.r_[True, fc[order][1:] != fc[order][:-1]]
            kept = np.zeros_like(kept)
            kept[ki[order[first]]] = True
        fingers = proba[kept, :N_FINGER_CLASSES]
        fingers = fingers / np.maximum(fingers.sum(axis=1, keepdims=True), 1e-12)
        dbg.blob_proba = proba
        dbg.blob_kept = kept
        t5 = time.perf_counter()
        tm["classify"] = (t5 - t4) * 1e3

        # -- hand ROI and evidence maps
        rx0 = max(gx + x0 - cfg.roi_margin_px, 0)
        ry0 = max(gy + y0 - cfg.roi_margin_px, 0)
        rx1 = min(gx + gw + x0 + cfg.roi_margin_px, W)
        ry1 = min(gy + gh + y0 + cfg.roi_margin_px, H)
        hand0 = glove_hand | face_mask
        if kept.any():
            keep = kept[blobs.label - 1]
            hand0 = hand0.copy()
            hand0[blobs.ys[keep] + gy, blobs.xs[keep] + gx] = 1
        hand_mask = np.zeros((ry1 - ry0, rx1 - rx0), np.uint8)
        # overlap of the ROI with the search box
        ox0, oy0 = max(rx0, x0), max(ry0, y0)
        ox1, oy1 = min(rx1, x1), min(ry1, y1)
        hand_mask[oy0 - ry0:oy1 - ry0, ox0 - rx0:ox1 - rx0] = hand0[oy0 - y0:oy1 - y0, ox0 - x0:ox1 - x0]
        grey = cv2.cvtColor(image_bgr[ry0:ry1, rx0:rx1], cv2.COLOR_BGR2GRAY)
        edges = cv2.Canny(grey, cfg.canny_lo, cfg.canny_hi, L2gradient=True)
        edges //= 255
        tm["evidence"] = (time.perf_counter() - t5) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3

        obs = CameraObservation(
            cam_id, int(t_capture_ns), markers,
            tip_centers_px=centroids[kept],
            tip_probs=fingers,
            tip_areas_px=blob_areas[kept],
            roi_xywh_px=(rx0, ry0, rx1 - rx0, ry1 - ry0),
            hand_mask=hand_mask,
            edges=edges,
        )
        return obs, dbg

    def _marker_colour_model(self, image_bgr: np.ndarray, markers: dict[int, np.ndarray]):
        """White balance and glove colour of this frame from the decoded palm markers.

        The quiet zone is white paper in every frame: its median colour gives per-channel
        gains (in linear light, mean kept) that make it grey, as a lookup table (256, 1, 3).
        Around the marker face is the palm, i.e. glove: the dark pixels of a band there
        (`glove_band_rel`; white-balanced, blurred like the segmentation) give this frame's
        tight and wide glove HSV ranges (3..97 % percentiles, widened; the hue is left open
        for a near-neutral glove). Returns (lut, (lo, hi, coarse lo, coarse hi)), None (too
        few reference pixels) or _CONFIGURED (the configured ranges fit the band)."""
        cfg = self.config
        H, W = image_bgr.shape[:2]
        pts = np.concatenate([_expand_quad(c, cfg.glove_band_rel[1]) for c in markers.values()])
        x0, y0 = (max(int(v) - 2, 0) for v in pts.min(axis=0))
        x1, y1 = min(int(pts[:, 0].max()) + 3, W), min(int(pts[:, 1].max()) + 3, H)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        box = image_bgr[y0:y1, x0:x1]
        h, w = box.shape[:2]
        off = np.array([x0, y0], np.float64)
        q = cfg.marker_quiet_zone_rel
        white = np.zeros((h, w), np.uint8)
        band = np.zeros((h, w), np.uint8)
        for c in markers.values():
            c = c - off
            cv2.fillConvexPoly(band, _fx(_expand_quad(c, cfg.glove_band_rel[1])), 1, cv2.LINE_8, 4)
            cv2.fillConvexPoly(band, _fx(_expand_quad(c, cfg.glove_band_rel[0])), 0, cv2.LINE_8, 4)
            cv2.fillConvexPoly(white, _fx(_expand_quad(c, 1.0 + 2 * q * 0.8)), 1, cv2.LINE_8, 4)
            cv2.fillConvexPoly(white, _fx(_expand_quad(c, 1.0 + 2 * q * 0.25)), 0, cv2.LINE_8, 4)
        wpx = box[white > 0]
        if len(wpx) < 12:
            return None
        white_med = np.median(wpx, axis=0).astype(np.uint8)
        self._frame_white_lin = _SRGB_TO_LINEAR_255[white_med].astype(np.float64)  # blob colour reference
        # the configured glove colour (shipped or calibrated) still fits the palm band: keep it
        # (and no white balance), as tuned; adapt only where it fails
        b = cfg.glove_blur_px
        raw = cv2.blur(box, (b, b)) if b > 1 else box
        raw_band = cv2.inRange(cv2.cvtColor(raw, cv2.COLOR_BGR2HSV), self._lo, self._hi)[band > 0]
        if len(raw_band) and np.count_nonzero(raw_band) >= cfg.glove_band_fit_frac * len(raw_band):
            return _CONFIGURED
        white_lin = self._frame_white_lin
        if white_lin.min() < 4.0:  # a dark "quiet zone": not a usable reference
            return None
        gains = np.clip(white_lin.mean() / white_lin, 0.5, 2.0)
        lut = _linear_to_srgb_u8(_SRGB_TO_LINEAR_255[:, None] * gains[None, :].astype(np.float32))
        lut = np.ascontiguousarray(lut.reshape(256, 1, 3))
        balanced = cv2.LUT(box, lut)
        smooth = cv2.blur(balanced, (b, b)) if b > 1 else balanced
        hsv = cv2.cvtColor(smooth, cv2.COLOR_BGR2HSV)
        px = hsv[band > 0]
        v_white = float(_linear_to_srgb_u8(np.array([white_lin.mean()], np.float32))[0])
        px = px[px[:, 2] <= cfg.glove_max_v_per_white * v_white]  # dark: glove, not paper or rings
        if len(px) < cfg.glove_band_min_px:
            return None
        p_lo, p_hi = np.percentile(px, cfg.glove_band_percentiles, axis=0)
        v_lo, v_hi = p_lo[2] / cfg.glove_band_v_scale, p_hi[2] * cfg.glove_band_v_scale
        s_lo, s_hi = p_lo[1] - cfg.glove_band_s_margin, p_hi[1] + cfg.glove_band_s_margin
        if np.median(px[:, 1]) < cfg.glove_neutral_max_s:  # near-neutral: hue is noise
            h_lo, h_hi = 0.0, 179.0
        else:
            h_lo, h_hi = p_lo[0] - 6, p_hi[0] + 6
            if h_hi - h_lo > 60:  # hue wraps or is spread: leave it open
                h_lo, h_hi = 0.0, 179.0
        tight_lo = np.clip(np.array([h_lo, s_lo, v_lo]), 0, 255)
        tight_hi = np.clip(np.array([h_hi, s_hi, v_hi]), 0, (179, 255, 255))
        dlo, dhi = (np.array(m) for m in cfg.glove_coarse_margin_hsv)
        coarse_lo = np.clip(tight_lo - dlo, 0, 255)
        coarse_hi = np.clip(tight_hi + dhi, 0, (179, 255, 255))
        ranges = tuple(np.round(r).astype(np.uint8) for r in (tight_lo, tight_hi, coarse_lo, coarse_hi))
        return lut, ranges

    def _ring_boxes(self, image_bgr: np.ndarray, box, lut, glove_lo, glove_hi,
                    marker_area: float, ring_small: np.ndarray | None = None) -> list[list[int]]:
        """Full-resolution boxes (x0, y0, x1, y1) of ring-coloured blobs next to dark pixels
        (V <= the glove's highest) but not in the glove's HSV range `glove_lo`..`glove_hi`,
        inside `box`, on the image subsampled by `ring_colour_scale` (white-balanced by `lut`),
        of a plausible area for the marker's (`blob_min_area_rel`..`blob_max_area_rel`).
        `ring_small`: that mask of the whole frame already (`_ring_hand_search`; `box` then
        starts on multiples of `ring_colour_scale`)."""
        cfg = self.config
        s = cfg.ring_colour_scale
        bx0, by0, bx1, by1 = box
        if bx1 - bx0 < 2 * s or by1 - by0 < 2 * s:
            return []
        if ring_small is not None:
            ring = np.ascontiguousarray(ring_small[by0 // s:-(-by1 // s), bx0 // s:-(-bx1 // s)])
        else:
            small = np.ascontiguousarray(image_bgr[by0:by1:s, bx0:bx1:s])
            if lut is not None:
                small = cv2.LUT(small, lut)
            hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
            dark = cv2.inRange(hsv[..., 2], 0, int(glove_hi[2]))
            touch = max(1, -(-cfg.ring_dark_touch_px // s))
            # not glove-coloured (a navy glove is in the blue ring's hue), next to something dark
            ring = self._ring_like(hsv) & cv2.dilate(dark, _K3, iterations=touch)
            ring &= ~cv2.inRange(hsv, glove_lo, glove_hi)
        n, _, stats, _ = _components(ring)
        if n <= 1:
            return []
        st = stats[1:]
        areas = st[:, cv2.CC_STAT_AREA].astype(np.float64) * s * s
        ok = (areas >= max(cfg.blob_min_area_px, cfg.blob_min_area_rel * marker_area)) & (
            areas <= cfg.blob_max_area_rel * marker_area)
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(-areas[idx], kind="stable")[: cfg.ring_colour_max_boxes]]
        x, y, w, h = (st[idx, k].astype(np.int64) for k in range(4))
        return np.stack([x * s + bx0, y * s + by0, (x + w) * s + bx0, (y + h) * s + by0], axis=1).tolist()

    def _ring_hand_search(self, image_bgr: np.ndarray, lut, glove_lo, glove_hi):
        """The hand found by its rings on the whole frame (no marker, no held place):
        ring-coloured blobs next to dark pixels (as `_ring_boxes`) of a plausible size, each
        with its ring colour; around each blob the blobs within its reach; the group with the
        most distinct ring colours (then the most pixels) is the hand. Returns (search box
        (x0, y0, x1, y1), palm-marker area estimate px, (k, 2) centroids of the group's blobs,
        the frame's candidate mask for `_ring_boxes` or None, (k,) the blobs' ring colours) or None."""
        cfg = self.config
        s = cfg.ring_colour_scale
        H, W = image_bgr.shape[:2]
        if W % s or H % s:
            small = np.ascontiguousarray(image_bgr[::s, ::s])
        else:  # the same pixels, faster than numpy's strided copy
            small = cv2.resize(image_bgr, (W // s, H // s), interpolation=cv2.INTER_NEAREST)
        if lut is not None:
            small = cv2.LUT(small, lut)
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        dark = cv2.inRange(hsv[..., 2], 0, int(glove_hi[2]))
        touch = max(1, -(-cfg.ring_dark_touch_px // s))
        ring = self._ring_like(hsv, cfg.ring_search_range) & cv2.dilate(dark, _K3, iterations=touch)
        ring &= ~cv2.inRange(hsv, glove_lo, glove_hi)
        n, lab, stats, cent = _components(ring)
        if n <= 2:
            return None
        areas = stats[1:, cv2.CC_STAT_AREA].astype(np.float64) * s * s
        idx = np.flatnonzero((areas >= cfg.ring_search_min_area_px) & (areas <= cfg.ring_search_max_area_px))
        if len(idx) < cfg.ring_search_min_colours:
            return None
        idx = idx[np.argsort(-areas[idx], kind="stable")[: cfg.ring_search_max_blobs]]
        # ring colour of each blob: the most frequent hue class of its pixels
        on = ring > 0
        cls = np.maximum(self._hue_class[hsv[..., 0][on]], 0)
        votes = np.bincount(lab[on] * N_FINGER_CLASSES + cls, minlength=n * N_FINGER_CLASSES)
        colour = np.argmax(votes.reshape(n, N_FINGER_CLASSES)[idx + 1], axis=1)
        c = cent[idx + 1] * s
        a = areas[idx]
        d = np.sqrt(((c[:, None, :] - c[None, :, :]) ** 2).sum(axis=2))
        lo_r, hi_r = cfg.ring_search_reach_px
        reach = np.clip(cfg.ring_search_reach_rel * np.sqrt(a), lo_r, hi_r)
        member = d <= reach[:, None]  # (i, j): blob j in blob i's group
        k = cfg.ring_search_area_ratio
        member &= (a[None, :] <= k * a[:, None]) & (a[None, :] * k >= a[:, None])
        onehot = np.eye(N_FINGER_CLASSES, dtype=bool)[colour]
        n_col = (member[:, :, None] & onehot[None]).any(axis=1).sum(axis=1)
        score = n_col * 1e7 + member @ np.sqrt(a)
        i = int(np.argmax(score))
        if n_col[i] < cfg.ring_search_min_colours:
            return None
        m = member[i]
        st = stats[idx[m] + 1]
        med = float(np.median(a[m]))
        pad = cfg.ring_search_pad_rel * math.sqrt(med)
        x0 = max(int(st[:, 0].min() * s - pad) // s * s, 0)
        y0 = max(int(st[:, 1].min() * s - pad) // s * s, 0)
        x1 = min(int((st[:, 0] + st[:, 2]).max() * s + pad) + 1, W)
        y1 = min(int((st[:, 1] + st[:, 3]).max() * s + pad) + 1, H)
        same = cfg.ring_search_range in (-1, len(cfg.ring_ranges) - 1) and not (W % s or H % s)
        area = max(med / cfg.ring_area_per_marker_area, 16.0)
        return (x0, y0, x1, y1), area, c[m], ring if same else None, colour[m]

    def _close(self, solid: np.ndarray, roi_bgr: np.ndarray, n_it: int,
               at_border: tuple[bool, bool, bool, bool]) -> np.ndarray:
        """The paper's closing: 3x3 dilate n_it times, then erode n_it times. Where the search
        box meets the image border (top, bottom, left, right) the segment is continued
        outwards (replicated), with ring-coloured border pixels counted as glove there, so a
        ring whose fingertip is out of view is still a hole."""
        pads = tuple(n_it + 1 if b else 0 for b in at_border)
        if not any(pads):
            return cv2.erode(cv2.dilate(solid, _K3, iterations=n_it), _K3, iterations=n_it)
        edge = solid.copy()
        for side, (rows, cols) in zip(at_border, ((0, slice(None)), (-1, slice(None)), (slice(None), 0),
                                                   (slice(None), -1)), strict=True):
            if side:
                line = cv2.cvtColor(np.ascontiguousarray(roi_bgr[rows, cols]).reshape(1, -1, 3),
                                    cv2.COLOR_BGR2HSV)
                edge[rows, cols] |= self._ring_like(line).ravel()
        h, w = solid.shape
        padded = cv2.copyMakeBorder(edge, *pads, cv2.BORDER_REPLICATE)
        padded[pads[0]:pads[0] + h, pads[2]:pads[2] + w] = solid
        closed = cv2.erode(cv2.dilate(padded, _K3, iterations=n_it), _K3, iterations=n_it)
        return np.ascontiguousarray(closed[pads[0]:pads[0] + h, pads[2]:pads[2] + w])

    def _ring_like(self, hsv: np.ndarray, k: int = -1) -> np.ndarray:
        """uint8 0/1 of an (h, w, 3) HSV image: the pixel is in colour range `k` (default the
        widest, `ring_ranges`) of the ring colour nearest its hue."""
        s_lo, s_hi, v_min = self._ring_luts[k]
        h, sat, val = cv2.split(np.ascontiguousarray(hsv))
        h = h.reshape(hsv.shape[:2])  # cv2.split drops a 1-pixel axis
        sat, val = sat.reshape(h.shape), val.reshape(h.shape)
        ok = sat >= cv2.LUT(h, s_lo).reshape(h.shape)
        ok &= sat <= cv2.LUT(h, s_hi).reshape(h.shape)
        ok &= val >= v_min
        return ok.view(np.uint8)

    # -- blobs
    def _colour_blobs(self, hsv: np.ndarray, holes: np.ndarray, glove: np.ndarray,
                      core_v_rel: float = 0.0) -> _Blobs:
        """Connected components of the hole pixels of one ring colour each (hue nearest that
        ring colour, |S - S_ring| and V within its widest range), in the window's frame.

        Pixels with an 8-neighbour of another ring colour (the seam where a ring meets
        background of another ring colour) are left out, so one labelling gives components
        of one colour each. Image operations throughout (the colour tests by `_ring_like`'s
        lookup tables); only the blobs' own pixels are gathered."""
        dh_max, ds_max, v_min = self.config.ring_ranges[-1]
        s_floor = max(int(self._ring_hsv[:, 1].min()) - ds_max, 0)
        cand = cv2.inRange(hsv, (0, s_floor, v_min), (179, 255, 255))
        cand &= holes * np.uint8(255)
        if core_v_rel > 0:  # a blurred ring's rim (its blend with the glove) is darker: drop it
            v = hsv[..., 2] & cand
            cand[v < cv2.LUT(cv2.dilate(v, _K5), _core_v_lut(core_v_rel))] = 0
        # of a ring colour: hue nearest one within the widest range, |S - S_ring| within it
        ring = self._ring_like(hsv) & cand
        box = cv2.boundingRect(ring)
        if box[2] == 0:
            return _Blobs.empty()
        # work in the candidates' bounding box (+1 px for the 3x3 neighbourhoods)
        Hh, Ww = holes.shape
        wx0, wy0 = max(box[0] - 1, 0), max(box[1] - 1, 0)
        wx1, wy1 = min(box[0] + box[2] + 1, Ww), min(box[1] + box[3] + 1, Hh)
        win = (slice(wy0, wy1), slice(wx0, wx1))
        ring = ring[win]
        glove = glove[win]
        hue = np.ascontiguousarray(hsv[..., 0][win])
        code = cv2.LUT(hue, self._hue_code)  # ring colour + 1 of the hue (0: none)
        code[ring == 0] = 255  # 255: no candidate
        lo = cv2.erode(code, _K3)  # smallest colour code around, 255 = none
        code[code == 255] = 0
        hi = cv2.dilate(code, _K3)  # largest colour code around
        m = ((lo == code) & (hi == code) & (ring > 0)).view(np.uint8)
        pts = cv2.findNonZero(m)
        if pts is None:
            return _Blobs.empty()
        xs, ys = pts[:, 0, 0], pts[:, 0, 1]
        cls = code[ys, xs].astype(np.int64) - 1
        px = hsv[ys + wy0, xs + wx0]
        n, lb, stats, cent = _components(m)
        comp = lb[ys, xs]
        colour = np.zeros(n, np.int64)
        colour[comp] = cls
        # boundary pixels of each component and those touching the glove (8-neighbours)
        boundary = m & (1 - cv2.erode(m, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0))
        touch = boundary & cv2.dilate(glove, _K3)
        n_bound = np.bincount(lb[boundary > 0], minlength=n)
        n_touch = np.bincount(lb[touch > 0], minlength=n)
        stats = stats[1:].copy()
        stats[:, 0] += wx0
        stats[:, 1] += wy0
        return _Blobs(xs + wx0, ys + wy0, px, comp.astype(np.int32), stats, cent[1:] + (wx0, wy0), colour[1:],
                      n_bound[1:], n_touch[1:])

    def _blob_features(self, blobs: _Blobs, glove: np.ndarray, marker_area: float,
                       markers: dict[int, np.ndarray], offset_xy: tuple[int, int],
                       n_close: int, image_bgr: np.ndarray | None = None,
                       white_lin: np.ndarray | None = None, hsv: np.ndarray | None = None,
                       holes: np.ndarray | None = None) -> np.ndarray:
        """Attribute vector per blob (`BLOB_FEATURE_NAMES`). Pixel counts are normalised by
        the palm-marker area (the paper); the rest are scale-free. A blob holds one ring
        colour's pixels, so only that colour's ranges can count (the default ranges of
        different rings do not overlap): the others are 0 without being computed."""
        cfg = self.config
        n = blobs.n
        out = np.zeros((n, N_BLOB_FEATURES), np.float32)
        if n == 0:
            return out
        b = blobs.label - 1  # pixels of kept blobs only
        px = blobs.px.astype(np.float32)
        h, sat, val = px[:, 0], px[:, 1], px[:, 2]
        colour = blobs.colour
        counts = np.bincount(b, minlength=n).astype(np.float64)
        hc = self._ring_hsv[colour[b], 0].astype(np.float32)
        sc = self._ring_hsv[colour[b], 1].astype(np.float32)
        dh = np.abs(h - hc)
        dh = np.minimum(dh, 180.0 - dh)
        ds = np.abs(sat - sc)
        rows = np.arange(n)
        n_ranges = len(cfg.ring_ranges)
        for k, (half, ds_max, v_min) in enumerate(cfg.ring_ranges):
            sel = (dh <= half) & (ds <= ds_max) & (val >= v_min)
            out[rows, colour * n_ranges + k] = np.bincount(b[sel], minlength=n) / marker_area
        col = N_FINGER_CLASSES * n_ranges
        out[:, col] = counts / marker_area
        ang = h * (np.pi / 90.0)
        w = sat / 255.0
        wsum = np.maximum(np.bincount(b, weights=w, minlength=n), 1e-9)
        hc_ = np.bincount(b, weights=w * np.cos(ang), minlength=n) / wsum
        hs_ = np.bincount(b, weights=w * np.sin(ang), minlength=n) / wsum
        out[:, col + 1] = hc_
        out[:, col + 2] = hs_
        out[:, col + 3] = wsum / counts
        v01 = val / 255.0
        vm = np.bincount(b, weights=v01, minlength=n) / counts
        out[:, col + 4] = vm
        out[:, col + 5] = 1.0 - np.sqrt(hc_ * hc_ + hs_ * hs_)
        v2 = np.bincount(b, weights=v01 * v01, minlength=n) / counts
        out[:, col + 6] = np.sqrt(np.maximum(v2 - vm * vm, 0.0))
        col += 7
        out[:, col] = blobs.n_boundary_glove / np.maximum(blobs.n_boundary, 1)
        # glove fraction in the blob's box grown by the closing radius
        stats = blobs.stats
        integ = cv2.integral(glove)
        Hh, Ww = glove.shape
        gx0 = np.clip(stats[:, 0] - n_close, 0, Ww)
        gy0 = np.clip(stats[:, 1] - n_close, 0, Hh)
        gx1 = np.clip(stats[:, 0] + stats[:, 2] + n_close, 0, Ww)
        gy1 = np.clip(stats[:, 1] + stats[:, 3] + n_close, 0, Hh)
        g = integ[gy1, gx1] - integ[gy0, gx1] - integ[gy1, gx0] + integ[gy0, gx0]
        out[:, col + 1] = g / np.maximum((gx1 - gx0) * (gy1 - gy0), 1)
        out[:, col + 2] = counts / np.maximum(stats[:, cv2.CC_STAT_WIDTH] * stats[:, cv2.CC_STAT_HEIGHT], 1)
        # minor / major axis of the pixel scatter
        cen = blobs.centroids
        dx, dy = blobs.xs - cen[b, 0], blobs.ys - cen[b, 1]
        sxx = np.bincount(b, weights=dx * dx, minlength=n) / counts + 1 / 12
        syy = np.bincount(b, weights=dy * dy, minlength=n) / counts + 1 / 12
        sxy = np.bincount(b, weights=dx * dy, minlength=n) / counts
        tr, det = sxx + syy, sxx * syy - sxy * sxy
        disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
        out[:, col + 3] = np.sqrt(np.maximum(tr / 2 - disc, 0.0) / np.maximum(tr / 2 + disc, 1e-9))
        if markers:
            d = np.full(n, np.inf)
            cen_img = cen + offset_xy
            for c in markers.values():
                side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, 0), axis=1)))
                d = np.minimum(d, np.linalg.norm(cen_img - c.mean(axis=0), axis=1) / side)
            out[:, col + 4] = d
        else:
            out[:, col + 4] = -1.0
        col += 5
        # share of the blob's pixels in each colour range of its ring (scale-free)
        for k in range(n_ranges):
            out[:, col + k] = out[rows, colour * n_ranges + k] * marker_area / counts
        col += n_ranges
        # mean colour in linear light over the quiet zone's white, against the ring's print
        # colour (log ratio per channel): its mean is the shading, the rest the chromatic
        # error, both independent of the light's level and colour (and of the camera's white
        # balance); 0 without a white reference
        if image_bgr is not None and white_lin is not None:
            bgr = image_bgr[blobs.ys + offset_xy[1], blobs.xs + offset_xy[0]]
            lin = _SRGB_TO_LINEAR_01[bgr].astype(np.float64)
            m = np.stack([np.bincount(b, weights=lin[:, c], minlength=n) for c in range(3)], 1)
            m /= counts[:, None]
            refl = m * 255.0 / np.maximum(white_lin[None, :], 1.0)
            lr = np.log(np.maximum(refl, 1e-3)) - np.log(np.maximum(self._ring_lin_bgr[colour], 1e-3))
            shade = lr.mean(axis=1)
            out[:, col] = shade
            out[:, col + 1:col + 4] = (lr - shade[:, None])[:, ::-1]  # r, g, b
        col += 4
        # rank of the blob's area among the blobs of its ring colour (0: the largest), their number
        order = np.lexsort((-counts, colour))
        first = np.r_[True, colour[order][1:] != colour[order][:-1]]
        start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
        rank = np.empty(n)
        rank[order] = np.arange(n) - start
        out[:, col] = rank
        out[:, col + 1] = np.bincount(colour, minlength=N_FINGER_CLASSES)[colour]
        col += 2
        # pixels of the blob's ring colour outside the holes in its grown box, per blob pixel:
        # a ring is bounded by glove, a ring-coloured background thing the glove's edge cuts
        # goes on beyond it
        if hsv is not None and holes is not None:
            ux0, uy0, ux1, uy1 = int(gx0.min()), int(gy0.min()), int(gx1.max()), int(gy1.max())
            # `_ring_like` (widest range) with OpenCV's per-element ops: ~4x faster on these windows
            wh, ws, wv = cv2.split(np.ascontiguousarray(hsv[uy0:uy1, ux0:ux1]))
            s_lo, s_hi, v_min = self._ring_luts[-1]
            ok = cv2.compare(ws, cv2.LUT(wh, s_lo), cv2.CMP_GE)
            ok &= cv2.compare(ws, cv2.LUT(wh, s_hi), cv2.CMP_LE)
            ok &= cv2.compare(wv, v_min, cv2.CMP_GE)
            ok &= cv2.compare(holes[uy0:uy1, ux0:ux1], 0, cv2.CMP_EQ)
            code = cv2.LUT(wh, self._hue_code) & ok
            for c in np.unique(colour).tolist():
                ib = cv2.integral(cv2.compare(code, c + 1, cv2.CMP_EQ))  # 255 per pixel
                j = np.flatnonzero(colour == c)
                a, b_, c_, d_ = gy0[j] - uy0, gx0[j] - ux0, gy1[j] - uy0, gx1[j] - ux0
                out[j, col] = (ib[c_, d_] - ib[a, d_] - ib[c_, b_] + ib[a, b_]) / (255.0 * counts[j])
        return out


@dataclass
class _Blobs:
    """Candidate ring blobs of one frame: their pixels (in a window of the ROI) and stats."""

    xs: np.ndarray  # (N,) pixel columns
    ys: np.ndarray  # (N,) pixel rows
    px: np.ndarray  # (N, 3) HSV
    label: np.ndarray  # (N,) blob index + 1
    stats: np.ndarray  # (n, 5) OpenCV component stats
    centroids: np.ndarray  # (n, 2)
    colour: np.ndarray  # (n,) ring colour index
    n_boundary: np.ndarray  # (n,) boundary pixels
    n_boundary_glove: np.ndarray  # (n,) boundary pixels with a glove 8-neighbour

    @property
    def n(self) -> int:
        return len(self.stats)

    @classmethod
    def empty(cls) -> _Blobs:
        z = np.zeros(0, np.int64)
        return cls(z, z, np.zeros((0, 3), np.uint8), z.astype(np.int32), np.zeros((0, 5), np.int32),
                   np.zeros((0, 2)), z, z, z)

    def select(self, idx: np.ndarray) -> _Blobs:
        """The blobs `idx` (sorted), renumbered 1..len(idx); their pixels only."""
        remap = np.zeros(self.n + 1, np.int32)
        remap[idx + 1] = np.arange(1, len(idx) + 1, dtype=np.int32)
        lab = remap[self.label]
        keep = lab > 0
        return _Blobs(self.xs[keep], self.ys[keep], self.px[keep], lab[keep], self.stats[idx],
                      self.centroids[idx], self.colour[idx], self.n_boundary[idx], self.n_boundary_glove[idx])


__all__ = [
    "BASE_BLOB_FEATURE_NAMES", "BLOB_FEATURE_NAMES", "CLUTTER_CLASS", "CORNER_REFINEMENTS", "FeatureConfig",
    "FeatureDebug", "FeatureExtractor", "N_BLOB_FEATURES", "N_FINGER_CLASSES", "blob_feature_names",
    "refine_corners_ls",
]
