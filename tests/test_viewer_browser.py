"""The inspector in a real browser: headless Chromium against a server on 127.0.0.1, one view per page."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from tests.browser import (
    gui_control_by_handle,
    gui_label,
    is_blank,
    launch_chromium,
    free_port,
    gui_text,
    open_viser_page,
    read_text,
    render_scene,
    require_chromium,
    screenshot,
    select_dropdown,
    set_slider,
    wait_for_text,
    wait_until,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

GAMMA = "γ min distance (m)"


@pytest.fixture(scope="module")
def browser():
    require_chromium()
    with launch_chromium() as b:
        yield b


@pytest.fixture(scope="module")
def app(viewer_runs):
    require_chromium()
    from vista_viewer.app import ViewerApp
    app = ViewerApp(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"], port=free_port(), workers=1,
                    partial_every_s=0.25)
    try:
        assert app.wait_idle(120)
        yield app
    finally:
        app.stop()


@pytest.fixture(scope="module")
def session(app, browser):
    with open_viser_page(app.server, wait_for=GAMMA, timeout_s=90, browser=browser, viewport=(1600, 1000)) as s:
        yield s, app.views[s.client.client_id]


@pytest.fixture(autouse=True)
def _shared_thresholds_restored(request):
    """A test that fails midway leaves its thresholds on the shared server: put the start's back, so the
    next test sees the answer it expects rather than the failed one's."""
    if "app" not in request.fixturenames:
        yield
        return
    app = request.getfixturevalue("app")
    start = app.params
    yield
    if app.params != start:
        app.set_params(start)
        assert app.wait_idle(300)


def _camera_settled(camera, quiet_s: float = 0.5, timeout_s: float = 30.0) -> None:
    """Wait until the camera pose the server sees has stopped moving for ``quiet_s`` (a glide is over)."""
    def pose() -> np.ndarray:
        return np.concatenate([np.asarray(camera.position, float), np.asarray(camera.look_at, float)])
    last, since = pose(), time.monotonic()
    deadline = since + timeout_s
    while time.monotonic() - since < quiet_s:
        if time.monotonic() > deadline:
            raise TimeoutError(f"the camera kept moving for {timeout_s:.0f} s")
        time.sleep(0.05)
        now = pose()
        if not np.allclose(now, last, atol=1e-6):
            last, since = now, time.monotonic()


def _in_view(camera, points: np.ndarray) -> float:
    """Share of ``points`` (world) inside the camera's view, from the pose the server sees."""
    pos, look, up = (np.asarray(x, float) for x in (camera.position, camera.look_at, camera.up_direction))
    fwd = look - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    rel = points - pos
    z = rel @ fwd
    tan_v = np.tan(camera.fov / 2)
    tan_h = tan_v * camera.aspect
    inside = (z > 0) & (np.abs(rel @ right) <= tan_h * z * 1.02) & (np.abs(rel @ true_up) <= tan_v * z * 1.02)
    return float(inside.mean())


def _shown_hypotheses(page) -> int:
    text = read_text(page, re.compile(r"hypotheses: \d+"))
    return int(re.search(r"hypotheses: (\d+)", text).group(1))


def test_the_first_view_frames_both_maps(session):
    s, view = session
    cam = s.client.camera
    wait_until(lambda: _in_view(cam, view.data.maps[0].mu) > 0.98, 30, message="map A not in view")
    b_world = view.world(view.data.maps[1], view.data.maps[1].mu)
    assert _in_view(cam, b_world) > 0.98
    img = render_scene(s.client, 300, 480)
    orange = np.all(np.abs(img[..., :3].astype(int) - (255, 140, 30)) < 60, axis=-1).sum()
    blue = np.all(np.abs(img[..., :3].astype(int) - (40, 150, 255)) < 60, axis=-1).sum()
    assert orange > 50 and blue > 50, (orange, blue)


def test_page_shows_the_threshold_controls_and_omega_stays_a_percentile(session):
    from vista_viewer.panels import threshold_specs
    s, view = session
    for _, _, label, *_ in threshold_specs(True):
        assert gui_label(s.page, label).is_visible(), label
    for name in ("submaps.inlier_percentile", "submaps.inlier_percentile_oblique"):
        thumb = gui_control_by_handle(s.page, view.thresholds.sliders[name]).locator("[role=slider]")
        assert float(thumb.get_attribute("aria-valuemax")) <= 100.0
        assert float(thumb.get_attribute("aria-valuemin")) >= 0.0
    assert gui_label(s.page, "Fit").count() or s.page.get_by_role("button", name="Fit").is_visible()
    assert not s.page_errors


def test_selecting_a_pair_draws_its_correspondences_and_moves_the_camera(session, tmp_path):
    s, view = session
    before = np.asarray(s.client.camera.position, float).copy()
    option = view.pairs.pick.options[1]
    select_dropdown(s.page, "Submap pair", option, handle=view.pairs.pick)
    wait_until(lambda: view.pair_layer.lines.visible, 30)
    wait_for_text(s.page, "associations:", timeout_s=30)
    wait_until(lambda: np.linalg.norm(np.asarray(s.client.camera.position) - before) > 0.1, 30,
               message="the camera did not move to the pair")
    la, lb, *_ = view.pair_geometry()
    wait_until(lambda: _in_view(s.client.camera, view.data.maps[0].mu[la]) == 1.0, 30)
    img = render_scene(s.client, 240, 320)
    assert not is_blank(img)
    shot = tmp_path / "viewer.png"
    screenshot(s.page, shot)
    assert shot.stat().st_size > 10_000


def test_two_browsers_keep_their_own_selection(app, browser, session):
    s, view = session
    with open_viser_page(app.server, wait_for=GAMMA, timeout_s=90, browser=browser) as other:
        other_view = app.views[other.client.client_id]
        assert other_view is not view and other_view.selected_pair is None
        option = view.pairs.pick.options[2]
        select_dropdown(other.page, "Submap pair", option, handle=other_view.pairs.pick)
        wait_until(lambda: other_view.selected_pair is not None, 30)
        assert other_view.selected_pair != view.selected_pair
        select_dropdown(other.page, "Map B", "moved by the pair's T_AB", handle=other_view.pairs.placement)
        wait_until(lambda: other_view.pairs.placement.value == "moved by the pair's T_AB", 30)
        assert view.pairs.placement.value == "moved by the localisation"  # the first view's own, the default
    wait_until(lambda: other.client.client_id not in app.views, 30)


def test_gamma_change_shows_partial_results_then_the_full_search(session, app):
    s, view = session
    before = app.snapshot.hypotheses
    wait_until(lambda: _shown_hypotheses(s.page) == before, 60)
    # the partial marks last only while the search runs: the page records them itself as they appear, so a
    # busy machine's slow polling cannot miss them (the CI run of 2026-12-17 did)
    s.page.evaluate(r"""() => {
        const seen = window.__vistaMarks = {plot: null, title: null, boxes: []};
        const check = () => {
            const titles = Array.from(document.querySelectorAll('.u-title')).map(e => e.textContent).join(' | ');
            if (titles.includes('PARTIAL')) seen.plot = titles;
            const handle = document.querySelector('[data-testid="floating-panel-handle"]');
            if (handle && /re-matching \d+ %/.test(handle.innerText)) {
                const r = handle.getBoundingClientRect();
                seen.title = handle.innerText;
                seen.boxes.push([r.top, r.bottom]);
            }
        };
        new MutationObserver(check).observe(document.body, {subtree: true, childList: true, characterData: true});
    }""")
    set_slider(s.page, GAMMA, 0.45, handle=view.thresholds.sliders["clipper.min_pair_distance"])
    wait_until(lambda: app.params.clipper.min_pair_distance == pytest.approx(0.45), 30)
    # while it runs: the progress, the PR plot marked partial, the progress in the panel's title in view with
    # the panel scrolled to its end, and partial figures already on the page (the search takes seconds here)
    wait_for_text(s.page, re.compile(r"re-matching: [\d,]+ of [\d,]+ submap pairs"), timeout_s=60)
    wait_for_text(s.page, re.compile(r"partial: hypotheses: \d+"), timeout_s=30)
    s.page.evaluate("""() => document.querySelectorAll('[data-testid="floating-panel"] *')
                           .forEach(e => { if (e.scrollHeight > e.clientHeight) e.scrollTop = e.scrollHeight; })""")
    titles = lambda: " | ".join(s.page.locator(".u-title").all_text_contents())  # noqa: E731
    marks = lambda: s.page.evaluate("() => window.__vistaMarks")  # noqa: E731
    wait_until(lambda: marks()["plot"] and marks()["title"], 60,
               message="a partial mark is missing (plot title or panel title)")
    boxes = marks()["boxes"]
    assert all(0 <= top and bottom <= 1000 for top, bottom in boxes), boxes
    assert app.wait_idle(300)
    after = app.snapshot.hypotheses
    wait_until(lambda: "PARTIAL" not in titles(), 30, message="the partial mark stayed on the PR plot")
    wait_until(lambda: _shown_hypotheses(s.page) == after, 60)
    wait_until(lambda: s.page.get_by_text(re.compile(r"partial:|re-matching")).count() == 0, 60,
               message="the partial marker stayed after the search finished")
    # and back: every pair comes from the cache
    set_slider(s.page, GAMMA, 0.2, handle=view.thresholds.sliders["clipper.min_pair_distance"])
    assert app.wait_idle(120)
    assert app.snapshot.hypotheses == before
    assert app.snapshot.result.info["pairs_from_cache"] == app.snapshot.result.info["n_pairs"]


def _hue_pixels(img: np.ndarray, channel: int, margin: int = 40) -> int:
    """Pixels whose ``channel`` (0 red, 1 green) exceeds both others by ``margin``: the line's hue, whatever
    distance fog or antialiasing blends into it (light grey (224, 224, 224) has none)."""
    rgb = img[..., :3].astype(int)
    others = np.delete(rgb, channel, axis=-1).max(axis=-1)
    return int((rgb[..., channel] - others > margin).sum())


def test_association_lines_render_green_and_red_from_the_pixels(session):
    """Read from the rendered pixels, not the scene description: viser 1.1.1 drew lines whose colours came
    after their creation in light grey (224, 224, 224)."""
    from vista_core.evaluation.protocol import association_errors
    from vista_viewer import state as ST
    s, view = session
    a, b = view.data.maps
    limit = view.snapshot.params.evaluation.max_association_error
    # B beside A, so every line spans the gap (placed by the answer, a correct association is a dot)
    select_dropdown(s.page, "Map B", "beside A", handle=view.pairs.placement)
    wait_until(lambda: view.pairs.placement.value == "beside A", 30)
    seen: dict[str, int] = {}
    tried = []
    for option in list(view.pairs.pick.options[1:]):   # a pair of correct and one of wrong associations
        pair = ST.parse_pair_label(option)
        select_dropdown(s.page, "Submap pair", option, handle=view.pairs.pick)
        wait_until(lambda: view.selected_pair == pair, 30)
        geo = view.pair_geometry()
        tried.append((option, None if geo is None else len(geo.landmarks_a)))
        if geo is None or len(geo.landmarks_a) == 0:
            continue
        good = association_errors(a.mu, b.mu, geo.landmarks_a, geo.landmarks_b, view.data.t_true) < limit
        wanted = {n for n, ok in (("green", good.any()), ("red", (~good).any())) if ok and n not in seen}
        if not wanted:
            continue
        wait_until(lambda: view.pair_layer.lines.visible, 30)
        for m in view.maps:  # only the lines on screen: the matched landmarks carry the same colours
            m.frame.visible = False
        try:
            _camera_settled(s.client.camera)  # the glide to the pair is over, however slowly the page renders
            time.sleep(0.3)
            img = render_scene(s.client, 360, 480)
        finally:
            for m in view.maps:
                m.frame.visible = True
        counts = {"red": _hue_pixels(img, 0), "green": _hue_pixels(img, 1)}
        for name in wanted:
            assert counts[name] > 30, (option, counts)
            seen[name] = counts[name]
        if not good.all():
            assert counts["red"] > 30
        if good.all():
            assert counts["red"] == 0, (option, counts)   # correct lines only: nothing red on screen
        if len(seen) == 2:
            break
    select_dropdown(s.page, "Map B", "moved by the localisation", handle=view.pairs.placement)
    assert set(seen) == {"green", "red"}, (seen, tried)


def test_the_answer_is_visible_without_scrolling_at_1280x720(app, browser):
    with open_viser_page(app.server, wait_for=GAMMA, timeout_s=90, browser=browser, viewport=(1280, 720)) as s:
        for text in (re.compile(r"answer: localised"), re.compile(r"confidence \d\.\d\d"),
                     re.compile(r"support \d+ associations"), re.compile(r"T_AB: yaw .*\) m")):
            el = gui_text(s.page, text)
            el.wait_for(state="visible", timeout=30_000)
            box = el.bounding_box()
            assert box is not None and box["y"] >= 0 and box["y"] + box["height"] <= 720, (text.pattern, box)
        scrolled = s.page.evaluate("""() => Array.from(document.querySelectorAll('[data-testid="floating-panel"] *'))
                                          .some(e => e.scrollTop > 0)""")
        assert not scrolled


def test_a_selection_is_cleared_with_a_message_when_omega_moves_its_windows(session, app):
    from vista_viewer import scene as S
    from vista_viewer import state as ST
    from vista_viewer.panels import threshold_specs
    s, view = session
    assert app.wait_idle(300)
    params = app.params
    rematcher = app.recomputer.rematcher
    before = rematcher.submaps(params)
    omega = next(x for x in (50.0, 60.0, 70.0, 40.0) if x != params.submaps.inlier_percentile)
    after = rematcher.submaps(params.replace(submaps={"inlier_percentile": omega}))
    option = next(o for o in view.pairs.pick.options[1:]
                  if S.carried_pair(before, after, ST.parse_pair_label(o)) is None)
    select_dropdown(s.page, "Submap pair", option, handle=view.pairs.pick)
    pair = ST.parse_pair_label(option)
    wait_until(lambda: view.selected_pair == pair, 30)
    label = next(lbl for sec, name, lbl, *_ in threshold_specs(True) if name == "inlier_percentile")
    set_slider(s.page, label, omega, handle=view.thresholds.sliders["submaps.inlier_percentile"])
    wait_until(lambda: app.params.submaps.inlier_percentile == pytest.approx(omega), 30)
    wait_until(lambda: view.selected_pair is None, 30, message="the selection survived windows that are gone")
    wait_for_text(s.page, f"the selection A{pair[0]} × B{pair[1]} was cleared", timeout_s=30)
    assert view.pairs.pick.value == ST.NO_PAIR
