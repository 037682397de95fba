"""The mapping stage: a sequence in, a run folder out (tracks, triangulated map, exports).

::

    RUN/
      run.json             what was made from what: sequence, tracker, parameters, counts, timings
      tracks.npz           the tracks (see vista_core.frontend.tracks)
      map.vmap             the landmark map (see vista_core.mapping.landmark_map)
      map.ply              landmark positions, for other tools
      map_ellipsoids.glb   2-sigma covariance ellipsoids
      masks/               auto tracker only: per frame a 16-bit PNG, pixel = track id, 0 = none
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.mapping import landmark_map
from vista_core.frontend import tracks as tracks_mod
from vista_core.dataset import Sequence, load_sequence
from vista_core.params import VistaParams, to_dict
from vista_core.mapping.triangulation import OK, triangulate_tracks
from vista_core.errors import VistaError

# auto: the auto-segmentation tracker with the backends tracking.segmenter / .propagator name;
# groundtruth: one track per object of the sequence's masks/
TRACKERS = ("auto", "groundtruth")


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

    def sequence(self) -> Sequence:
        path = Path(self.info["sequence"])
        if not path.is_absolute():
            path = (self.root / path).resolve()
        return load_sequence(path)

    def tracks(self) -> tracks_mod.Tracks:
        return tracks_mod.load(self.root / "tracks.npz")

    def labels(self, frame: int, sequence: Sequence | None = None) -> np.ndarray | None:
        """Frame ``frame``'s track label image (pixel = track id, 0 = none), or None if not kept.

        The auto-segmentation tracker writes them to masks/; groundtruth-tracker track ids
        are the ground-truth object ids, so the sequence's masks serve.
        """
        path = self.root / "masks" / f"{frame:06d}.png"
        if path.exists():
            import cv2
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise RunError(f"{path}: unreadable label image")
            return img.astype(np.int32)
        if self.info.get("tracker") == "groundtruth":
            seq = sequence if sequence is not None else self.sequence()
            return seq.mask(frame).astype(np.int32) if seq.mask_paths is not None else None
        return None


def camera_tilt_deg(poses: np.ndarray) -> float:
    """Median angle (deg) between the optical axis and straight down, from gravity-aligned poses."""
    return float(np.median(np.degrees(np.arccos(np.clip(-poses[:, 2, 2], -1, 1)))))


def make_tracks(seq: Sequence, tracker: str, params: VistaParams, masks_dir: Path | None = None,
                progress: bool = False) -> tuple[tracks_mod.Tracks, dict]:
    """Tracks and timings; the auto-segmentation tracker also writes its label images to ``masks_dir``."""
    if tracker == "groundtruth":
        return tracks_mod.groundtruth_tracks(seq, params.tracking.min_track_area, progress), {}
    if tracker == "auto":
        from vista_core.frontend.tracker import track_sequence
        if masks_dir is not None:
            masks_dir.mkdir(parents=True, exist_ok=True)
        return track_sequence(seq, params, masks_dir, progress)
    raise RunError(f"unknown tracker {tracker!r} (known: {', '.join(TRACKERS)})")


def build_map(seq: Sequence, tracks: tracks_mod.Tracks, params: VistaParams, workers: int = 0,
              progress: bool = False) -> tuple[landmark_map.LandmarkMap, dict]:
    """Triangulate the tracks; the map keeps those that pass every check."""
    tri = triangulate_tracks(tracks, seq.poses, seq.camera, params.mapping, workers, progress)
    keep = tri.status == OK
    idx = np.flatnonzero(keep)
    lengths = tracks.lengths
    first = np.array([tracks.frame[tracks.offsets[t]] for t in idx], np.int64)
    last = np.array([tracks.frame[tracks.offsets[t + 1] - 1] for t in idx], np.int64)
    tilt = camera_tilt_deg(seq.poses)
    meta = {"sequence": str(seq.root.resolve()), "camera_tilt_deg": round(tilt, 2)}
    lm = landmark_map.LandmarkMap(np.arange(1, len(idx) + 1, dtype=np.uint32), tri.position[idx],
                                  tri.covariance[idx], lengths[idx], tracks.track_id[idx].astype(np.int64),
                                  first, last, meta)
    stats = {"tracks": len(tracks), "landmarks": len(lm), "discarded": tri.counts(),
             "triangulation_s": round(tri.seconds, 3),
             "triangulation_ms_per_track": round(1000 * tri.seconds / max(1, len(tracks)), 3)}
    return lm, stats


def run_map(sequence: str | os.PathLike, out: str | os.PathLike, params: VistaParams, tracker: str = "auto",
            overwrite: bool = False, workers: int = 0, progress: bool = True) -> dict:
    """``vista map``: write RUN from SEQUENCE; returns run.json's content."""
    from vista_core.io_utils import atomic_directory, atomic_write_text
    t0 = time.perf_counter()
    seq = load_sequence(sequence)
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    with atomic_directory(out, overwrite) as tmp:
        t_track = time.perf_counter()
        tr, timing = make_tracks(seq, tracker, params, tmp / "masks", progress)
        t_track = time.perf_counter() - t_track
        lm, stats = build_map(seq, tr, params, workers, progress)
        if len(lm) == 0:
            reasons = ", ".join(f"{k} {v}" for k, v in stats["discarded"].items() if v)
            raise RunError(f"{seq.root}: no track could be triangulated ({reasons or 'no tracks'}); nothing written")
        tracks_mod.save(tr, tmp / "tracks.npz")
        map_bytes = landmark_map.save(lm, tmp / "map.vmap")
        landmark_map.export_ply(lm, tmp / "map.ply")
        landmark_map.export_ellipsoids_glb(lm, tmp / "map_ellipsoids.glb")
        backends = {"segmenter": params.tracking.segmenter, "propagator": params.tracking.propagator} \
            if tracker == "auto" else {}
        info = {"sequence": str(seq.root.resolve()), "tracker": tracker, **backends, "frames": len(seq),
                "camera_tilt_deg": lm.meta["camera_tilt_deg"],
                "has_groundtruth": seq.groundtruth is not None, **stats,
                "map_bytes": map_bytes, "map_bytes_per_landmark": round(map_bytes / len(lm), 2),
                "tracking_s": round(t_track, 3), "tracking_timing": {k: round(v, 3) for k, v in timing.items()},
                "total_s": round(time.perf_counter() - t0, 3),
                "params": to_dict(params)}
        atomic_write_text(tmp / "run.json", json.dumps(info, indent=2) + "\n")
    return info


def load_run(root: str | os.PathLike) -> Run:
    root = Path(root)
    if not root.is_dir():
        raise RunError(f"{root}: run folder does not exist")
    try:
        info = json.loads((root / "run.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunError(f"{root / 'run.json'}: missing (is this a run folder made by `vista map`?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{root / 'run.json'}: unreadable: {exc}") from None
    return Run(root, info, landmark_map.load(root / "map.vmap"))
