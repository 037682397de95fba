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
