"""Anchored detections follow one surface point while the mask changes shape."""

import cv2
import numpy as np

from vista_core.frontend.anchors import Anchors
from vista_core.frontend.tracks import mask_centroids
from vista_core.params import VistaParams, preset


def texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def box_labels(shape, x0, y0, x1, y1, tid=7) -> np.ndarray:
    lab = np.zeros(shape, np.int32)
    lab[int(round(y0)):int(round(y1)), int(round(x0)):int(round(x1))] = tid
    return lab


def test_anchored_point_follows_the_surface_while_the_mask_grows():
    base = texture()
    anchors = Anchors()
    first = None
    for k in range(12):
        dx, dy = 2.0 * k, 1.0 * k                    # the surface moves by (2, 1) px per frame
        gray = shifted(base, dx, dy)
        # the mask moves with the surface, and its right edge grows 3 px per frame: its centroid slides
        lab = box_labels(gray.shape, 100 + dx, 80 + dy, 160 + dx + 3 * k, 140 + dy)
        ids, c, _, _ = mask_centroids(lab, border=0)
        uv = anchors.update(gray, lab, ids, c)
        if first is None:
            first = uv[0].copy()
        expected = first + np.array([dx, dy])
        assert np.linalg.norm(uv[0] - expected) < 0.5, (k, uv[0], expected)
    # the centroid itself slid 1.5 px per frame beyond the surface
    assert np.linalg.norm(c[0] - expected) > 10.0


def test_a_track_without_corners_keeps_its_offset_from_the_centroid():
    base = texture(seed=1)
    anchors = Anchors()
    lab = box_labels(base.shape, 100, 80, 160, 140)
    ids, c, _, _ = mask_centroids(lab, border=0)
    anchors.update(base, lab, ids, c)
    gray = shifted(base, 4.0, 0.0)
    lab = box_labels(base.shape, 104, 80, 176, 140)    # grew 12 px to the right while moving 4
    ids, c1, _, _ = mask_centroids(lab, border=0)
    uv1 = anchors.update(gray, lab, ids, c1)
    offset = uv1[0] - c1[0]
    flat = np.full_like(base, 128)                       # texture gone: no corner survives
    lab2 = box_labels(base.shape, 110, 80, 182, 140)
    ids, c2, _, _ = mask_centroids(lab2, border=0)
    uv2 = anchors.update(flat, lab2, ids, c2)
    assert np.allclose(uv2[0], c2[0] + offset, atol=1e-6)


def test_tracks_that_leave_are_forgotten_and_new_ones_start_at_their_centroid():
    base = texture(seed=2)
    anchors = Anchors()
    lab = box_labels(base.shape, 20, 20, 60, 60, tid=3) + box_labels(base.shape, 200, 100, 260, 160, tid=4)
    ids, c, _, _ = mask_centroids(lab, border=0)
    uv = anchors.update(base, lab, ids, c)
    assert np.allclose(uv, c)
    lab = box_labels(base.shape, 200, 100, 260, 160, tid=4) + box_labels(base.shape, 20, 150, 80, 200, tid=5)
    ids, c, _, _ = mask_centroids(lab, border=0)
    uv = anchors.update(base, lab, ids, c)
    assert set(anchors.anchors) == {4, 5}
    assert np.allclose(uv[list(ids).index(5)], c[list(ids).index(5)])


def test_detection_point_defaults_and_presets():
    assert VistaParams().tracking.detection_point == "centroid"     # the paper's detection
    assert preset("desk").tracking.detection_point == "anchored"
    assert preset("field").tracking.detection_point == "centroid"
