"""Hostile sequence folders: every broken input is refused in one line naming the file; nothing
crashes, hangs or prints a traceback. Then a fuzz of the loader over random byte damage."""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from vista_core.cli import main
from vista_core.data.sequence import (Camera, DatasetError, GroundTruthObject, check_sequence, format_tum, load_sequence,
                                summary, write_camera, write_groundtruth)
from vista_core.errors import VistaError

REPO = Path(__file__).resolve().parents[1]
FRAMES, W, H = 5, 96, 64
CAMERA = Camera(W, H, 80.0, 80.0, 47.5, 31.5)
BAD_NAME = os.fsdecode(b"\xff\xfe")  # not UTF-8: Python holds it as surrogate escapes


def shown_path(path: Path) -> str:
    """How messages show a path: bytes that are not UTF-8 as \\xNN."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def build_sequence(root: Path) -> None:
    """A valid five-frame 96x64 sequence: four JPEG frames and one PNG, masks, ground truth, metadata."""
    rng = np.random.default_rng(7)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    write_camera(root / "camera.json", CAMERA)
    stamps = np.arange(FRAMES) * 0.1
    poses = np.tile(np.eye(4), (FRAMES, 1, 1))
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    poses[:, 0, 3], poses[:, 2, 3] = np.arange(FRAMES) * 0.2, 3.0
    (root / "poses.txt").write_text(format_tum(stamps, poses, "hostile test"))
    (root / "groundtruth_poses.txt").write_text(format_tum(stamps, poses, "ground truth"))
    write_groundtruth(root / "groundtruth.json", np.eye(4),
                      [GroundTruthObject(i, (0.3 * i, 0.1, 0.0), (0.2, 0.2, 0.1), "box") for i in (1, 2, 3)])
    (root / "simulation.json").write_text(json.dumps({"generator": "test", "scene": "tiny", "camera": "nadir",
                                                      "season": "indoor", "trajectory": "line", "seed": 0}))
    yy, xx = np.mgrid[0:H, 0:W]
    for i in range(FRAMES):
        base = np.stack([xx * 2 + 10 * i, yy * 3, (xx + yy) % 200], axis=2)
        img = np.clip(base + rng.normal(0, 12, (H, W, 3)), 0, 255).astype(np.uint8)
        ext = ".png" if i == FRAMES - 1 else ".jpg"
        assert cv2.imwrite(str(root / "images" / f"{i:06d}{ext}"), img)
        mask = np.zeros((H, W), np.uint16)
        mask[8:28, 10 + 4 * i:40 + 4 * i] = 1 + i % 3
        mask[36:58, 50:80] = 3
        assert cv2.imwrite(str(root / "masks" / f"{i:06d}.png"), mask)


@pytest.fixture(scope="module")
def base_sequence(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile") / "base"
    build_sequence(root)
    load_sequence(root)  # the base must be valid, or every case below proves nothing
    check_sequence(load_sequence(root))
    return root


@pytest.fixture()
def seq(base_sequence, tmp_path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(base_sequence, dst, symlinks=True)
    return dst


# ----------------------------------------------------------------------------- ways to break a sequence

Breaker = Callable[[Path], None]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def write(rel: str, data: bytes | str) -> Breaker:
    def go(seq: Path) -> None:
        p = seq / rel
        _remove(p)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
    return go


def edit_bytes(rel: str, fn: Callable[[bytes], bytes]) -> Breaker:
    def go(seq: Path) -> None:
        p = seq / rel
        p.write_bytes(fn(p.read_bytes()))
    return go


def edit_json(rel: str, fn: Callable[[dict], object]) -> Breaker:
    """Replace ``rel`` by ``fn(data)`` serialised; a str result is written as it is (raw JSON text)."""
    def go(seq: Path) -> None:
        out = fn(json.loads((seq / rel).read_text()))
        (seq / rel).write_text(out if isinstance(out, str) else json.dumps(out))
    return go


def camera_field(key: str, value: object) -> Breaker:
    return edit_json("camera.json", lambda d: {**d, key: value})


def camera_literal(key: str, literal: str) -> Breaker:
    """Set a camera field to raw JSON text (a number json.dumps could not write)."""
    return edit_json("camera.json", lambda d: json.dumps({**d, key: "@@"}).replace('"@@"', literal))


def object_field(key: str, value: object) -> Breaker:
    def fn(d: dict) -> dict:
        d["objects"][1][key] = value
        return d
    return edit_json("groundtruth.json", fn)


def object_literal(key: str, literal: str) -> Breaker:
    def fn(d: dict) -> str:
        d["objects"][0][key] = "@@"
        return json.dumps(d).replace('"@@"', literal)
    return edit_json("groundtruth.json", fn)


def pose_line(k: int, fn: Callable[[list[str]], list[str]], rel: str = "poses.txt") -> Breaker:
    """Rewrite the k-th pose line's columns; the header has two comment lines, so pose k is on line k + 3."""
    def go(seq: Path) -> None:
        lines = (seq / rel).read_text().split("\n")
        lines[k + 2] = " ".join(fn(lines[k + 2].split()))
        (seq / rel).write_text("\n".join(lines))
    return go


def fifo(rel: str) -> Breaker:
    def go(seq: Path) -> None:
        _remove(seq / rel)
        os.mkfifo(seq / rel)
    return go


def dangling(rel: str) -> Breaker:
    def go(seq: Path) -> None:
        _remove(seq / rel)
        (seq / rel).symlink_to(seq / "nowhere")
    return go


def loop(rel: str) -> Breaker:
    def go(seq: Path) -> None:
        _remove(seq / rel)
        (seq / rel).symlink_to(seq / f"{rel}.other")
        (seq / f"{rel}.other").symlink_to(seq / rel)
    return go


def sparse(rel: str, size: int) -> Breaker:
    """Grow ``rel`` to ``size`` bytes without writing them (a sparse file)."""
    return lambda seq: os.truncate(seq / rel, size)


def rename(rel: str, new: str) -> Breaker:
    return lambda seq: (seq / rel).rename(seq / new)


def both(*breakers: Breaker) -> Breaker:
    def go(seq: Path) -> None:
        for b in breakers:
            b(seq)
    return go


def truncated_jpeg(data: bytes) -> bytes:
    """The failure the probe found: cut at 60 %, then an end-of-image marker appended."""
    return data[:int(len(data) * 0.6)] + b"\xff\xd9"


def jpeg_sof_size(w: int, h: int) -> Callable[[bytes], bytes]:
    def fn(data: bytes) -> bytes:
        i = data.index(b"\xff\xc0")
        return data[:i + 5] + struct.pack(">HH", h, w) + data[i + 9:]
    return fn


def small_jpeg_claiming_full_size(seq: Path) -> None:
    """A 48x32 JPEG whose frame header says 96x64: the header lies, the scan data is too short."""
    img = cv2.imread(str(seq / "images/000001.jpg"))
    ok, enc = cv2.imencode(".jpg", cv2.resize(img, (W // 2, H // 2)))
    (seq / "images/000001.jpg").write_bytes(jpeg_sof_size(W, H)(enc.tobytes()))


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_ihdr(w: int, h: int, fix_crc: bool = True) -> Callable[[bytes], bytes]:
    """Rewrite a PNG's IHDR size (with a correct checksum unless ``fix_crc`` is false)."""
    def fn(data: bytes) -> bytes:
        body = struct.pack(">II", w, h) + data[24:29]
        chunk = png_chunk(b"IHDR", body) if fix_crc else data[8:16] + body + data[29:33]
        return data[:8] + chunk + data[33:]
    return fn


def png_short_idat(data: bytes) -> bytes:
    """A well-formed PNG (valid checksums, IEND) whose compressed pixels stop at 60 %."""
    i, chunks = 8, []
    while i < len(data):
        n, kind = struct.unpack(">I4s", data[i:i + 8])
        chunks.append((kind, data[i + 8:i + 8 + n]))
        i += 12 + n
    idat = b"".join(body for kind, body in chunks if kind == b"IDAT")
    head = b"".join(png_chunk(k, b) for k, b in chunks if k not in (b"IDAT", b"IEND"))
    return data[:8] + head + png_chunk(b"IDAT", idat[:len(idat) * 6 // 10]) + png_chunk(b"IEND", b"")


def jpeg_mask(seq: Path) -> None:
    """masks/000002.png holds a JPEG."""
    ok, enc = cv2.imencode(".jpg", np.zeros((H, W), np.uint8))
    (seq / "masks/000002.png").write_bytes(enc.tobytes())


def eight_bit_mask(seq: Path) -> None:
    m = cv2.imread(str(seq / "masks/000002.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(seq / "masks/000002.png"), m.astype(np.uint8))


def nested(depth: int) -> str:
    return '{"a": ' * depth + "1" + "}" * depth


HUGE = "1" + "0" * 400             # overflows a float
HUGER = "1" + "0" * 5000           # beyond Python's int-from-text limit (4300 digits) too


# ----------------------------------------------------------------------------- refusals, in process

# name: (breaker, file named in the message (relative, ":line" for text), part of the message, --quick refuses too)
REFUSED: dict[str, tuple[Breaker, str, str, bool]] = {
    # 1. numbers beyond a float
    "camera fx 400-digit integer": (camera_literal("fx", HUGE), "camera.json", "field 'fx' must be a finite number", True),
    "camera width 5000-digit integer": (camera_literal("width", HUGER), "camera.json", "field 'width' must be a finite", True),
    "camera cx 1e999": (camera_literal("cx", "1e999"), "camera.json", "field 'cx' must be a finite number", True),
    "camera NaN literal": (camera_literal("fy", "NaN"), "camera.json", "field 'fy' must be a finite number", True),
    "object center 400-digit integer": (object_literal("center", f"[{HUGE}, 0, 0]"), "groundtruth.json",
                                        "object 0: 'center' must be a list of 3 finite numbers", True),
    "object id 400-digit integer": (object_literal("id", HUGE), "groundtruth.json", "id must be an integer", True),
    "T_world_odom 400-digit integer": (edit_json("groundtruth.json", lambda d: json.dumps(d).replace("1.0", HUGE, 1)),
                                       "groundtruth.json", "'T_world_odom' must be a 4x4", True),
    # 2. nesting beyond the parser's recursion limit
    "camera.json 100000 brackets": (write("camera.json", "[" * 100_000), "camera.json", "nested too deeply", True),
    "groundtruth.json 100000 brackets": (write("groundtruth.json", '{"T_world_odom": ' + "[" * 100_000),
                                         "groundtruth.json", "nested too deeply", True),
    "simulation.json 50000 objects deep": (write("simulation.json", nested(50_000)), "simulation.json",
                                           "nested too deeply", True),
    "simulation.json 40 levels deep": (write("simulation.json", nested(40)), "simulation.json",
                                       "nested more than 32 levels", True),
    # 3. simulation.json is metadata, but must be a JSON object
    "simulation.json a list": (write("simulation.json", "[1, 2]"), "simulation.json", "must be an object, got a list", True),
    "simulation.json a string": (write("simulation.json", '"scene"'), "simulation.json", "must be an object", True),
    "simulation.json a number": (write("simulation.json", "42"), "simulation.json", "must be an object", True),
    "simulation.json null": (write("simulation.json", "null"), "simulation.json", "must be an object", True),
    "simulation.json empty": (write("simulation.json", b""), "simulation.json:1", "invalid JSON", True),
    "simulation.json binary": (write("simulation.json", bytes(range(128, 256))), "simulation.json:1",
                               "not UTF-8 text", True),
    "simulation.json 2 MB": (write("simulation.json", json.dumps({"pad": "x" * (2 << 20)})), "simulation.json",
                             "more than the 1048576 bytes", True),
    "simulation.json broken": (write("simulation.json", '{"scene": "a",\n"x": }'), "simulation.json:2",
                               "invalid JSON", True),
    # 6. object centre and size: exactly 3 finite numbers
    "object center a string": (object_field("center", "123"), "groundtruth.json",
                               "object 1: 'center' must be a list of 3 finite numbers, got \"123\"", True),
    "object center a dict": (object_field("center", {"x": 1, "y": 2, "z": 3}), "groundtruth.json",
                             "'center' must be a list of 3 finite numbers, got an object", True),
    "object center 2 numbers": (object_field("center", [1, 2]), "groundtruth.json", "'center' must be a list of 3", True),
    "object center 4 numbers": (object_field("center", [1, 2, 3, 4]), "groundtruth.json", "'center' must be a list of 3", True),
    "object center bools": (object_field("center", [True, 0, 0]), "groundtruth.json", "'center' must be a list of 3", True),
    "object center strings": (object_field("center", ["1", 2, 3]), "groundtruth.json", "'center' must be a list of 3", True),
    "object center NaN": (object_literal("center", "[NaN, 0, 0]"), "groundtruth.json", "'center' must be a list of 3", True),
    "object center far away": (object_field("center", [2e6, 0, 0]), "groundtruth.json", "'center' has a value beyond", True),
    "object size a string": (object_field("size", "111"), "groundtruth.json", "'size' must be a list of 3", True),
    "object size negative": (object_field("size", [0.5, -1, 0.5]), "groundtruth.json", "'size' must not be negative", True),
    "object label a number": (object_field("label", 5), "groundtruth.json", "'label' must be a printable string", True),
    "object label with newline": (object_field("label", "box\nrm -rf"), "groundtruth.json", "'label' must be a printable", True),
    "object label lone surrogate": (object_literal("label", '"\\ud800"'), "groundtruth.json", "'label' must be a printable", True),
    "object label 1000 characters": (object_field("label", "x" * 1000), "groundtruth.json", "at most 256 characters", True),
    "object not an object": (edit_json("groundtruth.json", lambda d: {**d, "objects": [1]}), "groundtruth.json",
                             "object 0 needs 'id', 'center'", True),
    "objects not a list": (edit_json("groundtruth.json", lambda d: {**d, "objects": {"1": {}}}), "groundtruth.json",
                           "'objects' must be a list", True),
    "object id duplicate": (object_field("id", 1), "groundtruth.json", "object 1: duplicate id 1", True),
    "T_world_odom a scale": (edit_json("groundtruth.json", lambda d: {**d, "T_world_odom": (2 * np.eye(4)).tolist()}),
                             "groundtruth.json", "not a rigid transform", True),
    "T_world_odom huge entries": (edit_json("groundtruth.json", lambda d: {**d, "T_world_odom": (1e300 * np.eye(4)).tolist()}),
                                  "groundtruth.json", "not a rigid transform", True),
    "T_world_odom far away": (edit_json("groundtruth.json", lambda d: json.dumps(d).replace("0.0]", "1e7]", 1)),
                              "groundtruth.json", "translates by more than", True),
    "T_world_odom 3x4": (edit_json("groundtruth.json", lambda d: {**d, "T_world_odom": np.eye(4)[:3].tolist()}),
                         "groundtruth.json", "'T_world_odom' must be a 4x4", True),
    # 7. images and masks that only a full decode shows broken (--quick checks headers only)
    "JPEG cut at 60 % + end marker": (edit_bytes("images/000001.jpg", truncated_jpeg), "images/000001.jpg",
                                      "truncated JPEG: its scan data ends before the last block", False),
    "JPEG header claims a larger frame": (small_jpeg_claiming_full_size, "images/000001.jpg", "truncated JPEG", False),
    "PNG image with short pixel data": (edit_bytes("images/000004.png", png_short_idat), "images/000004.png",
                                        "cannot decode PNG", False),
    "PNG mask with short pixel data": (edit_bytes("masks/000003.png", png_short_idat), "masks/000003.png",
                                       "cannot decode PNG", False),
    "PNG mask cut at 60 % + IEND": (edit_bytes("masks/000003.png", lambda d: d[:len(d) * 6 // 10] + d[-12:]),
                                    "masks/000003.png", "cannot decode PNG", False),
    # 8. optional files and folders that are there but broken
    "groundtruth.json dangling link": (dangling("groundtruth.json"), "groundtruth.json", "symbolic link", True),
    "groundtruth.json link loop": (loop("groundtruth.json"), "groundtruth.json", "loop of symbolic links", True),
    "masks/ dangling link": (dangling("masks"), "masks", "a symbolic link to nothing, not a folder", True),
    "masks/ link loop": (loop("masks"), "masks", "a loop of symbolic links, not a folder", True),
    "masks/ a file": (write("masks", b"x"), "masks", "is a file, not a folder", True),
    "simulation.json dangling link": (dangling("simulation.json"), "simulation.json", "symbolic link", True),
    "simulation.json a folder": (lambda s: (_remove(s / "simulation.json"), (s / "simulation.json").mkdir()),
                                 "simulation.json", "a folder, not a file", True),
    "groundtruth_poses.txt link loop": (loop("groundtruth_poses.txt"), "groundtruth_poses.txt", "loop of symbolic", True),
    "camera.json dangling link": (dangling("camera.json"), "camera.json", "symbolic link", True),
    "image dangling link": (dangling("images/000002.jpg"), "images/000002.jpg", "a symbolic link to nothing", True),
    "image link loop": (loop("images/000002.jpg"), "images/000002.jpg", "a loop of symbolic links", True),
    "image a folder": (lambda s: (_remove(s / "images/000002.jpg"), (s / "images/000002.jpg").mkdir()),
                       "images/000002.jpg", "is a folder, not a file", True),
    "images/ link loop": (loop("images"), "images", "a loop of symbolic links, not a folder", True),
    # 9. implausible cameras and poses
    "camera fx 1e308": (camera_field("fx", 1e308), "camera.json", "field 'fx' = 1e+308 px is implausible", True),
    "camera fy 0.001": (camera_field("fy", 1e-3), "camera.json", "field 'fy' = 0.001 px is implausible", True),
    "camera fx negative": (camera_field("fx", -80), "camera.json", "field 'fx' must be positive", True),
    "camera cx 1e300": (camera_field("cx", 1e300), "camera.json", "field 'cx' = 1e+300 px lies far outside", True),
    "camera cy far negative": (camera_field("cy", -1e5), "camera.json", "field 'cy' = -100000 px lies far outside", True),
    "camera width 10**9": (camera_field("width", 10 ** 9), "camera.json", "field 'width' must be 16..100000", True),
    "camera 3-pixel image": (both(camera_field("width", 3), camera_field("height", 1)), "camera.json",
                             "field 'width' must be 16..100000 pixels, got 3", True),
    "camera 70000x70000": (both(camera_field("width", 70000), camera_field("height", 70000)), "camera.json",
                           "larger than 80000000 pixels", True),
    "camera width fractional": (camera_field("width", 96.5), "camera.json", "whole numbers", True),
    "camera width true": (camera_field("width", True), "camera.json", "field 'width' must be a number, got true", True),
    "camera distortion 1e300": (camera_field("distortion", [1e300, 0, 0, 0, 0]), "camera.json",
                                "'distortion' has a coefficient of magnitude above 100", True),
    "camera distortion 3 numbers": (camera_field("distortion", [0.1, 0, 0]), "camera.json", "4 or 5 finite numbers", True),
    "camera model a list": (camera_field("model", ["pinhole"]), "camera.json", "camera model a list of 1", True),
    "camera top level a list": (write("camera.json", "[]"), "camera.json", "top level must be an object", True),
    "pose translation 1e7": (pose_line(2, lambda c: [c[0], "1e7"] + c[2:]), "poses.txt:5",
                             "translation 1e+07 m is implausibly large", True),
    "pose timestamp inf": (pose_line(1, lambda c: ["inf"] + c[1:]), "poses.txt:4", "non-finite value", True),
    "pose timestamp nan": (pose_line(3, lambda c: ["nan"] + c[1:]), "poses.txt:6", "non-finite value", True),
    "pose timestamp in nanoseconds": (pose_line(0, lambda c: ["1.7e18"] + c[1:]), "poses.txt:3",
                                      "timestamp 1.7e+18 is implausible", True),
    "pose quaternion 1e200": (pose_line(2, lambda c: c[:4] + ["1e200"] * 4), "poses.txt:5", "quaternion norm inf", True),
    "ground-truth pose translation 1e7": (pose_line(4, lambda c: [c[0], "1e7"] + c[2:], "groundtruth_poses.txt"),
                                          "groundtruth_poses.txt:7", "implausibly large", True),
    "earliest bad line reported": (both(pose_line(3, lambda c: c[:4] + ["2"] * 4), pose_line(1, lambda c: ["nan"] + c[1:])),
                                   "poses.txt:4", "non-finite value", True),
    # other finds: empty, binary and oversized files
    "camera.json empty": (write("camera.json", b""), "camera.json:1", "invalid JSON", True),
    "camera.json UTF-16": (write("camera.json", json.dumps(CAMERA.to_json()).encode("utf-16")),
                           "camera.json:1", "UTF-16 text is not supported", True),
    "camera.json NUL byte": (edit_bytes("camera.json", lambda d: d.replace(b"\n", b"\n\x00", 3)), "camera.json:2",
                             "NUL byte", True),
    "poses.txt empty": (write("poses.txt", b""), "poses.txt", "no poses", True),
    "poses.txt only comments": (write("poses.txt", "# nothing\n\n#\n"), "poses.txt", "no poses", True),
    "poses.txt NUL byte": (edit_bytes("poses.txt", lambda d: d.replace(b"\n0.100000", b"\n0.1\x00", 1)), "poses.txt:4",
                           "NUL byte", True),
    "poses.txt binary garbage": (write("poses.txt", bytes(range(256)) * 8), "poses.txt:1", "NUL byte", True),
    "poses.txt not UTF-8": (edit_bytes("poses.txt", lambda d: d.replace(b"\n0.3", b"\n\xe90.3")), "poses.txt:6",
                            "not UTF-8 text (byte 0xe9)", True),
    "poses.txt 2 GiB": (sparse("poses.txt", 2 << 30), "poses.txt", "2147483648 bytes, more than", True),
    "poses.txt 3 million lines": (write("poses.txt", "\n" * 3_000_000), "poses.txt", "more than 2000000 lines", True),
    "poses.txt one huge line": (write("poses.txt", "0 " * 1_000_000), "poses.txt:1", "got more", True),
    "poses.txt extra columns": (pose_line(0, lambda c: c + ["9"]), "poses.txt:3", "expected 8 columns", True),
    "poses.txt a word": (pose_line(0, lambda c: ["zero"] + c[1:]), "poses.txt:3", "non-numeric", True),
    "poses.txt underscore digits": (pose_line(1, lambda c: [c[0], "1_000"] + c[2:]), "poses.txt:4", "non-numeric", True),
    "poses.txt Arabic-Indic digits": (pose_line(1, lambda c: [c[0], "\u0661"] + c[2:]), "poses.txt:4", "non-numeric", True),
    "images/ a file": (write("images", b"x"), "images", "is a file, not a folder", True),
    "images/ empty": (lambda s: [p.unlink() for p in (s / "images").iterdir()], "images", "no PNG or JPEG images", True),
    "image of 300 MB": (sparse("images/000002.jpg", 300 << 20), "images/000002.jpg", "more than the 268435456 bytes", True),
    "image empty": (write("images/000002.jpg", b""), "images/000002.jpg", "not a PNG or JPEG image", True),
    "image a GIF named .jpg": (write("images/000002.jpg", b"GIF89a" + bytes(100)), "images/000002.jpg",
                               "not a PNG or JPEG image", True),
    "JPEG header claims 65535x65535": (edit_bytes("images/000002.jpg", jpeg_sof_size(65535, 65535)),
                                       "images/000002.jpg", "image is 65535x65535, camera.json says 96x64", True),
    "JPEG header claims height 0": (edit_bytes("images/000002.jpg", jpeg_sof_size(W, 0)), "images/000002.jpg",
                                    "image is 96x0", True),
    "JPEG segment length 0": (edit_bytes("images/000002.jpg", lambda d: d[:4] + b"\x00\x00" + d[6:]),
                              "images/000002.jpg", "corrupt JPEG: segment 0xffe0 has length 0", True),
    "JPEG without frame header": (edit_bytes("images/000002.jpg", lambda d: d.replace(b"\xff\xc0", b"\xff\xe5", 1)),
                                  "images/000002.jpg", "JPEG without a frame header", True),
    "JPEG without end marker": (edit_bytes("images/000002.jpg", lambda d: d[:-2]), "images/000002.jpg",
                                "truncated JPEG (no end-of-image marker)", True),
    "PNG header claims width 0": (edit_bytes("images/000004.png", png_ihdr(0, H)), "images/000004.png",
                                  "corrupt PNG header: size 0x64", True),
    "PNG header claims 2**32-1 wide": (edit_bytes("images/000004.png", png_ihdr(2 ** 32 - 1, H)), "images/000004.png",
                                       "corrupt PNG header: size 4294967295x64", True),
    "PNG header claims 192x128": (edit_bytes("images/000004.png", png_ihdr(2 * W, 2 * H)), "images/000004.png",
                                  "image is 192x128, camera.json says 96x64", True),
    "PNG header checksum wrong": (edit_bytes("images/000004.png", png_ihdr(W + 1, H, fix_crc=False)),
                                  "images/000004.png", "corrupt PNG header (IHDR checksum)", True),
    "PNG mask claims 96x32, data for 96x64": (edit_bytes("masks/000001.png", png_ihdr(W, H // 2)), "masks/000001.png",
                                              "mask is 96x32", True),
    "mask .png holding a JPEG": (jpeg_mask, "masks/000002.png", "16-bit PNG, this is a JPEG", True),
    "mask 8-bit": (eight_bit_mask, "masks/000002.png", "16-bit PNG, this is a PNG of another type (png8)", True),
    "mask missing": (lambda s: (s / "masks/000002.png").unlink(), "masks", "no mask for image 000002.jpg", True),
    "two masks for one stem": (lambda s: shutil.copy(s / "images/000001.jpg", s / "masks/000001.jpeg"),
                               "masks/000001.png", "a second mask for stem '000001'", True),
    "two images for one stem": (both(lambda s: shutil.copy(s / "images/000004.png", s / "images/000003.png"),
                                     edit_bytes("poses.txt", lambda d: d + b"0.5 0.8 0 3 1 0 0 0\n"),
                                     lambda s: (s / "groundtruth_poses.txt").unlink()),
                                "images/000003.png", "shares its stem with 000003.jpg", True),
    "mask id not in groundtruth": (edit_json("groundtruth.json", lambda d: {**d, "objects": d["objects"][:2]}),
                                   "masks/000000.png", "object ids [3] are not in groundtruth.json", False),
    "pose count differs": (edit_bytes("poses.txt", lambda d: d + b"0.5 0 0 3 1 0 0 0\n"), "poses.txt",
                           "6 poses for 5 images", True),
}


def _one_error_line(err: str, cmd: str) -> str:
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"vista {cmd}: error: "), err
    return lines[0]


def _named(seq: Path, rel: str) -> str:
    return shown_path(seq / rel.split(":")[0]) + (rel[len(rel.split(":")[0]):] + ": " if ":" in rel else ": ")


@pytest.mark.parametrize("case", list(REFUSED))
def test_check_refuses_in_one_line(seq, case, capsys):
    breaker, rel, message, quick_too = REFUSED[case]
    breaker(seq)
    for argv in (["check", "--quiet", str(seq)], ["check", "--quick", str(seq)]):
        rc = main(argv)
        out, err = capsys.readouterr()
        if argv[1] == "--quick" and not quick_too:
            assert rc == 0 and out.endswith("ok\n"), (out, err)  # headers are fine: only decoding shows it
            continue
        assert rc == 2, (case, argv, out, err)
        line = _one_error_line(err, "check")
        assert _named(seq, rel) in line, line
        assert message in line, line
        assert out == ""


@pytest.mark.parametrize("case", ["simulation.json a list", "camera fx 1e308", "camera cx 1e300", "pose translation 1e7",
                                  "simulation.json 50000 objects deep"])
def test_map_refuses_before_any_work(seq, case, tmp_path, capsys):
    breaker, rel, message, _ = REFUSED[case]
    breaker(seq)
    assert main(["map", str(seq), "--out", str(tmp_path / "run"), "--tracker", "groundtruth", "--quiet"]) == 2
    line = _one_error_line(capsys.readouterr().err, "map")
    assert _named(seq, rel) in line and message in line
    assert not (tmp_path / "run").exists()


def test_truncated_jpeg_of_the_simulator_is_refused(make_sequence, tmp_path, capsys):
    """The same cut on a full-size frame as `vista simulate` writes it (640x480)."""
    src = make_sequence(scene="highbay-1", camera="nadir", frames=6)
    dst = tmp_path / "seq"
    shutil.copytree(src, dst)
    path = dst / "images/000003.jpg"
    path.write_bytes(truncated_jpeg(path.read_bytes()))
    assert main(["check", "--quiet", str(dst)]) == 2
    line = _one_error_line(capsys.readouterr().err, "check")
    assert f"{path}: truncated JPEG" in line


JPEG_KINDS = {"baseline": [], "progressive": [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], "optimised": [cv2.IMWRITE_JPEG_OPTIMIZE, 1],
              "restart markers": [cv2.IMWRITE_JPEG_RST_INTERVAL, 2],
              "4:4:4": [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]}


@pytest.mark.parametrize("kind", list(JPEG_KINDS))
def test_cut_jpegs_of_every_kind_are_refused(seq, kind):
    img = cv2.imread(str(seq / "images/000001.jpg"))
    data = cv2.imencode(".jpg", img, JPEG_KINDS[kind])[1].tobytes()
    path = seq / "images/000001.jpg"
    path.write_bytes(data)
    check_sequence(load_sequence(seq))  # the intact file is fine
    path.write_bytes(data[:-2] + b"\xff\xff\xff\xd9" + bytes(8))  # fill bytes and zeros after the end: fine too
    check_sequence(load_sequence(seq))
    scan = data.rindex(b"\xff\xda")
    after_ff = [i + 1 for i in range(scan + 20, len(data) - 2) if data[i] == 0xFF]
    for cut in [int(len(data) * f) for f in (0.3, 0.6, 0.9, 0.99)] + after_ff[len(after_ff) // 2:][:1]:
        path.write_bytes(data[:cut] + b"\xff\xd9")
        with pytest.raises(DatasetError, match="truncated JPEG: its scan data ends|cannot decode JPEG: image file is truncated"):
            check_sequence(load_sequence(seq))


# ----------------------------------------------------------------------------- what is accepted on purpose

def _accepted(seq: Path, capsys) -> str:
    rc = main(["check", "--quiet", str(seq)])
    out, err = capsys.readouterr()
    assert rc == 0 and out.endswith("ok\n") and err == "", (out, err)
    return out


def test_byte_order_marks_and_crlf_are_accepted(seq, capsys):
    for name in ("camera.json", "poses.txt", "groundtruth.json", "simulation.json"):
        data = (seq / name).read_bytes()
        (seq / name).write_bytes(b"\xef\xbb\xbf" + (data.replace(b"\n", b"\r\n") if name == "poses.txt" else data))
    _accepted(seq, capsys)
    assert load_sequence(seq).camera == CAMERA


def test_old_mac_cr_line_ends_are_accepted(seq, capsys):
    """poses.txt (and the JSON files) with CR-only line ends hold every pose; a bad line is still named by number."""
    for name in ("camera.json", "poses.txt", "groundtruth.json", "simulation.json"):
        data = (seq / name).read_bytes()
        (seq / name).write_bytes(data.replace(b"\n", b"\r"))
    assert b"\n" not in (seq / "poses.txt").read_bytes()
    out = _accepted(seq, capsys)
    assert f"frames       {FRAMES} " in out
    assert len(load_sequence(seq).poses) == FRAMES
    lines = (seq / "poses.txt").read_bytes().split(b"\r")
    lines[2] = b"0.2 0 0 3 x 0 0 1"
    (seq / "poses.txt").write_bytes(b"\r".join(lines))
    assert main(["check", "--quiet", str(seq)]) == 2
    out, err = capsys.readouterr()
    assert _one_error_line(err, "check").endswith(f"{shown_path(seq / 'poses.txt')}:3: non-numeric value"), err


def test_groundtruth_without_objects_prints_objects_0(seq, capsys):
    shutil.rmtree(seq / "masks")  # masks would name objects the ground truth no longer lists
    write_groundtruth(seq / "groundtruth.json", np.eye(4), [])
    out = _accepted(seq, capsys)
    line = [l for l in out.splitlines() if l.startswith("objects")][0]
    assert line.split() == ["objects", "0"], line


def test_metadata_strings_are_printed_escaped(seq, capsys):
    (seq / "simulation.json").write_text('{"scene": "a\\u001b[31mred\\nline", "camera": "\\ud800", "seed": [1, 2]}')
    out = _accepted(seq, capsys)
    line = [l for l in out.splitlines() if l.startswith("simulated")][0]
    assert "scene a\\x1b[31mred\\nline" in line and "camera \\ud800" in line and "seed ?" in line


def test_quick_check_accepts_a_cut_jpeg_with_end_marker(seq, capsys):
    """Documented: --quick reads headers only, so a scan cut short is found by the full check alone."""
    edit_bytes("images/000002.jpg", truncated_jpeg)(seq)
    assert main(["check", "--quick", str(seq)]) == 0
    assert main(["check", "--quiet", str(seq)]) == 2
    capsys.readouterr()


def test_extreme_but_plausible_cameras_are_accepted(seq, capsys):
    for fields in ({"fx": 0.05 * W, "fy": 100.0 * H}, {"cx": -0.5 * W, "cy": 1.5 * H},
                   {"distortion": [-100.0, 100.0, 0.0, 0.0]}):
        (seq / "camera.json").write_text(json.dumps({**CAMERA.to_json(), **fields}))
        _accepted(seq, capsys)


# ----------------------------------------------------------------------------- in a process of its own

def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    # a hang fails by the timeout, a crash (OpenCV's segfault on non-UTF-8 paths) by its return code
    return subprocess.run([sys.executable, "-m", "vista_core.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, errors="backslashreplace", env={**os.environ, "PYTHONPATH": str(REPO)})


FIFOS = ["camera.json", "poses.txt", "groundtruth.json", "simulation.json", "groundtruth_poses.txt",
         "images/000002.jpg", "masks/000002.png", "masks", "images"]


@pytest.mark.parametrize("rel", FIFOS + ["."])
def test_fifos_are_refused_without_blocking(seq, tmp_path, rel):
    if rel == ".":  # the sequence folder itself
        seq = tmp_path / "fifo-seq"
    fifo(rel)(seq)
    res = _cli("check", "--quiet", str(seq), timeout=30)
    assert res.returncode == 2, (rel, res.stdout, res.stderr)
    line = _one_error_line(res.stderr, "check")
    assert f"{shown_path(seq / rel)}: " in line and "FIFO" in line, line


def test_non_utf8_file_names_are_accepted(seq):
    """Names that are not UTF-8 are legal POSIX names: read as bytes, shown with \\xNN escapes."""
    rename("images/000001.jpg", f"images/{BAD_NAME}.jpg")(seq)
    rename("masks/000001.png", f"masks/{BAD_NAME}.png")(seq)
    res = _cli("check", str(seq), "--quiet")
    assert res.returncode == 0 and res.stdout.endswith("ok\n"), (res.returncode, res.stdout, res.stderr)
    s = load_sequence(seq)
    k = [p.name for p in s.image_paths].index(f"{BAD_NAME}.jpg")
    assert s.mask_paths[k].name == f"{BAD_NAME}.png"
    assert s.image(k).shape == (H, W, 3) and s.mask(k).dtype == np.uint16
    check_sequence(s)
    assert "seq" in summary(s)


def test_non_utf8_file_names_in_refusals(seq):
    rename("images/000001.jpg", f"images/{BAD_NAME}.jpg")(seq)
    write(f"images/{BAD_NAME}.jpg", b"garbage" * 10)(seq)
    res = _cli("check", str(seq), "--quiet")
    assert res.returncode == 2
    line = _one_error_line(res.stderr, "check")
    assert f"{seq}/images/\\xff\\xfe.jpg: not a PNG or JPEG image" in line
    (seq / "images" / f"{BAD_NAME}.jpg").unlink()
    shutil.copy(seq / "images/000002.jpg", seq / "images" / f"{BAD_NAME}.jpg")
    res = _cli("check", str(seq), "--quiet")
    assert res.returncode == 2
    assert "no mask for image \\xff\\xfe.jpg (expected \\xff\\xfe.png)" in _one_error_line(res.stderr, "check")


# ----------------------------------------------------------------------------- fuzz

FUZZ_FILES = ["camera.json", "poses.txt", "groundtruth.json", "simulation.json", "images/000001.jpg",
              "images/000004.png", "masks/000001.png"]
TOKENS = [b"[" * 2000, b"{", b"}", b"]", b'"', b"\\", b",", b":", b"1e400", b"-" + b"9" * 400, b"9" * 5000,
          b"NaN", b"Infinity", b"true", b"null", b'"\\ud800"', b"\x00", b"\xff", b"\xef\xbb\xbf", b"\n" * 5, b"#",
          b"0.0 0 0 0 0 0 0 1\n", b"1e7", b"\r", b"\xff\xd9", b"\xff\xda\x00\x08", b"\xff\xc0\x00\x11\x08\xff\xff",
          b"\xff\xd8", b"IEND", b"IDAT", b"\x00" * 64, b"\xff" * 64, b"\x89PNG\r\n\x1a\n"]


# replacements for one JSON value or TUM number: overflow, wrong types, implausible magnitudes
JSON_VALUES = [b"1" + b"0" * 400, b"-1e999", b"NaN", b"Infinity", b"true", b"null", b'"123"', b"[]", b"{}", b"[1, 2]",
               b"[1, 2, 3, 4]", b"[true, 0, 0]", b"0", b"-1", b"1e308", b"1e-300", b"65536", b'"\\ud800"',
               b"[" * 50 + b"]" * 50, b'{"a": {"b": {}}}', b"3", b"96", b'"a\\nb"']
TUM_VALUES = [b"nan", b"inf", b"-inf", b"1e400", b"1e-400", b"1e7", b"-1e7", b"1.7e18", b"2", b"0", b"-0", b"1_0",
              b"0x10", b"+", b"", b"1 2", b"\xd9\xa1", b"\t"]
TUM_TOKEN = re.compile(rb"[-+0-9.eE]+")


def _replace_json_value(data: bytes, rng: np.random.Generator) -> bytes:
    """Put a hostile literal in place of one value (anywhere in the document) of a JSON file."""
    try:
        doc = json.loads(data)
    except ValueError:
        return data
    slots, stack = [], [doc]
    while stack:
        v = stack.pop()
        items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
        for key, child in items:
            slots.append((v, key))
            stack.append(child)
    if not slots:
        return data
    container, key = slots[int(rng.integers(0, len(slots)))]
    container[key] = "@@"
    return json.dumps(doc).encode().replace(b'"@@"', JSON_VALUES[int(rng.integers(0, len(JSON_VALUES)))], 1)


def _replace_token(data: bytes, pattern: re.Pattern, values: list[bytes], rng: np.random.Generator) -> bytes:
    tokens = list(pattern.finditer(data))
    if not tokens:
        return data
    m = tokens[int(rng.integers(0, len(tokens)))]
    return data[:m.start()] + values[int(rng.integers(0, len(values)))] + data[m.end():]


def _fix_png_checksums(data: bytes) -> bytes:
    """Recompute every chunk's CRC, so that damage reaches the decoder instead of the checksum test."""
    out, i = bytearray(data[:8]), 8
    while i + 12 <= len(data):
        n = struct.unpack(">I", data[i:i + 4])[0]
        if i + 12 + n > len(data):
            break
        body = data[i + 4:i + 8 + n]
        out += data[i:i + 8 + n] + struct.pack(">I", zlib.crc32(body))
        i += 12 + n
    return bytes(out + data[i:])


def _mutate(rel: str, data: bytes, rng: np.random.Generator) -> bytes:
    """Random damage: byte-level edits, and edits that keep the file's structure so they reach deeper checks."""
    if rel.endswith((".json", ".txt")) and rng.random() < 0.5:
        for _ in range(int(rng.integers(1, 3))):
            data = _replace_json_value(data, rng) if rel.endswith(".json") else \
                _replace_token(data, TUM_TOKEN, TUM_VALUES, rng)
        return data
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        pos = int(rng.integers(0, len(b) + 1))
        op = int(rng.integers(0, 6))
        if op == 0 and b:  # overwrite a few bytes
            for _ in range(int(rng.integers(1, 9))):
                b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        elif op == 1:  # cut the end
            del b[pos:]
        elif op == 2:  # insert random bytes
            b[pos:pos] = rng.integers(0, 256, int(rng.integers(1, 32)), dtype=np.uint8).tobytes()
        elif op == 3:  # insert a hostile token
            b[pos:pos] = TOKENS[int(rng.integers(0, len(TOKENS)))]
        elif op == 4:  # drop a span
            del b[pos:pos + int(rng.integers(1, 64))]
        else:  # repeat a span
            b[pos:pos] = b[pos:pos + int(rng.integers(1, 256))]
    if rel.endswith(".png") and rng.random() < 0.5:
        return _fix_png_checksums(bytes(b))
    return bytes(b)


def test_fuzz_loader_refuses_or_accepts_but_never_crashes(base_sequence, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(base_sequence, seq)
    originals = {rel: (seq / rel).read_bytes() for rel in FUZZ_FILES}
    rng = np.random.default_rng(12345)
    outcomes = {rel: {"ok": 0, "refused": 0} for rel in FUZZ_FILES}
    failures = []
    deadline = time.perf_counter() + 12
    cases = 0
    while cases < 1500 and time.perf_counter() < deadline:
        rel = FUZZ_FILES[cases % len(FUZZ_FILES)]
        data = _mutate(rel, originals[rel], rng)
        (seq / rel).write_bytes(data)
        try:
            check_sequence(load_sequence(seq))
            outcomes[rel]["ok"] += 1
        except VistaError as exc:
            assert isinstance(exc, DatasetError) and "\n" not in str(exc)
            outcomes[rel]["refused"] += 1
        except Exception as exc:  # the point of the test: anything else is a bug, reported with its input
            (tmp_path / f"failure-{cases}.bin").write_bytes(data)
            failures.append(f"case {cases}, {rel}: {type(exc).__name__}: {exc}"[:300])
        (seq / rel).write_bytes(originals[rel])
        cases += 1
    assert not failures, "\n".join(failures[:10])
    assert cases >= 500, f"only {cases} cases in the time allowed"
    for rel, n in outcomes.items():  # the damage must reach the checks, and not every change is fatal
        assert n["refused"] > 0, (rel, n)
    assert sum(n["ok"] for n in outcomes.values()) > 0, outcomes
