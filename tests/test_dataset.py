import json
import shutil

import cv2
import numpy as np
import pytest

from vista_core.cli import main
from vista_core.data.sequence import DatasetError, check_sequence, load_sequence, read_tum, summary
from vista_core.data.geometry import invert_pose


@pytest.fixture()
def seq_copy(small_sequence, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(small_sequence, dst)
    return dst


def test_round_trip(small_sequence):
    seq = load_sequence(small_sequence)
    assert len(seq) == 8
    assert (seq.camera.width, seq.camera.height) == (640, 480)
    assert seq.poses.shape == (8, 4, 4) and seq.groundtruth_poses.shape == (8, 4, 4)
    assert np.allclose(seq.poses[:, :3, :3] @ np.swapaxes(seq.poses[:, :3, :3], 1, 2), np.eye(3), atol=1e-6)
    assert len(seq.groundtruth.objects) > 1000
    assert seq.image(0).shape == (480, 480 * 4 // 3, 3)
    m = seq.mask(0)
    assert m.dtype == np.uint16 and m.shape == (480, 640)
    ids = set(np.unique(m)) - {0}
    assert ids <= set(seq.groundtruth.ids().tolist()) and len(ids) > 20
    check_sequence(seq)
    text = summary(seq)
    for word in ("frames", "640 x 480", "path length", "objects", "drift"):
        assert word in text


def _rewrite(path, fn):
    path.write_text(fn(path.read_text()))


def _pose_line(path, k):
    lines = [l for l in path.read_text().splitlines()]
    idx = [i for i, l in enumerate(lines) if l and not l.startswith("#")][k]
    return lines, idx


def _edit_pose(seq, k, fn):
    p = seq / "poses.txt"
    lines, idx = _pose_line(p, k)
    lines[idx] = fn(lines[idx])
    p.write_text("\n".join(lines) + "\n")
    return idx + 1  # 1-based line number


def _camera_edit(key, value):
    def edit(seq):
        data = json.loads((seq / "camera.json").read_text())
        if value is KeyError:
            del data[key]
        else:
            data[key] = value
        (seq / "camera.json").write_text(json.dumps(data))
        return "camera.json", None
    return edit


def _poses(fn):
    def edit(seq):
        line = _edit_pose(seq, 2, fn)
        return "poses.txt", line
    return edit


def _drop_last_pose(seq):
    p = seq / "poses.txt"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1]) + "\n")
    return "poses.txt", None


def _image(fn):
    def edit(seq):
        path = sorted((seq / "images").iterdir())[3]
        fn(path)
        return path.name, None
    return edit


def _mask(fn):
    def edit(seq):
        path = sorted((seq / "masks").iterdir())[2]
        fn(path)
        return path.name, None
    return edit


def _garbage(path):
    path.write_bytes(b"this is not an image at all" * 10)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _resize_image(path):
    img = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(img, (320, 240)))


def _mask_8bit(path):
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), (m % 256).astype(np.uint8))


def _mask_small(path):
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), m[:100, :100])


def _mask_missing(path):
    path.unlink()


BAD_INPUTS = {
    "camera field missing": (_camera_edit("fx", KeyError), "field 'fx' is missing"),
    "camera field non-numeric": (_camera_edit("cy", "middle"), "field 'cy' must be a number"),
    "camera distortion malformed": (_camera_edit("distortion", [0.1, "x"]), "distortion"),
    "camera json broken": (lambda s: ((s / "camera.json").write_text('{"width": 640,'), ("camera.json", None))[1],
                           "invalid JSON"),
    "pose wrong column count": (_poses(lambda l: " ".join(l.split()[:7])), "expected 8 columns"),
    "pose non-numeric": (_poses(lambda l: l.replace(l.split()[1], "abc", 1)), "non-numeric"),
    "pose non-finite": (_poses(lambda l: " ".join([l.split()[0], "nan"] + l.split()[2:])), "non-finite"),
    "quaternion far from unit": (_poses(lambda l: " ".join(l.split()[:4] + [str(2 * float(x)) for x in l.split()[4:]])),
                                 "quaternion norm"),
    "pose count differs": (_drop_last_pose, "7 poses for 8 images"),
    "image unreadable": (_image(_garbage), "not a PNG or JPEG"),
    "image truncated": (_image(_truncate), "truncated"),
    "image other size": (_image(_resize_image), "image is 320x240"),
    "mask 8-bit": (_mask(_mask_8bit), "16-bit"),
    "mask other size": (_mask(_mask_small), "mask is 100x100"),
    "mask missing": (_mask(_mask_missing), "no mask for image"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_loader_refuses_bad_input(seq_copy, case, capsys):
    edit, message = BAD_INPUTS[case]
    fname, line = edit(seq_copy)
    with pytest.raises(DatasetError) as info:
        load_sequence(seq_copy)
    text = str(info.value)
    assert message in text
    assert fname in text
    if line is not None:
        assert f"poses.txt:{line}:" in text
    # the CLI exits non-zero and prints the same error
    assert main(["check", str(seq_copy), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and fname in err


def test_small_quaternion_deviation_is_normalised(seq_copy):
    _edit_pose(seq_copy, 1, lambda l: " ".join(l.split()[:4] + [repr(1.004 * float(x)) for x in l.split()[4:]]))
    seq = load_sequence(seq_copy)
    r = seq.poses[1, :3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)


def test_check_decodes_masks_with_unknown_ids(seq_copy, capsys):
    path = sorted((seq_copy / "masks").iterdir())[0]
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    m[:5, :5] = 65000
    cv2.imwrite(str(path), m)
    seq = load_sequence(seq_copy)  # headers are fine
    with pytest.raises(DatasetError, match="not in groundtruth.json"):
        check_sequence(seq)
    assert main(["check", str(seq_copy), "--quiet"]) == 2


def test_a_jpeg_that_decodes_but_lost_its_end_is_refused(seq_copy):
    path = sorted((seq_copy / "images").iterdir())[0]
    data = path.read_bytes()
    path.write_bytes(data[:-200])
    with pytest.raises(DatasetError, match="truncated JPEG"):
        load_sequence(seq_copy)


def test_read_tum_skips_comments_and_blank_lines(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("# header\n\n0 1 2 3 0 0 0 1\n# mid\n0.1 1 2 3 0 0 0.7071068 0.7071068\n")
    stamps, poses = read_tum(p)
    assert stamps.tolist() == [0.0, 0.1]
    assert np.allclose(poses[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    assert np.allclose(invert_pose(poses[1]) @ poses[1], np.eye(4))
