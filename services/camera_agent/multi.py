"""Features of several gloves in one image (issue 19): one FeatureExtractor per glove, merged.

Each glove's extractor decodes that glove's palm markers and segments the glove seeded from
them (its own colour model, search box and reach), so two gloves never share one segment; a
glove whose marker is not found never takes a glove candidate that holds another glove's
marker (`FeatureExtractor.extract(claimed=...)`: the earlier gloves' of this frame, the later
ones' of the camera's last frame).
The camera's features message then holds:
- `markers`: every glove's markers (their ids differ across the rig's hands);
- `fingertips`: every glove's candidates; a blob found by two gloves' extractions (a ring
  where the segments touch) is kept once, with the class probabilities of the first glove
  that found it;
- `roi_xywh_px`: the union box of the gloves' ROIs (the chosen rule: one ROI per message);
- `hand_mask_png` / `edges_png`: the gloves' masks and edge maps OR-ed inside that box, so a
  hand's silhouette term sees the other glove as glove (an occluding glove is foreground).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.observation import CameraObservation

# Two extractions' candidates this close are one blob (centroids of one ring agree to < 0.1 px;
# two rings' centres are at least a ring diameter, > 6 px, apart).
SAME_BLOB_PX = 2.0


def merge_features(parts: list[CameraObservation]) -> CameraObservation:
    """One camera's observation from several gloves' extractions of the same image."""
    parts = [p for p in parts if p is not None]
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    markers: dict[int, np.ndarray] = {}
    for p in parts:
        markers.update(p.markers)
    centres, probs, areas = [], [], []
    for p in parts:
        for c, pr, a in zip(p.tip_centers_px, p.tip_probs, p.tip_areas_px, strict=True):
            if centres and np.min(np.linalg.norm(np.asarray(centres) - c, axis=1)) < SAME_BLOB_PX:
                continue
            centres.append(c)
            probs.append(pr)
            areas.append(a)
    rois = [p for p in parts if p.roi_xywh_px is not None]
    roi, mask, edges = None, None, None
    if rois:
        x0 = min(p.roi_xywh_px[0] for p in rois)
        y0 = min(p.roi_xywh_px[1] for p in rois)
        x1 = max(p.roi_xywh_px[0] + p.roi_xywh_px[2] for p in rois)
        y1 = max(p.roi_xywh_px[1] + p.roi_xywh_px[3] for p in rois)
        roi = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
        mask = _compose([(p.roi_xywh_px, p.hand_mask) for p in rois], roi)
        edges = _compose([(p.roi_xywh_px, p.edges) for p in rois], roi)
    n = len(centres)
    return replace(first, markers=markers, tip_centers_px=np.asarray(centres, float).reshape(n, 2),
                   tip_probs=np.asarray(probs, float).reshape(n, first.tip_probs.shape[1]),
                   tip_areas_px=np.asarray(areas, float).reshape(n), roi_xywh_px=roi, hand_mask=mask,
                   edges=edges)


def _compose(pieces, roi) -> np.ndarray | None:
    """OR of (roi, image) pieces in the union box `roi`; None if no piece has an image."""
    if all(img is None for _, img in pieces):
        return None
    x0, y0, w, h = roi
    out = np.zeros((h, w), np.uint8)
    for (x, y, _pw, _ph), img in pieces:
        if img is not None:
            out[y - y0:y - y0 + img.shape[0], x - x0:x - x0 + img.shape[1]] |= (img > 0).astype(np.uint8)
    return out


class MultiGloveExtractor:
    """`extract` like FeatureExtractor, over every glove of the rig (module docstring)."""

    def __init__(self, extractors: list):
        if not extractors:
            raise ValueError("expected at least one extractor")
        self.extractors = list(extractors)
        self.marker_ids = frozenset().union(*(e.marker_ids for e in self.extractors))
        if len(self.extractors) > 1:
            for e in self.extractors:  # the other gloves' codes compete in each glove's re-read
                e.set_rig_marker_ids(self.marker_ids)
        self._last_markers: dict[str, list[dict]] = {}  # cam_id -> per glove, its last frame's markers

    def reset(self) -> None:
        self._last_markers.clear()
        for e in self.extractors:
            e.reset()

    def extract(self, image_bgr: np.ndarray, cam_id: str, t_capture_ns: int):
        """(merged observation, the first glove's debug record). A glove whose marker is not
        found never segments from a glove candidate that holds another glove's marker (the
        earlier gloves' of this frame, the later ones' of the camera's last frame)."""
        if len(self.extractors) == 1:
            obs, dbg = self.extractors[0].extract(image_bgr, cam_id, t_capture_ns)
            return obs, dbg
        last = self._last_markers.get(cam_id) or [{} for _ in self.extractors]
        results = []
        for g, e in enumerate(self.extractors):
            claimed = {}
            for r in results:
                claimed.update(r[0].markers)
            for m in last[g + 1:]:
                claimed.update(m)
            results.append(e.extract(image_bgr, cam_id, t_capture_ns, claimed=claimed))
        self._last_markers[cam_id] = [dict(obs.markers) for obs, _ in results]
        merged = merge_features([obs for obs, _ in results])
        for _, dbg in results[1:]:  # every glove's step times, summed
            for k, v in dbg.timings_ms.items():
                results[0][1].timings_ms[k] = results[0][1].timings_ms.get(k, 0.0) + v
        return merged, results[0][1]


__all__ = ["MultiGloveExtractor", "SAME_BLOB_PX", "merge_features"]
