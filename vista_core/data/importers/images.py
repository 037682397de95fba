"""``vista import images``: a folder of geotagged photos (drone survey stills).

Position: EXIF GPS (latitude, longitude, altitude), converted to local east-north-up metres
(pymap3d) about ``--origin lat,lon,alt`` or, by default, about the first photo's take-off
point (its position, at its altitude less DJI's RelativeAltitude when the XMP has it).

Orientation: DJI XMP ``GimbalYawDegree``, ``GimbalPitchDegree``, ``GimbalRollDegree``
(degrees; yaw clockwise from north, pitch 0 = level and -90 = straight down, roll about the
view direction), read as the aerospace Z-Y-X rotation of a body frame (x along the view,
y right, z down) in north-east-down. The OpenCV camera (x right, y down, z along the view)
is that body frame with its axes renamed, so

    R_enu_cam = R_enu_ned · Rz(yaw) · Ry(pitch) · Rx(roll) · [[0,0,1],[1,0,0],[0,1,0]].

At pitch -90 and yaw 0 the camera looks down with the image top to the north and its x
axis to the east. ``--yaw flight`` takes FlightYawDegree instead, ``--yaw first`` the first
photo's gimbal yaw for every photo (flights that keep one heading, whatever their tags say).

``--check-motion`` compares, for each consecutive pair, the image motion (SIFT features and a
RANSAC homography) with the motion the poses predict for the ground (z = 0) under the first
image's centre, and reports the angle between them in import.json: a leg whose yaw tags are
half a turn off shows up as pairs near 180 degrees. On the Brighton flight the middle leg's
gimbal and flight yaw tags say -132 degrees while its photos are not turned against the
other legs' (about 45 degrees): imported with ``--yaw first`` every pair agrees.

Intrinsics: ``--camera FILE``, else EXIF FocalLength (mm) over the sensor width of the body
(``--sensor-width`` or the table below), else FocalLengthIn35mmFilm over the 35 mm diagonal;
principal point at the image centre, no distortion.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import math
import os
import re
import struct
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.data.files import read_bytes
from vista_core.data.geometry import make_pose
from vista_core.data.importers.common import (ImportReport, add_camera_argument, camera_from_option, open_output,
                                              scaled_camera, timed)
from vista_core.data.sequence import (IMAGE_SUFFIXES, MAX_IMAGE_BYTES, Camera, DatasetError, _FILE_PROBLEM,
                                      _FOLDER_PROBLEM, _image_header, _state, load_sequence, shown_path)

# Sensor width (mm) of camera bodies, by EXIF Model. 1/2.3" sensors are 6.17 x 4.55 mm, 1" ones 13.2 x 8.8 mm.
SENSOR_WIDTH_MM = {
    "FC300S": 6.17, "FC300X": 6.17, "FC300C": 6.17,   # Phantom 3 Advanced / Professional / Standard
    "FC330": 6.17, "FC220": 6.17, "FC2103": 6.17,     # Phantom 4, Mavic Pro, Mavic Air
    "FC6310": 13.2, "FC6310S": 13.2, "FC6310R": 13.2,  # Phantom 4 Pro / Pro V2 / RTK
    "L1D-20C": 13.2,                                   # Mavic 2 Pro (Hasselblad)
}
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
XMP_LIMIT = 1 << 20
R_ENU_NED = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
R_BODY_CAM = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
_DJI = re.compile(rb'drone-dji:(\w+)\s*=\s*"([^"]{0,64})"|<drone-dji:(\w+)>([^<]{0,64})</drone-dji:\w+>')
_EXIF_TIME = re.compile(r"(\d{4}):(\d{2}):(\d{2})[ T](\d{2}):(\d{2}):(\d{2})")

# EXIF tags
_MODEL, _MAKE, _EXIF_IFD, _GPS_IFD = 0x0110, 0x010F, 0x8769, 0x8825
_DATETIME_ORIGINAL, _SUBSEC_ORIGINAL, _OFFSET_ORIGINAL, _DATETIME = 0x9003, 0x9291, 0x9011, 0x0132
_FOCAL, _FOCAL_35 = 0x920A, 0xA405


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="degrees, degrees, metres: the local ENU frame's origin (default: the first photo's "
                        "take-off point); give the same one to flights that must share a frame")
    add_camera_argument(p, presets=False)
    p.add_argument("--sensor-width", type=float, default=None, metavar="MM",
                   help="sensor width for bodies missing from the built-in table")
    p.add_argument("--max-width", type=int, default=None, metavar="PX",
                   help="downscale wider photos to this width (intrinsics scaled alike)")
    p.add_argument("--assume-nadir", action="store_true",
                   help="photos without gimbal angles look straight down with the image top to the north")
    p.add_argument("--yaw", choices=("gimbal", "flight", "first"), default="gimbal",
                   help="camera heading: the gimbal's yaw tag (default), the airframe's, or the first photo's "
                        "gimbal yaw for all")
    p.add_argument("--check-motion", action="store_true",
                   help="compare consecutive photos' image motion with the GPS track (import.json, one line)")


@dataclass(frozen=True)
class Photo:
    path: Path
    width: int
    height: int
    time: float                 # s, capture time (EXIF local time read as UTC)
    subsecond: bool             # whether the EXIF time has sub-second digits
    lat: float
    lon: float
    alt: float
    relative_alt: float | None
    angles: dict                # DJI XMP angles, degrees
    model: str
    focal_mm: float | None
    focal_35mm: float | None


def _exif(path: Path, data: bytes):
    """Pillow's EXIF of ``data``; an EXIF segment that does not parse is refused, not skipped."""
    from PIL import Image, UnidentifiedImageError
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            im = Image.open(io.BytesIO(data), formats=["JPEG"])
            exif = im.getexif()
            exif_ifd, gps = dict(exif.get_ifd(_EXIF_IFD)), dict(exif.get_ifd(_GPS_IFD))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, struct.error, EOFError) as exc:
        raise DatasetError(path, f"corrupt EXIF or JPEG header: {' '.join(str(exc).split())[:120]}") from None
    has_segment = b"\xff\xe1" in data[:4096] and b"Exif\x00\x00" in data[:65536]
    corrupt = [w for w in caught if "exif" in str(w.message).lower()]
    if has_segment and (corrupt or not len(exif)):
        why = " ".join(str(corrupt[0].message).split())[:120] if corrupt else "no readable tags"
        raise DatasetError(path, f"corrupt EXIF: {why}")
    return exif, exif_ifd, gps, im.info.get("xmp", b"")


def _rational(value) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return x if math.isfinite(x) else None


def _degrees(path: Path, value, ref, positive: str, name: str, limit: float) -> float:
    parts = value if isinstance(value, tuple) else None
    numbers = [_rational(v) for v in parts] if parts is not None and len(parts) == 3 else None
    if numbers is None or any(v is None for v in numbers):
        raise DatasetError(path, f"EXIF GPS {name} is not three finite numbers (degrees, minutes, seconds): {value!r:.60}")
    deg = numbers[0] + numbers[1] / 60 + numbers[2] / 3600
    ref = ref.decode("ascii", "replace") if isinstance(ref, bytes) else str(ref or positive)
    ref = ref.strip("\0 ").upper()[:1]
    if ref not in ("N", "S", "E", "W"):
        raise DatasetError(path, f"EXIF GPS {name} reference {ref!r} is not N/S or E/W")
    deg = -deg if ref in ("S", "W") else deg
    if not abs(deg) <= limit:
        raise DatasetError(path, f"EXIF GPS {name} {deg:g} is beyond +-{limit:g} degrees")
    return deg


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value or "").strip("\0 ").strip()


def _capture_time(path: Path, exif, exif_ifd) -> tuple[float, bool]:
    raw = _text(exif_ifd.get(_DATETIME_ORIGINAL) or exif.get(_DATETIME))
    found = _EXIF_TIME.fullmatch(raw)
    if not found:
        raise DatasetError(path, f"no usable EXIF capture time (DateTimeOriginal {raw[:40]!r})")
    try:
        when = dt.datetime(*map(int, found.groups()), tzinfo=dt.timezone.utc)
    except ValueError:
        raise DatasetError(path, f"EXIF capture time {raw!r} is not a valid date") from None
    offset = _text(exif_ifd.get(_OFFSET_ORIGINAL))
    zone = re.fullmatch(r"([+-])(\d{2}):(\d{2})", offset)
    seconds = when.timestamp()
    if zone:
        sign = 1 if zone[1] == "+" else -1
        seconds -= sign * (int(zone[2]) * 3600 + int(zone[3]) * 60)
    sub = _text(exif_ifd.get(_SUBSEC_ORIGINAL))
    if sub.isdigit():
        return seconds + int(sub) / 10 ** len(sub), True
    return seconds, False


def _dji_angles(path: Path, xmp: bytes) -> dict:
    out = {}
    for m in _DJI.finditer(xmp[:XMP_LIMIT]):
        key = (m[1] or m[3]).decode("ascii", "replace")
        text = (m[2] if m[1] else m[4]).decode("ascii", "replace").strip()
        try:
            v = float(text)
        except ValueError:
            continue
        if key.endswith("Degree") or key.endswith("Altitude"):
            if not (math.isfinite(v) and abs(v) <= (360 if key.endswith("Degree") else 1e5)):
                raise DatasetError(path, f"DJI XMP {key} = {text!r} is out of range")
            out[key] = v
    return out


def read_photo(path: Path) -> Photo:
    """One photo's pixels (as bytes) and metadata; refuses what cannot give a pose."""
    def error(message: str) -> DatasetError:
        return DatasetError(path, message)
    data = read_bytes(path, MAX_IMAGE_BYTES, error)
    w, h, kind = _image_header(path, data)
    if not kind.startswith("jpeg"):
        raise DatasetError(path, "not a JPEG: geotagged photos carry EXIF in a JPEG")
    exif, exif_ifd, gps, xmp = _exif(path, data)
    if not gps or 2 not in gps or 4 not in gps:
        raise DatasetError(path, "GPS missing: no EXIF GPS latitude and longitude")
    lat = _degrees(path, gps.get(2), gps.get(1), "N", "latitude", 90)
    lon = _degrees(path, gps.get(4), gps.get(3), "E", "longitude", 180)
    alt = _rational(gps.get(6)) if 6 in gps else None
    if alt is not None and _text(gps.get(5)) in ("\x01", "1"):
        alt = -alt
    angles = _dji_angles(path, xmp if isinstance(xmp, bytes) else str(xmp).encode())
    if alt is None:
        alt = angles.get("AbsoluteAltitude")
    if alt is None or not abs(alt) <= 1e5:
        raise DatasetError(path, f"GPS missing: no usable EXIF GPS altitude ({alt!r})")
    t, subsecond = _capture_time(path, exif, exif_ifd)
    return Photo(path, w, h, t, subsecond, lat, lon, float(alt), angles.get("RelativeAltitude"), angles,
                 _text(exif.get(_MODEL)), _rational(exif_ifd.get(_FOCAL)), _rational(exif_ifd.get(_FOCAL_35)))


def gimbal_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_enu_cam of an OpenCV camera from DJI gimbal angles (see the module docstring)."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    return R_ENU_NED @ rz @ ry @ rx @ R_BODY_CAM


def _camera(photo: Photo, args: argparse.Namespace) -> Camera:
    w, h = photo.width, photo.height
    if args.camera:
        return camera_from_option(args.camera, w, h, photo.path)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    sensor = args.sensor_width or SENSOR_WIDTH_MM.get(photo.model.upper())
    if photo.focal_mm and photo.focal_mm > 0 and sensor:
        fx = photo.focal_mm / sensor * w
    elif photo.focal_35mm and photo.focal_35mm > 0:
        fx = photo.focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(w, h)
    else:
        model = shown_path(photo.model)[:40] or "no Model tag"
        raise DatasetError(photo.path, f"unknown camera ({model}): no EXIF FocalLength with a known sensor width, "
                                       "no FocalLengthIn35mmFilm; pass --camera camera.json or --sensor-width MM")
    if not 0.05 * w <= fx <= 100 * w:
        raise DatasetError(photo.path, f"EXIF focal length gives fx = {fx:g} px for {w} px wide photos: implausible")
    return Camera(w, h, fx, fx, cx, cy)


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise DatasetError(Path("--origin"), f"expected LAT,LON,ALT, got {text!r}") from None
    if not (abs(lat) <= 90 and abs(lon) <= 180 and abs(alt) <= 1e5):
        raise DatasetError(Path("--origin"), f"{text!r} is not a latitude, longitude and altitude")
    return lat, lon, alt


def _list_photos(folder: Path) -> list[Path]:
    state = _state(folder)
    if state != "dir":
        raise DatasetError(folder, _FOLDER_PROBLEM[state])
    files = []
    for name in sorted(os.listdir(folder)):
        p = folder / name
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        state = _state(p)
        if state != "file":
            raise DatasetError(p, _FILE_PROBLEM[state])
        files.append(p)
    if not files:
        raise DatasetError(folder, "no JPEG photos")
    return files


def capture_order(photos: list[Photo]) -> tuple[list[Photo], np.ndarray]:
    """Photos by capture time, file name breaking ties; photos of one EXIF second (1-s
    resolution) are spread evenly across it in file-name order, so times increase strictly."""
    order = sorted(photos, key=lambda p: (p.time, os.fsencode(p.path.name)))
    times = np.array([p.time for p in order])
    for start in range(len(order)):
        if start and times[start] == times[start - 1]:
            continue
        same = [k for k in range(start, len(order)) if times[k] == times[start]]
        if len(same) > 1:
            times[same] = times[start] + np.arange(len(same)) / len(same)
    if np.any(np.diff(times) <= 0):  # sub-second stamps that collide with spread ones
        raise DatasetError(order[int(np.argmax(np.diff(times) <= 0)) + 1].path,
                           "capture time not after the previous photo's")
    return order, times


def run(args: argparse.Namespace) -> ImportReport:
    import pymap3d
    start = time.perf_counter()
    source = Path(args.source)
    files = _list_photos(source)
    if args.max_width is not None and args.max_width < 16:
        raise DatasetError(Path("--max-width"), f"must be at least 16 px, got {args.max_width}")
    photos = [read_photo(p) for p in files]
    report = ImportReport("images", str(source), frames_total=len(photos))
    order, times = capture_order(photos)
    first = order[0]
    if args.origin:
        origin = _origin(args.origin)
    else:
        ground = first.alt - first.relative_alt if first.relative_alt is not None else first.alt
        origin = (first.lat, first.lon, ground)
    lat = np.array([p.lat for p in order])
    lon = np.array([p.lon for p in order])
    alt = np.array([p.alt for p in order])
    east, north, up = pymap3d.geodetic2enu(lat, lon, alt, *origin)
    enu = np.stack([east, north, up], 1)
    report.notes.update(origin_lat_lon_alt=list(origin), enu_frame="east-north-up metres about the origin",
                        time_resolution="sub-second" if all(p.subsecond for p in order) else "1 s (spread by name)")
    camera = _camera(first, args)
    for p in order[1:]:
        if (p.width, p.height) != (first.width, first.height):
            raise DatasetError(p.path, f"photo is {p.width}x{p.height}, {shown_path(first.path.name)} is "
                                       f"{first.width}x{first.height}")
    scale = min(1.0, args.max_width / first.width) if args.max_width else 1.0
    out_w, out_h = round(first.width * scale), round(first.height * scale)
    if scale < 1:
        camera = scaled_camera(camera, out_w, out_h)
    report.notes["camera"] = {"model": first.model, "focal_mm": first.focal_mm, "focal_35mm": first.focal_35mm,
                              "fx_px": camera.fx, "scale": scale}
    first_yaw = first.angles.get("GimbalYawDegree", first.angles.get("FlightYawDegree", 0.0))
    report.notes["yaw"] = args.yaw
    with open_output(args.out, args.overwrite) as writer:
        for p, t, position in zip(order, times, enu):
            a = p.angles
            if "GimbalPitchDegree" in a:
                yaw = {"gimbal": a.get("GimbalYawDegree", a.get("FlightYawDegree")), "first": first_yaw,
                       "flight": a.get("FlightYawDegree")}[args.yaw]
                if yaw is None:
                    raise DatasetError(p.path, f"no pose: no {'FlightYawDegree' if args.yaw == 'flight' else 'yaw'} "
                                               "in the DJI XMP")
                rot = gimbal_rotation(yaw, a["GimbalPitchDegree"], a.get("GimbalRollDegree", 0.0))
            elif args.assume_nadir:
                rot = gimbal_rotation(0.0, -90.0, 0.0)
            else:
                raise DatasetError(p.path, "no pose: no DJI gimbal angles in the XMP (GimbalPitchDegree ...); "
                                           "pass --assume-nadir for photos that look straight down")
            data = read_bytes(p.path, MAX_IMAGE_BYTES, lambda m, p=p: DatasetError(p.path, m))
            pixels = data if scale == 1 else _downscaled(p.path, data, out_w, out_h)
            writer.add(t, make_pose(rot, position), pixels, p.path, jpeg_quality=95)
        report.notes["source_files"] = [shown_path(p.path.name) for p in order]
        header = f"vista import images {shown_path(source)}: EXIF capture time, GPS in local ENU metres, {args.yaw} yaw"
        writer.finish(camera, report, header)
        if args.check_motion:
            pairs = motion_agreement(load_sequence(writer.root))
            bad = [p for p in pairs if p["angle_deg"] is not None and p["angle_deg"] > MOTION_TOLERANCE_DEG]
            measured = [p for p in pairs if p["angle_deg"] is not None]
            report.notes["motion_check"] = {"pairs": pairs, "measured": len(measured), "disagreeing": len(bad),
                                            "tolerance_deg": MOTION_TOLERANCE_DEG}
            report.notes["motion_summary"] = (
                f"image motion against the GPS track: {len(measured) - len(bad)} of {len(measured)} measured pairs "
                f"within {MOTION_TOLERANCE_DEG:g} deg" + (f"; disagreeing pairs (frame indices) "
                f"{[p['pair'] for p in bad][:8]}: yaw tags may be off, try --yaw first" if bad else ""))
            writer.finish(camera, report, header)
    return timed(report, start)


MOTION_TOLERANCE_DEG = 45.0
MOTION_MIN_INLIERS = 30


def motion_agreement(seq, max_width: int = 1000) -> list[dict]:
    """Per consecutive pair: the angle between the observed image motion of the first image's
    centre (SIFT, ratio test, RANSAC homography) and the motion the poses predict for the ground plane
    z = 0; None where fewer than MOTION_MIN_INLIERS features agree."""
    import cv2
    K = seq.camera.K
    scale = min(1.0, max_width / seq.camera.width)
    sift = cv2.SIFT_create(3000)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    centre = np.array([seq.camera.cx, seq.camera.cy, 1.0])
    out, previous = [], None
    for i in range(len(seq)):
        grey = cv2.cvtColor(seq.image(i), cv2.COLOR_RGB2GRAY)
        if scale < 1:
            grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        features = sift.detectAndCompute(grey, None)
        if previous is not None:
            entry = {"pair": [i - 1, i], "inliers": 0, "observed_px": None, "predicted_px": None, "angle_deg": None}
            (k0, d0), (k1, d1) = previous, features
            pairs = matcher.knnMatch(d0, d1, k=2) if d0 is not None and d1 is not None and len(d1) > 1 else []
            matches = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
            T0, T1 = seq.poses[i - 1], seq.poses[i]
            ray = T0[:3, :3] @ np.linalg.solve(K, centre)
            if len(matches) >= MOTION_MIN_INLIERS and ray[2] < 0 < T0[2, 3]:
                p0 = np.float32([k0[m.queryIdx].pt for m in matches]) / scale
                p1 = np.float32([k1[m.trainIdx].pt for m in matches]) / scale
                H, inliers = cv2.findHomography(p0, p1, cv2.RANSAC, 5.0 / scale)
                if H is not None and int(inliers.sum()) >= MOTION_MIN_INLIERS:
                    seen = H @ centre
                    observed = seen[:2] / seen[2] - centre[:2]
                    ground = T0[:3, 3] + ray * (-T0[2, 3] / ray[2])
                    x1 = K @ (T1[:3, :3].T @ (ground - T1[:3, 3]))
                    predicted = x1[:2] / x1[2] - centre[:2]
                    cos = observed @ predicted / max(np.linalg.norm(observed) * np.linalg.norm(predicted), 1e-9)
                    entry.update(inliers=int(inliers.sum()), observed_px=observed.round(1).tolist(),
                                 predicted_px=predicted.round(1).tolist(),
                                 angle_deg=round(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), 2))
            out.append(entry)
        previous = features
    return out


def _downscaled(path: Path, data: bytes, width: int, height: int) -> np.ndarray:
    import cv2
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise DatasetError(path, "cannot decode the JPEG")
    return cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)[:, :, ::-1]
