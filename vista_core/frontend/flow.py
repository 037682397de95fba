"""The ``flow`` propagator: masks carried by dense optical flow and snapped to the next frame's regions.

Dense DIS optical flow from the next frame back to the current one warps the label image,
and each warped mask snaps to the colour-coherent region of the next frame it matches (that
region replaces it), so masks follow the image instead of drifting with the flow; a mask
that matches no region ends its track. With ``prompt = box`` an object is carried as its
bounding box (moved by the median flow inside it) and becomes the region filling most of
the moved box; with ``prompt = point`` as its centroid (moved by the flow there) and
becomes the region under the moved point. The regions are the classical segmenter's
(``classical`` section).
"""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np

from vista_core.frontend import classical
from vista_core.frontend.frames import Frame
from vista_core.frontend.stills import warp_gray, warp_labels
from vista_core.frontend.tracks import mask_centroids
from vista_core.params import FlowParams, TrackingParams, VistaParams


class FlowPropagator:
    """Masks in frame k -> masks in frame k+1, from optical flow and the next frame's regions."""

    name: ClassVar[str] = "flow"
    Params: ClassVar[type] = FlowParams

    def __init__(self, prm: TrackingParams, flow_prm: FlowParams = FlowParams(),
                 regions_prm: classical.ClassicalParams = classical.ClassicalParams()):
        self.prm = prm
        self.flow_prm = flow_prm
        self.regions_prm = regions_prm
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        self._prev_gray: np.ndarray | None = None

    @classmethod
    def from_params(cls, params: VistaParams) -> "FlowPropagator":
        return cls(params.tracking, params.backend("flow"), params.backend("classical"))

    def start(self, frame: Frame, labels: np.ndarray) -> None:
        self._prev_gray = frame.gray

    def add(self, frame: Frame, labels: np.ndarray) -> None:
        self._prev_gray = frame.gray

    def step(self, frame: Frame, labels: np.ndarray) -> np.ndarray:
        if self._prev_gray is None:
            raise RuntimeError("FlowPropagator.step before start")
        strict = classical.frame_regions(frame, self.regions_prm)[1]
        regions_next = classical.grow_back(strict * _area_ok(strict, self.prm, frame.shape), 2)
        flow = self.flow_back(frame.gray, self._prev_gray)
        self._prev_gray = frame.gray
        return self.propagate(labels, flow, regions_next)

    def step_warped(self, frame: Frame, labels: np.ndarray, H: np.ndarray) -> np.ndarray:
        """``step`` after moving the previous frame and its masks by homography ``H`` (previous -> next pixels)."""
        if self._prev_gray is None:
            raise RuntimeError("FlowPropagator.step_warped before start")
        strict = classical.frame_regions(frame, self.regions_prm)[1]
        regions_next = classical.grow_back(strict * _area_ok(strict, self.prm, frame.shape), 2)
        prev_warped = warp_gray(self._prev_gray, H)
        flow = self.flow_back(frame.gray, prev_warped)
        self._prev_gray = frame.gray
        h, w = labels.shape
        gx, gy = self._grid(h, w)
        moved = cv2.remap(warp_labels(labels, H).astype(np.float32), gx + flow[..., 0], gy + flow[..., 1],
                          cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int32)
        return snap_union(moved, regions_next, self.flow_prm.snap_min_iou)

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
            return _snap(warped, regions_next, self.flow_prm.snap_min_iou)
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


def snap_union(warped: np.ndarray, regions_next: np.ndarray, min_iou: float) -> np.ndarray:
    """Each warped mask becomes the union of the next frame's regions lying mostly (over half) inside it, kept
    when that union overlaps the warped mask (where the next frame has regions) by ``min_iou`` (IoU): for
    frames far apart, where a mask spans many of the next frame's regions rather than one."""
    n_t = int(warped.max()) + 1
    n_r = int(regions_next.max()) + 1
    joint = np.bincount(warped.ravel().astype(np.int64) * n_r + regions_next.ravel(),
                        minlength=n_t * n_r).reshape(n_t, n_r)
    joint[0, :] = 0
    a_r = np.bincount(regions_next.ravel(), minlength=n_r)
    owner = joint.argmax(0)
    inside = joint[owner, np.arange(n_r)]
    owner = np.where((inside * 2 > a_r) & (np.arange(n_r) > 0), owner, 0)
    union = np.bincount(owner, weights=a_r, minlength=n_t)
    inter = np.bincount(owner, weights=inside * (owner > 0), minlength=n_t)
    a_t = joint[:, 1:].sum(1)  # the warped mask on the next frame's regions (edges and unsegmented area aside)
    iou = inter / np.maximum(a_t + union - inter, 1)
    keep = iou >= min_iou
    keep[0] = False
    lut = np.where(keep, np.arange(n_t), 0)
    return lut[owner][regions_next].astype(np.int32)


def _area_ok(regions_: np.ndarray, prm: TrackingParams, shape) -> np.ndarray:
    area = np.bincount(regions_.ravel())
    ok = (area >= prm.min_mask_area) & (area <= prm.max_mask_area_fraction * shape[0] * shape[1])
    ok[0] = False
    return ok[regions_].astype(regions_.dtype)
