"""``vista import euroc``: an ASL (EuRoC MAV) folder.

Reads ``mav0/cam0/data.csv`` ("#timestamp [ns],filename"), the images in ``mav0/cam0/data/``,
``mav0/cam0/sensor.yaml`` (``intrinsics: [fu, fv, cu, cv]``, ``distortion_model:
radial-tangential``, ``distortion_coefficients: [k1, k2, p1, p2]``, ``resolution: [w, h]``,
``T_BS``: the camera in the body frame) and a body trajectory: ``--trajectory`` (a TUM file,
seconds, e.g. from the user's VIO) or ``mav0/state_groundtruth_estimate0/data.csv``
(nanoseconds, position, then quaternion w x y z). Camera poses are T_world_body(t) · T_BS at
the image timestamps (geodesic rotation + linear position between the body poses).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vista_core.data.files import read_bytes
from vista_core.data.geometry import make_pose, quat_to_matrix
from vista_core.data.importers.common import (ImportReport, camera_from_option, check_timestamps,
                                              interpolate_poses, open_output, positive_option, read_table, read_trajectory, timed)
from vista_core.data.sequence import (MAX_IMAGE_BYTES, MAX_JSON_BYTES, QUAT_NORM_TOLERANCE, Camera, DatasetError,
                                      read_text_file, reals, shown_path)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera-name", default="cam0", help="the camera folder under mav0/ (default cam0)")
    p.add_argument("--trajectory", type=Path, default=None,
                   help="TUM trajectory of the body (IMU) frame in seconds (default: the ground truth, "
                        "mav0/state_groundtruth_estimate0/data.csv)")
    p.add_argument("--camera", default=None, metavar="FILE", help="camera.json instead of sensor.yaml's intrinsics")
    p.add_argument("--max-gap", type=float, default=0.1,
                   help="s: drop images between two trajectory poses further apart than this (default 0.1)")


def read_sensor_yaml(path: Path) -> tuple[Camera, np.ndarray]:
    """Intrinsics and T_BS (camera in body) from a Kalibr/ASL sensor.yaml."""
    import yaml
    text = read_text_file(path, MAX_JSON_BYTES)
    try:
        data = yaml.safe_load(text.replace("%YAML:1.0", "", 1))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise DatasetError(path, f"invalid YAML: {getattr(exc, 'problem', None) or 'syntax error'}",
                           mark.line + 1 if mark is not None else None) from None
    except RecursionError:
        raise DatasetError(path, "invalid YAML: nested too deeply") from None
    if not isinstance(data, dict):
        raise DatasetError(path, "top level must be a mapping")
    model = data.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan", "plumb_bob", "none"):
        raise DatasetError(path, f"distortion model {str(model)[:40]!r} is not supported (radial-tangential only)")
    intr = reals(data.get("intrinsics"), 4)
    res = reals(data.get("resolution"), 2)
    dist = data.get("distortion_coefficients", [])
    dist = reals(dist, len(dist)) if isinstance(dist, list) and len(dist) in (0, 4, 5) else None
    if intr is None or res is None or dist is None:
        raise DatasetError(path, "needs 'intrinsics' [fu, fv, cu, cv], 'resolution' [w, h] and "
                                 "'distortion_coefficients' [k1, k2, p1, p2] of finite numbers")
    tbs = data.get("T_BS", {})
    cells = reals(tbs.get("data") if isinstance(tbs, dict) else None, 16)
    if cells is None:
        raise DatasetError(path, "'T_BS' must hold 'data': 16 finite numbers (row-major 4x4)")
    T = np.array(cells).reshape(4, 4)
    r = T[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(path, "'T_BS' is not a rigid transform")
    u, _, vt = np.linalg.svd(r)
    T[:3, :3] = u @ vt
    if res[0] != int(res[0]) or res[1] != int(res[1]):
        raise DatasetError(path, "'resolution' must be whole numbers")
    return Camera(int(res[0]), int(res[1]), *intr, tuple(dist)), T


def read_groundtruth_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Body poses from state_groundtruth_estimate0/data.csv (ns; p x y z; q w x y z; ...)."""
    table = read_table(path, 8, "timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...", separator=",", ignore_rest=True)
    v = table.values
    check_timestamps(path, v[:, 0], table.lines, scale=1e-9)
    q = v[:, [5, 6, 7, 4]]
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1) > QUAT_NORM_TOLERANCE)
    if len(bad):
        raise DatasetError(path, f"quaternion norm {norm[bad[0]]:.4g} is far from 1", int(table.lines[bad[0]]))
    return v[:, 0] * 1e-9, make_pose(quat_to_matrix(q / norm[:, None]), v[:, 1:4])


def run(args: argparse.Namespace) -> ImportReport:
    start = time.perf_counter()
    positive_option("--max-gap", args.max_gap)
    source = Path(args.source)
    cam_dir = source / "mav0" / args.camera_name
    if not cam_dir.is_dir():
        raise DatasetError(cam_dir, "folder is missing (an ASL folder holds mav0/cam0/)")
    listing = read_table(cam_dir / "data.csv", 1, "#timestamp [ns],filename", text_column=True, separator=",")
    stamps_ns = listing.values[:, 0]
    check_timestamps(listing.path, stamps_ns, listing.lines, scale=1e-9)
    stamps = stamps_ns * 1e-9
    camera, T_BS = read_sensor_yaml(cam_dir / "sensor.yaml")
    if args.camera:
        camera = camera_from_option(args.camera, camera.width, camera.height, cam_dir / "sensor.yaml")
    if args.trajectory is not None:
        t_body, T_body = read_trajectory(Path(args.trajectory))
        traj_name = shown_path(Path(args.trajectory).name)
    else:
        t_body, T_body = read_groundtruth_csv(source / "mav0" / "state_groundtruth_estimate0" / "data.csv")
        traj_name = "state_groundtruth_estimate0/data.csv"
    report = ImportReport("euroc", str(source), frames_total=len(stamps))
    interp = interpolate_poses(t_body, T_body, stamps, args.max_gap)
    report.drop("outside_trajectory", interp.outside)
    report.drop("in_trajectory_gap", interp.in_gap)
    report.notes["T_BS"] = T_BS.round(12).tolist()
    with open_output(args.out, args.overwrite) as writer:
        for pose, i in zip(interp.poses, np.flatnonzero(interp.kept)):
            name = listing.text[i]
            path = cam_dir / "data" / name
            line = int(listing.lines[i])
            data = read_bytes(path, MAX_IMAGE_BYTES,
                              lambda m, path=path, line=line: DatasetError(path, f"{m} (listed in data.csv line {line})"))
            writer.add(stamps_ns[i] * 1e-9, pose @ T_BS, data, path,
                       truth=pose @ T_BS if args.trajectory is None else None)
        writer.finish(camera, report, f"vista import euroc {shown_path(source)}: camera poses from {traj_name} and T_BS")
    return timed(report, start)
