"""The mapping stage: a sequence in, a run folder out (tracks, triangulated map, exports).

::

    RUN/
      run.json             what was made from what: sequence, tracker, parameters, counts, timings;
                           ``status``: ok, or empty (no landmark; written only with ``allow_empty``, the
                           reason in ``empty_reason``); ``triangulation``: tracks kept and dropped by
                           reason, the noise model's σ_seq and the kept tracks' σ and parallax (p10,
                           median, p90); ``tracking_counts``: segmentations, masks, tracks begun, the
                           segmenter's mask filters, detections and masks left out of the tracks
      tracks.npz           the tracks (see vista_core.frontend.tracks)
      map.vmap             the landmark map (see vista_core.mapping.landmark_map)
      map.ply              landmark positions, for other tools
      map_ellipsoids.glb   2-sigma covariance ellipsoids
      masks/               auto tracker only: per frame a 16-bit PNG, pixel = track id, 0 = none

``load_run`` refuses (``RunError`` naming the file) a run.json that is not a JSON object
with ``sequence`` a non-empty string, ``camera_tilt_deg`` a finite number in [0, 180],
``frames`` a positive integer, ``tracker`` a string, ``status`` ok or empty, ``map_bytes`` an
integer >= 0 (each when present) and ``params`` a table ``vista_core.params.from_dict`` accepts; and a map (see
``landmark_map``) with a landmark seen after the run's last frame. ``Run.tracks`` checks
the tracks against the run's frame count, ``Run.sequence`` that the sequence still has it.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.mapping import landmark_map
from vista_core.frontend import tracks as tracks_mod
from vista_core.data.sequence import Camera, DatasetError, Sequence, load_sequence
from vista_core.data.files import atomic_directory, atomic_write_text, path_state, read_bytes, read_json, short
from vista_core.params import VistaParams, check_recorded, to_dict
from vista_core.mapping.sizes import object_sizes
from vista_core.mapping.triangulation import OK, TriangulationResult, triangulate_tracks
from vista_core.errors import VistaError
from vista_core.frontend.tracker import track_sequence

# auto: the auto-segmentation tracker with the backends tracking.segmenter / .propagator name;
# groundtruth: one track per object of the sequence's masks/
TRACKERS = ("auto", "groundtruth")
# run.json's status: ok, a map with landmarks; empty, written with --allow-empty although nothing triangulated
STATUSES = ("ok", "empty")
# run.json holds counts, timings and parameters: a few KiB
MAX_JSON_BYTES = 4 << 20
# a 16-bit label PNG of a 4K frame is well below this
MAX_LABEL_BYTES = 64 << 20


class RunError(VistaError):
    """A run folder is missing pieces or cannot be used; the message names the file."""


@dataclass(frozen=True)
class Run:
    root: Path
    info: dict
    map: landmark_map.LandmarkMap

    @property
    def camera_tilt_deg(self) -> float:
        """Median camera tilt off nadir (deg); the submap stage picks Ω by it."""
        return float(self.info.get("camera_tilt_deg", self.map.meta.get("camera_tilt_deg", 0.0)))

    @property
    def frames(self) -> int | None:
        """Frames of the sequence the run was made from, when run.json says."""
        return self.info.get("frames")

    @property
    def sequence_path(self) -> Path:
        """Where run.json says the sequence is (a relative path is taken from the run folder)."""
        path = Path(self.info["sequence"])
        return path if path.is_absolute() else (self.root / path).resolve()

    def sequence(self) -> Sequence:
        """The sequence the run was made from; a DatasetError if it is gone or no longer has the run's frames."""
        seq = load_sequence(self.sequence_path)
        if self.frames is not None and len(seq) != self.frames:
            raise DatasetError(seq.root, f"has {len(seq)} frames; the run {self.root} was made from {self.frames}")
        return seq

    def tracks(self) -> tracks_mod.Tracks:
        return tracks_mod.load(self.root / "tracks.npz", self.frames)

    def labels(self, frame: int, sequence: Sequence | None = None) -> np.ndarray | None:
        """Frame ``frame``'s track label image (pixel = track id, 0 = none), or None if not kept.

        The auto-segmentation tracker writes them to masks/; groundtruth-tracker track ids
        are the ground-truth object ids, so the sequence's masks serve.
        """
        path = self.root / "masks" / f"{frame:06d}.png"
        if path_state(path) != "missing":
            return read_label_image(path)
        if self.info.get("tracker") == "groundtruth":
            seq = sequence if sequence is not None else self.sequence()
            return seq.mask(frame).astype(np.int32) if seq.mask_paths is not None else None
        return None


def read_label_image(path: Path) -> np.ndarray:
    """A label image (2-D, integer pixels) as int32; anything else is a RunError naming it."""
    import cv2
    data = read_bytes(path, MAX_LABEL_BYTES, lambda msg: RunError(f"{path}: {msg}"))
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None or img.ndim != 2 or img.dtype.kind not in "iu":
        raise RunError(f"{path}: unreadable label image (a one-channel integer PNG is expected)")
    return img.astype(np.int32)


def camera_tilt_deg(poses: np.ndarray) -> float:
    """Median angle (deg) between the optical axis and straight down, from gravity-aligned poses."""
    return float(np.median(np.degrees(np.arccos(np.clip(-poses[:, 2, 2], -1, 1)))))


def make_tracks(seq: Sequence, tracker: str, params: VistaParams, masks_dir: Path | None = None,
                progress: bool = False) -> tuple[tracks_mod.Tracks, dict, dict]:
    """Tracks, timings and the tracker's counts (``track_sequence``); the auto-segmentation tracker also
    writes its label images to ``masks_dir``."""
    if tracker == "groundtruth":
        return tracks_mod.groundtruth_tracks(seq, params.tracking.min_track_area, progress), {}, {}
    if tracker == "auto":
        if masks_dir is not None:
            masks_dir.mkdir(parents=True, exist_ok=True)
        return track_sequence(seq, params, masks_dir, progress)
    raise RunError(f"unknown tracker {tracker!r} (known: {', '.join(TRACKERS)})")


def build_map(seq: Sequence, tracks: tracks_mod.Tracks, params: VistaParams, workers: int = 0,
              progress: bool = False) -> tuple[landmark_map.LandmarkMap, dict]:
    """Triangulate the tracks; the map keeps those that pass every check."""
    tri = triangulate_tracks(tracks, seq.poses, seq.camera, params.mapping, workers,
                             f"triangulating {seq.root.name}" if progress else False, seq.timestamps)
    return landmarks_of(tracks, tri, seq.poses, seq.camera, seq.root)


def landmarks_of(tracks: tracks_mod.Tracks, tri: TriangulationResult, poses: np.ndarray, camera: Camera,
                 sequence_root: Path) -> tuple[landmark_map.LandmarkMap, dict]:
    """The landmark map of the tracks ``tri`` kept (in track order, ids 1..N) and run.json's counts of it;
    ``poses``: the camera poses so far (the median tilt is theirs)."""
    keep = tri.status == OK
    idx = np.flatnonzero(keep)
    lengths = tracks.lengths
    first = tracks.frame[tracks.offsets[idx]].astype(np.int64)
    last = tracks.frame[tracks.offsets[idx + 1] - 1].astype(np.int64)
    tilt = camera_tilt_deg(poses)
    meta = {"sequence": str(Path(sequence_root).resolve()), "camera_tilt_deg": round(tilt, 2)}
    track_ids = tracks.track_id[idx].astype(np.int64)
    sizes = object_sizes(tri.position[idx], track_ids, tracks, poses, camera) if len(idx) else np.zeros(0)
    lm = landmark_map.LandmarkMap(np.arange(1, len(idx) + 1, dtype=np.uint32), tri.position[idx],
                                  tri.covariance[idx], lengths[idx], track_ids, first, last, meta, sizes)
    stats = {"tracks": len(tracks), "landmarks": len(lm), "discarded": tri.counts(), "triangulation": tri.summary(),
             "triangulation_s": round(tri.seconds, 3),
             "triangulation_ms_per_track": round(1000 * tri.seconds / max(1, len(tracks)), 3)}
    return lm, stats


def why_empty(stats: dict, counts: dict) -> str:
    """Why a map has no landmark: the triangulation's reasons and, from the tracker's ``counts``, where the
    tracks were lost (no masks, masks filtered by the segmenter, masks at the border, short tracks)."""
    reasons = ", ".join(f"{k} {v}" for k, v in stats["discarded"].items() if v) or "no tracks"
    if not counts:
        return reasons
    parts = [f"{counts['segmentations']} segmentations gave {counts['segments']} masks"]
    seg = counts.get("segmenter") or {}
    if seg.get("masks"):   # the SAM segmenter's filters, in their order; each sees what the one before let through
        low, unstable, area = (seg.get(k, 0) for k in ("below_pred_iou", "below_stability", "outside_area"))
        filters = [f"{low} below the predicted-IoU threshold (best {seg.get('max_pred_iou')})"]
        if seg["masks"] > low:
            filters.append(f"{unstable} of the rest below the stability threshold (best {seg.get('max_stability')})")
        if seg["masks"] > low + unstable:
            filters.append(f"{area} of the rest outside the area limits")
        parts.append(f"the segmenter kept {seg.get('after_nms', 0)} of its decoder's {seg['masks']} masks: "
                     + ", ".join(filters))
    prop = counts.get("propagator") or {}
    if prop.get("objects_prompted"):
        parts.append(f"the propagator took {prop['objects_prompted']} objects ({prop.get('prompts_without_mask', 0)} "
                     f"prompts gave no mask), carried them {prop.get('object_steps', 0)} object-frames and ended "
                     f"{prop.get('ended_small_mask', 0)} by a mask below tracking.min_track_area, "
                     f"{prop.get('ended_object_score', 0)} by a negative object score")
    parts.append(f"{counts['tracks_started']} tracks began; {counts['detections']} detections kept, "
                 f"{counts['masks_at_border']} masks touching the image border and "
                 f"{counts['masks_below_min_track_area']} below tracking.min_track_area left out")
    return f"{reasons}; " + "; ".join(parts)


def run_info(seq_root: Path, tracker: str, params: VistaParams, frames: int, has_groundtruth: bool,
             lm: landmark_map.LandmarkMap, stats: dict, map_bytes: int, **extra) -> dict:
    """run.json's content for a map ``lm`` of a sequence of ``frames`` frames; ``extra`` (timings) before the
    parameters."""
    backends = {"segmenter": params.tracking.segmenter, "propagator": params.tracking.propagator} \
        if tracker == "auto" else {}
    return {"sequence": str(Path(seq_root).resolve()), "tracker": tracker, **backends, "frames": frames,
            "camera_tilt_deg": lm.meta["camera_tilt_deg"], "has_groundtruth": has_groundtruth, **stats,
            "map_bytes": map_bytes, "map_bytes_per_landmark": round(map_bytes / max(1, len(lm)), 2),
            **extra, "params": to_dict(params)}


def save_run_files(folder: Path, tracks: tracks_mod.Tracks, lm: landmark_map.LandmarkMap,
                   info: Callable[[int], dict]) -> dict:
    """Write a run's files into ``folder``, each atomically, run.json last (``info(map_bytes)`` its content);
    returns run.json's content."""
    tracks_mod.save(tracks, folder / "tracks.npz")
    map_bytes = landmark_map.save(lm, folder / "map.vmap")
    landmark_map.export_ply(lm, folder / "map.ply")
    landmark_map.export_ellipsoids_glb(lm, folder / "map_ellipsoids.glb")
    content = info(map_bytes)
    atomic_write_text(folder / "run.json", json.dumps(content, indent=2) + "\n")
    return content


def run_map(sequence: str | os.PathLike, out: str | os.PathLike, params: VistaParams, tracker: str = "auto",
            overwrite: bool = False, workers: int = 0, progress: bool = True, allow_empty: bool = False) -> dict:
    """``vista map``: write RUN from SEQUENCE; returns run.json's content.

    A map without landmarks is a RunError (nothing written) unless ``allow_empty``: then the run is written
    with ``status`` "empty" and ``empty_reason`` (``why_empty``) in run.json; otherwise ``status`` is "ok"."""
    t0 = time.perf_counter()
    seq = load_sequence(sequence)
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    with atomic_directory(out, overwrite) as tmp:
        t_track = time.perf_counter()
        tr, timing, counts = make_tracks(seq, tracker, params, tmp / "masks", progress)
        t_track = time.perf_counter() - t_track
        lm, stats = build_map(seq, tr, params, workers, progress)
        empty = why_empty(stats, counts) if len(lm) == 0 else None
        if empty is not None and not allow_empty:
            raise RunError(f"{seq.root}: no track could be triangulated ({empty}); nothing written "
                           "(--allow-empty writes the run anyway)")
        info = save_run_files(tmp, tr, lm, lambda map_bytes: run_info(
            seq.root, tracker, params, len(seq), seq.groundtruth is not None, lm, stats, map_bytes,
            status="ok" if empty is None else "empty", **({"empty_reason": empty} if empty else {}),
            tracking_s=round(t_track, 3), tracking_timing={k: round(v, 3) for k, v in timing.items()},
            tracking_counts=counts, total_s=round(time.perf_counter() - t0, 3)))
    return info


def _check_info(info: object, where: Path) -> dict:
    """run.json's content, if its fields have the types and ranges of the module docstring."""
    def fail(msg: str) -> RunError:
        return RunError(f"{where}: {msg}")

    if not isinstance(info, dict):
        raise fail("not a JSON object")
    seq = info.get("sequence")
    if not isinstance(seq, str) or not seq or "\0" in seq:
        raise fail(f"sequence must be the path of a sequence folder, got {short(repr(seq), 60)}")
    tilt = info.get("camera_tilt_deg", 0.0)
    if isinstance(tilt, bool) or not isinstance(tilt, (int, float)) or not math.isfinite(tilt) \
            or not 0.0 <= tilt <= 180.0:
        raise fail(f"camera_tilt_deg must be a number in [0, 180], got {short(repr(tilt), 40)}")
    for key, lo in (("frames", 1), ("map_bytes", 0)):
        v = info.get(key, lo)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise fail(f"{key} must be an integer >= {lo}, got {short(repr(v), 40)}")
    if not isinstance(info.get("tracker", ""), str):
        raise fail("tracker must be a string")
    if info.get("status", "ok") not in STATUSES:
        raise fail(f"status must be one of {', '.join(STATUSES)}, got {short(repr(info.get('status')), 40)}")
    check_recorded(info, fail)
    return info


def _same_path(a: Path, b: Path) -> bool:
    """One file or folder, by any spelling, symbolic or hard link (the same device and inode)."""
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them is gone: compare the spellings
        return os.path.normpath(os.path.abspath(a)) == os.path.normpath(os.path.abspath(b))


def same_map(a: Run, b: Run) -> str | None:
    """Why runs ``a`` and ``b`` hold one map, or None: the same folder by any path, two runs of one
    sequence with the same tracker and recorded parameters, or identical landmarks (a copied folder)."""
    if _same_path(a.root, b.root):
        return "the same run folder"
    if (a.info.get("params") is not None and a.info.get("params") == b.info.get("params")
            and a.info.get("tracker") == b.info.get("tracker") and _same_path(a.sequence_path, b.sequence_path)):
        return f"two runs of the same sequence {short(a.sequence_path)} with the same tracker and parameters"
    ma, mb = a.map, b.map
    if len(ma) == len(mb) and all(np.array_equal(x, y) for x, y in
                                  ((ma.ids, mb.ids), (ma.mu, mb.mu), (ma.cov, mb.cov), (ma.track, mb.track))):
        return "the same map (identical landmarks)"
    return None


def load_run(root: str | os.PathLike) -> Run:
    """The run folder ``root`` (run.json and map.vmap, checked); anything else is a RunError or
    MapFormatError naming the file."""
    root = Path(root)
    if not root.is_dir():
        raise RunError(f"{root}: " + ("not a folder (a run folder is written by `vista map`)" if os.path.lexists(root)
                                      else "run folder does not exist"))
    where = root / "run.json"
    if path_state(where) == "missing":
        raise RunError(f"{where}: missing (is this a run folder made by `vista map`?)")
    info = _check_info(read_json(where, MAX_JSON_BYTES, lambda msg: RunError(f"{where}: {msg}")), where)
    lm = landmark_map.load(root / "map.vmap")
    frames = info.get("frames")
    if frames is not None and len(lm) and lm.last_frame.max() >= frames:
        k = int(np.argmax(lm.last_frame))
        raise RunError(f"{root / 'map.vmap'}: landmark {int(lm.ids[k])} is seen in frame {int(lm.last_frame[k])}, "
                       f"run.json says the sequence has {frames} frames")
    return Run(root, info, lm)
