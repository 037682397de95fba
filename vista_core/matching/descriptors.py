"""Descriptor-proposed associations (issue 20): each landmark's top k in the other submap, before CLIPPER.

The descriptor of a landmark (``map_descriptors``, once per map) is the square root of a soft
2-D histogram of its neighbours: those within r horizontally, binned by horizontal distance over [0, r] and by
height offset (z_neighbour - z_landmark, clamped to [-r, r]). The maps are in gravity-aligned
odometry frames (z up, as θ_RP pruning assumes), so both coordinates are invariant to a yaw
and a translation between the maps; nothing else about the frame enters.

Why this descriptor:

- Counts, not shares. The histogram is not normalised: a neighbour the other map lacks (or an
  extra object) changes only the bins it falls in and leaves every other bin as it was. A
  normalised histogram would move all of them.
- Square roots of the counts (Hellinger-style, the variance-stabilising transform of counts):
  a missing neighbour moves a bin holding c neighbours by about 1 / (2 sqrt c), so a dense
  neighbourhood that lost a fifth of its objects stays close to itself. On a seeded random
  room with 20 % of the neighbours dropped, a landmark's nearest descriptor was its own for
  63 % of landmarks with raw counts and 87 % with square roots (r = 1 m, 4 x 3 bins; 99 % with
  6 x 3 bins, the default).
- Soft bins. Each neighbour's unit weight is split linearly between the two nearest bin
  centres of each axis (at most 4 bins). Radial centres are at 0, r/B_r, ..., r - r/B_r, and
  the weight past the last centre fades to 0 at r, so the descriptor is a continuous function
  of the positions: a landmark that moves by a few centimetres, or across the radius, changes
  it by a few centimetres' worth, never a whole count.
- Height offsets, not heights. A landmark's height above a local ground reference (its lowest
  neighbour, a percentile) moves when that one neighbour is missing; the histogram of height
  offsets to every neighbour holds the same information (where the landmark sits in its
  neighbourhood's vertical spread) and loses one count per missing neighbour.
- The neighbour count is the histogram's sum, so the L1 distance compares it too.
- Object size, where the map has it: λ_s |log(size_a / size_b)| added to the distance
  (``size_weight``; 0 where either size is unknown). On the demo maps the size ratio of true
  partners is far closer to 1 than that of random landmarks (median |log ratio| 0.22 against
  0.34), and it raised the share of true correspondences among the proposals at every k.

A submap pair's associations (``proposals``) are then the associations (i, j) with j among
i's k nearest landmarks of the other submap by descriptor distance, or i among j's (either
one, or both with ``mutual``), optionally only those whose distance is at most ρ times the
landmark's (k+1)-th (a ratio test). They are returned as the all-to-all node numbers
i n_b + j in increasing order, so the consistency graph on them is the all-to-all graph
restricted to them (``engine.match_points``, ``clipper_jit.candidates_among``).
"""

from __future__ import annotations

import numpy as np

from vista_core.params import AssociationParams

# rows of the neighbour search at a time: (CHUNK, N) distance blocks stay small
CHUNK = 512


def descriptor_settings(prm: AssociationParams) -> tuple[float, int, int]:
    """The fields a map's descriptors depend on (r, B_r, B_z): a cache key for them."""
    return prm.radius, prm.radial_bins, prm.height_bins


def descriptor_length(prm: AssociationParams) -> int:
    """Entries of one landmark's histogram: B_r x B_z."""
    return prm.radial_bins * prm.height_bins


def _tent(t: np.ndarray, bins: int, fade: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linear interpolation of positions ``t`` (in bin units, centre k at t = k) onto ``bins`` centres: two
    (bin, weight) pairs per position. Below 0 everything goes to bin 0; past the last centre the weight of
    the bin beyond is dropped (``fade``) or the position is clamped onto the last centre."""
    t = np.maximum(t, 0.0) if fade else np.clip(t, 0.0, bins - 1.0)
    lo = np.floor(t)
    frac = t - lo
    lo = lo.astype(np.int64)
    hi = lo + 1
    w_lo, w_hi = 1.0 - frac, frac
    w_lo = np.where(lo < bins, w_lo, 0.0)
    w_hi = np.where(hi < bins, w_hi, 0.0)
    return np.minimum(lo, bins - 1), w_lo, np.minimum(hi, bins - 1), w_hi


def map_descriptors(points: np.ndarray, prm: AssociationParams) -> np.ndarray:
    """(N, B_r B_z) descriptors of a map's landmarks ``points`` (N, 3), z up: square roots of the soft counts of
    their neighbours by horizontal distance and height offset (see the module docstring)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    n = len(pts)
    br, bz, r = prm.radial_bins, prm.height_bins, prm.radius
    out = np.zeros(n * br * bz)
    xy, z = pts[:, :2], pts[:, 2]
    for lo in range(0, n, CHUNK):  # blocks of rows, vectorised over every landmark
        rows = np.arange(lo, min(lo + CHUNK, n))
        block = np.zeros(len(rows) * br * bz)
        d = xy[rows, None, :] - xy[None, :, :]
        horiz = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
        near = horiz < r
        near[np.arange(len(rows)), rows] = False
        i, j = np.nonzero(near)
        rho = horiz[i, j]
        dz = z[j] - z[rows[i]]
        ri = _tent(rho / (r / br), br, fade=True)
        zi = _tent((np.clip(dz, -r, r) + r) / (2 * r) * (bz - 1), bz, fade=False)  # B_z = 1: all in one bin
        base = i * (br * bz)
        for rb, rw in ((ri[0], ri[1]), (ri[2], ri[3])):
            for zb, zw in ((zi[0], zi[1]), (zi[2], zi[3])):
                block += np.bincount(base + rb * bz + zb, rw * zw, minlength=len(block))
        out[lo * br * bz:(lo + len(rows)) * br * bz] = block
    return np.sqrt(out.reshape(n, br * bz))


def descriptor_distances(desc_a: np.ndarray, desc_b: np.ndarray, prm: AssociationParams,
                         sizes_a: np.ndarray | None = None, sizes_b: np.ndarray | None = None) -> np.ndarray:
    """(n_a, n_b) distances: L1 between histograms, plus λ_s |log(size ratio)| where both sizes are known."""
    dist = np.abs(desc_a[:, None, :] - desc_b[None, :, :]).sum(-1)
    if prm.size_weight > 0 and sizes_a is not None and sizes_b is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            la, lb = np.log(np.asarray(sizes_a, float)), np.log(np.asarray(sizes_b, float))
            term = np.abs(la[:, None] - lb[None, :])
        dist = dist + prm.size_weight * np.where(np.isfinite(term), term, 0.0)
    return dist


def _row_choice(dist: np.ndarray, k: int, ratio: float) -> np.ndarray:
    """(n, m) bool: per row its k smallest entries (ties: the earlier column), those above ratio times the
    row's (k+1)-th smallest dropped."""
    n, m = dist.shape
    keep = np.zeros((n, m), bool)
    if n == 0 or m == 0:
        return keep
    order = np.argsort(dist, axis=1, kind="stable")
    k = min(k, m)
    np.put_along_axis(keep, order[:, :k], True, axis=1)
    if ratio < 1.0 and k < m:
        limit = ratio * np.take_along_axis(dist, order[:, k:k + 1], axis=1)
        keep &= dist <= limit
    return keep


def proposals(dist: np.ndarray, prm: AssociationParams) -> np.ndarray:
    """The proposed associations of a submap pair from its (n_a, n_b) descriptor distances: all-to-all node
    numbers i n_b + j (int64, increasing). Every association when top_k = 0."""
    n_a, n_b = dist.shape
    if not prm.proposes:
        return np.arange(n_a * n_b, dtype=np.int64)
    from_a = _row_choice(dist, prm.top_k, prm.ratio)
    from_b = _row_choice(dist.T, prm.top_k, prm.ratio).T
    keep = (from_a & from_b) if prm.mutual == "on" else (from_a | from_b)
    return np.flatnonzero(keep).astype(np.int64)
