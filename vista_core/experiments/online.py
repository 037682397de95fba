"""``online``: localisation while B flies (``vista localize --online``) on the benchmark's flight pairs.

Per condition and flight pair k: A and B simulated and mapped as every experiment does (DIR/sequences,
DIR/runs), B then streamed against A's run at full speed into DIR/online/COND-sK-uN/loc (N: the update
cadence, ``online.update_every``; ``localization.replay``), and the offline answer (``vista localize`` on
B's offline run) into DIR/online/COND-sK-uN/offline. Figures
(``online_figures``): frames and seconds of flight to the first correct ``localized`` event; false
``localized`` events at any time (wrong transform, or any answer where the maps do not overlap); flips of
the answer after the first correct one; per-update latency (from the frame that closed the update to its
event), median and p95; the real-time factor (flight time over processing time, on this machine's cores);
whether the final answer is the offline one (status and T_AB bit for bit); the first frame after which B's
landmarks (placed by the truth) fill one of A's windows, and whether the first fix came within 25 % of the
flight after it.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from vista_core.data.files import atomic_write_text
from vista_core.evaluation.protocol import true_transform
from vista_core.experiments.model import (ASSOCIATION_K, COVERAGE, FOREST_FRAMES, HIGHBAY_FRAMES, Condition,
                                          Experiment, Flight)
from vista_core.experiments.pooling import wilson_interval
from vista_core.experiments.steps import log, run_dir, simulate_and_map
from vista_core.localization.answer import localization_error, run_localize, succeeded
from vista_core.params import VistaParams
from vista_core.runtime.parallel import parallel_map

NOTE = ("B streamed at full speed against A's map (vista localize --online); updates every online.update_every "
        "frames and at each group end; the full experiment searches descriptor-proposed associations "
        f"(association.top_k = {ASSOCIATION_K}), the quick one all-to-all; an answer is reported once "
        "online.confirm_updates updates in a row agree")
# the online loop re-searches B's changed windows at every update: fewer updates than the default for the budget
UPDATE_EVERY = 25


def _conditions(frames: int, forest_frames: int, coverage: float, overrides: tuple) -> tuple[Condition, ...]:
    nadir = Flight("highbay-1", "nadir", "lawnmower", frames=frames, coverage=coverage)
    oblique = Flight("highbay-1", "oblique", "loop", frames=frames, coverage=coverage)
    take = lambda f: replace(f, odom_frame="takeoff")  # noqa: E731
    summer = Flight("forest", "nadir", "lawnmower", "summer-1", frames=forest_frames, coverage=coverage)
    online = (("online", "update_every", UPDATE_EVERY),) + overrides
    return (Condition("highbay-1 nadir/oblique", nadir, oblique, methods=("vista",), overrides=online),
            Condition("highbay-1 nadir/oblique, takeoff frames, grid on the frame", take(nadir), take(oblique),
                      methods=("vista",), overrides=online + (("submaps", "grid_origin", "frame"),)),
            Condition("summer-1 vs summer-2", summer, replace(summer, season="summer-2"), "forest", ("vista",),
                      overrides=online),
            Condition("highbay-1, maps that do not overlap", nadir, nadir, methods=("vista",), overlapping=False,
                      overrides=online))


# descriptor-proposed associations: an update's search then takes seconds, not minutes, on 2 cores
# (benchmarks/association_speed.json: 2.3 ms against 83 ms per submap pair and core, the same answers)
EXPERIMENT = Experiment("online", _conditions(HIGHBAY_FRAMES, FOREST_FRAMES, COVERAGE,
                                              (("association", "top_k", ASSOCIATION_K),)),
                        tables=(), note=NOTE, online=True)
# short flights over the hall's middle, small submaps, the indoor conditions only: for tests and a quick look
QUICK = Experiment("online-quick", tuple(c for c in _conditions(40, 40, 0.3, (("submaps", "max_landmarks", 12),))
                                         if c.a.scene == "highbay-1"), seeds=2, tables=(), note=NOTE, online=True)


def _verdicts(events: list[dict], T_true: np.ndarray, mu_b: np.ndarray, params: VistaParams,
              overlapping: bool) -> list[str]:
    """Per event: ``correct`` (localized within the evaluation's limits), ``wrong`` (localized otherwise, or
    at all where the maps do not overlap) or ``none``."""
    out = []
    for e in events:
        if e["status"] != "localized":
            out.append("none")
        elif not overlapping:
            out.append("wrong")
        else:
            err = localization_error(np.asarray(e["T_ab"], float), T_true, mu_b)
            out.append("correct" if succeeded(err, params.evaluation) else "wrong")
    return out


def online_figures(events: list[dict], verdicts: list[str], t0: float, loc: dict, offline: dict) -> dict:
    """One flight pair's figures (see the module docstring) from its events and their verdicts."""
    first = next((k for k, v in enumerate(verdicts) if v == "correct"), None)
    flips = sum(a != b for a, b in zip(verdicts[first:], verdicts[first + 1:])) if first is not None else 0
    lat = np.array([e["latency_s"] for e in events], float)
    same = (offline["status"] == loc["status"]
            and (offline["T_ab"] is None) == (loc["T_ab"] is None)
            and (offline["T_ab"] is None or np.array_equal(np.asarray(offline["T_ab"]), np.asarray(loc["T_ab"]))))
    return {"first_fix_frame": None if first is None else events[first]["frame"],
            "first_fix_s": None if first is None else round(events[first]["timestamp"] - t0, 3),
            "frames": loc["online"]["frames"], "flight_s": loc["online"]["flight_s"],
            "false_localized": verdicts.count("wrong"), "flips_after_first_fix": int(flips),
            "updates": len(events), "latency_s": [round(float(x), 3) for x in lat],
            "real_time_factor": loc["online"]["real_time_factor"], "wall_s": loc["online"]["wall_s"],
            "final_status": loc["status"], "offline_status": offline["status"], "final_equals_offline": bool(same)}


def pool_online(rows: list[dict], overlapping: bool) -> dict:
    """A condition's figures over its flight pairs."""
    lat = np.concatenate([r["latency_s"] for r in rows]) if rows else np.zeros(0)
    fixed = [r for r in rows if r["first_fix_frame"] is not None]
    lo, hi = wilson_interval(len(fixed), len(rows))
    overlaps = [r["first_overlap_frame"] for r in rows if r.get("first_overlap_frame") is not None]

    def median(key: str) -> float | None:
        return round(float(np.median([r[key] for r in fixed])), 3) if fixed else None

    return {"flight_pairs": len(rows), "overlapping": overlapping,
            "fixed": len(fixed), "fixed_share_interval_95": [round(lo, 3), round(hi, 3)],
            "first_fix_frame_median": median("first_fix_frame"), "first_fix_s_median": median("first_fix_s"),
            "first_fix_share_of_flight_median": round(float(np.median([r["first_fix_frame"] / r["frames"]
                                                                        for r in fixed])), 3) if fixed else None,
            "false_localized": int(sum(r["false_localized"] for r in rows)),
            "flips_after_first_fix": int(sum(r["flips_after_first_fix"] for r in rows)),
            "latency_median_s": round(float(np.median(lat)), 3) if len(lat) else None,
            "latency_p95_s": round(float(np.percentile(lat, 95)), 3) if len(lat) else None,
            "real_time_factor_median": round(float(np.median([r["real_time_factor"] for r in rows])), 4)
            if rows else None,
            "final_equals_offline": int(sum(r["final_equals_offline"] for r in rows)),
            "first_overlap_frame_median": round(float(np.median(overlaps)), 1) if overlaps else None,
            "fix_within_quarter_after_overlap": sum(bool(r.get("fix_within_quarter_after_overlap")) for r in rows),
            "per_pair": rows}


def online_markdown(results: dict) -> str:
    """results-NAME.md of the online experiment: one row per condition."""
    def show(v, unit: str = "") -> str:
        return "–" if v is None else f"{v:g}{unit}"

    lines = [f"# {results['experiment']}: {results['seeds']} flight pair(s) per condition", "", results.get("note", ""),
             "", "| condition | pairs | first fix (of them) | first fix frame | first fix s | share of flight | "
             "first overlap frame | fix within 25 % after it | false localized | flips | latency median / p95 | "
             "real-time factor | final = offline |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in results["conditions"].items():
        lo, hi = c["fixed_share_interval_95"]
        lines.append(f"| {name} | {c['flight_pairs']} | {c['fixed']} ({100 * lo:.0f}-{100 * hi:.0f} %) | "
                     f"{show(c['first_fix_frame_median'])} | {show(c['first_fix_s_median'], ' s')} | "
                     f"{show(c['first_fix_share_of_flight_median'])} | {show(c['first_overlap_frame_median'])} | "
                     f"{c['fix_within_quarter_after_overlap']} | {c['false_localized']} | "
                     f"{c['flips_after_first_fix']} | {show(c['latency_median_s'], ' s')} / "
                     f"{show(c['latency_p95_s'], ' s')} | {show(c['real_time_factor_median'])} | "
                     f"{c['final_equals_offline']} of {c['flight_pairs']} |")
    return "\n".join(lines) + "\n"


def first_overlap_frame(submaps_a, mu_b: np.ndarray, last_frame_b: np.ndarray, T_true: np.ndarray,
                        min_landmarks: int) -> int | None:
    """The first frame after which B's landmarks (each there once its track has ended, at ``last_frame_b``),
    placed in A's frame by the truth ``T_true``, fill one of A's submap windows with ``min_landmarks``; None
    if they never do."""
    if not len(submaps_a) or len(mu_b) < min_landmarks:
        return None
    xy = (mu_b @ T_true[:3, :3].T + T_true[:3, 3])[:, :2]
    inside = np.all(np.abs(xy[None] - submaps_a.centers[:, None]) <= submaps_a.window_size / 2, axis=2)  # (K, N)
    frames = np.where(inside, np.asarray(last_frame_b, float)[None], np.inf)
    kth = np.sort(frames, axis=1)[:, min_landmarks - 1]
    first = float(kth.min())
    return int(first) if np.isfinite(first) else None


def online_folder(out: Path, cond: Condition, k: int) -> Path:
    """DIR/online/COND-sK-uN[-kM][-cC]: flight pair k of ``cond`` streamed with an update every N frames (M
    descriptor-proposed associations per landmark, when not all-to-all; C updates to confirm an answer, when
    not 1)."""
    params = cond.params()
    top_k = f"-k{params.association.top_k}" if params.association.proposes else ""
    confirm = f"-c{params.online.confirm_updates}" if params.online.confirm_updates != 1 else ""
    return out / "online" / f"{cond.slug}-s{k}-u{params.online.update_every}{top_k}{confirm}"


def _stream(out: Path, cond: Condition, k: int, workers: int, quiet: bool, executor=None) -> Path:
    """Stream flight pair k of ``cond`` and localise it offline (skipped when done); its folder."""
    from vista_core.localization.replay import run_online
    fa, fb = cond.flights(k)
    params = cond.params()
    folder = online_folder(out, cond, k)
    if not (folder / "loc" / "loc.json").exists() or not (folder / "offline" / "loc.json").exists():
        ra, rb = run_dir(out, fa, "mask"), run_dir(out, fb, "mask")
        run_localize(ra, rb, folder / "offline", params, overwrite=True, workers=workers, progress=False,
                     cluster=executor)
        log(f"{cond.name}, flight pair {k}: streaming {fb.name} against {fa.name}", quiet)
        run_online(ra, out / "sequences" / fb.name, folder / "loc", params, overwrite=True, workers=workers,
                   cluster=executor)
    return folder


def _pair(out: Path, cond: Condition, k: int, workers: int, quiet: bool, executor=None) -> dict:
    """Flight pair k of ``cond`` streamed (``_stream``) and its figures (DIR/online/COND-sK/figures.json)."""
    from vista_core.data.sequence import load_sequence
    from vista_core.localization.answer import load_localization
    from vista_core.localization.replay import read_events
    from vista_core.mapping.runs import load_run
    from vista_core.matching import submaps as submaps_mod
    folder = _stream(out, cond, k, workers, quiet, executor)
    fa, fb = cond.flights(k)
    params = cond.params()
    loc, offline = load_localization(folder / "loc"), load_localization(folder / "offline")
    events = [e.to_json() for e in read_events(folder / "loc" / "events.jsonl")]  # checked as the export reads them
    sa, sb = load_sequence(out / "sequences" / fa.name), load_sequence(out / "sequences" / fb.name)
    T_true = true_transform(sa, sb)
    run_a, run_b = load_run(run_dir(out, fa, "mask")), load_run(folder / "loc" / "run")
    verdicts = _verdicts(events, T_true, run_b.map.mu, params, cond.overlapping)
    figures = online_figures(events, verdicts, float(sb.timestamps[0]), loc, offline)
    overlap = first_overlap_frame(submaps_mod.build(run_a.map.mu, params.submaps, run_a.camera_tilt_deg,
                                                             run_a.map.sigma_max),
                                  run_b.map.mu, run_b.map.last_frame, T_true, params.submaps.min_landmarks) \
        if cond.overlapping else None
    figures["first_overlap_frame"] = overlap
    figures["fix_within_quarter_after_overlap"] = None if overlap is None else bool(
        figures["first_fix_frame"] is not None and figures["first_fix_frame"] - overlap <= 0.25 * figures["frames"])
    figures["verdicts"] = verdicts
    atomic_write_text(folder / "figures.json", json.dumps(figures, indent=2) + "\n")
    return figures


def run_online_experiment(exp: Experiment, n_seeds: int, out: Path, workers: int, quiet: bool,
                          executor=None) -> dict:
    """The online experiment: flights simulated and mapped in parallel, then each B streamed in turn (every core
    for its searches, as a drone's computer would give it; ``executor``: a cluster that runs them instead)."""
    t0 = time.perf_counter()
    jobs = {}
    for cond in exp.conditions:
        for k in range(n_seeds):
            for f in cond.flights(k):
                jobs[f] = (str(out), f, ["mask"], {"mask": cond.params()})
    log(f"{exp.name}: {len(jobs)} flights to simulate and map, {len(exp.conditions)} conditions x {n_seeds} "
        f"flight pairs", quiet)
    parallel_map(simulate_and_map, list(jobs.values()), None, workers, min_jobs=2, chunksize=1,
                 progress=None if quiet else "simulating and mapping", unit="flight")
    results: dict = {"experiment": exp.name, "seeds": n_seeds, "conditions": {}, "note": exp.note,
                     "machine": {"cores": os.cpu_count()}, "pending": [c.name for c in exp.conditions]}
    for cond in exp.conditions:
        rows = [_pair(out, cond, k, workers, quiet, executor) for k in range(n_seeds)]
        fa, fb = cond.flights(0)
        results["conditions"][cond.name] = {"a": fa.name, "b": fb.name, "preset": cond.preset,
                                            **pool_online(rows, cond.overlapping)}
        results["pending"].remove(cond.name)
        results["wall_s"] = round(time.perf_counter() - t0, 1)
        atomic_write_text(out / f"results-{exp.name}.json", json.dumps(results, indent=2) + "\n")
        atomic_write_text(out / f"results-{exp.name}.md", online_markdown(results))
    log(f"{exp.name}: results in {out / f'results-{exp.name}.json'} ({results['wall_s']:.0f} s)", quiet)
    return results
