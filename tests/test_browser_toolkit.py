"""The browser-test toolkit (tests/browser.py), proved against a tiny viser server in real
headless Chromium: GUI controls driven from the page reach the server, the server's
updates reach the page, and the scene renders."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest

from tests.browser import (
    BrowserSession,
    click_button,
    gui_button,
    gui_control,
    gui_label,
    is_blank,
    open_folder,
    open_viser_page,
    read_text,
    render_scene,
    require_chromium,
    screenshot,
    select_dropdown,
    set_checkbox,
    set_slider,
    viser_server,
    wait_for_text,
    wait_until,
)

pytestmark = pytest.mark.browser

SLIDER = "γ min distance (m)"
DROPDOWN = "Matcher"
BUTTON = "Recompute"
FOLDER = "Layers"
CHECKBOX = "show segments"


@dataclass
class App:
    session: BrowserSession
    slider: object
    dropdown: object
    button: object
    markdown: object
    checkbox: object
    events: dict[str, list] = field(default_factory=lambda: {"slider": [], "dropdown": [], "button": []})
    lock: threading.Lock = field(default_factory=threading.Lock)

    def seen(self, kind: str) -> list:
        with self.lock:
            return list(self.events[kind])


@pytest.fixture(scope="module")
def app():
    require_chromium()
    t0 = time.monotonic()
    with viser_server() as server:
        slider = server.gui.add_slider(SLIDER, min=0.0, max=10.0, step=0.1, initial_value=2.0)
        dropdown = server.gui.add_dropdown(DROPDOWN, options=("nearest", "hungarian", "ransac"), initial_value="nearest")
        button = server.gui.add_button(BUTTON)
        markdown = server.gui.add_markdown(f"**γ** = {slider.value:.2f} m")
        with server.gui.add_folder(FOLDER, expand_by_default=False):
            checkbox = server.gui.add_checkbox(CHECKBOX, initial_value=True)

        rng = np.random.default_rng(0)
        server.scene.add_point_cloud("/points", points=rng.uniform(-1, 1, (2000, 3)).astype(np.float32),
                                     colors=(230, 30, 30), point_size=0.04)
        ends = rng.uniform(-1.5, 1.5, (40, 2, 3)).astype(np.float32)
        # Screen-space thickness: world-thin lines shrink to faint anti-aliased pixels when
        # the client's adaptive pixel ratio kicks in a few seconds after connecting.
        segments = server.scene.add_line_segments("/segments", points=ends, colors=(20, 160, 40),
                                                  thickness=4.0, thickness_units="screen")
        server.initial_camera.position = (3.0, 3.0, 2.0)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)

        with open_viser_page(server, wait_for=SLIDER) as session:
            a = App(session, slider, dropdown, button, markdown, checkbox)

            @slider.on_update
            def _(event) -> None:
                markdown.content = f"**γ** = {slider.value:.2f} m"
                with a.lock:
                    a.events["slider"].append(slider.value)

            @dropdown.on_update
            def _(event) -> None:
                with a.lock:
                    a.events["dropdown"].append(dropdown.value)

            @button.on_click
            def _(event) -> None:
                with a.lock:
                    a.events["button"].append(event.client_id)

            @checkbox.on_update
            def _(event) -> None:
                segments.visible = checkbox.value

            print(f"browser toolkit: server + Chromium + page ready in {time.monotonic() - t0:.1f} s")
            yield a


def test_page_loads_with_controls_visible_by_label(app):
    page = app.session.page
    assert gui_label(page, SLIDER).is_visible()
    assert gui_control(page, SLIDER).is_visible()
    assert gui_control(page, DROPDOWN).input_value() == "nearest"
    assert gui_button(page, BUTTON).is_visible()
    assert read_text(page, "γ =") == "γ = 2.00 m"
    assert app.session.client is not None
    assert app.session.page_errors == []


def test_slider_typed_in_the_browser_reaches_server_and_markdown(app):
    page = app.session.page
    set_slider(page, SLIDER, 7.5, handle=app.slider)
    assert app.slider.value == pytest.approx(7.5)
    assert wait_for_text(page, "γ = 7.50 m") == "γ = 7.50 m"
    wait_until(lambda: app.seen("slider") and app.seen("slider")[-1] == pytest.approx(7.5), 10)
    thumb = gui_control(page, SLIDER).locator('[role="slider"]')
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(7.5)


def test_slider_moved_with_the_keyboard(app):
    page = app.session.page
    start = app.slider.value
    target = round(start - 0.3, 1)
    set_slider(page, SLIDER, target, method="keyboard", handle=app.slider)
    assert app.slider.value == pytest.approx(target)
    wait_for_text(page, f"γ = {target:.2f} m")


def test_server_side_update_reaches_the_page(app):
    app.markdown.content = "**status**: pushed from the server"
    assert wait_for_text(app.session.page, "pushed from the server") == "status: pushed from the server"


def test_dropdown_option_fires_the_server_callback(app):
    select_dropdown(app.session.page, DROPDOWN, "ransac", handle=app.dropdown)
    assert app.dropdown.value == "ransac"
    wait_until(lambda: app.seen("dropdown") == ["ransac"], 10, message="dropdown on_update did not run")


def test_button_click_fires_the_server_callback(app):
    before = len(app.seen("button"))
    click_button(app.session.page, BUTTON)
    wait_until(lambda: len(app.seen("button")) == before + 1, 10, message="button on_click did not run")
    assert app.seen("button")[-1] == app.session.client.client_id


def _red_green(img):
    """Pixels clearly red (the points) and clearly green (the segments)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int((r - np.maximum(g, b) > 60).sum()), int((g - np.maximum(r, b) > 40).sum())


def test_scene_renders_non_blank(app):
    img = render_scene(app.session.client, height=240, width=320)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert not is_blank(img)
    red, green = _red_green(img)
    assert red > 1000, "point cloud not visible in the render"
    assert green > 300, "line segments not visible in the render"


def test_checkbox_in_a_collapsed_folder_changes_the_render(app):
    page = app.session.page
    assert not gui_label(page, CHECKBOX).is_visible()
    open_folder(page, FOLDER, CHECKBOX)
    set_checkbox(page, CHECKBOX, False, handle=app.checkbox)
    # Scene state set before get_render is reflected in it (viser's documented guarantee).
    wait_until(lambda: _red_green(render_scene(app.session.client))[1] == 0, 20,
               message="segments still drawn after unticking")
    set_checkbox(page, CHECKBOX, True, handle=app.checkbox)
    wait_until(lambda: _red_green(render_scene(app.session.client))[1] > 300, 20,
               message="segments not drawn again after ticking")


def test_screenshot_is_written(app, tmp_path):
    path = screenshot(app.session.page, tmp_path / "shots" / "viewer.png")
    assert path.is_file() and path.stat().st_size > 0
    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (720, 1280)
    assert not is_blank(img)
