"""What the inspector draws, as plain arrays: colours, overlays, wireframes, line segments.

Pure functions, testable without a server or a browser.
"""

from __future__ import annotations

import cv2
import numpy as np

MAP_COLORS = {"a": (255, 140, 30), "b": (40, 150, 255)}
CORRECT = (40, 200, 80)
WRONG = (230, 40, 40)
UNKNOWN = (250, 220, 40)
HIGHLIGHT = (255, 0, 200)
SUPPORT = (0, 190, 170)  # the windows of the pairs behind the localisation

# the 12 edges of a box, as corner index pairs (corners: bit 0 = x, bit 1 = y, bit 2 = z)
_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


def track_colors(ids: np.ndarray) -> np.ndarray:
    """A distinct, stable RGB colour per track id ((N, 3) uint8): golden-ratio hues."""
    ids = np.asarray(ids, np.int64).ravel()
    h = (ids * 0.6180339887) % 1.0 * 6.0
    sat, val = 0.78, 1.0
    # HSV to RGB per element (OpenCV's converter rounds differently with the array length)
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None]) % 6.0
    rgb = val - val * sat * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255 * rgb).astype(np.uint8)


def mask_overlay(rgb: np.ndarray, labels: np.ndarray, alpha: float = 0.45, selected: int | None = None,
                 path: np.ndarray | None = None, min_label_area: int = 60) -> np.ndarray:
    """The frame with each track's mask tinted in its colour and labelled with its id.

    ``selected`` gets a white outline; ``path`` ((K, 2) pixel centroids) is drawn as its trail.
    """
    out = rgb.copy()
    labels = np.asarray(labels)
    ids = np.unique(labels)
    ids = ids[ids > 0]
    if len(ids):
        lut = np.zeros((int(ids.max()) + 1, 3), np.uint8)
        lut[ids] = track_colors(ids)
        tint = lut[labels]
        on = labels > 0
        out[on] = (rgb[on] * (1 - alpha) + tint[on] * alpha).astype(np.uint8)
        # ids at mask centroids, large masks only (small ones would be all text)
        flat = labels.ravel()
        area = np.bincount(flat, minlength=len(lut))
        ys, xs = np.indices(labels.shape)
        cx = np.bincount(flat, xs.ravel(), minlength=len(lut)) / np.maximum(area, 1)
        cy = np.bincount(flat, ys.ravel(), minlength=len(lut)) / np.maximum(area, 1)
        for t in ids[area[ids] >= min_label_area]:  # per track (tens to hundreds)
            cv2.putText(out, str(int(t)), (int(cx[t]) - 6, int(cy[t]) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
    if selected is not None and selected in set(ids.tolist()):
        contours, _ = cv2.findContours((labels == selected).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, (255, 255, 255), 2)
    if path is not None and len(path) >= 2:
        cv2.polylines(out, [np.round(path).astype(np.int32).reshape(-1, 1, 2)], False, HIGHLIGHT, 2, cv2.LINE_AA)
    return out


def window_boxes(centers: np.ndarray, size: float, z_range: tuple[float, float]) -> np.ndarray:
    """Wireframes of the w x w submap windows as line segments ((12 K, 2, 3))."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    if len(centers) == 0:
        return np.zeros((0, 2, 3))
    h = size / 2
    bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    lo = np.concatenate([centers - h, np.full((len(centers), 1), z_range[0])], 1)
    hi = np.concatenate([centers + h, np.full((len(centers), 1), z_range[1])], 1)
    corners = lo[:, None, :] + bits[None] * (hi - lo)[:, None, :]          # (K, 8, 3)
    return corners[:, _BOX_EDGES].reshape(-1, 2, 3)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]


def correspondence_segments(points_a: np.ndarray, points_b: np.ndarray, T_place_b: np.ndarray) -> np.ndarray:
    """Lines from each matched landmark of A to its partner of B drawn where B is placed ((N, 2, 3))."""
    a = np.asarray(points_a, float).reshape(-1, 3)
    b = transform_points(T_place_b, np.asarray(points_b, float).reshape(-1, 3))
    return np.stack([a, b], 1)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive points joined: ((N-1, 2, 3))."""
    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3))
    return np.stack([p[:-1], p[1:]], 1)


def beside_transform(points_a: np.ndarray, points_b: np.ndarray, gap: float = 2.0) -> np.ndarray:
    """A translation that puts map B next to map A (along +x), with ``gap`` metres between them."""
    T = np.eye(4)
    if len(points_a) == 0 or len(points_b) == 0:
        return T
    T[0, 3] = points_a[:, 0].max() - points_b[:, 0].min() + gap
    T[1, 3] = np.median(points_a[:, 1]) - np.median(points_b[:, 1])
    return T


def subsample(n: int, most: int) -> np.ndarray:
    """At most ``most`` evenly spread indices of range(n)."""
    if n <= 0:
        return np.zeros(0, np.int64)
    return np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(np.int64))


def pose_wxyz_position(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser's (wxyz, position) of 4x4 poses ((..., 4), (..., 3))."""
    from vista_core.data.geometry import matrix_to_quat
    q = matrix_to_quat(np.asarray(T)[..., :3, :3])
    return q[..., [3, 0, 1, 2]], np.asarray(T)[..., :3, 3]
