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
photo's gimbal yaw for every photo (flights that keep one heading, whatever their tags say),
``--yaw auto`` the gimbal yaw, turned by half a turn for every run of photos (a flight leg:
yaw tags within 30 degrees of the previous photo's) whose pairs move, by their median, more
than 135 degrees against the GPS track in the motion check below.

``--check-motion`` compares, for each consecutive pair, the image motion (SIFT features and a
RANSAC homography) with the motion the poses predict for the ground (z = 0) under the first
image's centre, and reports the angle between them in import.json: a leg whose yaw tags are
half a turn off shows up as pairs near 180 degrees. On the Brighton flight the middle leg's
gimbal and flight yaw tags say -132 degrees while its photos are not turned against the
other legs' (about 45 degrees): imported with ``--yaw auto`` (which turns that leg) or
``--yaw first`` every pair agrees.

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
                                              positive_option,
                                              scaled_camera, timed)
from vista_core.data.sequence import (MAX_IMAGE_BYTES, Camera, DatasetError, image_header, list_images,
                                      load_sequence, shown_path)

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
                        "take-off point); give the same one to flights that must share a frame (a southern latitude: "
                        "--origin=-33.9,151.2,20)")
    add_camera_argument(p, presets=False)
    p.add_argument("--sensor-width", type=float, default=None, metavar="MM",
                   help="sensor width for bodies missing from the built-in table")
    p.add_argument("--max-width", type=int, default=None, metavar="PX",
                   help="downscale wider photos to this width (intrinsics scaled alike)")
    p.add_argument("--assume-nadir", action="store_true",
                   help="photos without gimbal angles look straight down with the image top to the north")
    p.add_argument("--yaw", choices=("gimbal", "auto", "flight", "first"), default="gimbal",
                   help="camera heading: the gimbal's yaw tag (default); auto: the gimbal's, turned half a turn "
                        "for flight legs whose image motion runs against the GPS track; the airframe's; or the "
                        "first photo's gimbal yaw for all")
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
    w, h, kind = image_header(path, data)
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
    """The folder's PNG and JPEG files by name (the loader's listing: other entries with an image
    suffix, FIFOs and broken links, are refused)."""
    files = list_images(folder)
    if not files:
        raise DatasetError(folder, "no JPEG photos")
    return files


def capture_order(photos: list[Photo]) -> tuple[list[Photo], np.ndarray]:
    """Photos by capture time, file name breaking ties; photos of one EXIF second (1-s
    resolution) are spread evenly across it in file-name order, so times increase strictly."""
    order = sorted(photos, key=lambda p: (p.time, os.fsencode(p.path.name)))
    stamps = np.array([p.time for p in order])
    _, first, counts = np.unique(stamps, return_index=True, return_counts=True)  # groups are contiguous
    rank = np.arange(len(order)) - np.repeat(first, counts)
    times = stamps + rank / np.repeat(counts, counts)
    if np.any(np.diff(times) <= 0):  # sub-second stamps that collide with spread ones
        raise DatasetError(order[int(np.argmax(np.diff(times) <= 0)) + 1].path,
                           "capture time not after the previous photo's")
    return order, times


def run(args: argparse.Namespace) -> ImportReport:
    import pymap3d
    start = time.perf_counter()
    source = Path(args.source)
    files = _list_photos(source)
    if args.sensor_width is not None:
        positive_option("--sensor-width", args.sensor_width, "mm")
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
    angles = [_camera_angles(p, args.yaw, first_yaw, args.assume_nadir) for p in order]
    with open_output(args.out, args.overwrite) as writer:
        for p, t, position, (yaw, pitch, roll) in zip(order, times, enu, angles):
            data = read_bytes(p.path, MAX_IMAGE_BYTES, lambda m, p=p: DatasetError(p.path, m))
            pixels = data if scale == 1 else _downscaled(p.path, data, out_w, out_h)
            writer.add(t, make_pose(gimbal_rotation(yaw, pitch, roll), position), pixels, p.path, encode_as=".jpg")
        report.notes["source_files"] = [shown_path(p.path.name) for p in order]
        header = f"vista import images {shown_path(source)}: EXIF capture time, GPS in local ENU metres, {args.yaw} yaw"
        writer.finish(camera, report, header)
        if args.check_motion or args.yaw == "auto":
            observed = observed_motion(load_sequence(writer.root))
            pairs = motion_agreement(observed, np.array(writer.poses), camera)
            if args.yaw == "auto":
                flipped = flipped_runs([a[0] for a in angles], pairs)
                for i in flipped:
                    yaw, pitch, roll = angles[i]
                    angles[i] = (yaw + 180.0, pitch, roll)
                    writer.poses[i] = make_pose(gimbal_rotation(*angles[i]), writer.poses[i][:3, 3])
                report.notes["yaw_turned_half"] = flipped
                pairs = motion_agreement(observed, np.array(writer.poses), camera)
            _record_motion(report, pairs)
            writer.finish(camera, report, header)
    return timed(report, start)


MOTION_TOLERANCE_DEG = 45.0
MOTION_MIN_INLIERS = 30
RUN_YAW_STEP_DEG = 30.0      # a new run (flight leg) starts where the yaw tag turns by more than this
FLIPPED_RUN_DEG = 135.0      # a run whose pairs move against the track by more than this is half a turn off


def _camera_angles(photo: Photo, mode: str, first_yaw: float, assume_nadir: bool) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees for ``gimbal_rotation``."""
    a = photo.angles
    if "GimbalPitchDegree" not in a:
        if assume_nadir:
            return 0.0, -90.0, 0.0
        raise DatasetError(photo.path, "no pose: no DJI gimbal angles in the XMP (GimbalPitchDegree ...); "
                                       "pass --assume-nadir for photos that look straight down")
    gimbal = a.get("GimbalYawDegree", a.get("FlightYawDegree"))
    yaw = {"gimbal": gimbal, "auto": gimbal, "first": first_yaw, "flight": a.get("FlightYawDegree")}[mode]
    if yaw is None:
        raise DatasetError(photo.path, f"no pose: no {'FlightYawDegree' if mode == 'flight' else 'yaw'} in the DJI XMP")
    return yaw, a["GimbalPitchDegree"], a.get("GimbalRollDegree", 0.0)


def flipped_runs(yaws: list[float], pairs: list[dict]) -> list[int]:
    """Photos of runs (consecutive photos whose yaw tags stay within RUN_YAW_STEP_DEG) whose
    measured pairs move, by their median, more than FLIPPED_RUN_DEG against the GPS track."""
    step = np.abs((np.diff(yaws) + 180.0) % 360.0 - 180.0)
    run_id = np.r_[0, np.cumsum(step > RUN_YAW_STEP_DEG)]
    flipped = []
    for r in np.unique(run_id):
        members = np.flatnonzero(run_id == r)
        inside = [p["angle_deg"] for p in pairs if p["angle_deg"] is not None
                  and run_id[p["pair"][0]] == r and run_id[p["pair"][1]] == r]
        if inside and float(np.median(inside)) > FLIPPED_RUN_DEG:
            flipped.extend(int(i) for i in members)
    return flipped


def _record_motion(report: ImportReport, pairs: list[dict]) -> None:
    bad = [p for p in pairs if p["angle_deg"] is not None and p["angle_deg"] > MOTION_TOLERANCE_DEG]
    measured = [p for p in pairs if p["angle_deg"] is not None]
    report.notes["motion_check"] = {"pairs": pairs, "measured": len(measured), "disagreeing": len(bad),
                                    "tolerance_deg": MOTION_TOLERANCE_DEG}
    turned = report.notes.get("yaw_turned_half")
    report.notes["motion_summary"] = (
        f"image motion against the GPS track: {len(measured) - len(bad)} of {len(measured)} measured pairs "
        f"within {MOTION_TOLERANCE_DEG:g} deg"
        + (f"; yaw turned half a turn for photos {turned}" if turned else "")
        + (f"; disagreeing pairs (frame indices) {[p['pair'] for p in bad][:8]}: yaw tags may be off, "
           "try --yaw auto or --yaw first" if bad else ""))


def observed_motion(seq, max_width: int = 1000) -> list[tuple[int, np.ndarray | None]]:
    """Per consecutive pair (i-1, i): (inliers, where the centre of image i-1 appears in image i
    minus the centre, px), from SIFT features (ratio test) and a RANSAC homography; the shift is
    None where fewer than MOTION_MIN_INLIERS features agree."""
    import cv2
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
            (k0, d0), (k1, d1) = previous, features
            knn = matcher.knnMatch(d0, d1, k=2) if d0 is not None and d1 is not None and len(d1) > 1 else []
            matches = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
            entry: tuple[int, np.ndarray | None] = (0, None)
            if len(matches) >= MOTION_MIN_INLIERS:
                p0 = np.float32([k0[m.queryIdx].pt for m in matches]) / scale
                p1 = np.float32([k1[m.trainIdx].pt for m in matches]) / scale
                H, inliers = cv2.findHomography(p0, p1, cv2.RANSAC, 5.0 / scale)
                if H is not None and int(inliers.sum()) >= MOTION_MIN_INLIERS:
                    seen = H @ centre
                    entry = (int(inliers.sum()), seen[:2] / seen[2] - centre[:2])
            out.append(entry)
        previous = features
    return out


def motion_agreement(observed: list[tuple[int, np.ndarray | None]], poses: np.ndarray, camera: Camera) -> list[dict]:
    """Per consecutive pair: the angle between the observed image motion of the first image's
    centre and the motion the poses predict for the ground plane z = 0 under it (None where
    the motion was not measured or the centre's ray does not reach the ground)."""
    K = camera.K
    centre = np.array([camera.cx, camera.cy, 1.0])
    out = []
    for i, (inliers, seen) in enumerate(observed, start=1):
        entry = {"pair": [i - 1, i], "inliers": inliers, "observed_px": None, "predicted_px": None, "angle_deg": None}
        T0, T1 = poses[i - 1], poses[i]
        ray = T0[:3, :3] @ np.linalg.solve(K, centre)
        if seen is not None and ray[2] < 0 < T0[2, 3]:
            ground = T0[:3, 3] + ray * (-T0[2, 3] / ray[2])
            x1 = K @ (T1[:3, :3].T @ (ground - T1[:3, 3]))
            predicted = x1[:2] / x1[2] - centre[:2]
            cos = seen @ predicted / max(np.linalg.norm(seen) * np.linalg.norm(predicted), 1e-9)
            entry.update(observed_px=seen.round(1).tolist(), predicted_px=predicted.round(1).tolist(),
                         angle_deg=round(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), 2))
        out.append(entry)
    return out


def _downscaled(path: Path, data: bytes, width: int, height: int) -> np.ndarray:
    """The photo resized to ``width`` x ``height`` (RGB): decoded at 1/2, 1/4 or 1/8 size by
    libjpeg where that stays at least as large, then resized by pixel-area averaging."""
    import cv2
    w, _, _ = image_header(path, data)
    reduced = {8: cv2.IMREAD_REDUCED_COLOR_8, 4: cv2.IMREAD_REDUCED_COLOR_4, 2: cv2.IMREAD_REDUCED_COLOR_2}
    flag = next((f for k, f in reduced.items() if w // k >= width), cv2.IMREAD_COLOR)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise DatasetError(path, "cannot decode the JPEG")
    return cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)[:, :, ::-1]
