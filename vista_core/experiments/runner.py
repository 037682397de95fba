"""``vista experiment NAME --out DIR``: the paper's tables on the simulated world, over many flight pairs.

An experiment is a list of conditions (two flight templates and a parameter preset) run
over ``seeds`` independent flight pairs each: pair k flies A with seed k and B with seed
k + 1000 (another path noise, drift, sensor noise and, with ``random`` odometry frames,
another frame). Non-overlapping conditions fly B over another world (world seed + k + 100):
every answer there is a false localisation. Methods:

    vista        the paper's method (geometric windows, plain consistency)
    vista-size   VISTA with the object-size term (sizes from the maps, ``clipper.size_weighting``)
    vista-prefilter  VISTA with the approximate prefilter (``search.prefilter_top_k`` = PREFILTER_K)
    vista-box, vista-point   the ablation's prompts
    id-order     SOS-Match's id-ordered submaps with VISTA's plain consistency
    sos-match    SOS-Match style: id-ordered submaps and the size term
    orb          ORB + RANSAC keyframe matching (its own camera-footprint protocol)

Every step writes its own folder under DIR and is skipped when that folder exists, so an
interrupted run resumes where it stopped; the result tables are written after every
condition::

    DIR/sequences/NAME/              simulated flights (`vista simulate`)
    DIR/runs/NAME-PROMPT/            maps (`vista map`, the default tracker with that prompt)
    DIR/matches/COND-sK-METHOD/      searches + evaluation.json + labels.npz (per pair: |S|, pruned,
                                     correct, relevant under every protocol), localisation inside
    DIR/orb/COND-sK/                 the ORB + RANSAC baseline
    DIR/results-NAME.json, .md, pr-NAME-COND.png

Flights and maps are made in parallel (one process per flight); searches then use every
core in turn. Figures per condition and method: R@100/90/80 pooled over all flight pairs
(the pairs of every flight pair put together, one curve), with the total of relevant
pairs, under each relevance protocol; map-level success (``vista localize``'s answer
within the evaluation's localisation limits) with a Wilson 95 % interval; the median
localisation error; false localisations where the maps do not overlap.
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vista_core.errors import VistaError
from vista_core.params import VistaParams, preset

SEED_OFFSET_B = 1000
WORLD_OFFSET = 100
METHODS = ("vista", "vista-size", "vista-prefilter", "vista-box", "vista-point", "id-order", "sos-match", "orb")
PREFILTER_K = 10  # candidates of B per submap of A: about 10 % of B's windows indoors, a quarter in the forest
METHOD_LABELS = {"vista": "VISTA", "vista-size": "VISTA + size term", "vista-prefilter": f"VISTA, prefilter K = {PREFILTER_K}",
                 "vista-box": "VISTA, box prompts",
                 "vista-point": "VISTA, point prompts", "id-order": "VISTA, id-ordered submaps",
                 "sos-match": "SOS-Match (style)", "orb": "ORB + RANSAC"}
PROTOCOLS = ("hull_iou", "shared_objects", "center_distance")

# The paper's published figures (recall at 100/90/80 % precision, %) for reference, never measured here.
PAPER = {
    "highbay-1 nadir/oblique": {"SOS-Match": (None, 0.4, 0.8), "ORB + RANSAC": (None, 0.2, 4.0),
                                "AnyLoc": (0.03, 1.0, 5.0), "SuperPoint + SuperGlue": (0.1, 11.0, 18.0),
                                "LoFTR": (0.3, 3.0, 4.0), "VISTA": (33.3, 33.3, 40.1)},
    "highbay-1 nadir/nadir": {"VISTA": (83.5, 88.6, 88.6)},
    "summer-1 vs summer-2": {"SOS-Match": (25.6, 62.9, 62.9), "ORB + RANSAC": (46.9, 55.9, 57.3),
                             "AnyLoc": (0.0, 2.9, 11.7), "SuperPoint + SuperGlue": (52.8, 60.3, 61.3),
                             "LoFTR": (3.2, 4.1, 4.5), "VISTA": (68.6, 75.8, 77.2)},
    "winter-1 vs winter-2": {"SOS-Match": (12.4, 45.4, 46.5), "ORB + RANSAC": (9.9, 15.5, 16.5),
                             "AnyLoc": (0.0, 0.03, 0.06), "SuperPoint + SuperGlue": (62.6, 66.9, 67.5),
                             "LoFTR": (3.2, 4.1, 4.5), "VISTA": (67.9, 75.2, 77.0)},
    "early-spring vs late-spring": {"SOS-Match": (17.5, 31.0, 33.9), "ORB + RANSAC": (11.1, 24.5, 26.6),
                                    "AnyLoc": (0.0, 1.7, 3.8), "SuperPoint + SuperGlue": (22.4, 28.0, 29.1),
                                    "LoFTR": (3.2, 4.1, 4.5), "VISTA": (58.8, 76.5, 76.5)},
    "late-spring vs summer-2": {"SOS-Match": (12.7, 20.9, 23.5), "ORB + RANSAC": (1.2, 2.4, 2.8),
                                "AnyLoc": (0.0, 0.9, 1.8), "SuperPoint + SuperGlue": (17.8, 28.5, 30.5),
                                "LoFTR": (3.2, 4.1, 4.5), "VISTA": (60.0, 71.0, 73.3)},
}
PAPER_COST = {"SOS-Match": (0.62, 5.24, 1.37), "ORB + RANSAC": (101.4, 4663.3, 15.3), "AnyLoc": (708.6, 0.12, 0.003),
              "SuperPoint + SuperGlue": (1811.0, 67.22, 0.72), "LoFTR": (1102.3, 245.58, 0.08),
              "VISTA": (0.59, 1.08, 0.67)}  # map size (MB), runtime per comparison (s), std (s)


class ExperimentError(VistaError):
    """An experiment cannot run as asked; the message says why."""


@dataclass(frozen=True)
class Flight:
    """A simulated flight of the benchmark."""

    scene: str
    camera: str = "nadir"
    trajectory: str = "lawnmower"
    season: str | None = None
    seed: int = 0
    world_seed: int = 0
    frames: int | None = None
    odom_frame: str = "random"
    coverage: float = 1.0

    @property
    def name(self) -> str:
        parts = [self.scene, self.season, self.camera, self.trajectory, f"s{self.seed}",
                 f"w{self.world_seed}" if self.world_seed else None, f"f{self.frames}" if self.frames else None,
                 f"c{round(100 * self.coverage)}" if self.coverage < 1 else None,
                 "takeoff" if self.odom_frame == "takeoff" else None]
        return "-".join(p for p in parts if p)

    def config(self, workers: int = 1):
        from vista_core.simulation.simulate import SimulationConfig
        return SimulationConfig(scene=self.scene, camera=self.camera, trajectory=self.trajectory, season=self.season,
                                seed=self.seed, world_seed=self.world_seed, frames=self.frames,
                                odom_frame=self.odom_frame, coverage=self.coverage, workers=workers)


@dataclass(frozen=True)
class Condition:
    name: str                 # e.g. "highbay-1 nadir/oblique"
    a: Flight                 # templates: flight pair k gets seeds k and k + SEED_OFFSET_B
    b: Flight
    preset: str = "exp1"
    methods: tuple[str, ...] = ("vista", "sos-match", "orb")
    overlapping: bool = True  # False: B flies over another world; every answer is false
    overrides: tuple = ()     # ((section, field, value), ...) over the preset

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in self.name.replace("/", "-"))

    def params(self) -> VistaParams:
        changes: dict = {}
        for section, key, value in self.overrides:
            changes.setdefault(section, {})[key] = value
        return preset(self.preset).replace(**changes) if changes else preset(self.preset)

    def flights(self, k: int) -> tuple[Flight, Flight]:
        a = replace(self.a, seed=self.a.seed + k)
        b = replace(self.b, seed=self.b.seed + k + SEED_OFFSET_B)
        if not self.overlapping:
            b = replace(b, world_seed=self.b.world_seed + WORLD_OFFSET + k)
        return a, b


@dataclass(frozen=True)
class FleetCase:
    """Many flights over one world, put in one frame by ``vista fleet`` (the ``fleet`` experiment)."""

    name: str
    flights: tuple[Flight, ...]
    preset: str = "exp1"
    overrides: tuple = ()     # ((section, field, value), ...) over the preset
    tracker: str = "auto"     # or "groundtruth": tracks from the simulated masks (the back end alone)

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in self.name.replace("/", "-"))

    @property
    def prompt(self) -> str:
        """The run folders' suffix: the tracker's prompt, or "gt" for the groundtruth tracker."""
        return "gt" if self.tracker == "groundtruth" else "mask"

    def params(self) -> VistaParams:
        changes: dict = {}
        for section, key, value in self.overrides:
            changes.setdefault(section, {})[key] = value
        return preset(self.preset).replace(**changes) if changes else preset(self.preset)


@dataclass(frozen=True)
class Experiment:
    name: str
    conditions: tuple[Condition, ...]
    seeds: int = 10
    tables: tuple[str, ...] = ("localization", "recall", "cost")
    note: str = ""
    fleets: tuple[FleetCase, ...] = ()  # a fleet experiment: these instead of conditions


# shorter flights over the middle of each world than the defaults, for the two-hour budget (docs/RESULTS.md)
HIGHBAY_FRAMES = 150
FOREST_FRAMES = 200
COVERAGE = 0.6


def _highbay_conditions(frames: int = HIGHBAY_FRAMES) -> tuple[Condition, ...]:
    nadir = Flight("highbay-1", "nadir", "lawnmower", frames=frames, coverage=COVERAGE)
    oblique = Flight("highbay-1", "oblique", "loop", frames=frames, coverage=COVERAGE)
    take = lambda f: replace(f, odom_frame="takeoff")  # noqa: E731
    methods = ("vista", "vista-prefilter", "sos-match", "orb")
    return (Condition("highbay-1 nadir/nadir", nadir, nadir, methods=methods),
            Condition("highbay-1 nadir/oblique", nadir, oblique, methods=methods),
            Condition("highbay-1 nadir/oblique, takeoff frames", take(nadir), take(oblique), methods=methods),
            # the same flights with the window grid on the (shared) odometry frame: windows coincide
            Condition("highbay-1 nadir/oblique, takeoff frames, grid on the frame", take(nadir), take(oblique),
                      methods=("vista",), overrides=(("submaps", "grid_origin", "frame"),)),
            Condition("highbay-1, maps that do not overlap", nadir, nadir,
                      methods=("vista", "vista-prefilter", "sos-match"), overlapping=False))


def _season(a: str, b: str, frames: int = FOREST_FRAMES) -> Condition:
    return Condition(f"{a} vs {b}", Flight("forest", "nadir", "lawnmower", a, frames=frames, coverage=COVERAGE),
                     Flight("forest", "nadir", "lawnmower", b, frames=frames, coverage=COVERAGE), "forest",
                     ("vista", "vista-size", "vista-prefilter", "id-order", "sos-match", "orb"))


SEASON_PAIRS = (("summer-1", "summer-2"), ("winter-1", "winter-2"), ("early-spring", "late-spring"),
                ("late-spring", "summer-2"))

EXPERIMENTS: dict[str, Experiment] = {
    "highbay": Experiment("highbay", _highbay_conditions()),
    "seasons": Experiment("seasons", tuple(_season(a, b) for a, b in SEASON_PAIRS)
                          + (Condition("forest, maps that do not overlap",
                                       Flight("forest", "nadir", "lawnmower", "summer-1", frames=FOREST_FRAMES,
                                              coverage=COVERAGE),
                                       Flight("forest", "nadir", "lawnmower", "summer-2", frames=FOREST_FRAMES,
                                              coverage=COVERAGE),
                                       "forest", ("vista", "vista-prefilter", "sos-match"), overlapping=False),)),
    "ablation": Experiment("ablation", (Condition("highbay-1 nadir/oblique",
                                                  Flight("highbay-1", frames=HIGHBAY_FRAMES, coverage=COVERAGE),
                                                  Flight("highbay-1", "oblique", "loop", frames=HIGHBAY_FRAMES,
                                                         coverage=COVERAGE),
                                                  methods=("vista", "vista-box", "vista-point", "id-order",
                                                           "vista-size")),),
                           seeds=3, tables=("ablation", "recall")),
    # small versions of every table, for the tests: short flights over the hall's middle, small submaps, two pairs
    "quick": Experiment("quick", (
        Condition("highbay-1 nadir/nadir", Flight("highbay-1", frames=40, coverage=0.3),
                  Flight("highbay-1", frames=40, coverage=0.3), methods=("vista", "vista-size", "sos-match", "orb"),
                  overrides=(("submaps", "max_landmarks", 12),)),
        Condition("highbay-1, maps that do not overlap", Flight("highbay-1", frames=40, coverage=0.3),
                  Flight("highbay-1", frames=40, coverage=0.3), methods=("vista",), overlapping=False,
                  overrides=(("submaps", "max_landmarks", 12),))),
        seeds=2, tables=("localization", "recall", "ablation", "cost")),
}


def _fleet_cases(frames_h: int = HIGHBAY_FRAMES, frames_f: int = FOREST_FRAMES) -> tuple[FleetCase, ...]:
    """highbay-1 seen by 3 nadir and 3 oblique flights; the forest in 6 seasons (summer, winter, spring)."""
    h = lambda cam, traj, seed: Flight("highbay-1", cam, traj, seed=seed, frames=frames_h, coverage=COVERAGE)  # noqa: E731
    highbay = FleetCase("highbay-1, 3 nadir + 3 oblique",
                        (h("nadir", "lawnmower", 0), h("nadir", "lawnmower-cross", 1), h("nadir", "lawnmower", 2),
                         h("oblique", "loop", 3), h("oblique", "random", 4), h("oblique", "loop", 5)))
    forest = FleetCase("forest, 6 maps over 3 seasons",
                       tuple(Flight("forest", "nadir", "lawnmower", season, seed=k, frames=frames_f, coverage=COVERAGE)
                             for k, season in enumerate(("summer-1", "summer-2", "winter-1", "winter-2",
                                                         "early-spring", "late-spring"))), "forest")
    return highbay, forest


EXPERIMENTS["fleet"] = Experiment("fleet", (), seeds=1, tables=("fleet",), fleets=_fleet_cases(),
                                  note="Each world's flights are mapped and put in one frame by `vista fleet`.")
# for the tests: three short groundtruth-tracked highbay flights over the hall's middle, small submaps
EXPERIMENTS["fleet-quick"] = Experiment("fleet-quick", (), seeds=1, tables=("fleet",), fleets=(
    FleetCase("highbay-1, 2 nadir + 1 oblique",
              (Flight("highbay-1", "nadir", "lawnmower", seed=0, frames=40, coverage=0.4),
               Flight("highbay-1", "nadir", "lawnmower-cross", seed=1, frames=40, coverage=0.4),
               Flight("highbay-1", "oblique", "loop", seed=2, frames=40, coverage=0.4)),
              overrides=(("submaps", "max_landmarks", 12),), tracker="groundtruth"),))
EXPERIMENTS["cost"] = replace(EXPERIMENTS["highbay"], name="cost", tables=("cost",))
EXPERIMENTS["all"] = Experiment("all", EXPERIMENTS["highbay"].conditions + EXPERIMENTS["seasons"].conditions)


# ----------------------------------------------------------------------------- steps

def _prompt(method: str) -> str:
    return {"vista-box": "box", "vista-point": "point"}.get(method, "mask")


def _run_dir(out: Path, flight: Flight, prompt: str) -> Path:
    return out / "runs" / f"{flight.name}-{prompt}"


def _simulate_step(out: str | Path, flight: Flight) -> str:
    """Simulate one flight into DIR/sequences/NAME (if missing); the folder."""
    from vista_core.simulation.simulate import simulate
    root = Path(out) / "sequences" / flight.name
    if not (root / "simulation.json").exists():
        simulate(flight.config(workers=1), root, overwrite=True, progress=False)
    return str(root)


def _map_step(out: str | Path, flight: Flight, prompt: str, params: VistaParams) -> str:
    """Map one simulated flight with one prompt ("gt": the groundtruth tracker) into DIR/runs (if missing)."""
    from vista_core.mapping.runs import run_map
    run = _run_dir(Path(out), flight, prompt)
    if not (run / "run.json").exists():
        run_map(Path(out) / "sequences" / flight.name, run, params, "groundtruth" if prompt == "gt" else "auto",
                overwrite=True, workers=1, progress=False)
    return str(run)


def _simulate_and_map(_shared, job: tuple) -> str:
    """One flight: simulate (if missing), then map with each prompt (if missing)."""
    out, flight, prompts, params_by_prompt = job
    _simulate_step(out, flight)
    for prompt in prompts:
        _map_step(out, flight, prompt, params_by_prompt[prompt])
    return flight.name


# ----------------------------------------------------------------------------- steps on a Dask cluster

def _single_threaded() -> None:
    """A step run as a Dask task keeps to one core: the worker's threads are its share of the machine
    (BLAS and OpenMP pools are held to 1 by the worker's environment, see cluster.worker_environment)."""
    import cv2
    import numba
    cv2.setNumThreads(1)
    numba.set_num_threads(1)


def _task_simulate(out: str, flight: Flight) -> str:
    _single_threaded()
    return _simulate_step(out, flight)


def _task_map(out: str, flight: Flight, prompt: str, params: VistaParams, _simulated: str) -> str:
    """``_simulated``: the simulate task's future, passed so that Dask runs this after it."""
    _single_threaded()
    return _map_step(out, flight, prompt, params)


def _task_orb(out: str, cond: Condition, k: int, *_simulated: str) -> str:
    _single_threaded()
    return str(_orb(Path(out), cond, k, 1, True))


def _task_evaluate(out: str, cond: Condition, k: int, method: str, search_s: float, *_mapped: str) -> dict:
    """Localisation and evaluation of a search, after its maps' tasks (``_mapped``)."""
    _single_threaded()
    return _match_evaluate(out, cond, k, method, search_s)


class DaskSteps:
    """An experiment's steps as Dask tasks with their dependencies (simulate -> map per flight; a search's
    localisation and evaluation after it), the futures passed as arguments. Every step is pure and skips
    what is on disk, so a task Dask runs again after its worker died writes the same folder."""

    def __init__(self, executor) -> None:
        import uuid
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
        from vista_core.runtime.cluster import _cluster_failure
        try:
            return fut.result()
        except Exception as exc:
            failure = _cluster_failure(exc, self.executor.label)
            if failure is None:
                raise
            raise failure from None

    def flights(self, jobs: list[tuple]) -> None:
        """Simulate and map tasks for ``_simulate_and_map``'s jobs."""
        for out, flight, prompts, params_by_prompt in jobs:
            if flight not in self.simulated:
                self.simulated[flight] = self.submit(_task_simulate, out, flight, key=f"simulate-{flight.name}")
            for prompt in prompts:
                if (flight, prompt) not in self.mapped:
                    self.mapped[(flight, prompt)] = self.submit(_task_map, out, flight, prompt, params_by_prompt[prompt],
                                                                self.simulated[flight],
                                                                key=f"map-{flight.name}-{prompt}")

    def close(self) -> None:
        """Nothing of this experiment is left running on the cluster."""
        self.client.cancel([f for f in self.futures if not f.done()])


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[experiment] {msg}", flush=True)


def _method_params(method: str, params: VistaParams) -> VistaParams:
    if method == "vista-size":
        return params.replace(clipper={"size_weighting": "geometric", "min_size_ratio": 0.5})
    if method == "vista-prefilter":
        return params.replace(search={"prefilter_top_k": PREFILTER_K})
    return params


def _match_folder(out: Path, cond: Condition, k: int, method: str) -> Path:
    return out / "matches" / f"{cond.slug}-s{k}-{method}"


def _match(out: Path, cond: Condition, k: int, method: str, workers: int, quiet: bool, cluster=None) -> Path:
    """Search + evaluation of one flight pair with one method (skipped when its folder is complete)."""
    folder = _match_folder(out, cond, k, method)
    if (folder / "labels.npz").exists():
        return folder
    search_s = _match_search(out, cond, k, method, workers, cluster)
    ev = _match_evaluate(str(out), cond, k, method, search_s)
    _log(f"{cond.name}, flight pair {k}: {METHOD_LABELS[method]} in {ev['wall_s']:.0f} s "
         f"({ev['n_pairs']} pairs, localisation {ev['localization']['status']})", quiet)
    return folder


def _match_search(out: Path, cond: Condition, k: int, method: str, workers: int, cluster=None) -> float:
    """The search of one flight pair with one method into its folder (kept when already there); its seconds.

    ``cluster``: an open executor whose workers run the submap pairs (the SOS-Match search always
    runs here, on ``workers`` threads)."""
    from vista_core.mapping.runs import load_run
    from vista_core.matching import submaps as submaps_mod
    from vista_core.matching.match_files import save_match
    from vista_core.matching.search import search
    from vista_core.params import to_dict
    fa, fb = cond.flights(k)
    folder = _match_folder(out, cond, k, method)
    if (folder / "match.json").exists():  # searched before the evaluation was interrupted
        return float(json.loads((folder / "match.json").read_text(encoding="utf-8")).get("wall_s", 0.0))
    params = _method_params(method, cond.params())
    prompt = _prompt(method)
    ra, rb = load_run(_run_dir(out, fa, prompt)), load_run(_run_dir(out, fb, prompt))
    t0 = time.perf_counter()
    if method == "sos-match":
        from vista_core.baselines.sos_match import SosParams, sos_search
        sos = SosParams()
        res = sos_search(ra, rb, params, sos, workers, progress=False)
        params = sos.search_params(params)
    else:
        if method == "id-order":
            from vista_core.baselines.sos_match import id_order_submaps
            sa, sb = id_order_submaps(ra, params), id_order_submaps(rb, params)
        else:
            sa = submaps_mod.build(ra.map.mu, params.submaps, ra.camera_tilt_deg)
            sb = submaps_mod.build(rb.map.mu, params.submaps, rb.camera_tilt_deg)
        res = search(ra.map.mu, rb.map.mu, sa, sb, params, workers, progress=False, sizes=(ra.map.sizes, rb.map.sizes),
                     cluster=cluster)
    extra = {"run_a": str(ra.root.resolve()), "run_b": str(rb.root.resolve()), "params": to_dict(params),
             "method": method, "condition": cond.name, "flight_pair": k}
    save_match(res, folder, extra, overwrite=True)
    return time.perf_counter() - t0


def _match_evaluate(out: str, cond: Condition, k: int, method: str, search_s: float) -> dict:
    """Evaluation (with the map-level localisation) and labels of a searched flight pair; evaluation.json's content.

    Pure and single-threaded enough to run as a Dask task; labels.npz, written last, marks the step done."""
    from vista_core.evaluation.protocol import evaluate, pair_correct, pair_relevance, true_transform
    from vista_core.data.files import atomic_write_bytes, atomic_write_text
    from vista_core.mapping.runs import load_run
    from vista_core.matching.match_files import load_match
    out = Path(out)
    fa, fb = cond.flights(k)
    folder = _match_folder(out, cond, k, method)
    params = _method_params(method, cond.params())
    if method == "sos-match":
        from vista_core.baselines.sos_match import SosParams
        params = SosParams().search_params(params)
    prompt = _prompt(method)
    ra, rb = load_run(_run_dir(out, fa, prompt)), load_run(_run_dir(out, fb, prompt))
    t0 = time.perf_counter()
    match = load_match(folder)
    ev = evaluate(match, ra, rb, params.evaluation, params)
    ev["wall_s"] = round(search_s + time.perf_counter() - t0, 2)
    seq_a, seq_b = ra.sequence(), rb.sequence()
    labels = {"size": match.pairs.size, "pruned": match.pairs.pruned,
              "correct": pair_correct(match.pairs, true_transform(seq_a, seq_b), params.evaluation)}
    for protocol in PROTOCOLS:
        labels[f"relevant_{protocol}"] = pair_relevance(match, ra.map.mu, rb.map.mu, seq_a, seq_b,
                                                        params.evaluation, protocol)[1]
    top = match.pairs.ranked(10)
    ev["top"] = {"k": int(len(top)), "correct": int(labels["correct"][top].sum()),
                 "first_correct": bool(labels["correct"][top[0]]) if len(top) else False}
    atomic_write_text(folder / "evaluation.json", json.dumps(ev, indent=2) + "\n")
    buf = io.BytesIO()
    np.savez_compressed(buf, **labels)
    atomic_write_bytes(folder / "labels.npz", buf.getvalue())  # last: its presence marks the step done
    return ev


def _orb(out: Path, cond: Condition, k: int, workers: int, quiet: bool) -> Path:
    from vista_core.baselines.orb_ransac import OrbParams, run_orb
    from vista_core.data.files import atomic_write_text
    fa, fb = cond.flights(k)
    folder = out / "orb" / f"{cond.slug}-s{k}"
    if not (folder / "wall.json").exists():
        t0 = time.perf_counter()
        run_orb(out / "sequences" / fa.name, out / "sequences" / fb.name, folder, OrbParams(),
                cond.params().evaluation, workers, progress=False, overwrite=True)
        wall = round(time.perf_counter() - t0, 2)
        atomic_write_text(folder / "wall.json", json.dumps({"wall_s": wall}) + "\n")
        _log(f"{cond.name}, flight pair {k}: ORB + RANSAC in {wall:.0f} s", quiet)
    return folder


# ----------------------------------------------------------------------------- pooling

def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a proportion (95 % by default)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _recall(curve: list[dict]) -> dict:
    from vista_core.evaluation.protocol import recall_at_precision
    return {str(lv): recall_at_precision(curve, lv / 100) for lv in (100, 90, 80, 50)}


def pool_method(folders: list[Path], orb: bool = False) -> dict:
    """Figures of one method over the flight pairs' folders: pooled curves, localisation, cost."""
    from vista_core.evaluation.protocol import pr_curve
    per_pair = []
    arrays: dict[str, list[np.ndarray]] = {}
    for f in folders:
        if orb:
            res = json.loads((f / "result.json").read_text(encoding="utf-8"))
            with np.load(f / "pairs.npz", allow_pickle=False) as z:
                arrays.setdefault("size", []).append(z["score"])
                arrays.setdefault("pruned", []).append(np.zeros(len(z["score"]), bool))
                arrays.setdefault("correct", []).append(z["correct"])
                arrays.setdefault("relevant_hull_iou", []).append(z["relevant"])
            res["wall_s"] = json.loads((f / "wall.json").read_text(encoding="utf-8"))["wall_s"]
            per_pair.append({"n_pairs": res["n_pairs"], "n_relevant": res["n_relevant"],
                             "recall": _recall(res["pr_curve"]), "time_per_pair_ms": res["time_per_pair_ms"],
                             "map_mb": [res["map_bytes"]["a"] / 1e6, res["map_bytes"]["b"] / 1e6],
                             "wall_s": res["wall_s"]})
            continue
        ev = json.loads((f / "evaluation.json").read_text(encoding="utf-8"))
        with np.load(f / "labels.npz", allow_pickle=False) as z:
            for key in z.files:
                arrays.setdefault(key, []).append(z[key])
        per_pair.append({"n_pairs": ev["n_pairs"], "n_relevant": ev["n_relevant"], "recall": _recall(ev["pr_curve"]),
                         "time_per_pair_ms": ev["time_per_pair_ms"],
                         "map_mb": [ev["map_bytes"]["a"] / 1e6, ev["map_bytes"]["b"] / 1e6],
                         "wall_s": ev.get("wall_s"), "localization": ev.get("localization"), "top": ev.get("top"),
                         "protocols": ev.get("protocols")})
    cat = {k: np.concatenate(v) for k, v in arrays.items()}
    pooled = {}
    curve = []
    for protocol in (("hull_iou",) if orb else PROTOCOLS):
        rel = cat[f"relevant_{protocol}"]
        c = pr_curve(cat["size"], cat["pruned"], cat["correct"], rel)
        pooled[protocol] = {"n_relevant": int(rel.sum()), "recall": _recall(c)}
        if protocol == "hull_iou":
            curve = c
    out = {"flight_pairs": len(folders), "pooled": pooled, "pr_curve": curve, "per_pair": per_pair,
           "n_pairs": int(sum(p["n_pairs"] for p in per_pair)),
           "time_per_pair_ms": float(np.mean([p["time_per_pair_ms"]["mean"] for p in per_pair])) if per_pair else 0.0,
           "map_mb": float(np.mean([np.mean(p["map_mb"]) for p in per_pair])) if per_pair else 0.0,
           "search_wall_s": float(np.mean([p["wall_s"] or 0.0 for p in per_pair])) if per_pair else 0.0}
    locs = [p["localization"] for p in per_pair if p.get("localization")]
    if locs:
        n = len(locs)
        ok = sum(1 for loc in locs if loc["success"])
        answered = [loc for loc in locs if loc["status"] == "localized"]
        errors = [loc["error"] for loc in answered if loc["error"]]
        lo, hi = wilson_interval(ok, n)
        out["localization"] = {
            "n": n, "success": ok, "success_rate": ok / n, "wilson95": [lo, hi],
            "localized": len(answered), "ambiguous": sum(1 for loc in locs if loc["status"] == "ambiguous"),
            "median_translation_error_m": float(np.median([e["translation_m"] for e in errors])) if errors else None,
            "median_yaw_error_deg": float(np.median([e["yaw_deg"] for e in errors])) if errors else None}
    tops = [p["top"] for p in per_pair if p.get("top")]
    if tops:
        out["top"] = {"k": int(sum(t["k"] for t in tops)), "correct": int(sum(t["correct"] for t in tops)),
                      "first_correct": int(sum(t["first_correct"] for t in tops))}
    return out


# ----------------------------------------------------------------------------- the runner

def run_experiment(name: str, out: str | os.PathLike, workers: int = 0, quiet: bool = False,
                   seeds: int | None = None, cluster=None) -> dict:
    """Run experiment ``name`` into ``out`` (resuming what is there); returns results.json's content.

    ``cluster`` (a spec such as "local:2" or "tcp://HOST:PORT", or an open executor): the steps run
    as Dask tasks there (simulate -> map per flight, localise and evaluate after each search) and
    every search's submap pairs in batches over its workers; DIR must then be a folder every
    worker can reach. None (or "local"): as before, processes and threads of this machine.
    """
    from vista_core.runtime.cluster import DaskExecutor, executor_for
    from vista_core.runtime.parallel import worker_count
    if name not in EXPERIMENTS:
        raise ExperimentError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    exp = EXPERIMENTS[name]
    n_seeds = exp.seeds if seeds is None else int(seeds)
    if n_seeds < 1:
        raise ExperimentError("an experiment needs at least one flight pair (--seeds)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = worker_count(workers)
    with executor_for(cluster, workers) as ex:
        steps = DaskSteps(ex) if isinstance(ex, DaskExecutor) else None
        try:
            if exp.fleets:
                return _run_fleets(exp, out, workers, quiet, steps)
            return _run_conditions(exp, n_seeds, out, workers, quiet, steps)
        finally:
            if steps is not None:
                steps.close()


def _run_conditions(exp: Experiment, n_seeds: int, out: Path, workers: int, quiet: bool,
                    steps: DaskSteps | None) -> dict:
    """The conditions x flight pairs x methods of ``exp`` (on ``steps``' cluster when given)."""
    from vista_core.data.files import atomic_write_text
    from vista_core.runtime.parallel import parallel_map
    name = exp.name
    t0 = time.perf_counter()
    needs: dict[Flight, set[str]] = {}
    params_of: dict[Flight, VistaParams] = {}
    for cond in exp.conditions:
        for k in range(n_seeds):
            for flight in cond.flights(k):
                needs.setdefault(flight, set()).update(_prompt(m) for m in cond.methods if m != "orb")
                params_of[flight] = cond.params()
    jobs = [(str(out), f, sorted(prompts), {p: params_of[f].replace(tracking={"prompt": p}) for p in prompts})
            for f, prompts in needs.items()]
    _log(f"{name}: {len(jobs)} flights to simulate and map, {len(exp.conditions)} conditions x {n_seeds} flight "
         f"pairs" + (f", steps on the cluster {steps.executor.label}" if steps is not None else ""), quiet)
    if steps is None:
        parallel_map(_simulate_and_map, jobs, None, workers, min_jobs=2, chunksize=1,
                     progress=None if quiet else "simulating and mapping", unit="flight")
    else:
        steps.flights(jobs)
    results: dict = {"experiment": name, "seeds": n_seeds, "conditions": {}, "machine": {"cores": os.cpu_count()},
                     "pending": [c.name for c in exp.conditions], "note": exp.note}
    if steps is not None:
        results["cluster"] = steps.executor.label

    def write() -> None:  # after every condition, so an interrupted run still shows what it has
        results["wall_s"] = round(time.perf_counter() - t0, 1)
        atomic_write_text(out / f"results-{name}.json", json.dumps(results, indent=2) + "\n")
        atomic_write_text(out / f"results-{name}.md", markdown(results, exp.tables))

    for cond in exp.conditions:
        row = {}
        if steps is not None:
            _condition_on_cluster(out, cond, n_seeds, workers, quiet, steps)
        for method in cond.methods:
            if method == "orb":
                folders = [_orb(out, cond, k, workers, quiet) for k in range(n_seeds)]
                row[method] = pool_method(folders, orb=True)
            else:
                folders = [_match(out, cond, k, method, workers, quiet) for k in range(n_seeds)]
                row[method] = pool_method(folders)
        fa, fb = cond.flights(0)
        results["conditions"][cond.name] = {"a": fa.name, "b": fb.name, "preset": cond.preset,
                                            "overlapping": cond.overlapping, "odom_frame": cond.a.odom_frame,
                                            "methods": row}
        results["pending"].remove(cond.name)
        _plot(out / f"pr-{name}-{cond.slug}.png", cond.name, row)
        write()
    write()
    _log(f"{name}: results in {out / f'results-{name}.md'} ({results['wall_s']:.0f} s)", quiet)
    return results


def _condition_on_cluster(out: Path, cond: Condition, n_seeds: int, workers: int, quiet: bool,
                          steps: DaskSteps) -> None:
    """One condition's steps on the cluster: ORB as tasks after their flights' simulations; each search,
    once its maps' tasks are done, in batches of submap pairs over the workers, then its localisation
    and evaluation as a task. Leaves every folder complete, so the local loop after it only reads them."""
    pending = []
    for k in range(n_seeds):
        fa, fb = cond.flights(k)
        if "orb" in cond.methods and not (out / "orb" / f"{cond.slug}-s{k}" / "wall.json").exists():
            pending.append((f"ORB + RANSAC, flight pair {k}", steps.submit(
                _task_orb, str(out), cond, k, steps.simulated[fa], steps.simulated[fb],
                key=f"orb-{cond.slug}-s{k}")))
    for method in cond.methods:
        if method == "orb":
            continue
        for k in range(n_seeds):
            if (_match_folder(out, cond, k, method) / "labels.npz").exists():
                continue
            fa, fb = cond.flights(k)
            maps = [steps.mapped[(f, _prompt(method))] for f in (fa, fb)]
            for fut in maps:
                steps.result(fut)
            search_s = _match_search(out, cond, k, method, workers, steps.executor)
            pending.append((f"{METHOD_LABELS[method]}, flight pair {k}", steps.submit(
                _task_evaluate, str(out), cond, k, method, search_s, *maps, key=f"evaluate-{cond.slug}-s{k}-{method}")))
    for label, fut in pending:
        res = steps.result(fut)
        _log(f"{cond.name}, {label}: done on the cluster"
             + (f" (localisation {res['localization']['status']})" if isinstance(res, dict) else ""), quiet)


def _run_fleets(exp: Experiment, out: Path, workers: int, quiet: bool, steps: DaskSteps | None) -> dict:
    """A fleet experiment: each case's flights simulated and mapped, put in one frame by ``vista fleet``
    (DIR/fleets/CASE), and every map's placement compared with the truth."""
    from vista_core.localization.fleet import run_fleet
    from vista_core.data.files import atomic_write_text
    from vista_core.runtime.parallel import parallel_map
    name = exp.name
    t0 = time.perf_counter()
    jobs = [(str(out), f, [case.prompt], {case.prompt: case.params()}) for case in exp.fleets for f in case.flights]
    _log(f"{name}: {len(jobs)} flights to simulate and map, {len(exp.fleets)} fleets"
         + (f", steps on the cluster {steps.executor.label}" if steps is not None else ""), quiet)
    if steps is None:
        parallel_map(_simulate_and_map, jobs, None, workers, min_jobs=2, chunksize=1,
                     progress=None if quiet else "simulating and mapping", unit="flight")
    else:
        steps.flights(jobs)
    results: dict = {"experiment": name, "fleets": {}, "machine": {"cores": os.cpu_count()},
                     "pending": [c.name for c in exp.fleets], "note": exp.note,
                     "cluster": steps.executor.label if steps is not None else "local"}

    def write() -> None:
        results["wall_s"] = round(time.perf_counter() - t0, 1)
        atomic_write_text(out / f"results-{name}.json", json.dumps(results, indent=2) + "\n")
        atomic_write_text(out / f"results-{name}.md", fleet_markdown(results))

    for case in exp.fleets:
        if steps is not None:
            for f in case.flights:
                steps.result(steps.mapped[(f, case.prompt)])
        runs = [_run_dir(out, f, case.prompt) for f in case.flights]
        t_case = time.perf_counter()
        fleet = run_fleet(runs, out / "fleets" / case.slug, case.params(), cluster=steps.executor if steps else None,
                          workers=workers, quiet=quiet)
        results["fleets"][case.name] = evaluate_fleet(fleet, out / "fleets" / case.slug, case)
        results["fleets"][case.name]["wall_s"] = round(time.perf_counter() - t_case, 1)
        results["pending"].remove(case.name)
        _log(f"{case.name}: {fleet['placed']} of {fleet['n_maps']} maps placed", quiet)
        write()
    write()
    _log(f"{name}: results in {out / f'results-{name}.md'} ({results['wall_s']:.0f} s)", quiet)
    return results


def evaluate_fleet(fleet: dict, folder: Path, case: FleetCase | None = None) -> dict:
    """A fleet's maps against the truth (placement errors, see ``fleet.placement_errors``) and its costs:
    per map pair the search's submap pairs and seconds, per map its mapping time."""
    from vista_core.localization.fleet import placement_errors
    from vista_core.mapping.runs import load_run
    runs = [load_run(m["run"]) for m in fleet["maps"]]
    truth = [r.sequence().groundtruth.T_world_odom for r in runs]
    centroids = np.array([r.map.mu.mean(0) for r in runs])
    errors = placement_errors(fleet, truth, centroids)
    maps = []
    for k, (m, r, e) in enumerate(zip(fleet["maps"], runs, errors)):
        flight = case.flights[k] if case is not None else None
        maps.append({"map": k, "flight": flight.name if flight else Path(m["run"]).name,
                     "camera": flight.camera if flight else None, "trajectory": flight.trajectory if flight else None,
                     "season": flight.season if flight else None, "landmarks": len(r.map), "placed": m["placed"],
                     "error": e, "map_s": r.info.get("total_s")})
    pairs = []
    for p in fleet["pairs"]:
        mj = folder / p["folder"] / "match" / "match.json"
        info = json.loads(mj.read_text(encoding="utf-8")) if mj.exists() else {}
        pairs.append({"i": p["i"], "j": p["j"], "status": p["status"], "verdict": p["verdict"], "reason": p["reason"],
                      "support": p["support"], "seconds": p["seconds"], "reused": p["reused"],
                      "submap_pairs": info.get("n_pairs"), "search_s": info.get("wall_s"),
                      "time_per_submap_pair_ms": (info.get("time_per_pair_ms") or {}).get("mean"),
                      "workers": info.get("workers")})
    placed = [m for m in maps if m["error"] is not None]
    worst = {"translation_m": max((m["error"]["translation_m"] for m in placed), default=None),
             "rotation_deg": max((m["error"]["rotation_deg"] for m in placed), default=None)}
    return {"placed": fleet["placed"], "n_maps": fleet["n_maps"], "reference": fleet["reference"], "maps": maps,
            "pairs": pairs, "worst_error": worst, "fleet_timings": fleet["timings"], "cluster": fleet["cluster"],
            "used": sum(p["verdict"] == "used" for p in pairs),
            "rejected": sum(p["verdict"] == "rejected" for p in pairs)}


def fleet_markdown(results: dict) -> str:
    """A fleet experiment's tables: maps placed, each map's placement error, the pairs and their costs."""
    lines = [f"# Experiment `{results['experiment']}`", "", results.get("note", ""), ""]
    for name, r in results["fleets"].items():
        w = r["worst_error"]
        worst = "–" if w["translation_m"] is None else f"{w['translation_m']:.3f} m, {w['rotation_deg']:.2f}°"
        lines += [f"## {name}", "",
                  f"{r['placed']} of {r['n_maps']} maps placed in map {r['reference']}'s frame; pairs used "
                  f"{r['used']}, rejected {r['rejected']}, not localised {len(r['pairs']) - r['used'] - r['rejected']}; "
                  f"worst placement error {worst}; {r['wall_s']:.0f} s.", "",
                  "| map | flight | landmarks | placed | translation error (m) | rotation error (°) |",
                  "|---|---|---|---|---|---|"]
        for m in r["maps"]:
            e = m["error"]
            lines.append(f"| {m['map']} | {m['flight']} | {m['landmarks']} | {'yes' if m['placed'] else 'no'} | "
                         + ("– | – |" if e is None else f"{e['translation_m']:.3f} | {e['rotation_deg']:.2f} |"))
        lines += ["", "| pair | status | verdict | support | submap pairs | ms per submap pair | seconds | why |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in r["pairs"]:
            tp = p["time_per_submap_pair_ms"]
            lines.append(f"| {p['i']}-{p['j']} | {p['status']} | {p['verdict']} | {p['support']:.0f} | "
                         f"{p['submap_pairs'] or '–'} | {'–' if tp is None else f'{tp:.1f}'} | {p['seconds']:.1f}"
                         f"{' (reused)' if p['reused'] else ''} | {p['reason'] or ''} |")
        lines.append("")
    if results.get("pending"):
        lines += [f"Not run yet (the command resumes): {', '.join(results['pending'])}.", ""]
    lines.append(f"Wall time {results['wall_s']:.0f} s on {results['machine']['cores']} cores ({results['cluster']}).")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- reporting

def _plot(path: Path, title: str, row: dict) -> None:
    from vista_core.evaluation.protocol import plot_pr_curves
    curves = {METHOD_LABELS[m]: r["pr_curve"] for m, r in row.items() if r.get("pr_curve")}
    if curves:
        plot_pr_curves(curves, path, f"{title} (pooled)")


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def markdown(results: dict, tables: tuple[str, ...]) -> str:
    """The results as Markdown tables (recall in %), with the paper's figures beside them."""
    conds = results["conditions"]
    lines = [f"# Experiment `{results['experiment']}`", "",
             f"{results['seeds']} flight pairs per condition. The flights of pair 0 (pair k adds k to the seeds; the "
             f"name gives scene, season, camera, path, seed, world seed, frames, the share of the world flown over "
             f"(c) and the odometry frame):", ""]
    lines += [f"- {name}: `{c['a']}` and `{c['b']}`" for name, c in conds.items()] + [""]
    if "localization" in tables:
        lines += ["## Map-level localisation (`vista localize`)", "",
                  "Success: the answer is `localized` and within the localisation limits (indoors 0.3 m and 3°, "
                  "the forest 3 m and 3°). Where the maps do not overlap, every `localized` answer is false.", "",
                  "| condition | method | success | Wilson 95 % | localised / ambiguous | median error (m, °) |",
                  "|---|---|---|---|---|---|"]
        for name, c in conds.items():
            for method, r in c["methods"].items():
                loc = r.get("localization")
                if not loc:
                    continue
                med = "–" if loc["median_translation_error_m"] is None else \
                    f"{loc['median_translation_error_m']:.3f}, {loc['median_yaw_error_deg']:.2f}"
                if c["overlapping"]:
                    succ = f"{loc['success']}/{loc['n']} ({100 * loc['success_rate']:.0f} %)"
                    ci = f"{100 * loc['wilson95'][0]:.0f}–{100 * loc['wilson95'][1]:.0f} %"
                else:
                    succ = f"false localisations: {loc['localized']}/{loc['n']}"
                    ci = "–"
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {succ} | {ci} | {loc['localized']} / "
                             f"{loc['ambiguous']} | {med} |")
        lines.append("")
    if "recall" in tables:
        lines += ["## Recall at precision, pooled over the flight pairs (%)", "",
                  "Hull IoU is the paper's relevance protocol; the other two do not depend on how the windows fall.", "",
                  "| condition | method | R@100 | R@90 | R@80 | relevant (hull IoU) | R@90 shared objects (relevant) "
                  "| R@90 centre distance (relevant) | top-10 correct |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, c in conds.items():
            if not c["overlapping"]:
                continue
            for method, r in c["methods"].items():
                pl = r["pooled"]
                rec = pl["hull_iou"]["recall"]
                others = [f"{_pct(pl[p]['recall']['90'])} ({pl[p]['n_relevant']})" if p in pl else "–"
                          for p in ("shared_objects", "center_distance")]
                top = r.get("top")
                tops = "–" if not top else f"{top['correct']}/{top['k']}"
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {_pct(rec['100'])} | {_pct(rec['90'])} | "
                             f"{_pct(rec['80'])} | {pl['hull_iou']['n_relevant']} | {others[0]} | {others[1]} | {tops} |")
            for method, vals in PAPER.get(name, {}).items():
                cells = " | ".join("–" if v is None else f"{v:.1f}" for v in vals)
                lines.append(f"| {name} | {method} (paper, real data) | {cells} | | | | |")
        lines.append("")
    if "ablation" in tables:
        lines += ["## Ablation: prompts, submaps, size term (pooled R@100 / R@90 / R@50, %)", "",
                  "| condition | method | R@100 | R@90 | R@50 |", "|---|---|---|---|---|"]
        for name, c in conds.items():
            for method, r in c["methods"].items():
                if method == "orb" or not c["overlapping"]:
                    continue
                rec = r["pooled"]["hull_iou"]["recall"]
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {_pct(rec['100'])} | {_pct(rec['90'])} | "
                             f"{_pct(rec['50'])} |")
        lines.append("")
    if "cost" in tables:
        lines += ["## Map size and search time (means over the flight pairs)", "",
                  "| condition | method | map size (MB) | time per comparison (ms) | comparisons per flight pair "
                  "| whole search (s, 2 cores) |", "|---|---|---|---|---|---|"]
        for name, c in conds.items():
            for method, r in c["methods"].items():
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {r['map_mb']:.3f} | {r['time_per_pair_ms']:.1f} "
                             f"| {r['n_pairs'] // max(1, r['flight_pairs'])} | {r['search_wall_s']:.0f} |")
        lines += ["", "A comparison is one submap pair (VISTA, SOS-Match) or one keyframe pair (ORB). "
                  "The paper's figures (real data; map size MB, runtime per comparison s ± std): " +
                  "; ".join(f"{k} {v[0]} MB, {v[1]} ± {v[2]} s" for k, v in PAPER_COST.items()), ""]
    if results.get("pending"):
        lines.append(f"Not run yet (the command resumes): {', '.join(results['pending'])}.")
        lines.append("")
    lines.append(f"Wall time {results['wall_s']:.0f} s on {results['machine']['cores']} cores.")
    return "\n".join(lines) + "\n"
