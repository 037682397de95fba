"""The inspector without a browser: scene arrays, incremental re-matching, the app's state and bad states."""

import json
import shutil
import socket
import time

import numpy as np
import pytest

from vista_core.matching import submaps as SM
from vista_core.data.geometry import make_pose, rot_z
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
    from vista_core.data.geometry import quat_to_matrix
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
    r = Rematcher.for_runs(ra, rb, workers=1)
    assert r.seed(m, viewer_runs["params"]) == len(m.pairs)
    res = r.search(viewer_runs["params"])
    assert res.info["pairs_from_cache"] == res.info["n_pairs"]
    for k in ("size", "assoc_a", "assoc_b", "pruned"):
        assert np.array_equal(getattr(res.pairs, k), getattr(m.pairs, k)), k
    r.close()


# ----------------------------------------------------------------------------- the state module, no viser

def test_recomputer_publishes_the_selected_pair_then_partial_then_complete_results(viewer_runs):
    from vista_viewer import state as ST
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    snaps = []
    rec = ST.Recomputer(data, workers=1, partial_every_s=0.2)
    rec.subscribe(snaps.append)
    try:
        assert rec.wait_idle(120)
        first = rec.latest
        assert not first.partial and first.result.info["pairs_from_cache"] == first.result.info["n_pairs"]
        k = int(first.result.pairs.ranked(1)[0])
        pair = (int(first.result.pairs.sub_a[k]), int(first.result.pairs.sub_b[k]))
        snaps.clear()
        rec.request(data.params.replace(clipper={"min_pair_distance": 0.35}), selected=pair)
        assert rec.wait_idle(300)
        kinds = [("selected" if s.result is None or (s.partial and s.progress is None) else
                  "partial" if s.partial else "complete") for s in snaps]
        assert kinds[0] == "selected" and snaps[0].selected[:2] == pair
        assert "partial" in kinds and kinds[-1] == "complete"
        parts = [s for s in snaps if s.partial and s.progress is not None]
        part = parts[-1]  # the latest partial result, with most pairs done
        assert 0 < part.progress.done < part.progress.total
        assert "re-matching:" in ST.status_text(part) and ST.results_text(data, part).startswith("**partial")
        assert part.summary["pr_curve"] and part.summary["hypotheses"] <= snaps[-1].summary["hypotheses"]
        final = snaps[-1]
        ref = search(data.maps[0].mu, data.maps[1].mu, final.result.submaps_a, final.result.submaps_b,
                     final.params, workers=1)
        assert np.array_equal(final.result.pairs.size, ref.pairs.size)
        assert "partial" not in ST.status_text(final)
    finally:
        rec.stop()


def test_recomputer_stays_responsive_under_extreme_settings(viewer_runs):
    """The sliders' worst corners (huge graphs, thousands of windows) never block a newer request."""
    from vista_viewer import state as ST
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    rec = ST.Recomputer(data, workers=2)
    try:
        assert rec.wait_idle(120)
        base = rec.latest.params
        slow = base.replace(clipper={"sigma": 0.385, "epsilon": 1.2},
                            submaps={"max_landmarks": 200, "window_size": 10.0, "window_step": 0.25})
        rec.request(slow, selected=(0, 0))
        time.sleep(3.0)  # well inside a long pair
        assert not rec.wait_idle(0.1), "the extreme settings should still be running"
        t0 = time.perf_counter()
        rec.request(base)
        assert rec.wait_idle(60)
        assert time.perf_counter() - t0 < 15
        assert rec.latest.params == base and not rec.latest.partial and rec.latest.problem is None
        # a graph past search.max_pair_edges is refused with a message, not built
        rec.request(slow.replace(search={"max_pair_edges": 10_000}))
        assert rec.wait_idle(60)
        assert "max_pair_edges" in (rec.latest.problem or "")
        # windows no grid could hold are refused before any is made
        rec.request(base.replace(submaps={"window_step": 1e-6}))
        assert rec.wait_idle(60)
        assert "window_step" in (rec.latest.problem or "")
    finally:
        rec.stop()


def test_inspector_plot_is_the_evaluation_curve(viewer_runs):
    from vista_core.evaluation.protocol import pr_points, run_evaluate
    from vista_viewer import state as ST
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    rec = ST.Recomputer(data, workers=1)
    try:
        assert rec.wait_idle(120)
        rec_x, prec_y, marker = ST.pr_plot_data(rec.latest)
    finally:
        rec.stop()
    ev = run_evaluate(viewer_runs["match"])
    r, p, s_max = pr_points(ev["pr_curve"])
    assert np.array_equal(rec_x[::-1], r) and np.array_equal(prec_y[::-1], p)  # the same points, the same polyline
    assert np.all(np.diff(rec_x) >= 0)  # as uPlot needs its x
    current = data.params.search.min_correspondences
    assert np.array_equal(np.isfinite(marker[::-1]), s_max == current)


def test_pair_labels_and_details(viewer_runs):
    from vista_viewer import state as ST
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    rec = ST.Recomputer(data, workers=1)
    try:
        assert rec.wait_idle(120)
        snap = rec.latest
    finally:
        rec.stop()
    options = ST.pair_options(snap)
    assert options and all(" · |S| " in o for o in options)
    pair = ST.parse_pair_label(options[0])
    assert ST.parse_pair_label(ST.NO_PAIR) is None and ST.parse_pair_label("garbage") is None
    text = ST.pair_details(data, snap, pair)
    lines = text.split("\n\n")
    assert lines[0] == f"**A{pair[0]} × B{pair[1]}**"
    assert any(l.startswith("sizes:") for l in lines) and any(l.startswith("T_AB:") for l in lines)
    assert any(l.startswith("error against the truth") for l in lines) and any(l.startswith("verdict:") for l in lines)


# ----------------------------------------------------------------------------- the app, no browser

@pytest.fixture
def app_factory():
    made = []

    def _make(*args, **kwargs):
        from vista_viewer.app import ViewerApp
        kwargs.setdefault("port", _free_port())
        kwargs.setdefault("workers", 1)
        kwargs.setdefault("per_client", False)
        app = ViewerApp(*args, **kwargs)
        made.append(app)
        assert app.wait_idle(120)
        return app, app.headless_view()

    yield _make
    for app in made:
        app.stop()


def test_app_shows_maps_tracks_and_results(viewer_runs, app_factory, capsys):
    app, view = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    assert "viser" not in capsys.readouterr().out   # viser's banner only with --verbose
    assert view.maps[0].points.visible and view.maps[1].points.visible
    assert view.maps[0].ellipsoids is not None and view.maps[0].trajectory is not None
    assert not view.maps[0].windows.visible  # windows are off until asked for
    m = load_match(viewer_runs["match"])
    expected = int(m.pairs.hypotheses(viewer_runs["params"].search.min_correspondences).sum())
    assert app.snapshot.hypotheses == expected
    assert f"hypotheses: {expected}" in view.results.text.content
    assert "recall at 100 / 90 / 80 % precision" in view.results.text.content
    # scrub frames and pick a track: its landmark, cameras and rays are drawn
    view.tracks.frame.value = 20
    tracks_here = [o for o in view.tracks.track.options if o != "(none)"]
    assert tracks_here
    with_landmark = [t for t in tracks_here if int(t) in app.data.maps[0].landmark_of]
    view.tracks.track.value = with_landmark[0]
    assert len(view.track_layer.handles) >= 3
    assert f"track **{with_landmark[0]}**" in view.tracks.text.content
    # a pair: its lines, coloured against ground truth, its windows, and B moved by its T_AB
    assert len(view.pairs.pick.options) > 1
    view.pairs.pick.value = view.pairs.pick.options[1]
    assert view.selected_pair == __import__("vista_viewer.state", fromlist=["x"]).parse_pair_label(view.pairs.pick.options[1])
    assert view.pair_layer.lines.visible and view.maps[0].selected_window.visible
    assert "associations:" in view.pairs.text.content
    view.pairs.placement.value = "moved by the pair's T_AB"
    k = m.pairs.index(*view.selected_pair)
    assert np.allclose(view.placement_transform(), m.pairs.T_ab[k])
    view.landmarks.all_windows.value = True
    assert view.maps[0].windows.visible and view.maps[1].windows.visible
    # the map-level answer: its status and error in the results, B placed by it, its pairs' windows drawn
    loc = app.snapshot.localization
    assert loc is not None and loc.status == "localized"
    answer = view.header.answer.content
    assert "**answer: localised**" in answer and "error against the truth" in answer
    assert "associations from" in answer and "T_AB:" in answer and " m" in answer
    view.pairs.placement.value = "moved by the localisation"
    assert np.allclose(view.placement_transform(), loc.T_ab) and view.pairs.placement_note.content == ""
    assert not view.maps[0].support.visible  # the windows behind the answer only on request
    view.pairs.support.value = True
    assert view.maps[0].support.visible and view.maps[1].support.visible
    view.pairs.support.value = False
    assert not view.maps[0].support.visible


def test_the_map_text_counts_the_landmarks_the_sigma_gate_keeps_out(viewer_runs):
    from vista_viewer import state as ST
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    a = data.maps[0].run.map
    limit = float(np.sort(a.sigma_max)[-3]) - 1e-9    # just below A's third least certain landmark: 3 out
    prm = data.params.replace(submaps={"max_sigma_fraction": limit / data.params.submaps.window_size})
    text = ST.map_text(data, prm).splitlines()
    assert f"{len(a)} landmarks, 3 with σ_max above {limit:g} m kept out of the submaps" in text[0]
    off = ST.map_text(data, data.params.replace(submaps={"max_sigma_fraction": 0.0}))
    assert "kept out" not in off


def test_threshold_change_recomputes_like_the_search(viewer_runs, app_factory):
    app, view = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    before = app.snapshot.hypotheses
    view.thresholds.sliders["search.min_correspondences"].value = 2
    assert app.wait_idle(60)
    assert app.params.search.min_correspondences == 2
    assert app.snapshot.hypotheses >= before
    view.thresholds.sliders["clipper.min_pair_distance"].value = 0.5
    assert app.wait_idle(300)
    from vista_core.mapping.runs import load_run
    ra, rb = load_run(viewer_runs["nadir"]), load_run(viewer_runs["oblique"])
    prm = viewer_runs["params"].replace(clipper={"min_pair_distance": 0.5}, search={"min_correspondences": 2})
    sa = SM.build(ra.map.mu, prm.submaps, ra.camera_tilt_deg, ra.map.sigma_max)
    sb = SM.build(rb.map.mu, prm.submaps, rb.camera_tilt_deg, rb.map.sigma_max)
    ref = search(ra.map.mu, rb.map.mu, sa, sb, prm, workers=1)
    assert app.snapshot.hypotheses == int(ref.pairs.hypotheses(2).sum())
    assert f"hypotheses: {app.snapshot.hypotheses}" in view.results.text.content


def test_omega_sliders_hold_every_valid_percentile(viewer_runs, app_factory):
    app, view = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"],
                            params=viewer_runs["params"].replace(submaps={"inlier_percentile": 10.0},
                                                                 clipper={"sigma": 0.001}))
    for name in ("submaps.inlier_percentile", "submaps.inlier_percentile_oblique"):
        h = view.thresholds.sliders[name]
        assert 0.0 <= h.min and h.max <= 100.0
    assert view.thresholds.sliders["submaps.inlier_percentile"].value == 10.0
    assert view.thresholds.sliders["clipper.sigma"].min <= 0.001


def test_bad_states_are_reported_not_fatal(viewer_runs, app_factory, tmp_path):
    app, view = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    sl = view.thresholds.sliders
    sl["submaps.window_size"].value = 0.5
    sl["submaps.max_landmarks"].value = 3
    sl["submaps.inlier_percentile"].value = 50.0
    assert app.wait_idle(300)
    if app.snapshot.result is None:
        assert "no submap" in view.header.status.content
    sl["search.min_correspondences"].value = 30  # no hypothesis at all
    assert app.wait_idle(300)
    assert app.snapshot.hypotheses in (None, 0)
    # one map only
    solo, solo_view = app_factory(viewer_runs["nadir"])
    assert solo_view.maps[0].windows is not None and len(solo_view.maps) == 1
    # no ground truth: the sequence without groundtruth.json
    info = json.loads((viewer_runs["oblique"] / "run.json").read_text())
    seq = tmp_path / "seq"
    shutil.copytree(info["sequence"], seq)
    (seq / "groundtruth.json").unlink()
    run = tmp_path / "run"
    shutil.copytree(viewer_runs["oblique"], run)
    info["sequence"] = str(seq)
    (run / "run.json").write_text(json.dumps(info))
    nogt, nogt_view = app_factory(viewer_runs["nadir"], run, viewer_runs["match"])
    assert "precision and recall unavailable" in nogt_view.results.text.content
    assert nogt.snapshot.hypotheses is not None


def test_demo_serves_the_shipped_runs_and_match_without_a_search(viewer_runs, app_factory, tmp_path, monkeypatch):
    from vista_core.experiments import demo
    from vista_core.mapping.runs import load_run
    params = viewer_runs["params"]
    made = demo.DemoPaths(tmp_path / "made")  # the demo as made on another machine, shipped as assets
    for camera in ("nadir", "oblique"):
        shutil.copytree(viewer_runs[camera], made.run(camera))
    shutil.copytree(viewer_runs["match"], made.match)
    assets = demo.export_demo(made, params, out=tmp_path / "assets")
    shipped = [p for p in assets.rglob("*") if p.is_file()]
    assert not any("masks" in p.parts for p in shipped) and sum(p.stat().st_size for p in shipped) < 2_000_000
    paths = demo.DemoPaths(tmp_path / "data")
    paths.data.mkdir()
    for camera in ("nadir", "oblique"):  # the sequences rendered here (the demo renders them when missing)
        paths.sequence(camera).symlink_to(load_run(viewer_runs[camera]).sequence_path)

    def rebuild(*args, **kwargs):
        raise AssertionError("the shipped demo is served as it is: nothing is simulated, mapped or searched")

    monkeypatch.setattr("vista_core.experiments.demo.simulate", rebuild)
    monkeypatch.setattr("vista_core.experiments.demo.run_map", rebuild)
    monkeypatch.setattr("vista_core.experiments.demo.run_match", rebuild)
    got = demo.prepare(paths.data, params, quiet=True, assets=assets)
    assert json.loads((got.match / "match.json").read_text())["from_assets"]
    name = got.run("oblique").name
    assert (got.run("oblique") / "map.vmap").read_bytes() == (assets / "runs" / name / "map.vmap").read_bytes()
    evaluated = json.loads(got.evaluation.read_text())  # against the ground truth of the sequences here
    assert evaluated["n_pairs"] == json.loads((assets / "match" / "match.json").read_text())["n_pairs"] > 0
    # the inspector on it: every pair's answer is the shipped one, none is searched, ground truth is there
    app, view = app_factory(got.run("nadir"), got.run("oblique"), got.match)
    info = app.snapshot.result.info
    assert info["pairs_from_cache"] == info["n_pairs"] > 0 and not info["partial"]
    assert "recall at 100 / 90 / 80 % precision" in view.results.text.content
    # a second prepare keeps it; other parameters are not served
    assert demo.prepare(paths.data, params, quiet=True, assets=assets) == got
    assert demo.shipped_demo(assets, params) is None
    assert "other parameters" in demo.shipped_demo(assets, params.replace(clipper={"sigma": 0.06}))
    # runs made on this machine are the user's: kept, and the rest is built from them
    own = demo.DemoPaths(tmp_path / "own")
    shutil.copytree(viewer_runs["nadir"], own.run("nadir"))
    for camera in ("nadir", "oblique"):
        own.sequence(camera).symlink_to(load_run(viewer_runs[camera]).sequence_path)
    with pytest.raises(AssertionError, match="nothing is simulated, mapped or searched"):
        demo.prepare(own.data, params, quiet=True, assets=assets)  # maps the oblique run here
    assert not own.match.exists()
    (assets / "match" / "pairs.npz").unlink()
    assert "pairs.npz: missing" in demo.shipped_demo(assets, params)
    assert "demo.json" in demo.shipped_demo(tmp_path / "nowhere", params)


# ----------------------------------------------------------------------------- this round's inspector items

def test_segment_colors_are_per_vertex_from_one_colour_or_one_per_segment():
    one = S.segment_colors(S.UNKNOWN, 4)
    assert one.shape == (4, 2, 3) and one.dtype == np.uint8 and np.all(one == S.UNKNOWN)
    per = S.segment_colors(np.array([S.CORRECT, S.WRONG], np.uint8), 2)
    assert np.array_equal(per[1, 0], S.WRONG) and np.array_equal(per[0, 1], S.CORRECT)
    assert S.viser_segments(np.zeros((0, 2, 3))).shape == (1, 2, 3)


def test_carried_pair_follows_windows_by_their_landmarks():
    def subs(*members):
        return SM.Submaps(np.zeros((len(members), 2)), tuple(np.array(m, np.int64) for m in members), 2.0,
                          np.ones(10, bool))
    old_a, old_b = subs([0, 1, 2], [3, 4], [5, 6, 7]), subs([1, 2], [8, 9])
    new_a, new_b = subs([3, 4], [5, 6, 7]), subs([1, 2], [8, 9])      # A's first window is gone, the rest renumbered
    assert S.carried_pair((old_a, old_b), (new_a, new_b), (2, 1)) == (1, 1)
    assert S.carried_pair((old_a, old_b), (new_a, new_b), (1, 0)) == (0, 0)
    assert S.carried_pair((old_a, old_b), (new_a, new_b), (0, 0)) is None
    assert S.carried_pair((old_a, old_b), (subs([5, 6]), new_b), (2, 0)) is None   # a window lost a landmark


def test_running_eta_follows_the_work_not_the_pair_count():
    from vista_viewer.eta import RunningEta
    # 1,000 cheap pairs first, then 1,000 pairs a hundred times dearer: the work rate is steady, the pair rate is not
    cost = np.concatenate([np.full(1000, 1.0), np.full(1000, 100.0)])
    seconds = cost * 1e-3
    finish = np.cumsum(seconds)
    total = finish[-1]
    eta = RunningEta(window_s=30.0)
    ratios = []
    for t in np.arange(0.25, total, 0.5):
        left = eta.update(7, t, float(cost[finish <= t].sum()), float(cost.sum()))
        if left is not None and total - t > 5:
            ratios.append(left / (total - t))
    assert ratios and 0.8 < min(ratios) and max(ratios) < 1.25
    assert eta.update(8, 0.1, 5.0, 10.0) is None   # a new search starts afresh


def test_the_answer_placement_and_selection_across_a_window_rebuild(viewer_runs, app_factory):
    from dataclasses import replace
    from vista_core.matching.rematch import Progress
    from vista_viewer import panels as P
    from vista_viewer import state as ST
    from vista_viewer.app import View
    app, view = app_factory(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    snap = app.snapshot
    assert view.pairs.placement.value == P.BESIDE   # the headless view, for the export's tour
    # the answer: status, confidence, support with its unit, T_AB with units; "up to date" says what it means
    answer = ST.localization_text(app.data, snap)
    assert answer.startswith("**answer: localised**") and "associations" in answer and "° " in answer
    assert "the last change took" in ST.status_text(snap)
    # while a re-match runs: wording that is no verdict, the progress in the panel's title, the plot marked
    prog = Progress(120, 400, 0, 3.0, 60.0)
    running = replace(snap, partial=True, progress=prog, localization=replace(snap.localization,
                                                                              status="not_localized", T_ab=None))
    text = ST.localization_text(app.data, running)
    assert "not localised" not in text and "not decided yet" in text
    assert ST.panel_label(running) == "VISTA · re-matching 30 % · about 60 s left"
    view.pairs.placement.value = P.BY_LOCALIZATION
    view.show(running)
    assert view.results.plot.title.startswith("PARTIAL")
    assert "no answer yet: the search is running" in view.pairs.placement_note.content
    view.show(snap)
    assert view.pairs.placement_note.content == "" and not view.results.plot.title.startswith("PARTIAL")
    # a window rebuild: the selection follows its windows where they exist, else it is cleared with a note
    rematcher = app.recomputer.rematcher
    before = rematcher.submaps(snap.params)
    moved = snap.params.replace(submaps={"inlier_percentile": 50.0})
    after = rematcher.submaps(moved)
    pairs = [ST.parse_pair_label(o) for o in view.pairs.pick.options[1:]]
    gone = next(p for p in pairs if S.carried_pair(before, after, p) is None)
    view.select_pair(gone, frame=False)
    app.set_params(moved, source=view)
    assert view.selected_pair is None and view.pairs.pick.value == ST.NO_PAIR
    assert f"the selection A{gone[0]} × B{gone[1]} was cleared" in view.pairs.text.content
    app.set_params(snap.params, source=view)
    assert app.wait_idle(300)
    kept = next((p for p in pairs if S.carried_pair(before, after, p) is not None), None)
    if kept is not None:
        view.select_pair(kept, frame=False)
        app.set_params(moved, source=view)
        assert view.selected_pair == S.carried_pair(before, after, kept)
    # a browser's view starts with B moved by the localisation (last: it takes over the server scope's nodes)
    app.set_params(snap.params, source=view)
    assert app.wait_idle(300)
    browser_like = View(app, app.server.gui, app.server.scene, name="browser-like")
    assert browser_like.pairs.placement.value == P.BY_LOCALIZATION
    assert np.allclose(browser_like.placement_transform(), app.snapshot.localization.T_ab)
    # a view that closed (its browser left) shows nothing more, and the app closes every view when it stops
    browser_like.close()
    content = browser_like.header.status.content
    browser_like.show(replace(app.snapshot, status="changed", problem="a problem"))
    assert browser_like.closed and browser_like.header.status.content == content
