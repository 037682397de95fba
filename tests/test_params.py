import dataclasses
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vista_core import params as P
from vista_core.cli import main


def test_defaults_follow_the_paper_experiment_1_column():
    p = P.VistaParams()
    assert p.tracking.group_size == 50 and p.tracking.area_threshold == 0.5
    assert p.mapping.min_detections == 3
    assert (p.submaps.inlier_percentile, p.submaps.inlier_percentile_oblique) == (85.0, 80.0)
    assert (p.submaps.window_size, p.submaps.window_step, p.submaps.max_landmarks) == (2.0, 1.0, 50)
    assert (p.clipper.sigma, p.clipper.epsilon, p.clipper.min_pair_distance) == (0.05, 0.1, 0.2)
    assert p.search.min_correspondences == 4 and p.search.max_roll_pitch == 6.0
    e = p.evaluation
    assert (e.overlap_threshold, e.max_yaw_error, e.max_translation_error) == (0.667, 30.0, 1.5)


def test_experiment_0_and_forest_presets():
    p0 = P.preset("exp0")
    assert p0.submaps.inlier_percentile == 95.0 and p0.submaps.inlier_percentile_oblique == 95.0
    assert p0.clipper.min_pair_distance == 0.1 and p0.search.max_roll_pitch == 10.0
    assert P.preset("exp1") == P.VistaParams()
    f = P.preset("forest")
    assert f.submaps.window_size > 10 * P.VistaParams().submaps.window_size
    assert f.clipper.sigma > 10 * P.VistaParams().clipper.sigma
    with pytest.raises(P.ParameterError, match="unknown preset"):
        P.preset("nope")


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
def test_save_load_round_trip(tmp_path, suffix):
    p = P.preset("forest").replace(clipper={"sigma": 0.33}, tracking={"prompt": "box"})
    path = tmp_path / f"p{suffix}"
    P.save(p, path)
    assert P.load(path) == p
    assert "γ" in path.read_text(encoding="utf-8")  # fields documented with the paper's symbols


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
@pytest.mark.parametrize("line_end", [b"\r\n", b"\r"])
def test_crlf_and_old_mac_cr_line_ends_are_read(tmp_path, suffix, line_end):
    p = P.preset("forest").replace(clipper={"sigma": 0.33})
    path = tmp_path / f"p{suffix}"
    P.save(p, path)
    path.write_bytes(path.read_bytes().replace(b"\n", line_end))
    assert P.load(path) == p


def test_partial_file_keeps_base_values(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("clipper:\n  min_pair_distance: 0.3\n", encoding="utf-8")
    p = P.load(path, P.preset("exp0"))
    assert p.clipper.min_pair_distance == 0.3
    assert p.search.max_roll_pitch == 10.0


@pytest.mark.parametrize("text, message", [
    ("clipper:\n  sigma: -1\n", "below its minimum"),
    ("clipper:\n  sigma: abc\n", "finite number"),
    ("tracking:\n  group_size: 2.5\n", "integer"),
    ("tracking:\n  prompt: lasso\n", "one of"),
    ("clipper:\n  sigmaa: 1\n", "unknown parameter clipper.sigmaa"),
    ("nonsense:\n  a: 1\n", "unknown parameter section"),
    ("submaps:\n  inlier_percentile: 120\n", "above its maximum"),
    ("clipper: [1, 2\n", "cannot parse"),
])
def test_bad_files_are_refused_naming_the_file(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(P.ParameterError, match=message) as info:
        P.load(path)
    assert "bad.yaml" in str(info.value)


def test_every_field_is_documented_and_printable():
    text = P.describe(P.VistaParams())
    for name, section in P.VistaParams().sections().items():
        assert f"\n{name}\n" in f"\n{text}\n", name
        for f in dataclasses.fields(section):
            assert f.metadata["doc"], f.name
            assert f.name in text
    for symbol in ("g", "θ_a", "n_min", "Ω", "w", "α", "n_max", "σ", "ε", "γ", "S_max", "θ_o", "θ_RP", "θ_Y", "T_max"):
        assert f" {symbol} " in text, symbol


def test_the_readme_parameter_table_is_the_markdown_description():
    """README's table is ``vista params --format markdown``: a field added or renamed shows up as a failure here."""
    table = P.describe_markdown(P.VistaParams())
    rows = table.splitlines()[2:]
    assert len(rows) == sum(len(dataclasses.fields(s)) for s in P.VistaParams().sections().values())
    assert all(row.count(" | ") >= 5 for row in rows)  # a "|" in a meaning is escaped, not a new column
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    assert table in readme, "README's parameter table is stale: paste `vista params --format markdown`"


def test_params_are_immutable_and_validated_on_construction():
    p = P.VistaParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.clipper.sigma = 1.0  # type: ignore[misc]
    with pytest.raises(P.ParameterError):
        P.VistaParams(clipper=P.ClipperParams(rounding="bogus"))


# ----------------------------------------------------------------------------- hostile and hand-typed files

ROOT = Path(__file__).resolve().parents[1]
# a billion laughs: 9**8 (43 million) x's once expanded
ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcdefg", "bcdefgh"))


def _refused_in_one_line(argv: list[str], capsys, command: str = "params") -> str:
    """The CLI's refusal of ``argv``: exit 2, one line on stderr; returns that line."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err.splitlines()) == 1, err
    assert err.startswith(f"vista {command}: error: ") and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("name, text, message", [
    ("bomb.yaml", ALIAS_BOMB, r":2: YAML aliases \(\*name\) are not allowed in parameter files"),
    ("deep.yaml", "clipper:\n  sigma: " + "[" * 100_000 + "]" * 100_000 + "\n", r":2: nested more than 16 levels deep"),
    ("deepmap.yaml", "clipper:\n  sigma: " + "{a: " * 3000 + "1" + "}" * 3000 + "\n", r":2: nested more than 16 levels deep"),
    ("deep.toml", "[clipper]\nsigma = " + "[" * 100_000 + "]" * 100_000 + "\n", r": nested too deeply"),
], ids=["alias-bomb", "deep-lists", "deep-maps", "deep-toml"])
def test_alias_bombs_and_deep_nesting_are_refused_quickly_and_briefly(tmp_path, capsys, name, text, message):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    t0 = time.perf_counter()
    with pytest.raises(P.ParameterError, match=message) as info:
        P.load(path)
    assert time.perf_counter() - t0 < 10  # expanding the bomb would take minutes and gigabytes
    msg = str(info.value)
    assert msg.startswith(f"{path}:") and len(msg) < 200 and "x, x" not in msg and "[[[" not in msg, msg
    err = _refused_in_one_line(["params", "--params", str(path)], capsys)
    assert re.search(message, err) and len(err) < 250, err


@pytest.mark.parametrize("suffix, typed, written", [
    (".yaml", "clipper:\n  sigma: 1e-06\n  epsilon: 5e-2\n", ("sigma: 1.0e-06", "epsilon: 0.05")),
    (".toml", "[clipper]\nsigma = 1e-06\nepsilon = 5e-2\n", ("sigma = 1.0e-06", "epsilon = 0.05")),
], ids=["yaml", "toml"])
def test_tiny_values_typed_by_hand_round_trip_through_the_cli(tmp_path, capsys, suffix, typed, written):
    hand, saved = tmp_path / f"hand{suffix}", tmp_path / f"saved{suffix}"
    hand.write_text(typed, encoding="utf-8")
    assert main(["params", "--params", str(hand), "--save", str(saved)]) == 0
    text = saved.read_text(encoding="utf-8")
    for line in written:  # '1.0e-06': a number to YAML 1.1 readers as well ('1e-06' is a string there)
        assert f"\n{'  ' if suffix == '.yaml' else ''}{line}  #" in text, line
    capsys.readouterr()
    assert main(["params", "--params", str(saved), "--format", "yaml"]) == 0
    assert "  sigma: 1.0e-06  #" in capsys.readouterr().out
    back = P.load(saved)
    assert (back.clipper.sigma, back.clipper.epsilon) == (1e-06, 0.05)
    assert back == P.load(hand) == P.VistaParams().replace(clipper={"sigma": 1e-06, "epsilon": 0.05})
    if suffix == ".yaml":
        import yaml
        assert yaml.safe_load(text)["clipper"]["sigma"] == 1e-06  # PyYAML's own (YAML 1.1) reader agrees
        assert isinstance(yaml.safe_load(typed)["clipper"]["sigma"], str)  # ... which is why ours reads 1.2


def test_yaml_1_2_floats_are_numbers_and_strings_stay_strings(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("clipper:\n  sigma: 1E-2\n  epsilon: .5\n  min_pair_distance: +2e0\n", encoding="utf-8")
    c = P.load(path).clipper
    assert (c.sigma, c.epsilon, c.min_pair_distance) == (0.01, 0.5, 2.0)
    path.write_text("clipper:\n  sigma: 1e-x\n", encoding="utf-8")
    with pytest.raises(P.ParameterError, match="clipper.sigma must be a finite number, got '1e-x'"):
        P.load(path)


def test_a_fifo_as_parameter_file_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "p.yaml"
    os.mkfifo(fifo)
    # a child process: were the FIFO opened for reading, it would block until the timeout
    r = subprocess.run([sys.executable, "-m", "vista_core.cli", "params", "--params", str(fifo)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"vista params: error: {fifo}: not a regular file (a FIFO, socket or device)\n"
