"""Object tracks: per track its 2D detections (mask centroids, the paper's D) and frames (F).

File format ``tracks.npz`` (numpy, loaded without pickle)::

    track_id  (T,)   int32   track ids, ascending
    offsets   (T+1,) int64   detections of track t are rows offsets[t]:offsets[t+1]
    frame     (D,)   int32   frame index of each detection, ascending within a track
    uv        (D, 2) float32 mask centroid (px, OpenCV convention, pixel centres at integers)
    area      (D,)   int32   mask area (px)
    source_id (T,)   int32   ground-truth object id behind the track (0 = unknown)
    meta      ()     str     JSON: tracker, frame count, image size

Loading (``load``) reads it with ``vista_core.data.npz.read_npz`` (exactly these members, dtypes
of the right kind, bounded sizes) and refuses, with a ``TrackFormatError`` naming the file,
anything inconsistent: offsets that do not start at 0, end at D and grow by at least one
per track; track ids that are not >= 1 and strictly ascending; frames that are negative,
not strictly ascending within a track, or not below the frame count (meta's ``frames``
or the run's); non-finite centroids or, when meta gives the image size, centroids more
than a pixel outside the image; areas < 1; negative source ids; meta that is not a JSON
object with ``frames``, ``width``, ``height`` positive integers when present.
"""

from __future__ import annotations

import functools
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.errors import VistaError
from vista_core.data.files import atomic_write_bytes, parse_json, short
from vista_core.data.npz import Member, read_npz
from vista_core.data.sequence import DatasetError

# tracks of a few hundred thousand detections take a few MiB; 256 MiB is far beyond any sequence
MAX_FILE_BYTES = 256 << 20
MAX_ARRAY_BYTES = 256 << 20
MEMBERS = {"track_id": Member("iu", 1), "offsets": Member("iu", 1), "frame": Member("iu", 1),
           "uv": Member("f", 2, (2,)), "area": Member("iu", 1), "source_id": Member("iu", 1),
           "meta": Member("U", 0)}


class TrackFormatError(VistaError):
    """A tracks file is damaged or inconsistent; the message names the file."""


@dataclass(frozen=True)
class Tracks:
    track_id: np.ndarray
    offsets: np.ndarray
    frame: np.ndarray
    uv: np.ndarray
    area: np.ndarray
    source_id: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.track_id)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def detections(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(frames, uv) of the track at position t."""
        s = slice(self.offsets[t], self.offsets[t + 1])
        return self.frame[s], self.uv[s]

    def select(self, keep: np.ndarray) -> "Tracks":
        """A new Tracks holding only the tracks where ``keep`` is true."""
        keep = np.asarray(keep, bool)
        lengths = self.lengths[keep]
        rows = np.concatenate([np.arange(self.offsets[t], self.offsets[t + 1]) for t in np.flatnonzero(keep)]) \
            if keep.any() else np.zeros(0, np.int64)
        return Tracks(self.track_id[keep], np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                      self.frame[rows], self.uv[rows], self.area[rows], self.source_id[keep], dict(self.meta))


def from_detections(track: np.ndarray, frame: np.ndarray, uv: np.ndarray, area: np.ndarray,
                    source_of_track: dict[int, int] | None = None, meta: dict | None = None) -> Tracks:
    """Tracks from flat detection lists (any order)."""
    track = np.asarray(track, np.int64)
    order = np.lexsort((frame, track))
    track, frame, uv, area = track[order], np.asarray(frame)[order], np.asarray(uv)[order], np.asarray(area)[order]
    ids, starts = np.unique(track, return_index=True)
    offsets = np.concatenate([starts, [len(track)]]).astype(np.int64)
    src = np.array([(source_of_track or {}).get(int(t), 0) for t in ids], np.int32)
    return Tracks(ids.astype(np.int32), offsets, frame.astype(np.int32), uv.astype(np.float32),
                  area.astype(np.int32), src, meta or {})


def save(tracks: Tracks, path: str | os.PathLike) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, track_id=tracks.track_id, offsets=tracks.offsets, frame=tracks.frame, uv=tracks.uv,
                        area=tracks.area, source_id=tracks.source_id, meta=np.array(json.dumps(tracks.meta)))
    atomic_write_bytes(path, buf.getvalue())


def _check_meta(meta: object, fail: Callable[[str], TrackFormatError]) -> dict:
    """meta, if it is a JSON object with sensible counts (see the module docstring)."""
    if not isinstance(meta, dict):
        raise fail("meta is not a JSON object")
    for key in ("frames", "width", "height"):
        v = meta.get(key, 1)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise fail(f"meta {key} must be a positive integer, got {short(repr(v), 40)}")
    return meta


def _check_arrays(data: dict[str, np.ndarray], n_frames: int | None, meta: dict,
                  fail: Callable[[str], TrackFormatError]) -> None:
    """Raise ``fail(message)`` unless the arrays are consistent (see the module docstring)."""
    t, off, frame = data["track_id"], data["offsets"], data["frame"]
    d = len(frame)
    if len(off) != len(t) + 1 or off[0] != 0 or off[-1] != d:
        raise fail(f"offsets do not match the detections ({len(off)} offsets for {len(t)} tracks, "
                   f"{d} detections)")
    if np.any(off[1:] <= off[:-1]):
        raise fail("offsets do not grow by at least one detection per track")
    if len(data["uv"]) != d or len(data["area"]) != d or len(data["source_id"]) != len(t):
        raise fail("array lengths disagree")
    if np.any(t < 1) or np.any(t[1:] <= t[:-1]):
        raise fail("track ids are not >= 1 and strictly ascending")
    if np.any(t > np.iinfo(np.int32).max) or np.any(data["source_id"] > np.iinfo(np.int32).max):
        raise fail("track or source ids beyond int32")
    if np.any(data["source_id"] < 0):
        raise fail("negative source ids")
    if d and (frame.min() < 0 or frame.max() > np.iinfo(np.int32).max):
        raise fail(f"frame index {int(frame.min() if frame.min() < 0 else frame.max())} is out of range")
    frames = meta.get("frames")
    if n_frames is not None and frames is not None and frames != n_frames:
        raise fail(f"meta says {frames} frames, the run {n_frames}")
    limit = n_frames if n_frames is not None else frames
    if limit is not None and d and frame.max() >= limit:
        raise fail(f"frame index {int(frame.max())} is beyond the sequence's {limit} frames")
    # within a track frames strictly ascend; across a track boundary they may fall
    start = np.zeros(d, bool)
    start[off[:-1].astype(np.int64)] = True
    if np.any((np.diff(frame.astype(np.int64)) <= 0) & ~start[1:]):
        raise fail("frames are not strictly ascending within a track")
    uv = data["uv"]
    if not np.all(np.isfinite(uv)):
        raise fail("non-finite detections")
    if "width" in meta and "height" in meta and d:
        # centroids of pixel masks lie in [0, size - 1]; a pixel of slack for other conventions
        outside = (uv.min(0) < -1) | (uv.max(0) > np.array([meta["width"], meta["height"]]))
        if np.any(outside):
            raise fail(f"detections outside the {meta['width']}x{meta['height']} image")
    if np.any(data["area"] < 1):
        raise fail("mask areas below 1 pixel")


def load(path: str | os.PathLike, n_frames: int | None = None) -> Tracks:
    """The tracks file at ``path`` of a sequence of ``n_frames`` frames (if known), after the checks
    of the module docstring; anything else is a TrackFormatError naming the file."""
    path = Path(path)

    def fail(msg: str) -> TrackFormatError:
        return TrackFormatError(f"{path}: {msg}")

    data = read_npz(path, MEMBERS, fail, MAX_FILE_BYTES, MAX_ARRAY_BYTES)
    meta = _check_meta(parse_json(str(data["meta"]), lambda msg: fail(f"meta: {msg}")), fail)
    _check_arrays(data, n_frames, meta, fail)
    return Tracks(data["track_id"], data["offsets"], data["frame"], data["uv"], data["area"], data["source_id"], meta)


# ----------------------------------------------------------------------------- groundtruth tracker

@functools.lru_cache(maxsize=4)
def _pixel_coordinates(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.divmod(np.arange(h * w), w)
    ys.setflags(write=False)
    xs.setflags(write=False)
    return ys, xs


def mask_centroids(mask: np.ndarray, border: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per object id in a label image: (ids, centroids (K, 2), areas, touches_border)."""
    h, w = mask.shape
    flat = mask.ravel().astype(np.int64)
    n = int(flat.max()) + 1 if flat.size else 1
    count = np.bincount(flat, minlength=n)
    ys, xs = _pixel_coordinates(h, w)
    sx = np.bincount(flat, weights=xs, minlength=n)
    sy = np.bincount(flat, weights=ys, minlength=n)
    edge = np.zeros(n, bool)
    if border > 0:
        edge_ids = np.concatenate([mask[:border].ravel(), mask[-border:].ravel(), mask[:, :border].ravel(), mask[:, -border:].ravel()])
        edge[np.unique(edge_ids)] = True
    ids = np.flatnonzero(count)
    ids = ids[ids != 0]
    c = np.stack([sx[ids] / count[ids], sy[ids] / count[ids]], 1)
    return ids, c, count[ids], edge[ids]


def groundtruth_tracks(sequence, min_area: int = 30, progress: bool = False) -> Tracks:
    """One track per ground-truth object, from masks/: each detection is the mask centroid.

    Masks cut by the image border are skipped (their centroids are biased), as are masks
    smaller than ``min_area`` pixels.
    """
    if sequence.mask_paths is None:
        raise DatasetError(sequence.root / "masks", "the groundtruth tracker needs masks/ (none in this sequence)")
    frames = range(len(sequence))
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc="groundtruth tracks", unit="frame", leave=False)
    cols: list[list[np.ndarray]] = [[], [], [], []]
    for f in frames:
        ids, c, area, edge = mask_centroids(sequence.mask(f))
        keep = (~edge) & (area >= min_area)
        cols[0].append(ids[keep])
        cols[1].append(np.full(int(keep.sum()), f))
        cols[2].append(c[keep])
        cols[3].append(area[keep])
    track = np.concatenate(cols[0]) if cols[0] else np.zeros(0, np.int64)
    meta = {"tracker": "groundtruth", "frames": len(sequence),
            "width": sequence.camera.width, "height": sequence.camera.height}
    return from_detections(track, np.concatenate(cols[1]), np.concatenate(cols[2]).reshape(-1, 2),
                           np.concatenate(cols[3]), {int(t): int(t) for t in np.unique(track)}, meta)
