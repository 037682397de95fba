"""An approximate prefilter (off by default): CLIPPER only on each submap's most similar candidates.

Each submap gets a rotation-invariant descriptor, the normalised histogram of its landmarks'
pairwise distances (sorted distances lose the frame, keep the geometry). For every submap
of A only the ``top_k`` submaps of B with the most similar descriptor (largest histogram
intersection) are matched; the other pairs are recorded as filtered. ROMAN skips CLIPPER
the same way with a submap-descriptor similarity threshold. What it costs in recall is
measured by ``benchmarks/search_speed.py`` and the experiments.
"""

from __future__ import annotations

import numpy as np

from vista_core.matching.submaps import Submaps

BINS = 24


def descriptors(points: np.ndarray, submaps: Submaps, bins: int = BINS) -> np.ndarray:
    """(K, bins) normalised histograms of each submap's pairwise landmark distances."""
    top = np.sqrt(2.0) * submaps.window_size * 1.05  # the window's diagonal; farther (tall objects) in the last bin
    edges = np.linspace(0.0, top, bins + 1)
    out = np.zeros((len(submaps), bins))
    for k, m in enumerate(submaps.members):  # per submap (hundreds), vectorised over its pairs
        p = points[m]
        d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))[np.triu_indices(len(m), 1)]
        h = np.histogram(np.minimum(d, top * (1 - 1e-12)), edges)[0].astype(float)
        out[k] = h / max(h.sum(), 1.0)
    return out


def candidate_mask(points_a: np.ndarray, points_b: np.ndarray, sub_a: Submaps, sub_b: Submaps,
                   top_k: int) -> np.ndarray:
    """(len(sub_a), len(sub_b)) bool: the pairs to match, each A submap's ``top_k`` most similar B submaps."""
    da, db = descriptors(points_a, sub_a), descriptors(points_b, sub_b)
    sim = np.minimum(da[:, None, :], db[None, :, :]).sum(-1)  # histogram intersection, 1 = identical
    k = min(max(int(top_k), 1), len(sub_b))
    best = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    mask = np.zeros(sim.shape, bool)
    np.put_along_axis(mask, best, True, axis=1)
    return mask
