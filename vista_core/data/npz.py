"""One guarded reader for the project's ``.npz`` files (tracks.npz, pairs.npz, submaps.npz).

A file is refused, through the caller's error type, unless it is a zip archive holding
exactly the expected ``NAME.npy`` members, each stored or deflated, unencrypted, with a
declared size within the limit, and an npy header (checked before anything is
decompressed) giving a little-endian dtype from an allow-list (bool, integers, floats,
text; never objects or records), the expected number of dimensions and trailing shape,
and a data size (shape x itemsize) that matches the declared member size. Members are
then decompressed with a bound: a member whose declared size was forged small cannot
inflate past it.
"""

from __future__ import annotations

import io
import math
import os
import re
import struct
import zipfile
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vista_core.data.files import read_bytes, short

NPY_MAGIC = b"\x93NUMPY"
# npy version -> (struct format of the header length, text encoding of the header)
_HEADER_LENGTH = {1: ("<H", "latin1"), 2: ("<I", "latin1"), 3: ("<I", "utf8")}
# numpy writes headers of about 128 bytes; anything much longer is not ours
MAX_HEADER_BYTES = 4096
# the dtypes VISTA writes (descr as numpy spells it); '<U' text is allowed up to MAX_TEXT_CHARS
ALLOWED_DESCR = ("|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8")
MAX_TEXT_CHARS = 1 << 20
_HEADER = re.compile(r"\{\s*'descr'\s*:\s*'([^']{1,32})'\s*,\s*'fortran_order'\s*:\s*(True|False)\s*,"
                     r"\s*'shape'\s*:\s*\(([0-9,\s]*)\)\s*,?\s*\}\s*")
_TEXT = re.compile(r"<U([0-9]{1,8})")


class _Refused(Exception):
    """A member breaks a rule of this module (the message says which); not the zip module's errors."""


@dataclass(frozen=True)
class Member:
    """What one array of the file must look like: dtype kinds ("b" bool, "i" signed, "u" unsigned,
    "f" float, "U" text), number of dimensions, fixed trailing dimensions, whether it may be absent."""

    kinds: str
    ndim: int
    tail: tuple[int, ...] = ()
    optional: bool = False


def _parse_header(text: str) -> tuple[str, bool, tuple[int, ...]]:
    """(descr, fortran_order, shape) of an npy header dict as numpy writes it; _Refused otherwise."""
    m = _HEADER.fullmatch(text)
    if m is None:
        raise _Refused("npy header is not a dictionary of descr, fortran_order and shape")
    dims = [d.strip() for d in m.group(3).split(",")]
    if dims and dims[-1] == "":
        dims.pop()
    if any(not d.isdigit() or len(d) > 19 for d in dims):
        raise _Refused(f"npy header has a bad shape ({m.group(3).strip()[:40]})")
    return m.group(1), m.group(2) == "True", tuple(int(d) for d in dims)


def _dtype(descr: str) -> np.dtype:
    if descr in ALLOWED_DESCR:
        return np.dtype(descr)
    text = _TEXT.fullmatch(descr)
    if text is not None and 0 < int(text.group(1)) <= MAX_TEXT_CHARS:
        return np.dtype(descr)
    if descr[:1] == ">":
        raise _Refused(f"dtype {descr!r} is big-endian; VISTA writes little-endian arrays")
    raise _Refused(f"dtype {descr!r} is not one VISTA writes")


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, spec: Member, max_bytes: int) -> np.ndarray:
    """One member's array (declaring at most ``max_bytes``), checked against ``spec``; _Refused says
    what is wrong.

    The caller converts the zip module's own errors (BadZipFile, zlib.error, EOFError, ...).
    """
    if info.flag_bits & 0x1:
        raise _Refused("is encrypted")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise _Refused(f"uses zip compression method {info.compress_type} (only stored or deflated)")
    with zf.open(info) as fp:
        # ZipExtFile.read(n) inflates at most what it returns (and never past the declared size)
        start = fp.read(len(NPY_MAGIC) + 2)
        if len(start) < len(NPY_MAGIC) + 2 or start[:len(NPY_MAGIC)] != NPY_MAGIC:
            raise _Refused("is not an npy array (bad magic)")
        version = start[len(NPY_MAGIC)]
        if version not in _HEADER_LENGTH:
            raise _Refused(f"npy format version {version} is not supported")
        fmt, encoding = _HEADER_LENGTH[version]
        raw_len = fp.read(struct.calcsize(fmt))
        if len(raw_len) != struct.calcsize(fmt):
            raise _Refused("npy header is truncated")
        (header_len,) = struct.unpack(fmt, raw_len)
        if header_len > MAX_HEADER_BYTES:
            raise _Refused(f"npy header of {header_len} bytes is longer than the {MAX_HEADER_BYTES} allowed")
        header = fp.read(header_len)
        if len(header) != header_len:
            raise _Refused("npy header is truncated")
        try:
            text = header.decode(encoding)
        except UnicodeDecodeError:
            raise _Refused("npy header is not text") from None
        descr, fortran, shape = _parse_header(text)
        dtype = _dtype(descr)
        if dtype.kind not in spec.kinds:
            raise _Refused(f"has dtype {descr}; expected {_kinds_text(spec.kinds)}")
        if len(shape) != spec.ndim or (spec.tail and shape[len(shape) - len(spec.tail):] != spec.tail):
            want = "(" + ", ".join(["N"] * (spec.ndim - len(spec.tail)) + [str(t) for t in spec.tail]) + \
                   ("," if spec.ndim == 1 else "") + ")"
            raise _Refused(f"has shape {shape}; expected {want}")
        nbytes = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
        if nbytes > max_bytes:
            raise _Refused(f"holds {nbytes} bytes, more than the {max_bytes} allowed")
        offset = len(start) + len(raw_len) + header_len
        if info.file_size != offset + nbytes:
            raise _Refused(f"declares {info.file_size} bytes, its npy header {offset + nbytes}")
        data = fp.read(nbytes)
        if len(data) != nbytes:
            raise _Refused(f"is truncated ({len(data)} of {nbytes} data bytes)")
        fp.read(1)  # the end: the zip module has compared the CRC-32 of what it inflated
    arr = np.frombuffer(data, dtype, math.prod(shape)).reshape(shape, order="F" if fortran else "C")
    return np.array(arr, order="C")  # a writable C-ordered copy, like np.load gives


def _kinds_text(kinds: str) -> str:
    names = {"b": "bool", "i": "integer", "u": "unsigned integer", "f": "float", "U": "text"}
    return " or ".join(names[k] for k in kinds)


def read_npz(path: str | os.PathLike, members: dict[str, Member], error: Callable[[str], Exception],
             max_file_bytes: int, max_array_bytes: int) -> dict[str, np.ndarray]:
    """The arrays of the npz file at ``path`` by name (optional members only when present).

    Anything else is refused by raising ``error(message)``: what ``read_bytes`` refuses, a
    damaged or foreign zip, missing, extra or duplicated members, and members that break
    the rules of the module docstring; no member holds more than ``max_array_bytes``
    bytes, nor all together.
    """
    data = read_bytes(path, max_file_bytes, error)
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except Exception as exc:  # the zip module raises an open-ended set on hostile input (BadZipFile,
        # EOFError, OverflowError, UnicodeDecodeError, struct.error, ...)
        raise error(f"not a readable npz file ({type(exc).__name__}: {short(exc)})") from None
    with zf:
        return _read_members(zf, members, error, max_array_bytes)


def _read_members(zf: zipfile.ZipFile, members: dict[str, Member], error: Callable[[str], Exception],
                  max_array_bytes: int) -> dict[str, np.ndarray]:
    infos = zf.infolist()
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        raise error("npz file holds a member name twice")
    wanted = {f"{k}.npy": k for k in members}
    extra = sorted(set(names) - set(wanted))
    if extra:
        raise error(f"unexpected member {short(extra[0])} (expected {', '.join(sorted(wanted))})")
    missing = [k for k in members if f"{k}.npy" not in names and not members[k].optional]
    if missing:
        raise error(f"missing array {missing[0]!r}")
    for info in infos:  # before anything is inflated
        if info.file_size > max_array_bytes:
            raise error(f"array {wanted[info.filename]!r} declares {info.file_size} bytes uncompressed, more than "
                        f"the {max_array_bytes} allowed")
    declared = sum(i.file_size for i in infos)
    if declared > max_array_bytes:
        raise error(f"members declare {declared} bytes uncompressed, more than the {max_array_bytes} allowed")
    out = {}
    for info in infos:
        key = wanted[info.filename]
        try:
            out[key] = _read_member(zf, info, members[key], max_array_bytes)
        except _Refused as exc:
            raise error(f"array {key!r} {exc}") from None
        except Exception as exc:  # the zip and zlib modules raise an open-ended set on damaged data
            # (BadZipFile "Bad CRC-32", zlib.error, EOFError, NotImplementedError, ...)
            raise error(f"array {key!r} is damaged ({type(exc).__name__}: {short(exc)})") from None
    return out
