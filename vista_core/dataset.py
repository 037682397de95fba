"""The sequence layout: reading, validating and writing it.

::

    <sequence>/
      camera.json            {"model": "pinhole", "width", "height", "fx", "fy", "cx", "cy",
                              "distortion": [k1, k2, p1, p2, k3] (optional, OpenCV order)}
      poses.txt              TUM: "timestamp tx ty tz qx qy qz qw" per image, camera-to-odometry
      images/                one PNG or JPEG per pose line, matched by sorted file name
      groundtruth.json       optional: {"T_world_odom": 4x4, "objects": [{"id", "center", "size", "label"}]}
      groundtruth_poses.txt  optional: camera-to-world poses, TUM, one line per image
      masks/                 optional: 16-bit PNG per image (same stem), pixel = object id, 0 = none

Every refusal is a DatasetError whose message starts with the file (and line) at fault.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vista_core.geometry import make_pose, matrix_to_quat, quat_to_matrix
from vista_core.errors import VistaError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
QUAT_NORM_TOLERANCE = 1e-2  # deviations below this are normalised, above it refused


class DatasetError(VistaError):
    """Bad input in a sequence folder; ``str()`` names the file and, for text, the line."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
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

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        d = {"model": "pinhole", "width": self.width, "height": self.height,
             "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.distortion:
            d["distortion"] = list(self.distortion)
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

    def __len__(self) -> int:
        return len(self.image_paths)

    def image(self, index: int) -> np.ndarray:
        """Frame ``index`` as an RGB uint8 array (H, W, 3)."""
        import cv2
        path = self.image_paths[index]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(path, "cannot decode image")
        if bgr.shape[:2] != (self.camera.height, self.camera.width):
            raise DatasetError(path, f"image is {bgr.shape[1]}x{bgr.shape[0]}, camera.json says "
                                     f"{self.camera.width}x{self.camera.height}")
        return bgr[:, :, ::-1].copy()

    def mask(self, index: int) -> np.ndarray:
        """Ground-truth object ids of frame ``index`` (H, W) uint16."""
        import cv2
        if self.mask_paths is None:
            raise DatasetError(self.root / "masks", "this sequence has no masks")
        path = self.mask_paths[index]
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise DatasetError(path, "cannot decode mask")
        if m.dtype != np.uint16 or m.ndim != 2:
            raise DatasetError(path, f"mask must be a single-channel 16-bit PNG, got {m.dtype} with shape {m.shape}")
        if m.shape != (self.camera.height, self.camera.width):
            raise DatasetError(path, f"mask is {m.shape[1]}x{m.shape[0]}, camera.json says "
                                     f"{self.camera.width}x{self.camera.height}")
        return m


# ----------------------------------------------------------------------------- camera.json

def _number(path: Path, data: dict, key: str, positive: bool = False) -> float:
    if key not in data:
        raise DatasetError(path, f"field '{key}' is missing")
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DatasetError(path, f"field '{key}' must be a number, got {v!r}")
    if not math.isfinite(v):
        raise DatasetError(path, f"field '{key}' is not finite")
    if positive and v <= 0:
        raise DatasetError(path, f"field '{key}' must be positive, got {v}")
    return float(v)


def read_camera(path: str | os.PathLike) -> Camera:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(path, "file is missing") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"invalid JSON: {exc.msg}", exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read: {exc}") from None
    if not isinstance(data, dict):
        raise DatasetError(path, "top level must be an object")
    model = data.get("model", "pinhole")
    if model != "pinhole":
        raise DatasetError(path, f"camera model {model!r} is not supported (only 'pinhole')")
    w, h = _number(path, data, "width", True), _number(path, data, "height", True)
    if w != int(w) or h != int(h):
        raise DatasetError(path, "width and height must be whole numbers")
    dist = data.get("distortion", [])
    if dist is None:
        dist = []
    if not isinstance(dist, list) or len(dist) not in (0, 4, 5) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in dist):
        raise DatasetError(path, "field 'distortion' must be a list of 4 or 5 finite numbers [k1, k2, p1, p2, k3]")
    return Camera(int(w), int(h), _number(path, data, "fx", True), _number(path, data, "fy", True),
                  _number(path, data, "cx"), _number(path, data, "cy"), tuple(float(x) for x in dist))


# ----------------------------------------------------------------------------- TUM poses

def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and camera-to-frame poses (N, 4, 4) from a TUM trajectory file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(path, "file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read: {exc}") from None
    stamps, rows = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise DatasetError(path, f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(parts)}", lineno)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(path, "non-numeric value", lineno) from None
        if not all(math.isfinite(v) for v in vals):
            raise DatasetError(path, "non-finite value", lineno)
        q = np.array(vals[4:])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise DatasetError(path, f"quaternion norm {norm:.4f} is far from 1", lineno)
        if stamps and vals[0] < stamps[-1]:
            raise DatasetError(path, f"timestamp {vals[0]} goes back in time", lineno)
        stamps.append(vals[0])
        rows.append(np.concatenate([vals[1:4], q / norm]))
    if not rows:
        raise DatasetError(path, "no poses")
    arr = np.array(rows)
    return np.array(stamps), make_pose(quat_to_matrix(arr[:, 3:]), arr[:, :3])


def format_tum(timestamps: np.ndarray, poses: np.ndarray, header: str = "") -> str:
    q = matrix_to_quat(poses[:, :3, :3])
    t = poses[:, :3, 3]
    lines = [f"# {header}"] if header else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for ts, ti, qi in zip(timestamps, t, q):
        lines.append(f"{ts:.6f} {ti[0]:.6f} {ti[1]:.6f} {ti[2]:.6f} {qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- groundtruth.json

def read_groundtruth(path: str | os.PathLike) -> GroundTruth:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"invalid JSON: {exc.msg}", exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read: {exc}") from None
    if not isinstance(data, dict) or "T_world_odom" not in data or "objects" not in data:
        raise DatasetError(path, "must be an object with 'T_world_odom' and 'objects'")
    try:
        t = np.array(data["T_world_odom"], dtype=float)
    except (TypeError, ValueError):
        raise DatasetError(path, "'T_world_odom' must be a 4x4 nested list of numbers") from None
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise DatasetError(path, "'T_world_odom' must be a 4x4 nested list of finite numbers")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0 or not np.allclose(t[3], [0, 0, 0, 1]):
        raise DatasetError(path, "'T_world_odom' is not a rigid transform")
    objects, seen = [], set()
    if not isinstance(data["objects"], list):
        raise DatasetError(path, "'objects' must be a list")
    for k, o in enumerate(data["objects"]):
        try:
            oid = o["id"]
            center = [float(x) for x in o["center"]]
            size = [float(x) for x in o["size"]]
            label = str(o.get("label", ""))
        except (TypeError, KeyError, ValueError):
            raise DatasetError(path, f"object {k} needs 'id', 'center' [x,y,z], 'size' [dx,dy,dz]") from None
        if isinstance(oid, bool) or not isinstance(oid, int) or not 1 <= oid <= 65535:
            raise DatasetError(path, f"object {k}: id must be an integer in 1..65535, got {oid!r}")
        if oid in seen:
            raise DatasetError(path, f"object {k}: duplicate id {oid}")
        if len(center) != 3 or len(size) != 3 or not all(math.isfinite(x) for x in center + size):
            raise DatasetError(path, f"object {k}: center and size must be 3 finite numbers each")
        seen.add(oid)
        objects.append(GroundTruthObject(oid, tuple(center), tuple(size), label))
    return GroundTruth(t, tuple(objects))


# ----------------------------------------------------------------------------- image headers

def image_header_size(path: Path) -> tuple[int, int, str]:
    """(width, height, kind) from a PNG or JPEG header; refuses unreadable or truncated files.

    kind is "png8", "png16", "png-other" or "jpeg". Reads only the header and the last bytes.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(64 * 1024)
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 16))
            tail = fh.read()
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc.strerror}") from None
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        if len(head) < 33 or head[12:16] != b"IHDR":
            raise DatasetError(path, "truncated PNG header")
        w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
        if b"IEND" not in tail:
            raise DatasetError(path, "truncated PNG (no IEND chunk)")
        kind = "png16" if (depth == 16 and ctype == 0) else ("png8" if depth == 8 else "png-other")
        return w, h, kind
    if head.startswith(b"\xff\xd8"):
        if not tail.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise DatasetError(path, "truncated JPEG (no end-of-image marker)")
        i = 2
        while i + 9 < len(head):
            if head[i] != 0xFF:
                i += 1
                continue
            marker = head[i + 1]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", head[i + 5:i + 9])
                return w, h, "jpeg"
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg = struct.unpack(">H", head[i + 2:i + 4])[0]
            i += 2 + seg
        raise DatasetError(path, "JPEG without a frame header")
    raise DatasetError(path, "not a PNG or JPEG image")


def _list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DatasetError(folder, "folder is missing")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    return files


# ----------------------------------------------------------------------------- the loader

def load_sequence(root: str | os.PathLike) -> Sequence:
    """Load and validate a sequence folder; raise DatasetError on the first bad input.

    Image and mask headers are checked (size, type, truncation) without decoding pixels;
    ``check_sequence`` decodes everything.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(root, "sequence folder does not exist")
    camera = read_camera(root / "camera.json")
    stamps, poses = read_tum(root / "poses.txt")
    images = _list_images(root / "images")
    if not images:
        raise DatasetError(root / "images", "no PNG or JPEG images")
    if len(images) != len(poses):
        raise DatasetError(root / "poses.txt", f"{len(poses)} poses for {len(images)} images in images/")
    for p in images:
        w, h, _ = image_header_size(p)
        if (w, h) != (camera.width, camera.height):
            raise DatasetError(p, f"image is {w}x{h}, camera.json says {camera.width}x{camera.height}")
    gt = None
    if (root / "groundtruth.json").exists():
        gt = read_groundtruth(root / "groundtruth.json")
    gt_poses = None
    if (root / "groundtruth_poses.txt").exists():
        _, gt_poses = read_tum(root / "groundtruth_poses.txt")
        if len(gt_poses) != len(images):
            raise DatasetError(root / "groundtruth_poses.txt", f"{len(gt_poses)} poses for {len(images)} images")
    masks = None
    if (root / "masks").exists():
        mask_files = {p.stem: p for p in _list_images(root / "masks")}
        masks = []
        for img in images:
            m = mask_files.get(img.stem)
            if m is None:
                raise DatasetError(root / "masks", f"no mask for image {img.name} (expected {img.stem}.png)")
            w, h, kind = image_header_size(m)
            if kind != "png16":
                raise DatasetError(m, "mask must be a single-channel 16-bit PNG")
            if (w, h) != (camera.width, camera.height):
                raise DatasetError(m, f"mask is {w}x{h}, camera.json says {camera.width}x{camera.height}")
            masks.append(m)
        masks = tuple(masks)
    meta = {}
    if (root / "simulation.json").exists():
        try:
            meta = json.loads((root / "simulation.json").read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(root / "simulation.json", f"invalid: {exc}") from None
    return Sequence(root, camera, stamps, poses, tuple(images), gt, gt_poses, masks, meta)


def check_sequence(seq: Sequence, progress: bool = False) -> None:
    """Decode every image and mask; masks may only hold ids listed in groundtruth.json."""
    known = set(int(i) for i in seq.groundtruth.ids()) if seq.groundtruth is not None else None
    rng = range(len(seq))
    if progress:
        from tqdm import tqdm
        rng = tqdm(rng, desc="decoding", unit="frame", leave=False)
    for i in rng:
        seq.image(i)
        if seq.mask_paths is not None:
            m = seq.mask(i)
            if known is not None:
                ids = np.unique(m)
                bad = [int(x) for x in ids if x != 0 and int(x) not in known]
                if bad:
                    raise DatasetError(seq.mask_paths[i], f"object ids {bad[:5]} are not in groundtruth.json")


# ----------------------------------------------------------------------------- summary

def path_length(poses: np.ndarray) -> float:
    p = poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def drift_statistics(seq: Sequence) -> dict | None:
    """Odometry error against ground truth, odometry placed in the world with T_world_odom."""
    if seq.groundtruth is None or seq.groundtruth_poses is None:
        return None
    from vista_core.geometry import roll_pitch_yaw, wrap_angle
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


def summary(seq: Sequence) -> str:
    c = seq.camera
    duration = float(seq.timestamps[-1] - seq.timestamps[0])
    lines = [f"sequence     {seq.root}",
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
        lines.append(f"objects      {len(seq.groundtruth.objects)}: {top}")
    else:
        lines.append("objects      no groundtruth.json")
    d = drift_statistics(seq)
    if d is not None:
        lines.append(f"drift        final {d['final_position_error_m']:.3f} m "
                     f"({d['final_error_percent_of_path']:.2f} % of path), max {d['max_position_error_m']:.3f} m, "
                     f"final yaw {d['final_yaw_error_deg']:.2f} deg")
    lines.append(f"masks        {'yes' if seq.mask_paths is not None else 'no'}")
    if seq.meta:
        m = seq.meta
        lines.append(f"simulated    scene {m.get('scene')}, camera {m.get('camera')}, season {m.get('season')}, "
                     f"trajectory {m.get('trajectory')}, seed {m.get('seed')}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- writing

def write_camera(path: Path, camera: Camera) -> None:
    from vista_core.io_utils import atomic_write_text
    atomic_write_text(path, json.dumps(camera.to_json(), indent=2) + "\n")


def write_groundtruth(path: Path, T_world_odom: np.ndarray, objects: list[GroundTruthObject]) -> None:
    from vista_core.io_utils import atomic_write_text
    data = {"T_world_odom": [[float(x) for x in row] for row in T_world_odom],
            "objects": [{"id": o.id, "center": [round(float(x), 6) for x in o.center],
                         "size": [round(float(x), 6) for x in o.size], "label": o.label} for o in objects]}
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
