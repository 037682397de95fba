"""Shared fixtures: small simulated sequences, made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from vista_core.simulation.simulate import SimulationConfig, simulate

SHARED = Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="session")
def make_sequence(sim_root):
    """Simulate a sequence once per distinct configuration; returns its folder."""
    made: dict[SimulationConfig, Path] = {}

    def _make(**kwargs) -> Path:
        kwargs.setdefault("frames", 6)
        cfg = SimulationConfig(**kwargs)
        if cfg not in made:
            name = "-".join(f"{v}" for v in kwargs.values()).replace("/", "_").replace(" ", "")
            out = sim_root / f"seq-{len(made)}-{name}"
            simulate(cfg, out, progress=False)
            made[cfg] = out
        return made[cfg]

    return _make


@pytest.fixture(scope="session")
def small_sequence(make_sequence) -> Path:
    return make_sequence(scene="highbay-1", camera="nadir", frames=8)


@pytest.fixture(scope="session")
def viewer_runs(make_sequence, tmp_path_factory) -> dict[str, Path]:
    """Small nadir and oblique highbay-1 runs (default tracker, with masks) and their match."""
    from vista_core.mapping.runs import run_map
    from vista_core.params import VistaParams
    from vista_core.matching.match_files import run_match
    root = tmp_path_factory.mktemp("viewer")
    # n_max 20, not the default 50, keeps the searches quick; at 15 the answer was borderline (support 26 against
    # the limit: one landmark more or less in a window, and it was not localised)
    params = VistaParams().replace(submaps={"max_landmarks": 20})
    out = {}
    for camera, trajectory in (("nadir", "lawnmower"), ("oblique", "loop")):
        seq = make_sequence(scene="highbay-1", camera=camera, trajectory=trajectory, frames=60, drift=0.0)
        run_map(seq, root / camera, params, progress=False)
        out[camera] = root / camera
    run_match(out["nadir"], out["oblique"], root / "match", params, progress=False)
    out["match"] = root / "match"
    out["params"] = params
    return out


@pytest.fixture(scope="session")
def viewer_pair(viewer_runs):
    """The viewer runs loaded: (run A, run B, their match, the parameters)."""
    from vista_core.mapping.runs import load_run
    from vista_core.matching.match_files import load_match
    ra, rb = load_run(viewer_runs["nadir"]), load_run(viewer_runs["oblique"])
    return ra, rb, load_match(viewer_runs["match"]), viewer_runs["params"]


@pytest.fixture(scope="session")
def online_loc(viewer_runs, tmp_path_factory) -> Path:
    """A finished online run: the oblique viewer sequence streamed against the nadir run (an update every 10
    frames; not localised at first, then localised). Each update reports its own answer (confirm_updates 1):
    on a 60-frame flight two agreeing updates in a row come only with the final one, and the export would
    have no localised stretch to show."""
    from vista_core.localization.replay import run_online
    from vista_core.mapping.runs import load_run
    seq = load_run(viewer_runs["oblique"]).sequence_path
    loc = tmp_path_factory.mktemp("online-export") / "loc"
    run_online(viewer_runs["nadir"], seq, loc, viewer_runs["params"].replace(online={"update_every": 10, "confirm_updates": 1}),
               workers=2)
    return loc
