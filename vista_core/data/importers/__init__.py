"""``vista import FORMAT SOURCE --out SEQUENCE``: the dataset layout from the formats users have.

One module per format (``tum``, ``images``, ``video``, ``euroc``, ``rosbag``), each with
``add_arguments(parser)`` and ``run(args) -> ImportReport``; ``common`` holds what they share.
Modules are imported when their format is asked for, so heavy readers stay lazy.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

FORMATS = {
    "tum": "a TUM RGB-D folder: rgb.txt, groundtruth.txt (or --trajectory), optional depth.txt, accelerometer.txt",
    "images": "a folder of geotagged JPEG photos: EXIF GPS and capture time, DJI XMP gimbal angles",
    "video": "a video file with a TUM trajectory of its camera and a camera.json",
    "euroc": "an ASL (EuRoC MAV) folder: mav0/cam0/data.csv, data/, sensor.yaml, a body trajectory",
    "rosbag": "a ROS 1 .bag or ROS 2 bag folder: an image topic, camera_info and a pose or odometry topic",
}


def add_import_parser(sub: argparse._SubParsersAction) -> None:
    """The ``import`` sub-command with one sub-parser per format."""
    p = sub.add_parser("import", help="write the dataset layout from a TUM, EuRoC, photo, video or ROS bag source")
    formats = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    for name, what in FORMATS.items():
        f = formats.add_parser(name, help=what, description=what)
        f.add_argument("source", type=Path)
        f.add_argument("--out", required=True, type=Path, help="the sequence folder to write")
        f.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
        f.add_argument("--quiet", action="store_true")
        importlib.import_module(f"vista_core.data.importers.{name}").add_arguments(f)
    p.set_defaults(func=cmd_import)


def cmd_import(args: argparse.Namespace) -> int:
    report = importlib.import_module(f"vista_core.data.importers.{args.format}").run(args)
    print(f"wrote {args.out}: {report.line()}; {report.seconds:.1f} s")
    if "motion_summary" in report.notes:
        print(report.notes["motion_summary"])
    return 0
