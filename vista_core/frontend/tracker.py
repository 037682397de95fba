"""The auto-segmentation tracker (paper §III-A) with the embedded, weight-free backends.

Frames are processed in groups of g. The first frame of a group is segmented and its
masks become the tracks carried through the group; whenever tracked masks cover less than
θ_a of the image, the frame is segmented again and only new masks lying mostly on
unsegmented area are added; existing tracks are never reassigned. Duplicates across
groups are left to the correspondence search, as in the paper.

The ``flow`` propagator carries every mask at once: dense DIS optical flow from the next
frame back to the current one warps the label image, and each warped mask snaps to the
colour-coherent region of the next frame it matches (that region replaces it), so masks
follow the image instead of drifting with the flow; a mask that matches no region ends its
track. With ``prompt = box`` an object is
carried as its bounding box (moved by the median flow inside it) and becomes the region
filling most of the moved box; with ``prompt = point`` as its centroid (moved by the flow
there) and becomes the region under the moved point.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from vista_core.frontend import classical as seg
from vista_core.params import TrackingParams
from vista_core.frontend.tracks import Tracks, from_detections, mask_centroids

MAX_TRACKS = 65535  # track label images are 16-bit


class FlowPropagator:
    """Masks in frame k -> masks in frame k+1, from optical flow and the next frame's regions.

    The propagator interface the tracker uses (shared with the SAM 2 backend):
    ``start(frame, labels)`` begins a group with the objects of ``labels``; ``add(frame,
    labels)`` hands over the current frame's labels after new objects were added to it;
    ``step(frame, labels)`` returns the objects of ``labels`` (the previous frame's) in
    ``frame``, with the same ids.
    """

    name = "flow"

    def __init__(self, prm: TrackingParams):
        self.prm = prm
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        self._prev_gray: np.ndarray | None = None

    def start(self, frame: seg.Frame, labels: np.ndarray) -> None:
        self._prev_gray = frame.gray

    def add(self, frame: seg.Frame, labels: np.ndarray) -> None:
        self._prev_gray = frame.gray

    def step(self, frame: seg.Frame, labels: np.ndarray) -> np.ndarray:
        if self._prev_gray is None:
            raise RuntimeError("FlowPropagator.step before start")
        strict = frame.strict_regions[1]
        regions_next = seg.grow_back(strict * _area_ok(strict, self.prm, frame.shape), 2)
        flow = self.flow_back(frame.gray, self._prev_gray)
        self._prev_gray = frame.gray
        return self.propagate(labels, flow, regions_next)

    def flow_back(self, gray_next: np.ndarray, gray_prev: np.ndarray) -> np.ndarray:
        """For each pixel of the next frame, where it was in the previous one (H, W, 2)."""
        return self.dis.calc(gray_next, gray_prev, None)

    def _grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if getattr(self, "_grid_shape", None) != (h, w):
            self._grid_shape = (h, w)
            self._grid_xy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return self._grid_xy

    def propagate(self, labels: np.ndarray, flow: np.ndarray, regions_next: np.ndarray) -> np.ndarray:
        h, w = labels.shape
        if self.prm.prompt == "mask":
            gx, gy = self._grid(h, w)
            warped = cv2.remap(labels.astype(np.float32), gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int32)
            return _snap(warped, regions_next, self.prm.snap_min_iou)
        ids, cent, area, _ = mask_centroids(labels, border=0)
        out = np.zeros_like(labels)
        taken = np.zeros(int(regions_next.max()) + 1, bool)
        taken[0] = True
        for k, tid in enumerate(ids):  # per object (hundreds), not per pixel
            if self.prm.prompt == "point":
                x, y = cent[k]
                xi, yi = int(round(x)), int(round(y))
                fx, fy = flow[min(max(yi, 0), h - 1), min(max(xi, 0), w - 1)]
                nx, ny = int(round(x - fx)), int(round(y - fy))
                if not (0 <= nx < w and 0 <= ny < h):
                    continue
                r = regions_next[ny, nx]
            else:
                ys, xs = np.nonzero(labels == tid)
                x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
                fb = flow[y0:y1, x0:x1].reshape(-1, 2)
                dx, dy = -np.median(fb[:, 0]), -np.median(fb[:, 1])
                bx0, bx1 = int(max(0, x0 + dx)), int(min(w, x1 + dx))
                by0, by1 = int(max(0, y0 + dy)), int(min(h, y1 + dy))
                if bx1 <= bx0 or by1 <= by0:
                    continue
                box = regions_next[by0:by1, bx0:bx1].ravel()
                counts = np.bincount(box[box > 0])
                if len(counts) == 0:
                    continue
                r = int(np.argmax(counts))
                full = int((regions_next == r).sum())
                if counts[r] < 0.5 * full:  # the region must lie mostly inside the moved box
                    continue
            if r == 0 or taken[r]:
                continue
            taken[r] = True
            out[regions_next == r] = tid
        return out


def _snap(warped: np.ndarray, regions_next: np.ndarray, min_iou: float) -> np.ndarray:
    """Each warped mask is replaced by the next frame's region it matches best (IoU >= min_iou).

    A mask that matches no region ends its track: carrying the bare warp on lets it drift
    onto neighbours and the floor.
    """
    n_t = int(warped.max()) + 1
    n_r = int(regions_next.max()) + 1
    joint = np.bincount(warped.ravel().astype(np.int64) * n_r + regions_next.ravel(), minlength=n_t * n_r).reshape(n_t, n_r)
    joint[0, :] = 0
    joint[:, 0] = 0
    a_t = np.bincount(warped.ravel(), minlength=n_t)
    a_r = np.bincount(regions_next.ravel(), minlength=n_r)
    best = joint.argmax(1)
    inter = joint[np.arange(n_t), best]
    iou = inter / np.maximum(a_t + a_r[best] - inter, 1)
    # a region goes to the one track that matches it best
    claim = np.zeros(n_r, np.int64)
    score = np.zeros(n_r)
    for t in np.flatnonzero(iou >= min_iou):  # tracks present in this frame only
        r = best[t]
        if iou[t] > score[r]:
            score[r], claim[r] = iou[t], t
    return claim[regions_next].astype(np.int32)


def make_segmenter(prm: TrackingParams):
    """The segmenter named by ``prm.segmenter``."""
    if prm.segmenter == "classical":
        return seg.ClassicalSegmenter(prm)
    if prm.segmenter == "sam":
        from vista_core.frontend.sam import SamSegmenter
        return SamSegmenter(prm.sam_encoder, prm.sam_decoder, prm)
    raise ValueError(f"unknown segmenter {prm.segmenter!r}")


def make_propagator(prm: TrackingParams):
    """The propagator named by ``prm.propagator``."""
    if prm.propagator == "flow":
        return FlowPropagator(prm)
    if prm.propagator == "sam2":
        from vista_core.frontend.sam2 import Sam2Propagator
        return Sam2Propagator(prm.sam2_models, prm)
    raise ValueError(f"unknown propagator {prm.propagator!r}")


class Tracker:
    """Runs the paper's procedure over a sequence; yields per-frame track label images."""

    def __init__(self, prm: TrackingParams, segmenter=None, propagator=None):
        self.prm = prm
        self.segmenter = segmenter if segmenter is not None else make_segmenter(prm)
        self.propagator = propagator if propagator is not None else make_propagator(prm)
        self.timing = {"segmentation_s": 0.0, "propagation_s": 0.0, "frames": 0}

    def _segment(self, frame: seg.Frame) -> seg.Segmentation:
        t0 = time.perf_counter()
        s = self.segmenter.segment(frame)
        self.timing["segmentation_s"] += time.perf_counter() - t0
        return s

    def run(self, frames):
        """``frames``: an iterable of RGB images. Yields (index, track label image) per frame."""
        prm = self.prm
        next_id = 1
        labels = None
        for k, rgb in enumerate(frames):
            frame = seg.Frame(rgb)
            if k % prm.group_size == 0 or labels is None:
                s = self._segment(frame)
                labels = np.where(s.labels > 0, s.labels + next_id - 1, 0).astype(np.int32)
                next_id += s.count
                self.propagator.start(frame, labels)
            else:
                t0 = time.perf_counter()
                labels = self.propagator.step(frame, labels)
                labels = _drop_collapsed(labels, prm.min_track_area)
                self.timing["propagation_s"] += time.perf_counter() - t0
                if (labels > 0).mean() < prm.area_threshold:
                    s = self._segment(frame)
                    labels, added = _add_new(labels, s, next_id, prm.new_mask_max_overlap)
                    if added > next_id:
                        t0 = time.perf_counter()
                        self.propagator.add(frame, labels)
                        self.timing["propagation_s"] += time.perf_counter() - t0
                    next_id = added
            if next_id > MAX_TRACKS:
                raise ValueError(f"more than {MAX_TRACKS} tracks: use a larger group size")
            self.timing["frames"] += 1
            yield k, labels


def _area_ok(regions_: np.ndarray, prm: TrackingParams, shape) -> np.ndarray:
    area = np.bincount(regions_.ravel())
    ok = (area >= prm.min_mask_area) & (area <= prm.max_mask_area_fraction * shape[0] * shape[1])
    ok[0] = False
    return ok[regions_].astype(regions_.dtype)


def _drop_collapsed(labels: np.ndarray, min_area: int) -> np.ndarray:
    area = np.bincount(labels.ravel())
    small = area < min_area
    small[0] = False
    return np.where(small[labels], 0, labels) if small.any() else labels


def _add_new(labels: np.ndarray, s: seg.Segmentation, next_id: int, max_overlap: float):
    """Add the segmentation's masks that lie mostly on unsegmented area (the spatial filter)."""
    if s.count == 0:
        return labels, next_id
    tracked = labels > 0
    overlap = np.bincount(s.labels[tracked], minlength=s.count + 1)
    frac = overlap / np.maximum(s.areas, 1)
    new = np.flatnonzero(frac <= max_overlap)
    new = new[new > 0]
    lut = np.zeros(s.count + 1, np.int32)
    lut[new] = np.arange(next_id, next_id + len(new))
    add = lut[s.labels]
    out = np.where(tracked, labels, add)
    return out, next_id + len(new)


def track_sequence(sequence, prm: TrackingParams, masks_dir=None, progress: bool = False) -> tuple[Tracks, dict]:
    """Track a sequence with the backends ``prm`` names; optionally write per-frame label PNGs."""
    t0 = time.perf_counter()
    tracker = Tracker(prm)
    frames = (sequence.image(i) for i in range(len(sequence)))
    it = tracker.run(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, total=len(sequence), desc="tracking", unit="frame", leave=False)
    cols: list[list[np.ndarray]] = [[], [], [], []]
    for k, labels in it:
        ids, c, area, edge = mask_centroids(labels)
        keep = ~edge & (area >= prm.min_track_area)
        cols[0].append(ids[keep])
        cols[1].append(np.full(int(keep.sum()), k))
        cols[2].append(c[keep])
        cols[3].append(area[keep])
        if masks_dir is not None:
            cv2.imwrite(str(masks_dir / f"{k:06d}.png"), labels.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    meta = {"tracker": "classical", "segmenter": prm.segmenter, "propagator": prm.propagator, "frames": len(sequence), "width": sequence.camera.width,
            "height": sequence.camera.height, "prompt": prm.prompt}
    tracks = from_detections(np.concatenate(cols[0]), np.concatenate(cols[1]), np.concatenate(cols[2]).reshape(-1, 2),
                             np.concatenate(cols[3]), None, meta)
    timing = dict(tracker.timing)
    timing["total_s"] = time.perf_counter() - t0
    return tracks, timing
