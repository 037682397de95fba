"""The landmark map: per object its position μ and covariance Σ in the odometry frame.

Binary file ``map.vmap`` (little-endian), loaded without pickle and checked on load::

    8 bytes   magic "VISTAMAP"
    u32       format version (2; version 1 files are still read)
    u32       header length H
    H bytes   header, UTF-8 JSON: {"count": N, "frame": "odometry", ...metadata}
    N x 60    records: id u32, track u32, first_frame u32, last_frame u32, n_obs u16,
              flags u16, mu 3 x f32 (m), cov 6 x f32 (m², xx xy xz yy yz zz),
              size f32 (m: the object's size from its masks and depth; NaN when unknown)
    u32       CRC-32 of everything before it

60 bytes per landmark plus a header of a few hundred bytes. Version 1 records are the
same without ``size`` (56 bytes); such maps load with every size unknown.

Loading checks, in this order, and refuses the file (``MapFormatError`` naming it) unless:
the file is a regular file of at most ``MAX_FILE_BYTES``; magic and version match; the
header length fits the file and is at most ``MAX_HEADER_BYTES``; the CRC-32 matches; the
header is a JSON object (nested at most ``MAX_JSON_DEPTH`` levels) whose ``count`` is an
integer >= 0 (not a bool, float or string) matching the records' length, whose ``frame``
is "odometry", whose ``sequence`` (if present) is a string and ``camera_tilt_deg`` (if
present) a finite number in [0, 180]; and every record is plausible (the CRC only
proves the file was not damaged, not that its writer was sane):

* ids are >= 1 and unique; source track ids are unique;
* first_frame <= last_frame; n_obs >= 1; flags (reserved) are 0;
* μ is finite with |μ| <= ``MAX_ABS_POSITION`` (1e6 m) per axis;
* Σ is finite with every eigenvalue in [``MIN_COV_EIGENVALUE``, ``MAX_COV_EIGENVALUE``]
  = [1e-12, 1e8] m² (a standard deviation of 1 µm to 10 km);
* the size is NaN (unknown) or finite in (0, ``MAX_ABS_POSITION``] m.

``vista_core.mapping.runs.load_run`` adds that no landmark is seen after the run's last frame.
"""

from __future__ import annotations

import hashlib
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
from vista_core.data.files import MAX_JSON_DEPTH, atomic_write_bytes, parse_json, read_bytes, short
from vista_core.data.geometry import matrix_to_quat

MAGIC = b"VISTAMAP"
VERSION = 2
# 256 MiB: over four million landmarks; the header holds metadata of a few hundred bytes
MAX_FILE_BYTES = 256 << 20
MAX_HEADER_BYTES = 1 << 20
# plausibility bounds of a record (m, m²); see the module docstring
MAX_ABS_POSITION = 1e6
MIN_COV_EIGENVALUE = 1e-12
MAX_COV_EIGENVALUE = 1e8
RECORD_V1 = np.dtype([("id", "<u4"), ("track", "<u4"), ("first_frame", "<u4"), ("last_frame", "<u4"),
                      ("n_obs", "<u2"), ("flags", "<u2"), ("mu", "<f4", (3,)), ("cov", "<f4", (6,))])
RECORD = np.dtype(RECORD_V1.descr + [("size", "<f4")])
RECORDS = {1: RECORD_V1, 2: RECORD}
_TRI = (np.array([0, 0, 0, 1, 1, 2]), np.array([0, 1, 2, 1, 2, 2]))


class MapFormatError(VistaError):
    """A map file is unreadable, damaged or tampered with; the message names the file."""


@dataclass(frozen=True)
class LandmarkMap:
    ids: np.ndarray          # (N,) uint32
    mu: np.ndarray           # (N, 3) float64, odometry frame (m)
    cov: np.ndarray          # (N, 3, 3) float64 (m²)
    n_obs: np.ndarray        # (N,) detections behind each landmark
    track: np.ndarray        # (N,) source track id
    first_frame: np.ndarray  # (N,)
    last_frame: np.ndarray   # (N,)
    meta: dict = field(default_factory=dict)
    size: np.ndarray | None = None  # (N,) object size (m), NaN when unknown; None: no sizes at all

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def sizes(self) -> np.ndarray:
        """Per landmark its object size (m), NaN when unknown."""
        return np.full(len(self), np.nan) if self.size is None else self.size

    @property
    def sigma_max(self) -> np.ndarray:
        """Per landmark its largest standard deviation (m), along the covariance's longest axis."""
        if len(self) == 0:
            return np.zeros(0)
        return np.sqrt(np.clip(np.linalg.eigvalsh(self.cov)[:, -1], 0.0, None))

    def subset(self, keep: np.ndarray) -> "LandmarkMap":
        return LandmarkMap(self.ids[keep], self.mu[keep], self.cov[keep], self.n_obs[keep], self.track[keep],
                           self.first_frame[keep], self.last_frame[keep], dict(self.meta),
                           None if self.size is None else self.size[keep])


def to_bytes(m: LandmarkMap) -> bytes:
    rec = np.zeros(len(m), RECORD)
    rec["id"], rec["track"] = m.ids, m.track
    rec["first_frame"], rec["last_frame"] = m.first_frame, m.last_frame
    rec["n_obs"] = np.minimum(m.n_obs, 65535)
    rec["mu"] = m.mu
    rec["cov"] = m.cov[:, _TRI[0], _TRI[1]] if len(m) else np.zeros((0, 6))
    rec["size"] = m.sizes
    header = json.dumps({**m.meta, "count": len(m), "frame": "odometry"}, sort_keys=True).encode()
    body = MAGIC + struct.pack("<II", VERSION, len(header)) + header + rec.tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def _number(value: object) -> bool:
    """A JSON number that is finite (bools are not numbers here)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_header(header: object, fail: Callable[[str], MapFormatError]) -> int:
    """The record count of a parsed header; raises ``fail(message)`` unless the header is well formed."""
    if not isinstance(header, dict):
        raise fail("header is not a JSON object")
    count = header.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise fail(f"header count must be an integer >= 0, got {short(repr(count), 40)}")
    if header.get("frame") != "odometry":
        raise fail(f"header frame must be \"odometry\", got {short(repr(header.get('frame')), 40)}")
    if "sequence" in header and not isinstance(header["sequence"], str):
        raise fail("header sequence must be a string")
    tilt = header.get("camera_tilt_deg", 0.0)
    if not _number(tilt) or not 0.0 <= tilt <= 180.0:
        raise fail(f"header camera_tilt_deg must be a number in [0, 180], got {short(repr(tilt), 40)}")
    return count


def _check_records(rec: np.ndarray, mu: np.ndarray, cov: np.ndarray,
                   fail: Callable[[str], MapFormatError]) -> None:
    """Raise ``fail(message)`` naming the first implausible landmark (bounds in the module docstring)."""
    ids = rec["id"]

    def first(bad: np.ndarray, what: str) -> None:
        if np.any(bad):
            k = int(np.argmax(bad))
            raise fail(f"landmark {int(ids[k])}: {what}")

    first(ids == 0, "id 0 (ids start at 1)")
    uniq, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        raise fail(f"duplicate landmark ids (e.g. {int(uniq[np.argmax(counts > 1)])})")
    tracks, counts = np.unique(rec["track"], return_counts=True)
    if np.any(counts > 1):
        raise fail(f"two landmarks from the same track (e.g. track {int(tracks[np.argmax(counts > 1)])})")
    first(rec["first_frame"] > rec["last_frame"], "first frame after last frame")
    first(rec["n_obs"] == 0, "no observations")
    first(rec["flags"] != 0, "reserved flags are not 0")
    first(~np.all(np.isfinite(mu), axis=1) | ~np.all(np.isfinite(cov), axis=(1, 2)),
          "non-finite position or covariance")
    first(np.any(np.abs(mu) > MAX_ABS_POSITION, axis=1),
          f"position beyond {MAX_ABS_POSITION:g} m")
    if "size" in rec.dtype.names:
        size = rec["size"].astype(float)
        first(~np.isnan(size) & ~((size > 0) & (size <= MAX_ABS_POSITION)), "size not in (0, 1e6] m nor unknown")
    eig = np.linalg.eigvalsh(cov) if len(cov) else np.zeros((0, 3))
    if np.any(eig[:, 0] <= 0):
        k = int(np.argmax(eig[:, 0] <= 0))
        raise fail(f"covariance of landmark {int(ids[k])} is not positive definite")
    bad = (eig[:, 0] < MIN_COV_EIGENVALUE) | (eig[:, 2] > MAX_COV_EIGENVALUE)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise fail(f"covariance of landmark {int(ids[k])} has eigenvalues {eig[k, 0]:.3g} to {eig[k, 2]:.3g} m², "
                   f"outside [{MIN_COV_EIGENVALUE:g}, {MAX_COV_EIGENVALUE:g}] m²")


def from_bytes(data: bytes, path: str | os.PathLike = "<bytes>") -> LandmarkMap:
    """The map in ``data`` (the bytes of a map.vmap), after every check of the module docstring."""
    def fail(msg: str) -> MapFormatError:
        return MapFormatError(f"{path}: {msg}")

    if len(data) < len(MAGIC) + 12 or data[:len(MAGIC)] != MAGIC:
        raise fail("not a VISTA map file (bad magic)")
    version, hlen = struct.unpack_from("<II", data, len(MAGIC))
    if version not in RECORDS:
        raise fail(f"map format version {version} is not supported (expected 1 or {VERSION})")
    record = RECORDS[version]
    start = len(MAGIC) + 8
    if start + hlen + 4 > len(data):
        raise fail("truncated header")
    if hlen > MAX_HEADER_BYTES:
        raise fail(f"header of {hlen} bytes is longer than the {MAX_HEADER_BYTES} allowed")
    (crc,) = struct.unpack_from("<I", data, len(data) - 4)
    if zlib.crc32(data[:-4]) != crc:
        raise fail("checksum mismatch: the file is damaged or was modified")
    header = parse_json(data[start:start + hlen], lambda msg: fail(f"header: {msg}"), MAX_JSON_DEPTH)
    count = _check_header(header, fail)
    body = data[start + hlen:-4]
    if len(body) != count * record.itemsize:
        raise fail(f"expected {count} records ({count * record.itemsize} bytes), found {len(body)} bytes")
    rec = np.frombuffer(body, record)
    with np.errstate(invalid="ignore"):  # signalling NaNs warn when widened; they are refused below
        mu = rec["mu"].astype(float)
        cov = np.zeros((count, 3, 3))
        cov[:, _TRI[0], _TRI[1]] = rec["cov"]
        cov[:, _TRI[1], _TRI[0]] = rec["cov"]
    _check_records(rec, mu, cov, fail)
    meta = {k: v for k, v in header.items() if k not in ("count", "frame")}
    size = rec["size"].astype(float) if "size" in rec.dtype.names else None
    return LandmarkMap(rec["id"].astype(np.uint32), mu, cov, rec["n_obs"].astype(np.int64),
                       rec["track"].astype(np.int64), rec["first_frame"].astype(np.int64),
                       rec["last_frame"].astype(np.int64), meta, size)


def save(m: LandmarkMap, path: str | os.PathLike) -> int:
    """Write atomically; returns the file size in bytes."""
    data = to_bytes(m)
    atomic_write_bytes(path, data)
    return len(data)


def load(path: str | os.PathLike) -> LandmarkMap:
    """The map file at ``path``; anything ``from_bytes`` or ``data.files.read_bytes`` refuses is a MapFormatError."""
    path = Path(path)
    data = read_bytes(path, MAX_FILE_BYTES, lambda msg: MapFormatError(f"{path}: {msg}"))
    return from_bytes(data, path)


# ----------------------------------------------------------------------------- exports

EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
             b"property float z\nend_header\n")


def export_ply(m: LandmarkMap, path: str | os.PathLike) -> None:
    """Landmark positions as a PLY point cloud (no vertices for an empty map)."""
    if len(m) == 0:   # trimesh cannot write an empty cloud: the same header with no vertex
        atomic_write_bytes(path, EMPTY_PLY)
        return
    import trimesh
    atomic_write_bytes(path, trimesh.PointCloud(m.mu).export(file_type="ply"))


def ellipsoid_mesh(mu: np.ndarray, cov: np.ndarray, k_sigma: float = 2.0, subdivisions: int = 1
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of all k-sigma covariance ellipsoids: (vertices (N*V, 3), faces (N*F, 3))."""
    import trimesh
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    sv, sf = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    w, v = np.linalg.eigh(cov)
    axes = v * (k_sigma * np.sqrt(np.clip(w, 0, None)))[:, None, :]     # (N, 3, 3)
    verts = np.einsum("nij,vj->nvi", axes, sv) + mu[:, None, :]
    faces = (sf[None] + (np.arange(len(mu)) * len(sv))[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def ellipsoid_instances(cov: np.ndarray, k_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Per landmark, the rotation (wxyz quaternion, (N, 4)) and per-axis radii ((N, 3), m) that
    turn a unit sphere into its k-sigma covariance ellipsoid."""
    cov = np.asarray(cov, float).reshape(-1, 3, 3)
    if len(cov) == 0:
        return np.zeros((0, 4)), np.zeros((0, 3))
    w, v = np.linalg.eigh(cov)
    v = v * np.where(np.linalg.det(v) < 0, -1.0, 1.0)[:, None, None]  # a proper rotation
    xyzw = matrix_to_quat(v)
    return xyzw[:, [3, 0, 1, 2]], k_sigma * np.sqrt(np.clip(w, 0, None))


def export_ellipsoids_glb(m: LandmarkMap, path: str | os.PathLike, k_sigma: float = 2.0) -> None:
    """Covariance ellipsoids (k-sigma) as one GLB mesh."""
    if len(m) == 0:   # trimesh cannot export an empty scene
        atomic_write_bytes(path, empty_glb())
        return
    import trimesh
    v, f = ellipsoid_mesh(m.mu, m.cov, k_sigma)
    atomic_write_bytes(path, trimesh.Trimesh(v, f, process=False).export(file_type="glb"))


def empty_glb() -> bytes:
    """A binary glTF 2.0 file with one scene and nothing in it."""
    doc = json.dumps({"asset": {"version": "2.0", "generator": "vista"}, "scene": 0, "scenes": [{"nodes": []}]},
                     separators=(",", ":")).encode()
    doc += b" " * (-len(doc) % 4)   # chunks are 4-byte aligned, JSON padded with spaces
    chunk = struct.pack("<I4s", len(doc), b"JSON") + doc
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunk)) + chunk


def map_digest(path: str | os.PathLike) -> str:
    """Digest of a map's landmarks (not its header, which names the source sequence's path)."""
    m = load(path)
    h = hashlib.sha256()
    for arr in (m.ids, m.mu, m.cov, m.n_obs, m.track, m.first_frame, m.last_frame, m.sizes):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()
