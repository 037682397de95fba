"""The inspector's live mode in a real browser: map B grows over map A and the status changes as frames come.

Named to run after test_viewer_browser.py: run before it, in one process, the inspector's gamma re-match there
misses its partial results (an interaction between the two servers not found yet; see the closing note)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tests.browser import free_port, open_viser_page, read_text, require_chromium, wait_for_text, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_the_live_view_shows_map_b_growing_and_the_status_changing(viewer_runs, make_sequence):
    require_chromium()
    from vista_viewer.live import LiveViewer, timeline_image
    seq = make_sequence(scene="highbay-1", camera="oblique", trajectory="loop", frames=60, drift=0.0)
    params = viewer_runs["params"].replace(online={"update_every": 10})  # its final answer: the offline one, localized
    viewer = LiveViewer(viewer_runs["nadir"], seq, params, port=free_port(), speed=float("inf"), workers=1)
    try:
        with open_viser_page(viewer.server, wait_for="no answer yet", timeout_s=90) as session:
            page = session.page
            viewer.start()
            seen, statuses = [], []

            def sample():
                text = read_text(page, re.compile(r"map B: \d+ landmarks"), timeout_s=5)
                n = int(re.search(r"map B: (\d+) landmarks", text).group(1))
                if not seen or n != seen[-1]:
                    seen.append(n)
                status = read_text(page, re.compile(r"^(localized|ambiguous|not_localized)"), timeout_s=5)
                if not statuses or statuses[-1] != status.split()[0]:
                    statuses.append(status.split()[0])
                return viewer.done.is_set()

            wait_for_text(page, re.compile(r"map B: \d+ landmarks"), timeout_s=300)
            wait_until(sample, 600, interval_s=0.3, message="the stream never finished")
            assert viewer.error is None
            events = viewer.ol.events
            # the last update reaches the page over the websocket a moment after the stream ends
            wait_for_text(page, f"map B: {events[-1].landmarks_b} landmarks", timeout_s=60)
            sample()
            assert len(seen) >= 2 and seen == sorted(seen), seen  # map B grew, in the page
            assert seen[-1] == events[-1].landmarks_b and viewer.map_b_points == events[-1].landmarks_b
            assert events[-1].status == "localized" and len({e.status for e in events}) >= 2
            assert len(statuses) >= 2 and statuses[-1] == "localized", statuses  # the page's status changed
            first = next(e for e in events if e.status == "localized")
            wait_for_text(page, f"first localisation: frame {first.frame} ")
            strip = timeline_image(events, len(viewer.sequence))
            x = int(first.frame * strip.shape[1] / len(viewer.sequence))
            assert np.array_equal(strip[0, x], (255, 0, 200))  # the first fix is marked on the timeline
    finally:
        viewer.stop()
