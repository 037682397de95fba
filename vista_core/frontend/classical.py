"""Segment-everything without model weights: grid prompts over colour-coherent regions.

In the spirit of SAM's automatic mask generator: a regular grid of point prompts; each
prompt grows the region of coherent colour around it (all pixels reachable without
crossing a colour edge, i.e. the connected component of low-gradient pixels that holds
it); prompts landing in the same region yield one mask (de-duplication); masks outside
the area limits are dropped; a stability score (IoU of the region grown at a stricter and
a looser edge threshold) rejects regions that leak. Regions are then grown back over their
boundary ring, which the edge detector took from them.
"""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np

from vista_core.frontend.frames import Frame, Segmentation
from vista_core.params import ClassicalParams, TrackingParams, VistaParams


def frame_edges(frame: Frame, prm: ClassicalParams) -> np.ndarray:
    """The frame's edge strength (computed once per frame and smoothing)."""
    return frame.derived(("edges", prm.smoothing_sigma), lambda: edge_strength(frame.rgb, prm.smoothing_sigma))


def frame_regions(frame: Frame, prm: ClassicalParams) -> tuple[int, np.ndarray]:
    """The frame's regions at the strict edge threshold (computed once per frame and setting)."""
    return frame.derived(("regions", prm.smoothing_sigma, prm.edge_threshold),
                         lambda: regions(frame_edges(frame, prm), prm.edge_threshold))


class ClassicalSegmenter:
    """The embedded segment-everything backend (no weights)."""

    name: ClassVar[str] = "classical"
    Params: ClassVar[type] = ClassicalParams

    def __init__(self, prm: TrackingParams, regions_prm: ClassicalParams = ClassicalParams()):
        self.prm = prm
        self.regions_prm = regions_prm

    @classmethod
    def from_params(cls, params: VistaParams) -> "ClassicalSegmenter":
        return cls(params.tracking, params.backend("classical"))

    def segment(self, frame: Frame) -> Segmentation:
        return segment(frame.rgb, self.prm, frame_edges(frame, self.regions_prm), frame_regions(frame, self.regions_prm),
                       self.regions_prm)


def edge_strength(rgb: np.ndarray, smoothing_sigma: float = ClassicalParams.smoothing_sigma) -> np.ndarray:
    """Largest Lab gradient magnitude over the channels, after Gaussian smoothing."""
    sm = cv2.GaussianBlur(rgb, (0, 0), smoothing_sigma) if smoothing_sigma > 0 else rgb
    lab = cv2.cvtColor(sm, cv2.COLOR_RGB2LAB).astype(np.float32)
    g = np.zeros(rgb.shape[:2], np.float32)
    for c in range(3):
        gx = cv2.Sobel(lab[..., c], cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(lab[..., c], cv2.CV_32F, 0, 1, ksize=3)
        np.maximum(g, cv2.magnitude(gx, gy), out=g)
    return g


def regions(edges: np.ndarray, threshold: float = ClassicalParams.edge_threshold) -> tuple[int, np.ndarray]:
    """Connected components of pixels below the edge threshold (0 = edge pixels)."""
    return cv2.connectedComponents((edges < threshold).astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)


def grid_prompts(width: int, height: int, per_side: int) -> np.ndarray:
    """(per_side², 2) pixel coordinates of a regular grid, as SAM's automatic generator lays them."""
    xs = (np.arange(per_side) + 0.5) * width / per_side
    ys = (np.arange(per_side) + 0.5) * height / per_side
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], 1).astype(int)


def grow_back(labels: np.ndarray, px: int = 2) -> np.ndarray:
    """Give unlabelled pixels within ``px`` of a mask to that mask (the edge ring)."""
    if px <= 0:
        return labels
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    grown = cv2.dilate(labels.astype(np.float32), k).astype(np.int32)
    return np.where(labels > 0, labels, grown)


def segment(rgb: np.ndarray, prm: TrackingParams, edges: np.ndarray | None = None,
            strict: tuple[int, np.ndarray] | None = None, regions_prm: ClassicalParams = ClassicalParams()
            ) -> Segmentation:
    """Masks of distinct objects in an RGB image, as one label image.

    ``edges`` and ``strict`` (= ``regions(edges)``) may be passed when already computed.
    """
    h, w = rgb.shape[:2]
    edges = edge_strength(rgb, regions_prm.smoothing_sigma) if edges is None else edges
    n, comp = regions(edges, regions_prm.edge_threshold) if strict is None else strict
    n2, loose = regions(edges, regions_prm.edge_threshold * regions_prm.stability_spread)
    pts = grid_prompts(w, h, prm.grid_points)
    hit = np.unique(comp[pts[:, 1], pts[:, 0]])
    hit = hit[hit > 0]
    area = np.bincount(comp.ravel(), minlength=n)
    ok = hit[(area[hit] >= prm.min_mask_area) & (area[hit] <= prm.max_mask_area_fraction * h * w)]
    if len(ok) == 0:
        return Segmentation(np.zeros((h, w), np.int32), np.zeros(1), np.zeros(1, np.int64))
    # stability: IoU between the strict region and the looser region containing it
    sel = np.zeros(n, bool)
    sel[ok] = True
    flat_c, flat_l = comp.ravel(), loose.ravel()
    m = sel[flat_c]
    joint = np.bincount(flat_c[m].astype(np.int64) * n2 + flat_l[m], minlength=0)
    pair = np.flatnonzero(joint)
    c_of, l_of = pair // n2, pair % n2
    inter = np.zeros(n)
    partner = np.zeros(n, np.int64)
    order = np.argsort(joint[pair])  # the largest overlap wins
    inter[c_of[order]] = joint[pair][order]
    partner[c_of[order]] = l_of[order]
    loose_area = np.bincount(flat_l, minlength=n2)
    stab = inter[ok] / (area[ok] + loose_area[partner[ok]] - inter[ok])
    stab[partner[ok] == 0] = 0.0
    keep = ok[stab >= prm.stability_threshold]
    lut = np.zeros(n, np.int32)
    lut[keep] = np.arange(1, len(keep) + 1)
    labels = grow_back(lut[comp])
    scores = np.concatenate([[0.0], stab[stab >= prm.stability_threshold]])
    areas = np.bincount(labels.ravel(), minlength=len(keep) + 1)
    return Segmentation(labels, scores, areas)
