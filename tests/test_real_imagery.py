"""Landmarks against depth images on the shared TUM part (skipped where the shared data is absent)."""

import json
import os

import pytest

from tests.conftest import SHARED
from vista_core.cli import main

TUM = SHARED / "data" / "tum-fr1-rpy-part"


@pytest.mark.skipif(not TUM.is_dir(), reason="shared TUM part absent")
def test_track_quality_measures_the_landmarks_against_depth(tmp_path, capsys):
    # the first 45 frames, as a TUM folder of their own (files linked, listings cut)
    src = tmp_path / "tum"
    src.mkdir()
    for name in ("rgb", "depth"):
        (src / name).symlink_to(TUM / name)
        lines = (TUM / f"{name}.txt").read_text().splitlines()
        head = [line for line in lines if line.startswith("#")]
        (src / f"{name}.txt").write_text("\n".join(head + [x for x in lines if not x.startswith("#")][:45]) + "\n")
    os.symlink(TUM / "groundtruth.txt", src / "groundtruth.txt")
    seq, run = tmp_path / "seq", tmp_path / "run"
    assert main(["import", "tum", str(src), "--camera", "fr1", "--out", str(seq), "--quiet"]) == 0
    assert main(["map", str(seq), "--out", str(run), "--preset", "desk", "--quiet", "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "kept" in printed and "parallax" in printed
    info = json.loads((run / "run.json").read_text())
    tri = info["triangulation"]
    assert tri["kept"] == info["landmarks"] and tri["kept"] + sum(tri["dropped"].values()) == tri["tracks"]
    timing = tri["image_timing"]                  # desk estimates the Kinect's timing from the tracks
    assert timing["mode"] == "estimate" and 0.0 <= timing["readout_s"] <= 0.06 and abs(timing["offset_s"]) <= 0.02
    assert "image timing" in printed
    mount = tri["camera_mount"]                   # and the camera's mount on the motion-capture poses
    assert mount["mode"] == "estimate" and len(mount["uncertainty"]) == 6 and min(mount["uncertainty"]) >= 0.0
    assert "camera mount" in printed
    assert main(["track-quality", str(run), "--json", str(tmp_path / "q.json")]) == 0
    acc = json.loads((tmp_path / "q.json").read_text())["landmark_accuracy"]
    assert acc["truth"] == "depth" and acc["landmarks"] > 0
    assert 0.0 <= acc["depth_error"]["median"] < 1.0
    assert 0.0 <= acc["calibration"]["within_2_sigma"] <= 1.0
    assert "landmarks against depth" in capsys.readouterr().out
