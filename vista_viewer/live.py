"""``vista view REF_RUN --online SEQUENCE``: the online localisation as it happens.

A thread replays the sequence into ``vista_core.localization.online.OnlineLocalizer`` at its timestamps
(``vista_core.localization.replay.paced``) and the page follows: map B growing over map A (beside it
until localised, then moved by T_AB), the current frame with its masks, B's submap windows searched so
far (those behind the answer highlighted), the answer, and a timeline of the status against the frames
with the first localisation marked. ``live_scene`` turns the localizer's state into what is drawn (plain
arrays, testable without a server); the maths is the core's.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vista_core.localization.answer import STATUSES
from vista_core.localization.online import Event, OnlineLocalizer, first_localized, status_timeline
from vista_viewer import scene as S
from vista_viewer.access import server_url

# timeline colours per status (localized, ambiguous, not_localized) and before the first event
STATUS_COLORS = {"localized": S.CORRECT, "ambiguous": S.UNKNOWN, "not_localized": (150, 150, 150)}
NO_EVENT = (60, 60, 60)
FIRST_FIX = S.HIGHLIGHT
TIMELINE_SIZE = (36, 480)  # px (height, width)
FRAME_WIDTH = 320          # px of the current frame shown
MAX_POINTS = 50_000


@dataclass(frozen=True)
class LiveScene:
    """What the page shows after an update."""

    points_b: np.ndarray       # (N, 3) map B where it is drawn (moved by T_AB once localised, else beside A)
    windows_b: np.ndarray      # (12 K, 2, 3) B's submap windows, where map B is drawn
    supporting_b: np.ndarray   # (12 L, 2, 3) the windows of B behind the answer
    status: str
    summary: str               # the answer and counts, markdown


def live_scene(ol: OnlineLocalizer, event: Event, points_a: np.ndarray) -> LiveScene:
    """The drawing of the localizer's last update (``event``)."""
    last = ol.last
    lm, found = last[1], last[3]
    mu = lm.mu[S.subsample(len(lm), MAX_POINTS)]
    T = np.asarray(event.T_ab, float) if event.T_ab is not None else S.beside_transform(points_a, lm.mu)
    empty = np.zeros((0, 2, 3))
    windows, support = empty, empty
    if found is not None and len(found.submaps_b):
        sb = found.submaps_b
        z = (float(lm.mu[:, 2].min()), float(lm.mu[:, 2].max())) if len(lm) else (0.0, 1.0)
        boxes = S.window_boxes(sb.centers, sb.window_size, z).reshape(len(sb), 12, 2, 3)
        placed = S.transform_points(T, boxes.reshape(-1, 3)).reshape(boxes.shape)
        windows = placed.reshape(-1, 2, 3)
        used = np.unique([j for _, j in event.supporting_pairs]).astype(np.int64)
        support = placed[used].reshape(-1, 2, 3) if len(used) else empty
    where = "moved by T_AB" if event.T_ab is not None else "beside map A (not localised)"
    status = f"{event.status} (awaiting confirmation)" if event.awaiting_confirmation else event.status
    answer = f"**{status}** · confidence {event.confidence:.2f} · support {event.support:.0f} from " \
             f"{len(event.supporting_pairs)} submap pairs"
    if event.T_ab is not None:
        yaw = float(np.degrees(np.arctan2(event.T_ab[1][0], event.T_ab[0][0])))
        answer += f" · yaw {yaw:.1f}° · t = ({event.T_ab[0][3]:.2f}, {event.T_ab[1][3]:.2f}, {event.T_ab[2][3]:.2f}) m"
    summary = (f"{answer}\n\nframe {event.frame} (t = {event.timestamp:.2f} s){' · final' if event.final else ''}"
               f"\n\nmap B: {event.landmarks_b} landmarks, {event.submaps_b} submaps, {where}"
               f"\n\npairs searched: {event.pairs_searched} (this update {event.pairs_run} run, "
               f"{event.pairs_cached} from the cache)")
    return LiveScene(S.transform_points(T, mu), windows, support, event.status, summary)


def timeline_image(events: list[Event], frames: int, size: tuple[int, int] = TIMELINE_SIZE) -> np.ndarray:
    """The status against the frames as an RGB strip ((H, W, 3) uint8): one colour per status, the frame
    of the first localisation marked by a bar."""
    h, w = size
    status = status_timeline(events, max(frames, 1))
    lut = np.array([STATUS_COLORS[s] for s in STATUSES] + [NO_EVENT], np.uint8)  # index -1: the last row
    cols = np.minimum((np.arange(w) * max(frames, 1)) // w, max(frames, 1) - 1)
    img = np.repeat(lut[status[cols]][None], h, axis=0)
    first = first_localized(events)
    if first is not None and frames:
        x = int(first.frame * w / frames)
        img[:, max(0, x - 1):x + 2] = FIRST_FIX
    return np.ascontiguousarray(img)


class LiveViewer:
    """The online localisation of SEQUENCE against REF_RUN on a viser server (see the module docstring)."""

    def __init__(self, reference: str | Path, sequence: str | Path, params, host: str = "127.0.0.1",
                 port: int = 8080, speed: float = 1.0, workers: int = 0, executor=None, verbose: bool = False):
        import viser
        from vista_core.data.sequence import open_stream
        from vista_core.mapping.runs import load_run
        self.reference = load_run(reference)
        self.sequence = open_stream(sequence)
        self.params, self.speed = params, speed
        self.ol = OnlineLocalizer(self.reference, params, self.sequence.camera, self.sequence.root, workers, executor)
        self.server = viser.ViserServer(host=host, port=port, label="VISTA online", verbose=verbose)
        self.server.gui.configure_theme(control_width="large")
        self.error: str | None = None
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._build()

    def _build(self) -> None:
        scene, gui = self.server.scene, self.server.gui
        mu_a = self.reference.map.mu
        self.unit = float(max(np.ptp(mu_a[:, :2], axis=0).max(), 1e-3)) / 100 if len(mu_a) else 0.01
        scene.set_up_direction("+z")
        if len(mu_a):  # framed on map A from above and to the side (B, beside it until localised, comes into view)
            centre, extent = mu_a.mean(0), float(max(np.ptp(mu_a, axis=0).max(), 1e-3))
            cam = self.server.initial_camera
            cam.up = (0.0, 0.0, 1.0)
            cam.look_at = tuple(centre)
            cam.position = tuple(centre + np.array([0.0, -0.7, 0.9]) * extent)
        scene.add_point_cloud("/live/map_a", mu_a.astype(np.float32), np.tile(S.MAP_COLORS["a"], (len(mu_a), 1)),
                              point_size=0.6 * self.unit, point_shape="circle")
        self.map_b = None
        self.map_b_points = 0
        self.windows = scene.add_line_segments("/live/windows_b", np.zeros((1, 2, 3), np.float32), (90, 90, 160),
                                               thickness=1.0, thickness_units="screen", visible=False)
        self.support = scene.add_line_segments("/live/support_b", np.zeros((1, 2, 3), np.float32), S.SUPPORT,
                                               thickness=3.0, thickness_units="screen", visible=False)
        gui.add_markdown(f"**VISTA online** · `{self.sequence.root.name}` streamed against "
                         f"`{self.reference.root.name}` (orange: map A, blue: map B)")
        self.progress = gui.add_markdown(f"frame 0 of {len(self.sequence)}")
        self.answer = gui.add_markdown("no answer yet")
        with gui.add_folder("Status timeline"):
            self.timeline = gui.add_image(timeline_image([], len(self.sequence)), label="status")
            self.first_fix = gui.add_markdown("first localisation: not yet")
        with gui.add_folder("Current frame"):
            h, w = self.sequence.camera.height, self.sequence.camera.width
            self.frame_image = gui.add_image(np.zeros((h * FRAME_WIDTH // w, FRAME_WIDTH, 3), np.uint8),
                                             label="frame and masks")

    # ------------------------------------------------------------------ the stream
    def start(self) -> None:
        """Start replaying the sequence (on a thread)."""
        self._thread = threading.Thread(target=self._run, name="vista-live", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from vista_core.errors import VistaError
        from vista_core.localization.replay import paced
        seq = self.sequence
        try:
            for k in paced(seq.timestamps, self.speed):
                if self._stop.is_set():
                    return
                rgb = seq.image(k)
                events = self.ol.push(rgb, seq.poses[k], float(seq.timestamps[k]),
                                      name=f"{seq.image_paths[k]}: frame {k}")
                self._show_frame(k, rgb)
                for e in events:
                    self._show(e)
            result = self.ol.finish()
            self._show(result.events[-1])
        except VistaError as exc:
            self.error = " ".join(str(exc).split())
            self.progress.content = f"**stopped**: {self.error}"
        finally:
            self.ol.close()
            self.done.set()

    def _show_frame(self, k: int, rgb: np.ndarray) -> None:
        over = S.mask_overlay(rgb, self.ol.labels)
        h = over.shape[0] * FRAME_WIDTH // over.shape[1]
        self.frame_image.image = cv2.resize(over, (FRAME_WIDTH, h), interpolation=cv2.INTER_AREA)
        self.progress.content = f"frame {k + 1} of {len(self.sequence)} (t = {self.sequence.timestamps[k]:.2f} s)"

    def _show(self, event: Event) -> None:
        ls = live_scene(self.ol, event, self.reference.map.mu)
        scene = self.server.scene
        colors = np.tile(S.MAP_COLORS["b"], (len(ls.points_b), 1))
        # a new node under the same name: points and colours change length together
        self.map_b = scene.add_point_cloud("/live/map_b", ls.points_b.astype(np.float32), colors,
                                           point_size=0.6 * self.unit, point_shape="circle")
        self.map_b_points = len(ls.points_b)
        for handle, segs in ((self.windows, ls.windows_b), (self.support, ls.supporting_b)):
            if len(segs):
                handle.points = S.viser_segments(segs)
            handle.visible = len(segs) > 0
        self.answer.content = ls.summary
        self.timeline.image = timeline_image(self.ol.events, len(self.sequence))
        first = first_localized(self.ol.events)
        if first is not None:
            self.first_fix.content = f"first localisation: frame {first.frame} " \
                                     f"({first.timestamp - float(self.sequence.timestamps[0]):.2f} s into the flight)"

    @property
    def url(self) -> str:
        return server_url(self.server)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.server.stop()


def serve_live(reference: str | Path, sequence: str | Path, params, host: str = "127.0.0.1", port: int = 8080,
               speed: float = 1.0, workers: int = 0, executor=None, verbose: bool = False) -> None:
    """Show the online localisation and block until interrupted."""
    from vista_viewer.app import serve_until_interrupted
    viewer = LiveViewer(reference, sequence, params, host, port, speed, workers, executor, verbose)
    viewer.start()
    serve_until_interrupted("online localisation", viewer.url, viewer.stop)
