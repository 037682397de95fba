"""The demo pipeline: the default pair (highbay-1 nadir and oblique), simulated, mapped, matched, evaluated.

Every stage's output is kept under DATA and reused on the next run. The repository ships what
the demo shows in ``assets/demo/``: both runs (maps and tracks, without the tracker's label
images) and their all-to-all match. When DATA holds no runs of its own and the parameters are
the shipped ones, ``prepare`` renders the two sequences (images and ground truth, which are too
large to ship) and takes the runs and the match from the assets: no tracking, mapping or search,
whatever library versions this machine has. ``fresh`` rebuilds everything from the simulator.

::

    assets/demo/
      demo.json                       what was shipped: parameters, counts, library versions
      runs/highbay-1-<camera>/        run.json (sequence: ../../highbay-1-<camera>), map.vmap, tracks.npz
      match/                          pairs.npz, submaps.npz, match.json
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from vista_core.data.files import atomic_directory, atomic_write_text
from vista_core.evaluation.protocol import run_evaluate
from vista_core.mapping.runs import run_map
from vista_core.matching.match_files import run_match
from vista_core.params import VistaParams, to_dict
from vista_core.simulation.simulate import SimulationConfig, simulate

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "demo"
SEQUENCES = (("nadir", "lawnmower"), ("oblique", "loop"))
RUN_FILES = ("run.json", "map.vmap", "tracks.npz")
MATCH_FILES = ("pairs.npz", "submaps.npz", "match.json")
# the libraries whose versions change the numbers, recorded with the shipped demo
RESULT_LIBRARIES = ("numpy", "scipy", "opencv-python-headless", "gtsam", "numba", "trimesh", "embreex")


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


def shipped_demo(assets: Path, params: VistaParams) -> str | None:
    """Why the shipped demo in ``assets`` cannot be served with ``params``, or None when it can."""
    try:
        meta = json.loads((assets / "demo.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return f"{assets / 'demo.json'}: {exc.strerror if isinstance(exc, OSError) else exc}"
    missing = [p for p in ([assets / "runs" / f"highbay-1-{c}" / n for c, _ in SEQUENCES for n in RUN_FILES]
                           + [assets / "match" / n for n in MATCH_FILES]) if not p.is_file()]
    if missing:
        return f"{missing[0]}: missing"
    if not isinstance(meta, dict) or meta.get("params") != to_dict(params):
        return "it was made with other parameters"
    return None


def _own_run(run: Path) -> bool:
    """Whether ``run`` is a run made on this machine (not one installed from the assets)."""
    try:
        return not json.loads((run / "run.json").read_text(encoding="utf-8")).get("from_assets", False)
    except (OSError, ValueError):
        return run.exists()


def prepare(data: str | Path = "data", params: VistaParams | None = None, fresh: bool = False,
            quiet: bool = False, workers: int = 0, assets: Path = ASSETS) -> DemoPaths:
    """Make (or reuse) the demo's sequences, runs, match and evaluation under ``data``: the shipped runs
    and match from ``assets`` unless ``fresh``, other parameters, or runs of this machine's own are there."""
    params = params or VistaParams()
    paths = DemoPaths(Path(data))
    if fresh and paths.data.exists():
        for p in [paths.sequence(c) for c, _ in SEQUENCES] + [paths.run(c) for c, _ in SEQUENCES] + [paths.match]:
            shutil.rmtree(p, ignore_errors=True)
    why_not = "--fresh" if fresh else shipped_demo(assets, params)
    if why_not is None and any(_own_run(paths.run(c)) for c, _ in SEQUENCES):
        why_not = f"{paths.data / 'runs'} holds runs made here"
    _simulate(paths, quiet, workers)
    if why_not is None:
        _install_shipped(paths, assets, quiet)
    else:
        _log(f"[demo] not serving the shipped demo ({why_not}): building it from the sequences", quiet)
        _build(paths, params, quiet, workers)
    if not paths.evaluation.exists():
        res = run_evaluate(paths.match, paths.evaluation, paths.match / "pr.png")
        r = res["recall_at_precision"]
        _log(f"[demo] evaluated: recall at 100/90/80 % precision {r['100']:.2f} / {r['90']:.2f} / {r['80']:.2f} "
             f"({res['n_relevant']} relevant of {res['n_pairs']} pairs)", quiet)
    return paths


def _simulate(paths: DemoPaths, quiet: bool, workers: int) -> None:
    """Render the two sequences unless cached: the inspector needs their frames and ground truth."""
    for camera, trajectory in SEQUENCES:
        seq = paths.sequence(camera)
        if (seq / "simulation.json").exists():
            _log(f"[demo] sequence {seq}: cached", quiet)
            continue
        t0 = time.perf_counter()
        res = simulate(SimulationConfig(scene="highbay-1", camera=camera, trajectory=trajectory, workers=workers),
                       seq, overwrite=True, progress=not quiet)
        _log(f"[demo] simulated {seq}: {res.frames} frames in {time.perf_counter() - t0:.1f} s", quiet)


def _build(paths: DemoPaths, params: VistaParams, quiet: bool, workers: int) -> None:
    """Track, map and match here (each stage unless cached)."""
    for camera, _ in SEQUENCES:
        run = paths.run(camera)
        if (run / "run.json").exists() and _own_run(run):
            _log(f"[demo] run {run}: cached", quiet)
            continue
        shutil.rmtree(paths.match, ignore_errors=True)  # a match of other runs
        info = run_map(paths.sequence(camera), run, params, overwrite=True, workers=workers, progress=not quiet)
        _log(f"[demo] mapped {run}: {info['landmarks']} landmarks from {info['tracks']} tracks "
             f"in {info['total_s']:.1f} s", quiet)
    if (paths.match / "match.json").exists():
        _log(f"[demo] match {paths.match}: cached", quiet)
        return
    _log("[demo] matching all submap pairs (several minutes on 2 cores; cached for the next run)", quiet)
    info = run_match(paths.run("nadir"), paths.run("oblique"), paths.match, params, overwrite=True,
                     workers=workers, progress=not quiet)
    _log(f"[demo] matched {info['n_pairs']} submap pairs in {info['wall_s']:.1f} s", quiet)


def _install_shipped(paths: DemoPaths, assets: Path, quiet: bool) -> None:
    """Copy the shipped runs and match under ``paths`` (those already there are kept)."""
    if all((paths.run(c) / "run.json").exists() for c, _ in SEQUENCES) and (paths.match / "match.json").exists():
        _log(f"[demo] runs and match: the shipped demo, cached under {paths.data}", quiet)
        return
    for camera, _ in SEQUENCES:
        run = paths.run(camera)
        if (run / "run.json").exists():
            continue
        shutil.rmtree(paths.match, ignore_errors=True)
        with atomic_directory(run, overwrite=True) as tmp:
            for name in RUN_FILES:
                shutil.copyfile(assets / "runs" / run.name / name, tmp / name)
    if not (paths.match / "match.json").exists():
        with atomic_directory(paths.match, overwrite=True) as tmp:
            for name in MATCH_FILES[:-1]:
                shutil.copyfile(assets / "match" / name, tmp / name)
            info = json.loads((assets / "match" / "match.json").read_text(encoding="utf-8"))
            info.update(run_a=str(paths.run("nadir").resolve()), run_b=str(paths.run("oblique").resolve()),
                        from_assets=True)
            atomic_write_text(tmp / "match.json", json.dumps(info, indent=2) + "\n")
    _log(f"[demo] runs and match: the shipped demo ({assets}), no tracking, mapping or search", quiet)


def export_demo(paths: DemoPaths, params: VistaParams, out: Path = ASSETS) -> Path:
    """Write the demo's runs (maps and tracks) and match to ``out``, servable by ``prepare`` on any machine."""
    counts = {}
    with atomic_directory(out, overwrite=True) as tmp:
        for camera, _ in SEQUENCES:
            src, dst = paths.run(camera), tmp / "runs" / paths.run(camera).name
            dst.mkdir(parents=True)
            info = json.loads((src / "run.json").read_text(encoding="utf-8"))
            info.update(sequence=f"../../{paths.sequence(camera).name}", from_assets=True)
            atomic_write_text(dst / "run.json", json.dumps(info, indent=2) + "\n")
            for name in RUN_FILES[1:]:
                shutil.copyfile(src / name, dst / name)
            counts[camera] = {"landmarks": info.get("landmarks"), "tracks": info.get("tracks")}
        (tmp / "match").mkdir()
        for name in MATCH_FILES:
            shutil.copyfile(paths.match / name, tmp / "match" / name)
        meta = {"what": "the runs and match `vista demo` serves (see vista_core/experiments/demo.py)",
                "params": to_dict(params), "runs": counts,
                "made_with": {lib: _version(lib) for lib in RESULT_LIBRARIES}}
        atomic_write_text(tmp / "demo.json", json.dumps(meta, indent=2) + "\n")
    return out


def _version(library: str) -> str | None:
    try:
        return metadata.version(library)
    except metadata.PackageNotFoundError:
        return None
