"""Forgers of hostile files for the loader tests: maps with recomputed CRCs, npz files with
chosen arrays, raw zip archives with chosen declared sizes, and deflate bombs."""

from __future__ import annotations

import io
import json
import struct
import zlib
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.mapping import landmark_map as LM


# ----------------------------------------------------------------------------- map.vmap

def split_map(data: bytes) -> tuple[bytes, np.ndarray]:
    """(header bytes, records) of a valid map file."""
    (hlen,) = struct.unpack_from("<I", data, 12)
    header = data[16:16 + hlen]
    return header, np.frombuffer(data[16 + hlen:-4], LM.RECORD).copy()


def join_map(header: bytes, records: bytes | np.ndarray, version: int = LM.VERSION,
             hlen: int | None = None, crc: bool = True) -> bytes:
    """A map file from its parts; the CRC recomputed (so only the semantic checks can catch it)."""
    rec = records.tobytes() if isinstance(records, np.ndarray) else records
    body = LM.MAGIC + struct.pack("<II", version, len(header) if hlen is None else hlen) + header + rec
    return body + struct.pack("<I", zlib.crc32(body) if crc else 0)


def forge_map(path: Path, header: Callable[[dict], object] | None = None,
              records: Callable[[np.ndarray], None] | None = None, raw_header: bytes | None = None) -> None:
    """Rewrite the map at ``path``: ``header(dict)`` returns the new header value (dumped as JSON),
    ``records(rec)`` edits the records in place, ``raw_header`` replaces the header bytes."""
    head, rec = split_map(path.read_bytes())
    if header is not None:
        head = json.dumps(header(json.loads(head))).encode()
    if raw_header is not None:
        head = raw_header
    if records is not None:
        records(rec)
    path.write_bytes(join_map(head, rec))


# ----------------------------------------------------------------------------- npz

def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a trusted npz file."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def rewrite_npz(path: Path, edit: Callable[[dict[str, np.ndarray]], None], compressed: bool = True) -> None:
    """Rewrite an npz file after ``edit`` changed its dict of arrays in place (object arrays pickle)."""
    arrays = read_arrays(path)
    edit(arrays)
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    path.write_bytes(buf.getvalue())


def npy_header(descr: str, shape: tuple[int, ...], fortran: bool = False) -> bytes:
    """An npy version 1.0 header as numpy writes it."""
    text = "{'descr': %r, 'fortran_order': %r, 'shape': %r, }" % (descr, fortran, shape)
    pad = (64 - (10 + len(text) + 1) % 64) % 64
    text = text + " " * pad + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin1")


def zero_bomb(header: bytes, nbytes: int, chunk: int = 1 << 20) -> tuple[bytes, int, int]:
    """(raw deflate stream, CRC-32, size) of ``header`` + ``nbytes`` zeros, built cheaply: after a
    full flush the compressed form of a zero chunk repeats, so it is compressed once."""
    c = zlib.compressobj(1, zlib.DEFLATED, -15)
    head = c.compress(header) + c.flush(zlib.Z_FULL_FLUSH)
    zero = bytes(chunk)
    block = c.compress(zero) + c.flush(zlib.Z_FULL_FLUSH)
    n = nbytes // chunk
    data = head + block * n + c.flush()
    crc = zlib.crc32(header)
    for _ in range(n):
        crc = zlib.crc32(zero, crc)
    return data, crc, len(header) + n * chunk


def deflate(raw: bytes) -> bytes:
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    return c.compress(raw) + c.flush()


def raw_zip(members: list[tuple[str, bytes, int, int, int]]) -> bytes:
    """A zip archive of (name, stored data, CRC-32, declared uncompressed size, method 0/8) as given,
    true or not."""
    body, central = b"", b""
    for name, data, crc, size, method in members:
        nm = name.encode()
        off = len(body)
        body += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(data), size, len(nm), 0) + nm + data
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0, crc, len(data), size,
                               len(nm), 0, 0, 0, 0, 0, off) + nm
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central), len(body), 0)
    return body + central + eocd


def npz_members(path: Path) -> list[tuple[str, bytes, int, int, int]]:
    """The members of a trusted npz file as ``raw_zip`` takes them (each re-deflated)."""
    out = []
    with np.load(path, allow_pickle=False) as z:
        for k in z.files:
            buf = io.BytesIO()
            np.save(buf, z[k])
            raw = buf.getvalue()
            out.append((f"{k}.npy", deflate(raw), zlib.crc32(raw), len(raw), 8))
    return out
