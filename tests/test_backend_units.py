"""Unit tests of the back-end stages on small synthetic inputs."""

import dataclasses

import numpy as np
import pytest

from vista_core.mapping import landmark_map as LM
from vista_core.matching import submaps
from vista_core.frontend import tracks as T
from vista_core.evaluation.protocol import footprint_iou, map_accuracy, pr_curve, recall_at_precision
from vista_core.data.geometry import make_pose, rot_z
from vista_core.params import MappingParams, ParameterError, SubmapParams, VistaParams
from vista_core.matching.registration import arun, transform_error
from vista_core.matching.clipper_reference import match_submaps
from vista_core.mapping.triangulation import (BEHIND, DEGENERATE, LOW_PARALLAX, OK, REPROJECTION, TOO_FEW, dlt,
                                              triangulate_track)
from vista_core.simulation.trajectories import camera_rotation


def _random_map(n=40, seed=0):
    rng = np.random.default_rng(seed)
    mu = rng.uniform(-3, 3, (n, 3))
    a = rng.normal(size=(n, 3, 3)) * 0.05
    cov = a @ np.swapaxes(a, 1, 2) + 1e-4 * np.eye(3)
    return LM.LandmarkMap(np.arange(1, n + 1, dtype=np.uint32), mu, cov, rng.integers(3, 90, n),
                          np.arange(n) + 100, rng.integers(0, 50, n), rng.integers(50, 99, n), {"sequence": "/x"})


def test_map_round_trip_is_compact(tmp_path):
    m = _random_map()
    size = LM.save(m, tmp_path / "m.vmap")
    back = LM.load(tmp_path / "m.vmap")
    assert np.allclose(back.mu, m.mu, atol=1e-5) and np.allclose(back.cov, m.cov, atol=1e-7)
    assert np.array_equal(back.ids, m.ids) and np.array_equal(back.n_obs, m.n_obs)
    assert back.meta["sequence"] == "/x"
    assert size <= 64 * len(m) + 200  # 60 bytes per landmark plus the header
    assert np.all(np.isnan(back.sizes))  # this map has no sizes: unknown for every landmark
    sized = LM.LandmarkMap(m.ids, m.mu, m.cov, m.n_obs, m.track, m.first_frame, m.last_frame, m.meta,
                           np.linspace(0.05, 2.0, len(m)))
    LM.save(sized, tmp_path / "s.vmap")
    assert np.allclose(LM.load(tmp_path / "s.vmap").sizes, sized.size, rtol=1e-6)


def test_version_1_maps_still_load(tmp_path):
    """Maps written before sizes were stored (56-byte records) load with every size unknown."""
    import json as _json
    import struct
    import zlib
    m = _random_map()
    rec = np.zeros(len(m), LM.RECORD_V1)
    rec["id"], rec["track"], rec["first_frame"], rec["last_frame"] = m.ids, m.track, m.first_frame, m.last_frame
    rec["n_obs"], rec["mu"] = m.n_obs, m.mu
    rec["cov"] = m.cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    header = _json.dumps({**m.meta, "count": len(m), "frame": "odometry"}).encode()
    body = LM.MAGIC + struct.pack("<II", 1, len(header)) + header + rec.tobytes()
    (tmp_path / "v1.vmap").write_bytes(body + struct.pack("<I", zlib.crc32(body)))
    back = LM.load(tmp_path / "v1.vmap")
    assert back.size is None and np.all(np.isnan(back.sizes)) and np.allclose(back.mu, m.mu, atol=1e-5)


@pytest.mark.parametrize("damage, message", [
    (lambda b: b[:-10], "checksum|expected"),
    (lambda b: b[:40] + bytes([b[40] ^ 0xFF]) + b[41:], "checksum"),
    (lambda b: b"NOTAMAP!" + b[8:], "bad magic"),
    (lambda b: b"", "bad magic"),
])
def test_damaged_or_tampered_maps_are_refused(tmp_path, damage, message):
    path = tmp_path / "m.vmap"
    LM.save(_random_map(), path)
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(LM.MapFormatError, match=message) as info:
        LM.load(path)
    assert "m.vmap" in str(info.value)


def test_non_positive_definite_covariance_is_refused(tmp_path):
    m = _random_map()
    cov = m.cov.copy()
    cov[3] = np.diag([1.0, -1.0, 1.0])
    bad = LM.LandmarkMap(m.ids, m.mu, cov, m.n_obs, m.track, m.first_frame, m.last_frame, {})
    LM.save(bad, tmp_path / "bad.vmap")  # writing does not judge; reading does
    with pytest.raises(LM.MapFormatError, match="landmark 4 is not positive definite"):
        LM.load(tmp_path / "bad.vmap")


def test_exports(tmp_path):
    import trimesh
    m = _random_map(10)
    LM.export_ply(m, tmp_path / "m.ply")
    LM.export_ellipsoids_glb(m, tmp_path / "m.glb")
    cloud = trimesh.load(tmp_path / "m.ply")
    assert np.allclose(np.asarray(cloud.vertices), m.mu, atol=1e-5)
    scene = trimesh.load(tmp_path / "m.glb")
    mesh = list(scene.geometry.values())[0] if hasattr(scene, "geometry") else scene
    assert len(mesh.vertices) == 10 * 42
    # each ellipsoid's vertices lie at 2 sigma of its covariance
    v = np.asarray(mesh.vertices)[:42]
    d = np.einsum("ni,ij,nj->n", v - m.mu[0], np.linalg.inv(m.cov[0]), v - m.mu[0])
    assert np.allclose(np.sqrt(d), 2.0, atol=1e-3)


def test_tracks_round_trip_and_refusals(tmp_path):
    tr = T.from_detections([5, 5, 7, 5, 7], [2, 0, 1, 1, 4], np.arange(10).reshape(5, 2), [10, 11, 12, 13, 14],
                           {5: 9}, {"tracker": "test"})
    assert tr.track_id.tolist() == [5, 7] and tr.lengths.tolist() == [3, 2]
    frames, uv = tr.detections(0)
    assert frames.tolist() == [0, 1, 2] and uv[0].tolist() == [2, 3]
    T.save(tr, tmp_path / "t.npz")
    back = T.load(tmp_path / "t.npz")
    assert np.array_equal(back.uv, tr.uv) and back.source_id.tolist() == [9, 0] and back.meta["tracker"] == "test"
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(T.TrackFormatError, match="bad.npz"):
        T.load(tmp_path / "bad.npz")
    sub = tr.select(np.array([False, True]))
    assert sub.track_id.tolist() == [7] and sub.detections(0)[0].tolist() == [1, 4]


def test_mask_centroids():
    mask = np.zeros((20, 30), np.uint16)
    mask[5:8, 10:14] = 3      # centroid (11.5, 6)
    mask[0:4, 0:2] = 9        # touches the border
    ids, c, area, edge = T.mask_centroids(mask)
    assert ids.tolist() == [3, 9]
    assert np.allclose(c[0], [11.5, 6.0]) and area.tolist() == [12, 8] and edge.tolist() == [False, True]


# ----------------------------------------------------------------------------- triangulation

def _cameras(n=12, height=3.0, span=2.0):
    xs = np.linspace(-span / 2, span / 2, n)
    pos = np.stack([xs, np.zeros(n), np.full(n, height)], 1)
    return make_pose(camera_rotation(np.zeros(n), 0.0), pos)


K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _project(poses, x):
    t_cw = np.linalg.inv(poses)
    pc = t_cw[:, :3, :3] @ x + t_cw[:, :3, 3]
    uvw = pc @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def test_triangulation_recovers_a_point_with_a_sensible_covariance():
    poses = _cameras()
    x = np.array([0.3, -0.2, 0.1])
    rng = np.random.default_rng(0)
    uv = _project(poses, x) + rng.normal(0, 1.0, (len(poses), 2))
    assert np.linalg.norm(dlt(poses, K, _project(poses, x)) - x) < 1e-9
    status, mu, cov, chi2 = triangulate_track(poses, K, uv, MappingParams(pixel_sigma=1.0))
    assert status == OK
    assert np.linalg.norm(mu - x) < 0.05
    w = np.linalg.eigvalsh(cov)
    assert np.all(w > 0) and np.sqrt(w.max()) < 0.1
    # depth is the least certain direction from a nadir camera
    assert cov[2, 2] > cov[0, 0]


def test_triangulation_discards_bad_tracks():
    prm = MappingParams(min_parallax=2.0)
    poses = _cameras()
    x = np.array([0.0, 0.0, 0.0])
    uv = _project(poses, x)
    assert triangulate_track(poses[:2], K, uv[:2], prm)[0] == TOO_FEW
    still = np.repeat(poses[:1], 6, axis=0)
    assert triangulate_track(still, K, np.repeat(uv[:1], 6, axis=0), prm)[0] in (DEGENERATE, LOW_PARALLAX)
    # a moving object: detections that fit no static point
    moving = uv + np.linspace(0, 120, len(uv))[:, None] * np.array([[1.0, 0.3]])
    assert triangulate_track(poses, K, moving, prm)[0] in (REPROJECTION, BEHIND)
    # rays that meet behind the cameras
    behind = _project(poses, np.array([0.0, 0.0, 6.0]) * 0 + np.array([0, 0, 2.9]))
    flipped = 2 * np.array([320.0, 240.0]) - behind
    assert triangulate_track(poses, K, flipped, prm)[0] in (BEHIND, DEGENERATE, REPROJECTION)


# ----------------------------------------------------------------------------- submaps

def test_mahalanobis_filter_keeps_the_percentile():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 1, (1000, 3))
    pts[:10] += 50  # far outliers
    keep = submaps.mahalanobis_inliers(pts, 95.0)
    assert abs(keep.mean() - 0.95) < 0.002
    assert not keep[:10].any()


def test_submap_windows():
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(0, 10, (2000, 2)), np.zeros(2000)])
    prm = SubmapParams(inlier_percentile=100.0, window_size=2.0, window_step=1.0, max_landmarks=50)
    s = submaps.build(pts, prm)
    assert len(s) > 60
    for c, m in zip(s.centers, s.members):
        assert 3 <= len(m) <= 50
        assert np.all(np.abs(pts[m, :2] - c) <= 1.0 + 1e-9)
        # the n_max kept are the closest to the centre among those in the window
        inside = np.flatnonzero(np.all(np.abs(pts[:, :2] - c) <= 1.0, axis=1))
        d_in = np.linalg.norm(pts[inside, :2] - c, axis=1)
        assert np.linalg.norm(pts[m, :2] - c, axis=1).max() <= np.sort(d_in)[len(m) - 1] + 1e-12
    steps = np.diff(np.unique(s.centers[:, 0]))
    assert np.allclose(steps[steps < 1.5], 1.0)
    ids = np.arange(2000)[::-1]
    s2 = submaps.by_id_order(pts, ids, prm)
    assert all(len(m) <= 50 for m in s2.members) and len(s2) >= 2000 // 25 - 2


def test_uncertain_landmarks_are_kept_out_of_omega_and_the_windows():
    """The certainty gate: a landmark whose largest σ exceeds max_sigma_fraction x w is in no window, and Ω
    is the one of the certain landmarks alone (the same submaps as a map without the uncertain ones)."""
    from vista_core.mapping.landmark_map import LandmarkMap
    rng = np.random.default_rng(11)
    n = 600
    pts = np.column_stack([rng.uniform(0, 8, (n, 2)), rng.normal(0, 0.3, n)])
    sd = rng.uniform(0.05, 0.4, n)
    sd[:40] = rng.uniform(1.01, 6.0, 40)            # beyond w/2 = 1 m
    pts[:40] += rng.normal(0, 3, (40, 3))           # and scattered, as such landmarks are
    axes = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    cov = np.einsum("nij,nj,nkj->nik", axes, np.column_stack([sd ** 2, (0.5 * sd) ** 2, (0.2 * sd) ** 2]), axes)
    m = LandmarkMap(np.arange(n, dtype=np.uint32), pts, cov, np.full(n, 5), np.arange(n), np.zeros(n, int),
                    np.zeros(n, int))
    assert np.allclose(m.sigma_max, sd)
    prm = SubmapParams(window_size=2.0, window_step=1.0, max_sigma_fraction=0.5)
    gated = submaps.build(m.mu, prm, 0.0, m.sigma_max)
    assert not gated.inliers[:40].any()
    assert not np.isin(np.arange(40), np.concatenate(gated.members)).any()
    alone = submaps.build(pts[40:], prm)            # the certain ones as a map of their own
    assert np.array_equal(gated.inliers[40:], alone.inliers)
    assert len(gated) == len(alone) and np.array_equal(gated.centers, alone.centers)
    assert all(np.array_equal(g, a + 40) for g, a in zip(gated.members, alone.members))
    # 0 turns the gate off, as does a map without covariances; the SOS-Match baseline's submaps gate alike
    off = submaps.build(m.mu, dataclasses.replace(prm, max_sigma_fraction=0.0), 0.0, m.sigma_max)
    assert np.array_equal(off.inliers, submaps.build(m.mu, prm).inliers) and off.inliers[:40].any()
    assert not submaps.by_id_order(m.mu, m.ids, prm, 0.0, m.sigma_max).inliers[:40].any()
    with pytest.raises(ValueError, match="40 standard deviations for 600 landmarks"):
        submaps.build(m.mu, prm, 0.0, m.sigma_max[:40])


def test_frame_anchored_grids_coincide_for_maps_in_one_frame():
    """Two maps in one odometry frame, covering different parts: on the frame's grid their windows
    are the same squares; on each map's own extent they are offset by the maps' different corners."""
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(0, 10, (3000, 2)), np.zeros(3000)])
    a, b = pts[pts[:, 0] < 7.3], pts[pts[:, 0] > 2.6]
    for origin, coincide in (("frame", True), ("extent", False)):
        prm = SubmapParams(inlier_percentile=100.0, window_size=2.0, window_step=1.0, grid_origin=origin)
        ca, cb = submaps.build(a, prm).centers, submaps.build(b, prm).centers
        both = cb[cb[:, 0] <= ca[:, 0].max()]  # b's windows over the part a covers too
        assert len(both) > 20
        shared = (np.abs(both[:, None, :] - ca[None, :, :]).max(-1) < 1e-9).any(1)
        assert shared.all() if coincide else not shared.any(), origin
        if origin == "frame":
            assert np.allclose(ca, np.round(ca))  # multiples of α = 1 m in the frame
            assert np.allclose(cb, np.round(cb))
    with pytest.raises(ParameterError):
        SubmapParams(grid_origin="map")


def test_sparse_maps_give_no_submaps():
    pts = np.array([[0, 0, 0], [5, 5, 0], [9, 0, 0]], float)
    s = submaps.build(pts, SubmapParams(inlier_percentile=100.0))
    assert len(s) == 0


# ----------------------------------------------------------------------------- registration, search

def test_arun_recovers_a_transform_and_fixes_reflections():
    rng = np.random.default_rng(4)
    src = rng.uniform(-1, 1, (20, 3))
    src[:, 2] = 0.0  # planar, where the SVD solution can be a reflection
    t = make_pose(rot_z(0.7) @ np.array([[1, 0, 0], [0, np.cos(0.05), -np.sin(0.05)], [0, np.sin(0.05), np.cos(0.05)]]),
                  [1.0, -2.0, 0.5])
    dst = src @ t[:3, :3].T + t[:3, 3]
    est = arun(src, dst)
    assert np.allclose(est, t, atol=1e-9)
    assert np.linalg.det(est[:3, :3]) > 0
    rpy, trans = transform_error(est, t)
    assert rpy.max() < 1e-6 and trans < 1e-9
    with pytest.raises(ValueError):
        arun(src[:2], dst[:2])


def test_matching_two_views_of_the_same_submap():
    rng = np.random.default_rng(5)
    pa = np.column_stack([rng.uniform(-1, 1, (40, 2)), rng.uniform(0, 0.3, 40)])
    t = make_pose(rot_z(1.1), [4.0, -3.0, 0.2])
    pb_all = (pa - t[:3, 3]) @ t[:3, :3]           # the same landmarks in B's frame
    pb = np.vstack([pb_all[:25] + rng.normal(0, 0.01, (25, 3)), rng.uniform(-2, 2, (15, 3))])
    r = match_submaps(pa, pb, VistaParams())
    assert r.size >= 15 and not r.pruned  # γ = 0.2 m keeps close pairs from being chosen together
    rpy, trans = transform_error(r.T_ab, t)
    assert rpy.max() < 2 and trans < 0.1
    assert np.all(r.assoc[:, 0] == r.assoc[:, 1])


# ----------------------------------------------------------------------------- evaluation

def test_pr_curve_and_recall_at_precision():
    size = np.array([10, 9, 8, 7, 6, 5, 2])
    pruned = np.array([0, 0, 0, 0, 0, 1, 0], bool)
    correct = np.array([1, 1, 1, 0, 1, 1, 0], bool)
    relevant = np.array([1, 1, 0, 1, 1, 1, 0], bool)
    curve = pr_curve(size, pruned, correct, relevant)
    at = {c["s_max"]: c for c in curve}
    assert at[7]["hypotheses"] == 3 and at[7]["precision"] == 1.0 and at[7]["recall"] == 2 / 5
    assert at[5]["precision"] == 0.8 and at[5]["recall"] == 3 / 5
    assert recall_at_precision(curve, 1.0) == 2 / 5
    assert recall_at_precision(curve, 0.8) == 3 / 5
    assert recall_at_precision(pr_curve(size, np.ones(7, bool), correct, relevant), 0.9) == 0.0


def test_footprint_iou_and_map_accuracy():
    sq = lambda x, y, s: np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], np.float32)
    iou = footprint_iou([sq(0, 0, 2)], [sq(1, 0, 2), sq(5, 5, 1), sq(0, 0, 2)], np.array([0, 0, 0]), np.array([0, 1, 2]))
    assert np.allclose(iou, [1 / 3, 0.0, 1.0])
    objects = np.array([[0, 0, 0], [1, 0, 0], [5, 5, 0]], float)
    lms = np.array([[0.1, 0, 0.5], [1.0, 0.3, 0.0]])
    acc = map_accuracy(lms, objects)
    assert acc["objects_within_0.2m_xy"] == pytest.approx(1 / 3)
    assert acc["rmse_xy_m"] == pytest.approx(np.sqrt((0.01 + 0.09) / 2))
    assert acc["rmse_m"] == pytest.approx(np.sqrt((0.01 + 0.25 + 0.09) / 2))


def test_footprint_iou_of_rotated_and_disjoint_hulls():
    from vista_core.evaluation.protocol import convex_hull
    rng = np.random.default_rng(7)
    pts = rng.uniform(0, 1, (200, 2))
    ang = 0.6
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    a = convex_hull(pts)
    b = convex_hull((pts - 0.5) @ rot.T + 0.5)
    c = convex_hull(pts + [5, 5])
    iou = footprint_iou([a], [a, b, c], np.zeros(3, int), np.arange(3))
    assert iou[0] == pytest.approx(1.0)
    assert 0.6 < iou[1] < 0.95 and iou[2] == 0.0
    assert np.all(iou <= 1.0)
