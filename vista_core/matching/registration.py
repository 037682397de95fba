"""Rigid registration of matched points: Arun's SVD method with the reflection fix."""

from __future__ import annotations

import numpy as np

from vista_core.data.geometry import make_pose, roll_pitch_yaw
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, is_pruned


def arun(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The 4x4 rigid transform T minimising sum w_i |T source_i - target_i|² (Arun et al. 1987).

    Needs at least 3 point pairs; a reflection in the SVD solution is flipped to a rotation.
    Without ``weights`` every pair counts the same (and the arithmetic is the unweighted one).
    """
    source = np.asarray(source, float).reshape(-1, 3)
    target = np.asarray(target, float).reshape(-1, 3)
    if len(source) != len(target) or len(source) < 3:
        raise ValueError("arun needs at least 3 matched point pairs")
    if weights is None:
        cs, ct = source.mean(0), target.mean(0)
        h = (source - cs).T @ (target - ct)
    else:
        w = np.asarray(weights, float).reshape(-1)
        w = w / w.sum()
        cs, ct = w @ source, w @ target
        h = (w[:, None] * (source - cs)).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T)) or 1.0])
    r = vt.T @ fix @ u.T
    return make_pose(r, ct - r @ cs)


def transform_error(t_est: np.ndarray, t_true: np.ndarray) -> tuple[np.ndarray, float]:
    """(|roll|, |pitch|, |yaw|) in degrees and translation (m) of inv(t_true) @ t_est."""
    err = np.linalg.inv(t_true) @ t_est
    return np.abs(np.degrees(roll_pitch_yaw(err[:3, :3]))), float(np.linalg.norm(err[:3, 3]))


def transform_of(points_a: np.ndarray, points_b: np.ndarray, sel: np.ndarray, max_roll_pitch: float
                 ) -> tuple[np.ndarray, np.ndarray, bool]:
    """T_AB by Arun's method on the selected associations, its roll/pitch/yaw (deg), and whether
    θ_RP prunes it (fewer than 3 associations: identity, NaN, pruned)."""
    if len(sel) < MIN_TRANSFORM_SIZE:
        return np.eye(4), np.full(3, np.nan), True
    T = arun(points_b[sel[:, 1]], points_a[sel[:, 0]])
    rpy = np.degrees(roll_pitch_yaw(T[:3, :3]))
    return T, rpy, bool(is_pruned(rpy, max_roll_pitch)[0])
