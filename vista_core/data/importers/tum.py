"""``vista import tum``: a TUM RGB-D benchmark folder.

Reads ``rgb.txt`` ("timestamp filename"), a TUM trajectory (``groundtruth.txt`` or
``--trajectory``, camera-to-world, "t tx ty tz qx qy qz qw"), and optionally ``depth.txt``
(16-bit PNGs, 5000 units per metre, registered to the colour camera) and
``accelerometer.txt`` ("t ax ay az", m/s^2). Poses are interpolated at the image
timestamps; ``poses.txt`` keeps the image timestamps of the source.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import time
from pathlib import Path

import numpy as np

from vista_core.data.files import read_bytes
from vista_core.data.importers.common import (CAMERA_PRESETS, ImportReport, add_camera_argument,
                                              camera_from_option, gravity_alignment, interpolate_poses,
                                              check_timestamps, nearest, open_output, positive_option, read_table,
                                              read_trajectory, timed)
from vista_core.data.sequence import (MAX_IMAGE_BYTES, Camera, DatasetError, image_header, read_text_file, entry_state,
                                      shown_path)

TUM_DEPTH_SCALE = 5000.0  # TUM depth PNG units per metre
# The Kinect accelerometer's axes in the colour camera's (OpenCV) frame: x and y reversed, a half
# turn about the optical axis. Found on fr1/rpy against the motion capture (z up): the measured
# specific force then points up within 3.4 degrees on average, hand-held motion included.
R_CAMERA_ACCEL = np.diag([-1.0, -1.0, 1.0])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectory", type=Path, default=None,
                   help="TUM trajectory of the colour camera (default: SOURCE/groundtruth.txt)")
    add_camera_argument(p)
    p.add_argument("--max-gap", type=float, default=0.1,
                   help="s: drop images between two trajectory poses further apart than this (default 0.1)")
    p.add_argument("--depth", choices=("auto", "none"), default="auto",
                   help="auto: keep depth images when depth.txt is there (default); none: do not")
    p.add_argument("--depth-tolerance", type=float, default=0.02,
                   help="s: an image without a depth image this close in time is dropped (default 0.02)")
    p.add_argument("--gravity", choices=("none", "accelerometer"), default="none",
                   help="accelerometer: rotate the trajectory's frame so that z is up, from accelerometer.txt")


def _read_frame_bytes(path: Path, listed: Path, line: int) -> bytes:
    def error(message: str) -> DatasetError:
        return DatasetError(path, f"{message} (listed in {shown_path(listed.name)} line {line})")
    return read_bytes(path, MAX_IMAGE_BYTES, error)


def _preset_from_header(rgb_txt: Path) -> str | None:
    """fr1/fr2/fr3 from the bag named in rgb.txt's comments ("# file: 'rgbd_dataset_freiburg1_rpy.bag'")."""
    head = "\n".join(line for line in read_text_file(rgb_txt, 1 << 27).split("\n", 20)[:20] if line.startswith("#"))
    found = re.search(r"freiburg([123])", head)
    return f"fr{found[1]}" if found else None


def _listing(source: Path, name: str) -> tuple[np.ndarray, np.ndarray, list[Path], Path]:
    """(timestamps, line numbers, file paths) of rgb.txt or depth.txt."""
    path = source / name
    table = read_table(path, 1, "timestamp filename", text_column=True)
    check_timestamps(path, table.values[:, 0], table.lines)
    files = []
    for line, rel in zip(table.lines, table.text):
        if not rel or "\0" in rel:
            raise DatasetError(path, "missing or invalid file name", int(line))
        files.append(source / rel)
    return table.values[:, 0], table.lines, files, path


def run(args: argparse.Namespace) -> ImportReport:
    start = time.perf_counter()
    source = Path(args.source)
    if not source.is_dir():
        raise DatasetError(source, "is not a folder (a TUM RGB-D folder holds rgb.txt)")
    positive_option("--max-gap", args.max_gap)
    positive_option("--depth-tolerance", args.depth_tolerance)
    stamps, lines, files, rgb_txt = _listing(source, "rgb.txt")
    report = ImportReport("tum", str(source), frames_total=len(stamps))
    traj_path = Path(args.trajectory) if args.trajectory is not None else source / "groundtruth.txt"
    t_traj, T_traj = read_trajectory(traj_path)
    interp = interpolate_poses(t_traj, T_traj, stamps, args.max_gap)
    report.drop("outside_trajectory", interp.outside)
    report.drop("in_trajectory_gap", interp.in_gap)
    keep = np.flatnonzero(interp.kept)
    poses = interp.poses

    depth_files: list[tuple[Path, int] | None] = [None] * len(stamps)
    if args.depth == "auto" and entry_state(source / "depth.txt") != "missing":
        d_stamps, d_lines, d_files, _ = _listing(source, "depth.txt")
        match = nearest(d_stamps, stamps)
        close = np.abs(d_stamps[match] - stamps) <= args.depth_tolerance
        report.drop("no_depth_image", int((~close[keep]).sum()))
        poses = poses[close[keep]]
        keep = keep[close[keep]]
        depth_files = [(d_files[match[i]], int(d_lines[match[i]])) for i in range(len(stamps))]
        report.notes["depth_scale"] = TUM_DEPTH_SCALE

    gravity = np.eye(3)
    if args.gravity == "accelerometer":
        accel_path = source / "accelerometer.txt"
        acc = read_table(accel_path, 4, "timestamp ax ay az")
        check_timestamps(accel_path, acc.values[:, 0], acc.lines)
        a = acc.values[:, 1:]
        norms = np.linalg.norm(a, axis=1)
        at = interpolate_poses(t_traj, T_traj, acc.values[:, 0], args.max_gap)
        usable = norms[at.kept] > 1.0
        if usable.sum() < 10:
            raise DatasetError(accel_path, f"only {int(usable.sum())} accelerometer samples lie inside the trajectory "
                                           "(at least 10 are needed for --gravity accelerometer)")
        up_cam = (a[at.kept][usable] / norms[at.kept][usable, None]) @ R_CAMERA_ACCEL.T
        up_world = np.einsum("nij,nj->ni", at.poses[usable, :3, :3], up_cam)
        try:
            gravity = gravity_alignment(up_world)
        except ValueError as exc:
            raise DatasetError(accel_path, str(exc)) from None
        report.notes["gravity_tilt_deg"] = float(np.degrees(np.arccos(np.clip(gravity[2, 2], -1, 1))))
    align = np.eye(4)
    align[:3, :3] = gravity
    report.notes["T_trajectory_odom"] = np.linalg.inv(align).round(12).tolist()

    with open_output(args.out, args.overwrite) as writer:
        camera: Camera | None = None
        for pose, i in zip(poses, keep):
            data = _read_frame_bytes(files[i], rgb_txt, int(lines[i]))
            if camera is None:
                w, h, _ = image_header(files[i], data)
                camera = _camera(args.camera, rgb_txt, w, h, files[i])
                report.notes["camera"] = args.camera or _preset_from_header(rgb_txt)
            depth = None
            if depth_files[i] is not None:
                dpath, dline = depth_files[i]
                depth = _read_frame_bytes(dpath, source / "depth.txt", dline)
                dw, dh, kind = image_header(dpath, depth)
                if kind != "png16" or (dw, dh) != (camera.width, camera.height):
                    raise DatasetError(dpath, f"depth image must be a single-channel 16-bit PNG of "
                                              f"{camera.width}x{camera.height}, this is {kind} {dw}x{dh}")
            truth = pose if args.trajectory is None else None
            writer.add(stamps[i], align @ pose, data, files[i], depth=depth, truth=truth)
        if camera is None:
            raise DatasetError(rgb_txt, "no image has a pose: " + report.line())
        if "depth_scale" in report.notes:
            camera = dataclasses.replace(camera, depth_scale=TUM_DEPTH_SCALE)
        writer.finish(camera, report, f"vista import tum {shown_path(source)}: image timestamps, poses "
                                      f"interpolated from {shown_path(traj_path.name)}")
    return timed(report, start)


def _camera(option: str | None, rgb_txt: Path, width: int, height: int, first: Path) -> Camera:
    name = option or _preset_from_header(rgb_txt)
    if name is None:
        raise DatasetError(rgb_txt, f"unknown camera: its header names no freiburg1/2/3 bag; pass --camera "
                                    f"{'|'.join(CAMERA_PRESETS)} or --camera camera.json")
    return camera_from_option(name, width, height, first)
