"""The export of an online run in a real browser, from a plain static file server: the recording plays, map B
grows and the status timeline turns to localised.

Named to run after test_viewer_browser.py, as test_viewer_zz_live_browser.py (see its docstring)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser import launch_chromium, require_chromium, wait_until
from tests.test_export_browser import _near, _png, static_server
from tests.test_online_export import decode

pytestmark = [pytest.mark.browser, pytest.mark.slow]

BLUE, GREEN, GREY = (40, 150, 255), (40, 200, 80), (150, 150, 150)


def test_the_online_export_plays_map_b_growing_and_the_status_changing(online_loc, tmp_path):
    require_chromium()
    from vista_core.localization.replay import read_events
    from vista_viewer.online_export import export_online
    done = export_online(online_loc, tmp_path / "story")
    events = read_events(online_loc / "events.jsonl")
    rec = decode((done.out / "scene.viser").read_bytes())
    times = [t for t, m in rec["messages"] if m.get("name") == "/live/hud/status" and m["type"] == "SceneNodeUpdateMessage"]
    k = next(i for i, e in enumerate(events) if e.status == "localized")
    assert k > 0 and events[0].status != "localized"
    with static_server(done.out) as (port, asked), launch_chromium() as browser:
        page = browser.new_context(viewport={"width": 960, "height": 640}).new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"http://127.0.0.1:{port}/", wait_until="domcontentloaded", timeout=60_000)
        page.wait_for_function(
            """() => { const c = document.querySelector('canvas[data-engine^="three.js"]');
                       return c !== null && c.width > 0 && getComputedStyle(c).opacity === '1'; }""", timeout=90_000)
        clock = page.locator("input.mantine-NumberInput-input").first

        def playback_time() -> float:
            try:
                return float(clock.input_value(timeout=5_000))
            except ValueError:
                return -1.0

        seen = [playback_time()]
        wait_until(lambda: seen.append(playback_time()) or seen[-1] >= times[0], 120, interval_s=0.2,
                   message="the recording never played")
        assert max(seen) > min(seen)  # the clock ran on its own: the recording plays
        canvas = page.locator('canvas[data-engine^="three.js"]')

        def at(t: float) -> np.ndarray:
            """The canvas paused at time ``t`` of the recording (typed into the player's clock: it pauses)."""
            for _ in range(5):  # typed while the clock re-renders, the value can come out mixed: type it again
                clock.fill(f"{t:.2f}")
                page.wait_for_timeout(500)
                if abs(playback_time() - t) < 0.06:
                    break
            assert abs(playback_time() - t) < 0.06, (playback_time(), t)
            page.wait_for_timeout(1000)
            return _png(canvas.screenshot(animations="disabled", timeout=60_000))

        early, late = at(times[0] + 0.1), at(times[-1] + 0.1)
        before_fix = at(times[k - 1] + 0.1)
        blue = [_near(early, BLUE, 40), _near(late, BLUE, 40)]
        assert blue[1] > blue[0] > 0, blue  # map B grew
        # the timeline above map A: grey (not localised) before the first fix, green (localised) at the end
        assert _near(before_fix, GREEN, 30) < _near(late, GREEN, 30), (_near(before_fix, GREEN, 30), _near(late, GREEN, 30))
        assert _near(early, GREY, 12) > 0
    assert not errors, errors
    assert "/scene.viser" in asked
