"""What the inspector draws, as plain arrays: colours, overlays, wireframes, line segments, and the
selected pair's geometry (its associations and windows, and the same windows after a rebuild).

Pure functions, testable without a server or a browser.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, NamedTuple

import cv2
import numpy as np

if TYPE_CHECKING:
    from vista_core.matching.submaps import Submaps
    from vista_core.params import VistaParams
    from vista_viewer.state import Snapshot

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


def viser_segments(segs: np.ndarray) -> np.ndarray:
    """Line segments as viser takes them ((N, 2, 3) float32); viser wants at least one, so an empty set
    becomes one degenerate segment at the origin."""
    segs = np.asarray(segs, np.float32).reshape(-1, 2, 3)
    return segs if len(segs) else np.zeros((1, 2, 3), np.float32)


def segment_colors(colors: np.ndarray | tuple[int, int, int], n: int) -> np.ndarray:
    """Per-vertex colours of ``n`` segments ((n, 2, 3) uint8) from one colour or one per segment ((n, 3)).

    viser 1.1.1's client only honours per-vertex colours on a line node that was created with them
    (a node made with one colour keeps a shader without vertex colours and draws later ones grey),
    so every line node whose colours change is created and updated with this shape."""
    c = np.asarray(colors, np.uint8)
    c = np.broadcast_to(c.reshape(-1, 3), (n, 3)) if c.size == 3 else c.reshape(n, 3)
    return np.repeat(c[:, None, :], 2, axis=1)


# ----------------------------------------------------------------------------- the selected pair

class PairGeometry(NamedTuple):
    """The selected pair's associated landmarks (indices into A's and B's maps) and the windows they come from."""

    landmarks_a: np.ndarray
    landmarks_b: np.ndarray
    submaps_a: "Submaps"
    submaps_b: "Submaps"
    T_ab: np.ndarray | None     # the pair's transform (None below MIN_TRANSFORM_SIZE associations)


def pair_geometry(snap: "Snapshot", pair: tuple[int, int] | None,
                  submaps_for: "Callable[[VistaParams], tuple[Submaps, Submaps]]") -> PairGeometry | None:
    """Pair (i, j) of ``snap``: its associations and windows, or None when the snapshot has no such pair.

    While a search runs, the freshly re-matched selection (``snap.selected``) is used, with the
    windows of the snapshot's own thresholds (``submaps_for(params)``); otherwise the result's pair.
    """
    from vista_core.matching.pairs import MIN_TRANSFORM_SIZE
    if pair is None:
        return None
    i, j = pair
    if snap.selected is not None and snap.selected[:2] == pair and (snap.partial or snap.result is None):
        sa, sb = submaps_for(snap.params)
        pr = snap.selected[2]
        if i >= len(sa) or j >= len(sb):
            return None
        T = pr.T_ab if pr.size >= MIN_TRANSFORM_SIZE else None
        return PairGeometry(sa.members[i][pr.assoc[:, 0]], sb.members[j][pr.assoc[:, 1]], sa, sb, T)
    if snap.result is None:
        return None
    p = snap.result.pairs
    k = p.index(i, j)
    if k is None:
        return None
    la, lb = p.associations(k)
    T = p.T_ab[k] if p.size[k] >= MIN_TRANSFORM_SIZE else None
    return PairGeometry(la, lb, snap.result.submaps_a, snap.result.submaps_b, T)


def same_window(old: "Submaps", new: "Submaps", k: int) -> int | None:
    """The window of ``new`` with exactly the landmarks of window ``k`` of ``old``, or None."""
    if k >= len(old):
        return None
    members = np.asarray(old.members[k])
    if k < len(new) and np.array_equal(new.members[k], members):
        return k
    for n, m in enumerate(new.members):
        if len(m) == len(members) and np.array_equal(m, members):
            return n
    return None


def carried_pair(old: "tuple[Submaps, Submaps]", new: "tuple[Submaps, Submaps]",
                 pair: tuple[int, int]) -> tuple[int, int] | None:
    """Pair (i, j) of the old windows in the new ones, by their members; None when either window is gone."""
    i, j = same_window(old[0], new[0], pair[0]), same_window(old[1], new[1], pair[1])
    return None if i is None or j is None else (i, j)
