"""The inspector server: tracks, landmarks, submaps, correspondences and live thresholds, on viser.

One server shows one or two runs (``vista map`` folders) and optionally their match
(``vista match``). Every browser connection gets its own ``View``: its own panels, scene,
camera, selection and placement of map B (viser's per-client GUI and scene). The
thresholds are shared: a change from any viewer re-runs the search once for all of them
(``state.Recomputer``), and every viewer's sliders follow.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from vista_core.errors import VistaError
from vista_core.params import VistaParams
from vista_viewer import access
from vista_viewer import layers as L
from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer import state as ST
from vista_viewer.camera import CameraRig
from vista_viewer.eta import RunningEta
from vista_viewer.placement import Placement
from vista_viewer.readout import Readout
from vista_viewer.selection import PairSelection
from vista_viewer.track_browser import TrackBrowser

log = logging.getLogger("vista.viewer")


class View:
    """One viewer's panels and scene (a browser connection, or the server's own scope when headless).

    Its parts: ``placement`` (where map B is drawn), ``selection`` (the selected pair and its
    drawing), ``readout`` (status, progress, answer, results), ``track_browser`` (frames and
    tracks) and ``camera_rig`` (framed camera moves); the view wires the panels to them and
    brings them up to each new snapshot of the shared search.
    """

    def __init__(self, app: "ViewerApp", gui, scene, camera=None, atomic=None, name: str = "server",
                 placement: str = P.BY_LOCALIZATION, controls: bool = True,
                 address: str | None = None):
        """``placement``: map B's first placement (the documented default: moved by the localisation).
        ``controls`` False: the shared thresholds are read-only for this viewer (a remote one, see ``access``)."""
        self.app, self.data, self.gui, self.scene, self.name = app, app.data, gui, scene, name
        self.controls, self.address = controls, address
        self._atomic = atomic if atomic is not None else contextlib.nullcontext
        self.snapshot: ST.Snapshot = app.shown
        self._lock = threading.RLock()
        self._syncing = False
        self.closed = False
        data = self.data
        self.header = P.add_header(gui, " vs ".join(m.name for m in data.maps))
        self.view_panel = P.add_view_panel(gui, data.pair)
        self.tracks = P.add_tracks_panel(gui, data)
        self.landmarks = P.add_landmarks_panel(gui, data)
        self.pairs = P.add_pairs_panel(gui, data, placement) if data.pair else None
        self.thresholds = P.add_thresholds_panel(gui, app.params, data.pair, shared=True)
        if not controls:
            access.make_read_only(self.thresholds.sliders, self.thresholds.note, address)
        self.results = P.add_results_panel(gui) if data.pair else None
        scene.set_up_direction("+z")
        # Nothing here receives a shadow (no ground; the ellipsoids opt out), but casting lights still render
        # shadow maps every frame: ~1.4x the frame time on software WebGL (benchmarks/viewer_browser.py).
        scene.configure_default_lights(True, cast_shadow=False)
        self.maps = [L.MapLayer(scene, m, data.unit, 2.0) for m in data.maps]
        self.pair_layer = L.PairLayer(scene) if data.pair else None
        self.track_layer = L.TrackLayer(scene, data.unit)
        self.camera_rig = CameraRig(camera)
        self.placement = Placement(self)
        self.selection = PairSelection(self)
        self.readout = Readout(self)
        self.track_browser = TrackBrowser(self)
        self.placement.apply()
        self._wire()
        self.track_browser.show_frame()
        self.frame_on("both maps" if data.pair else "map A", smooth=False)
        self.show(self.snapshot)

    # ------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        t, lm, tb = self.tracks, self.landmarks, self.track_browser
        t.frame.on_update(lambda _: tb.show_frame())
        t.map.on_update(lambda _: tb.on_map())
        t.track.on_update(lambda _: tb.on_track())
        lm.k_sigma.on_update(lambda _: tb.on_k_sigma())
        lm.ellipsoids.on_update(lambda _: [m.show_ellipsoids(lm.ellipsoids.value) for m in self.maps])
        lm.frustums.on_update(lambda _: [m.show_frustums(lm.frustums.value) for m in self.maps])
        lm.windows.on_update(lambda _: self.selection.draw_windows())
        lm.all_windows.on_update(lambda _: self.selection.draw_windows())
        self.view_panel.fit.on_click(lambda _: self.frame_on(self.view_panel.framing.value))
        self.view_panel.framing.on_update(lambda _: self.frame_on(self.view_panel.framing.value))
        for handle in self.thresholds.sliders.values():
            handle.on_update(lambda _e: self._on_threshold())
        if self.pairs is not None:
            self.pairs.pick.on_update(lambda _: self._on_pair())
            self.pairs.placement.on_update(lambda _: self._on_placement())
            self.pairs.support.on_update(lambda _: self.selection.draw_support())

    @contextlib.contextmanager
    def syncing(self) -> Iterator[None]:
        """Set handles from the server side without their callbacks acting on it as a user's change."""
        self._syncing = True
        try:
            yield
        finally:
            self._syncing = False

    # ------------------------------------------------------------------ snapshots
    def show(self, snap: ST.Snapshot) -> None:
        """Bring this view up to ``snap``: status, answer, results, pair list and details, windows, Ω colours."""
        with self._lock:
            if self.closed:
                return
            self.snapshot = snap
            with self._atomic():
                self.readout.show(snap)
                if self.pairs is not None:
                    self.selection.set_options(ST.pair_options(snap))
                self.selection.draw()
                self.selection.draw_windows()
                self.selection.draw_support()

    # ------------------------------------------------------------------ thresholds (shared)
    def _on_threshold(self) -> None:
        if self._syncing:
            return
        if not self.controls:
            self._refuse_threshold()
            return
        values: dict[str, dict] = {}
        for key, handle in self.thresholds.sliders.items():
            section, name = key.split(".")
            cur = getattr(getattr(self.app.params, section), name)
            v = handle.value
            values.setdefault(section, {})[name] = int(round(v)) if isinstance(cur, int) else float(v)
        try:
            params = self.app.params.replace(**values)
        except VistaError as exc:
            self.header.status.content = f"⚠ {exc}"
            return
        self.app.set_params(params, source=self)

    def _refuse_threshold(self) -> None:
        """A read-only viewer's slider moved (whatever its browser sent): put the shared values back."""
        log.warning("refused a threshold change from read-only viewer %s (%s)", self.name, self.address)
        self.sync_thresholds(self.app.params)
        access.make_read_only(self.thresholds.sliders, self.thresholds.note, self.address)

    def sync_thresholds(self, params: VistaParams) -> None:
        """Show the shared thresholds (after another viewer changed them)."""
        with self.syncing():
            for key, handle in self.thresholds.sliders.items():
                section, name = key.split(".")
                v = getattr(getattr(params, section), name)
                if handle.value != v:
                    handle.min, handle.max = min(handle.min, v), max(handle.max, v)
                    handle.value = v
        self.landmarks.text.content = ST.map_text(self.data, params)

    def carry_selection(self, old: VistaParams, new: VistaParams) -> None:
        """Keep the selected windows across a rebuild of the windows (or clear the selection, and say so)."""
        if self.pairs is None:
            return
        with self._lock:
            self.selection.carry(old, new)
            if self.selection.pair is None:
                self.selection.draw()   # the note now; a pair that moved is drawn with the next snapshot

    # ------------------------------------------------------------------ pairs and placement
    @property
    def selected_pair(self) -> tuple[int, int] | None:
        return self.selection.pair

    def _on_pair(self) -> None:
        if self._syncing:
            return
        self.select_pair(ST.parse_pair_label(self.pairs.pick.value))

    def select_pair(self, pair: tuple[int, int] | None, frame: bool = True) -> None:
        """Select submap pair (i, j) (as the dropdown does), draw it and move the camera to it."""
        with self._lock:
            self.selection.select(pair)
            self.selection.draw()
            self.selection.draw_windows()
        if frame and pair is not None:
            self.frame_on("selection")

    def pair_geometry(self) -> S.PairGeometry | None:
        """The selected pair's associated landmarks and windows in the current snapshot, or None."""
        snap, sel = self.snapshot, self.selection
        if sel.windows is not None and snap.params.submaps != sel.windows:
            return None  # a snapshot of other windows than those the selection's numbers name
        rematcher = self.app.recomputer.rematcher
        return S.pair_geometry(snap, sel.pair, rematcher.submaps if rematcher else None)

    def _on_placement(self) -> None:
        with self._lock:
            self.selection.draw()
        if self.pairs.placement.value != P.BESIDE:
            self.frame_on("both maps")

    def placement_transform(self) -> np.ndarray:
        """Where map B is drawn: beside A, moved by the localisation, by the selected pair's T_AB, or by the truth."""
        return self.placement.transform()

    def world(self, m: ST.MapData, pts: np.ndarray) -> np.ndarray:
        """Map-frame points where they are drawn (B moves with its placement)."""
        return self.placement.world(m.key, pts)

    # ------------------------------------------------------------------ camera
    def framed_points(self, what: str) -> np.ndarray:
        """The world points a framing choice shows."""
        data = self.data
        if what == "map A" or not data.pair:
            return data.maps[0].mu
        if what == "map B":
            return self.world(data.maps[1], data.maps[1].mu)
        if what == "selection":
            geo = self.pair_geometry()
            if geo is not None:
                i, j = self.selection.pair
                sa, sb = geo.submaps_a, geo.submaps_b
                half = sa.window_size / 2
                corners = lambda c: np.array([[c[0] - half, c[1] - half, 0.0], [c[0] + half, c[1] + half, 0.0]])
                pts = [data.maps[0].mu[geo.landmarks_a], corners(sa.centers[i]),
                       self.world(data.maps[1], np.concatenate([data.maps[1].mu[geo.landmarks_b],
                                                                corners(sb.centers[j])]))]
                return np.concatenate(pts)
            t = self.track_browser.selected_track()
            if t is not None:
                m = self.track_browser.current_map()
                return self.world(m, self.track_layer.points(m, t))
        return np.concatenate([data.maps[0].mu, self.world(data.maps[1], data.maps[1].mu)])

    def frame_on(self, what: str, smooth: bool = True) -> None:
        """Move the camera to frame both maps, one map, or the selection."""
        self.camera_rig.frame(self.framed_points(what), smooth)

    def close(self) -> None:
        """The browser left: no more snapshots are shown here and any camera glide stops."""
        with self._lock:
            self.closed = True
        self.camera_rig.stop()


class ViewerApp:
    """A running inspector for RUN_A [RUN_B] [MATCH]: one recomputer, one view per browser connection."""

    def __init__(self, run_a: str | Path | None = None, run_b: str | Path | None = None, match: str | Path | None = None,
                 params: VistaParams | None = None, host: str = "127.0.0.1", port: int = 8080,
                 workers: int = 0, verbose: bool = False, per_client: bool = True, partial_every_s: float = 1.0,
                 data: ST.InspectorData | None = None, recomputer: ST.Recomputer | None = None,
                 remote_control: bool = False):
        """``data`` (already loaded) replaces the run paths; ``recomputer`` shares another app's results
        (an export's client-less server shows what a running inspector computed, without computing it again);
        ``remote_control``: viewers on other machines may move the thresholds too (otherwise read-only)."""
        self.remote_control = remote_control
        import viser
        self.data = data if data is not None else ST.load_data(run_a, run_b, match, params)
        self.params = recomputer.latest.params if recomputer is not None else self.data.params
        self._own_recomputer = recomputer is None
        self.recomputer = recomputer or ST.Recomputer(self.data, workers, partial_every_s=partial_every_s)
        self._single_submaps: dict = {}
        self.views: dict[int | str, View] = {}
        self._views_lock = threading.Lock()
        self._eta = RunningEta()
        self._verbose = verbose
        self.shown: ST.Snapshot = self.recomputer.latest   # the latest snapshot, with the time left estimated here
        with contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO()):
            # viser prints its banner whatever ``verbose`` says; the CLI prints the URL itself
            self.server = viser.ViserServer(host=host, port=port, label=P.PANEL_LABEL, verbose=verbose)
        self.server.gui.configure_theme(control_width="large")
        self.recomputer.subscribe(self._fan_out)
        self.shown = self._with_eta(self.recomputer.latest)
        if per_client:
            self.server.on_client_connect(self._connect)
            self.server.on_client_disconnect(self._disconnect)

    # ------------------------------------------------------------------ views
    def _connect(self, client) -> None:
        address, proxied = access.client_address(self.server, client)
        view = View(self, client.gui, client.scene, client.camera, client.atomic, name=f"client {client.client_id}",
                    controls=access.may_control(address, proxied, self.remote_control), address=address)
        with self._views_lock:
            self.views[client.client_id] = view

    def _disconnect(self, client) -> None:
        with self._views_lock:
            view = self.views.pop(client.client_id, None)
        if view is not None:
            view.close()

    def headless_view(self, placement: str = P.BESIDE) -> View:
        """A view on the server's own scope, for use without a browser (tests, scripts, the export's tour,
        which starts with map B beside A)."""
        view = View(self, self.server.gui, self.server.scene, None, self.server.atomic, name="server",
                    placement=placement)
        with self._views_lock:
            self.views["server"] = view
        return view

    def _with_eta(self, snap: ST.Snapshot) -> ST.Snapshot:
        """``snap`` with the search's time left from the running rate of work (``vista_viewer.eta``)."""
        prog = snap.progress
        if not snap.partial or prog is None or snap.result is None:
            return snap
        left = self._eta.observe(snap.generation, snap.result, prog.elapsed_s)
        return replace(snap, progress=replace(prog, remaining_s=left))

    def _fan_out(self, snap: ST.Snapshot) -> None:
        snap = self._with_eta(snap)
        self.shown = snap
        with self._views_lock:
            views = list(self.views.values())
        for v in views:
            v.show(snap)

    def set_params(self, params: VistaParams, source: View | None = None) -> None:
        """New shared thresholds (from one viewer): every viewer follows, each keeps its selected windows
        where they still exist (or says why not), and the search reruns."""
        old, self.params = self.params, params
        with self._views_lock:
            views = list(self.views.values())
        for v in views:
            if v is not source:
                v.sync_thresholds(params)
            v.carry_selection(old, params)
        if source is not None:
            source.landmarks.text.content = ST.map_text(self.data, params)
        self.recomputer.request(params, selected=source.selected_pair if source is not None else None)

    def single_submaps(self, params: VistaParams):
        """Submaps of the only map (one-map inspectors have no search)."""
        from vista_core.matching.submaps import build
        key = params.submaps
        if key not in self._single_submaps:
            m = self.data.maps[0]
            self._single_submaps = {key: build(m.mu, params.submaps, m.run.camera_tilt_deg, m.run.map.sigma_max)}
        return self._single_submaps[key]

    # ------------------------------------------------------------------ basics
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return access.server_url(self.server)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        return self.recomputer.wait_idle(timeout)

    @property
    def snapshot(self) -> ST.Snapshot:
        return self.recomputer.latest

    def stop(self) -> None:
        self.recomputer.unsubscribe(self._fan_out)
        with self._views_lock:
            views, self.views = list(self.views.values()), {}
        for v in views:
            v.close()
        if self._own_recomputer:
            self.recomputer.stop()
        with contextlib.nullcontext() if self._verbose else contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()   # viser says "Server stopped" whatever ``verbose`` says


def serve(run_a, run_b=None, match=None, params: VistaParams | None = None, host: str = "127.0.0.1",
          port: int = 8080, workers: int = 0, verbose: bool = False, remote_control: bool = False) -> None:
    """Start the inspector and block until interrupted."""
    app = ViewerApp(run_a, run_b, match, params, host, port, workers, verbose=verbose, remote_control=remote_control)
    serve_until_interrupted("inspector", app.url, app.stop)


def serve_until_interrupted(what: str, url: str, stop: Callable[[], None]) -> None:
    """Announce a running server, block until Ctrl+C, then ``stop`` it."""
    print(f"[view] {what} at {url}  (Ctrl+C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        stop()
