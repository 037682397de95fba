"""Per-track triangulation with gtsam: DLT initial guess, projection factors, LM, marginals.

Each track with at least n_min detections is its own small problem: the camera poses
(from odometry) are held fixed, the unknown is the object's 3D position. Tracks are
discarded, with the reason counted, when the linear solution fails (degenerate), when the
camera centres subtend too small an angle at the point (low_parallax: the true geometry,
not the spread of the noisy rays), when the point ends up behind a camera, when
Levenberg-Marquardt does not converge, or when the reprojection error fails a chi-square
gate (dynamic or badly tracked objects).

The centroid noise σ is fixed (``pixel_sigma``) or estimated from the data: σ_seq, a robust
per-sequence figure from every converged track's residuals (median of SSR / median(χ²_dof)),
and per track σ² = (SSR + ν_0 σ_seq²) / (2n - 3 + ν_0), each at least σ_px: the residuals show
the centroid's scatter, not the pose error or the centroid's bias, so the data may only raise σ. The solution does not depend on σ
(isotropic noise, fixed cameras); the covariance scales with σ², and the chi-square gate
tests a track's residuals against σ_seq.

Errors shared by a whole track do not show in its residuals, and the data may only widen what
they leave: an estimated image timing (``image_timing: estimate``) and an estimated camera
mount (``camera_mount: estimate``, the camera's translation and rotation against the poses in
the camera frame, a hand-eye calibration's error; a rotation also stands for a principal-point
error; searched like the timing on the longest tracks) each carry their uncertainty into every
landmark's covariance (J Jᵀ σ², J from the track re-solved at ± σ). The mount is not applied:
its uncertainty per axis is the estimated offset and the estimate's standard error together.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace as dataclass_replace

import numpy as np

from vista_core.data.geometry import rolling_shutter_poses
from vista_core.data.sequence import Camera
from vista_core.runtime.parallel import parallel_map
from vista_core.params import MappingParams

OK, TOO_FEW, DEGENERATE, BEHIND, NOT_CONVERGED, REPROJECTION, LOW_PARALLAX = range(7)
REASONS = ("ok", "too_few_detections", "degenerate", "behind_camera", "not_converged", "reprojection_error",
           "low_parallax")
# subsample long tracks to this many cameras for the pairwise parallax
PARALLAX_CAMERAS = 60


@dataclass(frozen=True)
class TriangulationResult:
    status: np.ndarray        # (T,) int8, one of REASONS' indices
    position: np.ndarray      # (T, 3) odometry frame (NaN when discarded before a solution)
    covariance: np.ndarray    # (T, 3, 3) at the track's σ
    chi2: np.ndarray          # (T,) reprojection chi-square at the solution, against σ_seq
    parallax: np.ndarray      # (T,) deg, the camera centres' largest angle at the solution (NaN without one)
    pixel_sigma: np.ndarray   # (T,) px, the track's σ (NaN without a solution)
    sequence_sigma: float     # px, σ_seq (σ_px when noise_model is fixed)
    noise_model: str
    seconds: float
    timing: "ImageTiming | None" = None   # the images' time offset and readout used (None: read at the timestamps)
    timing_mode: str = "camera"
    timing_search: dict = field(default_factory=dict)  # per sweep (value s, median mean squared residual px²)
    mount: "CameraMount | None" = None  # the camera's mount on the poses and its uncertainty carried (None: the poses')
    mount_mode: str = "pose"
    mount_search: dict = field(default_factory=dict)  # per axis (offset m or rad, median mean squared residual px²)

    def counts(self) -> dict[str, int]:
        return {name: int((self.status == k).sum()) for k, name in enumerate(REASONS)}

    def summary(self) -> dict:
        """What was kept, what was dropped and why, the noise and the parallax (run.json's ``triangulation``)."""
        counts = self.counts()
        n = len(self.status)
        ok = self.status == OK

        def quantiles(v: np.ndarray) -> dict | None:
            v = v[np.isfinite(v)]
            return None if len(v) == 0 else {q: round(float(np.percentile(v, p)), 3)
                                              for q, p in (("p10", 10), ("median", 50), ("p90", 90))}
        return {"tracks": n, "kept": counts["ok"], "kept_share": round(counts["ok"] / n, 4) if n else 0.0,
                "dropped": {k: v for k, v in counts.items() if k != "ok"},
                "noise_model": self.noise_model, "sequence_pixel_sigma": round(float(self.sequence_sigma), 4),
                "kept_pixel_sigma": quantiles(self.pixel_sigma[ok]),
                "kept_parallax_deg": quantiles(self.parallax[ok]),
                "image_timing": self.timing_summary(), "camera_mount": self.mount_summary()}

    def mount_summary(self) -> dict:
        """The mount per axis x, y, z (m) and rx, ry, rz (rad), its standard error and the uncertainty carried."""
        m = self.mount or CameraMount()
        return {"mode": self.mount_mode, "axes": list(MOUNT_AXES), "offset": [round(v, 6) for v in m.offset],
                "offset_sigma": [round(v, 6) for v in m.sigma],
                "uncertainty": [round(float(v), 6) for v in m.uncertainty],
                "search": {k: [[round(a, 6), round(b, 4)] for a, b in v] for k, v in self.mount_search.items()}}

    def timing_summary(self) -> dict:
        t = self.timing or ImageTiming()
        return {"mode": self.timing_mode, "offset_s": round(t.offset_s, 5), "readout_s": round(t.readout_s, 5),
                "offset_row": round(t.row_centre, 4),
                "offset_sigma_s": round(t.offset_sigma_s, 5), "readout_sigma_s": round(t.readout_sigma_s, 5),
                "search": {k: [[round(a, 5), round(b, 4)] for a, b in v] for k, v in self.timing_search.items()}}


def undistort(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates as a distortion-free pinhole with the same K would see them."""
    if not camera.distortion or len(uv) == 0:
        return np.asarray(uv, float)
    import cv2
    pts = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), camera.K, np.array(camera.distortion), P=camera.K)
    return pts.reshape(-1, 2)


def subtended_angle(centres: np.ndarray, x: np.ndarray) -> float:
    """β: the largest angle (deg) that two of the camera centres (N, 3) subtend at point ``x``; long tracks subsampled."""
    if len(centres) > PARALLAX_CAMERAS:
        centres = centres[np.linspace(0, len(centres) - 1, PARALLAX_CAMERAS).astype(int)]
    d = centres - x
    norm = np.linalg.norm(d, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm <= 0):
        return 0.0
    d = d / norm[:, None]
    return float(np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0).min())))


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
    x0 = dlt(poses, K, uv)
    if not np.all(np.isfinite(x0)):
        return DEGENERATE, nan3, nan33, np.nan
    centres = poses[:, :3, 3]
    if subtended_angle(centres, x0) < prm.min_parallax:
        return LOW_PARALLAX, nan3, nan33, np.nan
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
    if subtended_angle(centres, x) < prm.min_parallax:
        return LOW_PARALLAX, x, cov, np.nan
    chi2 = 2.0 * graph.error(result)  # gtsam's error is half the squared Mahalanobis norm
    if chi2 > chi2_dist.ppf(prm.chi2_quantile, 2 * n - 3):
        return REPROJECTION, x, cov, chi2
    cov = 0.5 * (cov + cov.T)
    return OK, x, cov, chi2


def _work(shared: tuple[np.ndarray, np.ndarray, MappingParams], job: tuple[np.ndarray, np.ndarray, np.ndarray | None]):
    poses, K, prm = shared
    frames, uv, job_poses = job
    return triangulate_track(poses[frames] if job_poses is None else job_poses, K, uv, prm)


@dataclass(frozen=True)
class ImageTiming:
    """When an image's rows were read against the poses' clock: row v of frame k at
    t_k + offset + (v / height - row_centre) * readout (s); with each estimate's standard error (0: taken as
    known). An estimate puts ``row_centre`` at its tracks' mean row, where offset and readout do not trade off."""

    offset_s: float = 0.0
    readout_s: float = 0.0
    offset_sigma_s: float = 0.0
    readout_sigma_s: float = 0.0
    row_centre: float = 0.5

    @property
    def exact(self) -> bool:
        return self.offset_s == 0.0 and self.readout_s == 0.0

    def moved(self, offset: float = 0.0, readout: float = 0.0) -> "ImageTiming":
        """The same timing with its offset and readout moved by these amounts (readout at least 0)."""
        return ImageTiming(self.offset_s + offset, max(self.readout_s + readout, 0.0), row_centre=self.row_centre)


def track_jobs(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray | None, timing: ImageTiming,
               rows: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Per track (or per track in ``rows``) its frames, undistorted pixels and, unless the images are read at
    their timestamps in one instant, each detection's own camera pose (else None: the frames' poses)."""
    jobs = []
    for t in (range(len(tracks)) if rows is None else rows):
        frames, uv = tracks.detections(t)
        frames = frames.astype(np.int64)
        own = None
        if not timing.exact and timestamps is not None:
            own = rolling_shutter_poses(timestamps, poses, frames, uv[:, 1], camera.height, timing.readout_s,
                                        timing.offset_s, timing.row_centre)
        jobs.append((frames, undistort(camera, uv), own))
    return jobs


# the timing search, in median frame intervals: readouts from 0 to 1.5, offsets within half an interval;
# how many of the longest tracks it fits, and how many resamples of them give the estimate and its error
READOUT_GRID = np.linspace(0.0, 1.5, 16)
OFFSET_GRID = np.linspace(-0.5, 0.5, 17)
TIMING_TRACKS = 300
TIMING_BOOTSTRAP = 200
TIMING_SWEEPS = 6


def _job_scores(jobs: list, candidates: int, poses, camera, prm, workers: int = 0) -> np.ndarray:
    """(candidates, tracks): each job's mean squared reprojection residual (px²), the jobs candidate by candidate."""
    gate_free = dataclass_replace(prm, min_parallax=0.0, noise_model="fixed")
    out = parallel_map(_work, jobs, (poses, camera.K, gate_free), workers, min_jobs=200, chunksize=64)
    chi2 = np.array([r[3] for r in out], float)
    dof = np.array([max(2 * len(j[0]) - 3, 1) for j in jobs], float)
    return (chi2 * prm.pixel_sigma ** 2 / dof).reshape(candidates, -1)


def _residual_scores(tracks, poses, camera, timestamps, timings: list[ImageTiming], rows, prm,
                     workers: int = 0) -> np.ndarray:
    """(candidates, tracks): each row track's mean squared reprojection residual (px²) under each timing."""
    jobs = [job for timing in timings for job in track_jobs(tracks, poses, camera, timestamps, timing, rows)]
    return _job_scores(jobs, len(timings), poses, camera, prm, workers)


def _fitting_rows(tracks, prm: MappingParams) -> np.ndarray:
    """The tracks a calibration search fits: the TIMING_TRACKS longest with at least max(n_min, 5) detections."""
    lengths = tracks.lengths
    eligible = np.flatnonzero(lengths >= max(prm.min_detections, 5))
    return eligible[np.argsort(-lengths[eligible], kind="stable")][:TIMING_TRACKS]


def _bagged_minimum(values: np.ndarray, scores: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The candidate value of the lowest median score, averaged over the tracks resampled with replacement
    (the median is flat near its minimum and its argmin jumps), that average's spread, and the median curve."""
    scores = scores[:, np.all(np.isfinite(scores), axis=0)]
    if scores.shape[1] == 0:
        return float("nan"), 0.0, np.full(len(values), np.nan)
    rng = np.random.default_rng(0)
    picks = rng.integers(0, scores.shape[1], (TIMING_BOOTSTRAP, scores.shape[1]))
    best = values[np.argmin(np.stack([np.median(scores[:, p], axis=1) for p in picks]), axis=1)]
    return float(best.mean()), float(best.std()), np.median(scores, axis=1)


def estimate_timing(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray, prm: MappingParams,
                    workers: int = 0) -> tuple[ImageTiming, dict]:
    """The images' time offset to the poses and their rolling-shutter readout under which the longest tracks
    reproject best, with standard errors; and the final searches (value, median over tracks of the mean squared
    residual in px²). The offset is that of the tracks' mean row (``row_centre``), where it does not trade off
    against the readout; coordinate descent on the median residual until neither moves, then each estimate
    bagged over resampled tracks at the other's value. A global shutter read at its timestamps gives about zero
    for both."""
    dt = np.diff(np.asarray(timestamps, float))
    dt = dt[dt > 0]
    rows = _fitting_rows(tracks, prm)
    if len(dt) == 0 or len(rows) == 0:
        return ImageTiming(), {}
    frame_s = float(np.median(dt))
    grids = {"readout": READOUT_GRID * frame_s, "offset": OFFSET_GRID * frame_s}
    value = {"readout": 0.0, "offset": 0.0}
    centre = float(np.mean(np.concatenate([tracks.detections(t)[1][:, 1] for t in rows]))) / camera.height

    def sweep(name: str) -> np.ndarray:
        other = value["offset" if name == "readout" else "readout"]
        timings = [ImageTiming(other, float(v), row_centre=centre) if name == "readout"
                   else ImageTiming(float(v), other, row_centre=centre) for v in grids[name]]
        return _residual_scores(tracks, poses, camera, timestamps, timings, rows, prm, workers)

    moved, last = True, {}
    for _ in range(TIMING_SWEEPS):
        if not moved:
            break
        moved = False
        for name in ("readout", "offset"):
            scores = sweep(name)
            last[name] = scores
            ok = np.all(np.isfinite(scores), axis=0)
            if not ok.any():
                return ImageTiming(), {}
            best = float(grids[name][int(np.argmin(np.median(scores[:, ok], axis=1)))])
            moved |= best != value[name]
            value[name] = best
    sigma, searches = {}, {}
    for name in ("readout", "offset"):
        value[name], sigma[name], curve = _bagged_minimum(grids[name], sweep(name) if moved else last[name])
        searches[name] = [(float(v), float(c)) for v, c in zip(grids[name], curve)]
    return ImageTiming(value["offset"], value["readout"], sigma["offset"], sigma["readout"], centre), searches


def _perturbed_covariance(n_tracks: int, rows: np.ndarray, perturbations: list[tuple[list, list, float]], poses,
                          camera: Camera, prm: MappingParams, workers: int = 0) -> np.ndarray:
    """(T, 3, 3): Σ_k J_k J_kᵀ over perturbations k, each (the rows' jobs at -σ_k, at +σ_k, scale) with
    J_k = (x₊ - x₋) · scale from the rows re-solved (no parallax gate) both ways."""
    out = np.zeros((n_tracks, 3, 3))
    for minus, plus, scale in perturbations:
        ends = [_solutions(jobs, poses, camera, prm, workers) for jobs in (minus, plus)]
        step = (ends[1] - ends[0]) * scale
        step = np.where(np.isfinite(step), step, 0.0)
        out[rows] += np.einsum("ni,nj->nij", step, step)
    return out


def timing_covariance(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray, timing: ImageTiming,
                      solved: np.ndarray, prm: MappingParams, workers: int = 0) -> np.ndarray:
    """(T, 3, 3): what the estimated timing's own uncertainty adds to each solved track's covariance,
    Σ_k J_k J_kᵀ σ_k² over offset and readout, J_k from the track re-solved at the estimate ± σ_k."""
    rows = np.flatnonzero(solved)
    perturbations = []
    for name, sigma in (("offset", timing.offset_sigma_s), ("readout", timing.readout_sigma_s)):
        if sigma <= 0 or len(rows) == 0:
            continue
        moved = [timing.moved(**{name: sign * sigma}) for sign in (-1.0, 1.0)]
        values = [m.offset_s if name == "offset" else m.readout_s for m in moved]
        perturbations.append((*[track_jobs(tracks, poses, camera, timestamps, m, rows) for m in moved],
                              sigma / max(values[1] - values[0], 1e-12)))
    return _perturbed_covariance(len(tracks), rows, perturbations, poses, camera, prm, workers)


# the camera mount's search: per axis (three translations in the camera frame, three rotations about its axes) a grid
# over the range that moves the fitted tracks' median depth by up to MOUNT_DEPTH_CHANGE of itself, found from each
# axis's depth sensitivity at MOUNT_PROBE of the tracks' median baseline (translations) or parallax (rotations)
MOUNT_GRID = np.linspace(-1.0, 1.0, 17)
MOUNT_FINE = 0.25   # the final, bagged search: this share of the range about the minimum (two steps either side)
MOUNT_DEPTH_CHANGE = 0.5
MOUNT_PROBE = 0.05
MOUNT_AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits against the given poses (its mount), in the camera frame: translations (m) and
    rotations (rad) about its axes x, y, z under which the tracks reproject best, and each one's standard error. The triangulation keeps
    the poses and carries ``uncertainty`` = sqrt(offset² + σ²) per axis into the covariances."""

    offset: tuple[float, ...] = (0.0,) * 6
    sigma: tuple[float, ...] = (0.0,) * 6

    @property
    def uncertainty(self) -> np.ndarray:
        return np.hypot(np.asarray(self.offset, float), np.asarray(self.sigma, float))


def mounted_poses(poses: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """Camera-to-frame poses (..., 4, 4) composed with a mount (6,): translation (m), then rotation vector (rad),
    both in the camera frame."""
    from scipy.spatial.transform import Rotation
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.asarray(mount[3:], float)).as_matrix()
    m[:3, 3] = mount[:3]
    return np.asarray(poses, float) @ m


def _explicit_jobs(tracks, poses, camera, timestamps, timing, rows) -> list:
    """``track_jobs`` with every job's own poses spelled out (the frames' poses where the timing is exact)."""
    return [(f, uv, poses[f] if own is None else own)
            for f, uv, own in track_jobs(tracks, poses, camera, timestamps, timing, rows)]


def _mounted_jobs(jobs: list, mount: np.ndarray) -> list:
    return [(f, uv, mounted_poses(own, mount)) for f, uv, own in jobs]


def _solutions(jobs: list, poses, camera: Camera, prm: MappingParams, workers: int = 0) -> np.ndarray:
    """(jobs, 3): each job's gate-free solution (NaN where none)."""
    gate_free = dataclass_replace(prm, min_parallax=0.0)
    return np.array([x[1] for x in parallel_map(_work, jobs, (poses, camera.K, gate_free), workers, min_jobs=200,
                                                chunksize=32)], float).reshape(-1, 3)


def mount_ranges(jobs: list, poses, camera: Camera, prm: MappingParams, workers: int = 0) -> np.ndarray:
    """(6,): per mount axis the offset that moves the jobs' median depth (from their mean camera centre) by
    MOUNT_DEPTH_CHANGE of itself, to first order; 0 where the axis does not move it or nothing solves."""
    from scipy.spatial.distance import pdist
    spans = [pdist(own[np.linspace(0, len(own) - 1, min(len(own), PARALLAX_CAMERAS)).astype(int), :3, 3]).max()
             for _, _, own in jobs if len(own) > 1]
    x0 = _solutions(jobs, poses, camera, prm, workers)
    centres = np.array([own[:, :3, 3].mean(axis=0) for _, _, own in jobs]).reshape(-1, 3)
    depth = np.linalg.norm(x0 - centres, axis=1)
    parallax = [subtended_angle(own[:, :3, 3], x) for (_, _, own), x in zip(jobs, x0) if np.all(np.isfinite(x))]
    if not spans or not parallax or not np.isfinite(depth).any():
        return np.zeros(6)
    probe = MOUNT_PROBE * np.array([np.median(spans)] * 3 + [np.radians(np.median(parallax))] * 3)
    ranges = np.zeros(6)
    for axis in range(6):
        if not probe[axis] > 0:
            continue
        ends = [np.linalg.norm(_solutions(_mounted_jobs(jobs, np.eye(6)[axis] * sign * probe[axis]), poses, camera,
                                          prm, workers) - centres, axis=1) for sign in (-1.0, 1.0)]
        rate = np.abs(ends[1] - ends[0]) / (2 * probe[axis] * depth)
        rate = float(np.median(rate[np.isfinite(rate)])) if np.isfinite(rate).any() else 0.0
        ranges[axis] = MOUNT_DEPTH_CHANGE / rate if rate > 0 else 0.0
    return ranges


def estimate_mount(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray | None, timing: ImageTiming,
                   prm: MappingParams, workers: int = 0) -> tuple[CameraMount, dict]:
    """The camera's mount against the poses (camera frame) under which the longest tracks reproject best, with
    standard errors; and the final searches per axis (offset, median over tracks of the mean squared residual in
    px²). Each axis over ±``mount_ranges``; coordinate descent over the six axes until none moves, then each axis
    bagged over resampled tracks at the others' values, on a finer grid about its minimum. An axis that does not move the depths is left at 0 ± 0."""
    rows = _fitting_rows(tracks, prm)
    base = _explicit_jobs(tracks, poses, camera, timestamps, timing, rows) if len(rows) else []
    if not base:
        return CameraMount(), {}
    ranges = mount_ranges(base, poses, camera, prm, workers)
    axes = [a for a in range(6) if np.isfinite(ranges[a]) and ranges[a] > 0]
    value = np.zeros(6)

    def sweep(axis: int, grid: np.ndarray | None = None) -> np.ndarray:
        jobs = []
        for v in MOUNT_GRID * ranges[axis] if grid is None else grid:
            mount = value.copy()
            mount[axis] = v
            jobs += _mounted_jobs(base, mount)
        return _job_scores(jobs, len(MOUNT_GRID), poses, camera, prm, workers)

    moved, last = True, {}
    for _ in range(TIMING_SWEEPS):
        if not moved:
            break
        moved = False
        for axis in axes:
            scores = sweep(axis)
            last[axis] = scores
            ok = np.all(np.isfinite(scores), axis=0)
            if not ok.any():
                return CameraMount(), {}
            best = float(MOUNT_GRID[int(np.argmin(np.median(scores[:, ok], axis=1)))] * ranges[axis])
            moved |= best != value[axis]
            value[axis] = best
    sigma, searches = np.zeros(6), {}
    for axis in axes:   # bagged on a finer grid about the minimum: two coarse steps either side
        grid = value[axis] + MOUNT_GRID * MOUNT_FINE * ranges[axis]
        value[axis], sigma[axis], curve = _bagged_minimum(grid, sweep(axis, grid))
        searches[MOUNT_AXES[axis]] = [(float(v), float(c)) for v, c in zip(grid, curve)]
    if not np.all(np.isfinite(value)):
        return CameraMount(), {}
    return CameraMount(tuple(float(v) for v in value), tuple(float(v) for v in sigma)), searches


def mount_covariance(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray | None, timing: ImageTiming,
                     mount: CameraMount, solved: np.ndarray, prm: MappingParams, workers: int = 0) -> np.ndarray:
    """(T, 3, 3): what the mount's uncertainty adds to each solved track's covariance, Σ_k J_k J_kᵀ over the six
    axes, J_k from the track re-solved with its cameras moved by ± u_k along axis k (u: ``mount.uncertainty``)."""
    rows = np.flatnonzero(solved)
    base = _explicit_jobs(tracks, poses, camera, timestamps, timing, rows) if len(rows) else []
    perturbations = []
    for axis, u in enumerate(mount.uncertainty):
        if u > 0 and base:
            ends = [_mounted_jobs(base, np.eye(6)[axis] * sign * u) for sign in (-1.0, 1.0)]
            perturbations.append((ends[0], ends[1], 0.5))
    return _perturbed_covariance(len(tracks), rows, perturbations, poses, camera, prm, workers)


@dataclass(frozen=True)
class Solved:
    """Per track its solution at σ_px, before the noise model (``calibrate``): what does not depend on other tracks."""

    status: np.ndarray        # (T,) int8
    position: np.ndarray      # (T, 3)
    covariance: np.ndarray    # (T, 3, 3) at σ_px
    chi2: np.ndarray          # (T,) against σ_px
    dof: np.ndarray           # (T,) 2n - 3
    parallax: np.ndarray      # (T,) deg
    seconds: float

    @staticmethod
    def concat(parts: "list[Solved]", order: np.ndarray | None = None) -> "Solved":
        """The parts one after the other (then rows ``order``, when given)."""
        names = ("status", "position", "covariance", "chi2", "dof", "parallax")
        empty = {"status": np.zeros(0, np.int8), "position": np.zeros((0, 3)), "covariance": np.zeros((0, 3, 3)),
                 "chi2": np.zeros(0), "dof": np.zeros(0), "parallax": np.zeros(0)}
        cols = {k: np.concatenate([empty[k]] + [getattr(p, k) for p in parts]) for k in names}
        if order is not None:
            cols = {k: v[order] for k, v in cols.items()}
        return Solved(**cols, seconds=float(sum(p.seconds for p in parts)))


def solve_tracks(tracks, poses: np.ndarray, camera: Camera, prm: MappingParams,
                 workers: int = 0, progress: bool | str = False, timestamps: np.ndarray | None = None,
                 timing: "ImageTiming | None" = None) -> Solved:
    """Solve every track on its own; poses are camera-to-odometry (at least up to the tracks' last frame) at
    ``timestamps``, each detection's own pose under ``timing`` (default: read at the timestamps in one instant)."""
    import time
    t0 = time.perf_counter()
    K = camera.K
    jobs = track_jobs(tracks, poses, camera, timestamps, timing or ImageTiming())
    out = parallel_map(_work, jobs, (poses, K, prm), workers, min_jobs=200, chunksize=32,
                       progress=progress if isinstance(progress, str) else ("triangulating" if progress else None),
                       unit="track")
    n = len(out)
    status = np.array([r[0] for r in out], np.int8).reshape(n)
    pos = np.array([r[1] for r in out], float).reshape(n, 3)
    cov = np.array([r[2] for r in out], float).reshape(n, 3, 3)
    chi2 = np.array([r[3] for r in out], float).reshape(n)
    dof = np.array([2 * len(j[0]) - 3 for j in jobs], float).reshape(n)
    parallax = np.full(n, np.nan)
    for t in np.flatnonzero(np.isfinite(pos[:, 0])):
        centres = (poses[jobs[t][0]] if jobs[t][2] is None else jobs[t][2])[:, :3, 3]
        parallax[t] = subtended_angle(centres, pos[t])
    return Solved(status, pos, cov, chi2, dof, parallax, time.perf_counter() - t0)


def calibrate(solved: Solved, prm: MappingParams, timing: "ImageTiming | None" = None,
              timing_search: dict | None = None) -> TriangulationResult:
    """The triangulation of the solved tracks under the noise model (σ_seq over all of them), recording the
    image timing they were solved with."""
    status, cov, chi2, sigma, seq_sigma = calibrate_noise(solved.status, solved.covariance, solved.chi2, solved.dof, prm)
    return TriangulationResult(status, solved.position, cov, chi2, solved.parallax, sigma, seq_sigma,
                               prm.noise_model, solved.seconds, timing or ImageTiming(), prm.image_timing,
                               dict(timing_search or {}))


def triangulate_tracks(tracks, poses: np.ndarray, camera: Camera, prm: MappingParams,
                       workers: int = 0, progress: bool | str = False,
                       timestamps: np.ndarray | None = None, timing: ImageTiming | None = None) -> TriangulationResult:
    """Triangulate every track; poses are camera-to-odometry (N, 4, 4) at ``timestamps`` (s; needed unless the
    images are read at their timestamps in one instant). ``timing``: the image timing to use, instead of the
    one ``mapping.image_timing`` names. ``progress``: a bar (its label, if a string)."""
    import time
    t0 = time.perf_counter()
    timing, searches = (timing, {}) if timing is not None else resolve_timing(tracks, poses, camera, timestamps, prm, workers)
    result = calibrate(solve_tracks(tracks, poses, camera, prm, workers, progress, timestamps, timing), prm, timing,
                       searches)
    solved = np.all(np.isfinite(result.covariance), axis=(1, 2))
    if timing.offset_sigma_s > 0 or timing.readout_sigma_s > 0:  # an estimated timing is uncertain, and so each landmark
        extra = timing_covariance(tracks, poses, camera, timestamps, timing, solved, prm, workers)
        result = dataclass_replace(result, covariance=result.covariance + extra)
    if prm.camera_mount == "estimate":  # so is the camera's mount on the poses
        mount, mount_searches = estimate_mount(tracks, poses, camera, timestamps, timing, prm, workers)
        extra = mount_covariance(tracks, poses, camera, timestamps, timing, mount, solved, prm, workers)
        result = dataclass_replace(result, covariance=result.covariance + extra, mount=mount,
                                   mount_mode="estimate", mount_search=mount_searches)
    return dataclass_replace(result, seconds=time.perf_counter() - t0)


def resolve_timing(tracks, poses: np.ndarray, camera: Camera, timestamps: np.ndarray | None, prm: MappingParams,
                   workers: int = 0) -> tuple[ImageTiming, dict]:
    """The image timing the triangulation uses (``mapping.image_timing``) and the searches that chose it
    (camera: camera.json's readout, read at the timestamps, taken as exact)."""
    if prm.image_timing == "estimate":
        if timestamps is None:
            raise ValueError("mapping.image_timing estimate needs the frames' timestamps")
        return estimate_timing(tracks, poses, camera, timestamps, prm, workers)
    return ImageTiming(0.0, float(camera.readout_s)), {}


def sequence_sigma(ssr: np.ndarray, dof: np.ndarray) -> float:
    """σ_seq (px): a robust per-sequence centroid noise, median over tracks of SSR / median(χ²_dof), square-rooted."""
    from scipy.stats import chi2 as chi2_dist
    ok = np.isfinite(ssr) & (dof > 0)
    if not ok.any():
        return float("nan")
    return float(np.sqrt(np.median(ssr[ok] / chi2_dist.median(dof[ok]))))


def calibrate_noise(status: np.ndarray, cov: np.ndarray, chi2: np.ndarray, dof: np.ndarray, prm: MappingParams
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Status, covariance, chi-square and σ per track after the noise model; ``cov`` and ``chi2`` come at σ_px.

    fixed: as solved. sequence and track: σ_seq from the residuals of the tracks that reached a
    solution (ok or reprojection_error at σ_px), the chi-square gate re-run against σ_seq, the
    covariance scaled to σ_seq² or the track's shrunk σ² (see the module docstring).
    """
    from scipy.stats import chi2 as chi2_dist
    solved = (status == OK) | (status == REPROJECTION)
    ssr = chi2 * prm.pixel_sigma ** 2                     # px², the track's sum of squared residuals
    if prm.noise_model == "fixed" or not solved.any():
        sigma = np.where(solved, prm.pixel_sigma, np.nan)
        return status, cov, chi2, sigma, float(prm.pixel_sigma)
    seq = max(sequence_sigma(ssr[solved], dof[solved]), prm.pixel_sigma)
    if prm.noise_model == "sequence":
        sigma = np.full(len(status), seq)
    else:
        nu = prm.noise_prior_dof
        sigma = np.sqrt((ssr + nu * seq ** 2) / np.maximum(dof + nu, 1e-12))
    sigma = np.where(solved, np.maximum(sigma, prm.pixel_sigma), np.nan)
    chi2_seq = ssr / seq ** 2
    gate = chi2_dist.ppf(prm.chi2_quantile, np.maximum(dof, 1))
    new_status = status.copy()
    new_status[solved] = np.where(chi2_seq[solved] > gate[solved], REPROJECTION, OK)
    scale = (sigma / prm.pixel_sigma) ** 2
    new_cov = cov * np.where(solved, scale, 1.0)[:, None, None]
    return new_status, new_cov, np.where(solved, chi2_seq, chi2), sigma, seq
