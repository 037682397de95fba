"""Online localisation: frames come in one at a time, map B grows, the answer is re-decided as it does.

``OnlineLocalizer(reference_run, params, camera)``: ``push(image, pose, timestamp)`` per frame returns the
events it caused (a list, often empty), ``finish()`` the final map, search and answer. Behind it, the
offline stages themselves, driven incrementally:

* the tracker (``frontend.tracker.Tracker.step``) in its groups of g frames;
* a track is solved (``mapping.triangulation.solve_tracks``) once it has ended: it is no longer in the
  current label image (a propagator only carries the previous frame's ids, so it never comes back) or
  its group is over. Every ``online.update_every`` frames and at the end of each group, map B is made
  of every ended track: the noise model over all of them (``triangulation.calibrate``), the landmarks in
  track order (``mapping.runs.landmarks_of``), rounded as map.vmap stores them;
* B's submaps are built on the whole of B (cheap), and searched against A's through the inspector's
  ``matching.rematch.Rematcher``: its pair cache, keyed by the clipper section and the members (B's by
  track id, which a landmark keeps while B grows), hands back every pair whose B submap did not change,
  so only new or changed B submaps run (``matching.search.PairRunner``, here or on a cluster). With
  ``submaps.grid_origin: frame`` the windows stay where they are as B grows; with ``extent`` they move
  whenever B's lowest x or y does, and more pairs run again;
* the answer is ``localization.answer.localize``, the rule of ``vista localize``.
* an answer is reported as ``localized`` only once ``online.confirm_updates`` updates in a row (2 by
  default) have localised and agree (``answer.agreement``: yaw and B's centroid within the localisation
  tolerances); until then the event says ``not_localized``, ``awaiting_confirmation``. On the benchmark's
  flights the rule's first answer, from a young map B barely above the support limits, was sometimes the
  right place tilted by 3-4 degrees; the next update's was right (docs/RESULTS.md, online localisation).
  The end of the stream reports the offline answer, confirmed or not.

An ``Event`` per update: frame, stream timestamp, wall time, status, T_AB, confidence, support, the
supporting pairs, landmarks and submaps of B so far, pairs searched so far and in this update, and the
latency from the frame's arrival to the event.

**Online against offline.** After ``finish()`` (every track solved, the live ones too), the map, the
search and the answer are those of ``vista map`` and ``vista localize`` on the same frames, bit for bit:
the tracker is causal and steps the same code; a track's solution depends on it alone; the noise model,
the tilt (hence Ω), the submaps and the answer are computed on the whole final map as offline; a cached
pair was computed from the same points and clipper section, and the engine is deterministic. Two
conditions: ``clipper.warm_start`` off (a warm start depends on the history; it is an inspector
option) and the same parameters for both. Only timings differ. Before ``finish()`` the map is the
offline map of the ended tracks only: a track still alive is not in it, and the noise model's σ_seq
is that of the ended tracks, so a landmark near the gate may come and go.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.data.sequence import Camera
from vista_core.errors import VistaError
from vista_core.frontend import tracks as tracks_mod
from vista_core.frontend.tracker import FrameDetector, Tracker
from vista_core.localization.answer import STATUSES, Localization, agreement, localize
from vista_core.mapping import landmark_map
from vista_core.mapping.runs import Run, landmarks_of
from vista_core.mapping.triangulation import ImageTiming, Solved, calibrate, solve_tracks
from vista_core.matching.rematch import Rematcher
from vista_core.matching.submaps import Submaps
from vista_core.matching.search import Executor, SearchResult
from vista_core.params import ParameterError, VistaParams

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1| of a pose accepted as a rotation
MAX_COORDINATE_M = 1e6


class FrameError(VistaError):
    """A frame of the stream cannot be used (size, pixels, pose, timestamp); the message names it."""


@dataclass(frozen=True)
class Event:
    """What one update decided (JSON-serialisable by ``to_json``)."""

    frame: int                  # the frame after which it was decided
    timestamp: float            # that frame's stream time (s)
    wall_time: float            # when it was decided (s since the epoch)
    status: str                 # localized, ambiguous, not_localized
    T_ab: list | None           # B's odometry frame into A's, 4 x 4, when localized
    confidence: float
    support: float
    supporting_pairs: list      # [i, j] submap pairs
    landmarks_b: int            # landmarks in map B so far
    submaps_b: int
    pairs_searched: int         # submap pairs run so far (cached ones not counted again)
    pairs_run: int              # pairs run in this update
    pairs_cached: int           # pairs of this update taken from the cache
    latency_s: float            # from the frame's arrival (push) to this event
    final: bool = False         # made by finish(): every track solved
    awaiting_confirmation: bool = False  # the rule localised, but not yet in online.confirm_updates updates in a row

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class OnlineResult:
    """The end of a stream: the final map B and its tracks, the search, the answer and every event."""

    tracks: tracks_mod.Tracks
    map: landmark_map.LandmarkMap
    stats: dict                     # run.json's counts of the map (``landmarks_of``)
    search: SearchResult | None     # None while B had no submap
    localization: Localization
    events: list[Event] = field(default_factory=list)
    timing: dict = field(default_factory=dict)


def first_localized(events: list[Event]) -> Event | None:
    """The first event whose status is ``localized`` (the first fix), or None."""
    return next((e for e in events if e.status == "localized"), None)


def status_timeline(events: list[Event], frames: int) -> np.ndarray:
    """(frames,) per frame the status in force after it (index into ``answer.STATUSES``; -1 before the first
    event)."""
    out = np.full(frames, -1, np.int8)
    for e in events:
        if e.frame < frames:
            out[e.frame:] = STATUSES.index(e.status)
    return out


def confirmed(answers: list[Localization], mu_b: np.ndarray, n: int, prm) -> bool:
    """Whether the latest of ``answers`` (one per update, oldest first) may be reported: it is not localized,
    or the last ``n`` answers are all localized with transforms that agree (``answer.agreement`` about
    the centroid of map B's landmarks ``mu_b``, under the localization section ``prm``)."""
    recent = answers[-n:]
    if not recent or recent[-1].status != "localized" or n == 1:
        return True
    if len(recent) < n or any(a.status != "localized" for a in recent):
        return False
    return bool(agreement(np.stack([a.T_ab for a in recent]), mu_b.mean(axis=0), prm).all())


def _not_localized() -> Localization:
    empty = np.zeros((0, 2), np.int64)
    return Localization("not_localized", None, 0.0, 0.0, 0.0, empty, empty, 0)


def check_frame(image: object, pose: object, timestamp: object, camera: Camera, previous_timestamp: float | None,
                name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The frame as the tracker takes it, or a FrameError naming it (``name``): an RGB uint8 image of the
    camera's size, a finite rigid 4 x 4 pose, a finite timestamp not before the previous one."""
    def fail(msg: str) -> FrameError:
        return FrameError(f"{name}: {msg}")

    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        what = f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise fail(f"the image must be an RGB uint8 array (H, W, 3), got a {what}")
    if image.shape[:2] != (camera.height, camera.width):
        raise fail(f"the image is {image.shape[1]}x{image.shape[0]}, the camera {camera.width}x{camera.height}")
    T = np.asarray(pose, float) if isinstance(pose, (np.ndarray, list, tuple)) else None
    if T is None or T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise fail("the pose must be a finite 4 x 4 matrix")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or abs(np.linalg.det(R) - 1) > ROTATION_TOLERANCE
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 0 or np.abs(T[:3, 3]).max() > MAX_COORDINATE_M):
        raise fail("the pose is not a rigid transform (rotation, translation within 1e6 m, last row 0 0 0 1)")
    if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float, np.floating, np.integer)) \
            or not np.isfinite(timestamp):
        raise fail(f"the timestamp must be a finite number, got {timestamp!r}")
    t = float(timestamp)
    if previous_timestamp is not None and t < previous_timestamp:
        raise fail(f"timestamp {t:g} s goes back in time (the previous frame's is {previous_timestamp:g} s)")
    return image, T, t


class OnlineLocalizer:
    """Localises map B, made from the frames pushed so far, in the reference run's map A (see module docstring)."""

    def __init__(self, reference: Run, params: VistaParams, camera: Camera, sequence_root: str | Path = ".",
                 workers: int = 0, executor: Executor | None = None, tracker: Tracker | None = None):
        """``camera``: the stream's intrinsics; ``sequence_root``: where its frames are (recorded in the map);
        ``workers``: threads of the pair search here, ``executor``: a cluster it runs on instead."""
        self.reference, self.params, self.camera = reference, params, camera
        self.sequence_root = Path(sequence_root)
        if params.mapping.image_timing == "estimate":
            raise ParameterError("mapping.image_timing: estimate fits the image timing to a whole sequence's "
                                 "tracks and cannot run online; use camera (give the readout as readout_s in "
                                 "camera.json)")
        if params.mapping.camera_mount == "estimate":
            raise ParameterError("mapping.camera_mount: estimate fits the camera's mount to a whole sequence's "
                                 "tracks and cannot run online; use pose")
        self.tracker = tracker if tracker is not None else Tracker(params)
        self.detect = FrameDetector(params.tracking)
        self._timing = ImageTiming(0.0, float(camera.readout_s))   # camera.json's, as the offline camera mode
        a = reference.map
        self._rematcher = Rematcher(a.mu, np.zeros((0, 3)), reference.camera_tilt_deg, 0.0, workers,
                                    (a.sizes, np.zeros(0)), executor, (a.sigma_max, None))
        self._sub_a = self._rematcher.submaps(params)[0]
        if len(self._sub_a) == 0:
            raise VistaError(f"{reference.root / 'map.vmap'}: map A has no submap with at least "
                             f"{params.submaps.min_landmarks} landmarks (w = {params.submaps.window_size} m)")
        self._poses: list[np.ndarray] = []
        self._stamps: list[float] = []
        self._cols: list[list[np.ndarray]] = [[], [], [], []]  # per frame: track ids, frame, centroids, areas
        self._labels: np.ndarray | None = None
        self._solved: list[Solved] = []
        self._solved_ids: list[np.ndarray] = []
        self._done_ids = np.zeros(0, np.int64)
        self._pairs_searched = 0
        self._answers: list[Localization] = []  # every update's answer under the offline rule
        self._last: tuple | None = None  # (tracks, map, stats, search, localization) of the last update
        self.events: list[Event] = []
        self.timing = {"tracking_s": 0.0, "triangulation_s": 0.0, "map_s": 0.0, "search_s": 0.0, "localize_s": 0.0,
                       "updates": 0}
        self._finished = False

    # ------------------------------------------------------------------ the stream
    @property
    def frames(self) -> int:
        return len(self._poses)

    @property
    def submaps_a(self) -> Submaps:
        """The reference map A's submaps, searched against B's."""
        return self._sub_a

    @property
    def labels(self) -> np.ndarray | None:
        """The last frame's track label image (pixel = track id)."""
        return self._labels

    @property
    def last(self) -> tuple | None:
        """(tracks, map B, its counts, search, answer) of the last update; None before the first."""
        return self._last

    def push(self, image: np.ndarray, pose: np.ndarray, timestamp: float, name: str | None = None) -> list[Event]:
        """Take the next frame (RGB uint8, camera-to-odometry pose, stream time in s); the events it caused.
        A bad frame is a FrameError naming it (``name``, else its index) and changes nothing."""
        arrived = time.time()
        if self._finished:
            raise VistaError("the stream is finished: no frame can be pushed after finish()")
        k = self.frames
        image, T, t = check_frame(image, pose, timestamp, self.camera, self._stamps[-1] if self._stamps else None,
                                  name or f"frame {k}")
        t0 = time.perf_counter()
        labels = self.tracker.step(image, T, self.camera.K)
        self.timing["tracking_s"] += time.perf_counter() - t0
        self._poses.append(T)
        self._stamps.append(t)
        self._labels = labels
        ids, c, area = self.detect(labels, image)
        for col, v in zip(self._cols, (ids, np.full(len(ids), k), c, area)):
            col.append(v)
        group_end = (k + 1) % self.params.tracking.group_size == 0
        if group_end or (k + 1) % self.params.online.update_every == 0:
            event = self._update(alive=np.zeros(0, np.int64) if group_end else np.unique(labels[labels > 0]),
                                 arrived=arrived, final=False)
            if event is not None:
                return [event]
        return []

    def finish(self) -> OnlineResult:
        """The end of the stream: every track solved, the last update; the final map, search and answer."""
        if not self._finished:
            self._finished = True
            if self.frames:
                self._update(alive=np.zeros(0, np.int64), arrived=time.time(), final=True, force=True)
        if self._last is None:
            raise VistaError("the stream ended before its first frame: nothing to localise")
        tracks, lm, stats, found, loc = self._last
        return OnlineResult(tracks, lm, stats, found, loc, list(self.events), dict(self.timing))

    # ------------------------------------------------------------------ one update
    def _tracks_meta(self) -> dict:
        prm = self.params.tracking
        return {"tracker": "auto", "segmenter": prm.segmenter, "propagator": prm.propagator, "frames": self.frames,
                "width": self.camera.width, "height": self.camera.height, "prompt": prm.prompt}

    def _all_tracks(self) -> tracks_mod.Tracks:
        cols = self._cols
        return tracks_mod.from_detections(np.concatenate(cols[0]), np.concatenate(cols[1]),
                                          np.concatenate(cols[2]).reshape(-1, 2), np.concatenate(cols[3]), None,
                                          self._tracks_meta())

    def _solve_ended(self, tracks: tracks_mod.Tracks, alive: np.ndarray) -> int:
        """Solve the tracks that have ended and were not solved yet; returns how many."""
        todo = ~np.isin(tracks.track_id, alive) & ~np.isin(tracks.track_id, self._done_ids)
        if not todo.any():
            return 0
        t0 = time.perf_counter()
        part = tracks.select(todo)
        # in this process: a pool would start anew at every update and cost more than the few tracks it solves
        self._solved.append(solve_tracks(part, np.array(self._poses), self.camera, self.params.mapping, workers=1,
                                         timestamps=np.array(self._stamps), timing=self._timing))
        self._solved_ids.append(part.track_id.astype(np.int64))
        self._done_ids = np.concatenate(self._solved_ids)
        self.timing["triangulation_s"] += time.perf_counter() - t0
        return int(todo.sum())

    def _update(self, alive: np.ndarray, arrived: float, final: bool, force: bool = False) -> Event | None:
        tracks = self._all_tracks()
        new = self._solve_ended(tracks, alive)
        if not new and not force:
            return None
        t0 = time.perf_counter()
        solved = Solved.concat(self._solved, np.argsort(self._done_ids, kind="stable"))
        ended = tracks.select(np.isin(tracks.track_id, self._done_ids))  # in track order, as ``solved`` now
        tri = calibrate(solved, self.params.mapping, self._timing)
        lm, stats = landmarks_of(ended, tri, np.array(self._poses), self.camera, self.sequence_root)
        lm = landmark_map.from_bytes(landmark_map.to_bytes(lm))  # as map.vmap holds it (float32)
        self.timing["map_s"] += time.perf_counter() - t0
        found, ran, cached = None, 0, 0
        if len(lm):
            t0 = time.perf_counter()
            self._rematcher.set_map_b(lm.mu, float(lm.meta["camera_tilt_deg"]), lm.track.astype(np.int64), lm.sizes,
                                      lm.sigma_max)
            if len(self._rematcher.submaps(self.params)[1]):
                found = self._rematcher.search(self.params)
                cached = int(found.info["pairs_from_cache"])
                ran = len(found.pairs) - cached - int(found.pairs.filtered.sum())
            self.timing["search_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        loc = localize(found, self.reference.map.mu, lm.mu, self.reference.map.cov, lm.cov, self.params) \
            if found is not None else _not_localized()
        self.timing["localize_s"] += time.perf_counter() - t0
        self._answers.append(loc)
        unconfirmed = not final and not confirmed(self._answers, lm.mu, self.params.online.confirm_updates,
                                                  self.params.localization)
        if unconfirmed:  # not reported yet: the answer must hold over the next update(s) first
            loc = replace(loc, status="not_localized", T_ab=None, candidate_T_ab=loc.T_ab)
        self.timing["updates"] += 1
        self._pairs_searched += ran
        self._last = (ended, lm, stats, found, loc)
        k = self.frames - 1
        event = Event(k, self._stamps[k], time.time(), loc.status,
                      None if loc.T_ab is None else [[float(x) for x in row] for row in loc.T_ab],
                      float(loc.confidence), float(loc.support), loc.supporting_pairs.astype(int).tolist(), len(lm),
                      0 if found is None else len(found.submaps_b), self._pairs_searched, ran, cached,
                      time.time() - arrived, final, unconfirmed)
        self.events.append(event)
        return event

    def close(self) -> None:
        self._rematcher.close()


def solved_at_events(tracks: tracks_mod.Tracks, events: list[Event], group_size: int,
                     labels_at: Callable[[int], np.ndarray | None]) -> list[np.ndarray]:
    """Per event, the ids of the tracks the stream had solved by then, from the finished stream's tracks:
    ``OnlineLocalizer``'s rule replayed. At an update after frame k, every track seen by then is solved
    unless it is still alive, in frame k's label image (``labels_at(k)``; None: those with a detection in
    frame k); at the end of a group (k + 1 a multiple of g) and at the final event, all of them."""
    lengths = tracks.lengths
    seen = lengths > 0
    first = np.full(len(tracks.track_id), np.iinfo(np.int64).max, np.int64)
    if seen.any():
        first[seen] = np.minimum.reduceat(tracks.frame, tracks.offsets[:-1][seen])
    ids = tracks.track_id.astype(np.int64)
    solved = np.zeros(len(ids), bool)
    out = []
    for e in events:
        k = e.frame
        todo = np.ones(len(ids), bool) if e.final else first <= k
        if not e.final and (k + 1) % group_size != 0:
            labels = labels_at(k)
            if labels is not None:
                alive = np.unique(labels[labels > 0]).astype(np.int64)
            else:
                alive = np.unique(tracks.track_id[np.repeat(np.arange(len(ids)), lengths)[tracks.frame == k]])
            todo &= ~np.isin(ids, alive)
        solved |= todo
        out.append(ids[solved])
    return out
