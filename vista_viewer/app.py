"""The inspector: tracks, landmarks, submaps, correspondences and live thresholds, on viser.

One server shows one or two runs (``vista map`` folders) and optionally their match
(``vista match``). Threshold changes are recomputed by one background worker through
``vista_core.matching.rematch``; a newer change cancels a stale one.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vista_core import evaluation
from vista_core.dataset import DatasetError, Sequence
from vista_core.mapping.landmark_map import ellipsoid_instances
from vista_core.mapping.runs import Run, RunError, load_run
from vista_core.params import VistaParams, from_dict, gui_label, live_thresholds
from vista_core.matching.rematch import Cancelled, Progress, Rematcher
from vista_core.matching.match_files import load_match
from vista_core.matching.search import SearchError, SearchResult
from vista_viewer import scene as S

log = logging.getLogger("vista.viewer")

# (section, field, label, min, max, step): the live thresholds, labelled with the paper's symbols, from params.py
THRESHOLDS = tuple((s, f.name, gui_label(f), *f.metadata["ui"]) for s, f in live_thresholds())
PLACEMENTS = ("beside A", "moved by the pair's T_AB", "ground truth")
MAX_FRUSTUMS = 16
MAX_PAIR_OPTIONS = 40
NO_PAIR = "(none)"
NO_TRACK = "(none)"


@dataclass
class MapView:
    """One run and what the viewer derives from it once."""

    key: str                       # "a" or "b"
    run: Run
    sequence: Sequence | None
    problem: str | None            # why the sequence (frames, poses) is unavailable
    tracks: object | None
    track_rows: dict = field(default_factory=dict)      # track id -> row in tracks
    landmark_of: dict = field(default_factory=dict)     # track id -> landmark index

    @property
    def name(self) -> str:
        return self.run.root.name

    @property
    def mu(self) -> np.ndarray:
        return self.run.map.mu


def _open_map(key: str, root: Path) -> MapView:
    run = load_run(root)
    seq, problem = None, None
    try:
        seq = run.sequence()
    except (DatasetError, OSError, KeyError) as exc:
        problem = f"sequence unavailable: {exc}"
    try:
        tracks = run.tracks()
        rows = {int(t): k for k, t in enumerate(tracks.track_id)}
    except (OSError, ValueError, KeyError) as exc:
        tracks, rows = None, {}
        problem = (problem + "; " if problem else "") + f"tracks unavailable: {exc}"
    landmark_of = {int(t): k for k, t in enumerate(run.map.track)}
    return MapView(key, run, seq, problem, tracks, rows, landmark_of)


class ViewerApp:
    """A running inspector for RUN_A [RUN_B] [MATCH]."""

    def __init__(self, run_a: str | Path, run_b: str | Path | None = None, match: str | Path | None = None,
                 params: VistaParams | None = None, host: str = "127.0.0.1", port: int = 8080,
                 workers: int = 0):
        import viser
        self.maps = [_open_map("a", Path(run_a))]
        if run_b is not None:
            self.maps.append(_open_map("b", Path(run_b)))
        self.match: SearchResult | None = None
        if match is not None:
            self.match = load_match(match)
        if params is None:
            saved = (self.match.info.get("params") if self.match else None) or self.maps[0].run.info.get("params")
            params = from_dict(saved) if saved else VistaParams()
        self.params = params
        self.k_sigma = 2.0
        # drawing sizes follow the map's extent: 1 for the ~10 m highbay, 16 for the 160 m forest
        mu = self.maps[0].mu
        self.unit = max(float(np.ptp(mu[:, :2], axis=0).max()) / 10.0, 0.1) if len(mu) >= 2 else 1.0
        self.result: SearchResult | None = None
        self.labels: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.summary: dict | None = None
        self.selected_pair: tuple[int, int] | None = None
        self.last_timing: dict = {}
        self.gt_problem = self._groundtruth_problem()
        self.t_true = None if self.gt_problem else evaluation.true_transform(self.maps[0].sequence, self.maps[1].sequence)
        self.rematcher = None
        if len(self.maps) == 2:
            self.rematcher = Rematcher(self.maps[0].mu, self.maps[1].mu, self.maps[0].run.camera_tilt_deg,
                                       self.maps[1].run.camera_tilt_deg, workers)
            if self.match is not None:
                self.rematcher.seed(self.match, self._match_params())
        self.server = viser.ViserServer(host=host, port=port, label="VISTA inspector")
        self.server.scene.set_up_direction("+z")
        self._cv = threading.Condition()
        self._generation = 0
        self._pending: VistaParams | None = None
        self._busy = False
        self._closing = False
        self._build_gui()
        self._draw_maps()
        self._worker = threading.Thread(target=self._work, name="vista-recompute", daemon=True)
        self._worker.start()
        self.request(self.params)

    # ------------------------------------------------------------------ basics
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    def _match_params(self) -> VistaParams:
        saved = self.match.info.get("params") if self.match else None
        return from_dict(saved) if saved else self.params

    def _groundtruth_problem(self) -> str | None:
        if len(self.maps) < 2:
            return "one map only"
        for m in self.maps:
            if m.sequence is None:
                return f"map {m.key.upper()} ({m.name}): {m.problem}"
            if m.sequence.groundtruth is None:
                return f"map {m.key.upper()} ({m.name}): no ground truth ({m.sequence.root / 'groundtruth.json'} missing)"
        return None

    def stop(self) -> None:
        with self._cv:
            self._closing = True
            self._generation += 1
            self._cv.notify_all()
        self._worker.join(timeout=10)
        if self.rematcher is not None:
            self.rematcher.close()
        self.server.stop()

    def node_names(self) -> set[str]:
        """Names of the scene nodes drawn now."""
        return set(self.server.scene._handle_from_node_name)  # viser keeps no public listing

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no recomputation is pending or running."""
        end = time.monotonic() + timeout
        with self._cv:
            while self._busy or self._pending is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        names = " vs ".join(m.name for m in self.maps)
        gui.add_markdown(f"**VISTA** · {names}")
        self.status_md = gui.add_markdown("starting…")
        self.progress = gui.add_progress_bar(0.0, visible=False)

        with gui.add_folder("Tracks"):
            self.track_map = gui.add_dropdown("Map", tuple(f"{m.key.upper()}: {m.name}" for m in self.maps))
            seq = self.maps[0].sequence
            n = len(seq) if seq is not None else 1
            self.frame_slider = gui.add_slider("Frame", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            self.frame_image = gui.add_image(np.zeros((48, 64, 3), np.uint8), label="tracked masks")
            self.track_pick = gui.add_dropdown("Track", (NO_TRACK,))
            self.track_md = gui.add_markdown("")
        with gui.add_folder("Landmarks"):
            self.ksigma = gui.add_slider("k-sigma ellipsoids", min=0.5, max=5.0, step=0.5, initial_value=self.k_sigma)
            self.show_ellipsoids = gui.add_checkbox("Covariance ellipsoids", True)
            self.show_windows = gui.add_checkbox("Submap windows", True)
            self.show_frustums = gui.add_checkbox("Camera frustums", True)
            self.map_md = gui.add_markdown(self._map_text())
        self.controls = {}
        if len(self.maps) == 2:
            with gui.add_folder("Correspondences"):
                self.pair_pick = gui.add_dropdown("Submap pair", (NO_PAIR,))
                placements = PLACEMENTS if self.gt_problem is None else PLACEMENTS[:2]
                self.placement = gui.add_dropdown("Map B", placements, initial_value=PLACEMENTS[0])
                self.pair_md = gui.add_markdown("no pair selected")
        with gui.add_folder("Thresholds"):
            for section, name, label, lo, hi, step in THRESHOLDS:
                if len(self.maps) < 2 and section != "submaps":
                    continue
                value = getattr(getattr(self.params, section), name)
                lo, hi = min(lo, value), max(hi, value)  # every valid value fits its slider
                h = gui.add_slider(label, min=lo, max=hi, step=step, initial_value=value)
                h.on_update(self._on_threshold)
                self.controls[name] = h
        if len(self.maps) == 2:
            with gui.add_folder("Results"):
                self.results_md = gui.add_markdown("computing…")
                self.pr_plot = gui.add_uplot(
                    (np.array([0.0, 1.0]), np.array([1.0, 1.0])),
                    ({"label": "recall"}, {"label": "precision", "stroke": "rgb(255,140,30)", "width": 2}),
                    title="precision / recall over S_max", aspect=1.4,
                    scales={"x": {"time": False, "range": (0.0, 1.0)}, "y": {"range": (0.0, 1.02)}})
            self.pair_pick.on_update(lambda _: self._on_pair())
            self.placement.on_update(lambda _: self._draw_pair())
        self.frame_slider.on_update(lambda _: self._draw_frame())
        self.track_map.on_update(lambda _: self._on_track_map())
        self.track_pick.on_update(lambda _: self._draw_track())
        self.ksigma.on_update(lambda _: self._draw_ellipsoids())
        self.show_ellipsoids.on_update(lambda _: self._draw_ellipsoids())
        self.show_windows.on_update(lambda _: self._draw_windows())
        self.show_frustums.on_update(lambda _: self._draw_trajectories())

    def _map_text(self) -> str:
        rows = []
        for m in self.maps:
            info = m.run.info
            rows.append(f"- **{m.key.upper()}** {m.name}: {len(m.run.map)} landmarks, "
                        f"{info.get('tracks', '?')} tracks, tracker {info.get('tracker', '?')}, "
                        f"{'oblique' if m.run.camera_tilt_deg > self.params.submaps.oblique_tilt else 'nadir'}" + (f" · {m.problem}" if m.problem else ""))
        return "\n".join(rows)

    def _current_map(self) -> MapView:
        k = list(self.track_map.options).index(self.track_map.value) if self.track_map.value in self.track_map.options else 0
        return self.maps[k]

    # ------------------------------------------------------------------ scene: maps
    def _root(self, m: MapView) -> str:
        return f"/map_{m.key}"

    def _place_b(self) -> np.ndarray:
        """Where map B is drawn: beside A, moved by the selected pair's T_AB, or by ground truth."""
        if len(self.maps) < 2:
            return np.eye(4)
        choice = self.placement.value
        if choice == PLACEMENTS[1] and self.selected_pair is not None and self.result is not None:
            k = self._pair_index(self.selected_pair)
            if k is not None and self.result.pairs.size[k] >= 3:
                return self.result.pairs.T_ab[k]
        if choice == PLACEMENTS[2] and self.t_true is not None:
            return self.t_true
        return S.beside_transform(self.maps[0].mu, self.maps[1].mu, gap=2.0 * self.unit)

    def _draw_maps(self) -> None:
        with self.server.atomic():
            for m in self.maps:
                if m.key == "b":
                    self._set_b_frame()
                else:
                    self.server.scene.add_frame(self._root(m), show_axes=False)
                color = np.array(S.MAP_COLORS[m.key], np.uint8)
                pts = m.mu if len(m.mu) else np.zeros((0, 3))
                self.server.scene.add_point_cloud(f"{self._root(m)}/landmarks", pts.astype(np.float32),
                                                  np.tile(color, (len(pts), 1)), point_size=0.04 * self.unit, point_shape="circle")
            self._draw_trajectories()
            self._draw_ellipsoids()
        self._draw_frame()

    def _set_b_frame(self) -> None:
        wxyz, pos = S.pose_wxyz_position(self._place_b())
        self.server.scene.add_frame("/map_b", show_axes=False, wxyz=wxyz, position=pos)

    def _draw_ellipsoids(self) -> None:
        import trimesh
        sphere = trimesh.creation.icosphere(subdivisions=1)
        with self.server.atomic():
            for m in self.maps:
                name = f"{self._root(m)}/ellipsoids"
                if not self.show_ellipsoids.value or len(m.mu) == 0:
                    self.server.scene.remove_by_name(name)
                    continue
                wxyz, radii = ellipsoid_instances(m.run.map.cov, float(self.ksigma.value))
                self.server.scene.add_batched_meshes_simple(
                    name, np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.uint32),
                    batched_wxyzs=wxyz.astype(np.float32), batched_positions=m.mu.astype(np.float32),
                    batched_scales=np.maximum(radii, 1e-4).astype(np.float32),
                    batched_colors=S.MAP_COLORS[m.key], opacity=0.3, lod="off", cast_shadow=False,
                    receive_shadow=False)

    def _draw_trajectories(self) -> None:
        with self.server.atomic():
            for m in self.maps:
                root = self._root(m)
                self.server.scene.remove_by_name(f"{root}/frustums")
                if m.sequence is None:
                    continue
                poses = m.sequence.poses
                self.server.scene.add_line_segments(f"{root}/trajectory", S.polyline_segments(poses[:, :3, 3]),
                                                    S.MAP_COLORS[m.key], thickness=2.0, thickness_units="screen")
                if not self.show_frustums.value:
                    continue
                cam = m.sequence.camera
                fov = 2 * np.arctan2(cam.height / 2, cam.fy)
                for k in S.subsample(len(poses), MAX_FRUSTUMS):
                    wxyz, pos = S.pose_wxyz_position(poses[k])
                    self.server.scene.add_camera_frustum(f"{root}/frustums/f{k:06d}", fov=float(fov),
                                                         aspect=cam.width / cam.height, scale=0.15 * self.unit, wxyz=wxyz,
                                                         position=pos, color=S.MAP_COLORS[m.key],
                                                         thickness=1.5, thickness_units="screen")

    def _draw_windows(self) -> None:
        subs = self._submaps()
        with self.server.atomic():
            for k, m in enumerate(self.maps):
                name = f"{self._root(m)}/windows"
                if not self.show_windows.value or subs is None or len(m.mu) == 0:
                    self.server.scene.remove_by_name(name)
                    continue
                sm = subs[k]
                z = (float(m.mu[:, 2].min()), float(m.mu[:, 2].max()))
                segs = S.window_boxes(sm.centers, sm.window_size, z)
                if len(segs) == 0:
                    self.server.scene.remove_by_name(name)
                    continue
                self.server.scene.add_line_segments(name, segs.astype(np.float32), S.MAP_COLORS[m.key],
                                                    thickness=1.0, thickness_units="screen")
                grey = np.full((len(m.mu), 3), 110, np.uint8)
                grey[sm.inliers] = S.MAP_COLORS[m.key]
                self.server.scene.add_point_cloud(f"{self._root(m)}/landmarks", m.mu.astype(np.float32), grey,
                                                  point_size=0.04 * self.unit, point_shape="circle")

    def _submaps(self):
        if self.result is not None:
            return (self.result.submaps_a, self.result.submaps_b)
        if len(self.maps) == 1 and len(self.maps[0].mu):
            from vista_core.matching.submaps import build
            return (build(self.maps[0].mu, self.params.submaps, self.maps[0].run.camera_tilt_deg),)
        return None

    # ------------------------------------------------------------------ scene: tracks
    def _on_track_map(self) -> None:
        m = self._current_map()
        n = len(m.sequence) if m.sequence is not None else 1
        self.frame_slider.max = max(n - 1, 1)
        self.frame_slider.value = min(int(self.frame_slider.value), n - 1)
        self._draw_frame()

    def _draw_frame(self) -> None:
        m = self._current_map()
        k = int(self.frame_slider.value)
        if m.sequence is None:
            self.track_md.content = f"map {m.key.upper()}: {m.problem}"
            return
        rgb = m.sequence.image(k)
        labels = m.run.labels(k, m.sequence)
        ids = np.zeros(0, np.int64) if labels is None else np.unique(labels)
        ids = ids[ids > 0]
        selected = self._selected_track()
        options = (NO_TRACK,) + tuple(str(int(t)) for t in ids)
        if selected is not None and str(selected) not in options:
            options = options + (str(selected),)
        path = None
        if selected is not None and m.tracks is not None and selected in m.track_rows:
            _, path = m.tracks.detections(m.track_rows[selected])
        img = rgb if labels is None else S.mask_overlay(rgb, labels, selected=selected, path=path)
        with self.server.atomic():
            self.frame_image.image = img
            if tuple(self.track_pick.options) != options:
                self.track_pick.options = options
            cam = m.sequence.camera
            wxyz, pos = S.pose_wxyz_position(m.sequence.poses[k])
            self.server.scene.add_camera_frustum(f"{self._root(m)}/current_camera",
                                                 fov=float(2 * np.arctan2(cam.height / 2, cam.fy)),
                                                 aspect=cam.width / cam.height, scale=0.4 * self.unit, wxyz=wxyz, position=pos,
                                                 image=img[::4, ::4], color=S.HIGHLIGHT, thickness=2.0,
                                                 thickness_units="screen")
        n_tracks = len(ids)
        extra = "" if labels is not None else " (this run kept no label images)"
        self.track_md.content = f"frame {k}: {n_tracks} tracked masks{extra}" + self._track_text(m, selected)

    def _selected_track(self) -> int | None:
        v = self.track_pick.value
        return None if v in (NO_TRACK, "", None) else int(v)

    def _track_text(self, m: MapView, t: int | None) -> str:
        if t is None:
            return ""
        if t not in m.track_rows:
            return f"\n\ntrack {t}: not in tracks.npz"
        frames, _ = m.tracks.detections(m.track_rows[t])
        lm = m.landmark_of.get(t)
        where = "no landmark (not triangulated or dropped)" if lm is None else \
            "landmark at ({:.2f}, {:.2f}, {:.2f}) m, σ = {:.3f} m".format(
                *m.mu[lm], float(np.sqrt(np.trace(m.run.map.cov[lm]) / 3)))
        return f"\n\ntrack **{t}**: {len(frames)} detections, frames {frames.min()}–{frames.max()}; {where}"

    def _draw_track(self) -> None:
        self._draw_frame()
        m = self._current_map()
        t = self._selected_track()
        root = f"{self._root(m)}/track"
        with self.server.atomic():
            for other in self.maps:
                self.server.scene.remove_by_name(f"{self._root(other)}/track")
            if t is None or m.tracks is None or t not in m.track_rows:
                return
            lm = m.landmark_of.get(t)
            frames, _ = m.tracks.detections(m.track_rows[t])
            if lm is not None:
                p = m.mu[lm]
                self.server.scene.add_point_cloud(f"{root}/landmark", p[None].astype(np.float32),
                                                  np.array([S.HIGHLIGHT], np.uint8), point_size=0.12 * self.unit,
                                                  point_shape="circle")
                wxyz, radii = ellipsoid_instances(m.run.map.cov[lm][None], float(self.ksigma.value))
                import trimesh
                sphere = trimesh.creation.icosphere(subdivisions=2)
                self.server.scene.add_batched_meshes_simple(
                    f"{root}/ellipsoid", np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.uint32),
                    batched_wxyzs=wxyz.astype(np.float32), batched_positions=p[None].astype(np.float32),
                    batched_scales=np.maximum(radii, 1e-4).astype(np.float32), batched_colors=S.HIGHLIGHT,
                    opacity=0.6, lod="off")
            if m.sequence is None:
                return
            cam = m.sequence.camera
            seen = frames[S.subsample(len(frames), 12)]
            for f in seen:  # a dozen cameras at most
                wxyz, pos = S.pose_wxyz_position(m.sequence.poses[f])
                self.server.scene.add_camera_frustum(f"{root}/cameras/f{int(f):06d}",
                                                     fov=float(2 * np.arctan2(cam.height / 2, cam.fy)),
                                                     aspect=cam.width / cam.height, scale=0.12 * self.unit, wxyz=wxyz,
                                                     position=pos, color=S.HIGHLIGHT, thickness=1.5,
                                                     thickness_units="screen")
            if lm is not None:
                centres = m.sequence.poses[seen, :3, 3]
                rays = np.stack([centres, np.repeat(m.mu[lm][None], len(centres), 0)], 1)
                self.server.scene.add_line_segments(f"{root}/rays", rays.astype(np.float32), S.HIGHLIGHT,
                                                    thickness=1.0, thickness_units="screen")

    # ------------------------------------------------------------------ thresholds and recomputation
    def _on_threshold(self, _event=None) -> None:
        values: dict[str, dict] = {}
        for section, name, *_ in THRESHOLDS:
            if name in self.controls:
                v = self.controls[name].value
                cur = getattr(getattr(self.params, section), name)
                values.setdefault(section, {})[name] = int(round(v)) if isinstance(cur, int) else float(v)
        try:
            params = self.params.replace(**values)
        except ValueError as exc:
            self.status_md.content = f"⚠ {exc}"
            return
        self.params = params
        self.request(params)

    def request(self, params: VistaParams) -> None:
        """Recompute for ``params`` in the background; cancels any stale recomputation."""
        with self._cv:
            self._generation += 1
            self._pending = params
            self._cv.notify_all()

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                params, gen = self._pending, self._generation
                self._pending = None
                self._busy = True
            try:
                self._recompute(params, gen)
            except Cancelled:
                pass
            except Exception as exc:  # the server must survive whatever a threshold does
                log.error("recomputation failed: %s", traceback.format_exc())
                self.status_md.content = f"⚠ recomputation failed: {exc}"
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _stale(self, gen: int) -> bool:
        return gen != self._generation or self._closing

    def _recompute(self, params: VistaParams, gen: int) -> None:
        t0 = time.perf_counter()
        if self.rematcher is None:
            self._draw_windows()
            self.status_md.content = "one map: submap windows only"
            return
        sa, sb = self.rematcher.submaps(params)
        if len(sa) == 0 or len(sb) == 0:
            which = "A" if len(sa) == 0 else "B"
            self.result, self.labels, self.summary = None, None, None
            self._draw_windows()
            self._set_pairs(())
            self.status_md.content = (f"⚠ map {which} has no submap with at least {params.submaps.min_landmarks} "
                                      f"landmarks at w = {params.submaps.window_size:g} m: nothing to match")
            self.results_md.content = "no submaps, no hypotheses"
            return
        timing = {}
        if self.selected_pair is not None and self.selected_pair[0] < len(sa) and self.selected_pair[1] < len(sb):
            t1 = time.perf_counter()
            pr = self.rematcher.match_pair(params, *self.selected_pair)
            timing["selected_pair_s"] = time.perf_counter() - t1
            self._draw_single_pair(sa, sb, pr, params)
        if self._stale(gen):
            raise Cancelled()
        self.progress.visible = True
        self.status_md.content = "matching submap pairs…"

        def progress(p: Progress) -> None:
            self.progress.value = 100.0 * p.done / max(p.total, 1)
            self.status_md.content = f"matching submap pairs… {p.done}/{p.total} ({p.cached} cached)"

        t1 = time.perf_counter()
        result = self.rematcher.search(params, should_stop=lambda: self._stale(gen), on_progress=progress)
        timing["search_s"] = time.perf_counter() - t1
        if self._stale(gen):
            raise Cancelled()
        labels = None
        if self.gt_problem is None:
            t1 = time.perf_counter()
            labels = evaluation.pair_labels(result, self.maps[0].mu, self.maps[1].mu, self.maps[0].sequence,
                                            self.maps[1].sequence, params.evaluation)
            timing["evaluation_s"] = time.perf_counter() - t1
        self.result, self.labels = result, labels
        self.summary = self._summarize(params)
        timing["total_s"] = time.perf_counter() - t0
        self.last_timing = timing
        self.progress.visible = False
        self._draw_windows()
        self._show_results(params, timing)
        self._set_pairs(self._pair_options(params))
        self._draw_pair()

    def _summarize(self, params: VistaParams) -> dict:
        p = self.result.pairs
        if self.labels is None:
            hyp = p.hypotheses(params.search.min_correspondences)
            return {"hypotheses": int(hyp.sum())}
        _, relevant, correct = self.labels
        return evaluation.summarize(p, correct, relevant, params.search.min_correspondences)

    def _show_results(self, params: VistaParams, timing: dict) -> None:
        p, info, s = self.result.pairs, self.result.info, self.summary
        lines = [f"**hypotheses: {s['hypotheses']}** (|S| > S_max = {params.search.min_correspondences}, "
                 f"θ_RP = {params.search.max_roll_pitch:g}°) of {info['n_pairs']} submap pairs "
                 f"({info['submaps_a']} × {info['submaps_b']})"]
        if self.labels is None:
            lines.append(f"\nprecision and recall unavailable: {self.gt_problem}")
        else:
            prec = "–" if s["precision"] is None else f"{s['precision']:.3f}"
            rec = "–" if s["recall"] is None else f"{s['recall']:.3f}"
            r = s["recall_at_precision"]
            lines.append(f"\ncorrect: {s['correct_hypotheses']} · precision {prec} · recall {rec} "
                         f"({s['n_relevant']} relevant pairs)")
            lines.append(f"\nrecall at 100 / 90 / 80 % precision: {r['100']:.3f} / {r['90']:.3f} / {r['80']:.3f}")
        lines.append(f"\ntime per pair {info['time_per_pair_ms']['mean']:.1f} ± {info['time_per_pair_ms']['std']:.1f} ms; "
                     f"this update {timing.get('total_s', 0):.2f} s ({info['pairs_from_cache']} pairs cached)")
        self.results_md.content = "\n".join(lines)
        self.status_md.content = f"up to date ({timing.get('total_s', 0):.2f} s)"
        if self.labels is not None:
            curve = [c for c in s["pr_curve"] if c["hypotheses"] > 0]
            if curve:
                rec = np.array([c["recall"] for c in curve])
                prec = np.array([c["precision"] for c in curve])
                order = np.argsort(rec, kind="stable")
                self.pr_plot.data = (rec[order], prec[order])

    def _pair_options(self, params: VistaParams) -> tuple[str, ...]:
        p = self.result.pairs
        idx = p.ranked(MAX_PAIR_OPTIONS)
        out = []
        for k in idx:
            mark = ""
            if self.labels is not None:
                mark = " ✓" if self.labels[2][k] else " ✗"
            out.append(f"A{p.sub_a[k]} × B{p.sub_b[k]} · |S| {p.size[k]}{mark}")
        return tuple(out)

    def _set_pairs(self, options: tuple[str, ...]) -> None:
        current = self.pair_pick.value
        self.pair_pick.options = (NO_PAIR,) + options
        if current in options:
            self.pair_pick.value = current
        elif self.selected_pair is not None:
            keep = [o for o in options if o.startswith(f"A{self.selected_pair[0]} × B{self.selected_pair[1]} ")]
            self.pair_pick.value = keep[0] if keep else NO_PAIR

    @staticmethod
    def _parse_pair(label: str) -> tuple[int, int] | None:
        if not label or label == NO_PAIR:
            return None
        head = label.split(" · ")[0]
        a, b = head.split(" × ")
        return int(a[1:]), int(b[1:])

    def _pair_index(self, pair: tuple[int, int]) -> int | None:
        if self.result is None:
            return None
        p = self.result.pairs
        return p.index(*pair)

    def select_pair(self, i: int, j: int) -> None:
        """Select submap pair (i, j) (as the dropdown does)."""
        self.selected_pair = (i, j)
        self._draw_pair()

    def _on_pair(self) -> None:
        self.selected_pair = self._parse_pair(self.pair_pick.value)
        self._draw_pair()

    def _draw_single_pair(self, sa, sb, pr, params: VistaParams) -> None:
        """Lines of a freshly re-matched selected pair, before the full search is back."""
        i, j = self.selected_pair
        la, lb = sa.members[i][pr.assoc[:, 0]], sb.members[j][pr.assoc[:, 1]]
        T = self._place_b()
        segs = S.correspondence_segments(self.maps[0].mu[la], self.maps[1].mu[lb], T)
        self.server.scene.add_line_segments("/matches/lines", segs.astype(np.float32), S.UNKNOWN, thickness=3.0,
                                            thickness_units="screen")
        self.pair_md.content = f"A{i} × B{j}: |S| = {pr.size} (re-matched in {pr.seconds * 1000:.0f} ms; full search running)"

    def _draw_pair(self) -> None:
        with self.server.atomic():
            self._set_b_frame()
            for name in ("/matches/lines", "/map_a/selected_window", "/map_b/selected_window", "/map_a/matched",
                         "/map_b/matched"):
                self.server.scene.remove_by_name(name)
            if self.selected_pair is None or self.result is None:
                self.pair_md.content = "no pair selected" if self.result is not None else "no search result yet"
                return
            k = self._pair_index(self.selected_pair)
            if k is None:
                self.pair_md.content = f"pair A{self.selected_pair[0]} × B{self.selected_pair[1]} no longer exists"
                return
            p = self.result.pairs
            la, lb = p.associations(k)
            T = self._place_b()
            segs = S.correspondence_segments(self.maps[0].mu[la], self.maps[1].mu[lb], T)
            colors = np.tile(np.array(S.UNKNOWN, np.uint8), (len(segs), 1))
            text = [f"**A{p.sub_a[k]} × B{p.sub_b[k]}**: |S| = {p.size[k]}, score {p.score[k]:.1f}"]
            rpy = p.rpy_deg[k]
            if p.size[k] >= 3:
                text.append(f"\nT_AB: roll {rpy[0]:.1f}°, pitch {rpy[1]:.1f}°, yaw {rpy[2]:.1f}°, "
                            f"t = ({p.T_ab[k][0, 3]:.2f}, {p.T_ab[k][1, 3]:.2f}, {p.T_ab[k][2, 3]:.2f}) m"
                            + (" · pruned (θ_RP)" if p.pruned[k] else ""))
            if self.t_true is not None and len(segs):
                err = evaluation.association_errors(self.maps[0].mu, self.maps[1].mu, la, lb, self.t_true)
                good = err < self.params.evaluation.max_association_error
                colors[good] = S.CORRECT
                colors[~good] = S.WRONG
                text.append(f"\n{int(good.sum())} of {len(good)} associations correct "
                            f"(within {self.params.evaluation.max_association_error:g} m under the true T_AB)")
                if p.size[k] >= 3:
                    rot, trans = evaluation.transform_error(p.T_ab[k], self.t_true)
                    verdict = "correct" if self.labels is not None and self.labels[2][k] else "incorrect"
                    text.append(f"\ntransform error: {trans:.2f} m, yaw {rot[2]:.1f}°, roll {rot[0]:.1f}°, "
                                f"pitch {rot[1]:.1f}° → {verdict}")
            if len(segs):
                # the matched landmarks themselves, larger, so an aligned pair (short lines) still shows
                self.server.scene.add_point_cloud("/map_a/matched", self.maps[0].mu[la].astype(np.float32), colors,
                                                  point_size=0.1 * self.unit, point_shape="diamond")
                self.server.scene.add_point_cloud("/map_b/matched", self.maps[1].mu[lb].astype(np.float32), colors,
                                                  point_size=0.1 * self.unit, point_shape="diamond")
                colors = np.repeat(colors[:, None, :], 2, axis=1)  # one colour per segment end
                self.server.scene.add_line_segments("/matches/lines", segs.astype(np.float32), colors, thickness=3.0,
                                                    thickness_units="screen")
            z = (float(self.maps[0].mu[:, 2].min()), float(self.maps[0].mu[:, 2].max()))
            wa = S.window_boxes(self.result.submaps_a.centers[[p.sub_a[k]]], self.result.submaps_a.window_size, z)
            zb = (float(self.maps[1].mu[:, 2].min()), float(self.maps[1].mu[:, 2].max()))
            wb = S.window_boxes(self.result.submaps_b.centers[[p.sub_b[k]]], self.result.submaps_b.window_size, zb)
            self.server.scene.add_line_segments("/map_a/selected_window", wa.astype(np.float32), S.HIGHLIGHT,
                                                thickness=3.0, thickness_units="screen")
            self.server.scene.add_line_segments("/map_b/selected_window", wb.astype(np.float32), S.HIGHLIGHT,
                                                thickness=3.0, thickness_units="screen")
            self.pair_md.content = "".join(text)

    @property
    def displayed_hypotheses(self) -> int | None:
        return None if self.summary is None else int(self.summary["hypotheses"])


def serve(run_a, run_b=None, match=None, params: VistaParams | None = None, host: str = "127.0.0.1",
          port: int = 8080, workers: int = 0) -> None:
    """Start the inspector and block until interrupted."""
    try:
        app = ViewerApp(run_a, run_b, match, params, host, port, workers)
    except (RunError, SearchError) as exc:
        raise ValueError(str(exc)) from None
    print(f"VISTA inspector at {app.url}  (Ctrl+C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        app.stop()
