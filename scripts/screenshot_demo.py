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
    from tests.browser import free_port, open_viser_page, screenshot, select_dropdown, set_checkbox, wait_for_text
    from vista_core import demo
    import numpy as np

    from vista_viewer import scene as S
    from vista_viewer.app import ViewerApp

    paths = demo.prepare(args.data)
    app = ViewerApp(paths.run("nadir"), paths.run("oblique"), paths.match, port=free_port())
    try:
        assert app.wait_idle(600), "the inspector did not settle"
        with open_viser_page(app.server, viewport=(1600, 1000), wait_for="γ min distance (m)", timeout_s=120) as s:
            select_dropdown(s.page, "Submap pair", app.pair_pick.options[1], handle=app.pair_pick)
            set_checkbox(s.page, "Submap windows", False, handle=app.show_windows)
            app.frame_slider.value = 120
            wait_for_text(s.page, "associations correct", timeout_s=60)
            # both maps (B beside A) and the selected pair's lines between them, from above and in front
            both = np.concatenate([app.maps[0].mu, S.transform_points(app._place_b(), app.maps[1].mu)])
            target = tuple(float(v) for v in both.mean(0))
            s.client.camera.up_direction = (0.0, 0.0, 1.0)
            s.client.camera.position = (target[0], target[1] - 14.0, target[2] + 13.0)
            s.client.camera.look_at = target
            s.page.wait_for_timeout(6000)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            screenshot(s.page, args.out)
    finally:
        app.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
