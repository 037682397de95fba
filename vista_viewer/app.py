"""The inspector server: tracks, landmarks, submaps, correspondences and live thresholds, on viser.

One server shows one or two runs (``vista map`` folders) and optionally their match
(``vista match``). Every browser connection gets its own ``View``: its own panels, scene,
camera, selection and placement of map B (viser's per-client GUI and scene). The
thresholds are shared: a change from any viewer re-runs the search once for all of them
(``state.Recomputer``), and every viewer's sliders follow.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.evaluation import protocol as evaluation
from vista_core.errors import VistaError
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE
from vista_core.params import VistaParams
from vista_viewer import access
from vista_viewer import layers as L
from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer import state as ST

log = logging.getLogger("vista.viewer")

CAMERA_MOVE_S = 0.6
CAMERA_STEPS = 12


class View:
    """One viewer's panels and scene (a browser connection, or the server's own scope when headless)."""

    def __init__(self, app: "ViewerApp", gui, scene, camera=None, atomic=None, name: str = "server",
                 controls: bool = True, address: str | None = None):
        """``controls`` False: the shared thresholds are read-only for this viewer (a remote one, see ``access``)."""
        self.app, self.data, self.gui, self.scene, self.camera, self.name = app, app.data, gui, scene, camera, name
        self.controls, self.address = controls, address
        self._atomic = atomic if atomic is not None else _nullcontext
        self.selected_pair: tuple[int, int] | None = None
        self.snapshot: ST.Snapshot = app.recomputer.latest
        self._lock = threading.RLock()
        self._syncing = False
        self._camera_move = 0
        data = self.data
        k_sigma = 2.0
        self.header = P.add_header(gui, " vs ".join(m.name for m in data.maps))
        self.view_panel = P.add_view_panel(gui, data.pair)
        self.tracks = P.add_tracks_panel(gui, data)
        self.landmarks = P.add_landmarks_panel(gui, data)
        self.pairs = P.add_pairs_panel(gui, data) if data.pair else None
        self.thresholds = P.add_thresholds_panel(gui, app.params, data.pair, shared=True)
        if not controls:
            access.make_read_only(self.thresholds.sliders, self.thresholds.note, address)
        self.results = P.add_results_panel(gui) if data.pair else None
        scene.set_up_direction("+z")
        # Nothing here receives a shadow (no ground; the ellipsoids opt out), but casting lights still render
        # shadow maps every frame: ~1.4x the frame time on software WebGL (benchmarks/viewer_browser.py).
        scene.configure_default_lights(True, cast_shadow=False)
        self.maps = [L.MapLayer(scene, m, data.unit, k_sigma) for m in data.maps]
        self.pair_layer = L.PairLayer(scene) if data.pair else None
        self.track_layer = L.TrackLayer(scene)
        self._place_b()
        self._wire()
        self.show_frame()
        self.frame_on("both maps" if data.pair else "map A", smooth=False)
        self.show(self.snapshot)

    # ------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        t, lm = self.tracks, self.landmarks
        t.frame.on_update(lambda _: self.show_frame())
        t.map.on_update(lambda _: self._on_track_map())
        t.track.on_update(lambda _: self._on_track())
        lm.k_sigma.on_update(lambda _: self._on_k_sigma())
        lm.ellipsoids.on_update(lambda _: [m.show_ellipsoids(lm.ellipsoids.value) for m in self.maps])
        lm.frustums.on_update(lambda _: [m.show_frustums(lm.frustums.value) for m in self.maps])
        lm.windows.on_update(lambda _: self._draw_windows())
        lm.all_windows.on_update(lambda _: self._draw_windows())
        self.view_panel.fit.on_click(lambda _: self.frame_on(self.view_panel.framing.value))
        self.view_panel.framing.on_update(lambda _: self.frame_on(self.view_panel.framing.value))
        for name, (_, handle) in self.thresholds.sliders.items():
            handle.on_update(lambda _e, n=name: self._on_threshold(n))
        if self.pairs is not None:
            self.pairs.pick.on_update(lambda _: self._on_pair())
            self.pairs.placement.on_update(lambda _: self._on_placement())
            self.pairs.support.on_update(lambda _: self._draw_support())

    # ------------------------------------------------------------------ snapshots
    def show(self, snap: ST.Snapshot) -> None:
        """Bring this view up to ``snap``: status, results, pair list and details, windows, Ω colours."""
        with self._lock:
            self.snapshot = snap
            with self._atomic():
                self.header.status.content = ST.status_text(snap)
                prog = snap.progress
                self.header.progress.visible = bool(snap.partial)
                if prog is not None:
                    self.header.progress.value = 100.0 * prog.done / max(prog.total, 1)
                if snap.result is not None:
                    self.maps[0].set_inliers(snap.result.submaps_a.inliers)
                    if len(self.maps) > 1:
                        self.maps[1].set_inliers(snap.result.submaps_b.inliers)
                if self.results is not None:
                    self.results.localization.content = ST.localization_text(self.data, snap)
                    self.results.text.content = ST.results_text(self.data, snap)
                    plot = ST.pr_plot_data(snap)
                    if plot is not None:
                        self.results.plot.data = plot
                if self.pairs is not None:
                    self._set_pair_options(ST.pair_options(snap))
                self._draw_pair()
                self._draw_windows()
                self._draw_support()

    def _set_pair_options(self, options: tuple[str, ...]) -> None:
        pick = self.pairs.pick
        wanted = (ST.NO_PAIR,) + options
        if self.selected_pair is not None:
            mine = [o for o in options if ST.parse_pair_label(o) == self.selected_pair]
            if not mine:  # the selection stays listed, labelled by its latest result
                snap = self.snapshot
                k = snap.result.pairs.index(*self.selected_pair) if snap.result is not None else None
                label = ST.pair_label(snap, k) if k is not None else f"A{self.selected_pair[0]} × B{self.selected_pair[1]}"
                wanted = wanted + (label,)
                mine = [label]
        else:
            mine = [ST.NO_PAIR]
        if tuple(pick.options) != wanted:
            self._syncing = True
            try:
                pick.options = wanted
                pick.value = mine[0]
            finally:
                self._syncing = False

    # ------------------------------------------------------------------ thresholds (shared)
    def _on_threshold(self, name: str) -> None:
        if self._syncing:
            return
        if not self.controls:
            self._refuse_threshold()
            return
        values: dict[str, dict] = {}
        for n, (section, handle) in self.thresholds.sliders.items():
            cur = getattr(getattr(self.app.params, section), n)
            v = handle.value
            values.setdefault(section, {})[n] = int(round(v)) if isinstance(cur, int) else float(v)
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
        self._syncing = True
        try:
            for n, (section, handle) in self.thresholds.sliders.items():
                v = getattr(getattr(params, section), n)
                if handle.value != v:
                    handle.min, handle.max = min(handle.min, v), max(handle.max, v)
                    handle.value = v
        finally:
            self._syncing = False
        self.landmarks.text.content = ST.map_text(self.data, params)

    # ------------------------------------------------------------------ pairs
    def _on_pair(self) -> None:
        if self._syncing:
            return
        self.select_pair(ST.parse_pair_label(self.pairs.pick.value))

    def select_pair(self, pair: tuple[int, int] | None, frame: bool = True) -> None:
        """Select submap pair (i, j) (as the dropdown does), draw it and move the camera to it."""
        with self._lock:
            self.selected_pair = pair
            if self.pairs is not None and pair is not None and ST.parse_pair_label(self.pairs.pick.value) != pair:
                self._set_pair_options(ST.pair_options(self.snapshot))
            self._place_b()
            self._draw_pair()
            self._draw_windows()
        if frame and pair is not None:
            self.frame_on("selection")

    def _on_placement(self) -> None:
        with self._lock:
            self._place_b()
            self._draw_pair()
        if self.pairs.placement.value != P.BESIDE:
            self.frame_on("both maps")

    def placement_transform(self) -> np.ndarray:
        """Where map B is drawn: beside A, moved by the localisation, by the selected pair's T_AB, or by ground truth."""
        data = self.data
        if not data.pair:
            return np.eye(4)
        choice = self.pairs.placement.value
        snap = self.snapshot
        if choice == P.BY_LOCALIZATION and snap.localization is not None and snap.localization.T_ab is not None:
            return snap.localization.T_ab
        if choice == P.BY_PAIR and self.selected_pair is not None and snap.result is not None:
            k = snap.result.pairs.index(*self.selected_pair)
            if k is not None and snap.result.pairs.size[k] >= MIN_TRANSFORM_SIZE:
                return snap.result.pairs.T_ab[k]
        if choice == P.BY_TRUTH and data.t_true is not None:
            return data.t_true
        return S.beside_transform(data.maps[0].mu, data.maps[1].mu, gap=2.0 * data.unit)

    def _place_b(self) -> None:
        if len(self.maps) > 1:
            self.maps[1].place(self.placement_transform())

    def _pair_geometry(self):
        """The selected pair's landmark indices in A and B, and its windows, or None."""
        snap, pair = self.snapshot, self.selected_pair
        if pair is None:
            return None
        if snap.result is not None:
            p = snap.result.pairs
            k = p.index(*pair)
            if k is None:
                return None
            la, lb = p.associations(k)
            return la, lb, snap.result.submaps_a, snap.result.submaps_b
        if snap.selected is not None and snap.selected[:2] == pair:
            sa, sb = self.app.recomputer.rematcher.submaps(snap.params)
            pr = snap.selected[2]
            return sa.members[pair[0]][pr.assoc[:, 0]], sb.members[pair[1]][pr.assoc[:, 1]], sa, sb
        return None

    def _draw_pair(self) -> None:
        if self.pairs is None:
            return
        self._place_b()
        geo = self._pair_geometry()
        if geo is None:
            self.pair_layer.set(None, None)
            for m in self.maps:
                m.set_matched(None, None)
                m.set_selected_window(None, 0.0)
            self.pairs.text.content = "no pair selected" if self.selected_pair is None else \
                ST.pair_details(self.data, self.snapshot, self.selected_pair)
            return
        la, lb, sa, sb = geo
        a, b = self.data.maps
        T = self.placement_transform()
        segs = S.correspondence_segments(a.mu[la], b.mu[lb], T)
        colors = np.tile(np.array(S.UNKNOWN, np.uint8), (len(segs), 1))
        if self.data.t_true is not None and len(segs):
            err = evaluation.association_errors(a.mu, b.mu, la, lb, self.data.t_true)
            good = err < self.snapshot.params.evaluation.max_association_error
            colors[good], colors[~good] = S.CORRECT, S.WRONG
        self.pair_layer.set(segs, colors)
        self.maps[0].set_matched(a.mu[la], colors)
        self.maps[1].set_matched(b.mu[lb], colors)
        i, j = self.selected_pair
        self.maps[0].set_selected_window(sa.centers[i] if i < len(sa) else None, sa.window_size)
        self.maps[1].set_selected_window(sb.centers[j] if j < len(sb) else None, sb.window_size)
        self.pairs.text.content = ST.pair_details(self.data, self.snapshot, self.selected_pair)

    def _draw_support(self) -> None:
        """The windows of the submap pairs behind the localisation (both maps), when asked for."""
        if self.pairs is None:
            return
        snap = self.snapshot
        loc = snap.localization
        on = self.pairs.support.value and loc is not None and snap.result is not None and len(loc.supporting_pairs)
        for k, m in enumerate(self.maps):
            if not on:
                m.set_support(None, 0.0)
                continue
            subs = snap.result.submaps_a if k == 0 else snap.result.submaps_b
            idx = np.unique(loc.supporting_pairs[:, k])
            m.set_support(subs.centers[idx[idx < len(subs)]], subs.window_size)

    def _draw_windows(self) -> None:
        lm = self.landmarks
        snap = self.snapshot
        subs = None
        if snap.result is not None:
            subs = (snap.result.submaps_a, snap.result.submaps_b)
        elif not self.data.pair:
            subs = (self.app.single_submaps(snap.params),)
        for k, m in enumerate(self.maps):
            sm = subs[k] if subs is not None and k < len(subs) else None
            m.set_windows(sm.centers if sm is not None else None, sm.window_size if sm is not None else 0.0,
                          lm.all_windows.value)
            if sm is not None and not self.data.pair:
                m.set_inliers(sm.inliers)
        show_selected = lm.windows.value or lm.all_windows.value or self.selected_pair is not None
        for m in self.maps:
            if not show_selected:
                m.selected_window.visible = False

    # ------------------------------------------------------------------ tracks
    def _current_map(self) -> ST.MapData:
        options = list(self.tracks.map.options)
        k = options.index(self.tracks.map.value) if self.tracks.map.value in options else 0
        return self.data.maps[k]

    def _on_track_map(self) -> None:
        m = self._current_map()
        n = len(m.sequence) if m.sequence is not None else 1
        self.tracks.frame.max = max(n - 1, 1)
        self.tracks.frame.value = min(int(self.tracks.frame.value), n - 1)
        self.show_frame()

    def _selected_track(self) -> int | None:
        v = self.tracks.track.value
        return None if v in (P.NO_TRACK, "", None) else int(v)

    def show_frame(self) -> None:
        """The Tracks panel's frame: tinted masks, track ids, the camera in the scene."""
        m = self._current_map()
        k = int(self.tracks.frame.value)
        if m.sequence is None:
            self.tracks.text.content = f"map {m.key.upper()}: {m.problem}"
            return
        rgb = m.sequence.image(k)
        labels = m.run.labels(k, m.sequence)
        ids = np.zeros(0, np.int64) if labels is None else np.unique(labels)
        ids = ids[ids > 0]
        selected = self._selected_track()
        options = (P.NO_TRACK,) + tuple(str(int(t)) for t in ids)
        if selected is not None and str(selected) not in options:
            options = options + (str(selected),)
        path = None
        if selected is not None and m.tracks is not None and selected in m.track_rows:
            _, path = m.tracks.detections(m.track_rows[selected])
        img = rgb if labels is None else S.mask_overlay(rgb, labels, selected=selected, path=path)
        self.tracks.image.image = img
        if tuple(self.tracks.track.options) != options:
            self.tracks.track.options = options
        self.maps[self.data.maps.index(m)].set_current_camera(m.sequence.poses[k], img[::4, ::4])
        self.tracks.text.content = ST.track_text(m, k, len(ids), labels is not None, selected)

    def _on_track(self) -> None:
        self.show_frame()
        m = self._current_map()
        t = self._selected_track()
        if t is None:
            self.track_layer.clear()
            return
        self.track_layer.show(m, t, float(self.landmarks.k_sigma.value), self.data.unit)
        pts = self.track_layer.points(m, t)
        if len(pts):
            self._move_camera(self._world(m, pts))

    def _on_k_sigma(self) -> None:
        for m in self.maps:
            m.set_ellipsoid_scale(float(self.landmarks.k_sigma.value))
        self.track_layer.set_k_sigma(float(self.landmarks.k_sigma.value))

    # ------------------------------------------------------------------ camera
    def _world(self, m: ST.MapData, pts: np.ndarray) -> np.ndarray:
        """Map-frame points where they are drawn (B moves with its placement)."""
        if m.key == "b":
            return S.transform_points(self.placement_transform(), pts)
        return np.asarray(pts, float)

    def framed_points(self, what: str) -> np.ndarray:
        """The world points a framing choice shows."""
        data = self.data
        if what == "map A" or not data.pair:
            return data.maps[0].mu
        if what == "map B":
            return self._world(data.maps[1], data.maps[1].mu)
        if what == "selection":
            geo = self._pair_geometry()
            if geo is not None:
                la, lb, sa, sb = geo
                i, j = self.selected_pair
                half = sa.window_size / 2
                corners = lambda c: np.array([[c[0] - half, c[1] - half, 0.0], [c[0] + half, c[1] + half, 0.0]])
                pts = [data.maps[0].mu[la], corners(sa.centers[i]),
                       self._world(data.maps[1], np.concatenate([data.maps[1].mu[lb], corners(sb.centers[j])]))]
                return np.concatenate(pts)
            t = self._selected_track()
            if t is not None:
                m = self._current_map()
                return self._world(m, self.track_layer.points(m, t))
        return np.concatenate([data.maps[0].mu, self._world(data.maps[1], data.maps[1].mu)])

    def frame_on(self, what: str, smooth: bool = True) -> None:
        """Move the camera to frame both maps, one map, or the selection."""
        self._move_camera(self.framed_points(what), smooth)

    def _move_camera(self, points: np.ndarray, smooth: bool = True) -> None:
        if self.camera is None:
            return
        target = L.framing(points)
        if target is None:
            return
        pos1, look1 = target
        self._camera_move += 1
        move = self._camera_move
        cam = self.camera
        if not smooth:
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position, cam.look_at = pos1, look1
            return
        pos0, look0 = np.asarray(cam.position, float), np.asarray(cam.look_at, float)

        def animate() -> None:
            for s in range(1, CAMERA_STEPS + 1):
                if move != self._camera_move:
                    return  # a newer move took over
                w = 0.5 - 0.5 * np.cos(np.pi * s / CAMERA_STEPS)
                cam.position, cam.look_at = pos0 + w * (pos1 - pos0), look0 + w * (look1 - look0)
                time.sleep(CAMERA_MOVE_S / CAMERA_STEPS)

        threading.Thread(target=animate, name="vista-camera", daemon=True).start()

    def close(self) -> None:
        self.app.recomputer.unsubscribe(self.show)


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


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
        self.server = viser.ViserServer(host=host, port=port, label="VISTA inspector", verbose=verbose)
        self.server.gui.configure_theme(control_width="large")
        self.recomputer.subscribe(self._fan_out)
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

    def headless_view(self) -> View:
        """A view on the server's own scope, for use without a browser (tests, scripts)."""
        view = View(self, self.server.gui, self.server.scene, None, self.server.atomic, name="server")
        with self._views_lock:
            self.views["server"] = view
        return view

    def _fan_out(self, snap: ST.Snapshot) -> None:
        with self._views_lock:
            views = list(self.views.values())
        for v in views:
            v.show(snap)

    def set_params(self, params: VistaParams, source: View | None = None) -> None:
        """New shared thresholds (from one viewer): every viewer follows, the search reruns."""
        self.params = params
        with self._views_lock:
            views = list(self.views.values())
        for v in views:
            if v is not source:
                v.sync_thresholds(params)
        if source is not None:
            source.landmarks.text.content = ST.map_text(self.data, params)
        self.recomputer.request(params, selected=source.selected_pair if source is not None else None)

    def single_submaps(self, params: VistaParams):
        """Submaps of the only map (one-map inspectors have no search)."""
        from vista_core.matching.submaps import build
        key = params.submaps
        if key not in self._single_submaps:
            m = self.data.maps[0]
            self._single_submaps = {key: build(m.mu, params.submaps, m.run.camera_tilt_deg)}
        return self._single_submaps[key]

    # ------------------------------------------------------------------ basics
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    def wait_idle(self, timeout: float = 60.0) -> bool:
        return self.recomputer.wait_idle(timeout)

    @property
    def snapshot(self) -> ST.Snapshot:
        return self.recomputer.latest

    def stop(self) -> None:
        self.recomputer.unsubscribe(self._fan_out)
        if self._own_recomputer:
            self.recomputer.stop()
        self.server.stop()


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
