"""Issue 19's R@90 regression: the highbay experiment rerun with the least certain landmarks kept out, as JSON.

    python benchmarks/sigma_gate_rerun.py --results DIR --out-dir WORK [--fraction 0.5] [--seeds 3] [--resume]
                                          [--out benchmarks/results/sigma_gate_rerun.json]

DIR is a ``vista experiment highbay --out DIR --seeds 3`` folder (the previous session's rerun). WORK
gets a copy of it in which every oblique run's map.vmap keeps only the landmarks whose largest
standard deviation σ_max is at most ``fraction`` x the submap window w (0.5: 1 m for w = 2 m); the
nadir runs and the match folders of the conditions without an oblique map are linked, not copied
(their maps keep every landmark at this fraction: their largest σ_max is 0.54 m). The experiment is
then run there with the ``vista`` method, and each condition's map-level answers and R@100/90/80
(hull IoU, pooled) are written beside the previous round's and the rerun's without the gate
(``--baseline``: benchmarks/results/experiments_rerun.json, issue 19's criterion: R@90 within 2 points
of the previous round's, answers no worse). This asks what a σ gate before Ω and the windows
would do, before it is built into the submaps: removing a landmark from the map and keeping it out
of Ω and the windows give the same submaps and the same all-to-all search. (The gate is now the
default, ``submaps.max_sigma_fraction``; ``experiments_rerun.py`` on a rerun with it gives the same
figures, benchmarks/results/experiments_rerun_gate.json; run now, this script's gated copies and
the default's own gate agree, so it gives those figures again.) ``--resume``: WORK was
prepared before (by this script, or by hand the same way); the experiment resumes there and the
landmarks left out are read from the two folders' maps.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
from _common import ROOT, machine, write_json

import numpy as np

from vista_core.experiments.runner import run_experiment
from vista_core.mapping import landmark_map
from vista_core.params import preset


def prepare(src: Path, work: Path, fraction: float, window: float) -> None:
    """WORK as a copy of SRC with the oblique maps gated (σ_max at most ``fraction`` x ``window``)."""
    (work / "runs").mkdir(parents=True)
    (work / "matches").mkdir()
    os.symlink(src.resolve() / "sequences", work / "sequences")
    for run in sorted((src / "runs").iterdir()):
        if not run.name.startswith("highbay-"):
            continue
        if "oblique" not in run.name:
            os.symlink(run.resolve(), work / "runs" / run.name)
            continue
        shutil.copytree(run, work / "runs" / run.name)
        m = landmark_map.load(run / "map.vmap")
        keep = _sigma_max(m) <= fraction * window
        landmark_map.save(m.subset(keep), work / "runs" / run.name / "map.vmap")
    for match in (src / "matches").iterdir():  # conditions whose maps are all nadir: unchanged
        if match.name.startswith(("highbay-1_nadir-nadir-", "highbay-1__maps_that_do_not_overlap-")) \
                and match.name.endswith("-vista"):
            os.symlink(match.resolve(), work / "matches" / match.name)


def _sigma_max(m) -> np.ndarray:
    return np.sqrt(np.linalg.eigvalsh(m.cov)[:, -1])


def left_out(src: Path, work: Path, fraction: float, window: float) -> dict:
    """Per oblique run: its landmarks, those WORK's map left out and their σ_max (checked against the rule)."""
    out = {}
    for run in sorted((work / "runs").glob("highbay-*oblique*")):
        full, gated = landmark_map.load(src / "runs" / run.name / "map.vmap"), landmark_map.load(run / "map.vmap")
        gone = ~np.isin(full.ids, gated.ids)
        sigma = _sigma_max(full)
        assert np.array_equal(gone, sigma > fraction * window), run  # WORK holds what the rule keeps
        out[run.name] = {"landmarks": len(full), "left_out": int(gone.sum()),
                         "left_out_sigma_max_m": sorted(round(float(x), 3) for x in sigma[gone])}
    return out


def figures(results: dict) -> dict:
    out = {}
    for name, c in results["conditions"].items():
        m = c["methods"]["vista"]
        h = m["pooled"]["hull_iou"]
        loc = m["localization"]
        out[name] = {"n_relevant": h["n_relevant"], "recall": {k: round(v, 4) for k, v in h["recall"].items()},
                     "success": loc["success"], "flight_pairs": loc["n"], "localized": loc["localized"],
                     "ambiguous": loc["ambiguous"], "median_translation_error_m": loc["median_translation_error_m"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, required=True, help="the previous rerun's experiment folder")
    ap.add_argument("--out-dir", type=Path, required=True, help="a new folder for the gated copy")
    ap.add_argument("--fraction", type=float, default=0.5, help="σ_max limit as a fraction of the window w")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--baseline", type=Path, default=ROOT / "benchmarks" / "results" / "experiments_rerun.json")
    ap.add_argument("--resume", action="store_true", help="WORK was prepared before: resume the experiment there")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "sigma_gate_rerun.json")
    args = ap.parse_args()
    window = preset("exp1").submaps.window_size
    if not args.resume:
        if args.out_dir.exists():
            ap.error(f"{args.out_dir} exists: give a new folder (or --resume)")
        prepare(args.results, args.out_dir, args.fraction, window)
    gated = left_out(args.results, args.out_dir, args.fraction, window)
    res = run_experiment("highbay", args.out_dir, seeds=args.seeds, methods=("vista",), quiet=True)
    rows = {r["condition"]: r for r in json.loads(args.baseline.read_text(encoding="utf-8"))["rows"]
            if r["experiment"] == "highbay" and r["method"] == "vista"}
    gate = figures(res)
    comparison = {}
    for name, g in gate.items():
        r = rows.get(name)
        if r is None or "recall" not in r:  # maps that do not overlap: every localized answer is false
            comparison[name] = {"with_gate": g, "held": g["localized"] == 0,
                                "previous_round": r and r["localization"]["before"],
                                "rerun_without_gate": r and {k: v for k, v in r["localization"]["after"].items()
                                                             if k != "per_flight_pair"}}
            continue
        prev, rerun = r["recall"]["before"], r["recall"]["after"]
        r90 = round(100 * g["recall"]["90"], 1)
        comparison[name] = {
            "previous_round": {"R@90": prev["R@90"], "relevant": prev["relevant"],
                               "success": r["localization"]["before"]["success"]},
            "rerun_without_gate": {"R@90": rerun["R@90"], "relevant": rerun["relevant"],
                                   "success": r["localization"]["after"]["success"]},
            "with_gate": {**g, "R@90": r90},
            "held": bool(r90 >= prev["R@90"] - 2.0 and g["success"] >= r["localization"]["before"]["success"])}
    write_json(args.out, {"command": f"python benchmarks/sigma_gate_rerun.py --results {args.results} --out-dir "
                                     f"{args.out_dir} --fraction {args.fraction} --seeds {args.seeds}",
                          "machine": machine(), "fraction": args.fraction, "window_m": window, "gated": gated,
                          "conditions": comparison})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
