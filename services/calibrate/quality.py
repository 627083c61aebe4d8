"""Quality gates of a calibration: what a set of views covers, and whether the result is sane.

Intrinsics: image coverage (a grid of the cells where kept corners were seen), board tilt
variety, overall and per-view reprojection error, and distortion terms that stay plausible
(bounded, and a radial mapping that keeps growing out to the image corners). Extrinsics:
per-camera reprojection error, views per camera and per pair, and baselines. A failure is a
refusal with its reason and what to capture next; a warning is printed only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from services.calibrate.board import BoardSpec, Detection

GRID_COLS, GRID_ROWS = 8, 6  # coverage cells (80 x 80 px on VGA)
# Measured on the sim rig's cam0 (tests/test_calibrate_quality.py): 40 random views cover
# 46 of 48 cells and 24 live views 44; views held only in the centre half cover 16.
MIN_COVERAGE = 0.6
MIN_CORNER_COVERAGE = 3  # of the 4 corner cells: distortion is fitted where the corners were
MIN_TILTED_VIEWS = 4  # views tilted >= TILT_DEG: focal length from perspective, not from scale
TILT_DEG = 20.0
MAX_RMS_PX = 1.0  # rendered boards give 0.1-0.3 px, a decent webcam set 0.2-0.6 px
MAX_VIEW_RMS_PX = 2.0
# |k1| <= 1, |k2| <= 2, |k3| <= 1 holds for common webcam and wide-angle lenses (OpenCV
# calibrations of 60-100 deg lenses); k3 = -1.66 from a poor set (issue 17) is out.
DIST_BOUNDS = {"k1": 1.0, "k2": 2.0, "p1": 0.05, "p2": 0.05, "k3": 1.0}
# Extrinsics.
MAX_CAMERA_RMS_PX = 1.5
MIN_CAMERA_VIEWS = 5
MIN_BASELINE_M, MAX_BASELINE_M = 0.05, 10.0


@dataclass
class Quality:
    failures: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)  # what to capture next
    lines: list[str] = field(default_factory=list)  # the report (coverage grid, figures)
    figures: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures

    def report(self) -> str:
        out = list(self.lines)
        out += [f"  WARNING: {w}" for w in self.warnings]
        out += [f"  FAIL: {f}" for f in self.failures]
        if self.failures and self.advice:
            out.append("  capture next: " + "; ".join(self.advice))
        out.append("  quality: " + ("ok" if self.ok else "REFUSED"))
        return "\n".join(out)

    def refusal(self) -> str:
        nxt = ". Capture next: " + "; ".join(self.advice) if self.advice else ""
        return ("; ".join(self.failures) + nxt + ". No file written (--accept-poor writes it anyway)")


def coverage_grid(points_px: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(GRID_ROWS, GRID_COLS) counts of points per image cell."""
    w, h = size
    grid = np.zeros((GRID_ROWS, GRID_COLS), int)
    if len(points_px):
        c = np.clip((points_px[:, 0] / w * GRID_COLS).astype(int), 0, GRID_COLS - 1)
        r = np.clip((points_px[:, 1] / h * GRID_ROWS).astype(int), 0, GRID_ROWS - 1)
        np.add.at(grid, (r, c), 1)
    return grid


def _radial_monotone(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> tuple[bool, float]:
    """Whether r_d(r) = r (1 + k1 r^2 + k2 r^4 + k3 r^6) grows out to the farthest image corner,
    and that corner's normalised radius."""
    w, h = size
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    n = (corners - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    r_max = float(np.linalg.norm(n, axis=1).max())
    k1, k2, k3 = dist[0], dist[1], dist[4] if len(dist) > 4 else 0.0
    r = np.linspace(0.0, r_max, 200)
    deriv = 1 + 3 * k1 * r ** 2 + 5 * k2 * r ** 4 + 7 * k3 * r ** 6
    return bool(np.all(deriv > 0)), r_max


def intrinsics_quality(res, detections: list[Detection], size: tuple[int, int], spec: BoardSpec) -> Quality:
    q = Quality()
    kept = np.flatnonzero(res.kept)
    pts = np.concatenate([detections[i].corners_px for i in kept]) if len(kept) else np.zeros((0, 2))
    grid = coverage_grid(pts, size)
    covered = grid > 0
    frac = float(covered.mean())
    # Each image corner's 2 x 2 cells (a quarter of the width and a third of the height).
    corner_cells = int(sum(covered[rs, cs].any() for rs in (slice(0, 2), slice(-2, None))
                           for cs in (slice(0, 2), slice(-2, None))))
    q.lines.append(f"  coverage of the image ({GRID_COLS}x{GRID_ROWS} cells, # = corners seen): "
                   f"{int(covered.sum())} of {covered.size} cells, {corner_cells} of 4 image corners")
    q.lines += ["    " + "".join("#" if c else "." for c in row) for row in covered]
    # Tilt of each kept view: angle between the board normal and the optical axis.
    tilts = np.array([np.degrees(np.arccos(min(1.0, abs(cv2.Rodrigues(np.asarray(rv, float))[0][2, 2]))))
                      for rv in res.rvecs])
    n_tilted = int((tilts >= TILT_DEG).sum())
    q.lines.append(f"  board tilt: {n_tilted} of {len(tilts)} views tilted >= {TILT_DEG:g} deg "
                   f"(max {tilts.max() if len(tilts) else 0:.0f} deg)")
    view_rms = np.asarray(res.view_rms_px)[kept]
    worst = float(np.nanmax(view_rms)) if len(view_rms) else float("nan")
    q.figures.update(coverage=frac, corner_cells=corner_cells, tilted_views=n_tilted, rms_px=res.rms_px,
                     worst_view_rms_px=worst)
    if frac < MIN_COVERAGE:
        q.failures.append(f"the corners cover {100 * frac:.0f} % of the image "
                          f"(need >= {100 * MIN_COVERAGE:.0f} %)")
    if corner_cells < MIN_CORNER_COVERAGE:
        q.failures.append(f"only {corner_cells} of the 4 image corners seen (need >= {MIN_CORNER_COVERAGE}): "
                          "the lens distortion is extrapolated there")
    if frac < MIN_COVERAGE or corner_cells < MIN_CORNER_COVERAGE:
        names = _empty_regions(covered)
        if names:
            q.advice.append("hold the board so it reaches the " + ", ".join(names) + " of the image")
    if n_tilted < MIN_TILTED_VIEWS:
        q.failures.append(f"only {n_tilted} views tilted >= {TILT_DEG:g} deg (need >= {MIN_TILTED_VIEWS})")
        q.advice.append("tilt the board 30-45 deg left, right, up and down, a view each")
    if res.rms_px > MAX_RMS_PX:
        q.failures.append(f"RMS reprojection error {res.rms_px:.3f} px > {MAX_RMS_PX:g} px")
        q.advice.append("keep the board flat and still (no motion blur), focus fixed, good light")
    elif worst > MAX_VIEW_RMS_PX:
        q.warnings.append(f"a kept view has {worst:.2f} px RMS (> {MAX_VIEW_RMS_PX:g} px)")
    c = res.camera
    names = ("k1", "k2", "p1", "p2", "k3")
    wild = [f"{n} = {c.dist[i]:+.3f}" for i, n in enumerate(names) if abs(c.dist[i]) > DIST_BOUNDS[n]]
    if wild:
        q.failures.append("implausible distortion " + ", ".join(wild) + " (bounds "
                          + ", ".join(f"|{n}| <= {v:g}" for n, v in DIST_BOUNDS.items()) + ")")
    mono, r_max = _radial_monotone(c.K, c.dist, size)
    if not mono:
        q.failures.append(f"the radial distortion folds back inside the image (out to r = {r_max:.2f})")
    if (wild or not mono) and not q.advice:
        q.advice.append("more views with the board near the image corners and edges")
    return q


def _empty_regions(covered: np.ndarray) -> list[str]:
    rows, cols = covered.shape
    r3, c3 = max(rows // 3, 1), max(cols // 3, 1)
    regions = {"top-left": (slice(0, r3), slice(0, c3)), "top": (slice(0, r3), slice(c3, cols - c3)),
               "top-right": (slice(0, r3), slice(cols - c3, cols)),
               "left": (slice(r3, rows - r3), slice(0, c3)),
               "right": (slice(r3, rows - r3), slice(cols - c3, cols)),
               "bottom-left": (slice(rows - r3, rows), slice(0, c3)),
               "bottom": (slice(rows - r3, rows), slice(c3, cols - c3)),
               "bottom-right": (slice(rows - r3, rows), slice(cols - c3, cols))}
    return [n for n, (rs, cs) in regions.items() if covered[rs, cs].mean() < 0.5]


def extrinsics_quality(res) -> Quality:
    q = Quality()
    ref = res.rig.cameras[res.reference_id].cam2world
    for cid, cam in res.rig.cameras.items():
        rms = res.camera_rms_px.get(cid, float("nan"))
        n = res.camera_n_obs.get(cid, 0)
        q.figures[f"rms_px.{cid}"] = rms
        if np.isfinite(rms) and rms > MAX_CAMERA_RMS_PX:
            q.failures.append(f"camera {cid}: RMS reprojection error {rms:.2f} px > {MAX_CAMERA_RMS_PX:g} px "
                              "(check its intrinsics and that the views are synchronised)")
            q.advice.append("hold the board still while every camera sees it")
        if n < MIN_CAMERA_VIEWS:
            q.failures.append(f"camera {cid}: only {n} views (need >= {MIN_CAMERA_VIEWS})")
            q.advice.append(f"more views where {cid} and a neighbour both see the board")
        if cid != res.reference_id:
            b = float(np.linalg.norm(cam.cam2world[:3, 3] - ref[:3, 3]))
            q.figures[f"baseline_m.{cid}"] = b
            if not MIN_BASELINE_M <= b <= MAX_BASELINE_M:
                q.warnings.append(f"camera {cid} is {b:.3f} m from {res.reference_id} (expected "
                                  f"{MIN_BASELINE_M:g}..{MAX_BASELINE_M:g} m; check --square-mm against "
                                  "the print)")
    for (a, b), n in sorted(res.edges.items()):
        if n < 3:
            q.warnings.append(f"cameras {a} and {b} share only {n} views")
    return q
