"""The exported demo: viser's client and a recording, played by headless Chromium from a plain static file server."""

from __future__ import annotations

import contextlib
import functools
import http.server
import threading
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from tests.browser import free_port, launch_chromium, require_chromium

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ORANGE, BLUE = (255, 140, 30), (40, 150, 255)


@pytest.fixture(scope="session")
def chromium() -> str:
    """Chromium's path; asked for before ``viewer_runs`` so that a machine without it skips at once."""
    return require_chromium()


@pytest.fixture(scope="module")
def exported(chromium, viewer_runs, tmp_path_factory):
    from vista_viewer import state as ST
    from vista_viewer.export import export_demo
    data = ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"])
    return export_demo(data, tmp_path_factory.mktemp("export") / "demo", workers=1)


def _decode(recording: bytes) -> dict:
    """A .viser file's messages (viser's layout: sizes, zstd, msgpack; the binary buffers are not needed)."""
    import msgspec
    import zstandard
    inner = zstandard.ZstdDecompressor().decompress(recording[8:], max_output_size=int.from_bytes(recording[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8:8 + n])


@contextlib.contextmanager
def static_server(root: Path) -> Iterator[tuple[int, list[str]]]:
    """A plain HTTP file server for ``root`` on 127.0.0.1 (no websocket, nothing of VISTA's), and the paths asked of it."""
    asked: list[str] = []

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, fmt, *args):
            asked.append(self.path)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), functools.partial(Handler, directory=str(root)))
    thread = threading.Thread(target=httpd.serve_forever, name="static-server", daemon=True)
    thread.start()
    try:
        yield httpd.server_address[1], asked
    finally:
        httpd.shutdown()
        httpd.server_close()


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 60) -> int:
    return int(np.all(np.abs(img[..., :3].astype(int) - rgb) < tol, axis=-1).sum())


def test_the_export_holds_the_client_and_a_recording_of_the_pair(exported, viewer_runs):
    import viser
    from vista_core.matching.match_files import load_match
    from vista_viewer.export import RECORDING, client_build
    out = exported.out
    assert sorted(p.name for p in out.iterdir()) == sorted(["README.txt", RECORDING] + [
        p.name for p in client_build().iterdir()])
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary folder left
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "playbackPath" in html and len(html) > 0.9 * (client_build() / "index.html").stat().st_size
    rec = _decode((out / RECORDING).read_bytes())
    assert rec["viserVersion"] == viser.__version__
    assert rec["durationSeconds"] == pytest.approx(exported.duration_s) and exported.duration_s > 5
    messages = [m for _, m in rec["messages"]]
    types = {m["type"] for m in messages}
    assert not {t for t in types if t.startswith("Gui")}  # the panels are not part of a recording
    names = {m.get("name") for m in messages}
    assert {"/map_a/landmarks", "/map_b/landmarks", "/map_a/ellipsoids", "/map_b/ellipsoids", "/matches/lines",
            "/map_a/selected_window", "/map_b/selected_window"} <= names
    assert sum(m["type"] == "SetCameraPositionMessage" and not m["initial"] for m in messages) > 50  # the tour
    # the pair shown is the strongest; map B opens and ends where the answer puts it, and visits beside A
    m = load_match(viewer_runs["match"])
    k = int(m.pairs.ranked(1)[0])
    assert exported.pair == (int(m.pairs.sub_a[k]), int(m.pairs.sub_b[k]))
    t_story = _story_translation(viewer_runs)
    b_at = [(t, msg["position"]) for t, msg in rec["messages"]
            if msg.get("name") == "/map_b" and msg["type"] == "SetPositionMessage"]
    opening = [pos for t, pos in b_at if t == 0.0]
    assert opening and np.allclose(opening[-1], t_story, atol=1e-6)  # the first frame shows the answer
    assert np.allclose(b_at[-1][1], t_story, atol=1e-6)
    assert max(np.linalg.norm(np.asarray(pos) - t_story) for _, pos in b_at) > 1.0  # it glides out beside A and back


def _story_translation(viewer_runs) -> np.ndarray:
    """Where the export places map B: the localisation's T_AB (these runs are localised)."""
    from vista_viewer import state as ST
    from vista_viewer.app import ViewerApp
    app = ViewerApp(data=ST.load_data(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"]),
                    port=free_port(), workers=1, per_client=False)
    try:
        assert app.wait_idle(120)
        loc = app.snapshot.localization
        assert loc is not None and loc.status == "localized" and loc.T_ab is not None
        return loc.T_ab[:3, 3]
    finally:
        app.stop()


def test_a_running_inspector_exports_what_it_computed_and_keeps_running(chromium, viewer_runs, tmp_path):
    from vista_viewer.app import ViewerApp
    from vista_viewer.export import export_demo, strongest_pair
    app = ViewerApp(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"], port=free_port(), workers=1,
                    per_client=False)
    try:
        assert app.wait_idle(120)
        done = export_demo(app, tmp_path / "still", tour=False)
        assert done.duration_s == 0.0 and done.pair == strongest_pair(app.snapshot)
        rec = _decode((done.out / "scene.viser").read_bytes())
        assert rec["durationSeconds"] == 0.0  # a still scene: the player shows no timeline
        b = [m for _, m in rec["messages"] if m.get("name") == "/map_b" and m["type"] == "SetPositionMessage"]
        assert np.allclose(b[-1]["position"], app.snapshot.localization.T_ab[:3, 3], atol=1e-6)  # B in place
        assert app.recomputer._worker.is_alive()  # the shared worker was not stopped with the recording server
        with pytest.raises(FileExistsError):
            export_demo(app, done.out)
    finally:
        app.stop()


def test_the_export_plays_from_a_static_server_without_vista(exported):
    with static_server(exported.out) as (port, asked), launch_chromium() as browser:
        context = browser.new_context(viewport={"width": 480, "height": 320})
        page = context.new_page()
        errors: list[str] = []
        sockets: list[str] = []
        requests: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(f"http://127.0.0.1:{port}/", wait_until="domcontentloaded", timeout=60_000)  # no ?playbackPath
        page.wait_for_function(
            """() => { const c = document.querySelector('canvas[data-engine^="three.js"]');
                       return c !== null && c.width > 0 && getComputedStyle(c).opacity === '1'; }""", timeout=60_000)
        assert "playbackPath=scene.viser" in page.url
        canvas = page.locator('canvas[data-engine^="three.js"]')
        counts = (0, 0)
        for _ in range(40):  # the scene arrives over the first frames; software GL is slow
            img = _png(canvas.screenshot(animations="disabled"))
            counts = (_near(img, ORANGE), _near(img, BLUE))
            if min(counts) > 50:
                break
            page.wait_for_timeout(250)
        assert min(counts) > 50, f"orange and blue pixels: {counts}"
        assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 20  # a drawn scene, not a blank canvas
        context.close()
    assert not errors, errors
    assert not sockets, sockets  # played from the file: no websocket at all
    assert "/scene.viser" in asked
    assert all(u.startswith(f"http://127.0.0.1:{port}/") or u.startswith(("data:", "blob:")) for u in requests), requests


def _png(data: bytes) -> np.ndarray:
    import cv2
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return img[..., ::-1]


def _wait_for_scene(page, tries: int = 60) -> tuple[np.ndarray, tuple[int, int]]:
    """The canvas once it shows both maps (orange and blue pixels): (the image, the two counts)."""
    page.wait_for_function(
        """() => { const c = document.querySelector('canvas[data-engine^="three.js"]');
                   return c !== null && c.width > 0 && getComputedStyle(c).opacity === '1'; }""", timeout=90_000)
    canvas = page.locator('canvas[data-engine^="three.js"]')
    counts = (0, 0)
    for _ in range(tries):  # the scene arrives over the first frames; software GL is slow
        img = _png(canvas.screenshot(animations="disabled", timeout=60_000))
        counts = (_near(img, ORANGE), _near(img, BLUE))
        if min(counts) > 50:
            break
        page.wait_for_timeout(250)
    return img, counts


def _overlay_text(page) -> str:
    box = page.locator("#vista-overlay")
    box.wait_for(state="visible", timeout=30_000)
    b = box.bounding_box()
    vw, vh = page.viewport_size["width"], page.viewport_size["height"]
    assert b is not None and b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= vw and b["y"] + b["height"] <= vh
    return box.inner_text()


def _assert_tells_the_answer(text: str) -> None:
    assert "VISTA: where map B sits in map A" in text
    assert "localised in map A, confidence" in text, text
    assert "support" in text and "associations" in text and "T_AB: yaw" in text and ") m" in text, text
    assert all(word in text for word in ("map A", "map B", "correct association", "wrong association")), text


def test_the_export_opened_from_disk_plays_the_scene_with_its_figures(exported):
    url = (exported.out / "index.html").resolve().as_uri()
    assert url.startswith("file://")
    with launch_chromium() as browser:
        context = browser.new_context(viewport={"width": 1280, "height": 720})
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url, wait_until="domcontentloaded", timeout=60_000)
        img, counts = _wait_for_scene(page)
        assert min(counts) > 50, f"orange and blue pixels from file://: {counts}"
        _assert_tells_the_answer(_overlay_text(page))
        context.close()
    assert not errors, errors


def test_an_export_too_large_to_embed_says_from_disk_how_to_serve_it(exported, tmp_path, monkeypatch):
    from vista_viewer import export as E
    monkeypatch.setattr(E, "EMBED_LIMIT_BYTES", 0)
    out = tmp_path / "big"
    out.mkdir()
    E.write_client(out, (exported.out / E.RECORDING).read_bytes(), "", E.serve_instructions(out))
    with launch_chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        page.goto((out / "index.html").as_uri(), wait_until="domcontentloaded", timeout=60_000)
        note = page.get_by_text("python3 -m http.server -d")
        note.wait_for(state="visible", timeout=30_000)
        assert str(out.resolve()) in note.inner_text() and "http://127.0.0.1:8000/" in note.inner_text()
        assert "VISTA demo" in page.locator("h1").first.inner_text()


def test_a_screenshot_of_the_served_export_shows_its_title_and_the_answer(exported, tmp_path):
    import cv2
    from tests.browser import screenshot
    with static_server(exported.out) as (port, asked), launch_chromium() as browser:
        context = browser.new_context(viewport={"width": 1280, "height": 720})
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{port}/", wait_until="domcontentloaded", timeout=60_000)
        _, counts = _wait_for_scene(page)
        assert min(counts) > 50, counts
        text = _overlay_text(page)
        _assert_tells_the_answer(text)
        shot = screenshot(page, tmp_path / "export.png")
        context.close()
    img = cv2.imread(str(shot))[..., ::-1]
    assert img.shape[:2] == (720, 1280)
    # the overlay is in the picture (its white box top-left) and so is the scene (both maps' colours)
    assert (np.abs(img[20:60, 20:200].astype(int) - 255) < 30).all(axis=-1).mean() > 0.5
    assert min(_near(img, ORANGE), _near(img, BLUE)) > 50
