"""A demo that travels: the inspector's scene as a viser recording, with viser's own client, as static files.

``export_demo`` draws the scene the inspector would show for the strongest submap pair
(both maps with their landmarks, ellipsoids, trajectories and frustums; the pair's windows
and correspondence lines) with the inspector's own layers (``app.View``), on a viser server
of its own that no browser ever joins, and records that server's scene with viser's
serializer. The folder it writes holds::

    index.html       viser's client bundle (copied from the installed viser package), opening scene.viser
    scene.viser      the recording (zstd-compressed msgpack, viser's playback format)
    README.txt       how to serve it

and plays in any browser from any static file server: the client reads the recording with
``?playbackPath=scene.viser`` (index.html adds it when the URL has none) and opens no
websocket. The recording is a short loop: map B starts beside A and glides onto its place
under the pair's T_AB (its correspondence lines following), then the camera flies to the
pair and circles it. Only scene nodes and camera moves are recorded: the panels (sliders,
texts, the plot) are GUI, which viser leaves out of recordings, so nothing is recomputed.
"""

from __future__ import annotations

import contextlib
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


@dataclass(frozen=True)
class Exported:
    """What ``export_demo`` wrote."""

    out: Path
    pair: tuple[int, int] | None   # the submap pair shown, or None
    duration_s: float              # length of the recorded loop
    recording_bytes: int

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


# the client reads ?playbackPath= when it starts; an index.html opened without it plays scene.viser
_OPEN_RECORDING = ('<script>(function(){var q=new URLSearchParams(location.search);'
                   'if(!q.has("playbackPath")){q.set("playbackPath",' + json.dumps(RECORDING) + ');'
                   'history.replaceState(null,"",location.pathname+"?"+q.toString()+location.hash);}})();</script>')


def write_client(out: Path) -> None:
    """Copy viser's client bundle into ``out``, its index.html opening the recording by default."""
    build = client_build()
    shutil.copytree(build, out, dirs_exist_ok=True)
    html = (build / "index.html").read_text(encoding="utf-8")
    head_end = html.index("</head>")  # where viser's own as_html() injects its embedded scene
    (out / "index.html").write_text(html[:head_end] + _OPEN_RECORDING + html[head_end:], encoding="utf-8")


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


class _Recorder:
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


def _fly(rec: _Recorder, a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], seconds: float,
         each: Callable[[float], None] | None = None) -> None:
    """Camera from framing ``a`` to ``b`` (eased), calling ``each(s)`` at every step for scene changes."""
    n = _steps(seconds)
    for k in range(1, n + 1):
        s = _ease(k / n)
        if each is not None:
            each(s)
        rec.camera(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))
        rec.sleep(STEP_S)


def record_tour(view: "View", server, tour: bool = True) -> tuple[bytes, float]:
    """The recording of ``view``'s scene (its pair already selected): B gliding onto its place, then the
    camera flying to the pair and circling it; without ``tour``, the still scene with B in place.
    Returns (the .viser bytes, the loop's length in s)."""
    data = view.data
    has_pair = view.pairs is not None and view.selected_pair is not None and view.pair_geometry() is not None
    T0 = T1 = None
    if has_pair:
        T0 = view.placement_transform()                # beside A
        view.pairs.placement.value = P.BY_PAIR   # the pair's T_AB, as the dropdown sets it
        T1 = view.placement_transform()
        if tour:
            view.pairs.placement.value = P.BESIDE   # back beside A: the tour starts there
    start = L.framing(view.framed_points("both maps"))
    if start is None:
        raise VistaError("nothing to export: the maps have no landmarks")
    # the page's first view (initial=True messages; URL parameters still take priority)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.position, server.initial_camera.look_at = start
    rec = _Recorder(server)  # the scene so far, at t = 0
    rec.camera(*start)       # every loop starts from here
    if not tour:
        return rec.serializer.serialize(), 0.0
    rec.sleep(HOLD_S)
    if has_pair:
        la, lb, *_ = view.pair_geometry()
        a, b = data.maps
        centre = b.mu.mean(axis=0)
        landed = L.framing(np.concatenate([a.mu, S.transform_points(T1, b.mu)]))

        def move_b(s: float) -> None:
            T = glide(T0, T1, centre, s)
            view.maps[1].place(T)  # B's windows and matched landmarks move with its frame
            view.pair_layer.lines.points = S.correspondence_segments(a.mu[la], b.mu[lb], T).astype(np.float32)

        _fly(rec, start, landed, MOVE_B_S, move_b)
        view.pairs.placement.value = P.BY_PAIR   # the inspector's own drawing of the landed state
        rec.sleep(HOLD_S)
        focus = L.framing(view.framed_points("selection"))
        _fly(rec, landed, focus, FLY_S)
        rec.sleep(HOLD_S / 2)
    pts = view.framed_points("selection" if has_pair else "both maps")
    n = _steps(ORBIT_S)
    for k in range(1, n + 1):
        az = -90.0 + ORBIT_DEG * (0.5 - 0.5 * np.cos(2 * np.pi * k / n))  # out and back, so the loop closes
        rec.camera(*L.framing(pts, azimuth_deg=az))
        rec.sleep(STEP_S)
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
    from vista_core.data.files import atomic_directory
    from vista_viewer.app import ViewerApp
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    with _quiet():  # viser's banner would advertise a server nobody is meant to visit
        if isinstance(source, ViewerApp):
            rec_app = ViewerApp(data=source.data, recomputer=source.recomputer, port=_free_port(), per_client=False)
        else:
            rec_app = ViewerApp(data=source, port=_free_port(), per_client=False, workers=workers)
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
    finally:
        with _quiet():
            rec_app.stop()
    with atomic_directory(out, overwrite) as tmp:
        write_client(tmp)
        (tmp / RECORDING).write_bytes(recording)
        done = Exported(out, shown, duration, len(recording))
        (tmp / "README.txt").write_text(
            "VISTA inspector demo: a viser recording with viser's client, no server needed.\n\n"
            f"    python3 -m http.server -d . 8000\n    then open http://127.0.0.1:8000/?playbackPath={RECORDING}\n\n"
            "(any static file server will do; space or the play button pauses the tour)\n", encoding="utf-8")
    return done


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Swallow what is printed meanwhile (viser prints its banner and "Server stopped" with rich, always)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _free_port() -> int:
    """A TCP port free a moment ago: the recording server is never visited, it only needs to start."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
