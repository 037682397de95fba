"""``vista import rosbag``: a ROS 1 ``.bag`` or a ROS 2 bag folder, read with ``rosbags`` (no ROS install).

Topics (each found by type when there is only one of its kind, else named):
- images: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage``
  (JPEG or PNG, copied as they are);
- intrinsics: ``sensor_msgs/CameraInfo`` (first message; plumb_bob / rational_polynomial's first five
  coefficients are refused unless they are the OpenCV five), or ``--camera FILE``;
- poses of the camera's optical frame (OpenCV axes): ``geometry_msgs/PoseStamped``,
  ``PoseWithCovarianceStamped``, ``TransformStamped`` or ``nav_msgs/Odometry``.
Times are the messages' header stamps; poses are interpolated at the image stamps.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vista_core.data.geometry import make_pose, quat_to_matrix
from vista_core.data.importers.common import (ImportReport, camera_from_option, check_timestamps,
                                              interpolate_poses, open_output, positive_option, timed)
from vista_core.data.sequence import (MAX_DISTORTION, QUAT_NORM_TOLERANCE, Camera, DatasetError, entry_state,
                                      image_header, shown_path)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")
CHANNELS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True), "mono8": (1, False)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--image-topic", default=None, help="default: the bag's only Image or CompressedImage topic")
    p.add_argument("--camera-info-topic", default=None, help="default: the bag's only CameraInfo topic")
    p.add_argument("--pose-topic", default=None,
                   help="poses of the camera's optical frame (default: the bag's only pose or odometry topic)")
    p.add_argument("--camera", default=None, metavar="FILE", help="camera.json instead of a CameraInfo topic")
    p.add_argument("--max-gap", type=float, default=0.1,
                   help="s: drop images between two poses further apart than this (default 0.1)")


def _topic(bag: Path, reader, option: str | None, types: tuple[str, ...], what: str, flag: str):
    """The connections of the named topic, or of the only topic of one of ``types``."""
    if option is not None:
        conns = [c for c in reader.connections if c.topic == option]
        if not conns:
            raise DatasetError(bag, f"no topic {option!r} (topics: {', '.join(sorted({c.topic for c in reader.connections}))[:300]})")
        if conns[0].msgtype not in types:
            raise DatasetError(bag, f"topic {option!r} is {conns[0].msgtype}, not {' or '.join(types)}")
    else:
        topics = sorted({c.topic for c in reader.connections if c.msgtype in types})
        if len(topics) != 1:
            found = f"{len(topics)} ({', '.join(topics)[:200]})" if topics else "none"
            raise DatasetError(bag, f"{what} topic: found {found}; name it with {flag}")
        conns = [c for c in reader.connections if c.topic == topics[0]]
    if sum(c.msgcount for c in conns) == 0:
        raise DatasetError(bag, f"topic {conns[0].topic!r} is empty (no {what} messages)")
    return conns


def _stamp(msg) -> float:
    stamp = msg.header.stamp
    sec = getattr(stamp, "sec", None)
    nsec = getattr(stamp, "nanosec", None)
    if sec is None:
        sec, nsec = stamp.secs, stamp.nsecs
    return float(sec) + float(nsec) * 1e-9


def _pose(msg, msgtype: str) -> tuple[np.ndarray, np.ndarray]:
    if msgtype.endswith("TransformStamped"):
        t, q = msg.transform.translation, msg.transform.rotation
    elif msgtype.endswith("PoseStamped"):
        t, q = msg.pose.position, msg.pose.orientation
    else:  # PoseWithCovarianceStamped, Odometry: pose.pose
        t, q = msg.pose.pose.position, msg.pose.pose.orientation
    return np.array([t.x, t.y, t.z], float), np.array([q.x, q.y, q.z, q.w], float)


def _field(msg, name: str):
    return getattr(msg, name, None) if hasattr(msg, name) else getattr(msg, name.upper())


def _camera_info(bag: Path, msg, topic: str) -> Camera:
    K = np.asarray(_field(msg, "k"), float)
    D = np.asarray(_field(msg, "d"), float)
    model = str(msg.distortion_model or "plumb_bob")
    where = f"topic {topic!r}: CameraInfo"
    if K.shape != (9,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise DatasetError(bag, f"{where} K is not a finite camera matrix")
    if not np.all(np.isfinite(D)):
        raise DatasetError(bag, f"{where} D holds non-finite values")
    if model not in ("plumb_bob", "rational_polynomial") or len(D) not in (0, 4, 5, 8) \
            or (len(D) == 8 and np.any(D[5:] != 0)):
        raise DatasetError(bag, f"{where} distortion model {model!r} with {len(D)} coefficients is not supported "
                                "(OpenCV k1 k2 p1 p2 k3 only)")
    D = D[:5]
    if np.any(np.abs(D) > MAX_DISTORTION):
        raise DatasetError(bag, f"{where} has a distortion coefficient of magnitude above {MAX_DISTORTION:g}")
    return Camera(int(msg.width), int(msg.height), float(K[0]), float(K[4]), float(K[2]), float(K[5]),
                  tuple(float(d) for d in D) if np.any(D) else ())


def _pixels(bag: Path, msg, topic: str) -> np.ndarray:
    """An Image message's pixels as RGB uint8 (H, W, 3)."""
    enc = str(msg.encoding).lower()
    if enc not in CHANNELS:
        raise DatasetError(bag, f"topic {topic!r}: image encoding {enc[:20]!r} is not supported "
                                f"({', '.join(CHANNELS)})")
    ch, bgr = CHANNELS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if not (0 < w <= 100_000 and 0 < h <= 100_000) or step < w * ch or data.size < step * h:
        raise DatasetError(bag, f"topic {topic!r}: image of {w}x{h}, step {step}, holds {data.size} bytes")
    img = data[:step * h].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    img = img[:, :, :3]
    return img[:, :, ::-1] if bgr else img


def run(args: argparse.Namespace) -> ImportReport:
    from rosbags.highlevel import AnyReader
    start = time.perf_counter()
    positive_option("--max-gap", args.max_gap)
    bag = Path(args.source)
    state = entry_state(bag)
    if state not in ("file", "dir"):
        raise DatasetError(bag, "is missing" if state == "missing" else "is not a bag file or a ROS 2 bag folder")
    try:
        reader = AnyReader([bag])
        reader.open()
    except Exception as exc:  # rosbags raises its own error types (and others on garbage)
        raise DatasetError(bag, f"cannot read as a ROS bag: {' '.join(str(exc).split())[:200]}") from None
    try:
        return _import(args, bag, reader, start)
    finally:
        reader.close()


def _read(bag: Path, reader, conns):
    """(message, type) of the connections, deserialised; a broken message is refused with its topic."""
    for conn, _, raw in reader.messages(connections=conns):
        try:
            yield reader.deserialize(raw, conn.msgtype), conn.msgtype
        except Exception as exc:  # rosbags' deserialisers raise assorted errors on damaged data
            raise DatasetError(bag, f"topic {conn.topic!r}: a message does not deserialise "
                                    f"({' '.join(str(exc).split())[:120]})") from None


def _import(args: argparse.Namespace, bag: Path, reader, start: float) -> ImportReport:
    image_conns = _topic(bag, reader, args.image_topic, IMAGE_TYPES, "image", "--image-topic")
    pose_conns = _topic(bag, reader, args.pose_topic, POSE_TYPES, "pose", "--pose-topic")
    image_topic, pose_topic = image_conns[0].topic, pose_conns[0].topic
    camera = None
    if not args.camera:
        info_conns = _topic(bag, reader, args.camera_info_topic, INFO_TYPES, "camera_info", "--camera-info-topic")
        msg, _ = next(_read(bag, reader, info_conns))
        camera = _camera_info(bag, msg, info_conns[0].topic)
    stamps, ts, qs = [], [], []
    for msg, msgtype in _read(bag, reader, pose_conns):
        stamps.append(_stamp(msg))
        t, q = _pose(msg, msgtype)
        ts.append(t)
        qs.append(q)
    t_pose, T, Q = np.array(stamps), np.array(ts), np.array(qs)
    where = bag / f"topic {pose_topic.lstrip('/')}"
    finite = np.isfinite(T).all(1) & np.isfinite(Q).all(1)
    norm = np.linalg.norm(np.where(finite[:, None], Q, 1.0), axis=1)
    bad = np.flatnonzero(~finite | (np.abs(norm - 1) > QUAT_NORM_TOLERANCE) | (np.abs(T).max(1) > 1e6))
    if len(bad):
        raise DatasetError(where, f"pose message {bad[0]} is not finite, not a unit quaternion or beyond 10^6 m")
    order = np.argsort(t_pose, kind="stable")
    t_pose, T, Q = t_pose[order], T[order], Q[order]
    check_timestamps(where, t_pose)
    Q = Q / norm[order, None]
    poses = make_pose(quat_to_matrix(Q), T)
    report = ImportReport("rosbag", str(bag), frames_total=sum(c.msgcount for c in image_conns))
    report.notes.update(image_topic=image_topic, pose_topic=pose_topic)
    previous = -np.inf
    with open_output(args.out, args.overwrite) as writer:
        for msg, msgtype in _read(bag, reader, image_conns):
            stamp = _stamp(msg)
            if not stamp > previous:
                report.drop("stamp_not_after_previous")
                continue
            interp = interpolate_poses(t_pose, poses, np.array([stamp]), args.max_gap)
            if not interp.kept[0]:
                report.drop("outside_trajectory" if interp.outside else "in_trajectory_gap")
                continue
            previous = stamp
            image = bytes(msg.data) if msgtype.endswith("CompressedImage") else _pixels(bag, msg, image_topic)
            if camera is None:
                if isinstance(image, np.ndarray):
                    w, h = image.shape[1], image.shape[0]
                else:
                    w, h, _ = image_header(bag / f"topic {image_topic.lstrip('/')}", image)
                camera = camera_from_option(args.camera, w, h, bag)
            writer.add(stamp, interp.poses[0], image, bag / f"topic {image_topic.lstrip('/')}", encode_as=".png")
        if camera is None:
            raise DatasetError(bag, "no image has a pose: " + report.line())
        writer.finish(camera, report, f"vista import rosbag {shown_path(bag.name)}: {image_topic} at its header stamps, "
                                      f"poses from {pose_topic}")
    return timed(report, start)
