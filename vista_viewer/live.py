"""``vista view REF_RUN --online SEQUENCE``: the online localisation as it happens.

A thread replays the sequence into ``vista_core.localization.online.OnlineLocalizer`` at its timestamps
(``vista_core.localization.replay.paced``) and the page follows: map B growing over map A (beside it
until localised, then moved by T_AB), the current frame with its masks, B's submap windows searched so
far (those behind the answer highlighted), the answer, and a timeline of the status against the frames
with the first localisation marked. ``live_scene`` turns an update (map B, its submaps, the event) into
what is drawn (plain arrays, testable without a server); ``OnlineScene`` draws it on a server, here and in
the recording of a finished online run (``online_export``); the maths is the core's.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vista_core.localization.answer import STATUSES
from vista_core.localization.online import Event, OnlineLocalizer, first_localized, status_timeline
from vista_core.matching.submaps import Submaps
from vista_viewer import scene as S
from vista_viewer.access import server_url

# timeline colours per status (localized, ambiguous, not_localized) and before the first event
STATUS_COLORS = {"localized": S.CORRECT, "ambiguous": S.UNKNOWN, "not_localized": (150, 150, 150)}
NO_EVENT = (60, 60, 60)
FIRST_FIX = S.HIGHLIGHT
TIMELINE_SIZE = (36, 480)  # px (height, width)
HUD_ELEVATION_DEG = 55.0      # the recording's camera looks down this steeply (layers.framing's default)
HUD_TIMELINE_SIZE = (30, 240)  # px of the timeline standing in the scene (a recording's): the first fix stays visible
FRAME_WIDTH = 320          # px of the current frame shown
MAX_POINTS = 50_000


@dataclass(frozen=True)
class LiveScene:
    """What the page shows after an update: map B's drawing in B's own frame, and where that frame goes."""

    place_b: np.ndarray        # (4, 4) B's frame into the scene: T_AB once localised, else beside map A
    windows_b: np.ndarray      # (12 K, 2, 3) B's submap windows, in B's frame
    supporting_b: np.ndarray   # (12 L, 2, 3) the windows of B behind the answer, in B's frame
    supporting_a: np.ndarray   # (12 L', 2, 3) the windows of A behind the answer, in A's frame (the scene's)
    status: str
    summary: str               # the answer and counts, markdown


def _supporting_boxes(submaps: Submaps, points: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(every window's wireframe, those of the windows ``used``) as (12 K, 2, 3) segments, over ``points``'
    height."""
    z = (float(points[:, 2].min()), float(points[:, 2].max())) if len(points) else (0.0, 1.0)
    boxes = S.window_boxes(submaps.centers, submaps.window_size, z).reshape(len(submaps), 12, 2, 3)
    used = used[used < len(submaps)]
    return boxes.reshape(-1, 2, 3), boxes[used].reshape(-1, 2, 3)


def live_scene(mu_b: np.ndarray, submaps_b: Submaps | None, event: Event, points_a: np.ndarray,
               submaps_a: Submaps | None = None) -> LiveScene:
    """The drawing of an update (``event``) that left map B with landmarks ``mu_b`` (B's frame) and submaps
    ``submaps_b`` (None before B had one); ``submaps_a``: A's, for A's side of the pairs behind the answer."""
    T = np.asarray(event.T_ab, float) if event.T_ab is not None else S.beside_transform(points_a, mu_b)
    empty = np.zeros((0, 2, 3))
    windows, support, support_a = empty, empty, empty
    pairs = np.asarray(event.supporting_pairs, np.int64).reshape(-1, 2)
    if submaps_b is not None and len(submaps_b):
        windows, support = _supporting_boxes(submaps_b, mu_b, np.unique(pairs[:, 1]))
    if submaps_a is not None and len(submaps_a) and len(pairs):
        support_a = _supporting_boxes(submaps_a, points_a, np.unique(pairs[:, 0]))[1]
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
    return LiveScene(T, windows, support, support_a, event.status, summary)


def frame_picture(rgb: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """The frame with its track masks tinted, ``FRAME_WIDTH`` px wide."""
    over = S.mask_overlay(rgb, labels) if labels is not None else rgb
    h = over.shape[0] * FRAME_WIDTH // over.shape[1]
    return cv2.resize(over, (FRAME_WIDTH, max(h, 1)), interpolation=cv2.INTER_AREA)


def first_fix_text(events: list[Event], t0: float) -> str:
    """The first localisation in words (``t0``: the stream's first timestamp)."""
    first = first_localized(events)
    if first is None:
        return "first localisation: not yet"
    return f"first localisation: frame {first.frame} ({first.timestamp - t0:.2f} s into the flight)"


class OnlineScene:
    """The online story's scene nodes on a viser server: map A; map B as a frame placed beside A, or by T_AB
    once localised, its landmarks added in parts as it grows; B's submap windows, and the windows of both maps
behind the answer (A's given ``submaps_a``).
    With ``hud`` also the status and the timeline as scene nodes above map A (a recording holds no panels),
    and, given ``frame_shape`` (the camera's (H, W)), the current frame with its masks beside them."""

    def __init__(self, server, points_a: np.ndarray, frames: int, t0: float, hud: bool = False,
                 title: str = "VISTA online", frame_shape: tuple[int, int] | None = None,
                 submaps_a: Submaps | None = None):
        scene = server.scene
        self.server, self.points_a, self.frames, self.t0 = server, points_a, frames, t0
        self.submaps_a = submaps_a
        mu_a = points_a
        self.unit = float(max(np.ptp(mu_a[:, :2], axis=0).max(), 1e-3)) / 100 if len(mu_a) else 0.01
        scene.set_up_direction("+z")
        if len(mu_a):  # framed on map A from above and to the side (B, beside it until localised, comes into view)
            centre, extent = mu_a.mean(0), float(max(np.ptp(mu_a, axis=0).max(), 1e-3))
            cam = server.initial_camera
            cam.up = (0.0, 0.0, 1.0)
            cam.look_at = tuple(centre)
            cam.position = tuple(centre + np.array([0.0, -0.7, 0.9]) * extent)
        scene.add_point_cloud("/live/map_a", mu_a.astype(np.float32), np.tile(S.MAP_COLORS["a"], (len(mu_a), 1)),
                              point_size=0.6 * self.unit, point_shape="circle")
        self.frame_b = scene.add_frame("/live/map_b", show_axes=False)
        self.parts: list = []
        self._part_names = 0
        self.drawn_tracks = np.zeros(0, np.int64)
        self.map_b_points = 0
        self.windows = scene.add_line_segments("/live/map_b/windows", np.zeros((1, 2, 3), np.float32),
                                               (90, 90, 160), thickness=1.0, thickness_units="screen", visible=False)
        self.support = scene.add_line_segments("/live/map_b/support", np.zeros((1, 2, 3), np.float32), S.SUPPORT,
                                               thickness=3.0, thickness_units="screen", visible=False)
        self.support_a = scene.add_line_segments("/live/support_a", np.zeros((1, 2, 3), np.float32), S.SUPPORT,
                                                 thickness=3.0, thickness_units="screen", visible=False)
        self.frame_node = None
        self.hud = self._add_hud(title, frame_shape) if hud else None

    def _add_hud(self, title: str, frame_shape: tuple[int, int] | None) -> tuple:
        """The status label over the timeline image (and the frame to its right), above the far edge of map A,
        tilted to face a camera looking down at ``HUD_ELEVATION_DEG`` from the -y side."""
        scene, mu_a = self.server.scene, self.points_a
        lo, hi = (mu_a.min(0), mu_a.max(0)) if len(mu_a) else (np.zeros(3), np.ones(3))
        extent = float(max(np.ptp(mu_a, axis=0).max(), 1e-3)) if len(mu_a) else 1.0
        h, w = HUD_TIMELINE_SIZE
        width = extent
        height = width * h / w
        tilt = np.radians(90.0 - HUD_ELEVATION_DEG)  # the image plane (x, y) turned about x to face the camera
        facing = (np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0)
        up = np.array([0.0, np.cos(tilt), np.sin(tilt)])  # the images' upward direction in the scene
        base = np.array([(lo[0] + hi[0]) / 2, hi[1], hi[2] + 0.15 * extent])
        image = scene.add_image("/live/hud/timeline", self._timeline([]), render_width=width, render_height=height,
                                format="png", wxyz=facing, position=tuple(base + up * height / 2))
        tallest = height
        if frame_shape is not None:  # the frame to the right of the timeline, their feet level
            fw = 0.5 * width
            fh = fw * frame_shape[0] / max(frame_shape[1], 1)
            blank = np.zeros((max(FRAME_WIDTH * frame_shape[0] // max(frame_shape[1], 1), 1), FRAME_WIDTH, 3),
                             np.uint8)
            self.frame_node = scene.add_image("/live/hud/frame", blank, render_width=fw, render_height=fh,
                                              format="jpeg", jpeg_quality=80, wxyz=facing,
                                              position=tuple(base + [width / 2 + 0.05 * width + fw / 2, 0, 0]
                                                             + up * fh / 2))
            tallest = fh
        label = scene.add_label("/live/hud/status", f"{title}\nno answer yet",
                                position=tuple(base + [-width / 2, 0.0, 0.0] + up * (tallest + 0.1 * height)),
                                anchor="bottom-left", font_screen_scale=1.2)
        self._hud_top = base + up * (tallest + 2.0 * height)
        return image, label

    def hud_top(self) -> np.ndarray:
        """A point at the top of the status and timeline (the scene's origin without them)."""
        return self._hud_top if self.hud is not None else np.zeros(3)

    def _timeline(self, events: list[Event]) -> np.ndarray:
        return timeline_image(events, self.frames, HUD_TIMELINE_SIZE)

    def show(self, event: Event, events: list[Event], tracks_b: np.ndarray, mu_b: np.ndarray,
             submaps_b: Submaps | None, frame: np.ndarray | None = None) -> LiveScene:
        """Draw the update ``event`` (the last of ``events``): map B of landmarks ``mu_b`` (B's frame) of the
        tracks ``tracks_b``, its submaps ``submaps_b``; with a HUD frame, ``frame`` (``frame_picture``)."""
        ls = live_scene(mu_b, submaps_b, event, self.points_a, self.submaps_a)
        self._show_points(np.asarray(tracks_b, np.int64), np.asarray(mu_b, float))
        wxyz, pos = S.pose_wxyz_position(ls.place_b)
        self.frame_b.wxyz, self.frame_b.position = wxyz, pos
        for handle, segs in ((self.windows, ls.windows_b), (self.support, ls.supporting_b),
                             (self.support_a, ls.supporting_a)):
            if len(segs):
                handle.points = S.viser_segments(segs)
            handle.visible = len(segs) > 0
        if self.hud is not None:
            image, label = self.hud
            image.image = self._timeline(events)
            label.text = hud_text(ls, event, events, self.t0)
            if self.frame_node is not None and frame is not None:
                self.frame_node.image = frame
        return ls

    def _show_points(self, tracks_b: np.ndarray, mu_b: np.ndarray) -> None:
        """B's landmarks: only the new ones as a new part while B only grows, else all of them anew."""
        scene = self.server.scene
        new = ~np.isin(tracks_b, self.drawn_tracks)
        grown = len(tracks_b) - int(new.sum()) == len(self.drawn_tracks) and len(tracks_b) <= MAX_POINTS
        if not grown:
            for part in self.parts:
                part.remove()
            self.parts, self.map_b_points = [], 0
            keep = S.subsample(len(mu_b), MAX_POINTS)
            new = np.zeros(len(mu_b), bool)
            new[keep] = True
        if new.any():
            pts = mu_b[new].astype(np.float32)
            self._part_names += 1
            self.parts.append(scene.add_point_cloud(f"/live/map_b/part{self._part_names}", pts,
                                                    np.tile(S.MAP_COLORS["b"], (len(pts), 1)),
                                                    point_size=0.6 * self.unit, point_shape="circle"))
            self.map_b_points += len(pts)
        self.drawn_tracks = tracks_b.copy()


def hud_text(ls: LiveScene, event: Event, events: list[Event], t0: float) -> str:
    """The scene label's text of an update: the summary as plain lines, and the first localisation."""
    plain = ls.summary.replace("**", "").replace("\n\n", "\n")
    return f"{plain}\n{first_fix_text(events, t0)}"


def timeline_image(events: list[Event], frames: int, size: tuple[int, int] = TIMELINE_SIZE) -> np.ndarray:
    """The status against the frames as an RGB strip ((H, W, 3) uint8): one colour per status up to the last
    event's frame (the frames after it still to come), the frame of the first localisation marked by a bar."""
    h, w = size
    status = status_timeline(events, max(frames, 1))
    if events:
        status[events[-1].frame + 1:] = -1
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
        gui = self.server.gui
        self.drawing = OnlineScene(self.server, self.reference.map.mu, len(self.sequence),
                                   float(self.sequence.timestamps[0]) if len(self.sequence) else 0.0,
                                   submaps_a=self.ol.submaps_a)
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
        self.frame_image.image = frame_picture(rgb, self.ol.labels)
        self.progress.content = f"frame {k + 1} of {len(self.sequence)} (t = {self.sequence.timestamps[k]:.2f} s)"

    def _show(self, event: Event) -> None:
        lm, found = self.ol.last[1], self.ol.last[3]
        ls = self.drawing.show(event, self.ol.events, lm.track, lm.mu, None if found is None else found.submaps_b)
        self.answer.content = ls.summary
        self.timeline.image = timeline_image(self.ol.events, len(self.sequence))
        self.first_fix.content = first_fix_text(self.ol.events, self.drawing.t0)

    @property
    def map_b_points(self) -> int:
        """Landmarks of map B drawn."""
        return self.drawing.map_b_points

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
