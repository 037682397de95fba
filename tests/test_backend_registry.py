"""A backend added at run time: the README's example segmenter, registered with ``components.register``,
gets its parameter section, drives the tracker, and is recorded in run.json."""

from __future__ import annotations

import importlib
import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vista_core.frontend import registry as components
from vista_core import params as P
from vista_core.cli import main
from vista_core.data.sequence import Camera, format_tum, write_camera
from vista_core.frontend.backends import Segmenter
from vista_core.frontend.frames import Frame
from vista_core.frontend.tracker import Tracker
from vista_core.data.geometry import make_pose

README = Path(__file__).resolve().parents[1] / "README.md"
MODULE = "bright_backend_under_test"


def _readme_example() -> str:
    """The code block of the README's "Adding a segmenter or propagator backend"."""
    text = README.read_text(encoding="utf-8")
    at = text.index("**Adding a segmenter or propagator backend.**")
    found = re.search(r"```python\n(.*?)```", text[at:], re.S)
    assert found, "the README's backend example is gone"
    return found[1]


@pytest.fixture
def bright(tmp_path, monkeypatch):
    """The README's backend as a module on sys.path, registered as segmenter "bright"; the registry restored after."""
    (tmp_path / f"{MODULE}.py").write_text(_readme_example(), encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    tables = (components.SEGMENTERS, components.PROPAGATORS, *P.BACKEND_SECTIONS.values())
    saved = [dict(t) for t in tables]
    try:
        components.register("segmenter", "bright", f"{MODULE}:BrightSegmenter")
        yield importlib.import_module(MODULE)
    finally:
        for table, before in zip(tables, saved):
            table.clear()
            table.update(before)
        sys.modules.pop(MODULE, None)
    assert "bright" not in P.VistaParams().sections()


def test_a_registered_backend_gets_a_validated_parameter_section(bright, tmp_path):
    p = P.VistaParams()
    assert p.backend("bright") == bright.BrightParams() and p.backend("bright").threshold == 128
    assert "\nbright:\n  threshold: 128  # [grey level] pixels brighter than this are objects\n" in P.dumps(p)
    with pytest.raises(P.ParameterError, match="bright.threshold = 300 is above its maximum 255"):
        p.replace(bright={"threshold": 300})
    path = tmp_path / "p.yaml"
    path.write_text("tracking:\n  segmenter: bright\nbright:\n  threshold: 170\n", encoding="utf-8")
    q = P.load(path)
    assert q.tracking.segmenter == "bright" and q.backend("bright").threshold == 170
    # names stay unique across both kinds, and a section must carry its backend's name
    with pytest.raises(ValueError, match="already registered"):
        components.register("propagator", "bright", f"{MODULE}:BrightSegmenter")
    components.register("segmenter", "dim", f"{MODULE}:BrightSegmenter")
    with pytest.raises(P.ParameterError, match="backend 'dim' declares parameter section 'bright'"):
        P.VistaParams()
    components.unregister("dim")
    assert "dim" not in components.SEGMENTERS and "dim" not in P.backend_sections()


# grey levels of three squares on a dark floor: at threshold 170 the bright backend sees two
SQUARES = (((-0.6, 0.3), 220), ((0.0, -0.3), 150), ((0.6, 0.3), 200))
CAMERA = Camera(128, 96, 100.0, 100.0, 64.0, 48.0)
HEIGHT, SIDE = 3.0, 0.36


def _poses(frames: int) -> np.ndarray:
    """Camera-to-world poses looking straight down from HEIGHT, moving 5 cm a frame along x."""
    r = np.diag([1.0, -1.0, -1.0])  # OpenCV axes: x right, y down, z forward (= down)
    return np.stack([make_pose(r, [0.05 * (k - (frames - 1) / 2), 0.0, HEIGHT]) for k in range(frames)])


def _render(pose: np.ndarray) -> np.ndarray:
    """The floor under ``pose`` (RGB): each pixel centre's ray meets the ground z = 0."""
    u, v = np.meshgrid(np.arange(CAMERA.width), np.arange(CAMERA.height))
    x = pose[0, 3] + (u - CAMERA.cx) * HEIGHT / CAMERA.fx
    y = -(v - CAMERA.cy) * HEIGHT / CAMERA.fy
    grey = np.full(u.shape, 20, np.uint8)
    for (cx, cy), level in SQUARES:
        grey[(np.abs(x - cx) <= SIDE / 2) & (np.abs(y - cy) <= SIDE / 2)] = level
    return np.repeat(grey[..., None], 3, axis=2)


def test_the_tracker_takes_its_masks_from_the_registered_segmenter(bright):
    params = P.VistaParams().replace(tracking={"segmenter": "bright"}, bright={"threshold": 170})
    tracker = Tracker(params)
    assert isinstance(tracker.segmenter, bright.BrightSegmenter) and isinstance(tracker.segmenter, Segmenter)
    frames = [_render(pose) for pose in _poses(6)]
    out = list(tracker.run(frames))
    assert len(out) == 6
    first = bright.BrightSegmenter(170).segment(Frame(frames[0]))
    assert first.count == 2 and np.array_equal(out[0][1], first.labels)  # frame 0's tracks are its masks
    for (_, labels), rgb in zip(out, frames):
        on = labels > 0
        assert on.any() and not on[rgb[..., 0] == 150].any()  # never the square it cannot see
        assert (rgb[on, 0] > 170).mean() > 0.9  # the bright squares, carried by the flow propagator
        assert set(np.unique(labels[on])) <= {1, 2}  # the same two tracks all along


def test_vista_map_with_the_registered_segmenter_records_it_in_run_json(bright, tmp_path, capsys):
    seq = tmp_path / "seq"
    (seq / "images").mkdir(parents=True)
    poses = _poses(10)
    write_camera(seq / "camera.json", CAMERA)
    (seq / "poses.txt").write_text(format_tum(np.arange(len(poses)) / 10.0, poses), encoding="utf-8")
    for k, pose in enumerate(poses):
        cv2.imwrite(str(seq / "images" / f"{k:06d}.png"), _render(pose)[..., ::-1])
    prm = tmp_path / "p.yaml"
    prm.write_text("tracking:\n  segmenter: bright\nbright:\n  threshold: 170\n", encoding="utf-8")
    run = tmp_path / "run"
    assert main(["map", str(seq), "--out", str(run), "--params", str(prm), "--workers", "1", "--quiet"]) == 0, \
        capsys.readouterr().err
    info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    assert (info["tracker"], info["segmenter"], info["propagator"]) == ("auto", "bright", "flow")
    assert info["params"]["bright"] == {"threshold": 170}
    assert info["landmarks"] == 2  # the two bright squares, triangulated
