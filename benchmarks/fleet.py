"""Fleets of six maps put in one frame (``vista experiment fleet``), against the targets, with their costs.

    python benchmarks/fleet.py [--data DIR] [--out FILE] [--cluster SPEC] [--smoke] [--only highbay|forest]

- highbay-1: 3 nadir (lawnmower, lawnmower-cross, lawnmower) and 3 oblique (loop, random, loop)
  flights; target: every map placed within 0.2 m and 2° of the truth;
- forest: 6 nadir flights in summer-1, summer-2, winter-1, winter-2, early-spring and late-spring;
  target: every map placed within 2 m and 2°.

The error of a map is that of its T_common_odom against inv(T_world_odom_ref) @ T_world_odom_i
(translation at the map's landmark centroid, rotation angle). The script records wall times, the
cost of every map pair (submap pairs, ms per submap pair, seconds) and of every task (a map, a batch
of submap pairs), and from them estimates the wall time of a fleet of 100 maps on M machines.

It runs ``vista experiment fleet`` into DIR (default data/fleet-bench), which resumes: an
interrupted run picks up at the first unfinished map pair. The full run is long: 12 flights of
150 (highbay) and 200 (forest) frames with the default tracker (about 1-2 min each to simulate and
map on 2 cores), then 2 x 15 map-pair searches of a few minutes each on 2 cores (the demo-sized
highbay pair has ~8,000 submap pairs at ~65 ms each: ~4-5 min; the forest's fewer, larger
windows a few minutes): about 2-3 hours on a 2-core machine, proportionally less on a cluster
(``--cluster tcp://...``). ``--smoke`` runs the same compositions on 40-frame flights over the
middle of each world with ground-truth tracks and 12-landmark submaps (a few minutes) and writes
to /tmp/vista-fleet-smoke.json unless --out says otherwise; its figures check the plumbing and
calibrate the cost model, not the targets.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
from _common import ROOT, machine, write_json

from vista_core.experiments import runner as E

TARGETS = {"highbay": (0.2, 2.0), "forest": (2.0, 2.0)}
# the 100-map estimate's table: machines x cores each
MACHINES = (1, 4, 16, 64)
CORES = 8


def _smoke_experiment() -> E.Experiment:
    """The fleet experiment's compositions on short flights over each world's middle, ground-truth tracks."""
    full = E.EXPERIMENTS["fleet"]
    cases = []
    for case in full.fleets:
        forest = case.preset == "forest"
        flights = tuple(replace(f, frames=40, coverage=0.5 if forest else 0.4) for f in case.flights)
        over = (("submaps", "max_landmarks", 12),) if not forest else ()
        cases.append(replace(case, flights=flights, overrides=over, tracker="groundtruth"))
    return E.Experiment("fleet-smoke", (), seeds=1, tables=("fleet",), fleets=tuple(cases),
                        note="smoke run: 40-frame flights, ground-truth tracks")


def _kind(name: str) -> str:
    return "forest" if name.startswith("forest") else "highbay"


def costs(fleets: dict) -> dict:
    """Per map pair and per task, averaged over the pairs searched in this run (reused ones carry old times)."""
    pairs = [p for f in fleets.values() for p in f["pairs"] if p["submap_pairs"]]
    fresh = [p for p in pairs if not p["reused"]] or pairs
    maps = [m for f in fleets.values() for m in f["maps"] if m["map_s"] is not None]
    mean = lambda xs: float(sum(xs) / len(xs)) if xs else None  # noqa: E731
    sub = mean([p["submap_pairs"] for p in pairs])
    timed = [p for p in pairs if p["time_per_submap_pair_ms"] is not None]
    ms = mean([p["time_per_submap_pair_ms"] for p in timed])
    search = mean([p["search_s"] for p in fresh if p["search_s"] is not None])
    seconds = mean([p["seconds"] for p in fresh])
    workers = mean([p["workers"] for p in fresh if p["workers"]]) or 1
    # per map pair, then averaged: the mean of products (a product of means is off when fleets mix map sizes)
    cpu = mean([p["submap_pairs"] * p["time_per_submap_pair_ms"] / 1000 for p in timed])
    return {"map_pairs": len(pairs), "submap_pairs_per_map_pair": sub, "ms_per_submap_pair": ms,
            "search_cpu_s_per_map_pair": cpu, "search_wall_s_per_map_pair": search,
            "seconds_per_map_pair": seconds, "search_threads": workers,
            # the part of a map pair that does not spread over a cluster: loading, submaps, saving, localising
            "serial_s_per_map_pair": (seconds - search) if seconds is not None and search is not None else None,
            "parallel_efficiency": (cpu / (search * workers)) if cpu and search else None,
            "map_task_s": mean([m["map_s"] for m in maps]),
            "batch_task_s": (min(256, sub) * ms / 1000) if sub and ms else None}


def estimate(c: dict, n_maps: int = 100, machines=MACHINES, cores: int = CORES, at_once: int = 1) -> dict:
    """Wall time of an N-map fleet on M machines of C cores, from the measured costs:

    T(N, M) = N t_map / (M C) + P max(t_cpu / (M C e), (t_serial + t_cpu / (M C e)) / K),  P = N (N - 1) / 2,

    t_map the mapping task, t_cpu the search's CPU seconds per map pair (submap pairs x time each),
    e the measured parallel efficiency (at most 1), t_serial the per-pair work done by the command
    itself (loading, submaps, saving, localising), which does not spread over the cluster, and K the
    map pairs localised at once (``vista fleet --pairs-at-once``, each in its own process on the
    command's machine, which needs K cores for them): K processes each go through t_serial and then
    their search, so the pairs finish at K / (t_serial + search) per second until the cluster is
    the bound (its cores busy all the time: t_cpu / (M C e) per pair). K = 1 is one pair after
    another: T = N t_map / (M C) + P (t_cpu / (M C e) + t_serial). The pose graph (seconds) is
    left out."""
    P = n_maps * (n_maps - 1) // 2
    eff = min(1.0, c["parallel_efficiency"] or 1.0)
    serial = max(0.0, c["serial_s_per_map_pair"] or 0.0)
    rows = []
    for m in machines:
        mc = m * cores
        search = c["search_cpu_s_per_map_pair"] / (mc * eff)
        t = n_maps * (c["map_task_s"] or 0.0) / mc + P * max(search, (serial + search) / max(1, at_once))
        rows.append({"machines": m, "cores_each": cores, "hours": round(t / 3600, 2)})
    return {"n_maps": n_maps, "map_pairs": P, "pairs_at_once": at_once,
            "formula": "T = N t_map/(M C) + P max(t_cpu/(M C e), (t_serial + t_cpu/(M C e))/K)",
            "inputs": {"t_map_s": c["map_task_s"], "t_cpu_s": c["search_cpu_s_per_map_pair"], "e": eff,
                       "t_serial_s": c["serial_s_per_map_pair"], "K": at_once}, "table": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="experiment folder (resumes); default data/fleet-bench "
                                                             "(smoke: /tmp/vista-fleet-smoke)")
    ap.add_argument("--out", type=Path, default=None, help="JSON (default benchmarks/results/fleet.json; smoke: "
                                                           "/tmp/vista-fleet-smoke.json)")
    ap.add_argument("--cluster", default=None, help="local:N or tcp://HOST:PORT (default: this machine's threads)")
    ap.add_argument("--smoke", action="store_true", help="short flights, ground-truth tracks: minutes, not hours")
    ap.add_argument("--only", choices=("highbay", "forest"), default=None)
    args = ap.parse_args(argv)
    exp = _smoke_experiment() if args.smoke else E.EXPERIMENTS["fleet"]
    if args.only:
        exp = replace(exp, name=f"{exp.name}-{args.only}", fleets=tuple(c for c in exp.fleets
                                                                        if _kind(c.name) == args.only))
    E.EXPERIMENTS[exp.name] = exp
    data = args.data or (Path("/tmp/vista-fleet-smoke") if args.smoke else ROOT / "data" / "fleet-bench")
    out = args.out or (Path("/tmp/vista-fleet-smoke.json") if args.smoke else ROOT / "benchmarks" / "results" / "fleet.json")
    info = machine()
    t0 = time.perf_counter()
    res = E.run_experiment(exp.name, data, cluster=args.cluster)
    wall = time.perf_counter() - t0
    fleets = {}
    for name, f in res["fleets"].items():
        lim_m, lim_deg = TARGETS[_kind(name)]
        errs = [m["error"] for m in f["maps"]]
        ok = all(e is not None and e["translation_m"] < lim_m and e["rotation_deg"] < lim_deg for e in errs)
        fleets[name] = {**f, "target": {"translation_m": lim_m, "rotation_deg": lim_deg}, "within_target": ok}
    c = costs(res["fleets"])
    report = {"benchmark": "fleet", "smoke": args.smoke, "machine": info, "cluster": res.get("cluster"),
              "data": str(data), "wall_s": round(wall, 1), "fleets": fleets, "costs": c,
              "estimate_100_maps": estimate(c) if c["search_cpu_s_per_map_pair"] else None}
    write_json(out, report)
    for name, f in fleets.items():
        w = f["worst_error"]
        worst = "-" if w["translation_m"] is None else f"{w['translation_m']:.3f} m, {w['rotation_deg']:.2f} deg"
        print(f"{name}: {f['placed']}/{f['n_maps']} placed, worst {worst}, target "
              f"{f['target']['translation_m']} m / {f['target']['rotation_deg']} deg: "
              f"{'met' if f['within_target'] else 'NOT met'}; {f['wall_s']:.0f} s")
    if report["estimate_100_maps"]:
        rows = ", ".join(f"{r['machines']}x{r['cores_each']} cores {r['hours']} h" for r in report["estimate_100_maps"]["table"])
        print(f"100 maps: {rows}")
    print(f"wrote {out} ({wall:.0f} s)")
    return 0 if all(f["within_target"] for f in fleets.values()) or args.smoke else 1


if __name__ == "__main__":
    sys.exit(main())
