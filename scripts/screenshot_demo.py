"""Screenshot of the demo inspector for the README: ``python scripts/screenshot_demo.py [--data data]``.

Runs (or reuses) ``vista demo``'s pipeline, starts the inspector, opens it in headless
Chromium (Debian's /usr/bin/chromium), selects the best submap pair with map B moved by
its T_AB, and writes docs/images/demo.png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT / "data")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "demo.png")
    args = ap.parse_args()
    from tests.browser import free_port, open_viser_page, screenshot, select_dropdown, wait_for_text
    from vista_core import demo
    from vista_viewer.app import PLACEMENTS, ViewerApp

    paths = demo.prepare(args.data)
    app = ViewerApp(paths.run("nadir"), paths.run("oblique"), paths.match, port=free_port())
    try:
        assert app.wait_idle(600), "the inspector did not settle"
        with open_viser_page(app.server, viewport=(1600, 1000), wait_for="γ min distance (m)", timeout_s=120) as s:
            select_dropdown(s.page, "Submap pair", app.pair_pick.options[1], handle=app.pair_pick)
            select_dropdown(s.page, "Map B", PLACEMENTS[1], handle=app.placement)
            app.frame_slider.value = 120
            wait_for_text(s.page, "associations correct", timeout_s=60)
            centre = app.maps[0].mu.mean(0)
            s.client.camera.look_at = tuple(centre)
            s.client.camera.position = tuple(centre + [0.0, -9.0, 8.0])
            s.page.wait_for_timeout(4000)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            screenshot(s.page, args.out)
    finally:
        app.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
