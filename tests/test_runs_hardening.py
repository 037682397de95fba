"""Hardening of runs: settings that would exhaust memory are refused before anything is allocated,
temporaries of killed runs are cleaned up (and only those), and every refusal reaches the
command line as one line."""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import re
import subprocess
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import vista_core
from vista_core import params as P
from vista_core.cli import main
from vista_core.errors import VistaError
from vista_core.data.files import atomic_directory, atomic_write_bytes
from vista_core.mapping import landmark_map as LM
from vista_core.matching.submaps import MAX_WINDOWS


def _forged_run(root: Path, seed: int, n: int = 80) -> Path:
    """A run folder as `vista map` leaves it, as far as `vista match` reads: run.json and map.vmap."""
    rng = np.random.default_rng(seed)
    mu = np.column_stack([rng.uniform(-3, 3, (n, 2)), rng.uniform(0, 0.3, n)])
    m = LM.LandmarkMap(np.arange(1, n + 1, dtype=np.uint32), mu, np.tile(np.eye(3) * 1e-3, (n, 1, 1)),
                       np.full(n, 5), np.arange(n) + 1, np.zeros(n, np.int64), np.full(n, 9, np.int64),
                       {"sequence": "/nowhere", "camera_tilt_deg": 0.0})
    root.mkdir()
    LM.save(m, root / "map.vmap")
    (root / "run.json").write_text(json.dumps({"sequence": "/nowhere", "tracker": "groundtruth", "frames": 10,
                                               "camera_tilt_deg": 0.0}))
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("runs")
    return _forged_run(root / "a", 1), _forged_run(root / "b", 2)


def _match_refused(runs, params_file: Path, capsys) -> tuple[str, int]:
    """``vista match`` with ``params_file``: exit 2 in one line; (that line, peak bytes allocated)."""
    out = params_file.parent / "match"
    capsys.readouterr()
    tracemalloc.start()  # numpy reports its array buffers to tracemalloc
    try:
        code = main(["match", str(runs[0]), str(runs[1]), "--out", str(out), "--params", str(params_file),
                     "--workers", "1", "--quiet"])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("vista match: error: ") and "Traceback" not in err, err
    assert not out.exists()
    return err, peak


def test_a_tiny_window_step_is_refused_before_the_windows_are_allocated(runs, tmp_path, capsys):
    path = tmp_path / "p.yaml"
    path.write_text("submaps:\n  window_step: 1e-6\n", encoding="utf-8")  # a YAML 1.2 float, within its range
    assert P.load(path).submaps.window_step == 1e-6
    err, peak = _match_refused(runs, path, capsys)
    assert f"submap windows, more than {MAX_WINDOWS:,}: raise submaps.window_step" in err, err
    assert "α = 1e-06 m" in err
    # 6 m / 1 µm per side: 3.6e13 windows; refused with no more than the two small maps in memory
    assert peak < 20 << 20, peak


@pytest.mark.parametrize("text, message", [
    ("search:\n  max_pair_edges: 1\n", r"would hold [\d,]+ consistent association pairs, more than "
                                       r"search\.max_pair_edges = 1 \(about [\d.]+ GB\): lower n_max"),
    ("search:\n  max_pairs: 1\n", r"submap pairs to match, more than search\.max_pairs = 1: raise α"),
], ids=["max_pair_edges", "max_pairs"])
def test_search_limits_are_refused_with_their_message(runs, tmp_path, capsys, text, message):
    path = tmp_path / "p.yaml"
    path.write_text(text, encoding="utf-8")
    err, _ = _match_refused(runs, path, capsys)
    assert re.search(message, err), err


# ----------------------------------------------------------------------------- stale temporaries

def _dead_pid() -> int:
    """The pid of a process that has ended and been reaped (pids are not reused that soon)."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("kind", ["folder", "file"])
def test_temporaries_of_dead_runs_are_removed_and_only_those(tmp_path, kind):
    out = tmp_path / "out"
    dead = _dead_pid()
    child = subprocess.Popen(["sleep", "60"])
    try:
        outside = tmp_path / "elsewhere"
        outside.mkdir()
        (outside / "keep.txt").write_text("not a temporary")
        stale = {"folder": tmp_path / f".out.{dead}.xyz.tmp", "file": tmp_path / f".out.{dead}.k2_ab.tmp",
                 "replaced": tmp_path / f".out.old-{dead}", "link": tmp_path / f".out.{dead}.ln.tmp"}
        stale["folder"].mkdir()
        (stale["folder"] / "half.npz").write_bytes(b"x" * 100)
        stale["file"].write_bytes(b"partial")
        stale["replaced"].mkdir()
        (stale["replaced"] / "run.json").write_text("{}")
        stale["link"].symlink_to(outside, target_is_directory=True)
        kept = [tmp_path / f".out.{os.getpid()}.mine.tmp",     # this process is writing it
                tmp_path / f".out.{child.pid}.child.tmp",      # a live process is writing it
                tmp_path / f".out.old-{child.pid}",
                tmp_path / f".other.{dead}.x.tmp",             # another output's
                tmp_path / f".outer.{dead}.x.tmp",
                tmp_path / f".out.{dead}.x.tmp.bak",           # not a temporary name
                tmp_path / f".out.x{dead}.y.tmp",
                tmp_path / f".out.9.{dead}.z.tmp"]             # a temporary of output "out.9"
        for p in kept:
            p.mkdir()
        if kind == "folder":
            with atomic_directory(out) as tmp:
                (tmp / "result.txt").write_text("new")
            assert (out / "result.txt").read_text() == "new"
        else:
            atomic_write_bytes(out, b"new")
            assert out.read_bytes() == b"new"
        for name, p in stale.items():
            assert not os.path.lexists(p), name
        assert all(p.is_dir() for p in kept), [p.name for p in kept if not p.is_dir()]
        assert (outside / "keep.txt").read_text() == "not a temporary"  # a link is removed, not followed
        leftovers = {p.name for p in tmp_path.iterdir()} - {p.name for p in kept} - {"out", "elsewhere"}
        assert not leftovers, leftovers  # nor does the write leave its own temporary behind
    finally:
        child.kill()
        child.wait()


# ----------------------------------------------------------------------------- one-line refusals

def _every_vista_error() -> list[type[VistaError]]:
    for mod in pkgutil.walk_packages(vista_core.__path__, "vista_core."):
        importlib.import_module(mod.name)
    found, todo = set(), [VistaError]
    while todo:
        cls = todo.pop()
        found.add(cls)
        todo.extend(cls.__subclasses__())
    return sorted(found, key=lambda c: f"{c.__module__}.{c.__qualname__}")


ERRORS = _every_vista_error()
# every kind of line break str.splitlines() knows, a tab, and runs of spaces
MULTI_LINE = ("first\nsecond\r\nthird\rfourth\x0bfifth\x0csixth\x1cseventh\x1deighth\x1eninth"
              "\x85tenth\u2028eleventh\u2029twelfth\t  thirteenth\n")


def test_every_refusal_type_is_found():
    names = {c.__name__ for c in ERRORS}
    assert {"VistaError", "DatasetError", "ParameterError", "RunError", "MapFormatError", "SubmapError",
            "SearchError", "PairTooLarge", "WorkerDied", "SimulationError", "TrackingError"} <= names, names


@pytest.mark.parametrize("cls", ERRORS, ids=lambda c: c.__name__)
def test_every_refusal_is_one_line_on_the_command_line(cls, monkeypatch, capsys):
    # built past the subclass's own __init__ (DatasetError takes a path first): only str() matters here
    exc = cls.__new__(cls)
    Exception.__init__(exc, MULTI_LINE)

    def refuse(*_args, **_kwargs):
        raise exc

    monkeypatch.setattr(P, "load", refuse)
    assert main(["params", "--params", "x.yaml"]) == 2
    err = capsys.readouterr().err
    assert err == ("vista params: error: first second third fourth fifth sixth seventh eighth ninth tenth "
                   "eleventh twelfth thirteenth\n"), repr(err)


@pytest.mark.parametrize("message, shown", [
    ("x" * 10_000, "x" * 2000 + " ..."),                                  # a huge input is cut short
    ("/data/caf\udce9/p.yaml: bad", "/data/caf\\udce9/p.yaml: bad"),      # a name that is not UTF-8
], ids=["long", "undecodable-name"])
def test_refusals_are_cut_short_and_printable(monkeypatch, capsys, message, shown):
    def refuse(*_args, **_kwargs):
        raise P.ParameterError(message)

    monkeypatch.setattr(P, "load", refuse)
    assert main(["params", "--params", "x.yaml"]) == 2
    assert capsys.readouterr().err == f"vista params: error: {shown}\n"
