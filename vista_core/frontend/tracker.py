"""The auto-segmentation tracker (paper §III-A), with the segmenter and propagator the parameters name.

Frames are processed in groups of g. The first frame of a group is segmented and its
masks become the tracks carried through the group; whenever tracked masks cover less than
θ_a of the image, the frame is segmented again and only new masks lying mostly on
unsegmented area are added; existing tracks are never reassigned. Duplicates across
groups are left to the correspondence search, as in the paper. The backends are chosen by
name (``vista_core.frontend.backends``); by default the embedded, weight-free ``classical``
segmenter and ``flow`` propagator. Given the camera poses, frames far apart (sparse stills,
``tracking.stills``) are bridged by a ground-plane warp from the relative pose before the flow
propagator carries the masks the rest of the way (``vista_core.frontend.stills``).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from vista_core.frontend.anchors import Anchors
from vista_core.frontend.backends import Propagator, Segmenter, make_propagator, make_segmenter
from vista_core.frontend import stills
from vista_core.frontend.flow import FlowPropagator
from vista_core.frontend.frames import Frame, Segmentation
from vista_core.frontend.tracks import Tracks, from_detections, mask_centroids
from vista_core.errors import VistaError
from vista_core.params import TrackingParams, VistaParams
from vista_core.runtime.progress import wrap

MAX_TRACKS = 65535  # track label images are 16-bit


class TrackingError(VistaError):
    """The tracker cannot go on with these settings; the message says which."""


class Tracker:
    """Runs the paper's procedure over a sequence; yields per-frame track label images."""

    def __init__(self, params: VistaParams, segmenter: Segmenter | None = None, propagator: Propagator | None = None):
        self.params = params
        self.prm = params.tracking
        self.segmenter = segmenter if segmenter is not None else make_segmenter(params)
        self.propagator = propagator if propagator is not None else make_propagator(params)
        self.timing = {"segmentation_s": 0.0, "propagation_s": 0.0, "frames": 0, "pose_warped_frames": 0}
        # segmentations run, the masks (segments) they gave, tracks begun, and under ``segmenter`` the sums
        # of the segmenter's own ``last_stats`` counts (the SAM segmenter's mask filters), maxima for ``max_*``
        self.counts: dict = {"segmentations": 0, "segments": 0, "tracks_started": 0, "segmenter": {}}
        self._stills = None
        self._plane_depth_ratio: float | None = None
        self.reset()

    def _segment(self, frame: Frame) -> Segmentation:
        t0 = time.perf_counter()
        s = self.segmenter.segment(frame)
        self.timing["segmentation_s"] += time.perf_counter() - t0
        self.counts["segmentations"] += 1
        self.counts["segments"] += s.count
        own = getattr(self.segmenter, "last_stats", None) or {}
        self.counts["segmenter"] = {**self.counts["segmenter"], **_accumulate(self.counts["segmenter"], own)}
        return s

    def _far_apart(self, K: np.ndarray, T_prev: np.ndarray, T_next: np.ndarray, prev: Frame, frame: Frame):
        """The plane warp between two frames if they count as far apart (``tracking.stills``), else None."""
        prm = self.prm
        if prm.stills == "never":
            return None
        baseline = float(np.linalg.norm(T_next[:3, 3] - T_prev[:3, 3]))
        if prm.stills == "auto" and self._plane_depth_ratio is not None:
            # the plane depth of an earlier pair decides most frames of a video without a search
            H = stills.plane_homography(K, T_prev, T_next, self._plane_depth_ratio * max(baseline, 1e-6), frame.shape)
            if H is not None and stills.image_motion(H, frame.shape) < 0.5 * prm.stills_min_motion:
                return None
        warp = stills.fit_plane_warp(K, T_prev, T_next, prev.gray, frame.gray)
        if warp is None:
            return None
        self._plane_depth_ratio = warp.depth / max(baseline, 1e-6)
        return warp if (prm.stills == "always" or warp.motion_px > prm.stills_min_motion) else None

    def _step_warped(self, prev: Frame, frame: Frame, labels: np.ndarray, H: np.ndarray) -> np.ndarray:
        if isinstance(self.propagator, FlowPropagator):
            return self.propagator.step_warped(frame, labels, H)
        if self._stills is None:
            self._stills = FlowPropagator.from_params(self.params)
        self._stills.start(prev, labels)
        out = _drop_collapsed(self._stills.step_warped(frame, labels, H), self.prm.min_track_area)
        self.propagator.add(frame, out)
        return out

    def reset(self) -> None:
        """Start a new stream: the next frame is frame 0, track ids start at 1."""
        self._k = 0
        self._next_id = 1
        self._labels: np.ndarray | None = None
        self._prev: Frame | None = None
        self._prev_pose: np.ndarray | None = None

    @property
    def frames_seen(self) -> int:
        """Frames of the current stream so far."""
        return self._k

    def step(self, rgb: np.ndarray, pose: np.ndarray | None = None, K: np.ndarray | None = None) -> np.ndarray:
        """The next frame of the stream (``reset`` first): its track label image. ``pose`` (camera-to-odometry)
        and ``K``, when given, let a frame far from the previous one be bridged by the pose warp."""
        prm = self.prm
        k, labels, prev = self._k, self._labels, self._prev
        frame = Frame(rgb)
        if k % prm.group_size == 0 or labels is None:
            s = self._segment(frame)
            labels = np.where(s.labels > 0, s.labels + self._next_id - 1, 0).astype(np.int32)
            self._next_id += s.count
            self.propagator.start(frame, labels)
        else:
            t0 = time.perf_counter()
            warp = self._far_apart(K, self._prev_pose, pose, prev, frame) \
                if pose is not None and self._prev_pose is not None and K is not None and prev is not None else None
            if warp is not None:
                labels = self._step_warped(prev, frame, labels, warp.H)
                self.timing["pose_warped_frames"] += 1
            else:
                labels = self.propagator.step(frame, labels)
            labels = _drop_collapsed(labels, prm.min_track_area)
            self.timing["propagation_s"] += time.perf_counter() - t0
            if (labels > 0).mean() < prm.area_threshold:
                s = self._segment(frame)
                labels, added = _add_new(labels, s, self._next_id, prm.new_mask_max_overlap)
                if added > self._next_id:
                    t0 = time.perf_counter()
                    self.propagator.add(frame, labels)
                    self.timing["propagation_s"] += time.perf_counter() - t0
                self._next_id = added
        self.counts["tracks_started"] = self._next_id - 1
        if self._next_id > MAX_TRACKS:
            raise TrackingError(f"more than {MAX_TRACKS} tracks: use a larger group size")
        self.timing["frames"] += 1
        self._k, self._labels, self._prev, self._prev_pose = k + 1, labels, frame, pose
        return labels

    def run(self, frames, poses: np.ndarray | None = None, K: np.ndarray | None = None):
        """``frames``: an iterable of RGB images; ``poses`` (camera-to-odometry) and ``K``, when given, let frames far
        apart be bridged by the pose warp. Yields (index, track label image) per frame (``step`` on a new stream)."""
        self.reset()
        for k, rgb in enumerate(frames):
            yield k, self.step(rgb, None if poses is None else poses[k], K)


class FrameDetector:
    """A label image's detections, frame after frame: (track ids, detection points (K, 2), areas) of the masks
    of at least ``tracking.min_track_area`` px that do not touch the border. The point is the mask's centroid,
    or with ``tracking.detection_point: anchored`` its track's anchored point (``anchors``), which needs each
    frame's grey image. Counts the masks it drops (``masks_at_border``, ``masks_below_min_track_area``)."""

    def __init__(self, prm: TrackingParams):
        self.min_area = prm.min_track_area
        self.anchors = Anchors() if prm.detection_point == "anchored" else None
        self.counts = {"masks_at_border": 0, "masks_below_min_track_area": 0}

    def __call__(self, labels: np.ndarray, rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ids, c, area, edge = mask_centroids(labels)
        keep = ~edge & (area >= self.min_area)
        if self.anchors is not None:
            if rgb is None:
                raise ValueError("anchored detections need each frame's image")
            c = self.anchors.update(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), labels, ids, c)
        self.counts["masks_at_border"] += int(edge.sum())
        self.counts["masks_below_min_track_area"] += int((~edge & ~keep).sum())
        return ids[keep], c[keep], area[keep]


def _accumulate(total: dict, stats: dict) -> dict:
    """``total``'s entries updated with one call's ``stats``: counts summed, ``max_*`` entries maximised."""
    out = {}
    for key, v in stats.items():
        if isinstance(v, bool) or not (v is None or isinstance(v, (int, float))):
            continue
        old = total.get(key)
        if key.startswith("max_"):
            out[key] = v if old is None else old if v is None else max(old, v)
        elif v is not None:
            out[key] = (old or 0) + v
    return out


def _drop_collapsed(labels: np.ndarray, min_area: int) -> np.ndarray:
    area = np.bincount(labels.ravel())
    small = area < min_area
    small[0] = False
    return np.where(small[labels], 0, labels) if small.any() else labels


def _add_new(labels: np.ndarray, s: Segmentation, next_id: int, max_overlap: float):
    """Add the segmentation's masks that lie mostly on unsegmented area (the spatial filter)."""
    if s.count == 0:
        return labels, next_id
    tracked = labels > 0
    overlap = np.bincount(s.labels[tracked], minlength=s.count + 1)
    frac = overlap / np.maximum(s.areas, 1)
    new = np.flatnonzero(frac <= max_overlap)
    new = new[new > 0]
    lut = np.zeros(s.count + 1, np.int32)
    lut[new] = np.arange(next_id, next_id + len(new))
    add = lut[s.labels]
    out = np.where(tracked, labels, add)
    return out, next_id + len(new)


def track_sequence(sequence, params: VistaParams, masks_dir=None,
                   progress: bool = False) -> tuple[Tracks, dict, dict]:
    """Track a sequence with the backends ``params`` names; optionally write per-frame label PNGs.

    Returns the tracks, the timings and the counts (the tracker's, see ``Tracker.counts``; the
    propagator's own ``counts`` when it keeps them, as the SAM 2 propagator does; and the per-frame
    masks dropped from the tracks: touching the image border, below ``min_track_area``)."""
    t0 = time.perf_counter()
    prm = params.tracking
    tracker = Tracker(params)
    detect = FrameDetector(prm)
    frames = range(len(sequence))
    if progress:
        frames = wrap(frames, len(sequence), f"tracking {sequence.root.name}", "frame")
    cols: list[list[np.ndarray]] = [[], [], [], []]
    for k in frames:
        rgb = sequence.image(k)
        labels = tracker.step(rgb, sequence.poses[k], sequence.camera.K)
        ids, c, area = detect(labels, rgb)
        cols[0].append(ids)
        cols[1].append(np.full(len(ids), k))
        cols[2].append(c)
        cols[3].append(area)
        if masks_dir is not None:
            cv2.imwrite(str(masks_dir / f"{k:06d}.png"), labels.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    meta = {"tracker": "auto", "segmenter": prm.segmenter, "propagator": prm.propagator, "frames": len(sequence), "width": sequence.camera.width,
            "height": sequence.camera.height, "prompt": prm.prompt,
            "detection_point": prm.detection_point}
    tracks = from_detections(np.concatenate(cols[0]), np.concatenate(cols[1]), np.concatenate(cols[2]).reshape(-1, 2),
                             np.concatenate(cols[3]), None, meta)
    timing = dict(tracker.timing)
    timing["total_s"] = time.perf_counter() - t0
    counts = {**tracker.counts, "propagator": dict(getattr(tracker.propagator, "counts", None) or {}),
              "detections": len(tracks.frame), **detect.counts}
    return tracks, timing, counts
