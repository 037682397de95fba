"""Object sizes per landmark, from its track's masks and depth (the object-size term's input).

Per detection sqrt(mask area) * depth / f: the side of a square of the mask's area
back-projected at the landmark's depth along the optical axis (odometry pose), with
f = sqrt(fx fy); per landmark the median over its detections.
"""

from __future__ import annotations

import numpy as np

from vista_core.errors import VistaError


def group_median(values: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
    """Median of ``values`` per group id in 0..n-1 (NaN for empty groups), without a Python loop."""
    order = np.lexsort((values, group))
    v, g = values[order], group[order]
    counts = np.bincount(g, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.full(n, np.nan)
    ok = counts > 0
    lo = starts[ok] + (counts[ok] - 1) // 2
    hi = starts[ok] + counts[ok] // 2
    out[ok] = 0.5 * (v[lo] + v[hi])
    return out


MIN_DEPTH = 0.05  # m: detections of a landmark closer than this along the optical axis do not vote


def object_sizes(mu: np.ndarray, track_ids: np.ndarray, tracks, poses: np.ndarray, camera,
                 min_depth: float = MIN_DEPTH) -> np.ndarray:
    """Per landmark (position ``mu``, source track ``track_ids``) its metric size (m), NaN when unknown.

    Detections whose landmark lies closer than ``min_depth`` along the optical axis (camera-to-odometry
    ``poses``) do not vote.
    """
    mu = np.asarray(mu, float).reshape(-1, 3)
    track_ids = np.asarray(track_ids, np.int64)
    pos = np.minimum(np.searchsorted(tracks.track_id, track_ids), max(0, len(tracks) - 1))
    found = tracks.track_id[pos] == track_ids if len(tracks) else np.zeros(len(mu), bool)
    if not np.all(found):
        raise VistaError(f"{int((~found).sum())} landmarks name tracks that are not in the tracks file "
                         f"(e.g. track {int(track_ids[~found][0])})")
    starts, lengths = tracks.offsets[pos], tracks.lengths[pos]
    group = np.repeat(np.arange(len(mu)), lengths)
    rows = np.arange(int(lengths.sum())) + np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
    T = np.asarray(poses, float)[tracks.frame[rows]]
    depth = np.einsum("ni,ni->n", mu[group] - T[:, :3, 3], T[:, :3, 2])  # along the optical axis (camera z)
    size = np.sqrt(tracks.area[rows].astype(float)) * depth / np.sqrt(camera.fx * camera.fy)
    ok = (depth > min_depth) & (size > 0) & np.isfinite(size)
    out = group_median(size[ok], group[ok], len(mu))
    return np.where(out > 0, out, np.nan)


def run_object_sizes(run, min_depth: float = MIN_DEPTH) -> np.ndarray:
    """A run's landmark sizes: stored in its map (format 2), else computed from its tracks and sequence."""
    if run.map.size is not None and min_depth == MIN_DEPTH:
        return run.map.size
    seq = run.sequence()
    return object_sizes(run.map.mu, run.map.track, run.tracks(), seq.poses, seq.camera, min_depth)
