"""Hostile files: every loader of a run or a match refuses damaged or forged input with the
project's own error, naming the file, and the CLI reports it in one line (exit 2).

One small run pair and their match are made once; each case copies them, breaks one thing,
and checks the loader and the commands that read it. Map forgeries recompute the CRC so
that the semantic checks, not the checksum, must catch them.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import signal
import struct
import time
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from tests.forge import (deflate, forge_map, join_map, npy_header, npz_members, raw_zip, read_arrays,
                         rewrite_npz, split_map, zero_bomb)
from vista_core.cli import main
from vista_core.errors import VistaError
from vista_core.evaluation.protocol import run_evaluate
from vista_core.frontend.tracks import TrackFormatError
from vista_core.mapping import landmark_map as LM
from vista_core.mapping.landmark_map import MapFormatError
from vista_core.mapping.runs import RunError, load_run, run_map
from vista_core.matching.match_files import check_against_maps, load_match, run_match
from vista_core.matching.search import SearchError
from vista_core.data.npz import Member, read_npz
from vista_core.params import VistaParams

PARAMS = VistaParams().replace(submaps={"max_landmarks": 15})
FRAMES = 20


@pytest.fixture(scope="module")
def pristine(make_sequence, tmp_path_factory) -> Path:
    """Runs a (nadir) and b (oblique) of highbay-1, cropped to a few dozen landmarks, and their match."""
    root = tmp_path_factory.mktemp("hostile")
    for name, camera, trajectory in (("a", "nadir", "lawnmower"), ("b", "oblique", "loop")):
        seq = make_sequence(scene="highbay-1", camera=camera, trajectory=trajectory, frames=FRAMES, drift=0.0,
                            workers=1)
        run_map(seq, root / name, PARAMS, tracker="groundtruth", workers=1, progress=False)
        m = load_run(root / name).map
        keep = np.all(np.abs(m.mu[:, :2] - np.median(m.mu[:, :2], 0)) < 1.5, axis=1)  # a short search
        LM.save(m.subset(keep), root / name / "map.vmap")
    run_match(root / "a", root / "b", root / "match", PARAMS, workers=1, progress=False)
    return root


@pytest.fixture
def tree(pristine, tmp_path) -> Path:
    """A private copy of the runs and the match, the match naming the copies."""
    t = tmp_path / "t"
    shutil.copytree(pristine, t, symlinks=True)
    info = json.loads((t / "match" / "match.json").read_text())
    info["run_a"], info["run_b"] = str(t / "a"), str(t / "b")
    (t / "match" / "match.json").write_text(json.dumps(info, indent=2))
    return t


@pytest.fixture
def deadline():
    """Fail, instead of hanging, when a case blocks (a FIFO read, say) for more than 20 s."""
    def expire(signum, frame):
        raise TimeoutError("blocked for 20 s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, 20.0)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.signal(signal.SIGALRM, old)


# ----------------------------------------------------------------------------- damage

def _json_edit(rel: str, edit: Callable[[dict], object]) -> Callable[[Path], None]:
    def damage(t: Path) -> None:
        path = t / rel
        path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    return damage


def _set(key: str, value) -> Callable[[dict], dict]:
    return lambda d: {**d, key: value}


def _drop(key: str) -> Callable[[dict], dict]:
    return lambda d: {k: v for k, v in d.items() if k != key}


def _bytes(rel: str, edit: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def damage(t: Path) -> None:
        (t / rel).write_bytes(edit((t / rel).read_bytes()))
    return damage


def _map(rel: str = "a/map.vmap", **kw) -> Callable[[Path], None]:
    return lambda t: forge_map(t / rel, **kw)


def _rec(field: str, value, row: int = 0) -> Callable[[np.ndarray], None]:
    def edit(rec: np.ndarray) -> None:
        rec[field][row] = value
    return edit


def _npz(rel: str, edit: Callable[[dict], None], compressed: bool = True) -> Callable[[Path], None]:
    return lambda t: rewrite_npz(t / rel, edit, compressed)


def _put(key: str, make: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    def edit(arrays: dict) -> None:
        arrays[key] = make(arrays[key])
    return edit


def _with(a: np.ndarray, index, value) -> np.ndarray:
    a = a.copy()
    a[index] = value
    return a


def _replace(rel: str, make: Callable[[Path], None]) -> Callable[[Path], None]:
    def damage(t: Path) -> None:
        path = t / rel
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
        make(path)
    return damage


FIFO = lambda p: os.mkfifo(p)  # noqa: E731
FOLDER = lambda p: p.mkdir()  # noqa: E731
LOOP = lambda p: (os.symlink(p.with_name("loop2"), p), os.symlink(p, p.with_name("loop2")))  # noqa: E731
DANGLING = lambda p: os.symlink(p.with_name("nowhere"), p)  # noqa: E731
NUL = lambda p: p.write_bytes(b"\0" * 4096)  # noqa: E731
EMPTY = lambda p: p.write_bytes(b"")  # noqa: E731


def _nested_header(depth: int) -> Callable[[Path], None]:
    def damage(t: Path) -> None:
        head, rec = split_map((t / "a/map.vmap").read_bytes())
        h = json.loads(head)
        text = json.dumps({"count": h["count"], "frame": "odometry"})[:-1] + ', "x": ' + "[" * depth + "]" * depth + "}"
        (t / "a/map.vmap").write_bytes(join_map(text.encode(), rec))
    return damage


def _raw_header(text: bytes) -> Callable[[Path], None]:
    return _map(raw_header=text)


def _count(value: str) -> Callable[[Path], None]:
    return _raw_header(b'{"count": ' + value.encode() + b', "frame": "odometry"}')


def _header_length(hlen: int) -> Callable[[Path], None]:
    def damage(t: Path) -> None:
        head, rec = split_map((t / "a/map.vmap").read_bytes())
        (t / "a/map.vmap").write_bytes(join_map(head, rec, hlen=hlen))
    return damage


def _tracks_bomb(t: Path) -> None:
    """tracks.npz whose uv member truly inflates to 1 GiB (and says so)."""
    path = t / "a/tracks.npz"
    members = [m for m in npz_members(path) if m[0] != "uv.npy"]
    data, crc, size = zero_bomb(npy_header("<f4", (1 << 27, 2)), 1 << 30)
    path.write_bytes(raw_zip(members + [("uv.npy", data, crc, size, 8)]))


def _declared_size(rel: str, member: str, size: int) -> Callable[[Path], None]:
    """Rewrite an npz with one member's declared uncompressed size forged, its CRC-32 that of the
    declared prefix (so the zip module's own check passes)."""
    def damage(t: Path) -> None:
        out = []
        for n, d, c, s, m in npz_members(t / rel):
            if n == member:
                s, c = size, zlib.crc32(zlib.decompress(d, -15)[:size])
            out.append((n, d, c, s, m))
        (t / rel).write_bytes(raw_zip(out))
    return damage


def _npy_shape_lie(rel: str, member: str, shape: tuple[int, ...], descr: str) -> Callable[[Path], None]:
    """A member whose npy header claims a huge shape, its declared size a small one."""
    def damage(t: Path) -> None:
        header = npy_header(descr, shape)
        members = [m for m in npz_members(t / rel) if m[0] != member]
        (t / rel).write_bytes(raw_zip(members + [(member, deflate(header), zlib.crc32(header), len(header), 8)]))
    return damage


def _assoc_outside(t: Path) -> None:
    """Pair 0's first association in B becomes a landmark of map B outside the pair's submap."""
    sub = read_arrays(t / "match/submaps.npz")
    def edit(d: dict) -> None:
        j = int(d["sub_b"][0])
        members = sub["b_members"][sub["b_offsets"][j]:sub["b_offsets"][j + 1]]
        d["assoc_b"] = _with(d["assoc_b"], 0, np.setdiff1d(np.arange(len(sub["b_inliers"])), members)[0])
    rewrite_npz(t / "match/pairs.npz", edit)


def _flip(offset_from_end: int) -> Callable[[bytes], bytes]:
    def edit(b: bytes) -> bytes:
        k = len(b) - offset_from_end
        return b[:k] + bytes([b[k] ^ 0x5A]) + b[k + 1:]
    return edit


def _first_member_data_flip(b: bytes) -> bytes:
    """Flip a byte in the middle of the first member's compressed data."""
    info = zipfile.ZipFile(io.BytesIO(b)).infolist()[0]
    (nlen, xlen) = struct.unpack_from("<HH", b, info.header_offset + 26)
    k = info.header_offset + 30 + nlen + xlen + info.compress_size // 2
    return b[:k] + bytes([b[k] ^ 0xFF]) + b[k + 1:]


# ----------------------------------------------------------------------------- the cases

@dataclass(frozen=True)
class Case:
    file: str                        # the file at fault (the message starts with it)
    damage: Callable[[Path], None]
    message: str                     # regex the message matches
    loader: str                      # run_a | tracks_a | match | evaluate
    cli: tuple[str, ...] = ()        # commands that must refuse it in one line
    error: type = VistaError


RUN_CLI = ("evaluate", "match")
M = "match/"
CASES: dict[str, Case] = {
    # --- map.vmap: semantic checks behind a valid CRC
    "map cov tiny": Case("a/map.vmap", _map(records=_rec("cov", [1e-44, 0, 0, 1e-44, 0, 1e-44])), "outside \\[1e-12",
                         "run_a", RUN_CLI, MapFormatError),
    "map cov huge": Case("a/map.vmap", _map(records=_rec("cov", [1e38, 0, 0, 1e38, 0, 1e38])), "outside \\[1e-12",
                         "run_a", RUN_CLI, MapFormatError),
    "map cov absurd off-diagonal": Case("a/map.vmap", _map(records=_rec("cov", [1, 1e30, 0, 1, 0, 1])),
                                        "not positive definite", "run_a", (), MapFormatError),
    "map mu huge": Case("a/map.vmap", _map(records=_rec("mu", [1e38, 0, 0])), "position beyond", "run_a", RUN_CLI,
                        MapFormatError),
    "map mu absurd but finite": Case("a/map.vmap", _map(records=_rec("mu", [0, 0, -3e6])), "position beyond",
                                     "run_a", (), MapFormatError),
    "map mu nan": Case("a/map.vmap", _map(records=_rec("mu", [np.nan, 0, 0])), "non-finite", "run_a", (),
                       MapFormatError),
    "map first after last": Case("a/map.vmap", _map(records=lambda r: r["first_frame"].__setitem__(
        0, r["last_frame"][0] + 1)), "first frame after last",
                                 "run_a", RUN_CLI, MapFormatError),
    "map no observations": Case("a/map.vmap", _map(records=_rec("n_obs", 0)), "no observations", "run_a", RUN_CLI,
                                MapFormatError),
    "map id zero": Case("a/map.vmap", _map(records=_rec("id", 0)), "id 0", "run_a", (), MapFormatError),
    "map duplicate ids": Case("a/map.vmap", _map(records=lambda r: r["id"].__setitem__(0, r["id"][1])), "duplicate landmark ids", "run_a", (),
                              MapFormatError),
    "map duplicate tracks": Case("a/map.vmap", _map(records=lambda r: r["track"].__setitem__(1, r["track"][0])),
                                 "same track", "run_a", (), MapFormatError),
    "map flags": Case("a/map.vmap", _map(records=_rec("flags", 3)), "reserved flags", "run_a", (), MapFormatError),
    "map frame beyond run": Case("a/map.vmap", _map(records=_rec("last_frame", FRAMES + 5)), "seen in frame 25",
                                 "run_a", RUN_CLI, RunError),
    "map frame world": Case("a/map.vmap", _map(header=_set("frame", "world")), 'frame must be "odometry"', "run_a",
                            RUN_CLI, MapFormatError),
    "map frame missing": Case("a/map.vmap", _map(header=_drop("frame")), 'frame must be "odometry"', "run_a", (),
                              MapFormatError),
    "map tilt string": Case("a/map.vmap", _map(header=_set("camera_tilt_deg", "steep")), "camera_tilt_deg", "run_a",
                            (), MapFormatError),
    "map sequence not a string": Case("a/map.vmap", _map(header=_set("sequence", [1])), "sequence must be a string",
                                      "run_a", (), MapFormatError),
    "map header a list": Case("a/map.vmap", _raw_header(b"[1, 2]"), "not a JSON object", "run_a", (), MapFormatError),
    "map header not json": Case("a/map.vmap", _raw_header(b"{count: 3"), "not valid JSON", "run_a", (),
                                MapFormatError),
    "map header not utf-8": Case("a/map.vmap", _raw_header(b'{"count": 3, "x": "\xff"}'), "not UTF-8", "run_a", (),
                                 MapFormatError),
    "map count 1e400": Case("a/map.vmap", _count("1e400"), "count must be an integer", "run_a", RUN_CLI,
                            MapFormatError),
    "map count huge int": Case("a/map.vmap", _count("9" * 40), "expected 9{40} records", "run_a", RUN_CLI,
                               MapFormatError),
    "map count 5000 digits": Case("a/map.vmap", _count("9" * 5000), "not valid JSON", "run_a", (), MapFormatError),
    "map count negative": Case("a/map.vmap", _count("-3"), "count must be an integer >= 0", "run_a", (),
                               MapFormatError),
    "map count bool": Case("a/map.vmap", _count("true"), "count must be an integer", "run_a", (), MapFormatError),
    "map count string": Case("a/map.vmap", _count('"57"'), "count must be an integer", "run_a", (), MapFormatError),
    "map count float": Case("a/map.vmap", _count("57.0"), "count must be an integer", "run_a", (), MapFormatError),
    "map header deeply nested": Case("a/map.vmap", _nested_header(100_000), "nested too deeply", "run_a", RUN_CLI,
                                     MapFormatError),
    "map header nested 40": Case("a/map.vmap", _nested_header(40), "nested more than 32", "run_a", (),
                                 MapFormatError),
    "map header huge": Case("a/map.vmap", _map(header=_set("pad", "x" * (2 << 20))), "header of \\d+ bytes is longer",
                            "run_a", (), MapFormatError),
    "map header length past the file": Case("a/map.vmap", _header_length(0xFFFFFFF0), "truncated header", "run_a",
                                            RUN_CLI, MapFormatError),
    "map version": Case("a/map.vmap", _bytes("a/map.vmap", lambda b: b[:8] + b"\x07" + b[9:]), "version 7",
                        "run_a", (), MapFormatError),
    "map truncated": Case("a/map.vmap", _bytes("a/map.vmap", lambda b: b[:-30]), "checksum", "run_a", (),
                          MapFormatError),
    "map empty": Case("a/map.vmap", _replace("a/map.vmap", EMPTY), "bad magic", "run_a", RUN_CLI, MapFormatError),
    "map NUL bytes": Case("a/map.vmap", _replace("a/map.vmap", NUL), "bad magic", "run_a", (), MapFormatError),
    "map FIFO": Case("a/map.vmap", _replace("a/map.vmap", FIFO), "FIFO", "run_a", RUN_CLI, MapFormatError),
    "map folder": Case("a/map.vmap", _replace("a/map.vmap", FOLDER), "a folder", "run_a", (), MapFormatError),
    "map symlink loop": Case("a/map.vmap", _replace("a/map.vmap", LOOP), "loop of symbolic links", "run_a", RUN_CLI,
                             MapFormatError),
    "map dangling symlink": Case("a/map.vmap", _replace("a/map.vmap", DANGLING), "does not exist", "run_a", (),
                                 MapFormatError),
    # --- run.json
    "run.json a list": Case("b/run.json", _json_edit("b/run.json", lambda d: [d]), "not a JSON object", "run_b",
                            RUN_CLI, RunError),
    "run.json no sequence": Case("b/run.json", _json_edit("b/run.json", _drop("sequence")), "sequence must be",
                                 "run_b", RUN_CLI, RunError),
    "run.json sequence a number": Case("b/run.json", _json_edit("b/run.json", _set("sequence", 7)),
                                       "sequence must be", "run_b", (), RunError),
    "run.json sequence with NUL": Case("b/run.json", _json_edit("b/run.json", _set("sequence", "/tmp/a\0b")),
                                       "sequence must be", "run_b", (), RunError),
    "run.json tilt string": Case("b/run.json", _json_edit("b/run.json", _set("camera_tilt_deg", "45")),
                                 "camera_tilt_deg", "run_b", RUN_CLI, RunError),
    "run.json tilt NaN": Case("b/run.json", _json_edit("b/run.json", _set("camera_tilt_deg", float("nan"))),
                              "camera_tilt_deg", "run_b", (), RunError),
    "run.json tilt bool": Case("b/run.json", _json_edit("b/run.json", _set("camera_tilt_deg", True)),
                               "camera_tilt_deg", "run_b", (), RunError),
    "run.json frames negative": Case("b/run.json", _json_edit("b/run.json", _set("frames", -3)), "frames must be",
                                     "run_b", (), RunError),
    "run.json params a list": Case("b/run.json", _json_edit("b/run.json", _set("params", [1])),
                                   "params: parameters must be a table", "run_b", RUN_CLI, RunError),
    "run.json params bad value": Case("b/run.json", _json_edit("b/run.json", _set("params", {"submaps": {
        "window_size": "wide"}})), "params: submaps.window_size must be a finite number", "run_b", (), RunError),
    "run.json params unknown section": Case("b/run.json", _json_edit("b/run.json", _set("params", {"nope": {}})),
                                            "unknown parameter section", "run_b", (), RunError),
    "run.json not json": Case("b/run.json", _bytes("b/run.json", lambda b: b[:-40]), "not valid JSON", "run_b",
                              RUN_CLI, RunError),
    "run.json deeply nested": Case("b/run.json", _bytes("b/run.json", lambda b: b"[" * 200_000 + b"]" * 200_000),
                                   "nested too deeply", "run_b", RUN_CLI, RunError),
    "run.json too large": Case("b/run.json", _bytes("b/run.json", lambda b: b + b" " * (5 << 20)), "more than",
                               "run_b", (), RunError),
    "run.json FIFO": Case("b/run.json", _replace("b/run.json", FIFO), "FIFO", "run_b", RUN_CLI, RunError),
    "run.json folder": Case("b/run.json", _replace("b/run.json", FOLDER), "a folder", "run_b", (), RunError),
    "run.json NUL bytes": Case("b/run.json", _replace("b/run.json", NUL), "not valid JSON", "run_b", (), RunError),
    "run.json missing": Case("b/run.json", lambda t: (t / "b/run.json").unlink(), "missing", "run_b", RUN_CLI,
                             RunError),
    # --- tracks.npz
    "tracks frame negative": Case("a/tracks.npz", _npz("a/tracks.npz", _put("frame", lambda a: _with(a, 0, -1))),
                                  "frame index -1 is out of range", "tracks_a", (), TrackFormatError),
    "tracks frame beyond run": Case("a/tracks.npz", _npz("a/tracks.npz", _put("frame", lambda a: _with(a, -1, 99))),
                                    "frame index 99 is beyond the sequence's 20 frames", "tracks_a", (),
                                    TrackFormatError),
    "tracks frames not ascending": Case("a/tracks.npz", _npz("a/tracks.npz", _put("frame", lambda a: a[::-1].copy())),
                                        "not strictly ascending", "tracks_a", (), TrackFormatError),
    "tracks uv inf": Case("a/tracks.npz", _npz("a/tracks.npz", _put("uv", lambda a: _with(a, (3, 1), np.inf))),
                          "non-finite", "tracks_a", (), TrackFormatError),
    "tracks uv outside image": Case("a/tracks.npz", _npz("a/tracks.npz", _put("uv", lambda a: _with(a, (3, 1), 1e7))),
                                    "outside the 640x480 image", "tracks_a", (), TrackFormatError),
    "tracks area negative": Case("a/tracks.npz", _npz("a/tracks.npz", _put("area", lambda a: _with(a, 2, -5))),
                                 "areas below 1", "tracks_a", (), TrackFormatError),
    "tracks offsets end wrong": Case("a/tracks.npz", _npz("a/tracks.npz", _put("offsets", lambda a: _with(a, -1, 7))),
                                     "offsets do not match", "tracks_a", (), TrackFormatError),
    "tracks offsets not monotone": Case("a/tracks.npz",
                                        _npz("a/tracks.npz", _put("offsets", lambda a: _with(a, 2, a[1] - 1))),
                                        "offsets do not grow", "tracks_a", (), TrackFormatError),
    "tracks ids duplicated": Case("a/tracks.npz", _npz("a/tracks.npz", _put("track_id", lambda a: _with(a, 1, a[0]))),
                                  "strictly ascending", "tracks_a", (), TrackFormatError),
    "tracks ids descending": Case("a/tracks.npz", _npz("a/tracks.npz", _put("track_id", lambda a: a[::-1].copy())),
                                  "strictly ascending", "tracks_a", (), TrackFormatError),
    "tracks meta frames disagree": Case("a/tracks.npz", _npz("a/tracks.npz", _put("meta", lambda a: np.array(
        json.dumps({**json.loads(str(a)), "frames": 30})))), "meta says 30 frames, the run 20", "tracks_a", (),
        TrackFormatError),
    "tracks meta a list": Case("a/tracks.npz", _npz("a/tracks.npz", _put("meta", lambda a: np.array("[1]"))),
                               "meta is not a JSON object", "tracks_a", (), TrackFormatError),
    "tracks meta not json": Case("a/tracks.npz", _npz("a/tracks.npz", _put("meta", lambda a: np.array("{tracker"))),
                                 "meta: not valid JSON", "tracks_a", (), TrackFormatError),
    "tracks frame as float": Case("a/tracks.npz", _npz("a/tracks.npz", _put("frame", lambda a: a.astype(float))),
                                  "array 'frame' has dtype <f8; expected integer", "tracks_a", (), TrackFormatError),
    "tracks frame big-endian": Case("a/tracks.npz", _npz("a/tracks.npz", _put("frame", lambda a: a.astype(">i4"))),
                                    "big-endian", "tracks_a", (), TrackFormatError),
    "tracks object array": Case("a/tracks.npz", _npz("a/tracks.npz", _put("area", lambda a: a.astype(object))),
                                "dtype '\\|O' is not one VISTA writes", "tracks_a", (), TrackFormatError),
    "tracks 0-d track_id": Case("a/tracks.npz", _npz("a/tracks.npz", _put("track_id", lambda a: np.array(a[0]))),
                                "array 'track_id' has shape \\(\\); expected \\(N,\\)", "tracks_a", (),
                                TrackFormatError),
    "tracks uv one column": Case("a/tracks.npz", _npz("a/tracks.npz", _put("uv", lambda a: a[:, :1].copy())),
                                 "array 'uv' has shape", "tracks_a", (), TrackFormatError),
    "tracks extra member": Case("a/tracks.npz", _npz("a/tracks.npz", lambda d: d.update(extra=np.zeros(3))),
                                "unexpected member extra.npy", "tracks_a", (), TrackFormatError),
    "tracks missing member": Case("a/tracks.npz", _npz("a/tracks.npz", lambda d: d.pop("area")),
                                  "missing array 'area'", "tracks_a", (), TrackFormatError),
    "tracks truncated": Case("a/tracks.npz", _bytes("a/tracks.npz", lambda b: b[:len(b) // 2]),
                             "not a readable npz file", "tracks_a", (), TrackFormatError),
    "tracks empty": Case("a/tracks.npz", _replace("a/tracks.npz", EMPTY), "not a readable npz file", "tracks_a", (),
                         TrackFormatError),
    "tracks flipped byte": Case("a/tracks.npz", _bytes("a/tracks.npz", _first_member_data_flip), "damaged|truncated",
                                "tracks_a", (), TrackFormatError),
    "tracks 1 GB member": Case("a/tracks.npz", _tracks_bomb, "array 'uv' declares 1073741952 bytes uncompressed",
                               "tracks_a", (), TrackFormatError),
    "tracks declared size forged small": Case("a/tracks.npz", _declared_size("a/tracks.npz", "uv.npy", 200),
                                              "array 'uv' declares 200 bytes, its npy header", "tracks_a", (),
                                              TrackFormatError),
    "tracks npy shape lie": Case("a/tracks.npz", _npy_shape_lie("a/tracks.npz", "uv.npy", (1 << 40, 2), "<f4"),
                                 "array 'uv' holds 8796093022208 bytes, more than", "tracks_a", (),
                                 TrackFormatError),
    "tracks FIFO": Case("a/tracks.npz", _replace("a/tracks.npz", FIFO), "FIFO", "tracks_a", (), TrackFormatError),
    "tracks symlink loop": Case("a/tracks.npz", _replace("a/tracks.npz", LOOP), "loop", "tracks_a", (),
                                TrackFormatError),
    # --- match.json
    "match.json a list": Case(M + "match.json", _json_edit(M + "match.json", lambda d: [d]), "not a JSON object",
                              "match", ("evaluate",), SearchError),
    "match.json no run_a": Case(M + "match.json", _json_edit(M + "match.json", _drop("run_a")), "run_a must be",
                                "match", ("evaluate",), SearchError),
    "match.json run_b a number": Case(M + "match.json", _json_edit(M + "match.json", _set("run_b", 3)),
                                      "run_b must be", "match", ("evaluate",), SearchError),
    "match.json run_a empty": Case(M + "match.json", _json_edit(M + "match.json", _set("run_a", "")),
                                   "run_a must be", "match", (), SearchError),
    "match.json params a string": Case(M + "match.json", _json_edit(M + "match.json", _set("params", "fast")),
                                       "params: parameters must be a table", "match", ("evaluate",), SearchError),
    "match.json params bad": Case(M + "match.json", _json_edit(M + "match.json", _set("params", {"search": {
        "max_roll_pitch": 1e9}})), "params: search.max_roll_pitch", "match", (), SearchError),
    "match.json n_pairs disagrees": Case(M + "match.json", _json_edit(M + "match.json", _set("n_pairs", 3)),
                                         "n_pairs is 3, the npz files hold", "match", (), SearchError),
    "match.json not json": Case(M + "match.json", _bytes(M + "match.json", lambda b: b"\xff" + b), "not UTF-8",
                                "match", ("evaluate",), SearchError),
    "match.json FIFO": Case(M + "match.json", _replace(M + "match.json", FIFO), "FIFO", "match", ("evaluate",),
                            SearchError),
    "match.json missing": Case(M + "match.json", lambda t: (t / M / "match.json").unlink(), "missing", "match",
                               ("evaluate",), SearchError),
    # --- pairs.npz
    "pairs truncated": Case(M + "pairs.npz", _bytes(M + "pairs.npz", lambda b: b[:len(b) - 100]),
                            "not a readable npz file", "match", ("evaluate",), SearchError),
    "pairs empty": Case(M + "pairs.npz", _replace(M + "pairs.npz", EMPTY), "not a readable npz file", "match",
                        ("evaluate",), SearchError),
    "pairs flipped byte": Case(M + "pairs.npz", _bytes(M + "pairs.npz", _first_member_data_flip), "damaged|truncated",
                               "match", ("evaluate",), SearchError),
    "pairs NUL bytes": Case(M + "pairs.npz", _replace(M + "pairs.npz", NUL), "not a readable npz file", "match", (),
                            SearchError),
    "pairs folder": Case(M + "pairs.npz", _replace(M + "pairs.npz", FOLDER), "a folder", "match", ("evaluate",),
                         SearchError),
    "pairs FIFO": Case(M + "pairs.npz", _replace(M + "pairs.npz", FIFO), "FIFO", "match", ("evaluate",), SearchError),
    "pairs sub_a beyond submaps": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("sub_a", lambda a: _with(a, 0, 99))),
                                       "sub_a names submap 99, submaps.npz has \\d+", "match", ("evaluate",),
                                       SearchError),
    "pairs sub_b negative": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("sub_b", lambda a: _with(a, 0, -1))),
                                 "sub_b names submap -1", "match", ("evaluate",), SearchError),
    "pairs sub_a float": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("sub_a", lambda a: a.astype(float))),
                              "array 'sub_a' has dtype <f8; expected integer", "match", ("evaluate",), SearchError),
    "pairs assoc_a beyond map": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("assoc_a", lambda a: _with(a, 0, 10**6))),
                                     "assoc_a names landmarks outside the map", "match", ("evaluate",), SearchError),
    "pairs assoc_b outside its submap": Case(M + "pairs.npz", _assoc_outside, "assoc_b: landmark \\d+ is not in its pair's submap",
        "match", ("evaluate",), SearchError),
    "pairs assoc_offsets not monotone": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put(
        "assoc_offsets", lambda a: _with(a, 1, a[2] + 1))), "association offsets", "match", ("evaluate",),
        SearchError),
    "pairs size disagrees": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("size", lambda a: _with(a, 0, a[0] + 1))),
                                 "association offsets do not follow", "match", (), SearchError),
    "pairs short array": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("score", lambda a: a[:-1].copy())),
                              "arrays disagree in length", "match", (), SearchError),
    "pairs T_ab nan": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("T_ab", lambda a: _with(a, (0, 0, 3), np.nan))),
                           "non-finite transforms", "match", (), SearchError),
    "pairs T_ab 0-d": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("T_ab", lambda a: np.array(1.0))),
                           "array 'T_ab' has shape \\(\\)", "match", (), SearchError),
    "pairs seconds negative": Case(M + "pairs.npz", _npz(M + "pairs.npz", _put("seconds", lambda a: -a)),
                                   "times per pair", "match", (), SearchError),
    "pairs missing size": Case(M + "pairs.npz", _npz(M + "pairs.npz", lambda d: d.pop("size")), "missing array 'size'",
                               "match", ("evaluate",), SearchError),
    "pairs extra member": Case(M + "pairs.npz", _npz(M + "pairs.npz", lambda d: d.update(note=np.array("x"))),
                               "unexpected member note.npy", "match", (), SearchError),
    "pairs 1 GB member": Case(M + "pairs.npz", _declared_size(M + "pairs.npz", "assoc_a.npy", 1 << 30),
                              "declares 1073741824 bytes uncompressed", "match", (), SearchError),
    # --- submaps.npz
    "submaps members beyond inliers": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "a_members", lambda a: _with(a, -1, 500))), "map A: member 500 beyond the \\d+ landmarks", "match",
        ("evaluate",), SearchError),
    "submaps members negative": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "b_members", lambda a: _with(a, 0, -4))), "map B: negative members", "match", (), SearchError),
    "submaps members unsorted": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "a_members", lambda a: _with(a, [0, 1], a[[1, 0]]))), "not strictly ascending", "match", (), SearchError),
    "submaps offsets not monotone": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "a_offsets", lambda a: _with(a, 1, a[2]))), "grow by at least one", "match", ("evaluate",), SearchError),
    "submaps offsets short": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "b_offsets", lambda a: a[:-1].copy())), "member offsets for \\d+ submaps", "match", (), SearchError),
    "submaps fewer submaps than pairs use": Case(M + "pairs.npz", _npz(M + "submaps.npz", lambda d: d.update(
        a_centers=d["a_centers"][:2], a_offsets=d["a_offsets"][:3], a_members=d["a_members"][:d["a_offsets"][2]])),
        "sub_a names submap \\d+, submaps.npz has 2", "match", ("evaluate",), SearchError),
    "submaps window nan": Case(M + "submaps.npz", _npz(M + "submaps.npz", lambda d: d.update(
        window_size=np.array(np.nan))), "window_size must be a positive number", "match", (), SearchError),
    "submaps inliers as int": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "a_inliers", lambda a: a.astype(np.int8))), "expected bool", "match", (), SearchError),
    "submaps big-endian Fortran centres, stored": Case(M + "submaps.npz", _npz(M + "submaps.npz", _put(
        "a_centers", lambda a: np.asfortranarray(a.astype(">f8"))), compressed=False), "big-endian", "match", (),
        SearchError),
    # --- a match and maps that do not belong together
    "match made on other maps": Case(M + "submaps.npz", lambda t: LM.save(load_run(t / "a").map.subset(
        np.arange(len(load_run(t / "a").map)) < 40), t / "a/map.vmap"), "made for a map A of \\d+ landmarks, this map A "
        "has 40", "evaluate", ("evaluate",), SearchError),
    "match names a missing run": Case("nowhere", _json_edit(M + "match.json", lambda d: {**d, "run_a": str(
        Path(d["run_a"]).parent / "nowhere")}), "run folder does not exist", "evaluate", ("evaluate",), RunError),
    "match names a file as a run": Case(M + "match.json", _json_edit(M + "match.json", lambda d: {**d, "run_b": str(
        Path(d["run_a"]).parent / "match" / "match.json")}), "not a folder", "evaluate", ("evaluate",), RunError),
    "match folder is a file": Case("match", _replace("match", EMPTY), "not a folder", "match", ("evaluate",),
                                   SearchError),
}


def _run_b(t: Path):
    return load_run(t / "b")


LOADERS = {"run_a": lambda t: load_run(t / "a"), "run_b": _run_b, "tracks_a": lambda t: load_run(t / "a").tracks(),
           "match": lambda t: load_match(t / "match"), "evaluate": lambda t: run_evaluate(t / "match")}


def _cli(t: Path, command: str) -> int:
    if command == "evaluate":
        return main(["evaluate", str(t / "match"), "--json", str(t / "e.json")])
    return main(["match", str(t / "a"), str(t / "b"), "--out", str(t / "m2"), "--quiet", "--workers", "1"])


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_file_is_refused_naming_it(name, tree, capsys, deadline):
    case = CASES[name]
    case.damage(tree)
    with pytest.raises(case.error) as info:
        LOADERS[case.loader](tree)
    msg = str(info.value)
    assert msg.startswith(f"{tree / case.file}:"), msg
    assert re.search(case.message, msg), msg
    assert "\n" not in msg and len(msg) < 600, msg
    capsys.readouterr()
    for command in case.cli:
        assert _cli(tree, command) == 2
        captured = capsys.readouterr()
        err = captured.err
        assert err.count("\n") == 1 and err.startswith(f"vista {command}: error: {tree / case.file}:"), err
        assert "Traceback" not in err and re.search(case.message, err), err
        assert not (tree / "m2").exists() and not (tree / "e.json").exists()


# ----------------------------------------------------------------------------- what must still load

def test_pristine_files_load_and_evaluate(tree, capsys):
    a, b = load_run(tree / "a"), load_run(tree / "b")
    m = load_match(tree / "match")
    check_against_maps(m, len(a.map), len(b.map))
    assert len(a.tracks()) > 0 and len(m.pairs) == json.loads((tree / "match/match.json").read_text())["n_pairs"]
    # the readers take what the writers write, byte for byte
    data = (tree / "a/map.vmap").read_bytes()
    assert LM.to_bytes(LM.from_bytes(data)) == data
    assert main(["evaluate", str(tree / "match"), "--json", str(tree / "e.json")]) == 0
    assert json.loads((tree / "e.json").read_text())["n_pairs"] == len(m.pairs)


def test_fortran_order_and_stored_members_are_read(tree):
    """Legal npz variants numpy writes: Fortran-ordered arrays, uncompressed members."""
    before = load_run(tree / "a").tracks()
    rewrite_npz(tree / "a/tracks.npz", _put("uv", np.asfortranarray), compressed=False)
    after = load_run(tree / "a").tracks()
    assert np.array_equal(after.uv, before.uv) and after.uv.flags.c_contiguous and after.uv.flags.writeable


def test_a_forged_small_size_cannot_inflate_a_member(tmp_path):
    """A member that inflates to 64 MiB, its declared size and header claiming 80 bytes: the read
    stops at the declared size, and the CRC of the whole stream then fails."""
    header = npy_header("<f8", (10,))
    data, crc, _ = zero_bomb(header, 64 << 20)
    path = tmp_path / "x.npz"
    path.write_bytes(raw_zip([("x.npy", data, crc, len(header) + 80, 8)]))
    t0 = time.perf_counter()
    with pytest.raises(SearchError, match=r"x.npz: array 'x' is damaged \(BadZipFile: Bad CRC-32"):
        read_npz(path, {"x": Member("f", 1)}, lambda m: SearchError(f"{path}: {m}"), 1 << 30, 1 << 20)
    assert time.perf_counter() - t0 < 1.0  # 80 bytes inflated, not 64 MiB


def test_a_true_bomb_is_refused_unread(tree):
    _tracks_bomb(tree)
    t0 = time.perf_counter()
    with pytest.raises(TrackFormatError, match="declares 1073741952 bytes"):
        load_run(tree / "a").tracks()
    assert time.perf_counter() - t0 < 1.0


def test_odd_file_names_are_refused_in_one_line(tree, capsys):
    for bad in ("", "a\nb", "x" * 300, "x" * 5000, "\udcff", "\ud800", "a\0b"):
        info = json.loads((tree / "match/match.json").read_text())
        info["run_a"] = bad
        (tree / "match/match.json").write_text(json.dumps(info))
        assert main(["evaluate", str(tree / "match")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, (bad, err)


def test_label_images_in_place_of_files_are_refused(tree, deadline):
    masks = tree / "a/masks"
    masks.mkdir()
    os.mkfifo(masks / "000000.png")
    (masks / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    (masks / "000002.png").mkdir()
    run = load_run(tree / "a")
    for frame, message in ((0, "FIFO"), (1, "unreadable label image"), (2, "a folder")):
        with pytest.raises(RunError, match=re.escape(f"{masks / f'{frame:06d}.png'}: ") + f".*{message}"):
            run.labels(frame)


def test_a_sequence_that_changed_length_is_refused(tree):
    from vista_core.data.sequence import DatasetError
    info = json.loads((tree / "a/run.json").read_text())
    info["frames"] = FRAMES + 1
    (tree / "a/run.json").write_text(json.dumps(info))
    run = load_run(tree / "a")  # the map's frames still fit
    with pytest.raises(DatasetError, match=f"has {FRAMES} frames; the run .* was made from {FRAMES + 1}"):
        run.sequence()
    with pytest.raises(TrackFormatError, match=f"meta says {FRAMES} frames, the run {FRAMES + 1}"):
        run.tracks()
