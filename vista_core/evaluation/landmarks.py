"""Landmark accuracy and covariance calibration without object boxes: against depth images or object centres.

Depth truth of a landmark: in every frame of its track with a depth image, the median measured
depth d_f over the track's mask pixels, put on the mask centroid's ray (z-depth d_f, the
frame's pose); the truth X is the component-wise median of those points. The landmark's error
is split along the ray from its track's mean camera centre C̄ to X (the direction that low
parallax leaves uncertain): e_r = (μ - X)·r, depth error |e_r| / |X - C̄|, σ_r = sqrt(rᵀΣr).
A calibrated covariance puts 68.3 % of the landmarks within 1σ_r and 95.4 % within 2σ_r, and
its NEES (μ - X)ᵀΣ⁻¹(μ - X) has median 2.37 (χ² with 3 degrees of freedom).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from vista_core.errors import VistaError
from vista_core.mapping.triangulation import undistort

# a frame's depth counts for a landmark when this many of its mask pixels have a measurement
MIN_DEPTH_PIXELS = 20
CHI2_3_MEDIAN = 2.366


class LandmarkTruthError(VistaError):
    """No truth to measure the landmarks against; the message says what is missing."""


def calibration(mu: np.ndarray, cov: np.ndarray, truth: np.ndarray, centres: np.ndarray) -> dict:
    """Depth error and calibration figures of landmarks ``mu`` (L, 3), ``cov`` (L, 3, 3) against ``truth`` (L, 3),
    seen from mean camera centres ``centres`` (L, 3); rows with a NaN truth are left out."""
    ok = np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(mu), axis=1)
    mu, cov, truth, centres = mu[ok], cov[ok], truth[ok], centres[ok]
    n = int(ok.sum())
    if n == 0:
        return {"landmarks": 0}
    ray = truth - centres
    depth = np.linalg.norm(ray, axis=1)
    r = ray / np.maximum(depth, 1e-12)[:, None]
    err = mu - truth
    e_r = np.einsum("ni,ni->n", err, r)
    sigma_r = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, cov, r), 0.0))
    rel = np.abs(e_r) / np.maximum(depth, 1e-12)
    z = np.abs(e_r) / np.maximum(sigma_r, 1e-12)
    try:
        nees = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])
    except np.linalg.LinAlgError:
        nees = np.full(n, np.nan)
    sig_max = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0))

    def r3(v: float) -> float:
        return round(float(v), 4)
    from scipy.stats import spearmanr
    rank = spearmanr(sig_max, np.linalg.norm(err, axis=1)).statistic if n > 2 else float("nan")
    return {"landmarks": n,
            "depth_m": {"median": r3(np.median(depth))},
            "depth_error": {"median": r3(np.median(rel)), "p90": r3(np.percentile(rel, 90)),
                            "within_10_percent": r3(np.mean(rel <= 0.10)),
                            "median_m": r3(np.median(np.abs(e_r)))},
            "error_3d_m": {"median": r3(np.median(np.linalg.norm(err, axis=1)))},
            "sigma_along_ray_m": {"median": r3(np.median(sigma_r))},
            "calibration": {"within_1_sigma": r3(np.mean(z <= 1.0)), "within_2_sigma": r3(np.mean(z <= 2.0)),
                            "expected_1_sigma": 0.6827, "expected_2_sigma": 0.9545,
                            "nees_median": r3(np.nanmedian(nees)) if np.isfinite(nees).any() else None,
                            "nees_median_expected": CHI2_3_MEDIAN,
                            "spearman_sigma_vs_error": None if not np.isfinite(rank) else r3(rank)}}


def track_centres(run, poses: np.ndarray) -> np.ndarray:
    """Mean camera centre (L, 3) of each landmark's track, from camera-to-odometry ``poses``."""
    tracks = run.tracks()
    row = {int(t): i for i, t in enumerate(tracks.track_id)}
    out = np.full((len(run.map), 3), np.nan)
    for k, t in enumerate(run.map.track):
        i = row.get(int(t))
        if i is not None:
            frames, _ = tracks.detections(i)
            out[k] = poses[frames, :3, 3].mean(axis=0)
    return out


def depth_truth(run, seq, depth_of: Callable[[int], np.ndarray]) -> np.ndarray:
    """The depth-derived position (L, 3, odometry frame) of each landmark of ``run``; NaN where no frame had depth.

    ``depth_of(frame)``: (H, W) metres along the optical axis, NaN where none.
    """
    tracks = run.tracks()
    row = {int(t): i for i, t in enumerate(tracks.track_id)}
    kinv = np.linalg.inv(seq.camera.K)
    by_frame: dict[int, list[tuple[int, int, np.ndarray]]] = {}
    for k, t in enumerate(run.map.track):
        i = row.get(int(t))
        if i is None:
            continue
        frames, uv = tracks.detections(i)
        uv = undistort(seq.camera, uv)
        for f, p in zip(frames.tolist(), uv):
            by_frame.setdefault(f, []).append((k, int(t), p))
    points: list[list[np.ndarray]] = [[] for _ in range(len(run.map))]
    for f in sorted(by_frame):
        labels = run.labels(f, seq)
        if labels is None:
            continue
        depth = depth_of(f)
        if depth.shape != labels.shape:
            raise LandmarkTruthError(f"{seq.root}: depth of frame {f} is {depth.shape[1]}x{depth.shape[0]}, "
                                     f"its label image {labels.shape[1]}x{labels.shape[0]}")
        valid = np.isfinite(depth) & (depth > 0)
        lab = np.where(valid, labels, 0).ravel()
        dv = np.where(valid, depth, 0).ravel()
        order = np.argsort(lab, kind="stable")
        lab_s, d_s = lab[order], dv[order]
        for k, t, p in by_frame[f]:
            lo, hi = np.searchsorted(lab_s, [t, t + 1])
            if t == 0 or hi - lo < MIN_DEPTH_PIXELS:
                continue
            d = float(np.median(d_s[lo:hi]))
            pc = (kinv @ np.array([p[0], p[1], 1.0])) * d
            T = seq.poses[f]
            points[k].append(T[:3, :3] @ pc + T[:3, 3])
    return np.array([np.median(np.array(p), axis=0) if p else np.full(3, np.nan) for p in points]).reshape(-1, 3)


def has_depth(seq) -> bool:
    return getattr(seq, "depth_paths", None) is not None


def object_truth(run, seq) -> np.ndarray:
    """Each landmark's true object centre (L, 3, odometry frame) when track ids are object ids (groundtruth tracker)."""
    if seq.groundtruth is None:
        raise LandmarkTruthError(f"{seq.root / 'groundtruth.json'}: missing, no object centres to compare with")
    gt = seq.groundtruth
    ids = gt.ids()
    centres = np.array([o.center for o in gt.objects], float).reshape(-1, 3)
    T_odom_world = np.linalg.inv(gt.T_world_odom)
    centres = centres @ T_odom_world[:3, :3].T + T_odom_world[:3, 3]
    pos = {int(i): k for k, i in enumerate(ids)}
    out = np.full((len(run.map), 3), np.nan)
    for k, t in enumerate(run.map.track):
        j = pos.get(int(t))
        if j is not None:
            out[k] = centres[j]
    return out


def landmark_accuracy(run, seq=None) -> dict:
    """Depth accuracy and calibration of ``run``'s landmarks: against the sequence's depth images when it has
    them, else (groundtruth tracker) against its object centres."""
    seq = seq if seq is not None else run.sequence()
    centres = track_centres(run, seq.poses)
    if has_depth(seq):
        truth, source = depth_truth(run, seq, seq.depth), "depth"
    elif run.info.get("tracker") == "groundtruth" and seq.groundtruth is not None:
        truth, source = object_truth(run, seq), "object_centres"
    else:
        raise LandmarkTruthError(f"{seq.root}: no depth/ images (and the run's tracks are not ground-truth "
                                 "objects): nothing to measure the landmarks against")
    out = calibration(run.map.mu, run.map.cov, truth, centres)
    out["truth"] = source
    out["landmarks_in_map"] = len(run.map)
    return out
