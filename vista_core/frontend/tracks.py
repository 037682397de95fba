"""Object tracks: per track its 2D detections (mask centroids, the paper's D) and frames (F).

File format ``tracks.npz`` (numpy, loaded without pickle)::

    track_id  (T,)   int32   track ids, ascending
    offsets   (T+1,) int64   detections of track t are rows offsets[t]:offsets[t+1]
    frame     (D,)   int32   frame index of each detection, ascending within a track
    uv        (D, 2) float32 mask centroid (px, OpenCV convention, pixel centres at integers)
    area      (D,)   int32   mask area (px)
    source_id (T,)   int32   ground-truth object id behind the track (0 = unknown)
    meta      ()     str     JSON: tracker, frame count, image size
"""

from __future__ import annotations

import functools
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vista_core.errors import VistaError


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
    from vista_core.io_utils import atomic_write_bytes
    buf = io.BytesIO()
    np.savez_compressed(buf, track_id=tracks.track_id, offsets=tracks.offsets, frame=tracks.frame, uv=tracks.uv,
                        area=tracks.area, source_id=tracks.source_id, meta=np.array(json.dumps(tracks.meta)))
    atomic_write_bytes(path, buf.getvalue())


def load(path: str | os.PathLike) -> Tracks:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in ("track_id", "offsets", "frame", "uv", "area", "source_id", "meta")}
    except FileNotFoundError:
        raise TrackFormatError(f"{path}: file is missing") from None
    except KeyError as exc:
        raise TrackFormatError(f"{path}: missing array {exc}") from None
    except Exception as exc:  # zip and npy parsers raise many kinds
        raise TrackFormatError(f"{path}: not a readable tracks file ({exc})") from None
    t, off = data["track_id"], data["offsets"]
    d = len(data["frame"])
    if off.shape != (len(t) + 1,) or off[0] != 0 or off[-1] != d or np.any(np.diff(off) < 0):
        raise TrackFormatError(f"{path}: offsets do not match the detections")
    if data["uv"].shape != (d, 2) or data["area"].shape != (d,) or data["source_id"].shape != t.shape:
        raise TrackFormatError(f"{path}: array shapes disagree")
    if not np.all(np.isfinite(data["uv"])):
        raise TrackFormatError(f"{path}: non-finite detections")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError:
        raise TrackFormatError(f"{path}: meta is not JSON") from None
    return Tracks(t, off, data["frame"], data["uv"], data["area"], data["source_id"], meta)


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
        from vista_core.dataset import DatasetError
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
