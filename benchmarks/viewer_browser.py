"""Inspector latency and frame time in a real browser (headless Chromium, software WebGL), on the demo maps; writes JSON.

    python benchmarks/viewer_browser.py [--data data] [--out benchmarks/results/viewer_browser.json]
                                        [--viewport 1600x1000] [--repeat 3]

Opens the inspector on the demo's maps and match (made by ``vista demo`` if missing) in
Chromium with SwiftShader (CPU) WebGL and, for each interaction a user makes (step the
frame slider, scrub it, pick a track, select a pair, toggle all windows, change k-sigma,
change the placement of map B), measures in the page, from the moment the browser sends
the change to the server (a scrub sends ten: from the first, or from the last, where the
user stops):

- ``first_change_ms``: from the first update sent to the end of the first frame drawn
  after the server's first scene message;
- ``visible_ms``: from the last update sent to the end of the first frame drawn after the
  server's last scene message (the whole change on screen; it includes the inspector's
  0.6 s camera glide where the interaction moves the camera); ``server_ms`` (to the first
  answer), ``stream_ms`` (first to last answer) and ``render_ms`` (last answer to its frame
  drawn) split it;
- what was sent: websocket frames and bytes each way, and the bytes per scene node and
  message type (decoded from viser's wire format), to show that an update re-sends only
  what changed.

The page is instrumented before viser's client starts: viser's websocket lives in a web
worker, so the page times what crosses between it and the worker; frames are the
animation-frame ticks in which three.js cleared the canvas (the client draws on demand).
Frame time: drawn frames while idle (the client's 1 Hz heartbeat) and while orbiting the
camera with the mouse, with and without the covariance ellipsoids. Not a test: its figures
depend on the machine and its load (recorded with them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

# the repository root: tests/browser.py drives Chromium, and this checkout's packages are the ones measured
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from tests.browser import (  # noqa: E402
    free_port, gui_control_by_handle, launch_chromium, open_folder, select_dropdown, set_checkbox, wait_for_viser,
    wait_until,
)

TARGET_S = 2.0
QUIET_S = 1.5          # no server message for this long: the interaction is over
INTERACTION_TIMEOUT_S = 120.0

# Runs before any of the page's scripts.
INSTRUMENT = r"""
(() => {
  const vb = window.__vb = {inb: [], out: [], ticks: []};
  // viser's websocket lives in a worker: time what crosses between the page and it
  const W = window.Worker;
  function Wrapped(...args) {
    const w = new W(...args);
    w.addEventListener('message', (e) => {
      const d = e.data;
      if (d && d.type === 'message_batch') vb.inb.push([performance.now(), d.messages.map((m) => m.type)]);
    });
    const post = w.postMessage.bind(w);
    w.postMessage = (d, t) => {
      if (d && d.type === 'send') vb.out.push([performance.now(), d.message.type]);
      return post(d, t);
    };
    return w;
  }
  Wrapped.prototype = W.prototype;
  window.Worker = Wrapped;
  // one entry per animation-frame tick [start, end, drew]; drew when three.js cleared the canvas
  let tick = null;
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => raf((ts) => {
    if (tick === null || tick.ts !== ts) { tick = {ts: ts, t0: performance.now(), t1: 0, drew: false}; vb.ticks.push(tick); }
    const mine = tick;
    try { cb(ts); } finally { mine.t1 = performance.now(); }
  });
  for (const C of [window.WebGL2RenderingContext, window.WebGLRenderingContext]) {
    if (!C) continue;
    const clear = C.prototype.clear;
    C.prototype.clear = function (mask) { if (tick !== null) tick.drew = true; return clear.call(this, mask); };
  }
})();
"""

RESET = "() => { const v = window.__vb; v.inb.length = 0; v.out.length = 0; v.ticks.length = 0; return performance.now(); }"
COLLECT = "() => { const v = window.__vb; return {now: performance.now(), inb: v.inb, out: v.out, " \
          "ticks: v.ticks.map((t) => [t.t0, t.t1, t.drew])}; }"
STATE = "() => { const v = window.__vb; return [performance.now(), v.inb.length ? v.inb[v.inb.length - 1][0] : null, " \
        "v.out.filter((o) => o[1] === 'GuiUpdateMessage').length]; }"


def is_gui(message_type: str) -> bool:
    """Messages that only touch the panels (never the 3D scene), as viser's client sorts them."""
    return message_type.startswith("Gui") or "Notification" in message_type or message_type == "SetGuiPanelLabelMessage"


# ----------------------------------------------------------------------------- wire format

class Wire:
    """The page's websocket frames as Playwright sees them, with viser's messages decoded."""

    def __init__(self) -> None:
        self.frames: list[tuple[str, int, bytes | None]] = []

    def attach(self, page) -> None:
        def on_socket(ws) -> None:
            ws.on("framereceived", lambda p: self.frames.append(("in", len(p), p if isinstance(p, bytes) else None)))
            ws.on("framesent", lambda p: self.frames.append(("out", len(p), None)))
        page.on("websocket", on_socket)

    def take(self) -> list[tuple[str, int, bytes | None]]:
        out, self.frames = self.frames, []
        return out


def decode_frame(payload: bytes) -> list[tuple[str, str | None, int]]:
    """(type, scene node name, bytes) of each message in one server -> client frame (viser's hybrid layout:
    sizes, zstd msgpack, 8-byte aligned binary buffers); a message's bytes are its arrays plus its msgpack."""
    import msgspec
    import zstandard
    size, compressed = int.from_bytes(payload[:8], "little"), int.from_bytes(payload[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(payload[16:16 + compressed],
                                                                           max_output_size=size))
    lengths = inner.get("binaryBufferLengths") or ()
    out = []
    for m in inner["messages"]:
        binary = 0
        stack = [m]
        while stack:  # the arrays a message refers to: {"__binary_index": i, ...} placeholders
            v = stack.pop()
            if isinstance(v, dict):
                if "__binary_index" in v:
                    binary += int(lengths[v["__binary_index"]])
                else:
                    stack.extend(v.values())
            elif isinstance(v, (list, tuple)):
                stack.extend(v)
        out.append((m["type"], m.get("name"), binary + len(msgspec.msgpack.encode(m))))
    return out


def summarize_wire(frames: list[tuple[str, int, bytes | None]]) -> dict:
    by: dict[str, dict] = defaultdict(lambda: {"messages": 0, "bytes": 0})
    for direction, _, payload in frames:
        if direction != "in" or payload is None:
            continue
        for typ, name, n in decode_frame(payload):
            key = f"{typ} {name}" if name else typ
            by[key]["messages"] += 1
            by[key]["bytes"] += n
    return {"frames_in": sum(d == "in" for d, *_ in frames), "bytes_in": sum(n for d, n, _ in frames if d == "in"),
            "frames_out": sum(d == "out" for d, *_ in frames), "bytes_out": sum(n for d, n, _ in frames if d == "out"),
            "by_message": dict(sorted(by.items(), key=lambda kv: -kv[1]["bytes"]))}


# ----------------------------------------------------------------------------- measuring

def settle(page, mark: float, timeout_s: float = INTERACTION_TIMEOUT_S) -> None:
    """Wait until the browser has sent the change and the server has been quiet for QUIET_S."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        page.wait_for_timeout(200)
        now, last_in, sent = page.evaluate(STATE)
        if sent and last_in is not None and now - last_in > QUIET_S * 1000:
            return
        if sent and last_in is None and now - mark > 10_000:
            return  # the server answered nothing (a change with no visible effect)
        if not sent and now - mark > 10_000:
            raise RuntimeError("the action sent no update (the control already had that value?)")
    raise TimeoutError("the interaction did not settle")


def timeline(log: dict, mark: float) -> dict:
    """The interaction's figures from the page's log (times in ms, page clock)."""
    sends = [t for t, typ in log["out"] if typ == "GuiUpdateMessage" and t >= mark]
    if not sends:
        raise RuntimeError("the browser sent no GUI update")
    t_send = sends[-1]  # a scrub sends many: visible from the last (where the user stopped)
    inb = [(t, types) for t, types in log["inb"] if t >= sends[0]]
    scene = [t for t, types in inb if any(not is_gui(x) for x in types)]
    drawn = [(t0, t1) for t0, t1, drew in log["ticks"] if drew]

    def drawn_after(t: float) -> float | None:
        ends = [t1 for t0, t1 in drawn if t0 >= t]
        return min(ends) if ends else None

    after = [t for t, _ in inb if t >= t_send]
    first_in = after[0] if after else None
    last_in = inb[-1][0] if inb else None
    last_scene = scene[-1] if scene else None
    visible = drawn_after(last_scene) if last_scene is not None else last_in
    first = (drawn_after(scene[0]) if scene else first_in)
    frames = [(t0, t1) for t0, t1 in drawn if visible is not None and sends[0] <= t0 <= visible]
    ms = lambda t: None if t is None else round(t - t_send, 1)  # noqa: E731
    return {
        "first_change_ms": None if first is None else round(first - sends[0], 1),  # from the first update sent
        "visible_ms": ms(visible),
        "server_ms": ms(first_in),
        "stream_ms": None if first_in is None or last_scene is None else round(last_scene - first_in, 1),
        "render_ms": None if visible is None or last_scene is None else round(visible - last_scene, 1),
        "updates_sent": len(sends), "batches_in": len(inb), "scene_batches_in": len(scene),
        "frames_drawn": len(frames), "longest_frame_ms": round(max((t1 - t0 for t0, t1 in frames), default=0.0), 1),
        "gui_only": not scene,
    }


def measure(page, wire: Wire, act: Callable[[], None]) -> dict:
    page.wait_for_timeout(500)
    wire.take()
    mark = page.evaluate(RESET)
    act()
    settle(page, mark)
    log = page.evaluate(COLLECT)
    out = timeline(log, mark)
    out.update(summarize_wire(wire.take()))
    return out


def frame_times(page, seconds: float, drag: tuple[float, float, float] | None = None) -> dict:
    """Drawn frames over ``seconds`` idle, or while dragging the mouse (x, y, width) to orbit the camera."""
    page.evaluate(RESET)
    t0 = time.monotonic()
    if drag is None:
        page.wait_for_timeout(seconds * 1000)
    else:
        x, y, w = drag
        page.mouse.move(x, y)
        page.mouse.down()
        k = 0
        while time.monotonic() - t0 < seconds:  # back and forth across a third of the canvas
            k += 1
            phase = (k % 40) / 40
            dx = w * (phase if phase < 0.5 else 1 - phase)
            page.mouse.move(x + dx, y + 0.1 * dx, steps=2)
            page.wait_for_timeout(30)
        page.mouse.up()
    log = page.evaluate(COLLECT)
    drawn = [(a, b) for a, b, d in log["ticks"] if d]
    starts = np.array([a for a, _ in drawn])
    gaps = np.diff(starts) if len(starts) > 1 else np.zeros(0)
    span = (starts[-1] - starts[0]) / 1000 if len(starts) > 1 else 0.0
    return {"seconds": round(time.monotonic() - t0, 2), "frames_drawn": len(drawn),
            "fps": round((len(drawn) - 1) / span, 2) if span > 0 else 0.0,
            "frame_interval_ms": _stats(gaps), "main_thread_ms_per_frame": _stats([b - a for a, b in drawn])}


def _stats(values) -> dict:
    v = np.asarray(list(values), float)
    if len(v) == 0:
        return {}
    return {"median": round(float(np.median(v)), 1), "p95": round(float(np.percentile(v, 95)), 1),
            "max": round(float(v.max()), 1), "n": int(len(v))}


def _median(runs: list[dict], key: str) -> float | None:
    vals = [r[key] for r in runs if r.get(key) is not None]
    return round(statistics.median(vals), 1) if vals else None


# ----------------------------------------------------------------------------- the session

def interactions(page, view, repeat: int) -> dict[str, list[Callable[[], None]]]:
    """Per interaction, ``repeat`` actions a user makes in the page."""
    data = view.data
    frame = gui_control_by_handle(page, view.tracks.frame).locator("[role=slider]")
    k_sigma = gui_control_by_handle(page, view.landmarks.k_sigma).locator("[role=slider]")
    pairs = list(view.pairs.pick.options[1:1 + repeat])
    placements = [o for o in view.pairs.placement.options if o != view.pairs.placement.value]

    def step(thumb, key: str) -> Callable[[], None]:
        return lambda: thumb.press(key)

    def scrub() -> None:
        for _ in range(10):
            frame.press("ArrowRight")

    def track(n: int) -> Callable[[], None]:
        def act() -> None:
            options = [o for o in view.tracks.track.options if o not in ("(none)",)
                       and int(o) in data.maps[0].landmark_of]
            select_dropdown(page, "Track", options[n % len(options)], handle=view.tracks.track)
        return act

    return {
        "frame_slider_step": [step(frame, "ArrowRight") for _ in range(repeat)],
        "frame_slider_scrub_10": [scrub for _ in range(repeat)],
        "pick_track": [track(n) for n in range(repeat)],
        "select_pair": [lambda o=o: select_dropdown(page, "Submap pair", o, handle=view.pairs.pick) for o in pairs],
        "all_windows_on": [lambda: set_checkbox(page, "All windows", True, handle=view.landmarks.all_windows)],
        "all_windows_off": [lambda: set_checkbox(page, "All windows", False, handle=view.landmarks.all_windows)],
        "k_sigma_step": [step(k_sigma, "ArrowRight" if n % 2 == 0 else "ArrowLeft") for n in range(repeat)],
        "placement": [lambda o=placements[n % len(placements)]: select_dropdown(page, "Map B", o,
                                                                                 handle=view.pairs.placement)
                      for n in range(repeat)],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "viewer_browser.json")
    ap.add_argument("--viewport", default="1600x1000")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--orbit-s", type=float, default=6.0)
    args = ap.parse_args()
    width, height = (int(x) for x in args.viewport.lower().split("x"))

    from vista_core.experiments import demo
    from vista_viewer.app import ViewerApp
    paths = demo.prepare(args.data, quiet=True)
    app = ViewerApp(paths.run("nadir"), paths.run("oblique"), paths.match, port=free_port(), workers=1)
    result: dict = {"machine": {"cores": os.cpu_count(), "platform": platform.platform(),
                                "load_average": list(os.getloadavg())},
                    "viewport": [width, height], "webgl": "SwiftShader (CPU) through ANGLE", "target_s": TARGET_S,
                    "landmarks": {m.key: int(len(m.mu)) for m in app.data.maps}}
    try:
        assert app.wait_idle(600), "the inspector's search did not finish"
        with launch_chromium() as browser:
            context = browser.new_context(viewport={"width": width, "height": height})
            context.add_init_script(INSTRUMENT)
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            wire = Wire()
            wire.attach(page)
            t0 = time.perf_counter()
            known = set(app.server.get_clients())
            page.goto(app.url, wait_until="domcontentloaded", timeout=120_000)
            client = wait_for_viser(page, server=app.server, known_clients=known, wait_for="k-sigma", timeout_s=120)
            view = wait_until(lambda: app.views.get(client.client_id), 60)
            page.wait_for_function("() => window.__vb.ticks.some((t) => t.drew)", timeout=120_000)
            result["page_ready_s"] = round(time.perf_counter() - t0, 2)
            result["initial_scene"] = summarize_wire(wire.take())
            page.wait_for_timeout(3000)  # the first camera framing and the client's pixel-ratio adaptation
            open_folder(page, "Tracks", "Track")
            # a pair to place, and not one of those the measurements select
            select_dropdown(page, "Submap pair", view.pairs.pick.options[-1], handle=view.pairs.pick)
            page.wait_for_timeout(2000)
            runs: dict[str, list[dict]] = {}
            for name, acts in interactions(page, view, args.repeat).items():
                runs[name] = []
                for act in acts:
                    runs[name].append(measure(page, wire, act))
                    r = runs[name][-1]
                    print(f"{name:24s} visible {r['visible_ms']} ms (first change {r['first_change_ms']}, server "
                          f"{r['server_ms']}, render {r['render_ms']}) · {r['bytes_in']:,} B in", flush=True)
            result["interactions"] = {
                name: {"visible_ms": _median(rs, "visible_ms"), "first_change_ms": _median(rs, "first_change_ms"),
                       "max_visible_ms": max((r["visible_ms"] or 0.0) for r in rs), "runs": rs}
                for name, rs in runs.items()}
            box = page.locator('canvas[data-engine^="three.js"]').bounding_box()
            drag = (box["x"] + 0.25 * box["width"], box["y"] + 0.5 * box["height"], box["width"] / 3)
            result["frame_time"] = {"idle": frame_times(page, 5.0), "orbit": frame_times(page, args.orbit_s, drag)}
            # what the frame is made of: the same orbit with the ellipsoids off (the panel's checkbox)
            set_checkbox(page, "Ellipsoids", False, handle=view.landmarks.ellipsoids)
            page.wait_for_timeout(1500)
            result["frame_time"]["orbit_without_ellipsoids"] = frame_times(page, args.orbit_s, drag)
            set_checkbox(page, "Ellipsoids", True, handle=view.landmarks.ellipsoids)
            result["over_target"] = [n for n, r in result["interactions"].items()
                                     if (r["max_visible_ms"] or 0) > 1000 * TARGET_S]
            result["page_errors"] = errors
            context.close()
    finally:
        app.stop()
    result["machine"]["load_average_after"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("page_ready_s", "over_target", "frame_time")}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
