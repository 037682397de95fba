"""An experiment's steps, each writing its own folder under DIR and skipped when that folder is complete::

    DIR/sequences/NAME/              simulated flights (`vista simulate`)
    DIR/runs/NAME-PROMPT/            maps (`vista map`, the default tracker with that prompt)
    DIR/matches/COND-sK-METHOD/      searches + evaluation.json + labels.npz (per pair: |S|, pruned,
                                     correct, relevant under every protocol), localisation inside
    DIR/orb/COND-sK/                 the ORB + RANSAC baseline

Every step is pure and single-threaded enough to run as a Dask task (``DaskSteps``).
"""

from __future__ import annotations

import io
import json
import time
import uuid
from pathlib import Path

import numpy as np

from vista_core.baselines.orb_ransac import OrbParams, run_orb
from vista_core.baselines.sos_match import SosParams, id_order_submaps, sos_search
from vista_core.data.files import atomic_write_bytes, atomic_write_text
from vista_core.evaluation.protocol import evaluate_labelled
from vista_core.experiments.model import ASSOCIATION_K, METHOD_LABELS, PREFILTER_K, PROTOCOLS, Condition, Flight
from vista_core.mapping.runs import load_run, run_map
from vista_core.matching.match_files import load_match, save_run_match, search_runs
from vista_core.params import VistaParams
from vista_core.runtime.cluster import cluster_failure
from vista_core.simulation.simulate import SimulationConfig, simulate


def log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[experiment] {msg}", flush=True)


def prompt_of(method: str) -> str:
    """The tracker prompt whose maps ``method`` searches."""
    return {"vista-box": "box", "vista-point": "point"}.get(method, "mask")


def run_dir(out: Path, flight: Flight, prompt: str) -> Path:
    return out / "runs" / f"{flight.name}-{prompt}"


def match_folder(out: Path, cond: Condition, k: int, method: str) -> Path:
    return out / "matches" / f"{cond.slug}-s{k}-{method}"


def orb_folder(out: Path, cond: Condition, k: int) -> Path:
    return out / "orb" / f"{cond.slug}-s{k}"


def simulation_config(flight: Flight, workers: int = 1) -> SimulationConfig:
    return SimulationConfig(scene=flight.scene, camera=flight.camera, trajectory=flight.trajectory,
                            season=flight.season, seed=flight.seed, world_seed=flight.world_seed,
                            frames=flight.frames, odom_frame=flight.odom_frame, coverage=flight.coverage,
                            workers=workers)


def simulate_step(out: str | Path, flight: Flight) -> str:
    """Simulate one flight into DIR/sequences/NAME (if missing); the folder."""
    root = Path(out) / "sequences" / flight.name
    if not (root / "simulation.json").exists():
        simulate(simulation_config(flight), root, overwrite=True, progress=False)
    return str(root)


def map_step(out: str | Path, flight: Flight, prompt: str, params: VistaParams) -> str:
    """Map one simulated flight with one prompt ("gt": the groundtruth tracker) into DIR/runs (if missing)."""
    run = run_dir(Path(out), flight, prompt)
    if not (run / "run.json").exists():
        run_map(Path(out) / "sequences" / flight.name, run, params, "groundtruth" if prompt == "gt" else "auto",
                overwrite=True, workers=1, progress=False)
    return str(run)


def simulate_and_map(_shared, job: tuple) -> str:
    """One flight: simulate (if missing), then map with each prompt (if missing)."""
    out, flight, prompts, params_by_prompt = job
    simulate_step(out, flight)
    for prompt in prompts:
        map_step(out, flight, prompt, params_by_prompt[prompt])
    return flight.name


def method_params(method: str, params: VistaParams) -> VistaParams:
    """The parameters ``method`` searches with (before SOS-Match's own size term)."""
    if method == "vista-size":
        return params.replace(clipper={"size_weighting": "geometric", "min_size_ratio": 0.5})
    if method == "vista-prefilter":
        return params.replace(search={"prefilter_top_k": PREFILTER_K})
    if method == "vista-topk":
        return params.replace(association={"top_k": ASSOCIATION_K})
    return params


def match(out: Path, cond: Condition, k: int, method: str, workers: int, quiet: bool, cluster=None) -> Path:
    """Search + evaluation of one flight pair with one method (skipped when its folder is complete)."""
    folder = match_folder(out, cond, k, method)
    if (folder / "labels.npz").exists():
        return folder
    search_s = match_search(out, cond, k, method, workers, cluster)
    ev = match_evaluate(str(out), cond, k, method, search_s)
    log(f"{cond.name}, flight pair {k}: {METHOD_LABELS[method]} in {ev['wall_s']:.0f} s "
        f"({ev['n_pairs']} pairs, localisation {ev['localization']['status']})", quiet)
    return folder


def match_search(out: Path, cond: Condition, k: int, method: str, workers: int, cluster=None) -> float:
    """The search of one flight pair with one method into its folder (kept when already there); its seconds.

    ``cluster``: an open executor whose workers run the submap pairs (the SOS-Match search always
    runs here, on ``workers`` threads)."""
    fa, fb = cond.flights(k)
    folder = match_folder(out, cond, k, method)
    if (folder / "match.json").exists():  # searched before the evaluation was interrupted
        return float(json.loads((folder / "match.json").read_text(encoding="utf-8")).get("wall_s", 0.0))
    params = method_params(method, cond.params())
    prompt = prompt_of(method)
    ra, rb = load_run(run_dir(out, fa, prompt)), load_run(run_dir(out, fb, prompt))
    t0 = time.perf_counter()
    if method == "sos-match":
        sos = SosParams()
        res = sos_search(ra, rb, params, sos, workers, progress=False)
        params = sos.search_params(params)
    else:
        submaps = (id_order_submaps(ra, params), id_order_submaps(rb, params)) if method == "id-order" else None
        res = search_runs(ra, rb, params, workers, cluster=cluster, submaps=submaps)
    save_run_match(res, ra.root, rb.root, params, folder, overwrite=True,
                   extra={"method": method, "condition": cond.name, "flight_pair": k})
    return time.perf_counter() - t0


def match_evaluate(out: str, cond: Condition, k: int, method: str, search_s: float) -> dict:
    """Evaluation (with the map-level localisation) and labels of a searched flight pair; evaluation.json's content.

    Pure and single-threaded enough to run as a Dask task; labels.npz, written last, marks the step done."""
    out = Path(out)
    fa, fb = cond.flights(k)
    folder = match_folder(out, cond, k, method)
    params = method_params(method, cond.params())
    if method == "sos-match":
        params = SosParams().search_params(params)
    prompt = prompt_of(method)
    ra, rb = load_run(run_dir(out, fa, prompt)), load_run(run_dir(out, fb, prompt))
    t0 = time.perf_counter()
    found = load_match(folder)
    ev, pair_labels = evaluate_labelled(found, ra, rb, params.evaluation, params)
    ev["wall_s"] = round(search_s + time.perf_counter() - t0, 2)
    labels = {"size": found.pairs.size, "pruned": found.pairs.pruned, "correct": pair_labels["correct"],
              **{f"relevant_{protocol}": pair_labels[f"relevant_{protocol}"] for protocol in PROTOCOLS}}
    top = found.pairs.ranked(10)
    ev["top"] = {"k": int(len(top)), "correct": int(labels["correct"][top].sum()),
                 "first_correct": bool(labels["correct"][top[0]]) if len(top) else False}
    atomic_write_text(folder / "evaluation.json", json.dumps(ev, indent=2) + "\n")
    buf = io.BytesIO()
    np.savez_compressed(buf, **labels)
    atomic_write_bytes(folder / "labels.npz", buf.getvalue())  # last: its presence marks the step done
    return ev


def orb(out: Path, cond: Condition, k: int, workers: int, quiet: bool) -> Path:
    """The ORB + RANSAC baseline of one flight pair (skipped when its folder is complete)."""
    fa, fb = cond.flights(k)
    folder = orb_folder(out, cond, k)
    if not (folder / "wall.json").exists():
        t0 = time.perf_counter()
        run_orb(out / "sequences" / fa.name, out / "sequences" / fb.name, folder, OrbParams(),
                cond.params().evaluation, workers, progress=False, overwrite=True)
        wall = round(time.perf_counter() - t0, 2)
        atomic_write_text(folder / "wall.json", json.dumps({"wall_s": wall}) + "\n")
        log(f"{cond.name}, flight pair {k}: ORB + RANSAC in {wall:.0f} s", quiet)
    return folder


# ----------------------------------------------------------------------------- the steps as Dask tasks

def _single_threaded() -> None:
    """A step run as a Dask task keeps to one core: the worker's threads are its share of the machine
    (BLAS and OpenMP pools are held to 1 by the worker's environment, see cluster.worker_environment)."""
    import cv2
    import numba  # lazy: numba stays off the import path until a task runs on a worker
    cv2.setNumThreads(1)
    numba.set_num_threads(1)


def task_simulate(out: str, flight: Flight) -> str:
    _single_threaded()
    return simulate_step(out, flight)


def task_map(out: str, flight: Flight, prompt: str, params: VistaParams, _simulated: str) -> str:
    """``_simulated``: the simulate task's future, passed so that Dask runs this after it."""
    _single_threaded()
    return map_step(out, flight, prompt, params)


def task_orb(out: str, cond: Condition, k: int, *_simulated: str) -> str:
    _single_threaded()
    return str(orb(Path(out), cond, k, 1, True))


def task_evaluate(out: str, cond: Condition, k: int, method: str, search_s: float, *_mapped: str) -> dict:
    """Localisation and evaluation of a search, after its maps' tasks (``_mapped``)."""
    _single_threaded()
    return match_evaluate(out, cond, k, method, search_s)


class DaskSteps:
    """An experiment's steps as Dask tasks with their dependencies (simulate -> map per flight; a search's
    localisation and evaluation after it), the futures passed as arguments. Every step is pure and skips
    what is on disk, so a task Dask runs again after its worker died writes the same folder."""

    def __init__(self, executor) -> None:
        executor.check_workers()
        self.executor = executor
        self.client = executor.client
        self.token = uuid.uuid4().hex[:8]
        self.futures: list = []
        self.simulated: dict[Flight, object] = {}
        self.mapped: dict[tuple[Flight, str], object] = {}

    def submit(self, fn, *args, key: str):
        fut = self.client.submit(fn, *args, key=f"vista-{key}-{self.token}", pure=False)
        self.futures.append(fut)
        return fut

    def result(self, fut):
        """A task's result; a lost cluster as a ClusterError, a step's own error as it was raised."""
        try:
            return fut.result()
        except Exception as exc:
            failure = cluster_failure(exc, self.executor.label)
            if failure is None:
                raise
            raise failure from None

    def flights(self, jobs: list[tuple]) -> None:
        """Simulate and map tasks for ``simulate_and_map``'s jobs."""
        for out, flight, prompts, params_by_prompt in jobs:
            if flight not in self.simulated:
                self.simulated[flight] = self.submit(task_simulate, out, flight, key=f"simulate-{flight.name}")
            for prompt in prompts:
                if (flight, prompt) not in self.mapped:
                    self.mapped[(flight, prompt)] = self.submit(task_map, out, flight, prompt, params_by_prompt[prompt],
                                                                self.simulated[flight],
                                                                key=f"map-{flight.name}-{prompt}")

    def close(self) -> None:
        """Nothing of this experiment is left running on the cluster."""
        self.client.cancel([f for f in self.futures if not f.done()])
