"""``vista experiment NAME --out DIR``: the paper's tables on the simulated world, over many flight pairs.

An experiment is a list of conditions (two flight templates and a parameter preset) run
over ``seeds`` independent flight pairs each: pair k flies A with seed k and B with seed
k + 1000 (another path noise, drift, sensor noise and, with ``random`` odometry frames,
another frame). Non-overlapping conditions fly B over another world (world seed + k + 100):
every answer there is a false localisation. Methods:

    vista        the paper's method (geometric windows, plain consistency)
    vista-size   VISTA with the object-size term (sizes from the maps, ``clipper.size_weighting``)
    vista-prefilter  VISTA with the approximate prefilter (``search.prefilter_top_k`` = PREFILTER_K)
    vista-topk   VISTA on descriptor-proposed associations (``association.top_k`` = ASSOCIATION_K)
    vista-box, vista-point   the ablation's prompts
    id-order     SOS-Match's id-ordered submaps with VISTA's plain consistency
    sos-match    SOS-Match style: id-ordered submaps and the size term
    orb          ORB + RANSAC keyframe matching (its own camera-footprint protocol)

Every step (``steps``) writes its own folder under DIR and is skipped when that folder exists,
so an interrupted run resumes where it stopped; the result tables (``tables``, from ``pooling``'s
figures) are written after every condition, as DIR/results-NAME.json, .md and pr-NAME-COND.png.
The experiments themselves, one module each, are listed in ``registry``.

Flights and maps are made in parallel (one process per flight); searches then use every
core in turn. Figures per condition and method: R@100/90/80 pooled over all flight pairs
(the pairs of every flight pair put together, one curve), with the total of relevant
pairs, under each relevance protocol; map-level success (``vista localize``'s answer
within the evaluation's localisation limits) with a Wilson 95 % interval; the median
localisation error; false localisations where the maps do not overlap.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

from vista_core.data.files import atomic_write_text
from vista_core.experiments.online import run_online_experiment
from vista_core.experiments.model import METHOD_LABELS, METHODS, Condition, Experiment, ExperimentError, Flight
from vista_core.experiments.pooling import evaluate_fleet, pool_method
from vista_core.experiments.registry import EXPERIMENTS, experiment
from vista_core.experiments.steps import (DaskSteps, log, match, match_folder, match_search, orb, orb_folder, prompt_of,
                                          run_dir, simulate_and_map, task_evaluate, task_orb)
from vista_core.experiments.tables import fleet_markdown, markdown, plot
from vista_core.localization.fleet import run_fleet
from vista_core.params import VistaParams
from vista_core.runtime.cluster import DaskExecutor, executor_for
from vista_core.runtime.parallel import parallel_map, worker_count

__all__ = ["EXPERIMENTS", "Experiment", "ExperimentError", "run_experiment"]


def run_experiment(name: str, out: str | os.PathLike, workers: int = 0, quiet: bool = False,
                   seeds: int | None = None, cluster=None, methods: tuple[str, ...] | None = None) -> dict:
    """Run experiment ``name`` into ``out`` (resuming what is there); returns results.json's content.

    ``methods``: run only these of each condition's methods (conditions left with none are skipped); the
    results then hold only them, and a later run with more methods reuses every folder already made.

    ``cluster`` (a spec such as "local:2" or "tcp://HOST:PORT", or an open executor): the steps run
    as Dask tasks there (simulate -> map per flight, localise and evaluate after each search) and
    every search's submap pairs in batches over its workers; DIR must then be a folder every
    worker can reach. None (or "local"): as before, processes and threads of this machine.
    """
    exp = _only_methods(experiment(name), methods)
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
            if exp.online:  # streams here; a cluster takes the streams' pair searches
                return run_online_experiment(exp, n_seeds, out, workers, quiet, ex if steps is not None else None)
            return _run_conditions(exp, n_seeds, out, workers, quiet, steps)
        finally:
            if steps is not None:
                steps.close()


def _only_methods(exp: Experiment, methods: tuple[str, ...] | None) -> Experiment:
    """``exp`` with each condition's methods cut to ``methods`` (None: all of them)."""
    if methods is None:
        return exp
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ExperimentError(f"unknown method(s) {', '.join(unknown)} (known: {', '.join(METHODS)})")
    if exp.online or exp.fleets:
        raise ExperimentError(f"experiment {exp.name!r} has no methods to choose from (--methods is for the "
                              "conditions of highbay, seasons, ablation, quick, all)")
    conditions = tuple(replace(c, methods=tuple(m for m in c.methods if m in methods)) for c in exp.conditions)
    conditions = tuple(c for c in conditions if c.methods)
    if not conditions:
        offered = sorted({m for c in exp.conditions for m in c.methods})
        raise ExperimentError(f"no condition of {exp.name!r} runs {', '.join(methods)} (its methods: "
                              f"{', '.join(offered)})")
    return replace(exp, conditions=conditions)


def _run_conditions(exp: Experiment, n_seeds: int, out: Path, workers: int, quiet: bool,
                    steps: DaskSteps | None) -> dict:
    """The conditions x flight pairs x methods of ``exp`` (on ``steps``' cluster when given)."""
    name = exp.name
    t0 = time.perf_counter()
    needs: dict[Flight, set[str]] = {}
    params_of: dict[Flight, VistaParams] = {}
    for cond in exp.conditions:
        for k in range(n_seeds):
            for flight in cond.flights(k):
                needs.setdefault(flight, set()).update(prompt_of(m) for m in cond.methods if m != "orb")
                params_of[flight] = cond.params()
    jobs = [(str(out), f, sorted(prompts), {p: params_of[f].replace(tracking={"prompt": p}) for p in prompts})
            for f, prompts in needs.items()]
    log(f"{name}: {len(jobs)} flights to simulate and map, {len(exp.conditions)} conditions x {n_seeds} flight "
        f"pairs" + (f", steps on the cluster {steps.executor.label}" if steps is not None else ""), quiet)
    if steps is None:
        parallel_map(simulate_and_map, jobs, None, workers, min_jobs=2, chunksize=1,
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
                folders = [orb(out, cond, k, workers, quiet) for k in range(n_seeds)]
                row[method] = pool_method(folders, orb=True)
            else:
                folders = [match(out, cond, k, method, workers, quiet) for k in range(n_seeds)]
                row[method] = pool_method(folders)
        fa, fb = cond.flights(0)
        results["conditions"][cond.name] = {"a": fa.name, "b": fb.name, "preset": cond.preset,
                                            "overlapping": cond.overlapping, "odom_frame": cond.a.odom_frame,
                                            "methods": row}
        results["pending"].remove(cond.name)
        plot(out / f"pr-{name}-{cond.slug}.png", cond.name, row)
        write()
    write()
    log(f"{name}: results in {out / f'results-{name}.md'} ({results['wall_s']:.0f} s)", quiet)
    return results


def _condition_on_cluster(out: Path, cond: Condition, n_seeds: int, workers: int, quiet: bool,
                          steps: DaskSteps) -> None:
    """One condition's steps on the cluster: ORB as tasks after their flights' simulations; each search,
    once its maps' tasks are done, in batches of submap pairs over the workers, then its localisation
    and evaluation as a task. Leaves every folder complete, so the local loop after it only reads them."""
    pending = []
    for k in range(n_seeds):
        fa, fb = cond.flights(k)
        if "orb" in cond.methods and not (orb_folder(out, cond, k) / "wall.json").exists():
            pending.append((f"ORB + RANSAC, flight pair {k}", steps.submit(
                task_orb, str(out), cond, k, steps.simulated[fa], steps.simulated[fb],
                key=f"orb-{cond.slug}-s{k}")))
    for method in cond.methods:
        if method == "orb":
            continue
        for k in range(n_seeds):
            if (match_folder(out, cond, k, method) / "labels.npz").exists():
                continue
            fa, fb = cond.flights(k)
            maps = [steps.mapped[(f, prompt_of(method))] for f in (fa, fb)]
            for fut in maps:
                steps.result(fut)
            search_s = match_search(out, cond, k, method, workers, steps.executor)
            pending.append((f"{METHOD_LABELS[method]}, flight pair {k}", steps.submit(
                task_evaluate, str(out), cond, k, method, search_s, *maps, key=f"evaluate-{cond.slug}-s{k}-{method}")))
    for label, fut in pending:
        res = steps.result(fut)
        log(f"{cond.name}, {label}: done on the cluster"
            + (f" (localisation {res['localization']['status']})" if isinstance(res, dict) else ""), quiet)


def _run_fleets(exp: Experiment, out: Path, workers: int, quiet: bool, steps: DaskSteps | None) -> dict:
    """A fleet experiment: each case's flights simulated and mapped, put in one frame by ``vista fleet``
    (DIR/fleets/CASE), and every map's placement compared with the truth."""
    name = exp.name
    t0 = time.perf_counter()
    jobs = [(str(out), f, [case.prompt], {case.prompt: case.params()}) for case in exp.fleets for f in case.flights]
    log(f"{name}: {len(jobs)} flights to simulate and map, {len(exp.fleets)} fleets"
        + (f", steps on the cluster {steps.executor.label}" if steps is not None else ""), quiet)
    if steps is None:
        parallel_map(simulate_and_map, jobs, None, workers, min_jobs=2, chunksize=1,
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
        runs = [run_dir(out, f, case.prompt) for f in case.flights]
        t_case = time.perf_counter()
        fleet = run_fleet(runs, out / "fleets" / case.slug, case.params(), cluster=steps.executor if steps else None,
                          workers=workers, quiet=quiet)
        results["fleets"][case.name] = evaluate_fleet(fleet, out / "fleets" / case.slug, case)
        results["fleets"][case.name]["wall_s"] = round(time.perf_counter() - t_case, 1)
        results["pending"].remove(case.name)
        log(f"{case.name}: {fleet['placed']} of {fleet['n_maps']} maps placed", quiet)
        write()
    write()
    log(f"{name}: results in {out / f'results-{name}.md'} ({results['wall_s']:.0f} s)", quiet)
    return results
