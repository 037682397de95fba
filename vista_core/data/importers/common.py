"""What every importer shares: guarded text tables, pose interpolation at image timestamps,
camera presets and options, gravity alignment, and the atomic writer of the sequence layout.

Every refusal is a ``DatasetError`` naming the source file (and line); nothing is left in
``--out`` unless the whole import succeeded (``files.atomic_directory``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from vista_core.data.files import atomic_directory
from vista_core.data.geometry import interpolate_poses as geometry_interpolate
from vista_core.data.sequence import (MAX_FRAMES, MAX_TIMESTAMP_S, MAX_TRAJECTORY_BYTES, MAX_TRAJECTORY_LINES,
                                      Camera, DatasetError, format_tum, image_header, load_sequence, read_camera,
                                      read_text_file, read_tum, shown_path, write_camera)

# Named cameras of public data sets. TUM RGB-D: the benchmark's published calibration of the
# Kinects of its Freiburg 1, 2 and 3 groups (fr3's images are published undistorted).
CAMERA_PRESETS: dict[str, Camera] = {
    "fr1": Camera(640, 480, 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": Camera(640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": Camera(640, 480, 535.4, 539.2, 320.1, 247.6),
}

IMAGE_KINDS = {"png8": ".png", "png16": ".png", "png-other": ".png", "jpeg": ".jpg", "jpeg-arithmetic": ".jpg"}


# ----------------------------------------------------------------------------- text tables

@dataclass(frozen=True)
class Table:
    """Rows of a whitespace-separated text file: numbers first, then optional free text."""

    path: Path
    lines: np.ndarray        # (N,) line number of each row (1-based)
    values: np.ndarray       # (N, columns) float
    text: tuple[str, ...]    # the rest of each line after the numeric columns ("" when none)

    def __len__(self) -> int:
        return len(self.lines)


def _is_plain_number(token: str) -> bool:
    # float() would also take "1_000", "nan", "inf" and non-ASCII digits
    return token.isascii() and "_" not in token and not any(c.isalpha() and c not in "eE" for c in token)


def read_table(path: str | os.PathLike, columns: int, names: str, text_column: bool = False,
               separator: str | None = None, ignore_rest: bool = False) -> Table:
    """A table of ``columns`` numbers per line (then one text field if ``text_column``, or any
    further columns ignored if ``ignore_rest``); '#' lines and blank lines are skipped.
    ``names`` describes the columns for messages."""
    path = Path(path)
    text = read_text_file(path, MAX_TRAJECTORY_BYTES)
    if text.count("\n") >= MAX_TRAJECTORY_LINES:
        raise DatasetError(path, f"more than {MAX_TRAJECTORY_LINES} lines")
    want = columns + (1 if text_column else 0)
    lines, rows, rest = [], [], []
    for lineno, line in enumerate(text.split("\n"), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(separator, want - 1)] if text_column else \
            [p.strip() for p in s.split(separator, want)]
        if ignore_rest and len(parts) == want + 1:
            parts = parts[:want]
        if len(parts) != want:
            got = len(parts) if len(parts) < want else "more"
            raise DatasetError(path, f"expected {want} columns '{names}', got {got}", lineno)
        numbers = parts[:columns]
        try:
            if not all(_is_plain_number(p) for p in numbers):
                raise ValueError(numbers)
            row = [float(p) for p in numbers]
        except ValueError:
            raise DatasetError(path, f"non-numeric value in '{names}'", lineno) from None
        if not all(math.isfinite(v) for v in row):
            raise DatasetError(path, "non-finite value (a number too large for a float)", lineno)
        lines.append(lineno)
        rows.append(row)
        rest.append(parts[columns] if text_column else "")
        if len(rows) > MAX_FRAMES * 2:
            raise DatasetError(path, f"more than {MAX_FRAMES * 2} rows")
    if not rows:
        raise DatasetError(path, f"no data lines '{names}'")
    return Table(path, np.array(lines), np.array(rows, dtype=float).reshape(-1, columns), tuple(rest))


def check_timestamps(path: Path, stamps: np.ndarray, lines: np.ndarray | None = None, scale: float = 1.0) -> None:
    """Timestamps (seconds after ``scale``) must be plausible and strictly increasing; the first bad row is named."""
    def at(i: int) -> int | None:
        return int(lines[i]) if lines is not None else None
    seconds = stamps * scale
    bad = np.flatnonzero(~(np.abs(seconds) <= MAX_TIMESTAMP_S))
    if len(bad):
        raise DatasetError(path, f"timestamp {stamps[bad[0]]:g} is implausible (more than {MAX_TIMESTAMP_S:g} s)", at(bad[0]))
    step = np.diff(seconds)
    dup = np.flatnonzero(step == 0)
    back = np.flatnonzero(step < 0)
    if len(dup) and (not len(back) or dup[0] < back[0]):
        i = dup[0] + 1
        raise DatasetError(path, f"duplicate timestamp {_stamp(stamps[i])} (also on the previous data line)", at(i))
    if len(back):
        i = back[0] + 1
        raise DatasetError(path, f"timestamp {_stamp(stamps[i])} goes back in time", at(i))


def _stamp(value: float) -> str:
    return np.format_float_positional(float(value), trim="-")


def tum_line_numbers(path: Path) -> np.ndarray:
    """Line numbers of the data lines of a TUM file already read by ``read_tum`` (for messages)."""
    text = read_text_file(path, MAX_TRAJECTORY_BYTES)
    return np.array([k for k, line in enumerate(text.split("\n"), start=1)
                     if line.strip() and not line.strip().startswith("#")])


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory (timestamps, camera-to-frame poses) with strictly increasing timestamps."""
    stamps, poses = read_tum(path)
    if len(stamps) > 1 and not np.all(np.diff(stamps) > 0):
        check_timestamps(path, stamps, tum_line_numbers(path))
    return stamps, poses


# ----------------------------------------------------------------------------- poses

@dataclass(frozen=True)
class Interpolated:
    poses: np.ndarray      # (K, 4, 4) at the kept query times
    kept: np.ndarray       # (N,) bool: which query times have a pose
    outside: int           # query times before the first or after the last pose
    in_gap: int            # query times between two poses further apart than max_gap


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, max_gap: float) -> Interpolated:
    """Poses at ``query`` times, interpolated as ``geometry.interpolate_poses`` does between the two
    trajectory poses around each time; times outside the trajectory or in a gap longer than
    ``max_gap`` seconds get none. ``stamps`` must increase strictly."""
    query = np.asarray(query, dtype=float)
    n = len(stamps)
    inside = (query >= stamps[0]) & (query <= stamps[-1])
    if n == 1:
        kept = inside
        return Interpolated(np.repeat(poses[:1], int(kept.sum()), axis=0), kept, int((~inside).sum()), 0)
    i = np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, n - 2)
    t0, t1 = stamps[i], stamps[i + 1]
    exact = np.isclose(query, t0, rtol=0, atol=1e-9) | np.isclose(query, t1, rtol=0, atol=1e-9)
    gap_ok = ((t1 - t0) <= max_gap) | exact
    kept = inside & gap_ok
    return Interpolated(geometry_interpolate(stamps, poses, query[kept]), kept, int((~inside).sum()),
                        int((inside & ~gap_ok).sum()))


def nearest(sorted_values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the value nearest to each query in an ascending array (ties to the earlier one)."""
    n = len(sorted_values)
    if n == 1:
        return np.zeros(len(query), dtype=int)
    right = np.clip(np.searchsorted(sorted_values, query), 1, n - 1)
    left = right - 1
    return np.where(np.abs(sorted_values[left] - query) <= np.abs(sorted_values[right] - query), left, right)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: a half turn about any axis normal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def gravity_alignment(up_in_world: np.ndarray) -> np.ndarray:
    """The rotation that turns the mean of unit 'up' samples (N, 3), measured in the world
    frame, onto +z: applied to the world, it makes the world gravity-aligned."""
    u = np.mean(up_in_world / np.linalg.norm(up_in_world, axis=1, keepdims=True), axis=0)
    if not np.all(np.isfinite(u)) or np.linalg.norm(u) < 0.5:
        raise ValueError("the accelerometer samples do not agree on a direction of gravity")
    return rotation_between(u, np.array([0.0, 0.0, 1.0]))


def positive_option(flag: str, value: float, unit: str = "s") -> float:
    """A command-line number that must be positive and finite (NaN and inf are refused)."""
    if not (math.isfinite(value) and value > 0):
        raise DatasetError(Path(flag), f"must be a positive number ({unit}), got {value}")
    return value


# ----------------------------------------------------------------------------- camera

def add_camera_argument(p: argparse.ArgumentParser, presets: bool = True) -> None:
    extra = f" or a preset: {', '.join(CAMERA_PRESETS)}" if presets else ""
    p.add_argument("--camera", default=None, metavar="FILE" + ("|PRESET" if presets else ""),
                   help=f"camera.json of the images{extra}")


def camera_from_option(value: str, width: int, height: int, where: Path) -> Camera:
    """The camera named by ``--camera``: a preset or a camera.json; its size must be the images'."""
    if value in CAMERA_PRESETS:
        camera = CAMERA_PRESETS[value]
        source = Path(f"--camera {value}")
    else:
        source = Path(value)
        camera = read_camera(source)
    if (camera.width, camera.height) != (width, height):
        raise DatasetError(source, f"camera is {camera.width}x{camera.height}, the images "
                                   f"({shown_path(where)}) are {width}x{height}")
    return camera


def scaled_camera(camera: Camera, width: int, height: int) -> Camera:
    """``camera`` for images resized to ``width`` x ``height`` (pixel-centre convention)."""
    sx, sy = width / camera.width, height / camera.height
    return Camera(width, height, camera.fx * sx, camera.fy * sy, (camera.cx + 0.5) * sx - 0.5,
                  (camera.cy + 0.5) * sy - 0.5, camera.distortion, camera.depth_scale, camera.readout_s)


# ----------------------------------------------------------------------------- output

@dataclass
class ImportReport:
    """What an import kept and dropped, written to import.json and printed by the CLI."""

    format: str
    source: str
    frames_total: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    notes: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def frames_kept(self) -> int:
        return self.frames_total - sum(self.dropped.values())

    def drop(self, reason: str, count: int = 1) -> None:
        if count:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(count)

    def to_json(self) -> dict:
        return {"format": self.format, "source": self.source, "frames_total": self.frames_total,
                "frames_kept": self.frames_kept, "frames_dropped": sum(self.dropped.values()),
                "dropped": dict(self.dropped), **self.notes}

    def line(self) -> str:
        why = ", ".join(f"{k} {v}" for k, v in self.dropped.items() if v) or "none"
        return f"{self.frames_kept} of {self.frames_total} frames kept (dropped: {why})"


class SequenceWriter:
    """Writes frames into a temporary folder; ``finish`` adds camera.json, poses.txt and
    import.json, validates the result with the loader, and only then is --out replaced."""

    def __init__(self, root: Path):
        self.root = root
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []
        self.size: tuple[int, int] | None = None
        (root / "images").mkdir()

    def _name(self) -> str:
        return f"{len(self.stamps):06d}"

    def add(self, stamp: float, pose: np.ndarray, image: bytes | np.ndarray, source: Path,
            depth: bytes | None = None, truth: np.ndarray | None = None, encode_as: str = ".png") -> None:
        """One frame: the image as PNG/JPEG bytes (checked, copied as they are) or an RGB array,
        encoded as ``encode_as`` (".png", lossless, or ".jpg" at quality 95)."""
        name = self._name()
        if isinstance(image, np.ndarray):
            import cv2
            options = [cv2.IMWRITE_JPEG_QUALITY, 95] if encode_as == ".jpg" else []
            ok, enc = cv2.imencode(encode_as, np.ascontiguousarray(image[:, :, ::-1]), options)
            if not ok:
                raise DatasetError(source, "cannot encode the image")
            data, suffix, size = enc.tobytes(), encode_as, (image.shape[1], image.shape[0])
        else:
            data = image
            w, h, kind = image_header(source, data)
            suffix, size = IMAGE_KINDS[kind], (w, h)
        if self.size is None:
            self.size = size
        elif size != self.size:
            raise DatasetError(source, f"image is {size[0]}x{size[1]}, the first image is {self.size[0]}x{self.size[1]}")
        (self.root / "images" / f"{name}{suffix}").write_bytes(data)
        if depth is not None:
            (self.root / "depth").mkdir(exist_ok=True)
            (self.root / "depth" / f"{name}.png").write_bytes(depth)
        if truth is not None:
            self.truth.append(truth)
        self.stamps.append(float(stamp))
        self.poses.append(pose)

    def finish(self, camera: Camera, report: ImportReport, header: str = "") -> None:
        if not self.stamps:
            raise DatasetError(Path(report.source), "no frame could be imported: " + report.line())
        if self.size != (camera.width, camera.height):
            raise DatasetError(Path(report.source), f"the images are {self.size[0]}x{self.size[1]}, "
                                                    f"the camera {camera.width}x{camera.height}")
        stamps, poses = np.array(self.stamps), np.array(self.poses)
        write_camera(self.root / "camera.json", camera)
        (self.root / "poses.txt").write_text(format_tum(stamps, poses, header or f"vista import {report.format}"))
        if self.truth:
            (self.root / "groundtruth_poses.txt").write_text(format_tum(stamps, np.array(self.truth), "ground truth"))
        (self.root / "import.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
        load_sequence(self.root)  # the loader's checks, before anything replaces --out


@contextlib.contextmanager
def open_output(out: Path, overwrite: bool) -> Iterator[SequenceWriter]:
    """``with open_output(out, overwrite) as writer:`` (atomic: --out appears only on success)."""
    with atomic_directory(out, overwrite) as tmp:
        yield SequenceWriter(tmp)


def timed(report: ImportReport, start: float) -> ImportReport:
    report.seconds = time.perf_counter() - start
    return report
