"""Anchored detections: a track's first centroid carried by the corners tracked inside its mask.

A mask's centroid is not one 3-D point: a segment changes shape as the viewpoint moves, so its
centroid slides over the object, and on a hand-held sequence with little parallax that slide
is as large as the parallax itself. ``tracking.detection_point: anchored`` fixes the point
instead. When a track first appears its detection is the mask centroid, and corners found
inside the mask are tracked frame to frame (pyramidal Lucas-Kanade with a forward-backward
check). In each later frame the detection is that first centroid moved by a similarity fitted
from the corners' first positions to their current ones, so it follows one surface point
while the mask changes. When fewer than ``MIN_CORNERS`` corners survive, the track re-anchors
at its current detection with fresh corners from its current mask (continuity, not a jump
back to the centroid).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

MIN_CORNERS = 4
CORNERS_PER_FRAME = 3000
CORNER_QUALITY = 0.01
CORNER_SPACING = 3          # px between corners
MAX_FB_ERROR = 1.0          # px, forward-backward disagreement of a tracked corner
LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


@dataclass
class _Anchor:
    point: np.ndarray                    # (2,) px, the detection at the reference
    ref: np.ndarray                      # (C, 2) px, corner positions at the reference
    cur: np.ndarray                      # (C, 2) px, the same corners now
    offset: np.ndarray                   # (2,) px, the last detection minus that frame's mask centroid


@dataclass
class Anchors:
    """Per-track anchored detection points, updated one frame at a time."""

    anchors: dict[int, _Anchor] = field(default_factory=dict)
    _prev_gray: np.ndarray | None = None

    def update(self, gray: np.ndarray, labels: np.ndarray, ids: np.ndarray, centroids: np.ndarray) -> np.ndarray:
        """Detections (K, 2) for the tracks ``ids`` visible in ``labels`` (their centroids ``centroids``)."""
        ids = np.asarray(ids, np.int64)
        out = np.asarray(centroids, float).reshape(-1, 2).copy()
        visible = set(ids.tolist())
        self.anchors = {t: a for t, a in self.anchors.items() if t in visible}
        if self._prev_gray is not None and self.anchors:
            self._track(self._prev_gray, gray)
        need: list[int] = []
        for k, t in enumerate(ids.tolist()):  # per track (hundreds), not per pixel
            a = self.anchors.get(t)
            if a is None:
                need.append(k)
                continue
            moved = _similarity_apply(a.ref, a.cur, a.point)
            if moved is None:
                need.append(k)
                out[k] = out[k] + a.offset
            else:
                out[k] = moved
                self.anchors[t] = _Anchor(a.point, a.ref, a.cur, moved - np.asarray(centroids[k], float))
        if need:
            self._anchor(gray, labels, ids[need], out[need], out[need] - np.asarray(centroids, float).reshape(-1, 2)[need])
        self._prev_gray = gray
        return out

    def _track(self, prev: np.ndarray, gray: np.ndarray) -> None:
        """Move every anchor's corners from ``prev`` to ``gray``; drop the corners that fail the check."""
        sizes = np.array([len(a.cur) for a in self.anchors.values()])
        if sizes.sum() == 0:
            return
        p0 = np.concatenate([a.cur for a in self.anchors.values()]).astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, **LK)
        back, st_back, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, None, **LK)
        ok = (st.ravel() == 1) & (st_back.ravel() == 1) \
            & (np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) < MAX_FB_ERROR)
        p1 = p1.reshape(-1, 2)
        ends = np.cumsum(sizes)
        for (t, a), hi, n in zip(list(self.anchors.items()), ends, sizes):  # each anchor's corners are one slice
            keep = ok[hi - n:hi]
            self.anchors[t] = _Anchor(a.point, a.ref[keep], p1[hi - n:hi][keep], a.offset)

    def _anchor(self, gray: np.ndarray, labels: np.ndarray, ids: np.ndarray, points: np.ndarray,
                offsets: np.ndarray) -> None:
        """(Re-)anchor tracks ``ids`` at ``points`` with the corners found inside their masks."""
        corners = cv2.goodFeaturesToTrack(gray, CORNERS_PER_FRAME, CORNER_QUALITY, CORNER_SPACING)
        corners = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        h, w = labels.shape
        xi = np.clip(np.round(corners[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(corners[:, 1]).astype(int), 0, h - 1)
        owner = labels[yi, xi]
        order = np.argsort(owner, kind="stable")
        sorted_owner = owner[order]
        for t, p, off in zip(ids.tolist(), points, offsets):
            lo, hi = np.searchsorted(sorted_owner, [t, t + 1])
            c = corners[order[lo:hi]].astype(float)
            self.anchors[t] = _Anchor(np.asarray(p, float), c, c.copy(), np.asarray(off, float))


def _similarity_apply(ref: np.ndarray, cur: np.ndarray, point: np.ndarray) -> np.ndarray | None:
    """``point`` moved by the similarity (rotation, scale, shift) fitted robustly from ``ref`` to ``cur``."""
    if len(ref) < MIN_CORNERS:
        return None
    M, _ = cv2.estimateAffinePartial2D(ref.astype(np.float32), cur.astype(np.float32), method=cv2.LMEDS)
    if M is None or not np.all(np.isfinite(M)):
        return None
    return M[:, :2] @ point + M[:, 2]
