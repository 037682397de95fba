"""`vista import`: each format from small fixtures the tests write, checked by `vista check`;
bad input refused in one line naming the file, exit 2, nothing written."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import SHARED
from vista_core.cli import main
from vista_core.data.geometry import make_pose, matrix_to_quat, quat_to_matrix
from vista_core.data.sequence import check_sequence, load_sequence

W, H = 64, 48
CAMERA_JSON = {"model": "pinhole", "width": W, "height": H, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def refused(capsys, argv: list, names: str, out: Path | None = None) -> str:
    """Run ``vista ...argv``; assert exit 2, one stderr line naming ``names``, nothing at ``out``."""
    code, _, err = run(capsys, *argv)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert names in lines[0], lines[0]
    if out is not None:
        assert not out.exists()
    return lines[0]


def checked(capsys, seq: Path):
    code, out, err = run(capsys, "check", seq, "--quiet")
    assert code == 0 and out.strip().endswith("ok"), err
    return load_sequence(seq)


def image(rng: np.random.Generator, w: int = W, h: int = H) -> np.ndarray:
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


# ----------------------------------------------------------------------------- TUM

def trajectory(t: np.ndarray) -> np.ndarray:
    """A smooth camera-to-world motion: a turn about z and a slide along x."""
    yaw = 0.5 * (t - t[0])
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros((len(t), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1
    return make_pose(r, np.stack([t - t[0], np.zeros_like(t), np.ones_like(t)], 1))


def tum_lines(t: np.ndarray, poses: np.ndarray) -> str:
    q = matrix_to_quat(poses[:, :3, :3])
    return "".join(f"{a:.4f} {p[0, 3]:.6f} {p[1, 3]:.6f} {p[2, 3]:.6f} {b[0]:.8f} {b[1]:.8f} {b[2]:.8f} {b[3]:.8f}\n"
                   for a, p, b in zip(t, poses, q))


def make_tum(root: Path, frames: int = 6, names: list[str] | None = None, tilt_deg: float = 0.0) -> Path:
    """A TUM RGB-D folder: 30 Hz images from t=10.0, 100 Hz trajectory from 9.9 to 10.4 s with a gap
    of 0.3 s, depth, and accelerometer readings of a world tilted by ``tilt_deg`` about x."""
    rng = np.random.default_rng(3)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    stamps = 10.0 + np.arange(frames) / 30
    names = names or [f"{t:.6f}.png" for t in stamps]
    rgb = ["# color images", "# timestamp filename"]
    depth = ["# depth maps", "# timestamp filename"]
    for t, name in zip(stamps, names):
        assert cv2.imwrite(str(root / "rgb" / "tmp.png"), image(rng))
        os.replace(root / "rgb" / "tmp.png", root / "rgb" / name)
        rgb.append(f"{t:.6f} rgb/{name}")
        d = np.full((H, W), 5000, np.uint16)  # 1 m
        d[0, 0] = 0
        assert cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), d)
        depth.append(f"{t + 0.001:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    t = np.round(np.r_[np.arange(9.9, 10.1, 0.01), np.arange(10.4, 10.6, 0.01)], 4)
    poses = trajectory(t)
    a = np.radians(tilt_deg)
    tilt = make_pose(np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]), np.zeros(3))
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + tum_lines(t, tilt @ poses))
    # specific force = up (world z) in the camera frame, expressed in the Kinect accelerometer's axes
    ta = np.arange(9.9, 10.1, 0.005)
    up_cam = np.einsum("nji,j->ni", trajectory(ta)[:, :3, :3], [0, 0, 9.81])
    acc = up_cam * [-1, -1, 1]
    (root / "accelerometer.txt").write_text("# accelerometer data\n# timestamp ax ay az\n" + "".join(
        f"{x:.6f} {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n" for x, v in zip(ta, acc)))
    (root / "camera.json").write_text(json.dumps(CAMERA_JSON))
    return root


def test_tum_import_interpolates_drops_and_keeps_depth(tmp_path, capsys):
    src = make_tum(tmp_path / "tum", frames=6)  # images at 10.000 .. 10.167 s; the trajectory pauses 10.09-10.4
    out = tmp_path / "seq"
    code, text, err = run(capsys, "import", "tum", src, "--out", out, "--camera", src / "camera.json")
    assert code == 0, err
    assert "3 of 6 frames kept" in text and "in_trajectory_gap 3" in text
    seq = checked(capsys, out)
    assert len(seq) == 3
    np.testing.assert_allclose(seq.timestamps, 10.0 + np.arange(3) / 30, atol=1e-6)  # the source timestamps
    truth = trajectory(np.r_[9.9, seq.timestamps])[1:]
    np.testing.assert_allclose(seq.poses[:, :3, 3], truth[:, :3, 3], atol=1e-5)
    np.testing.assert_allclose(seq.poses[:, :3, :3], truth[:, :3, :3], atol=1e-5)
    assert seq.depth_paths is not None and seq.camera.depth_scale == 5000
    d = seq.depth(1)
    assert np.isnan(d[0, 0]) and np.allclose(d[1:, 1:], 1.0)
    assert seq.imported["frames_dropped"] == 3
    assert seq.groundtruth_poses is not None


def test_tum_gravity_from_accelerometer(tmp_path, capsys):
    src = make_tum(tmp_path / "tum", frames=3, tilt_deg=7.0)
    out = tmp_path / "seq"
    code, _, err = run(capsys, "import", "tum", src, "--out", out, "--camera", src / "camera.json",
                       "--gravity", "accelerometer", "--depth", "none")
    assert code == 0, err
    seq = checked(capsys, out)
    assert seq.depth_paths is None
    assert abs(seq.imported["gravity_tilt_deg"] - 7.0) < 0.05
    # the aligned frame is the untilted world: poses equal the original trajectory
    np.testing.assert_allclose(seq.poses[:, :3, :3], trajectory(np.r_[9.9, seq.timestamps])[1:, :3, :3], atol=1e-4)


def test_tum_odd_file_names(tmp_path, capsys):
    odd = ["a b.png", "ünï cödé.png", "-dash.png"]
    src = make_tum(tmp_path / "tum", frames=3, names=odd)
    code, _, err = run(capsys, "import", "tum", src, "--out", tmp_path / "seq", "--camera", src / "camera.json")
    assert code == 0, err
    checked(capsys, tmp_path / "seq")


def _edit(path: Path, line: int, new: str) -> None:
    lines = path.read_text().split("\n")
    lines[line - 1] = new
    path.write_text("\n".join(lines))


TUM_FAILURES = {
    # kind: (how the folder is broken, text the message must hold)
    "missing rgb.txt": (lambda s: (s / "rgb.txt").unlink(), "rgb.txt: file is missing"),
    "unparsable timestamp": (lambda s: _edit(s / "rgb.txt", 4, "10.03x rgb/x.png"), "rgb.txt:4: non-numeric"),
    "NaN timestamp": (lambda s: _edit(s / "rgb.txt", 4, "nan rgb/x.png"), "rgb.txt:4: non-numeric"),
    "overflowing timestamp": (lambda s: _edit(s / "rgb.txt", 4, "1e999 rgb/x.png"), "rgb.txt:4: non-finite"),
    "duplicate timestamp": (lambda s: _edit(s / "rgb.txt", 4, "10.000000 rgb/10.000000.png"), "rgb.txt:4: duplicate"),
    "timestamp without a file": (lambda s: _edit(s / "rgb.txt", 4, "10.5"), "rgb.txt:4: expected 2 columns"),
    "listed image missing": (lambda s: (s / "rgb" / "10.000000.png").unlink(), "10.000000.png: file is missing (listed in rgb.txt line 3)"),
    "image not an image": (lambda s: (s / "rgb" / "10.000000.png").write_text("hello"), "10.000000.png: not a PNG or JPEG"),
    "NaN in the trajectory": (lambda s: _edit(s / "groundtruth.txt", 3, "9.91 nan 0 0 0 0 0 1"), "groundtruth.txt:3: non-finite"),
    "duplicate trajectory timestamp": (lambda s: _edit(s / "groundtruth.txt", 3, "9.9000 0 0 1 0 0 0 1"), "groundtruth.txt:3: duplicate"),
    "images with no pose": (lambda s: (s / "groundtruth.txt").write_text("50.0 0 0 0 0 0 0 1\n51.0 0 0 0 0 0 0 1\n"),
                            "no image has a pose"),
    "FIFO as rgb.txt": (lambda s: ((s / "rgb.txt").unlink(), os.mkfifo(s / "rgb.txt")), "rgb.txt: not a regular file"),
    "FIFO as an image": (lambda s: ((s / "rgb" / "10.000000.png").unlink(), os.mkfifo(s / "rgb" / "10.000000.png")),
                         "10.000000.png: not a regular file"),
    "depth not 16-bit": (lambda s: cv2.imwrite(str(s / "depth" / "10.000000.png"), np.zeros((H, W), np.uint8)),
                         "10.000000.png: depth image must be a single-channel 16-bit PNG"),
}


@pytest.mark.parametrize("kind", TUM_FAILURES)
def test_tum_refusals(kind, tmp_path, capsys):
    src = make_tum(tmp_path / "tum", frames=3)
    breaker, message = TUM_FAILURES[kind]
    breaker(src)
    out = tmp_path / "seq"
    refused(capsys, ["import", "tum", src, "--out", out, "--camera", src / "camera.json"], message, out)


def test_tum_unknown_camera(tmp_path, capsys):
    src = make_tum(tmp_path / "tum", frames=3)
    out = tmp_path / "seq"
    refused(capsys, ["import", "tum", src, "--out", out], "rgb.txt: unknown camera", out)
    # a preset of another image size is refused too, naming the preset and an image
    refused(capsys, ["import", "tum", src, "--out", out, "--camera", "fr2"], "--camera fr2: camera is 640x480", out)
    refused(capsys, ["import", "tum", src, "--out", out, "--camera", tmp_path / "nope.json"], "nope.json: file is missing", out)


def test_tum_existing_output_kept(tmp_path, capsys):
    src = make_tum(tmp_path / "tum", frames=3)
    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep").write_text("x")
    refused(capsys, ["import", "tum", src, "--out", out, "--camera", src / "camera.json"], "already exists")
    assert (out / "keep").exists()


@pytest.mark.skipif(not (SHARED / "data" / "tum-fr1-rpy-part").is_dir(), reason="shared TUM part not present")
def test_tum_shared_part(tmp_path, capsys):
    out = tmp_path / "tum"
    code, text, err = run(capsys, "import", "tum", SHARED / "data" / "tum-fr1-rpy-part", "--out", out,
                          "--gravity", "accelerometer")
    assert code == 0, err
    seq = load_sequence(out)
    assert len(seq) == 240 and seq.depth_paths is not None and seq.camera.fx == 517.3
    assert seq.imported["gravity_tilt_deg"] < 6  # the README: mocap z within about 3 degrees of up
    check_sequence(seq)


# ----------------------------------------------------------------------------- photos with EXIF GPS and DJI XMP

BASE = (46.84, -91.99, 200.0)  # lat, lon, take-off altitude
PW, PH, PF, ALTITUDE = 160, 120, 100.0, 20.0  # photo size, focal length px, flight height m
GROUND_PX_PER_M = 10.0


def ground_texture(size_m: float = 80.0) -> np.ndarray:
    rng = np.random.default_rng(11)
    n = int(size_m * GROUND_PX_PER_M)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (n, n, 3)).astype(np.uint8), (0, 0), 2.0)
    return cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)


def nadir_view(tex: np.ndarray, east: float, north: float, yaw_deg: float) -> np.ndarray:
    """What a camera at (east, north, ALTITUDE) looking straight down sees, its image top towards
    ``yaw_deg`` (clockwise from north): derived from the texture, not from the importer's rotation."""
    psi = np.radians(yaw_deg)
    forward, right = np.array([np.sin(psi), np.cos(psi)]), np.array([np.cos(psi), -np.sin(psi)])
    m_per_px = ALTITUDE / PF
    half = tex.shape[0] / 2
    # texture pixel (col, row) of ground (E, N): col = half + E * s, row = half - N * s
    def tex_px(e_n):
        return np.array([half + e_n[0] * GROUND_PX_PER_M, half - e_n[1] * GROUND_PX_PER_M])
    c = np.array([east, north])
    origin = tex_px(c + m_per_px * (-(PW - 1) / 2 * right + (PH - 1) / 2 * forward))
    du = tex_px(c + m_per_px * right) - tex_px(c)
    dv = tex_px(c - m_per_px * forward) - tex_px(c)
    A = np.array([[du[0], dv[0], origin[0]], [du[1], dv[1], origin[1]]])
    return cv2.warpAffine(tex, A, (PW, PH), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)


def photo_bytes(pixels: np.ndarray, *, gps: tuple | None, when: str | None = "2016:06:23 16:31:59",
                yaw: float | None = 0.0, pitch: float = -90.0, model: str = "TESTCAM", focal_mm: float | None = 4.0,
                focal_35: int | None = None, xmp_extra: str = "", exif_edit=None) -> bytes:
    from PIL import Image
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "DJI", model
    sub = exif.get_ifd(0x8769)
    if when is not None:
        sub[0x9003] = when
    if focal_mm is not None:
        sub[0x920A] = focal_mm
    if focal_35 is not None:
        sub[0xA405] = focal_35
    if gps is not None:
        lat, lon, alt = gps
        g = exif.get_ifd(0x8825)
        def dms(x):
            x = abs(x)
            d, m = int(x), int((x - int(x)) * 60)
            return (float(d), float(m), round((x - d - m / 60) * 3600, 6))
        g[1], g[2], g[3], g[4], g[6] = ("N" if lat >= 0 else "S"), dms(lat), ("E" if lon >= 0 else "W"), dms(lon), alt
    if exif_edit is not None:
        exif_edit(exif)
    angles = "" if yaw is None else (f' drone-dji:GimbalYawDegree="{yaw:+.2f}" drone-dji:GimbalPitchDegree="{pitch:+.2f}"'
                                     f' drone-dji:GimbalRollDegree="+0.00"')
    xmp = (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
           f'<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" drone-dji:RelativeAltitude="+{ALTITUDE:.2f}"'
           f'{angles}{xmp_extra}/></rdf:RDF></x:xmpmeta>').encode()
    import io
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG", quality=92, exif=exif, xmp=xmp)
    return buf.getvalue()


def make_photos(root: Path, legs=((0.0, 4), (180.0, 4)), spacing: float = 4.0, tagged_yaw=None, **kw) -> Path:
    """A survey: legs of (heading deg, photos), 4 m apart, each photo rendered from one ground texture;
    the XMP yaw tag is the heading unless ``tagged_yaw(leg, yaw)`` says otherwise. Names are shuffled
    against capture order, and two photos share each EXIF second."""
    import pymap3d
    root.mkdir(parents=True)
    tex = ground_texture()
    pos = np.array([-6.0, -6.0])
    k = 0
    for leg, (heading, count) in enumerate(legs):
        step = spacing * np.array([np.sin(np.radians(heading)), np.cos(np.radians(heading))])
        if leg:
            pos = pos + np.array([spacing * 1.5, 0.0])  # side step between legs
        for _ in range(count):
            lat, lon, alt = pymap3d.enu2geodetic(pos[0], pos[1], ALTITUDE, *BASE)
            yaw = heading if tagged_yaw is None else tagged_yaw(leg, heading)
            data = photo_bytes(nadir_view(tex, *pos, heading), gps=(lat, lon, alt), yaw=yaw,
                               when=f"2016:06:23 16:32:{k // 2:02d}", focal_mm=PF * 6.17 / PW, model="FC300S", **kw)
            (root / f"IMG_{(7 * k) % 11:02d}_{k:02d}.JPG").write_bytes(data)  # name order differs from capture order
            pos = pos + step
            k += 1
    return root


def test_gimbal_rotation_convention():
    from vista_core.data.importers.images import gimbal_rotation
    down = gimbal_rotation(0, -90, 0)
    np.testing.assert_allclose(down[:, 2], [0, 0, -1], atol=1e-12)   # looks down
    np.testing.assert_allclose(down[:, 0], [1, 0, 0], atol=1e-12)    # image x to the east
    np.testing.assert_allclose(-down[:, 1], [0, 1, 0], atol=1e-12)   # image top to the north
    east = gimbal_rotation(90, -90, 0)
    np.testing.assert_allclose(-east[:, 1], [1, 0, 0], atol=1e-12)   # yaw 90: image top to the east
    level = gimbal_rotation(0, 0, 0)
    np.testing.assert_allclose(level[:, 2], [0, 1, 0], atol=1e-12)   # pitch 0 looks north, level
    np.testing.assert_allclose(level[:, 1], [0, 0, -1], atol=1e-12)  # image down is down
    for r in (down, east, gimbal_rotation(-132.0, -89.9, 3.0)):
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)


def test_images_import_positions_order_and_motion(tmp_path, capsys):
    src = make_photos(tmp_path / "photos")
    out = tmp_path / "seq"
    code, text, err = run(capsys, "import", "images", src, "--out", out, "--check-motion")
    assert code == 0, err
    assert "8 of 8 frames kept" in text and "7 of 7 measured pairs within 45 deg" in text, text
    seq = checked(capsys, out)
    # capture order, sub-second spread by file name within each EXIF second
    assert np.all(np.diff(seq.timestamps) > 0)
    np.testing.assert_allclose(np.diff(seq.timestamps)[:2], [0.5, 0.5])
    # ENU about the first photo's take-off point: the first photo sits ALTITUDE above the origin
    np.testing.assert_allclose(seq.poses[0, :3, 3], [0, 0, ALTITUDE], atol=0.05)
    np.testing.assert_allclose(seq.poses[1, :3, 3] - seq.poses[0, :3, 3], [0, 4.0, 0], atol=0.05)
    assert abs(seq.camera.fx - PF) < 0.5  # FocalLength over the FC300S sensor width
    angles = [p["angle_deg"] for p in seq.imported["motion_check"]["pairs"]]
    assert max(a for a in angles if a is not None) < 10


def test_images_motion_check_finds_a_flipped_leg(tmp_path, capsys):
    # the second leg's yaw tags half a turn off (as on the Brighton flight's middle leg); --yaw first repairs it
    src = make_photos(tmp_path / "photos", legs=((0.0, 4), (0.0, 4)), tagged_yaw=lambda leg, y: y + 180 * leg)
    code, text, _ = run(capsys, "import", "images", src, "--out", tmp_path / "a", "--check-motion")
    assert code == 0 and "disagreeing pairs" in text and "[4, 5]" in text, text
    code, text, _ = run(capsys, "import", "images", src, "--out", tmp_path / "b", "--check-motion", "--yaw", "first")
    assert code == 0 and "7 of 7 measured pairs within 45 deg" in text, text


def test_images_origin_and_max_width(tmp_path, capsys):
    src = make_photos(tmp_path / "photos", legs=((90.0, 3),))
    out = tmp_path / "seq"
    origin = f"{BASE[0]},{BASE[1]},{BASE[2]}"
    code, _, err = run(capsys, "import", "images", src, "--out", out, "--origin", origin, "--max-width", "80")
    assert code == 0, err
    seq = checked(capsys, out)
    assert (seq.camera.width, seq.camera.height) == (80, 60) and abs(seq.camera.fx - PF / 2) < 0.5
    np.testing.assert_allclose(seq.poses[:, :3, 3], [[-6, -6, ALTITUDE], [-2, -6, ALTITUDE], [2, -6, ALTITUDE]], atol=0.05)


def _one_photo(tmp_path: Path, **kw) -> Path:
    src = tmp_path / "photos"
    src.mkdir()
    pixels = np.random.default_rng(1).integers(0, 255, (PH, PW, 3), dtype=np.uint8)
    kw.setdefault("gps", (46.84, -91.99, 220.0))
    kw.setdefault("model", "FC300S")
    (src / "DJI_0001.JPG").write_bytes(photo_bytes(pixels, **kw))
    return src


def _rational(numerator: int, denominator: int):
    from PIL.TiffImagePlugin import IFDRational
    return IFDRational(numerator, denominator)


def _corrupt_exif(data: bytes) -> bytes:
    i = data.find(b"Exif\x00\x00") + 6
    return data[:i] + b"MM\x00\x2a\xff\xff\xff\xf0" + data[i + 8:]


IMAGE_FAILURES = {
    "GPS missing": (dict(gps=None), "DJI_0001.JPG: GPS missing"),
    "NaN latitude (0/0)": (dict(exif_edit=lambda e: e.get_ifd(0x8825).__setitem__(2, (_rational(0, 0), 0.0, 0.0))),
                     "DJI_0001.JPG: EXIF GPS latitude"),
    "latitude beyond 90": (dict(exif_edit=lambda e: e.get_ifd(0x8825).__setitem__(2, (95.0, 0.0, 0.0))),
                           "DJI_0001.JPG: EXIF GPS latitude 95"),
    "unparsable capture time": (dict(when="yesterday"), "DJI_0001.JPG: no usable EXIF capture time"),
    "no capture time": (dict(when=None), "DJI_0001.JPG: no usable EXIF capture time"),
    "impossible date": (dict(when="2016:13:45 99:00:00"), "DJI_0001.JPG: EXIF capture time"),
    "unknown camera": (dict(model="NOPE", focal_35=None), "DJI_0001.JPG: unknown camera (NOPE)"),
    "no pose (no gimbal angles)": (dict(yaw=None), "DJI_0001.JPG: no pose"),
    "NaN gimbal angle": (dict(xmp_extra=' drone-dji:FlightYawDegree="nan"'), "DJI_0001.JPG: DJI XMP FlightYawDegree"),
    "overflowing gimbal angle": (dict(xmp_extra=' drone-dji:FlightRollDegree="1e999"'), "DJI_0001.JPG: DJI XMP FlightRollDegree"),
}


@pytest.mark.parametrize("kind", IMAGE_FAILURES)
def test_images_refusals(kind, tmp_path, capsys):
    kw, message = IMAGE_FAILURES[kind]
    src = _one_photo(tmp_path, **kw)
    refused(capsys, ["import", "images", src, "--out", tmp_path / "seq"], message, tmp_path / "seq")


def test_images_corrupt_exif_fifo_and_empty(tmp_path, capsys):
    src = _one_photo(tmp_path)
    photo = src / "DJI_0001.JPG"
    good = photo.read_bytes()
    photo.write_bytes(_corrupt_exif(good))
    out = tmp_path / "seq"
    refused(capsys, ["import", "images", src, "--out", out], "DJI_0001.JPG: corrupt EXIF", out)
    photo.unlink()
    refused(capsys, ["import", "images", src, "--out", out], "photos: no JPEG photos", out)
    os.mkfifo(src / "DJI_0002.JPG")
    refused(capsys, ["import", "images", src, "--out", out], "DJI_0002.JPG: is not a regular file", out)
    (src / "DJI_0002.JPG").unlink()
    photo.write_bytes(good)
    refused(capsys, ["import", "images", src, "--out", out, "--origin", "91,0,0"], "--origin", out)
    # with the camera given, an unknown body imports
    (tmp_path / "cam.json").write_text(json.dumps({**CAMERA_JSON, "width": PW, "height": PH, "cx": 79.5, "cy": 59.5}))
    code, _, err = run(capsys, "import", "images", src, "--out", out, "--camera", tmp_path / "cam.json")
    assert code == 0, err


@pytest.mark.skipif(not (SHARED / "data" / "brighton-beach" / "images").is_dir(), reason="shared Brighton photos not present")
def test_images_brighton_motion_agrees_with_gps(tmp_path, capsys):
    out = tmp_path / "brighton"
    code, text, err = run(capsys, "import", "images", SHARED / "data" / "brighton-beach" / "images", "--out", out,
                          "--max-width", "1000", "--yaw", "first", "--check-motion")
    assert code == 0, err
    seq = checked(capsys, out)
    assert len(seq) == 18 and seq.camera.width == 1000
    assert abs(seq.camera.fx / seq.camera.width - 3.61 / 6.17) < 0.01
    check = seq.imported["motion_check"]
    assert check["measured"] >= 15 and check["disagreeing"] == 0


# ----------------------------------------------------------------------------- video

def make_video(root: Path, frames: int = 12, fps: float = 10.0, name: str = "clip.avi") -> Path:
    """An MJPG video whose frames show their index as a grey level, a 20 Hz TUM trajectory from t=100 s."""
    root.mkdir(parents=True, exist_ok=True)
    video = root / name
    writer = cv2.VideoWriter(str(root / "tmp.avi"), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for k in range(frames):
        writer.write(np.full((H, W, 3), 10 + 20 * k, np.uint8))
    writer.release()
    os.replace(root / "tmp.avi", video)
    t = 100.0 + np.arange(0, frames / fps + 0.5, 0.05)
    (root / "traj.txt").write_text(tum_lines(t, trajectory(t)))
    (root / "camera.json").write_text(json.dumps(CAMERA_JSON))
    return video


def test_video_frames_at_trajectory_timestamps(tmp_path, capsys):
    video = make_video(tmp_path / "v", frames=12, fps=10.0)
    out = tmp_path / "seq"
    code, text, err = run(capsys, "import", "video", video, "--trajectory", video.parent / "traj.txt",
                          "--camera", video.parent / "camera.json", "--out", out)
    assert code == 0, err
    seq = checked(capsys, out)
    # poses at 20 Hz, frames at 10 Hz: each frame once, at the pose on its time; the rest dropped
    assert len(seq) == 12 and seq.imported["dropped"]["no_video_frame"] > 0
    np.testing.assert_allclose(seq.timestamps, 100.0 + np.arange(12) / 10, atol=1e-6)
    levels = [seq.image(i).mean() for i in range(len(seq))]
    np.testing.assert_allclose(levels, 10 + 20 * np.arange(12), atol=3)  # frame k at pose time 100 + k/10


def test_video_refusals(tmp_path, capsys):
    video = make_video(tmp_path / "v", frames=4)
    d = video.parent
    out = tmp_path / "seq"
    base = ["import", "video", video, "--trajectory", d / "traj.txt", "--camera", d / "camera.json", "--out", out]
    refused(capsys, base[:5] + ["--out", out], "clip.avi: unknown camera", out)
    (d / "bad.txt").write_text("100.0 0 0 0 0 0 0 1\n100.0 0 0 0 0 0 0 1\n")
    refused(capsys, ["import", "video", video, "--trajectory", d / "bad.txt", "--camera", d / "camera.json",
                     "--out", out], "bad.txt:2: duplicate timestamp", out)
    refused(capsys, base + ["--start", "500"], "traj.txt: no trajectory pose falls on a video frame", out)
    (d / "not.avi").write_bytes(b"\x00" * 1000)
    refused(capsys, ["import", "video", d / "not.avi"] + base[3:], "not.avi: cannot open as a video", out)
    os.mkfifo(d / "fifo.avi")
    refused(capsys, ["import", "video", d / "fifo.avi"] + base[3:], "fifo.avi: is not a regular file", out)


def test_video_file_name_not_utf8(tmp_path, capsys):
    video = make_video(tmp_path / "v", frames=3, name="clip.avi")
    odd = video.parent / os.fsdecode(b"cl\xffip.avi")
    os.replace(video, odd)
    code, _, err = run(capsys, "import", "video", odd, "--trajectory", video.parent / "traj.txt",
                       "--camera", video.parent / "camera.json", "--out", tmp_path / "seq")
    assert code == 0, err
    assert len(checked(capsys, tmp_path / "seq")) == 3


# ----------------------------------------------------------------------------- EuRoC / ASL

T_BS = make_pose(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), np.array([0.1, 0.0, -0.05]))


def make_euroc(root: Path, frames: int = 5) -> Path:
    rng = np.random.default_rng(5)
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    stamps = 1_403_636_580_000_000_000 + np.arange(frames) * 50_000_000
    rows = ["#timestamp [ns],filename"]
    for s in stamps:
        assert cv2.imwrite(str(cam / "data" / f"{s}.png"), image(rng)[:, :, 0])  # grey, as EuRoC's
        rows.append(f"{s},{s}.png")
    (cam / "data.csv").write_text("\n".join(rows) + "\n")
    (cam / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\ncomment: test\nT_BS:\n  cols: 4\n  rows: 4\n  data: ["
        + ", ".join(f"{v:.6f}" for v in T_BS.ravel()) + "]\nrate_hz: 20\nresolution: [64, 48]\n"
        "camera_model: pinhole\nintrinsics: [50.0, 51.0, 31.5, 23.5]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.28, 0.07, 0.0002, 0.00002]\n")
    gt = root / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir(parents=True)
    t = stamps[0] - 20_000_000 + np.arange(0, frames * 50 + 40, 5) * 1_000_000
    body = trajectory(t * 1e-9)
    q = matrix_to_quat(body[:, :3, :3])
    lines = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
             "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x, b_w_RS_S_y, b_w_RS_S_z, "
             "b_a_RS_S_x, b_a_RS_S_y, b_a_RS_S_z"]
    for ti, p, qi in zip(t, body, q):
        lines.append(f"{ti},{p[0, 3]:.7f},{p[1, 3]:.7f},{p[2, 3]:.7f},{qi[3]:.9f},{qi[0]:.9f},{qi[1]:.9f},{qi[2]:.9f}"
                     + ",0" * 9)
    (gt / "data.csv").write_text("\n".join(lines) + "\n")
    return root


def test_euroc_import(tmp_path, capsys):
    src = make_euroc(tmp_path / "asl", frames=5)
    out = tmp_path / "seq"
    code, text, err = run(capsys, "import", "euroc", src, "--out", out)
    assert code == 0, err
    seq = checked(capsys, out)
    assert len(seq) == 5 and seq.camera.fy == 51.0 and seq.camera.distortion[0] == -0.28
    truth = trajectory(np.r_[1_403_636_580.0 - 0.02, seq.timestamps])[1:] @ T_BS
    np.testing.assert_allclose(seq.poses, truth, atol=1e-5)
    # a TUM body trajectory from the user's VIO instead of the ground truth
    tum = tmp_path / "vio.txt"
    t = 1_403_636_580.0 + np.arange(-2, 40) * 0.01
    tum.write_text(tum_lines(t, trajectory(t)))
    code, _, err = run(capsys, "import", "euroc", src, "--out", tmp_path / "seq2", "--trajectory", tum)
    assert code == 0, err
    assert checked(capsys, tmp_path / "seq2").groundtruth_poses is None


EUROC_FAILURES = {
    "missing data.csv": (lambda s: (s / "mav0/cam0/data.csv").unlink(), "cam0/data.csv: file is missing"),
    "unparsable timestamp": (lambda s: _edit(s / "mav0/cam0/data.csv", 3, "14036x,a.png"), "data.csv:3: non-numeric"),
    "duplicate timestamp": (lambda s: _edit(s / "mav0/cam0/data.csv", 3, "1403636580000000000,a.png"),
                            "data.csv:3: duplicate timestamp"),
    "sensor.yaml without intrinsics": (lambda s: (s / "mav0/cam0/sensor.yaml").write_text("resolution: [64, 48]\n"),
                                       "sensor.yaml: needs 'intrinsics'"),
    "sensor.yaml not YAML": (lambda s: (s / "mav0/cam0/sensor.yaml").write_text("a: [1, 2\n"), "sensor.yaml"),
    "fisheye model": (lambda s: (s / "mav0/cam0/sensor.yaml").write_text(
        (s / "mav0/cam0/sensor.yaml").read_text().replace("radial-tangential", "equidistant")), "equidistant"),
    "NaN focal length": (lambda s: (s / "mav0/cam0/sensor.yaml").write_text(
        (s / "mav0/cam0/sensor.yaml").read_text().replace("[50.0,", "[.nan,")), "sensor.yaml: needs 'intrinsics'"),
    "images with no pose": (lambda s: (s / "mav0/state_groundtruth_estimate0/data.csv").write_text(
        "1,0,0,0,1,0,0,0\n2,0,0,0,1,0,0,0\n"), "no frame could be imported"),
    "bad quaternion": (lambda s: _edit(s / "mav0/state_groundtruth_estimate0/data.csv", 3, "1403636579985000000,0,0,0,2,0,0,0"),
                       "data.csv:3: quaternion norm"),
    "image listed but missing": (lambda s: next((s / "mav0/cam0/data").iterdir()).unlink(), "(listed in data.csv line"),
}


@pytest.mark.parametrize("kind", EUROC_FAILURES)
def test_euroc_refusals(kind, tmp_path, capsys):
    src = make_euroc(tmp_path / "asl", frames=3)
    breaker, message = EUROC_FAILURES[kind]
    breaker(src)
    refused(capsys, ["import", "euroc", src, "--out", tmp_path / "seq"], message, tmp_path / "seq")


# ----------------------------------------------------------------------------- ROS bags

def write_bag(path: Path, ros: int, frames: int = 4, compressed: bool = False, pose_type: str = "PoseStamped",
              empty_images: bool = False, info: bool = True, pose_value=None) -> Path:
    """A small bag written with rosbags' own writer: 10 Hz images, camera_info, 50 Hz poses from t=50 s."""
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    Pose = T["geometry_msgs/msg/Pose"]
    rng = np.random.default_rng(9)

    def header(t: float):
        sec = int(t)
        return Header(seq=0, stamp=Time(sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id="cam") if ros == 1 else \
            Header(stamp=Time(sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id="cam")

    if ros == 1:
        from rosbags.rosbag1 import Writer
        writer, serialize = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        writer, serialize = Writer(path, version=9), ts.serialize_cdr
    with writer:
        img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        c_img = writer.add_connection("/cam/image", img_type, typestore=ts)
        c_info = writer.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts) if info else None
        c_pose = writer.add_connection("/cam/pose", f"geometry_msgs/msg/{pose_type}" if pose_type != "Odometry"
                                       else "nav_msgs/msg/Odometry", typestore=ts)
        for k in range(0 if empty_images else frames):
            t = 50.0 + k / 10
            pix = image(rng)
            if compressed:
                ok, enc = cv2.imencode(".jpg", pix[:, :, ::-1])
                msg = T[img_type](header=header(t), format="jpeg", data=enc.ravel())
            else:
                msg = T[img_type](header=header(t), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3,
                                  data=pix.ravel())
            writer.write(c_img, int(t * 1e9), serialize(msg, img_type))
            if c_info is not None:
                Roi = T["sensor_msgs/msg/RegionOfInterest"]
                matrices = {"d": np.array([0.1, -0.05, 0.0, 0.0, 0.0]), "k": np.array([50.0, 0, 31.5, 0, 50.0, 23.5, 0, 0, 1]),
                            "r": np.eye(3).ravel(), "p": np.zeros(12)}
                info_msg = T["sensor_msgs/msg/CameraInfo"](
                    header=header(t), height=H, width=W, distortion_model="plumb_bob",
                    **{(k.upper() if ros == 1 else k): v for k, v in matrices.items()}, binning_x=0, binning_y=0,
                    roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                writer.write(c_info, int(t * 1e9), serialize(info_msg, "sensor_msgs/msg/CameraInfo"))
        t_pose = 49.98 + np.arange(frames * 5 + 4) * 0.02
        for t, pose in zip(t_pose, trajectory(t_pose)):
            q = matrix_to_quat(pose[:3, :3])
            p = pose[:3, 3] if pose_value is None else pose_value
            body = Pose(position=P(x=p[0], y=p[1], z=p[2]), orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))
            if pose_type == "PoseStamped":
                msg, mtype = T["geometry_msgs/msg/PoseStamped"](header=header(t), pose=body), "geometry_msgs/msg/PoseStamped"
            else:
                cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=body, covariance=np.zeros(36))
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                                       angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)),
                    covariance=np.zeros(36))
                msg, mtype = T["nav_msgs/msg/Odometry"](header=header(t), child_frame_id="cam", pose=cov,
                                                        twist=twist), "nav_msgs/msg/Odometry"
            writer.write(c_pose, int(t * 1e9), serialize(msg, mtype))
    return path


@pytest.mark.parametrize("ros,compressed,pose_type", [(1, False, "PoseStamped"), (2, True, "Odometry"),
                                                      (2, False, "PoseStamped")])
def test_rosbag_import(ros, compressed, pose_type, tmp_path, capsys):
    bag = write_bag(tmp_path / ("in.bag" if ros == 1 else "in_bag"), ros, compressed=compressed, pose_type=pose_type)
    out = tmp_path / "seq"
    code, text, err = run(capsys, "import", "rosbag", bag, "--out", out)
    assert code == 0, err
    seq = checked(capsys, out)
    assert len(seq) == 4 and seq.camera.fx == 50.0 and seq.camera.distortion[:2] == (0.1, -0.05)
    np.testing.assert_allclose(seq.timestamps, 50.0 + np.arange(4) / 10, atol=1e-6)
    np.testing.assert_allclose(seq.poses, trajectory(np.r_[49.98, seq.timestamps])[1:], atol=1e-5)


ROSBAG_FAILURES = {
    "empty image topic": (dict(empty_images=True), "topic '/cam/image' is empty"),
    "no camera_info": (dict(info=False), "camera_info topic: found none"),
    "NaN pose": (dict(pose_value=(float("nan"), 0.0, 0.0)), "topic cam/pose: pose message 0 is not finite"),
    "overflowing pose": (dict(pose_value=(1e300, 0.0, 0.0)), "topic cam/pose: pose message 0"),
}


@pytest.mark.parametrize("kind", ROSBAG_FAILURES)
def test_rosbag_refusals(kind, tmp_path, capsys):
    kw, message = ROSBAG_FAILURES[kind]
    bag = write_bag(tmp_path / "in.bag", 1, **kw)
    refused(capsys, ["import", "rosbag", bag, "--out", tmp_path / "seq"], message, tmp_path / "seq")


def test_rosbag_bad_sources(tmp_path, capsys):
    out = tmp_path / "seq"
    bag = write_bag(tmp_path / "in.bag", 1)
    refused(capsys, ["import", "rosbag", bag, "--out", out, "--image-topic", "/nope"], "in.bag: no topic '/nope'", out)
    refused(capsys, ["import", "rosbag", bag, "--out", out, "--pose-topic", "/cam/image"],
            "in.bag: topic '/cam/image' is sensor_msgs/msg/Image", out)
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    refused(capsys, ["import", "rosbag", tmp_path / "junk.bag", "--out", out], "junk.bag: cannot read as a ROS bag", out)
    os.mkfifo(tmp_path / "fifo.bag")
    refused(capsys, ["import", "rosbag", tmp_path / "fifo.bag", "--out", out], "fifo.bag: is not a bag file", out)
    refused(capsys, ["import", "rosbag", tmp_path / "none.bag", "--out", out], "none.bag: is missing", out)
