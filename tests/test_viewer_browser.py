"""The inspector in a real browser: headless Chromium against a server on 127.0.0.1."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tests.browser import (
    free_port,
    gui_label,
    is_blank,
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
def session(viewer_runs):
    require_chromium()
    from vista_viewer.app import ViewerApp
    app = ViewerApp(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"], port=free_port(), workers=1)
    try:
        assert app.wait_idle(120)
        with open_viser_page(app.server, wait_for=GAMMA, timeout_s=90) as s:
            yield app, s
    finally:
        app.stop()


def _shown_hypotheses(page) -> int:
    text = read_text(page, re.compile(r"hypotheses: \d+"))
    return int(re.search(r"hypotheses: (\d+)", text).group(1))


def test_page_shows_the_threshold_controls(session):
    from vista_viewer.app import THRESHOLDS
    app, s = session
    for _, _, label, *_ in THRESHOLDS:
        assert gui_label(s.page, label).is_visible(), label
    assert not s.page_errors


def test_gamma_slider_changes_server_value_and_match_count(session):
    app, s = session
    before = app.displayed_hypotheses
    wait_until(lambda: _shown_hypotheses(s.page) == before, 60)
    set_slider(s.page, GAMMA, 1.0, handle=app.controls["min_pair_distance"])
    wait_until(lambda: app.params.clipper.min_pair_distance == pytest.approx(1.0), 30)
    assert app.wait_idle(300)
    after = app.displayed_hypotheses
    assert after != before
    wait_until(lambda: _shown_hypotheses(s.page) == after, 60)
    # and back: every pair comes from the cache
    set_slider(s.page, GAMMA, 0.2, handle=app.controls["min_pair_distance"])
    assert app.wait_idle(120)
    assert app.displayed_hypotheses == before
    assert app.result.info["pairs_from_cache"] == app.result.info["n_pairs"]


def test_selecting_a_pair_draws_its_correspondences(session, tmp_path):
    app, s = session
    option = app.pair_pick.options[1]
    select_dropdown(s.page, "Submap pair", option, handle=app.pair_pick)
    wait_until(lambda: "/matches/lines" in app.node_names(), 30)
    wait_for_text(s.page, "associations correct", timeout_s=30)
    k = app._pair_index(app.selected_pair)
    assert app.selected_pair == app._parse_pair(option)
    assert app.result.pairs.size[k] > 0
    img = render_scene(s.client, 240, 320)
    assert not is_blank(img)
    shot = tmp_path / "viewer.png"
    screenshot(s.page, shot)
    assert shot.stat().st_size > 10_000
