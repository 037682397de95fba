"""Per-track triangulation with gtsam: DLT initial guess, projection factors, LM, marginals.

Each track with at least n_min detections is its own small problem: the camera poses
(from odometry) are held fixed, the unknown is the object's 3D position. Tracks are
discarded, with the reason counted, when their rays barely diverge (degenerate), when the
point ends up behind a camera, when Levenberg-Marquardt does not converge, or when the
reprojection error fails a chi-square gate (dynamic or badly tracked objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vista_core.data.sequence import Camera
from vista_core.runtime.parallel import parallel_map
from vista_core.params import MappingParams

OK, TOO_FEW, DEGENERATE, BEHIND, NOT_CONVERGED, REPROJECTION = range(6)
REASONS = ("ok", "too_few_detections", "degenerate", "behind_camera", "not_converged", "reprojection_error")


@dataclass(frozen=True)
class TriangulationResult:
    status: np.ndarray      # (T,) int8, one of OK .. REPROJECTION
    position: np.ndarray    # (T, 3) odometry frame (NaN when discarded)
    covariance: np.ndarray  # (T, 3, 3)
    chi2: np.ndarray        # (T,) reprojection chi-square at the solution
    seconds: float

    def counts(self) -> dict[str, int]:
        return {name: int((self.status == k).sum()) for k, name in enumerate(REASONS)}


def undistort(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates as a distortion-free pinhole with the same K would see them."""
    if not camera.distortion or len(uv) == 0:
        return np.asarray(uv, float)
    import cv2
    pts = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), camera.K, np.array(camera.distortion), P=camera.K)
    return pts.reshape(-1, 2)


def _max_ray_angle(rays: np.ndarray) -> float:
    """Largest angle (deg) between any two unit rays; subsampled for long tracks."""
    if len(rays) > 60:
        rays = rays[np.linspace(0, len(rays) - 1, 60).astype(int)]
    c = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(c.min())))


def dlt(poses: np.ndarray, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from camera-to-frame poses and pixels."""
    t_cw = np.linalg.inv(poses)
    P = K @ t_cw[:, :3, :]                                 # (N, 3, 4)
    rows = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:2] * P[:, 2] - P[:, 1]])
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(rows)
    x = vt[-1]
    return x[:3] / x[3] if abs(x[3]) > 1e-12 else np.full(3, np.nan)


def triangulate_track(poses: np.ndarray, K: np.ndarray, uv: np.ndarray, prm: MappingParams
                      ) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(status, position, covariance, chi2) of one track."""
    import gtsam
    from scipy.stats import chi2 as chi2_dist

    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    n = len(uv)
    if n < prm.min_detections:
        return TOO_FEW, nan3, nan33, np.nan
    kinv = np.linalg.inv(K)
    rays = (poses[:, :3, :3] @ (kinv @ np.column_stack([uv, np.ones(n)]).T).T[..., None])[..., 0]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if _max_ray_angle(rays) < prm.min_parallax:
        return DEGENERATE, nan3, nan33, np.nan
    x0 = dlt(poses, K, uv)
    if not np.all(np.isfinite(x0)):
        return DEGENERATE, nan3, nan33, np.nan
    t_cw = np.linalg.inv(poses)

    def depths(x):
        return (t_cw[:, :3, :3] @ x + t_cw[:, :3, 3])[:, 2]

    if np.any(depths(x0) <= 0):
        return BEHIND, nan3, nan33, np.nan
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
    noise = gtsam.noiseModel.Isotropic.Sigma(2, prm.pixel_sigma)
    key = gtsam.symbol("l", 0)
    graph = gtsam.NonlinearFactorGraph()
    for pose, z in zip(poses, uv):
        cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(pose), cal)
        graph.add(gtsam.TriangulationFactorCal3_S2(cam, np.asarray(z, float), noise, key))
    values = gtsam.Values()
    values.insert(key, x0)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(prm.max_iterations)
    lm.setRelativeErrorTol(1e-8)
    lm.setAbsoluteErrorTol(1e-10)
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        result = opt.optimize()
        iterations = opt.iterations()
        x = np.asarray(result.atPoint3(key), float)
        cov = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(key), float)
    except RuntimeError:  # gtsam signals cheirality and indeterminate systems this way
        return NOT_CONVERGED, nan3, nan33, np.nan
    if iterations >= prm.max_iterations or not np.all(np.isfinite(x)) or not np.all(np.isfinite(cov)):
        return NOT_CONVERGED, nan3, nan33, np.nan
    if np.any(depths(x) <= 0):
        return BEHIND, nan3, nan33, np.nan
    chi2 = 2.0 * graph.error(result)  # gtsam's error is half the squared Mahalanobis norm
    if chi2 > chi2_dist.ppf(prm.chi2_quantile, 2 * n - 3):
        return REPROJECTION, x, cov, chi2
    cov = 0.5 * (cov + cov.T)
    return OK, x, cov, chi2


def _work(shared: tuple[np.ndarray, np.ndarray, MappingParams], job: tuple[np.ndarray, np.ndarray]):
    poses, K, prm = shared
    frames, uv = job
    return triangulate_track(poses[frames], K, uv, prm)


def triangulate_tracks(tracks, poses: np.ndarray, camera: Camera, prm: MappingParams,
                       workers: int = 0, progress: bool | str = False) -> TriangulationResult:
    """Triangulate every track; poses are camera-to-odometry (N, 4, 4). ``progress``: a bar (its label, if a string)."""
    import time
    t0 = time.perf_counter()
    K = camera.K
    jobs = []
    for t in range(len(tracks)):
        frames, uv = tracks.detections(t)
        jobs.append((frames.astype(np.int64), undistort(camera, uv)))
    out = parallel_map(_work, jobs, (poses, K, prm), workers, min_jobs=200, chunksize=32,
                       progress=progress if isinstance(progress, str) else ("triangulating" if progress else None),
                       unit="track")
    n = len(out)
    status = np.array([r[0] for r in out], np.int8).reshape(n)
    pos = np.array([r[1] for r in out], float).reshape(n, 3)
    cov = np.array([r[2] for r in out], float).reshape(n, 3, 3)
    chi2 = np.array([r[3] for r in out], float).reshape(n)
    return TriangulationResult(status, pos, cov, chi2, time.perf_counter() - t0)
