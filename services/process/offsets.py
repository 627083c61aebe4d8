"""Time offsets between recordings of one session, estimated from what the cameras saw.

Per camera and frame the pipeline keeps two cheap signals: the palm marker's centre in
3-D (from its four corners by `cv2.solvePnP` IPPE_SQUARE, in the camera frame, and in the
world when the rig has extrinsics) and the image's mean brightness. For a pair of cameras
the offset L (added to the other camera's times) is searched over whole frames of the
reference camera, then in tenths of a frame within one frame of the best (the other
camera's signal linearly interpolated):
- `world` (every camera has extrinsics): the RMS distance between the two cameras' world
  marker positions after shifting (the largest 20 % left out); lowest wins. The positions themselves, not a
  derivative, so the noise stays low.
- `speed` (no extrinsics, only with signal "marker"): the Pearson correlation of the
  distance the marker moves in 3-D over +-5 frames, which no rigid change of frame alters;
  highest wins. Weak: the depth of one 30 mm marker is too noisy (measured on the rendered
  sequence: wrong by 15-90 frames), so "auto" does not use it.
- `brightness`: the correlation of the frame-to-frame brightness change (a flash, a light
  switched on); "auto" takes it when it scores a higher confidence than the marker, and
  it is the only automatic signal without extrinsics.
Confidence in [0, 1]: how clearly the best lag beats the best lag more than 3 frames away
(1 - best / runner-up for a cost, (r - r_runner-up) / (1 - r_runner-up) for a correlation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraModel
from common.hand_model import HandModel

MIN_OVERLAP = 30  # samples both cameras have at a lag; fewer: the lag is not scored
EXCLUDE_FRAMES = 3  # the runner-up is searched this many frames away from the best
# A whole number of frames looks like a start-time error when the estimate is this close to
# it (a free-running phase offset lands anywhere in the frame) and at least one frame long.
WHOLE_FRAME_TOL = 0.2
SIGNALS = ("auto", "marker", "brightness")
SPEED_BASELINE = 5  # frames either side
FINE_STEPS = 10  # sub-frame search: 0.1-frame steps over +-1 frame
TRIM = 0.2  # share of the largest world distances left out of a lag's cost (missed detections, flips)


@dataclass
class Track:
    """Per-frame signals of one camera: times on the common timeline (offset applied)."""

    t_ns: np.ndarray  # (N,) int64, increasing
    marker_cam_m: np.ndarray  # (N, 3) marker centre in the camera frame, NaN when not seen
    rays_world: np.ndarray | None  # (N, M, 3) unit rays to each palm marker's centre, world; None
    #                                without extrinsics; NaN where that marker was not seen
    centre_world_m: np.ndarray | None  # (3,) the camera centre in the world
    brightness: np.ndarray  # (N,) mean grey level 0..255
    frame_period_ns: float


@dataclass
class OffsetEstimate:
    cam_id: str
    reference: str
    offset_ns: int  # add to cam_id's times to align it with the reference
    offset_frames: float  # the same in frames of the reference camera
    confidence: float  # 0..1
    score: float  # the best cost (m) or correlation
    signal: str  # world, speed or brightness
    samples: int  # samples compared at the best lag

    @property
    def whole_frames(self) -> int | None:
        """The offset in frames when it looks like a start-time error (>= 1 whole frame)."""
        n = round(self.offset_frames)
        if n != 0 and abs(self.offset_frames - n) <= WHOLE_FRAME_TOL and self.confidence > 0:
            return int(n)
        return None

    def as_dict(self) -> dict:
        return {"camera": self.cam_id, "reference": self.reference, "offset_ms": self.offset_ns / 1e6,
                "offset_frames": round(self.offset_frames, 3), "confidence": round(self.confidence, 3),
                "score": round(self.score, 6), "signal": self.signal, "samples": self.samples,
                "start_offset_frames": self.whole_frames}


def marker_centre_cam_m(markers: dict[int, np.ndarray], cam: CameraModel, hand: HandModel) -> np.ndarray:
    """(3,) centre of the lowest-id palm marker seen, in the camera frame (NaN if none)."""
    for mid in sorted(markers):
        if mid not in hand.palm_markers:
            continue
        h = hand.palm_markers[mid].side_m / 2
        obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
        ok, _rvec, tvec = cv2.solvePnP(obj, np.asarray(markers[mid], np.float64).reshape(4, 1, 2),
                                       np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64),
                                       flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if ok:
            return tvec.reshape(3)
    return np.full(3, np.nan)


def marker_rays_cam(markers: dict[int, np.ndarray], cam: CameraModel, hand: HandModel) -> np.ndarray:
    """(M, 3) unit rays (camera frame) to the centre of each of the hand's palm markers (sorted
    ids): the intersection of the image diagonals, which perspective keeps; NaN if not seen."""
    ids = sorted(hand.palm_markers)
    out = np.full((len(ids), 3), np.nan)
    seen = [(i, np.asarray(markers[mid], np.float64)) for i, mid in enumerate(ids) if mid in markers]
    if not seen:
        return out
    c = np.stack([q for _, q in seen])  # (k, 4, 2)
    p0, r = c[:, 0], c[:, 2] - c[:, 0]
    p1, s = c[:, 1], c[:, 3] - c[:, 1]
    den = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    u = ((p1 - p0)[:, 0] * s[:, 1] - (p1 - p0)[:, 1] * s[:, 0]) / np.where(den == 0, np.nan, den)
    centres = p0 + u[:, None] * r
    out[[i for i, _ in seen]] = cam.pixels_to_rays(centres)
    return out


def _on_grid(track: Track, values: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """values (N, k) sampled at track.t_ns, linearly interpolated at grid_ns (N', k); NaN where
    a neighbour is missing or the nearest samples are more than 1.5 frames apart."""
    t = track.t_ns.astype(np.float64)
    g = grid_ns.astype(np.float64)
    i = np.clip(np.searchsorted(t, g), 1, len(t) - 1)
    t0, t1 = t[i - 1], t[i]
    w = np.clip((g - t0) / np.maximum(t1 - t0, 1.0), 0.0, 1.0)[:, None]
    out = values[i - 1] * (1 - w) + values[i] * w
    bad = (t1 - t0 > 1.5 * track.frame_period_ns) | (g < t[0]) | (g > t[-1])
    out[bad] = np.nan
    return out


def _ray_distances(c0: np.ndarray, d0: np.ndarray, c1: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Closest distances (m) between rays c0 + s d0 and c1 + t d1 of the same marker, (N, M, 3)
    each; only where both are finite. 0 for a perfectly synchronised, calibrated pair."""
    ok = np.all(np.isfinite(d0), axis=-1) & np.all(np.isfinite(d1), axis=-1)
    a, b = d0[ok], d1[ok]
    b = b / np.linalg.norm(b, axis=1, keepdims=True)  # interpolated rays are a bit short
    n = np.cross(a, b)
    norm = np.linalg.norm(n, axis=1)
    return np.abs((c1 - c0) @ n.T) / np.maximum(norm, 1e-9) if a.size else np.zeros(0)


def _speed(track: Track) -> np.ndarray:
    """Distance the marker moves over +-SPEED_BASELINE frames (m): a speed over a baseline long
    enough for the motion to beat the single-marker depth noise (a few mm)."""
    p, k = track.marker_cam_m, SPEED_BASELINE
    out = np.full(len(p), np.nan)
    if len(p) > 2 * k:
        out[k:-k] = np.linalg.norm(p[2 * k:] - p[:-2 * k], axis=1)
    return out


def _scores(ref: Track, other: Track, lags_ns: np.ndarray, signal: str) -> tuple[np.ndarray, np.ndarray]:
    """(score per lag, samples per lag); higher score is better (a cost is negated)."""
    grid = ref.t_ns
    if signal == "world":
        m = ref.rays_world.shape[1]
        a, b = ref.rays_world.reshape(-1, 3 * m), other.rays_world.reshape(-1, 3 * m)
    elif signal == "speed":
        a, b = _speed(ref)[:, None], _speed(other)[:, None]
    else:
        a = np.gradient(ref.brightness)[:, None]
        b = np.gradient(other.brightness)[:, None]
    scores = np.full(len(lags_ns), -np.inf)
    counts = np.zeros(len(lags_ns), int)
    for j, lag in enumerate(lags_ns):  # a few hundred lags, each one vectorised
        q = _on_grid(other, b, grid - lag)
        if signal == "world":
            d = _ray_distances(ref.centre_world_m, a.reshape(len(a), -1, 3), other.centre_world_m,
                               q.reshape(len(q), -1, 3))
            n = counts[j] = d.size
            if n >= MIN_OVERLAP:
                d2 = np.sort(d ** 2)
                scores[j] = -float(np.sqrt(np.mean(d2[: max(1, int(round(n * (1 - TRIM))))])))
            continue
        ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(q), axis=1)
        n = int(ok.sum())
        counts[j] = n
        if n < MIN_OVERLAP:
            continue
        x, y = a[ok, 0], q[ok, 0]
        sx, sy = x.std(), y.std()
        if sx > 0 and sy > 0:
            scores[j] = float(np.mean((x - x.mean()) * (y - y.mean())) / (sx * sy))
    return scores, counts


def _pick(scores: np.ndarray, signal: str) -> tuple[int, float]:
    """(best index, confidence)."""
    j = int(np.argmax(scores))
    best = scores[j]
    far = np.abs(np.arange(len(scores)) - j) > EXCLUDE_FRAMES
    runner = scores[far & np.isfinite(scores)]
    second = float(runner.max()) if runner.size else None
    if signal == "world":
        cost, cost2 = -best, (None if second is None else -second)
        conf = 0.0 if cost2 is None or cost2 <= 0 else max(0.0, 1.0 - cost / cost2)
    else:
        conf = 0.0 if second is None else max(0.0, (best - second) / max(1.0 - second, 1e-9))
    return j, float(conf)


def _vertex_ns(lags: np.ndarray, scores: np.ndarray, k: int) -> int:
    """The peak of a parabola fitted to the scores within half a frame (FINE_STEPS / 2) of the
    best fine lag: interpolating the other camera's signal lowers its noise between samples,
    which biases the raw best lag toward half-frame shifts (measured: 3 ms off at -7 ms)."""
    lo, hi = max(0, k - FINE_STEPS // 2), min(len(lags), k + FINE_STEPS // 2 + 1)
    x = (lags[lo:hi] - lags[k]).astype(np.float64)
    y = scores[lo:hi]
    ok = np.isfinite(y)
    if ok.sum() >= 3:
        c2, c1, _c0 = np.polyfit(x[ok] / 1e6, y[ok], 2)
        if c2 < 0:
            shift_ms = float(np.clip(-c1 / (2 * c2), x[ok].min() / 1e6, x[ok].max() / 1e6))
            return int(round(lags[k] + shift_ms * 1e6))
    return int(lags[k])


def estimate_offset(ref_id: str, ref: Track, cam_id: str, other: Track, max_offset_ns: float,
                    signal: str = "auto") -> OffsetEstimate | None:
    """The offset to add to `other`'s times, or None when no signal overlaps enough."""
    if signal not in SIGNALS:
        raise ValueError(f"signal: expected one of {SIGNALS}, got {signal!r}")
    step = ref.frame_period_ns
    n = int(np.ceil(max_offset_ns / step))
    lags = np.round(np.arange(-n, n + 1) * step).astype(np.int64)
    candidates = []
    world = ref.rays_world is not None and other.rays_world is not None
    if signal == "marker" or (signal == "auto" and world):  # speed only when asked for (see above)
        candidates.append("world" if world else "speed")
    if signal in ("auto", "brightness"):
        candidates.append("brightness")
    best: OffsetEstimate | None = None
    for sig in candidates:
        scores, counts = _scores(ref, other, lags, sig)
        if not np.any(np.isfinite(scores)):
            continue
        j, conf = _pick(scores, sig)
        # Sub-frame: the same score at fractional lags within a frame of the best whole one.
        fine = lags[j] + np.round(np.linspace(-1, 1, 2 * FINE_STEPS + 1) * step).astype(np.int64)
        fine_scores, fine_counts = _scores(ref, other, fine, sig)
        k = int(np.argmax(fine_scores))
        offset_ns = _vertex_ns(fine, fine_scores, k)
        est = OffsetEstimate(cam_id, ref_id, offset_ns, offset_ns / step, conf,
                             float(-fine_scores[k] if sig == "world" else fine_scores[k]), sig,
                             int(fine_counts[k]))
        if best is None or est.confidence > best.confidence:
            best = est
    return best


__all__ = ["OffsetEstimate", "SIGNALS", "Track", "estimate_offset", "marker_centre_cam_m"]
