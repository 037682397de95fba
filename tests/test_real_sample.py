"""The real sample that ships (assets/brighton-sample): the README's three commands on it, in a fresh clone."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "assets" / "brighton-sample" / "images"


def vista(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vista_core.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=600)


def test_the_shipped_photos_import_and_map_to_the_parks_objects(tmp_path):
    seq, run = tmp_path / "brighton", tmp_path / "brighton-run"
    imported = vista("import", "images", str(SAMPLE), "--out", str(seq), "--yaw", "first", "--quiet")
    assert imported.returncode == 0, imported.stderr
    assert vista("check", str(seq), "--quick").returncode == 0
    mapped = vista("map", str(seq), "--out", str(run), "--preset", "field", "--quiet")
    assert mapped.returncode == 0, mapped.stderr
    info = json.loads((run / "run.json").read_text())
    assert info["landmarks"] >= 50   # 84 here: shrubs, tree crowns, road furniture over about 100 x 100 m
    assert info["triangulation"]["kept"] == info["landmarks"]
