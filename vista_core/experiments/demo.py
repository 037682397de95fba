"""The demo pipeline: the default pair (highbay-1 nadir and oblique), simulated, mapped, matched, evaluated.

Every stage's output is kept under DATA and reused on the next run. A search result
shipped in ``assets/demo/`` is used instead of the (several-minute) all-to-all search when
it was made from byte-identical maps with the same parameters; otherwise the search runs.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from vista_core.params import VistaParams, to_dict
from vista_core.data.provenance import search_code_digest
from vista_core.mapping.landmark_map import MapFormatError, map_digest
from vista_core.data.files import atomic_directory, atomic_write_text
from vista_core.evaluation.protocol import run_evaluate
from vista_core.mapping.runs import run_map
from vista_core.matching.match_files import run_match
from vista_core.simulation.simulate import SimulationConfig, simulate

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "demo"
SEQUENCES = (("nadir", "lawnmower"), ("oblique", "loop"))


@dataclass(frozen=True)
class DemoPaths:
    data: Path

    def sequence(self, camera: str) -> Path:
        return self.data / f"highbay-1-{camera}"

    def run(self, camera: str) -> Path:
        return self.data / "runs" / f"highbay-1-{camera}"

    @property
    def match(self) -> Path:
        return self.data / "match" / "highbay-1-nadir_vs_oblique"

    @property
    def evaluation(self) -> Path:
        return self.match / "evaluation.json"


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, flush=True)


def asset_match_usable(asset: Path, map_a: Path, map_b: Path, params: VistaParams) -> bool:
    """Whether the shipped search result was made from these exact maps, parameters and search code."""
    try:
        meta = json.loads((asset / "inputs.json").read_text(encoding="utf-8"))
        digests = (map_digest(map_a), map_digest(map_b))
    except (OSError, json.JSONDecodeError, MapFormatError):
        return False
    return (meta.get("map_a_sha256") == digests[0] and meta.get("map_b_sha256") == digests[1]
            and meta.get("params") == to_dict(params) and meta.get("search_code_sha256") == search_code_digest())


def prepare(data: str | Path = "data", params: VistaParams | None = None, fresh: bool = False,
            quiet: bool = False, workers: int = 0) -> DemoPaths:
    """Make (or reuse) the demo's sequences, runs, match and evaluation under ``data``."""

    params = params or VistaParams()
    paths = DemoPaths(Path(data))
    if fresh and paths.data.exists():
        for p in [paths.sequence(c) for c, _ in SEQUENCES] + [paths.run(c) for c, _ in SEQUENCES] + [paths.match]:
            shutil.rmtree(p, ignore_errors=True)
    for camera, trajectory in SEQUENCES:
        seq = paths.sequence(camera)
        if (seq / "simulation.json").exists():
            _log(f"[demo] sequence {seq}: cached", quiet)
            continue
        t0 = time.perf_counter()
        res = simulate(SimulationConfig(scene="highbay-1", camera=camera, trajectory=trajectory, workers=workers),
                       seq, overwrite=True, progress=not quiet)
        _log(f"[demo] simulated {seq}: {res.frames} frames in {time.perf_counter() - t0:.1f} s", quiet)
    for camera, _ in SEQUENCES:
        run = paths.run(camera)
        if (run / "run.json").exists():
            _log(f"[demo] run {run}: cached", quiet)
            continue
        info = run_map(paths.sequence(camera), run, params, overwrite=True, workers=workers, progress=not quiet)
        _log(f"[demo] mapped {run}: {info['landmarks']} landmarks from {info['tracks']} tracks "
             f"in {info['total_s']:.1f} s", quiet)
    if not (paths.match / "match.json").exists():
        map_a, map_b = paths.run("nadir") / "map.vmap", paths.run("oblique") / "map.vmap"
        if asset_match_usable(ASSETS / "match", map_a, map_b, params):
            _install_asset_match(paths, quiet)
        else:
            _log("[demo] matching all submap pairs (several minutes on 2 cores; cached for the next run)", quiet)
            info = run_match(paths.run("nadir"), paths.run("oblique"), paths.match, params, overwrite=True,
                             workers=workers, progress=not quiet)
            _log(f"[demo] matched {info['n_pairs']} submap pairs in {info['wall_s']:.1f} s", quiet)
    else:
        _log(f"[demo] match {paths.match}: cached", quiet)
    if not paths.evaluation.exists():
        res = run_evaluate(paths.match, paths.evaluation, paths.match / "pr.png")
        r = res["recall_at_precision"]
        _log(f"[demo] evaluated: recall at 100/90/80 % precision {r['100']:.2f} / {r['90']:.2f} / {r['80']:.2f} "
             f"({res['n_relevant']} relevant of {res['n_pairs']} pairs)", quiet)
    return paths


def _install_asset_match(paths: DemoPaths, quiet: bool) -> None:
    """Copy the shipped search result, pointing it at this machine's runs."""
    src = ASSETS / "match"
    with atomic_directory(paths.match, overwrite=True) as tmp:
        for name in ("pairs.npz", "submaps.npz"):
            shutil.copyfile(src / name, tmp / name)
        info = json.loads((src / "match.json").read_text(encoding="utf-8"))
        info.update(run_a=str(paths.run("nadir").resolve()), run_b=str(paths.run("oblique").resolve()),
                    from_assets=True)
        atomic_write_text(tmp / "match.json", json.dumps(info, indent=2) + "\n")
    _log(f"[demo] match {paths.match}: taken from assets/demo (made from identical maps and parameters)", quiet)


def export_asset(paths: DemoPaths, params: VistaParams, out: Path = ASSETS) -> None:
    """Write the demo's search result to ``assets/demo`` with the digests of its inputs."""
    with atomic_directory(out / "match", overwrite=True) as tmp:
        for name in ("pairs.npz", "submaps.npz", "match.json"):
            shutil.copyfile(paths.match / name, tmp / name)
        meta = {"map_a_sha256": map_digest(paths.run("nadir") / "map.vmap"),
                "map_b_sha256": map_digest(paths.run("oblique") / "map.vmap"), "params": to_dict(params),
                "search_code_sha256": search_code_digest()}
        atomic_write_text(tmp / "inputs.json", json.dumps(meta, indent=2) + "\n")
