"""Screenshots of the demo inspector for the README: ``python scripts/screenshot_demo.py [--data data]``.

Runs (or reuses) ``vista demo``'s pipeline, starts the inspector, opens it in headless
Chromium (Debian's /usr/bin/chromium) at 1600 x 1000 and writes two pictures: the view a
new user gets (docs/images/demo.png), and the strongest submap pair selected, map B moved
by its T_AB (docs/images/demo-pair.png).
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
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = ap.parse_args()
    from tests.browser import free_port, open_viser_page, screenshot, select_dropdown, wait_for_text
    from vista_core.experiments import demo
    from vista_viewer.app import ViewerApp

    paths = demo.prepare(args.data)
    app = ViewerApp(paths.run("nadir"), paths.run("oblique"), paths.match, port=free_port())
    try:
        assert app.wait_idle(900), "the inspector did not settle"
        with open_viser_page(app.server, viewport=(1600, 1000), wait_for="γ min distance (m)", timeout_s=120) as s:
            view = app.views[s.client.client_id]
            s.page.wait_for_timeout(8000)  # software WebGL: let the first frames settle
            args.out.mkdir(parents=True, exist_ok=True)
            screenshot(s.page, args.out / "demo.png")
            select_dropdown(s.page, "Submap pair", view.pairs.pick.options[1], handle=view.pairs.pick)
            select_dropdown(s.page, "Map B", "moved by the pair's T_AB", handle=view.pairs.placement)
            wait_for_text(s.page, "verdict:", timeout_s=60)
            view.frame_on("selection")
            s.page.wait_for_timeout(8000)
            screenshot(s.page, args.out / "demo-pair.png")
    finally:
        app.stop()
    print(f"wrote {args.out / 'demo.png'} and {args.out / 'demo-pair.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
