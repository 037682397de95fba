"""Screenshots of the inspector on real imagery for docs/RESULTS.md:
``python scripts/screenshot_real.py --run NAME=RUN [--run NAME=RUN ...] [--out docs/images]``.

For each `vista map` folder (e.g. the Brighton and TUM runs that docs/RESULTS.md's "Real
imagery" commands build) it starts the inspector on that one map, opens it in headless
Chromium (Debian's /usr/bin/chromium) at 1400 x 900, opens the Tracks panel on the longest
track of a kept landmark, at the middle frame of that track (the real photo with its tracked
masks tinted and the track's path), frames the scene on that landmark, and writes
OUT/inspector-NAME.png, palette-reduced when it would exceed 400 KB.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MAX_BYTES = 400 << 10


def longest_kept_track(run_dir: Path) -> tuple[int, int]:
    """(track id, middle frame) of the kept landmark seen in the most frames."""
    from vista_core.mapping.runs import load_run
    run = load_run(run_dir)
    tracks = run.tracks()
    row = {int(t): i for i, t in enumerate(tracks.track_id)}
    best = max((len(tracks.detections(row[int(t)])[0]), int(t)) for t in run.map.track if int(t) in row)
    frames = tracks.detections(row[best[1]])[0]
    return best[1], int(frames[len(frames) // 2])


def shrink(path: Path) -> None:
    """Re-encode ``path`` with a 256-colour palette when it is larger than MAX_BYTES."""
    if path.stat().st_size <= MAX_BYTES:
        return
    from PIL import Image
    Image.open(path).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def capture(name: str, run_dir: Path, out: Path) -> Path:
    from tests.browser import free_port, gui_folder, open_viser_page, screenshot
    from vista_viewer.app import ViewerApp

    track, frame = longest_kept_track(run_dir)
    app = ViewerApp(run_dir, port=free_port())
    try:
        assert app.wait_idle(900), "the inspector did not settle"
        with open_viser_page(app.server, viewport=(1400, 900), wait_for="k-sigma", timeout_s=120) as s:
            view = app.views[s.client.client_id]
            gui_folder(s.page, "Tracks").click()  # collapsed by default
            # set on the server: the View panel has a "Frame" control too, which a label cannot tell apart
            view.tracks.frame.value = frame
            view.track_browser.show_frame()  # the frame's tracks become the Track options
            view.tracks.track.value = str(track)
            view.track_browser.on_track()  # the track's path on the photo, the scene framed on it
            s.page.wait_for_timeout(8000)  # software WebGL: let the camera move and the frames settle
            path = screenshot(s.page, out / f"inspector-{name}.png")
    finally:
        app.stop()
    shrink(path)
    print(f"wrote {path} ({path.stat().st_size // 1024} KB): track {track} at frame {frame}")
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, metavar="NAME=RUN",
                    help="a picture name and the `vista map` folder to show (repeatable)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = ap.parse_args()
    for item in args.run:
        name, sep, run = item.partition("=")
        if not sep or not name or not run:
            ap.error(f"--run {item!r}: expected NAME=RUN")
        capture(name, Path(run), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
