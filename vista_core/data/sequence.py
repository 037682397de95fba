"""The sequence layout: reading, validating and writing it.

::

    <sequence>/
      camera.json            {"model": "pinhole", "width", "height", "fx", "fy", "cx", "cy",
                              "distortion": [k1, k2, p1, p2, k3] (optional, OpenCV order),
                              "depth_scale" (optional, see depth/), "readout_s" (optional: a rolling
                              shutter's readout time, first row to last, s; 0 or absent: global shutter)}
      poses.txt              TUM: "timestamp tx ty tz qx qy qz qw" per image, camera-to-odometry
      images/                one PNG or JPEG per pose line, matched by sorted file name
      groundtruth.json       optional: {"T_world_odom": 4x4, "objects": [{"id", "center", "size", "label"}]}
      groundtruth_poses.txt  optional: camera-to-world poses, TUM, one line per image
      masks/                 optional: 16-bit PNG per image (same stem), pixel = object id, 0 = none
      depth/                 optional: 16-bit PNG per image (same stem), pixel = depth along the optical
                             axis times camera.json's "depth_scale" (default 1000: millimetres), 0 = none
      import.json            optional metadata (a JSON object), written by `vista import`
      simulation.json        optional metadata (a JSON object), written by `vista simulate`

Every refusal is a DatasetError whose message starts with the file (and line) at fault.
Every file is read through ``data.files.read_bytes`` (regular files of bounded size only), and
OpenCV and Pillow only ever see bytes whose PNG or JPEG signature was checked, never a path.
"""

from __future__ import annotations

import codecs
import io
import json
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.errors import VistaError
from vista_core.data.geometry import make_pose, matrix_to_quat, quat_to_matrix, roll_pitch_yaw, wrap_angle
from vista_core.data.files import atomic_write_text, lf_line_ends, path_state, read_bytes

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
QUAT_NORM_TOLERANCE = 1e-2  # deviations below this are normalised, above it refused

# Sizes and magnitudes beyond these are refused as broken input, before or while reading.
MAX_JSON_BYTES = 1 << 20              # camera.json, simulation.json
MAX_GROUNDTRUTH_BYTES = 64 << 20      # 65535 objects as `vista simulate` writes them take ~15 MB
MAX_TRAJECTORY_BYTES = 128 << 20      # a million TUM lines of ~100 characters
MAX_IMAGE_BYTES = 256 << 20           # one image or mask file
MAX_FRAMES = 1_000_000
MAX_TRAJECTORY_LINES = 2 * MAX_FRAMES  # comment and blank lines included
MAX_JSON_DEPTH = 32                   # simulation.json: free-form metadata
MIN_IMAGE_SIDE, MAX_IMAGE_SIDE = 16, 100_000
MAX_PIXELS = 80_000_000               # below Pillow's decompression-bomb limit (89.5 Mpx)
FOCAL_RANGE = (0.05, 100.0)           # fx / width and fy / height: ~170 deg to ~0.6 deg field of view
PRINCIPAL_MARGIN = 0.5                # cx may lie half an image width outside the image, cy likewise
MAX_DISTORTION = 100.0                # |k1|, |k2|, |p1|, |p2|, |k3|
MAX_COORDINATE_M = 1e6                # translations, object centres and sizes
MAX_READOUT_S = 1.0                  # s: a rolling shutter reads a frame in milliseconds
MAX_TIMESTAMP_S = 1e12                # TUM timestamps are seconds; 1e12 s is ~31700 years
MAX_LABEL_CHARS = 256
DEPTH_SCALE_RANGE = (1.0, 1e6)        # depth PNG units per metre: metres .. micrometres
DEFAULT_DEPTH_SCALE = 1000.0          # millimetres, the OpenNI / ROS convention

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8"
# start-of-frame markers: Huffman-coded, then arithmetic-coded
_SOF_HUFFMAN = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7))
_SOF_ARITHMETIC = frozenset((0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))
# Fill for the truncation probe of ``check_sequence``: fixed bytes without 0xFF, so never a marker.
_SCAN_PROBE = np.random.default_rng(20240601).integers(0, 255, 256, dtype=np.uint8).tobytes()

# what data.files.path_state found, said of a file, then of a folder
FILE_PROBLEM = {"missing": "is missing", "dangling": "is a symbolic link to nothing",
                 "loop": "is a loop of symbolic links", "dir": "is a folder, not a file",
                 "other": "is not a regular file (a FIFO, socket or device)"}
_FOLDER_PROBLEM = {"missing": "folder is missing", "dangling": "is a symbolic link to nothing, not a folder",
                   "loop": "is a loop of symbolic links, not a folder", "file": "is a file, not a folder",
                   "other": "is a FIFO, socket or device, not a folder"}


def shown_path(path: str | os.PathLike) -> str:
    """``path`` as printable text: bytes of its name that are not UTF-8 appear as \\xNN."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


class DatasetError(VistaError):
    """Bad input in a sequence folder; ``str()`` names the file and, for text, the line."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{shown_path(self.path)}:{line}" if line is not None else shown_path(self.path)
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics with optional OpenCV distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    depth_scale: float | None = None  # depth/ PNG units per metre; None: not given (DEFAULT_DEPTH_SCALE)
    readout_s: float = 0.0            # rolling shutter: s from the first row to the last; 0: global shutter

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        d = {"model": "pinhole", "width": self.width, "height": self.height,
             "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.distortion:
            d["distortion"] = list(self.distortion)
        if self.depth_scale is not None:
            d["depth_scale"] = self.depth_scale
        if self.readout_s:
            d["readout_s"] = self.readout_s
        return d


@dataclass(frozen=True)
class GroundTruthObject:
    id: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    label: str


@dataclass(frozen=True)
class GroundTruth:
    T_world_odom: np.ndarray
    objects: tuple[GroundTruthObject, ...]

    def centers(self) -> np.ndarray:
        return np.array([o.center for o in self.objects], dtype=float).reshape(-1, 3)

    def ids(self) -> np.ndarray:
        return np.array([o.id for o in self.objects], dtype=np.int64)


@dataclass(frozen=True)
class Sequence:
    """A loaded, validated sequence. Images and masks are read on demand."""

    root: Path
    camera: Camera
    timestamps: np.ndarray          # (N,)
    poses: np.ndarray               # (N, 4, 4) camera-to-odometry
    image_paths: tuple[Path, ...]
    groundtruth: GroundTruth | None = None
    groundtruth_poses: np.ndarray | None = None  # (N, 4, 4) camera-to-world
    mask_paths: tuple[Path, ...] | None = None
    meta: dict = field(default_factory=dict)
    depth_paths: tuple[Path, ...] | None = None
    imported: dict = field(default_factory=dict)  # import.json: how `vista import` made the sequence

    def __len__(self) -> int:
        return len(self.image_paths)

    def image(self, index: int) -> np.ndarray:
        """Frame ``index`` as an RGB uint8 array (H, W, 3), pixels as stored (EXIF orientation ignored)."""
        import cv2
        path = self.image_paths[index]
        bgr = _opencv_decode(path, _read_image_file(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, "image")
        if bgr.shape[:2] != (self.camera.height, self.camera.width):
            raise DatasetError(path, f"image is {bgr.shape[1]}x{bgr.shape[0]}, camera.json says "
                                     f"{self.camera.width}x{self.camera.height}")
        return bgr[:, :, ::-1].copy()

    def mask(self, index: int) -> np.ndarray:
        """Ground-truth object ids of frame ``index`` (H, W) uint16."""
        if self.mask_paths is None:
            raise DatasetError(self.root / "masks", "this sequence has no masks")
        return self._png16(self.mask_paths[index], "mask")

    def depth(self, index: int) -> np.ndarray:
        """Measured depth of frame ``index`` along the optical axis (H, W) float32 metres, NaN where none."""
        if self.depth_paths is None:
            raise DatasetError(self.root / "depth", "this sequence has no depth images")
        raw = self._png16(self.depth_paths[index], "depth image")
        scale = self.camera.depth_scale or DEFAULT_DEPTH_SCALE
        out = raw.astype(np.float32) / np.float32(scale)
        out[raw == 0] = np.nan
        return out

    def _png16(self, path: Path, what: str) -> np.ndarray:
        import cv2
        m = _opencv_decode(path, _read_image_file(path), cv2.IMREAD_UNCHANGED, what)
        if m.dtype != np.uint16 or m.ndim != 2:
            raise DatasetError(path, f"{what} must be a single-channel 16-bit PNG, got {m.dtype} with shape {m.shape}")
        if m.shape != (self.camera.height, self.camera.width):
            raise DatasetError(path, f"{what} is {m.shape[1]}x{m.shape[0]}, camera.json says "
                                     f"{self.camera.width}x{self.camera.height}")
        return m


# ----------------------------------------------------------------------------- reading files

def entry_state(path: Path) -> str:
    """``data.files.path_state`` with its failures as DatasetErrors."""
    try:
        return path_state(path)
    except OSError as exc:
        raise DatasetError(path, f"cannot inspect: {exc.strerror}") from None
    except ValueError:  # a NUL character in a path given from Python
        raise DatasetError(path, "invalid path") from None


def _reader_error(path: Path) -> Callable[[str], DatasetError]:
    return lambda message: DatasetError(path, message)


def _line_of(raw: bytes, offset: int) -> int:
    """The line of byte ``offset``, counting LF, CRLF and a lone CR (old Mac) each as one line end."""
    return raw.count(b"\n", 0, offset) + raw.count(b"\r", 0, offset) - raw.count(b"\r\n", 0, offset) + 1


def read_text_file(path: Path, limit: int) -> str:
    """The UTF-8 text of a regular file of at most ``limit`` bytes, with LF line ends.

    A leading byte-order mark is dropped; CRLF (Windows) and lone CR (old Mac) line ends become LF."""
    raw = read_bytes(path, limit, _reader_error(path))
    if raw[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE):
        raise DatasetError(path, "UTF-16 text is not supported (write UTF-8)", 1)
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8):]
    nul = raw.find(b"\0")
    if nul >= 0:
        raise DatasetError(path, "NUL byte: binary data, not text", _line_of(raw, nul))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"not UTF-8 text (byte 0x{raw[exc.start]:02x})", _line_of(raw, exc.start)) from None
    return lf_line_ends(text)


def _json_int(text: str) -> int | float:
    # json would call int(), which refuses literals of more than 4300 digits (ValueError); any
    # integer this long is beyond a float's range anyway, and float() makes it inf, refused later
    return int(text) if len(text) <= 20 else float(text)


def _read_json(path: Path, limit: int) -> object:
    text = read_text_file(path, limit)
    try:
        return json.loads(text, parse_int=_json_int)
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"invalid JSON: {exc.msg}", exc.lineno) from None
    except RecursionError:
        raise DatasetError(path, "invalid JSON: nested too deeply") from None


def _json_depth(value: object, limit: int) -> int:
    """Nesting depth of a parsed JSON value, counted up to ``limit + 1`` (without recursion)."""
    deepest, stack = 0, [(value, 1)]
    while stack and deepest <= limit:
        v, depth = stack.pop()
        children = v.values() if isinstance(v, dict) else v if isinstance(v, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((c, depth + 1) for c in children)
    return deepest


def _show(value: object) -> str:
    """A short, single-line description of a JSON value for a message."""
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, str):
        return json.dumps(value[:40]) + (" ..." if len(value) > 40 else "")
    if isinstance(value, float) and math.isinf(value):
        return "infinity (or a number too large)"
    return json.dumps(value)


def _real(value: object) -> float | None:
    """``value`` as a finite float if it is a JSON number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        v = float(value)
    except OverflowError:  # an int beyond a float's range
        return None
    return v if math.isfinite(v) else None


def reals(value: object, n: int) -> list[float] | None:
    """A list of exactly ``n`` finite numbers as floats, else None."""
    if not isinstance(value, list) or len(value) != n:
        return None
    out = [_real(x) for x in value]
    return None if any(x is None for x in out) else out


# ----------------------------------------------------------------------------- camera.json

def _number(path: Path, data: dict, key: str, positive: bool = False) -> float:
    if key not in data:
        raise DatasetError(path, f"field '{key}' is missing")
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DatasetError(path, f"field '{key}' must be a number, got {_show(v)}")
    x = _real(v)
    if x is None:
        raise DatasetError(path, f"field '{key}' must be a finite number, got {_show(v)}")
    if positive and x <= 0:
        raise DatasetError(path, f"field '{key}' must be positive, got {x:g}")
    return x


def read_camera(path: str | os.PathLike) -> Camera:
    """Intrinsics from camera.json; refuses missing, malformed and implausible values."""
    path = Path(path)
    data = _read_json(path, MAX_JSON_BYTES)
    if not isinstance(data, dict):
        raise DatasetError(path, f"top level must be an object, got {_show(data)}")
    model = data.get("model", "pinhole")
    if model != "pinhole":
        raise DatasetError(path, f"camera model {_show(model)} is not supported (only \"pinhole\")")
    w, h = _number(path, data, "width", True), _number(path, data, "height", True)
    if w != int(w) or h != int(h):
        raise DatasetError(path, "width and height must be whole numbers")
    for key, side in (("width", w), ("height", h)):
        if not MIN_IMAGE_SIDE <= side <= MAX_IMAGE_SIDE:
            raise DatasetError(path, f"field '{key}' must be {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE} pixels, got {side:g}")
    if w * h > MAX_PIXELS:
        raise DatasetError(path, f"{w:g}x{h:g} images are larger than {MAX_PIXELS} pixels")
    fx, fy = _number(path, data, "fx", True), _number(path, data, "fy", True)
    cx, cy = _number(path, data, "cx"), _number(path, data, "cy")
    for key, f, side, what in (("fx", fx, w, "wide"), ("fy", fy, h, "high")):
        lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
        if not lo <= f <= hi:
            raise DatasetError(path, f"field '{key}' = {f:g} px is implausible for an image {side:g} px {what} "
                                     f"(expected {lo:g}..{hi:g} px)")
    for key, c, side in (("cx", cx, w), ("cy", cy, h)):
        if not -PRINCIPAL_MARGIN * side <= c <= (1 + PRINCIPAL_MARGIN) * side:
            raise DatasetError(path, f"field '{key}' = {c:g} px lies far outside the {w:g}x{h:g} image "
                                     f"(expected {-PRINCIPAL_MARGIN * side:g}..{(1 + PRINCIPAL_MARGIN) * side:g} px)")
    dist = data.get("distortion", [])
    if dist is None:
        dist = []
    coeffs = reals(dist, len(dist)) if isinstance(dist, list) and len(dist) in (0, 4, 5) else None
    if coeffs is None:
        raise DatasetError(path, "field 'distortion' must be a list of 4 or 5 finite numbers [k1, k2, p1, p2, k3]")
    if any(abs(k) > MAX_DISTORTION for k in coeffs):
        raise DatasetError(path, f"field 'distortion' has a coefficient of magnitude above {MAX_DISTORTION:g}: {coeffs}")
    depth_scale = None
    if data.get("depth_scale") is not None:
        depth_scale = _number(path, data, "depth_scale", True)
        if not DEPTH_SCALE_RANGE[0] <= depth_scale <= DEPTH_SCALE_RANGE[1]:
            raise DatasetError(path, f"field 'depth_scale' = {depth_scale:g} units per metre is outside "
                                     f"{DEPTH_SCALE_RANGE[0]:g}..{DEPTH_SCALE_RANGE[1]:g}")
    readout = 0.0
    if data.get("readout_s") is not None:
        readout = _number(path, data, "readout_s")
        if not 0.0 <= readout <= MAX_READOUT_S:
            raise DatasetError(path, f"field 'readout_s' = {readout:g} s is outside 0..{MAX_READOUT_S:g} "
                                     "(a rolling shutter's readout time, first row to last)")
    return Camera(int(w), int(h), fx, fy, cx, cy, tuple(coeffs), depth_scale, readout)


# ----------------------------------------------------------------------------- TUM poses

def read_tum(path: str | os.PathLike, monotonic: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and camera-to-frame poses (N, 4, 4) from a TUM trajectory file; timestamps going back
    in time are refused unless ``monotonic`` is false (a stream checks them frame by frame)."""
    path = Path(path)
    text = read_text_file(path, MAX_TRAJECTORY_BYTES)
    if text.count("\n") >= MAX_TRAJECTORY_LINES:
        raise DatasetError(path, f"more than {MAX_TRAJECTORY_LINES} lines")
    rows, linenos = [], []
    for lineno, line in enumerate(text.split("\n"), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split(None, 8)  # at most 9 pieces: one long line never becomes millions of strings
        if len(parts) != 8:
            got = len(parts) if len(parts) < 8 else "more"
            raise DatasetError(path, f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {got}", lineno)
        try:
            if not s.isascii() or "_" in s:  # float() would also take "1_000" and non-ASCII digits
                raise ValueError(s)
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DatasetError(path, "non-numeric value", lineno) from None
        linenos.append(lineno)
    if not rows:
        raise DatasetError(path, "no poses")
    if len(rows) > MAX_FRAMES:
        raise DatasetError(path, f"more than {MAX_FRAMES} poses")
    a = np.array(rows)
    stamps, t, q = a[:, 0], a[:, 1:4], a[:, 4:]
    with np.errstate(over="ignore", invalid="ignore"):  # huge components: the norm is inf, refused below
        norm = np.linalg.norm(q, axis=1)
    # every check over all lines at once; the earliest bad line is reported
    checks: list[tuple[np.ndarray, Callable[[int], str]]] = [
        (~np.isfinite(a).all(axis=1), lambda i: "non-finite value"),
        (np.abs(stamps) > MAX_TIMESTAMP_S,
         lambda i: f"timestamp {stamps[i]:g} is implausible (TUM timestamps are seconds, at most {MAX_TIMESTAMP_S:g})"),
        (np.abs(t).max(axis=1) > MAX_COORDINATE_M,
         lambda i: f"translation {np.abs(t[i]).max():g} m is implausibly large (more than {MAX_COORDINATE_M:g} m)"),
        (np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE, lambda i: f"quaternion norm {norm[i]:.4g} is far from 1"),
        (np.r_[False, stamps[1:] < stamps[:-1]] & monotonic, lambda i: f"timestamp {stamps[i]} goes back in time"),
    ]
    first = [(int(np.argmax(bad)), k) for k, (bad, _) in enumerate(checks) if bad.any()]
    if first:
        i, k = min(first)
        raise DatasetError(path, checks[k][1](i), linenos[i])
    return stamps.copy(), make_pose(quat_to_matrix(q / norm[:, None]), t)


def format_tum(timestamps: np.ndarray, poses: np.ndarray, header: str = "") -> str:
    q = matrix_to_quat(poses[:, :3, :3])
    t = poses[:, :3, 3]
    lines = [f"# {header}"] if header else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for ts, ti, qi in zip(timestamps, t, q):
        lines.append(f"{ts:.6f} {ti[0]:.6f} {ti[1]:.6f} {ti[2]:.6f} {qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- groundtruth.json

def _rigid(path: Path, value: object) -> np.ndarray:
    rows = value if isinstance(value, list) and len(value) == 4 else None
    cells = [reals(r, 4) for r in rows] if rows is not None else [None]
    if any(c is None for c in cells):
        raise DatasetError(path, "'T_world_odom' must be a 4x4 nested list of finite numbers")
    t = np.array(cells)
    r = t[:3, :3]
    if np.abs(r).max() > 1.01 or not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0 \
            or not np.allclose(t[3], [0, 0, 0, 1]):
        raise DatasetError(path, "'T_world_odom' is not a rigid transform")
    if np.abs(t[:3, 3]).max() > MAX_COORDINATE_M:
        raise DatasetError(path, f"'T_world_odom' translates by more than {MAX_COORDINATE_M:g} m")
    return t


def read_groundtruth(path: str | os.PathLike) -> GroundTruth:
    """World-from-odometry transform and objects from groundtruth.json."""
    path = Path(path)
    data = _read_json(path, MAX_GROUNDTRUTH_BYTES)
    if not isinstance(data, dict) or "T_world_odom" not in data or "objects" not in data:
        raise DatasetError(path, "must be an object with 'T_world_odom' and 'objects'")
    t = _rigid(path, data["T_world_odom"])
    if not isinstance(data["objects"], list):
        raise DatasetError(path, "'objects' must be a list")
    objects, seen = [], set()
    for k, o in enumerate(data["objects"]):
        if not isinstance(o, dict) or not all(key in o for key in ("id", "center", "size")):
            raise DatasetError(path, f"object {k} needs 'id', 'center' [x,y,z], 'size' [dx,dy,dz]")
        oid = o["id"]
        if isinstance(oid, bool) or not isinstance(oid, int) or not 1 <= oid <= 65535:
            raise DatasetError(path, f"object {k}: id must be an integer in 1..65535, got {_show(oid)}")
        if oid in seen:
            raise DatasetError(path, f"object {k}: duplicate id {oid}")
        center, size = reals(o["center"], 3), reals(o["size"], 3)
        for key, v in (("center", center), ("size", size)):
            if v is None:
                raise DatasetError(path, f"object {k}: '{key}' must be a list of 3 finite numbers, got {_show(o[key])}")
            if max(abs(x) for x in v) > MAX_COORDINATE_M:
                raise DatasetError(path, f"object {k}: '{key}' has a value beyond {MAX_COORDINATE_M:g} m")
        if min(size) < 0:
            raise DatasetError(path, f"object {k}: 'size' must not be negative, got {size}")
        label = o.get("label", "")
        if not isinstance(label, str) or len(label) > MAX_LABEL_CHARS or not label.isprintable():
            raise DatasetError(path, f"object {k}: 'label' must be a printable string of at most "
                                     f"{MAX_LABEL_CHARS} characters, got {_show(label)}")
        seen.add(oid)
        objects.append(GroundTruthObject(oid, tuple(center), tuple(size), label))
    return GroundTruth(t, tuple(objects))


# ----------------------------------------------------------------------------- simulation.json

def read_metadata(path: str | os.PathLike) -> dict:
    """simulation.json: a JSON object, kept as it is (metadata, not used by any computation)."""
    path = Path(path)
    data = _read_json(path, MAX_JSON_BYTES)
    if not isinstance(data, dict):
        raise DatasetError(path, f"top level must be an object, got {_show(data)}")
    if _json_depth(data, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise DatasetError(path, f"nested more than {MAX_JSON_DEPTH} levels deep")
    return data


# ----------------------------------------------------------------------------- image files

def _read_image_file(path: Path) -> bytes:
    return read_bytes(path, MAX_IMAGE_BYTES, _reader_error(path))


def _image_format(path: Path, data: bytes) -> str:
    """ "PNG" or "JPEG" by the file's signature (its suffix does not count)."""
    if data.startswith(PNG_SIGNATURE):
        return "PNG"
    if data.startswith(JPEG_SIGNATURE):
        return "JPEG"
    raise DatasetError(path, "not a PNG or JPEG image")


def _jpeg_frame(path: Path, data: bytes) -> tuple[int, int, int]:
    """(width, height, start-of-frame marker) from the first frame header of a JPEG."""
    i, n = 2, len(data)
    while True:
        i = data.find(b"\xff", i)  # bytes between segments are skipped, as libjpeg does
        if i < 0 or i + 1 >= n:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _SOF_HUFFMAN or marker in _SOF_ARITHMETIC:
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h, marker
        if marker in (0xDA, 0xD9):  # a scan or the end before any frame header
            break
        if marker in (0x00, 0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        if i + 4 > n:
            break
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if length < 2:
            raise DatasetError(path, f"corrupt JPEG: segment 0xff{marker:02x} has length {length}")
        i += 2 + length
    raise DatasetError(path, "JPEG without a frame header")


def image_header(path: Path, data: bytes) -> tuple[int, int, str]:
    """(width, height, kind) from a PNG or JPEG held in ``data``; refuses corrupt or truncated headers.

    kind is "png8", "png16" (single-channel 16-bit), "png-other", "jpeg" (Huffman-coded) or
    "jpeg-arithmetic".
    """
    tail = data[-16:]
    if _image_format(path, data) == "PNG":
        if len(data) < 33 or data[8:16] != b"\x00\x00\x00\x0dIHDR":
            raise DatasetError(path, "truncated or corrupt PNG header")
        w, h, depth, ctype = struct.unpack(">IIBB", data[16:26])
        if not (1 <= w < 2 ** 31 and 1 <= h < 2 ** 31):
            raise DatasetError(path, f"corrupt PNG header: size {w}x{h}")
        if zlib.crc32(data[12:29]) != struct.unpack(">I", data[29:33])[0]:
            raise DatasetError(path, "corrupt PNG header (IHDR checksum)")
        if b"IEND" not in tail:
            raise DatasetError(path, "truncated PNG (no IEND chunk)")
        kind = "png16" if (depth == 16 and ctype == 0) else ("png8" if depth == 8 else "png-other")
        return w, h, kind
    if not tail.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DatasetError(path, "truncated JPEG (no end-of-image marker)")
    w, h, marker = _jpeg_frame(path, data)
    return w, h, "jpeg" if marker in _SOF_HUFFMAN else "jpeg-arithmetic"


def image_header_size(path: str | os.PathLike) -> tuple[int, int, str]:
    """(width, height, kind) from a PNG or JPEG file's header; refuses unreadable or truncated files.

    kind is "png8", "png16", "png-other", "jpeg" or "jpeg-arithmetic". Pixels are not decoded.
    """
    path = Path(path)
    return image_header(path, _read_image_file(path))


def _opencv_decode(path: Path, data: bytes, flags: int, what: str) -> np.ndarray:
    """Pixels as OpenCV decodes them (the pipeline's decoder); only PNG and JPEG bytes reach it."""
    import cv2
    _image_format(path, data)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        raise DatasetError(path, f"cannot decode {what}: {' '.join(str(exc).split())[:200]}") from None
    if img is None:
        raise DatasetError(path, f"cannot decode {what}")
    return img


def _pillow_image(path: Path, data: bytes):
    """The decoded ``PIL.Image``. Unlike OpenCV, Pillow refuses data that ends early (unless
    ImageFile.LOAD_TRUNCATED_IMAGES is set) and prints nothing to stderr."""
    from PIL import Image
    fmt = _image_format(path, data)
    try:
        im = Image.open(io.BytesIO(data), formats=[fmt])
        im.load()
        return im
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error, Image.DecompressionBombError) as exc:
        raise DatasetError(path, f"cannot decode {fmt}: {' '.join(str(exc).split())[:200]}") from None


def _scan_complete(path: Path, data: bytes, decoded) -> bool:
    """Whether a Huffman-coded JPEG's scan data reaches its last block before the end marker.

    libjpeg does not fail on a scan cut short: it fills the missing blocks and goes on. So
    decode again with junk inserted before the end-of-image marker: a complete scan has been
    decoded before it and skips the junk (same pixels); a short one decodes the junk as
    further blocks (other pixels).
    """
    from PIL import ImageChops
    end = data.rfind(b"\xff\xd9")
    while end > 0 and data[end - 1] == 0xFF:  # keep fill bytes after the junk: 0xFF + junk would be a marker
        end -= 1
    try:
        probe = _pillow_image(path, data[:end] + _SCAN_PROBE + data[end:])
    except DatasetError:
        return False  # the junk was decoded as scan data, and broke it
    if probe.mode != decoded.mode or probe.size != decoded.size:
        return False
    try:
        return ImageChops.difference(probe, decoded).getbbox() is None
    except ValueError:  # a mode ImageChops does not handle
        return probe.tobytes() == decoded.tobytes()


def _check_size(path: Path, what: str, size: tuple[int, int], camera: Camera) -> None:
    if size != (camera.width, camera.height):
        raise DatasetError(path, f"{what} is {size[0]}x{size[1]}, camera.json says {camera.width}x{camera.height}")


def _verify_image(path: Path, camera: Camera, mask: bool, what: str = "") -> np.ndarray | None:
    """Decode an image, mask or depth file completely; refuses broken, truncated or wrongly sized ones.
    Returns a mask's (or depth image's) pixels (H, W), None for an image."""
    data = _read_image_file(path)
    what = what or ("mask" if mask else "image")
    w, h, kind = image_header(path, data)
    if mask and kind != "png16":
        raise DatasetError(path, f"{what} must be a single-channel 16-bit PNG")
    _check_size(path, what, (w, h), camera)  # before decoding: nothing allocated for a wrong size
    im = _pillow_image(path, data)
    if kind == "jpeg" and not _scan_complete(path, data, im):
        raise DatasetError(path, "truncated JPEG: its scan data ends before the last block")
    _check_size(path, what, im.size, camera)
    if not mask:
        return None
    ids = np.asarray(im)
    if ids.dtype != np.uint16 or ids.ndim != 2:
        raise DatasetError(path, f"{what} must be a single-channel 16-bit PNG, decodes as {ids.dtype} {ids.shape}")
    return ids


def list_images(folder: Path) -> list[Path]:
    """The PNG and JPEG files of ``folder`` by sorted name; an entry with such a suffix that is
    not a regular file (a FIFO, a folder, a broken link) is refused, not skipped."""
    state = entry_state(folder)
    if state != "dir":
        raise DatasetError(folder, _FOLDER_PROBLEM[state])
    try:
        names = sorted(os.listdir(folder))
    except OSError as exc:
        raise DatasetError(folder, f"cannot list: {exc.strerror}") from None
    files = []
    for name in names:
        p = folder / name
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        state = entry_state(p)
        if state != "file":
            raise DatasetError(p, FILE_PROBLEM[state])
        files.append(p)
    if len(files) > MAX_FRAMES:
        raise DatasetError(folder, f"more than {MAX_FRAMES} images")
    return files


# ----------------------------------------------------------------------------- the loader

def _present(path: Path) -> bool:
    """Whether an optional file or folder is there; a broken link or a FIFO counts as there
    (and is then refused by its reader), only a missing name as absent."""
    return entry_state(path) != "missing"


def _per_image_png16(root: Path, name: str, what: str, images: list[Path], camera: Camera) -> tuple[Path, ...]:
    """The 16-bit PNG of folder ``name`` (masks/, depth/) for each image, matched by stem."""
    folder = root / name
    by_stem: dict[str, Path] = {}
    for p in list_images(folder):
        if p.stem in by_stem:
            raise DatasetError(p, f"a second {what} for stem {shown_path(p.stem)!r} (also {shown_path(by_stem[p.stem].name)})")
        by_stem[p.stem] = p
    stems: dict[str, Path] = {}
    found = []
    for img in images:
        if img.stem in stems:  # matched by stem: two images would share one
            raise DatasetError(img, f"shares its stem with {shown_path(stems[img.stem].name)}; {name}/ is matched by stem")
        stems[img.stem] = img
        m = by_stem.get(img.stem)
        if m is None:
            raise DatasetError(folder, f"no {what} for image {shown_path(img.name)} (expected {shown_path(img.stem)}.png)")
        w, h, kind = image_header_size(m)
        if kind != "png16":
            kind_text = "a JPEG" if kind.startswith("jpeg") else f"a PNG of another type ({kind})"
            raise DatasetError(m, f"{what} must be a single-channel 16-bit PNG, this is {kind_text}")
        _check_size(m, what, (w, h), camera)
        found.append(m)
    return tuple(found)


def load_sequence(root: str | os.PathLike) -> Sequence:
    """Load and validate a sequence folder; raise DatasetError on the first bad input.

    Image and mask headers are checked (size, type, truncation) without decoding pixels;
    ``check_sequence`` decodes everything.
    """
    root = Path(root)
    state = entry_state(root)
    if state != "dir":
        raise DatasetError(root, "sequence folder does not exist" if state == "missing" else _FOLDER_PROBLEM[state])
    camera = read_camera(root / "camera.json")
    stamps, poses = read_tum(root / "poses.txt")
    images = list_images(root / "images")
    if not images:
        raise DatasetError(root / "images", "no PNG or JPEG images")
    if len(images) != len(poses):
        raise DatasetError(root / "poses.txt", f"{len(poses)} poses for {len(images)} images in images/")
    for p in images:
        w, h, _ = image_header_size(p)
        _check_size(p, "image", (w, h), camera)
    gt = read_groundtruth(root / "groundtruth.json") if _present(root / "groundtruth.json") else None
    gt_poses = None
    if _present(root / "groundtruth_poses.txt"):
        _, gt_poses = read_tum(root / "groundtruth_poses.txt")
        if len(gt_poses) != len(images):
            raise DatasetError(root / "groundtruth_poses.txt", f"{len(gt_poses)} poses for {len(images)} images")
    masks = _per_image_png16(root, "masks", "mask", images, camera) if _present(root / "masks") else None
    depth = _per_image_png16(root, "depth", "depth image", images, camera) if _present(root / "depth") else None
    meta = read_metadata(root / "simulation.json") if _present(root / "simulation.json") else {}
    imported = read_metadata(root / "import.json") if _present(root / "import.json") else {}
    return Sequence(root, camera, stamps, poses, tuple(images), gt, gt_poses, masks, meta, depth, imported)


def open_stream(root: str | os.PathLike) -> Sequence:
    """A sequence folder to replay frame by frame: camera.json, poses.txt and the image list are read and
    checked as ``load_sequence`` does, but neither the images' headers nor the timestamps' order: a stream
    finds a bad frame when it comes to it (``Sequence.image`` names the file). Masks, depth and ground
    truth are not read."""
    root = Path(root)
    state = entry_state(root)
    if state != "dir":
        raise DatasetError(root, "sequence folder does not exist" if state == "missing" else _FOLDER_PROBLEM[state])
    camera = read_camera(root / "camera.json")
    stamps, poses = read_tum(root / "poses.txt", monotonic=False)
    images = list_images(root / "images")
    if not images:
        raise DatasetError(root / "images", "no PNG or JPEG images")
    if len(images) != len(poses):
        raise DatasetError(root / "poses.txt", f"{len(poses)} poses for {len(images)} images in images/")
    return Sequence(root, camera, stamps, poses, tuple(images))


def check_sequence(seq: Sequence, progress: bool = False) -> None:
    """Decode every image and mask completely (truncated JPEG scans included); masks may only
    hold ids listed in groundtruth.json."""
    known = np.unique(seq.groundtruth.ids()) if seq.groundtruth is not None else None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seq), desc="decoding", unit="frame", leave=False)
    try:
        for i in range(len(seq)):
            _verify_image(seq.image_paths[i], seq.camera, mask=False)
            if seq.mask_paths is not None:
                m = _verify_image(seq.mask_paths[i], seq.camera, mask=True)
                if known is not None:
                    ids = np.flatnonzero(np.bincount(m.ravel()))
                    bad = ids[(ids != 0) & ~np.isin(ids, known)]
                    if len(bad):
                        raise DatasetError(seq.mask_paths[i], f"object ids {bad[:5].tolist()} are not in groundtruth.json")
            if seq.depth_paths is not None:
                _verify_image(seq.depth_paths[i], seq.camera, mask=True, what="depth image")
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:  # cleared before the caller reports a refusal on the same terminal
            bar.close()


# ----------------------------------------------------------------------------- summary

def path_length(poses: np.ndarray) -> float:
    p = poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def drift_statistics(seq: Sequence) -> dict | None:
    """Odometry error against ground truth, odometry placed in the world with T_world_odom."""
    if seq.groundtruth is None or seq.groundtruth_poses is None:
        return None
    est = seq.groundtruth.T_world_odom[None] @ seq.poses
    gt = seq.groundtruth_poses
    err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    rel = np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3]
    rpy_est, rpy_gt = roll_pitch_yaw(est[:, :3, :3]), roll_pitch_yaw(gt[:, :3, :3])
    yaw_err = np.degrees(np.abs(wrap_angle(rpy_est[:, 2] - rpy_gt[:, 2])))
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    length = path_length(gt)
    return {"final_position_error_m": float(err[-1]), "max_position_error_m": float(err.max()),
            "final_yaw_error_deg": float(yaw_err[-1]), "max_rotation_error_deg": float(ang.max()),
            "final_error_percent_of_path": float(100 * err[-1] / length) if length > 0 else 0.0}


def _printable(value: object, limit: int = 60) -> str:
    """A metadata value as one short printable line (control characters and lone surrogates escaped)."""
    if isinstance(value, (dict, list)):
        return "?"
    text = value if isinstance(value, str) else str(value)
    shown = "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text[:limit])
    return shown + (" ..." if len(text) > limit else "")


def summary(seq: Sequence) -> str:
    c = seq.camera
    duration = float(seq.timestamps[-1] - seq.timestamps[0])
    lines = [f"sequence     {shown_path(seq.root)}",
             f"frames       {len(seq)}  ({duration:.1f} s, {len(seq) / duration if duration > 0 else 0:.1f} Hz)",
             f"image size   {c.width} x {c.height}, fx {c.fx:.1f} fy {c.fy:.1f} cx {c.cx:.1f} cy {c.cy:.1f}"
             + (f", distortion {list(c.distortion)}" if c.distortion else ""),
             f"path length  {path_length(seq.poses):.2f} m (odometry)"]
    tilt = np.degrees(np.arccos(np.clip(-seq.poses[:, 2, 2], -1, 1)))
    lines.append(f"camera tilt  {np.median(tilt):.1f} deg off nadir (median)")
    if seq.groundtruth is not None:
        labels: dict[str, int] = {}
        for o in seq.groundtruth.objects:
            labels[o.label] = labels.get(o.label, 0) + 1
        top = ", ".join(f"{k} {v}" for k, v in sorted(labels.items(), key=lambda kv: -kv[1]))
        lines.append(f"objects      {len(seq.groundtruth.objects)}" + (f": {top}" if top else ""))
    else:
        lines.append("objects      no groundtruth.json")
    d = drift_statistics(seq)
    if d is not None:
        lines.append(f"drift        final {d['final_position_error_m']:.3f} m "
                     f"({d['final_error_percent_of_path']:.2f} % of path), max {d['max_position_error_m']:.3f} m, "
                     f"final yaw {d['final_yaw_error_deg']:.2f} deg")
    lines.append(f"masks        {'yes' if seq.mask_paths is not None else 'no'}")
    lines.append(f"depth        {'yes' if seq.depth_paths is not None else 'no'}"
                 + (f" ({c.depth_scale or DEFAULT_DEPTH_SCALE:g} units per metre)" if seq.depth_paths is not None else ""))
    if seq.imported:
        lines.append("imported     " + ", ".join(f"{key} {_printable(seq.imported.get(key))}"
                                                 for key in ("format", "source", "frames_kept", "frames_dropped")))
    if seq.meta:
        m = seq.meta
        lines.append("simulated    " + ", ".join(f"{key} {_printable(m.get(key))}"
                                                 for key in ("scene", "camera", "season", "trajectory", "seed")))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- writing

def write_camera(path: Path, camera: Camera) -> None:
    atomic_write_text(path, json.dumps(camera.to_json(), indent=2) + "\n")


def write_groundtruth(path: Path, T_world_odom: np.ndarray, objects: list[GroundTruthObject]) -> None:
    data = {"T_world_odom": [[float(x) for x in row] for row in T_world_odom],
            "objects": [{"id": o.id, "center": [round(float(x), 6) for x in o.center],
                         "size": [round(float(x), 6) for x in o.size], "label": o.label} for o in objects]}
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
