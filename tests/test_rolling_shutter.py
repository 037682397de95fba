"""Rolling shutter: poses at each row's read time, and the readout recovered from the tracks; the camera centre's
offset from the poses', estimated the same way, widening the covariances to cover the error it causes."""

import dataclasses
import json

import numpy as np
import pytest

from vista_core.data.geometry import interpolate_poses, make_pose, rolling_shutter_poses
from vista_core.data.sequence import Camera, DatasetError, read_camera
from vista_core.frontend.tracks import from_detections
from vista_core.evaluation.landmarks import calibration
from vista_core.mapping.triangulation import (OK, ImageTiming, estimate_mount, estimate_timing, mounted_poses,
                                              triangulate_tracks)
from vista_core.params import VistaParams, preset
from scipy.spatial.transform import Rotation

CAM = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
FPS = 30.0


def trajectory(n: int = 24, omega: float = 1.2, seed: int = 0):
    """A hand-held camera at 1 m from a scene, turning in yaw, pitch and roll (about ``omega`` rad/s) with a
    small sway (a few cm), looking along +z."""
    t = np.arange(n) / FPS
    angles = np.stack([0.35 * np.sin(omega * t), 0.2 * np.sin(1.7 * omega * t + seed), 0.15 * np.cos(1.3 * omega * t)], 1)
    rot = Rotation.from_euler("yxz", angles).as_matrix()
    pos = np.stack([0.04 * np.sin(2.1 * t), 0.01 * np.cos(1.3 * t), 0.02 * t], 1)
    return t, make_pose(rot, pos)


def observe(points, t, poses, readout, offset=0.0, mount=(0.0,) * 6):
    """Each point's pixel in every frame, projected with the pose at the time its row was read (``offset`` after
    the frame's timestamp for its middle row), by cameras on ``mount`` (camera frame: m, rad) against the poses."""
    track, frame, uv = [], [], []
    ones = np.ones((len(points), 1))
    for k in range(len(t)):
        v = np.full(len(points), 240.0)
        for _ in range(5):  # the row decides the time, the time the row
            T = mounted_poses(rolling_shutter_poses(t, poses, np.full(len(points), k), v, CAM.height, readout, offset),
                              np.array(mount))
            pc = np.einsum("nij,nj->ni", np.linalg.inv(T), np.hstack([points, ones]))[:, :3]
            px = pc @ CAM.K.T
            u_, v = px[:, 0] / px[:, 2], px[:, 1] / px[:, 2]
        seen = (pc[:, 2] > 0) & (u_ >= 0) & (u_ < 640) & (v >= 0) & (v < 480)
        track += list(np.flatnonzero(seen) + 1)
        frame += [k] * int(seen.sum())
        uv += list(zip(u_[seen], v[seen]))
    return from_detections(np.array(track), np.array(frame), np.array(uv), np.full(len(track), 400))


def scene(n: int = 40, seed: int = 1):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.4, 0.4, n), rng.uniform(0.8, 1.5, n)], 1)


def test_interpolation_hits_the_samples_and_halves_between_them():
    t, poses = trajectory(5)
    assert np.allclose(interpolate_poses(t, poses, t), poses, atol=1e-12)
    mid = interpolate_poses(t, poses, np.array([(t[1] + t[2]) / 2]))[0]
    assert np.allclose(mid[:3, 3], (poses[1, :3, 3] + poses[2, :3, 3]) / 2)
    half = Rotation.from_matrix(poses[1, :3, :3].T @ mid[:3, :3]).magnitude()
    full = Rotation.from_matrix(poses[1, :3, :3].T @ poses[2, :3, :3]).magnitude()
    assert half == pytest.approx(full / 2, rel=1e-9)
    assert np.allclose(rolling_shutter_poses(t, poses, np.array([0, 3]), np.array([0.0, 479.0]), 480, 0.0),
                       poses[[0, 3]])


def test_the_readout_is_recovered_and_modelling_it_removes_the_depth_bias():
    t, poses = trajectory()
    points = scene()
    tracks = observe(points, t, poses, readout=0.030)
    prm = dataclasses.replace(VistaParams().mapping, pixel_sigma=0.5)
    timing, searches = estimate_timing(tracks, poses, CAM, t, prm)
    step = 1.5 / 15 / FPS
    assert abs(timing.readout_s - 0.030) <= step, searches
    # the offset is the mean detection row's, which a readout alone moves by (centre - 1/2) * readout
    assert abs(timing.offset_s - (timing.row_centre - 0.5) * 0.030) <= 1.0 / 16 / FPS, searches
    assert 0.0 <= timing.readout_sigma_s <= step
    readout = timing.readout_s
    errors = {}
    for name, r in (("global", 0.0), ("rolling", readout)):
        res = triangulate_tracks(tracks, poses, dataclasses.replace(CAM, readout_s=r), prm, timestamps=t)
        assert res.timing == ImageTiming(0.0, r)   # camera.json's readout is taken as exact
        ok = res.status == OK
        truth = points[tracks.track_id - 1]
        errors[name] = np.median(np.linalg.norm(res.position[ok] - truth[ok], axis=1))
    assert errors["rolling"] < 0.2 * errors["global"], errors


def test_an_estimated_readout_widens_the_covariances_by_its_own_uncertainty():
    t, poses = trajectory(seed=4)
    points = scene(seed=5)
    rng = np.random.default_rng(6)
    tracks = observe(points, t, poses, readout=0.030)
    tracks = dataclasses.replace(tracks, uv=(tracks.uv + rng.normal(0, 1.0, tracks.uv.shape)).astype(np.float32))
    prm = dataclasses.replace(VistaParams().mapping, pixel_sigma=1.0, noise_model="fixed")
    est = triangulate_tracks(tracks, poses, CAM, dataclasses.replace(prm, image_timing="estimate"), timestamps=t)
    assert est.timing.readout_sigma_s > 0
    # the same timing given as known: same solutions, narrower covariances
    known = triangulate_tracks(tracks, poses, CAM, prm, timestamps=t,
                               timing=ImageTiming(est.timing.offset_s, est.timing.readout_s,
                                                  row_centre=est.timing.row_centre))
    ok = (est.status == OK) & (known.status == OK)
    assert ok.sum() > 25
    assert np.allclose(est.position[ok], known.position[ok], atol=1e-9)
    extra = est.covariance[ok] - known.covariance[ok]
    assert np.all(np.linalg.eigvalsh(extra)[:, 0] > -1e-12)          # only ever adds
    assert np.median(np.trace(extra, axis1=1, axis2=2)) > 0
    summary = est.summary()["image_timing"]
    assert summary["mode"] == "estimate" and summary["readout_sigma_s"] > 0
    assert len(summary["search"]["readout"]) == 16 and len(summary["search"]["offset"]) == 17


def test_an_image_time_offset_is_recovered():
    t, poses = trajectory(seed=7)
    late = 0.25 / FPS                                      # each image was seen 8.3 ms after its timestamp
    tracks = observe(scene(seed=8), t, poses, readout=0.0, offset=late)
    timing, searches = estimate_timing(tracks, poses, CAM, t, dataclasses.replace(VistaParams().mapping, pixel_sigma=0.5))
    # the offset is the mean detection row's: with no readout, the images' own
    assert abs(timing.offset_s - late) <= 1.0 / 16 / FPS, searches
    assert timing.readout_s <= 1.5 / 15 / FPS


def test_a_global_shutter_is_estimated_as_one():
    t, poses = trajectory(seed=2)
    tracks = observe(scene(seed=3), t, poses, readout=0.0)
    timing, _ = estimate_timing(tracks, poses, CAM, t, dataclasses.replace(VistaParams().mapping, pixel_sigma=0.5))
    assert timing.readout_s <= 0.5 / 15 / FPS and abs(timing.offset_s) <= 1.0 / 16 / FPS


def test_camera_json_readout_is_validated(tmp_path):
    base = {"model": "pinhole", "width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240}
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({**base, "readout_s": 0.03}))
    assert read_camera(path).readout_s == 0.03
    assert read_camera(path).to_json()["readout_s"] == 0.03
    for bad in (-0.01, 5.0, "fast", float("nan")):
        path.write_text(json.dumps({**base, "readout_s": bad}).replace("NaN", "NaN"))
        with pytest.raises(DatasetError, match="readout_s"):
            read_camera(path)


def test_presets():
    assert VistaParams().mapping.image_timing == "camera"
    assert preset("desk").mapping.image_timing == "estimate"
    # the mount is estimated for the desk only: the room, field and experiment presets keep the poses' cameras
    assert preset("desk").mapping.camera_mount == "estimate"
    assert all(preset(name).mapping.camera_mount == "pose" for name in ("room", "field", "forest", "exp0", "exp1"))


@pytest.mark.parametrize("axis, error", [(2, -0.012), (3, np.radians(1.5))])
def test_a_camera_mount_off_the_poses_is_found_and_its_error_covered(axis, error):
    """A mount the poses do not know (the optical centre 12 mm behind the pose's, or the camera turned 1.5° about
    its x axis, as a hand-eye calibration error would leave them) biases every track along its ray alike, which no
    track's residuals show; the search over the longest tracks finds an offset as large, and carrying it widens the
    covariances until they cover the error, while the landmarks stay where the poses put them."""
    t, poses = trajectory(n=30, seed=9)
    points = scene(n=60, seed=10)
    rng = np.random.default_rng(11)
    tracks = observe(points, t, poses, readout=0.0, mount=np.eye(6)[axis] * error)
    tracks = dataclasses.replace(tracks, uv=(tracks.uv + rng.normal(0, 0.3, tracks.uv.shape)).astype(np.float32))
    prm = dataclasses.replace(VistaParams().mapping, pixel_sigma=0.3, noise_model="track", chi2_quantile=1 - 1e-9)
    mount, searches = estimate_mount(tracks, poses, CAM, t, ImageTiming(), prm, workers=1)
    # on so short a path the axes trade off (a turn about x against a shift along y), so the error may be found on
    # another axis: what counts is that the uncertainty carried covers what it does to the landmarks (below)
    assert np.max(mount.uncertainty) > 0, mount
    results = {mode: triangulate_tracks(tracks, poses, CAM, dataclasses.replace(prm, camera_mount=mode), workers=1,
                                        timestamps=t) for mode in ("pose", "estimate")}
    assert results["estimate"].mount == mount
    ok = (results["pose"].status == OK) & (results["estimate"].status == OK)
    assert ok.sum() > 30
    assert np.allclose(results["pose"].position[ok], results["estimate"].position[ok], atol=1e-9)
    truth = points[tracks.track_id - 1][ok]
    centres = np.array([poses[tracks.detections(i)[0], :3, 3].mean(axis=0) for i in np.flatnonzero(ok)])
    cal = {mode: calibration(r.position[ok], r.covariance[ok], truth, centres)["calibration"]
           for mode, r in results.items()}
    assert cal["pose"]["within_2_sigma"] < 0.5, cal
    assert cal["estimate"]["within_2_sigma"] >= 0.9, cal
    # the same cameras on the poses exactly: the search widens the covariances by its own standard errors only,
    # conservative (here NEES median 0.44 against 2.37), never overconfident
    exact = observe(points, t, poses, readout=0.0)
    exact = dataclasses.replace(exact, uv=(exact.uv + rng.normal(0, 0.3, exact.uv.shape)).astype(np.float32))
    res = triangulate_tracks(exact, poses, CAM, dataclasses.replace(prm, camera_mount="estimate"), workers=1,
                             timestamps=t)
    ok = res.status == OK
    centres = np.array([poses[exact.detections(i)[0], :3, 3].mean(axis=0) for i in np.flatnonzero(ok)])
    zero = calibration(res.position[ok], res.covariance[ok], points[exact.track_id - 1][ok], centres)["calibration"]
    assert zero["within_2_sigma"] >= 0.9 and zero["nees_median"] > 0.3, zero
    summary = results["estimate"].summary()["camera_mount"]
    assert summary["mode"] == "estimate" and all(len(v) == 17 for v in summary["search"].values())
    assert results["pose"].summary()["camera_mount"]["mode"] == "pose" and results["pose"].mount is None
