"""Online localisation (``vista experiment online``) against the issue's targets, as JSON.

    python benchmarks/online.py [--data DIR] [--out FILE] [--seeds N] [--quick] [--only SUBSTRING]

Runs the experiment into DIR (default data/online-bench; it resumes) and writes per condition: first-fix
frames and seconds (medians over the flight pairs localised, and how many were), false ``localized``
events (target 0), flips after the first fix, per-update latency median and p95 (target: median at most
2 s), the real-time factor (target at least 1), and how many final answers equal the offline ones. The
full experiment is 4 conditions x 10 flight pairs of 150-200 frames: hours on 2 cores. ``--quick`` runs
``online-quick`` (40-frame flights over the hall's middle, 12-landmark submaps: minutes); ``--only NAME``
(repeatable) keeps the conditions of these names; ``--update-every N`` streams with another update cadence.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
from _common import ROOT, machine, write_json

import numpy as np

from vista_core.experiments.online import run_online_experiment
from vista_core.experiments.registry import EXPERIMENTS
from vista_core.runtime.parallel import worker_count

TARGETS = {"false_localized": 0, "latency_median_s_at_most": 2.0, "real_time_factor_at_least": 1.0}
ONLINE_OPTIONS = (("update_every", "--update-every", "u"), ("confirm_updates", "--confirm-updates", "c"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "online-bench")
    ap.add_argument("--out", type=Path, default=None,
                    help="default benchmarks/results/online[_quick][_uN].json")
    ap.add_argument("--seeds", type=int, default=None, help="flight pairs per condition (default: the experiment's)")
    ap.add_argument("--quick", action="store_true", help="the online-quick experiment")
    ap.add_argument("--only", action="append", default=None, help="only the condition of this name (repeatable)")
    ap.add_argument("--update-every", type=int, default=None,
                    help="online.update_every for every condition (default: the experiment's)")
    ap.add_argument("--confirm-updates", type=int, default=None,
                    help="online.confirm_updates for every condition (default: the parameter's, 2; 1: report at once)")
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args()
    exp = EXPERIMENTS["online-quick" if args.quick else "online"]
    # (online field, its option, the output name's suffix) of the options given
    online = [(field, option, suffix, getattr(args, field)) for field, option, suffix in ONLINE_OPTIONS
              if getattr(args, field) is not None]
    cadence = "".join(f"_{suffix}{value}" for _, _, suffix, value in online)
    out = args.out or ROOT / "benchmarks" / "results" / f"online{'_quick' if args.quick else ''}{cadence}.json"
    if args.only:
        unknown = set(args.only) - {c.name for c in exp.conditions}
        if unknown:
            ap.error(f"no condition {sorted(unknown)[0]!r} in {exp.name} (known: {', '.join(c.name for c in exp.conditions)})")
        exp = replace(exp, conditions=tuple(c for c in exp.conditions if c.name in args.only))
    if online:
        extra = tuple(("online", field, value) for field, _, _, value in online)
        exp = replace(exp, conditions=tuple(replace(c, overrides=c.overrides + extra) for c in exp.conditions))
    seeds = args.seeds or exp.seeds
    t0 = time.perf_counter()
    res = run_online_experiment(exp, seeds, args.data, worker_count(args.workers), quiet=False)
    summary = {}
    for name, c in res["conditions"].items():
        summary[name] = {k: v for k, v in c.items() if k != "per_pair"}
        # the frame rate the loop keeps up with: frames over processing seconds
        summary[name]["keeps_up_with_fps_median"] = round(float(np.median([r["frames"] / r["wall_s"]
                                                                           for r in c["per_pair"]])), 2)
        summary[name]["frame_rate_fps"] = round(float(np.median([(r["frames"] - 1) / r["flight_s"]
                                                                 for r in c["per_pair"]])), 2)
        summary[name]["targets_met"] = {
            "false_localized": c["false_localized"] == 0,
            "latency_median": c["latency_median_s"] is not None
            and c["latency_median_s"] <= TARGETS["latency_median_s_at_most"],
            "real_time_factor": c["real_time_factor_median"] is not None
            and c["real_time_factor_median"] >= TARGETS["real_time_factor_at_least"],
            "fix_within_quarter_after_overlap": None if not c["overlapping"]
            else c["fix_within_quarter_after_overlap"] == c["flight_pairs"]}
    command = "python benchmarks/online.py" + (" --quick" if args.quick else "") + f" --seeds {seeds}" \
        + "".join(f" --only '{name}'" for name in args.only or ()) \
        + "".join(f" {option} {value}" for _, option, _, value in online) \
        + (f" --data {args.data}" if args.data != ROOT / "data" / "online-bench" else "")
    write_json(out, {"experiment": exp.name, "seeds": seeds, "command": command, "targets": TARGETS,
                          "machine": machine(), "wall_s": round(time.perf_counter() - t0, 1),
                          "conditions": summary, "per_pair": {n: c["per_pair"] for n, c in res["conditions"].items()}})


if __name__ == "__main__":
    main()
