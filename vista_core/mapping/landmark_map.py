"""The landmark map: per object its position μ and covariance Σ in the odometry frame.

Binary file ``map.vmap`` (little-endian), loaded without pickle and checked on load::

    8 bytes   magic "VISTAMAP"
    u32       format version (1)
    u32       header length H
    H bytes   header, UTF-8 JSON: {"count": N, "frame": "odometry", ...metadata}
    N x 56    records: id u32, track u32, first_frame u32, last_frame u32, n_obs u16,
              flags u16, mu 3 x f32 (m), cov 6 x f32 (m², xx xy xz yy yz zz)
    u32       CRC-32 of everything before it

56 bytes per landmark plus a header of a few hundred bytes.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vista_core.errors import VistaError

MAGIC = b"VISTAMAP"
VERSION = 1
RECORD = np.dtype([("id", "<u4"), ("track", "<u4"), ("first_frame", "<u4"), ("last_frame", "<u4"),
                   ("n_obs", "<u2"), ("flags", "<u2"), ("mu", "<f4", (3,)), ("cov", "<f4", (6,))])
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

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, keep: np.ndarray) -> "LandmarkMap":
        return LandmarkMap(self.ids[keep], self.mu[keep], self.cov[keep], self.n_obs[keep], self.track[keep],
                           self.first_frame[keep], self.last_frame[keep], dict(self.meta))


def to_bytes(m: LandmarkMap) -> bytes:
    rec = np.zeros(len(m), RECORD)
    rec["id"], rec["track"] = m.ids, m.track
    rec["first_frame"], rec["last_frame"] = m.first_frame, m.last_frame
    rec["n_obs"] = np.minimum(m.n_obs, 65535)
    rec["mu"] = m.mu
    rec["cov"] = m.cov[:, _TRI[0], _TRI[1]] if len(m) else np.zeros((0, 6))
    header = json.dumps({**m.meta, "count": len(m), "frame": "odometry"}, sort_keys=True).encode()
    body = MAGIC + struct.pack("<II", VERSION, len(header)) + header + rec.tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def from_bytes(data: bytes, path: str | os.PathLike = "<bytes>") -> LandmarkMap:
    def fail(msg: str) -> MapFormatError:
        return MapFormatError(f"{path}: {msg}")

    if len(data) < len(MAGIC) + 12 or data[:len(MAGIC)] != MAGIC:
        raise fail("not a VISTA map file (bad magic)")
    version, hlen = struct.unpack_from("<II", data, len(MAGIC))
    if version != VERSION:
        raise fail(f"map format version {version} is not supported (expected {VERSION})")
    start = len(MAGIC) + 8
    if start + hlen + 4 > len(data):
        raise fail("truncated header")
    (crc,) = struct.unpack_from("<I", data, len(data) - 4)
    if zlib.crc32(data[:-4]) != crc:
        raise fail("checksum mismatch: the file is damaged or was modified")
    try:
        header = json.loads(data[start:start + hlen].decode("utf-8"))
        count = int(header["count"])
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise fail("header is not valid JSON with a count") from None
    body = data[start + hlen:-4]
    if len(body) != count * RECORD.itemsize:
        raise fail(f"expected {count} records ({count * RECORD.itemsize} bytes), found {len(body)} bytes")
    rec = np.frombuffer(body, RECORD)
    mu = rec["mu"].astype(float)
    cov = np.zeros((count, 3, 3))
    cov[:, _TRI[0], _TRI[1]] = rec["cov"]
    cov[:, _TRI[1], _TRI[0]] = rec["cov"]
    if not np.all(np.isfinite(mu)) or not np.all(np.isfinite(cov)):
        raise fail("non-finite positions or covariances")
    if count and np.min(np.linalg.eigvalsh(cov)) <= 0:
        bad = int(np.argmin(np.linalg.eigvalsh(cov).min(1)))
        raise fail(f"covariance of landmark {int(rec['id'][bad])} is not positive definite")
    if len(np.unique(rec["id"])) != count:
        raise fail("duplicate landmark ids")
    meta = {k: v for k, v in header.items() if k not in ("count", "frame")}
    return LandmarkMap(rec["id"].astype(np.uint32), mu, cov, rec["n_obs"].astype(np.int64),
                       rec["track"].astype(np.int64), rec["first_frame"].astype(np.int64),
                       rec["last_frame"].astype(np.int64), meta)


def save(m: LandmarkMap, path: str | os.PathLike) -> int:
    """Write atomically; returns the file size in bytes."""
    from vista_core.io_utils import atomic_write_bytes
    data = to_bytes(m)
    atomic_write_bytes(path, data)
    return len(data)


def load(path: str | os.PathLike) -> LandmarkMap:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MapFormatError(f"{path}: map file is missing") from None
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read: {exc.strerror}") from None
    return from_bytes(data, path)


# ----------------------------------------------------------------------------- exports

def export_ply(m: LandmarkMap, path: str | os.PathLike) -> None:
    """Landmark positions as a PLY point cloud."""
    import trimesh
    from vista_core.io_utils import atomic_write_bytes
    cloud = trimesh.PointCloud(m.mu if len(m) else np.zeros((0, 3)))
    atomic_write_bytes(path, cloud.export(file_type="ply"))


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
    from vista_core.geometry import matrix_to_quat
    cov = np.asarray(cov, float).reshape(-1, 3, 3)
    if len(cov) == 0:
        return np.zeros((0, 4)), np.zeros((0, 3))
    w, v = np.linalg.eigh(cov)
    v = v * np.where(np.linalg.det(v) < 0, -1.0, 1.0)[:, None, None]  # a proper rotation
    xyzw = matrix_to_quat(v)
    return xyzw[:, [3, 0, 1, 2]], k_sigma * np.sqrt(np.clip(w, 0, None))


def export_ellipsoids_glb(m: LandmarkMap, path: str | os.PathLike, k_sigma: float = 2.0) -> None:
    """Covariance ellipsoids (k-sigma) as one GLB mesh."""
    import trimesh
    from vista_core.io_utils import atomic_write_bytes
    if len(m) == 0:
        data = trimesh.Scene().export(file_type="glb")
    else:
        v, f = ellipsoid_mesh(m.mu, m.cov, k_sigma)
        data = trimesh.Trimesh(v, f, process=False).export(file_type="glb")
    atomic_write_bytes(path, data)
