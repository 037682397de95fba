"""A demo that travels: the inspector's scene as a viser recording, with viser's own client, as static files.

``export_demo`` draws the scene the inspector would show for the strongest submap pair
(both maps with their landmarks, ellipsoids, trajectories and frustums; the pair's windows
and correspondence lines) with the inspector's own layers (``app.View``), on a viser server
of its own that no browser ever joins, and records that server's scene with viser's
serializer. The folder it writes holds::

    index.html       viser's client bundle (copied from the installed viser package), opening scene.viser,
                     with an overlay: the title, the answer's figures and the legend
    scene.viser      the recording (zstd-compressed msgpack, viser's playback format)
    README.txt       how to serve it

and plays in any browser from any static file server: the client reads the recording with
``?playbackPath=scene.viser`` (index.html adds it when the URL has none) and opens no
websocket. Opened from disk (``file://``, where a browser fetches no file), index.html plays
the copy of the recording it embeds (viser's own embed mode), or, when the recording is too
large to embed, says how to serve the folder, with the one command.

The recording is a loop that opens on the story: map B where the localisation puts it (else
the strongest pair's T_AB) over A. The camera flies to the strongest pair and circles it,
comes back, and B glides out to where it started, beside A, and back onto its place. Only
scene nodes and camera moves are recorded: the panels (sliders, texts, the plot) are GUI,
which viser leaves out of recordings, so the figures are in the overlay.
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import json
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from vista_core.errors import VistaError
from vista_core.data.geometry import make_pose, matrix_to_quat, quat_to_matrix
from vista_viewer import layers as L
from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer import state as ST

if TYPE_CHECKING:
    from vista_viewer.app import View, ViewerApp

RECORDING = "scene.viser"
STEP_S = 0.05          # 20 recorded steps per second: smooth enough, small enough
HOLD_S = 1.5           # pauses between the tour's moves
MOVE_B_S = 3.0         # map B gliding from beside A onto its place
FLY_S = 2.0            # the camera flying to the pair
ORBIT_S = 8.0          # the camera circling the pair
ORBIT_DEG = 120.0
OPEN_HOLD_S = 3.0      # the opening frame (the answer) stays this long
EMBED_LIMIT_BYTES = 24_000_000  # larger recordings are not embedded: from disk, the page says how to serve them


@dataclass(frozen=True)
class Exported:
    """What ``export_demo`` wrote."""

    out: Path
    pair: tuple[int, int] | None   # the submap pair shown, or None
    duration_s: float              # length of the recorded loop
    recording_bytes: int
    embedded: bool = True          # index.html holds the recording too, so it plays from disk (file://)

    def url(self, port: int = 8000, host: str = "127.0.0.1") -> str:
        return f"http://{host}:{port}/?playbackPath={RECORDING}"

    def serve_command(self, port: int = 8000) -> str:
        return f"python3 -m http.server -d {shlex.quote(str(self.out))} {port}"


def client_build() -> Path:
    """The installed viser package's client bundle (the folder with its index.html)."""
    import viser
    build = Path(viser.__file__).resolve().parent / "client" / "build"
    if not (build / "index.html").is_file():
        raise VistaError(f"{build}: viser's client build is missing (reinstall viser)")
    return build


# Over http(s) the client reads ?playbackPath= when it starts (added when the URL has none). From disk
# (file://) no fetch works: viser's embed mode reads the recording from window.__VISER_EMBED_DATA__ instead.
_OPEN_RECORDING = ('<script>(function(){if(location.protocol==="file:")return;'
                   'var q=new URLSearchParams(location.search);'
                   'if(!q.has("playbackPath")){q.set("playbackPath",' + json.dumps(RECORDING) + ');'
                   'history.replaceState(null,"",location.pathname+"?"+q.toString()+location.hash);}})();</script>')
_EMBED = '<script>if(location.protocol==="file:"){{window.__VISER_EMBED_DATA__="{data}";}}</script>'
# too large to embed: from disk, the page is the instruction (viser's client is not started at all)
_SERVE_ONLY = ('<script>if(location.protocol==="file:"){{document.addEventListener("DOMContentLoaded",function(){{'
               'document.body.innerHTML={page};}});}}</script>')


def serve_instructions(out: Path, port: int = 8000) -> str:
    """What to do with the folder: the one command that serves it, and the address to open."""
    return (f"Serve this folder, then open http://127.0.0.1:{port}/ : "
            f"python3 -m http.server -d {shlex.quote(str(out.resolve()))} {port}")


def write_client(out: Path, recording: bytes, overlay: str, instructions: str) -> None:
    """Copy viser's client bundle into ``out``, its index.html opening the recording (embedded too, for file://,
    when it is small enough, otherwise a page with ``instructions``) under the ``overlay``."""
    build = client_build()
    shutil.copytree(build, out, dirs_exist_ok=True)
    page = (build / "index.html").read_text(encoding="utf-8")
    head_end = page.index("</head>")  # where viser's own as_html() injects its embedded scene
    if len(recording) <= EMBED_LIMIT_BYTES:
        offline = _EMBED.format(data=base64.b64encode(recording).decode("ascii"))
    else:
        notice = (f'<div style="font:16px sans-serif;margin:3em;max-width:48em">'
                  f'<h1>VISTA demo</h1><p>This page plays a recording that a browser cannot read from disk. '
                  f'{html.escape(instructions)}</p></div>')
        offline = _SERVE_ONLY.format(page=json.dumps(notice))
    body_end = page.rindex("</body>")
    (out / "index.html").write_text(page[:head_end] + _OPEN_RECORDING + offline + page[head_end:body_end] + overlay
                                    + page[body_end:], encoding="utf-8")


# ----------------------------------------------------------------------------- the overlay

OVERLAY_CSS = (
    "#vista-overlay{position:fixed;top:12px;left:12px;z-index:10000;max-width:min(34em,46vw);padding:10px 14px;"
    "background:rgba(255,255,255,0.92);color:#111;border-radius:8px;box-shadow:0 1px 6px rgba(0,0,0,0.25);"
    "font:13px/1.35 system-ui,sans-serif;pointer-events:none}"
    "#vista-overlay h1{font-size:17px;margin:0 0 2px}#vista-overlay .sub{color:#555;margin:0 0 8px}"
    "#vista-overlay .answer{font-size:14px;margin:0 0 4px}#vista-overlay p{margin:2px 0}"
    "#vista-overlay ul{list-style:none;padding:0;margin:8px 0 0;display:flex;flex-wrap:wrap;gap:2px 12px}"
    "#vista-overlay li span{display:inline-block;width:10px;height:10px;border-radius:2px;margin-right:4px;"
    "vertical-align:-1px}")
STATUS_WORDS = {"localized": "localised", "ambiguous": "ambiguous (two answers are close)",
                "not_localized": "not localised"}


def legend_items(snap: ST.Snapshot) -> list[tuple[tuple[int, int, int], str]]:
    """(colour, meaning) of what the export draws."""
    items = [(S.MAP_COLORS["a"], "map A"), (S.MAP_COLORS["b"], "map B"), (L.GREY, "left out by Ω"),
             (S.HIGHLIGHT, "the pair's windows"), (S.CORRECT, "correct association"),
             (S.WRONG, "wrong association")]
    if snap.localization is not None and len(snap.localization.supporting_pairs):
        items.append((S.SUPPORT, "windows behind the answer"))
    return items


def answer_lines(data: ST.InspectorData, snap: ST.Snapshot, pair: tuple[int, int] | None) -> tuple[str, list[str]]:
    """The answer in words: (the headline, the figures with their units)."""
    loc = snap.localization
    lines: list[str] = []
    if loc is None:
        head = "no localisation (no search result)"
    else:
        head = f"Map B: {STATUS_WORDS.get(loc.status, loc.status)} in map A, confidence {loc.confidence:.2f}"
        lines.append(f"support {loc.support:.0f} associations (|S| summed over {len(loc.supporting_pairs)} agreeing "
                     f"submap pairs); the next answer {loc.second_support:.0f}")
        if loc.T_ab is not None:
            from vista_core.data.geometry import roll_pitch_yaw
            from vista_core.localization.answer import localization_error, succeeded
            r, p_, y = np.degrees(roll_pitch_yaw(loc.T_ab[:3, :3]))
            t = loc.T_ab[:3, 3]
            lines.append(f"T_AB: yaw {y:.1f}°, roll {r:.1f}°, pitch {p_:.1f}°, "
                         f"t = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) m")
            if data.t_true is not None:
                err = localization_error(loc.T_ab, data.t_true, data.maps[1].mu)
                ok = "within" if succeeded(err, snap.params.evaluation) else "outside"
                lines.append(f"error against the ground truth: {err['translation_m']:.3f} m, yaw "
                             f"{err['yaw_deg']:.2f}° ({ok} the success limits)")
    if pair is not None and snap.result is not None:
        k = snap.result.pairs.index(*pair)
        if k is not None:
            lines.append(f"shown up close: the strongest submap pair A{pair[0]} × B{pair[1]}, "
                         f"|S| = {int(snap.result.pairs.size[k])} associations")
    return head, lines


def overlay_html(data: ST.InspectorData, snap: ST.Snapshot, pair: tuple[int, int] | None) -> str:
    """The export's overlay: a title, the answer's figures and the legend, as a fixed HTML box."""
    esc = html.escape
    head, lines = answer_lines(data, snap, pair)
    names = " vs ".join(m.name for m in data.maps)
    legend = "".join(f'<li><span style="background:rgb{tuple(int(c) for c in rgb)}"></span>{esc(text)}</li>'
                     for rgb, text in legend_items(snap))
    body = "".join(f"<p>{esc(x)}</p>" for x in lines)
    return (f"<style>{OVERLAY_CSS}</style><div id=\"vista-overlay\" role=\"note\">"
            f"<h1>VISTA: where map B sits in map A</h1><p class=\"sub\">{esc(names)}</p>"
            f"<p class=\"answer\"><b>{esc(head)}</b></p>{body}<ul>{legend}</ul></div>")


# ----------------------------------------------------------------------------- the tour

def _ease(s: float) -> float:
    return 0.5 - 0.5 * np.cos(np.pi * s)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (xyzw), the short way round."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)


def glide(T0: np.ndarray, T1: np.ndarray, centre: np.ndarray, s: float) -> np.ndarray:
    """The rigid placement a fraction ``s`` of the way from T0 to T1, moving ``centre`` (map frame) in a
    straight line while turning about it (so a map turns in place rather than swinging about its origin)."""
    q = _slerp(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3]), s)
    R = quat_to_matrix(q)
    c = (1 - s) * S.transform_points(T0, centre[None])[0] + s * S.transform_points(T1, centre[None])[0]
    return make_pose(R, c - R @ centre)


class Recorder:
    """A serializer and its clock: scene changes land at the current time, camera moves are added to it."""

    def __init__(self, server):
        self.serializer = server.get_scene_serializer()
        self.t = 0.0

    def camera(self, position: np.ndarray, look_at: np.ndarray) -> None:
        # A server without clients has no camera handle to move, but viser records camera messages
        # (include_in_scene_serialization) and its player applies them: add them to the recording only.
        from viser import _messages
        self.serializer._insert_message(_messages.SetCameraLookAtMessage(tuple(float(x) for x in look_at)))
        self.serializer._insert_message(_messages.SetCameraPositionMessage(tuple(float(x) for x in position)))

    def sleep(self, seconds: float) -> None:
        self.serializer.insert_sleep(seconds)
        self.t += seconds


def _steps(seconds: float) -> int:
    return max(int(round(seconds / STEP_S)), 1)


def _fly(rec: Recorder, a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], seconds: float,
         each: Callable[[float], None] | None = None) -> None:
    """Camera from framing ``a`` to ``b`` (eased), calling ``each(s)`` at every step for scene changes."""
    n = _steps(seconds)
    for k in range(1, n + 1):
        s = _ease(k / n)
        if each is not None:
            each(s)
        rec.camera(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))
        rec.sleep(STEP_S)


def story_placement(view: "View") -> str:
    """The Map B placement that tells the story: moved by the localisation when it placed B, else by the
    selected pair's T_AB, else beside A."""
    loc = view.snapshot.localization
    if view.pairs is None:
        return P.BESIDE
    if loc is not None and loc.T_ab is not None and P.BY_LOCALIZATION in view.pairs.placement.options:
        return P.BY_LOCALIZATION
    return P.BY_PAIR if view.selected_pair is not None else P.BESIDE


def record_tour(view: "View", server, tour: bool = True) -> tuple[bytes, float]:
    """The recording of ``view``'s scene (its pair already selected). It opens on the answer (B placed by
    ``story_placement``); the camera flies to the pair, circles it and comes back; B glides out to beside A
    and back onto its place. Without ``tour``, the opening frame alone. Returns (the .viser bytes, the
    loop's length in s)."""
    data = view.data
    has_pair = view.pairs is not None and view.selected_pair is not None and view.pair_geometry() is not None
    story = story_placement(view)
    T_beside = T_story = None
    if view.pairs is not None:
        view.pairs.placement.value = P.BESIDE
        T_beside = view.placement_transform()
        view.pairs.placement.value = story  # as the dropdown sets it: B, its windows and the lines move
        T_story = view.placement_transform()
    start = L.framing(view.framed_points("both maps"))
    if start is None:
        raise VistaError("nothing to export: the maps have no landmarks")
    # the page's first view (initial=True messages; URL parameters still take priority)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.position, server.initial_camera.look_at = start
    rec = Recorder(server)  # the scene so far, at t = 0: the answer
    rec.camera(*start)       # every loop starts from here
    if not tour:
        return rec.serializer.serialize(), 0.0
    rec.sleep(OPEN_HOLD_S)
    if has_pair:
        focus = L.framing(view.framed_points("selection"))
        _fly(rec, start, focus, FLY_S)
        rec.sleep(HOLD_S / 2)
        pts = view.framed_points("selection")
        n = _steps(ORBIT_S)
        for k in range(1, n + 1):
            az = -90.0 + ORBIT_DEG * (0.5 - 0.5 * np.cos(2 * np.pi * k / n))  # out and back to the focus
            rec.camera(*L.framing(pts, azimuth_deg=az))
            rec.sleep(STEP_S)
        _fly(rec, focus, start, FLY_S)
    if has_pair and story != P.BESIDE:
        la, lb, *_ = view.pair_geometry()
        a, b = data.maps
        centre = b.mu.mean(axis=0)
        apart = L.framing(np.concatenate([a.mu, S.transform_points(T_beside, b.mu)]))

        def move_b(T0: np.ndarray, T1: np.ndarray) -> Callable[[float], None]:
            def each(s: float) -> None:
                T = glide(T0, T1, centre, s)
                view.maps[1].place(T)  # B's windows and matched landmarks move with its frame
                view.pair_layer.lines.points = S.correspondence_segments(a.mu[la], b.mu[lb], T).astype(np.float32)
            return each

        _fly(rec, start, apart, MOVE_B_S / 2, move_b(T_story, T_beside))   # where B was before the answer
        rec.sleep(HOLD_S)
        _fly(rec, apart, start, MOVE_B_S, move_b(T_beside, T_story))       # and how T_AB moves it onto A
        view.pairs.placement.value = P.BESIDE
        view.pairs.placement.value = story  # the inspector's own drawing of the answer again
    rec.camera(*start)
    rec.sleep(HOLD_S)
    return rec.serializer.serialize(), rec.t


# ----------------------------------------------------------------------------- the export

def strongest_pair(snap: ST.Snapshot) -> tuple[int, int] | None:
    """The submap pair the inspector lists first (largest |S|, then score; not pruned), or None."""
    if snap.result is None:
        return None
    ranked = snap.result.pairs.ranked(1)
    if len(ranked) == 0:
        return None
    k = int(ranked[0])
    return int(snap.result.pairs.sub_a[k]), int(snap.result.pairs.sub_b[k])


def export_demo(source: "ViewerApp | ST.InspectorData", out_dir: str | Path, *, pair: tuple[int, int] | None = None,
                tour: bool = True, overwrite: bool = False, workers: int = 0,
                timeout_s: float = 24 * 3600.0) -> Exported:
    """Write a self-contained, statically servable demo of ``source`` (a running inspector, whose results
    are reused, or loaded data, whose search results come from its saved match) to ``out_dir``.

    Shows ``pair`` (default: the strongest). The folder appears whole or not at all.
    """
    from vista_viewer.app import ViewerApp
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    with quiet():  # viser's banner would advertise a server nobody is meant to visit
        if isinstance(source, ViewerApp):
            rec_app = ViewerApp(data=source.data, recomputer=source.recomputer, port=free_port(), per_client=False)
        else:
            rec_app = ViewerApp(data=source, port=free_port(), per_client=False, workers=workers)
    try:
        if not rec_app.wait_idle(timeout_s):
            raise VistaError(f"the search did not finish within {timeout_s:.0f} s: nothing exported")
        view = rec_app.headless_view()
        for m in view.maps:  # the Tracks panel's frame has no panel here: its big image frustum would only hide the pair
            if m.current is not None:
                m.current.visible = False
        shown = pair if pair is not None else strongest_pair(view.snapshot)
        if shown is not None:
            view.select_pair(shown, frame=False)
        recording, duration = record_tour(view, rec_app.server, tour)
        overlay = overlay_html(view.data, view.snapshot, shown)
    finally:
        with quiet():
            rec_app.stop()
    return write_export(out, recording, duration, overlay, overwrite, "VISTA inspector demo", "the tour", shown)


def write_export(out: Path, recording: bytes, duration_s: float, overlay: str, overwrite: bool, title: str,
                 played: str, pair: tuple[int, int] | None = None) -> Exported:
    """The export folder (see the module docstring) of ``recording``, whole or not at all. ``title`` heads
    its README.txt, ``played``: what the play button pauses."""
    from vista_core.data.files import atomic_directory
    done = Exported(out, pair, duration_s, len(recording), len(recording) <= EMBED_LIMIT_BYTES)
    with atomic_directory(out, overwrite) as tmp:
        write_client(tmp, recording, overlay, serve_instructions(out))
        (tmp / RECORDING).write_bytes(recording)
        embedded = "also opens from disk (double-click index.html)" if done.embedded else \
            "is too large to open from disk: serve it"
        (tmp / "README.txt").write_text(
            f"{title}: a viser recording with viser's client, no VISTA needed.\n\n"
            f"    {done.serve_command()}\n    then open http://127.0.0.1:8000/\n\n"
            f"(any static file server will do; this one {embedded}; space or the play button pauses {played}, "
            f"the bar under it scrubs)\n", encoding="utf-8")
    return done


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Swallow what is printed meanwhile (viser prints its banner and "Server stopped" with rich, always)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def free_port() -> int:
    """A TCP port free a moment ago: the recording server is never visited, it only needs to start."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
