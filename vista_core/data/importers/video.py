"""``vista import video``: a video file, a TUM trajectory of its camera and a camera.json.

One frame per trajectory pose: the video frame whose time (``--start`` plus the frame's
position in the video, as OpenCV's decoder reports it) lies nearest to the pose's timestamp,
within half a frame interval; poses with no such frame are dropped and counted.
``poses.txt`` keeps the trajectory's timestamps.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from vista_core.data.importers.common import (ImportReport, add_camera_argument, camera_from_option, nearest, open_output,
                                              read_trajectory, timed)
from vista_core.data.sequence import FILE_PROBLEM, DatasetError, entry_state, shown_path

MAX_VIDEO_FRAMES = 1_000_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectory", type=Path, required=True, help="TUM trajectory of the camera (camera-to-world)")
    add_camera_argument(p)
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="trajectory time of the video's first frame (default: the trajectory's first timestamp)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th trajectory pose (default 1)")


def _open(path: Path, link_dir: Path):
    """cv2.VideoCapture of a regular file; a name OpenCV cannot take (not UTF-8) is opened through a link."""
    import cv2
    state = entry_state(path)
    if state != "file":
        raise DatasetError(path, FILE_PROBLEM[state])
    target = path
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        target = link_dir / ("video" + (path.suffix if path.suffix.isascii() else ""))
        if not os.path.lexists(target):
            os.symlink(os.path.abspath(path), target)
    cap = cv2.VideoCapture(str(target))
    if not cap.isOpened():
        raise DatasetError(path, "cannot open as a video (OpenCV found no decoder for it)")
    return cap


def frame_times(path: Path, link_dir: Path) -> np.ndarray:
    """Each frame's time in the video (s), from the decoder, without decoding pixels."""
    import cv2
    cap = _open(path, link_dir)
    times = []
    try:
        while cap.grab():
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
            if len(times) > MAX_VIDEO_FRAMES:
                raise DatasetError(path, f"more than {MAX_VIDEO_FRAMES} frames")
    finally:
        cap.release()
    t = np.array(times)
    if not len(t):
        raise DatasetError(path, "no frame could be read")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        cap = _open(path, link_dir)
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if not (np.isfinite(fps) and 0 < fps < 10000):
            raise DatasetError(path, "the decoder gives neither frame times nor a frame rate")
        t = np.arange(len(t)) / fps
    return t - t[0]


def run(args: argparse.Namespace) -> ImportReport:
    start = time.perf_counter()
    source = Path(args.source)
    if args.camera is None:
        raise DatasetError(source, "unknown camera: pass --camera camera.json")
    if args.every < 1:
        raise DatasetError(Path("--every"), f"must be at least 1, got {args.every}")
    stamps, poses = read_trajectory(Path(args.trajectory))
    stamps, poses = stamps[::args.every], poses[::args.every]
    t0 = stamps[0] if args.start is None else args.start
    if not np.isfinite(t0):
        raise DatasetError(Path("--start"), f"must be a finite time, got {args.start}")
    report = ImportReport("video", str(source), frames_total=len(stamps))
    with tempfile.TemporaryDirectory() as links:
        times = frame_times(source, Path(links))
        period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
        rel = stamps - t0
        nearest_frame = nearest(times, rel)
        gap = np.abs(times[nearest_frame] - rel)
        close = gap <= period / 2 + 1e-6
        # a frame nearest to several poses takes the closest of them
        order = np.lexsort((gap, nearest_frame))
        closest = np.zeros(len(stamps), bool)
        closest[order[np.r_[True, nearest_frame[order][1:] != nearest_frame[order][:-1]]]] = True
        report.drop("no_video_frame", int((~close).sum()))
        report.drop("same_video_frame", int((close & ~closest).sum()))
        wanted = {int(nearest_frame[i]): i for i in np.flatnonzero(close & closest)}
        report.notes.update(video_frames=len(times), video_period_s=period, start=float(t0))
        with open_output(args.out, args.overwrite) as writer:
            cap = _open(source, Path(links))
            camera = None
            try:
                for k in range(max(wanted) + 1 if wanted else 0):
                    if not cap.grab():
                        raise DatasetError(source, f"frame {k} could not be read a second time")
                    if k not in wanted:
                        continue
                    ok, bgr = cap.retrieve()
                    if not ok or bgr is None:
                        raise DatasetError(source, f"frame {k} does not decode")
                    if camera is None:
                        camera = camera_from_option(args.camera, bgr.shape[1], bgr.shape[0], source)
                    i = wanted[k]
                    writer.add(stamps[i], poses[i], np.ascontiguousarray(bgr[:, :, ::-1]), source, encode_as=".png")
            finally:
                cap.release()
            if camera is None:
                raise DatasetError(Path(args.trajectory), "no trajectory pose falls on a video frame: " + report.line())
            writer.finish(camera, report, f"vista import video {shown_path(source.name)}: trajectory timestamps")
    return timed(report, start)
