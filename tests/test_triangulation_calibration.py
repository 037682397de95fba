"""The noise model and the parallax gate of the triangulation: calibrated covariances on synthetic tracks."""

import numpy as np

from vista_core.data.geometry import make_pose
from vista_core.evaluation.landmarks import calibration
from vista_core.mapping.triangulation import (LOW_PARALLAX, OK, REPROJECTION, calibrate_noise, subtended_angle,
                                              triangulate_track)
from vista_core.params import MappingParams

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _cameras(n: int, baseline: float) -> np.ndarray:
    """Cameras along x at the origin's height 0, looking along +z."""
    pos = np.column_stack([np.linspace(-baseline / 2, baseline / 2, n), np.zeros(n), np.zeros(n)])
    return make_pose(np.repeat(np.eye(3)[None], n, axis=0), pos)


def _project(poses, x):
    t_cw = np.linalg.inv(poses)
    pc = t_cw[:, :3, :3] @ x + t_cw[:, :3, 3]
    uvw = pc @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def _solve(prm: MappingParams, noise_px: float, tracks: int = 150, seed: int = 3):
    rng = np.random.default_rng(seed)
    poses = _cameras(8, 1.0)
    out, truth = [], []
    for _ in range(tracks):
        x = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(4, 8)])
        uv = _project(poses, x) + rng.normal(0, noise_px, (len(poses), 2))
        out.append(triangulate_track(poses, K, uv, prm))
        truth.append(x)
    status = np.array([o[0] for o in out], np.int8)
    mu = np.array([o[1] for o in out])
    cov = np.array([o[2] for o in out])
    chi2 = np.array([o[3] for o in out])
    dof = np.full(len(out), 2 * 8 - 3, float)
    status, cov, chi2, sigma, seq = calibrate_noise(status, cov, chi2, dof, prm)
    ok = status == OK
    centres = np.repeat(poses[:, :3, 3].mean(axis=0)[None], ok.sum(), axis=0)
    return status, seq, calibration(mu[ok], cov[ok], np.array(truth)[ok], centres)


def test_estimated_noise_calibrates_what_a_fixed_sigma_overstates():
    fixed = MappingParams(pixel_sigma=1.0, noise_model="fixed")
    status, seq, cal = _solve(fixed, noise_px=4.0)
    # 4 px noise against an assumed 1 px: most tracks fail the gate
    assert (status == REPROJECTION).mean() > 0.5
    for model in ("sequence", "track"):
        status, seq, cal = _solve(MappingParams(pixel_sigma=1.0, noise_model=model), noise_px=4.0)
        assert 3.4 < seq < 4.6, seq
        assert (status == OK).mean() > 0.95
        assert 0.88 < cal["calibration"]["within_2_sigma"] <= 1.0
        assert 0.55 < cal["calibration"]["within_1_sigma"] < 0.82
        assert 1.5 < cal["calibration"]["nees_median"] < 3.5


def test_estimated_noise_never_falls_below_the_floor():
    status, seq, cal = _solve(MappingParams(pixel_sigma=2.0, noise_model="track"), noise_px=0.5)
    assert seq == 2.0 and (status == OK).all()
    # a floor above the noise: conservative, never overconfident
    assert cal["calibration"]["within_2_sigma"] == 1.0


def test_parallax_is_the_angle_the_camera_centres_subtend():
    centres = np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.0, 0, 0]])
    assert abs(subtended_angle(centres, np.array([0, 0, 0.5])) - 90.0) < 1e-9
    assert abs(subtended_angle(centres, np.array([0, 0, 0.5 / np.tan(np.radians(1.0))])) - 2.0) < 1e-6
    # 2 cm of baseline at 5 m: 0.23 deg; the noisy rays' spread could exceed 2 deg, the geometry does not
    poses = _cameras(10, 0.02)
    x = np.array([0.0, 0.0, 5.0])
    noisy = _project(poses, x) + np.random.default_rng(0).normal(0, 12.0, (10, 2))
    assert triangulate_track(poses, K, noisy, MappingParams(min_parallax=2.0))[0] == LOW_PARALLAX
    assert triangulate_track(poses, K, noisy, MappingParams(min_parallax=0.0))[0] != LOW_PARALLAX
