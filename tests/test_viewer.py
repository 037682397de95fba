"""The inspector without a browser: scene arrays, incremental re-matching, the app's state and bad states."""

import json
import shutil
import socket

import numpy as np
import pytest

from vista_core.matching import submaps as SM
from vista_core.geometry import make_pose, rot_z
from vista_core.mapping.landmark_map import ellipsoid_instances
from vista_core.params import VistaParams
from vista_core.matching.rematch import Cancelled, Rematcher
from vista_core.matching.match_files import load_match
from vista_core.matching.search import search
from vista_viewer import scene as S


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- scene arrays

def test_track_colors_are_stable_and_distinct():
    c = S.track_colors(np.arange(1, 201))
    assert c.shape == (200, 3) and c.dtype == np.uint8
    assert np.array_equal(S.track_colors([7]), c[6:7])
    assert len({tuple(x) for x in c}) > 150


def test_mask_overlay_tints_masks_only_and_outlines_the_selection():
    rgb = np.full((60, 80, 3), 100, np.uint8)
    labels = np.zeros((60, 80), np.int32)
    labels[10:30, 10:40] = 5
    out = S.mask_overlay(rgb, labels, selected=5, path=np.array([[5.0, 50.0], [70.0, 50.0]]))
    assert not np.array_equal(out[50, 30], rgb[50, 30])        # the trail
    assert np.array_equal(out[5, 75], rgb[5, 75])              # untouched background
    assert not np.array_equal(out[20, 12], rgb[20, 12])        # tinted mask
    assert np.all(out[10, 25] == 255)                          # white outline of the selection
    assert np.array_equal(rgb, np.full((60, 80, 3), 100, np.uint8))  # input unchanged


def test_window_boxes_and_correspondence_segments():
    segs = S.window_boxes(np.array([[0.0, 0.0], [3.0, 1.0]]), 2.0, (0.0, 0.5))
    assert segs.shape == (24, 2, 3)
    first = segs[:12].reshape(-1, 3)
    assert np.allclose(first.min(0), [-1, -1, 0]) and np.allclose(first.max(0), [1, 1, 0.5])
    T = make_pose(rot_z(np.pi / 2), np.array([1.0, 0, 0]))
    lines = S.correspondence_segments(np.zeros((1, 3)), np.array([[1.0, 0, 0]]), T)
    assert np.allclose(lines[0, 1], [1, 1, 0])
    assert S.window_boxes(np.zeros((0, 2)), 2.0, (0, 1)).shape == (0, 2, 3)


def test_beside_transform_separates_the_maps():
    a = np.random.default_rng(0).uniform(0, 5, (50, 3))
    T = S.beside_transform(a, a)
    assert S.transform_points(T, a)[:, 0].min() >= a[:, 0].max() + 1.9


def test_ellipsoid_instances_reproduce_the_covariance():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(20, 3, 3))
    cov = m @ m.transpose(0, 2, 1) + 0.01 * np.eye(3)
    wxyz, radii = ellipsoid_instances(cov, 2.0)
    from vista_core.geometry import quat_to_matrix
    r = quat_to_matrix(wxyz[:, [1, 2, 3, 0]])
    rebuilt = r @ (radii[:, :, None] ** 2 * np.eye(3)) @ r.transpose(0, 2, 1)
    assert np.allclose(rebuilt, 4.0 * cov, atol=1e-9)


# ----------------------------------------------------------------------------- incremental re-matching

@pytest.fixture(scope="module")
def two_maps():
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 6, 120), rng.uniform(0, 6, 120), rng.uniform(0, 0.3, 120)])
    T = make_pose(rot_z(0.7), np.array([2.0, -1.0, 0.0]))
    b = (a - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.01, a.shape)  # B's frame: a = T b
    params = VistaParams().replace(submaps={"max_landmarks": 12, "window_size": 2.0, "window_step": 1.5})
    return a, b, params


def test_rematcher_matches_the_search_and_reuses_pairs(two_maps):
    a, b, params = two_maps
    r = Rematcher(a, b, workers=1)
    try:
        res = r.search(params)
        sa, sb = SM.build(a, params.submaps), SM.build(b, params.submaps)
        ref = search(a, b, sa, sb, params, workers=1)
        for k in ("sub_a", "sub_b", "size", "pruned", "assoc_a", "assoc_b"):
            assert np.array_equal(getattr(res.pairs, k), getattr(ref.pairs, k)), k
        assert res.info["pairs_from_cache"] == 0
        # θ_RP and S_max reuse every pair; pruning follows θ_RP
        loose = params.replace(search={"max_roll_pitch": 90.0})
        res2 = r.search(loose)
        assert res2.info["pairs_from_cache"] == res2.info["n_pairs"]
        assert res2.pairs.pruned.sum() <= res.pairs.pruned.sum()
        # γ changes every pair's graph
        res3 = r.search(params.replace(clipper={"min_pair_distance": 0.5}))
        assert res3.info["pairs_from_cache"] == 0
        # the best pair finds the true transform
        k = int(np.argmax(res.pairs.size))
        assert res.pairs.size[k] >= 5
        pair = r.match_pair(params, int(res.pairs.sub_a[k]), int(res.pairs.sub_b[k]))
        assert pair.size == res.pairs.size[k]
    finally:
        r.close()


def test_rematcher_stops_when_asked_and_seeds_from_a_saved_match(two_maps, viewer_runs):
    a, b, params = two_maps
    r = Rematcher(a, b, workers=1)
    with pytest.raises(Cancelled):
        r.search(params.replace(clipper={"sigma": 0.07}), should_stop=lambda: True)
    r.close()
    m = load_match(viewer_runs["match"])
    from vista_core.mapping.runs import load_run
    ra, rb = load_run(viewer_runs["nadir"]), load_run(viewer_runs["oblique"])
    r = Rematcher(ra.map.mu, rb.map.mu, ra.camera_tilt_deg, rb.camera_tilt_deg, workers=1)
    assert r.seed(m, viewer_runs["params"]) == len(m.pairs)
    res = r.search(viewer_runs["params"])
    assert res.info["pairs_from_cache"] == res.info["n_pairs"]
    for k in ("size", "assoc_a", "assoc_b", "pruned"):
        assert np.array_equal(getattr(res.pairs, k), getattr(m.pairs, k)), k
    r.close()


# ----------------------------------------------------------------------------- the app, no browser

@pytest.fixture
def app_factory():
    made = []

    def _make(*args, **kwargs):
        from vista_viewer.app import ViewerApp
        kwargs.setdefault("port", _free_port())
        kwargs.setdefault("workers", 1)
        app = ViewerApp(*args, **kwargs)
        made.append(app)
        assert app.wait_idle(120)
        return app

    yield _make
    for app in made:
        app.stop()


def test_app_shows_maps_tracks_and_results(viewer_runs, app_factory):
    app = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    nodes = app.node_names()
    for name in ("/map_a/landmarks", "/map_b/landmarks", "/map_a/ellipsoids", "/map_a/windows", "/map_b/windows",
                 "/map_a/trajectory", "/map_a/current_camera"):
        assert name in nodes, name
    m = load_match(viewer_runs["match"])
    p = m.pairs
    expected = int(p.hypotheses(viewer_runs["params"].search.min_correspondences).sum())
    assert app.displayed_hypotheses == expected
    assert f"hypotheses: {expected}" in app.results_md.content
    assert "recall at 100 / 90 / 80 % precision" in app.results_md.content
    # scrub frames and pick a track: its landmark, cameras and rays are drawn
    app.frame_slider.value = 20
    tracks_here = [o for o in app.track_pick.options if o != "(none)"]
    assert tracks_here
    with_landmark = [t for t in tracks_here if int(t) in app.maps[0].landmark_of]
    app.track_pick.value = with_landmark[0]
    nodes = app.node_names()
    assert "/map_a/track/landmark" in nodes and "/map_a/track/rays" in nodes
    assert f"track **{with_landmark[0]}**" in app.track_md.content
    # a pair: its lines, coloured against ground truth, and B moved by its T_AB
    assert len(app.pair_pick.options) > 1
    app.pair_pick.value = app.pair_pick.options[1]
    assert "/matches/lines" in app.node_names()
    assert "associations correct" in app.pair_md.content
    app.placement.value = "moved by the pair's T_AB"
    k = app._pair_index(app.selected_pair)
    assert np.allclose(app._place_b(), p.T_ab[k])


def test_threshold_change_recomputes_like_the_search(viewer_runs, app_factory):
    app = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    before = app.displayed_hypotheses
    app.controls["min_correspondences"].value = 2
    assert app.wait_idle(60)
    assert app.params.search.min_correspondences == 2
    assert app.displayed_hypotheses >= before
    app.controls["min_pair_distance"].value = 0.5
    assert app.wait_idle(300)
    from vista_core.mapping.runs import load_run
    ra, rb = load_run(viewer_runs["nadir"]), load_run(viewer_runs["oblique"])
    prm = viewer_runs["params"].replace(clipper={"min_pair_distance": 0.5}, search={"min_correspondences": 2})
    sa, sb = SM.build(ra.map.mu, prm.submaps, ra.camera_tilt_deg), SM.build(rb.map.mu, prm.submaps, rb.camera_tilt_deg)
    ref = search(ra.map.mu, rb.map.mu, sa, sb, prm, workers=1)
    assert app.displayed_hypotheses == int(((ref.pairs.size > 2) & ~ref.pairs.pruned).sum())


def test_bad_states_are_reported_not_fatal(viewer_runs, app_factory, tmp_path):
    app = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    app.controls["window_size"].value = 0.5
    app.controls["max_landmarks"].value = 3
    app.controls["inlier_percentile"].value = 50.0
    assert app.wait_idle(300)
    if app.result is None:
        assert "no submap" in app.status_md.content
    app.controls["min_correspondences"].value = 30  # no hypothesis at all
    assert app.wait_idle(300)
    assert app.displayed_hypotheses in (None, 0)
    # one map only
    solo = app_factory(viewer_runs["nadir"])
    assert "/map_a/windows" in solo.node_names() and "/map_b/landmarks" not in solo.node_names()
    # no ground truth: the sequence without groundtruth.json
    info = json.loads((viewer_runs["oblique"] / "run.json").read_text())
    seq = tmp_path / "seq"
    shutil.copytree(info["sequence"], seq)
    (seq / "groundtruth.json").unlink()
    run = tmp_path / "run"
    shutil.copytree(viewer_runs["oblique"], run)
    info["sequence"] = str(seq)
    (run / "run.json").write_text(json.dumps(info))
    nogt = app_factory(viewer_runs["nadir"], run, viewer_runs["match"])
    assert "precision and recall unavailable" in nogt.results_md.content
    assert nogt.displayed_hypotheses is not None


def test_demo_reuses_a_shipped_match_only_for_identical_inputs(viewer_runs, tmp_path):
    from vista_core import demo
    paths = demo.DemoPaths(tmp_path / "data")
    shutil.copytree(viewer_runs["nadir"], paths.run("nadir"))
    shutil.copytree(viewer_runs["oblique"], paths.run("oblique"))
    shutil.copytree(viewer_runs["match"], paths.match)
    params = viewer_runs["params"]
    demo.export_asset(paths, params, out=tmp_path / "assets")
    asset = tmp_path / "assets" / "match"
    map_a, map_b = paths.run("nadir") / "map.vmap", paths.run("oblique") / "map.vmap"
    assert demo.asset_match_usable(asset, map_a, map_b, params)
    assert not demo.asset_match_usable(asset, map_b, map_a, params)
    assert not demo.asset_match_usable(asset, map_a, map_b, params.replace(clipper={"sigma": 0.06}))
    # the header names the sequence's path: moving the data elsewhere keeps the asset usable
    from vista_core.mapping import landmark_map as LM
    m = LM.load(map_a)
    LM.save(LM.LandmarkMap(m.ids, m.mu, m.cov, m.n_obs, m.track, m.first_frame, m.last_frame,
                           {**m.meta, "sequence": "/elsewhere"}), map_a)
    assert demo.asset_match_usable(asset, map_a, map_b, params)
    mu = m.mu.copy()
    mu[0, 0] += 0.01
    LM.save(LM.LandmarkMap(m.ids, mu, m.cov, m.n_obs, m.track, m.first_frame, m.last_frame, m.meta), map_a)
    assert not demo.asset_match_usable(asset, map_a, map_b, params)
    map_b.write_bytes(b"damaged")
    assert not demo.asset_match_usable(asset, map_a, map_b, params)
    assert not demo.asset_match_usable(tmp_path / "nowhere", map_a, map_b, params)
