"""Map pairs of a fleet one after another and several at once: the same answers, and the time.

    python benchmarks/fleet_at_once.py [--work /tmp/vista-fleet-at-once] [--cluster local:2] [--at-once 2]
                                       [--out benchmarks/results/fleet_at_once.json]

Builds (or reuses, in WORK) a small highbay-1 fleet, the four maps of the test fleet: 40-frame
flights over the hall's middle (nadir lawnmower, lawnmower-cross and lawnmower, an oblique
loop), ground-truth tracks, 12-landmark submaps; then runs `vista fleet` on them three ways,
each from scratch (``--overwrite``): this machine's threads (no cluster), the Dask cluster with
one map pair at a time (``--pairs-at-once 1``, the previous behaviour) and with ``--at-once``
pairs at a time. It records each command's wall time, every pair's time and the part of it that
is not the search (``seconds`` in fleet.json less the search's ``wall_s`` in match.json), checks
that the three fleets have the same frames, verdicts, transforms and supports, and writes the
100-map estimate of ``benchmarks/fleet.py`` (its measured costs, results/fleet.json) for one
pair at a time and for 8 pairs at once.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
from _common import ROOT, machine, write_json
from fleet import estimate

FLIGHTS = (("nadir", "lawnmower", 0), ("nadir", "lawnmower-cross", 1), ("nadir", "lawnmower", 2),
           ("oblique", "loop", 3))
PARAMS = "submaps:\n  max_landmarks: 12\n"


def vista(*args: str) -> float:
    """Run the CLI (quiet), return its wall time; a failure ends the benchmark with its stderr."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "vista_core.cli", *args, "--quiet"], cwd=ROOT, capture_output=True,
                         text=True)
    if res.returncode != 0:
        raise SystemExit(f"vista {' '.join(args)} failed:\n{res.stderr}")
    return time.perf_counter() - t0


def build_maps(work: Path) -> list[Path]:
    runs = []
    for camera, trajectory, seed in FLIGHTS:
        name = f"{camera}-{trajectory}-s{seed}"
        seq, run = work / "sequences" / name, work / "runs" / name
        if not (run / "run.json").is_file():
            vista("simulate", "--scene", "highbay-1", "--camera", camera, "--trajectory", trajectory, "--seed", str(seed),
                  "--frames", "40", "--coverage", "0.4", "--out", str(seq), "--overwrite")
            vista("map", str(seq), "--out", str(run), "--tracker", "groundtruth", "--params", str(work / "params.yaml"),
                  "--workers", "1", "--overwrite")
        runs.append(run)
    return runs


def answers(fleet: dict) -> dict:
    return {"frames": [m["T_common_odom"] for m in fleet["maps"]],
            "pairs": [(p["verdict"], p["T_ab"], p["support"]) for p in fleet["pairs"]]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/vista-fleet-at-once"))
    ap.add_argument("--cluster", default="local:2")
    ap.add_argument("--at-once", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "fleet_at_once.json")
    args = ap.parse_args(argv)
    info = machine()
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "params.yaml").write_text(PARAMS)
    runs = build_maps(args.work)
    ways = {"this machine's threads": (), f"{args.cluster}, 1 pair at a time": ("--cluster", args.cluster,
                                                                                "--pairs-at-once", "1"),
            f"{args.cluster}, {args.at_once} pairs at once": ("--cluster", args.cluster,
                                                              "--pairs-at-once", str(args.at_once))}
    out: dict = {"benchmark": "fleet_at_once", "machine": info, "maps": [str(r) for r in runs], "params": PARAMS,
                 "ways": {}}
    first = None
    for k, (label, extra) in enumerate(ways.items()):
        folder = args.work / f"fleet-{k}"
        cmd = ["fleet", *map(str, runs), "--out", str(folder), "--params", str(args.work / "params.yaml"), "--overwrite",
               *extra]
        wall = vista(*cmd)
        fleet = json.loads((folder / "fleet.json").read_text())
        pairs = []
        for p in fleet["pairs"]:
            search = json.loads((folder / p["folder"] / "match" / "match.json").read_text())["wall_s"]
            pairs.append({"pair": f"{p['i']}-{p['j']}", "seconds": p["seconds"], "search_wall_s": search,
                          "not_search_s": round(p["seconds"] - search, 3)})
        got = answers(fleet)
        first = first or got
        out["ways"][label] = {"command": "vista " + " ".join(cmd), "wall_s": round(wall, 1), "timings": fleet["timings"],
                              "pairs": pairs, "same_answers_as_the_first": got == first,
                              "placed": fleet["placed"]}
        print(f"{label}: {wall:.1f} s, {fleet['placed']} of {fleet['n_maps']} placed, "
              f"same answers: {got == first}", flush=True)
    out["load_average_at_end"] = list(__import__("os").getloadavg())
    costs = json.loads((ROOT / "benchmarks" / "results" / "fleet.json").read_text())["costs"]
    out["estimate_100_maps"] = {"costs_from": "benchmarks/results/fleet.json",
                                "one_pair_at_a_time": estimate(costs, machines=(1, 4, 16, 64, 256)),
                                "8_pairs_at_once": estimate(costs, machines=(1, 4, 16, 64, 256), at_once=8)}
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0 if all(w["same_answers_as_the_first"] for w in out["ways"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
