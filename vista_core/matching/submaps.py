"""Geometric submaps (paper §III-B): a Mahalanobis inlier filter, then sliding w x w windows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vista_core.errors import VistaError
from vista_core.params import SubmapParams

# more window centres than this cannot be meant (and their grid alone would exhaust memory)
MAX_WINDOWS = 1_000_000


class SubmapError(VistaError):
    """The submap settings cannot work on this map; the message says why."""


@dataclass(frozen=True)
class Submaps:
    """Submap k holds landmarks ``members[k]`` (indices into the map), window centred at ``centers[k]``."""

    centers: np.ndarray            # (K, 2) xy in the map's frame (m)
    members: tuple[np.ndarray, ...]
    window_size: float
    inliers: np.ndarray            # (N,) bool, the filter's verdict per landmark

    def __len__(self) -> int:
        return len(self.members)


def mahalanobis_inliers(points: np.ndarray, percentile: float) -> np.ndarray:
    """Landmarks whose Mahalanobis distance to the mean (under the sample covariance) lies
    within the ``percentile``-th percentile (Ω) of all such distances."""
    n = len(points)
    if n == 0:
        return np.zeros(0, bool)
    if n < 5:
        return np.ones(n, bool)
    centred = points - points.mean(0)
    cov = np.cov(centred.T) + 1e-9 * np.eye(3)
    d = np.sqrt(np.einsum("ni,ij,nj->n", centred, np.linalg.inv(cov), centred))
    return d <= np.percentile(d, percentile)


def inlier_percentile(prm: SubmapParams, camera_tilt_deg: float) -> float:
    """Ω for a map seen at this median camera tilt (deg off nadir): the oblique one above ``oblique_tilt``."""
    return prm.inlier_percentile_oblique if camera_tilt_deg > prm.oblique_tilt else prm.inlier_percentile


def sigma_limit(prm: SubmapParams) -> float:
    """The largest σ_max (m) a landmark may have to enter the submaps: ``max_sigma_fraction`` x w (0: no limit)."""
    return prm.max_sigma_fraction * prm.window_size


def certain(sigma_max: np.ndarray | None, n: int, prm: SubmapParams) -> np.ndarray:
    """Landmarks certain enough for submaps: largest standard deviation ``sigma_max`` (N,; m) at most
    ``max_sigma_fraction`` x w (all when either is missing or the fraction is 0)."""
    if sigma_max is None or prm.max_sigma_fraction <= 0:
        return np.ones(n, bool)
    sigma_max = np.asarray(sigma_max, float).reshape(-1)
    if len(sigma_max) != n:
        raise ValueError(f"{len(sigma_max)} standard deviations for {n} landmarks")
    return sigma_max <= sigma_limit(prm)


def landmark_filter(points: np.ndarray, prm: SubmapParams, camera_tilt_deg: float = 0.0,
                    sigma_max: np.ndarray | None = None) -> np.ndarray:
    """The landmarks a map's submaps may hold: the certain ones (``certain``), and of those the
    Mahalanobis inliers (Ω, computed on the certain ones only)."""
    keep = certain(sigma_max, len(points), prm)
    inl = np.zeros(len(points), bool)
    inl[keep] = mahalanobis_inliers(points[keep], inlier_percentile(prm, camera_tilt_deg))
    return inl


def build(points: np.ndarray, prm: SubmapParams, camera_tilt_deg: float = 0.0,
          sigma_max: np.ndarray | None = None) -> Submaps:
    """Submaps of landmark positions ``points`` (N, 3) of a map seen at ``camera_tilt_deg``.

    Landmarks less certain than ``max_sigma_fraction`` x w (``sigma_max``: per landmark its largest
    standard deviation, m; None: all certain) are left out first, then Ω keeps its inliers of the rest.

    Centres lie on a grid of spacing α over the inliers' xy extent, starting at their lowest x
    and y (``grid_origin: extent``) or at the multiple of α below it (``frame``: the grid is the
    odometry frame's, the same for every map in that frame); each submap holds the inliers
    inside its w x w window, at most the n_max closest to its centre; submaps with fewer than
    ``min_landmarks`` landmarks are dropped.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    inl = landmark_filter(points, prm, camera_tilt_deg, sigma_max)
    idx = np.flatnonzero(inl)
    if len(idx) == 0:
        return Submaps(np.zeros((0, 2)), (), prm.window_size, inl)
    xy = points[idx, :2]
    lo, hi = xy.min(0), xy.max(0)
    step = prm.window_step
    if prm.grid_origin == "frame":
        lo = np.floor(lo / step) * step
    nx, ny = (np.floor((hi - lo) / step) + 1).tolist()
    if nx * ny > MAX_WINDOWS:
        raise SubmapError(f"α = {step:g} m over a {hi[0] - lo[0]:.1f} m x {hi[1] - lo[1]:.1f} m map makes "
                          f"{nx * ny:.3g} submap windows, more than {MAX_WINDOWS:,}: raise submaps.window_step")
    gx = lo[0] + step * np.arange(int(nx))
    gy = lo[1] + step * np.arange(int(ny))
    centers = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    half = prm.window_size / 2
    keep_c, members = [], []
    for c in centers:  # per window (hundreds), vectorised over landmarks
        inside = np.flatnonzero(np.all(np.abs(xy - c) <= half, axis=1))
        if len(inside) < prm.min_landmarks:
            continue
        if len(inside) > prm.max_landmarks:
            dist = np.linalg.norm(xy[inside] - c, axis=1)
            inside = inside[np.argsort(dist, kind="stable")[:prm.max_landmarks]]
        keep_c.append(c)
        members.append(np.sort(idx[inside]))
    return Submaps(np.array(keep_c).reshape(-1, 2), tuple(members), prm.window_size, inl)


def by_id_order(points: np.ndarray, ids: np.ndarray, prm: SubmapParams, camera_tilt_deg: float = 0.0,
                sigma_max: np.ndarray | None = None) -> Submaps:
    """SOS-Match style submaps: runs of consecutive landmark ids instead of geometric windows.

    Each holds n_max landmarks, consecutive windows overlapping by half (a baseline); the landmarks
    are filtered as in ``build``.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    inl = landmark_filter(points, prm, camera_tilt_deg, sigma_max)
    idx = np.flatnonzero(inl)
    idx = idx[np.argsort(ids[idx], kind="stable")]
    n = prm.max_landmarks
    step = max(1, n // 2)
    members, centers = [], []
    for s in range(0, max(1, len(idx) - n + step), step):
        mem = idx[s:s + n]
        if len(mem) < prm.min_landmarks:
            continue
        members.append(np.sort(mem))
        centers.append(points[mem, :2].mean(0))
    return Submaps(np.array(centers).reshape(-1, 2), tuple(members), prm.window_size, inl)
