"""Issue 20's 10-seed tables: descriptor top-k beside all-to-all and the SOS-Match-style baseline, as JSON.

    python benchmarks/experiments_10seeds.py --data DIR [--out benchmarks/results/experiments_10seeds.json]
                                             [--markdown] [--bootstrap N]

Reads what ``vista experiment highbay --out DIR --seeds 10`` and ``vista experiment seasons --out DIR
--seeds 10`` left in DIR (their match folders, runs and sequences; run the experiments with ``--methods
vista,vista-topk,sos-match`` or with every method) and writes, per experiment, condition and method:
map-level success (Wilson 95 %), localised/ambiguous answers, false localisations where the maps do not
overlap; per relevance protocol (hull IoU, shared objects, centre distance) the relevant pairs and
R@100/90/80 pooled over the flight pairs, each with a 95 % interval from a bootstrap over the flight
pairs (the pairs of one flight pair are not independent); the search's seconds per flight pair and ms
per submap pair. Then the issue's targets, each met or missed:

- map level, every overlapping flight pair: vista-topk's status is all-to-all's (or it succeeds where
  all-to-all fails), and where both localise its T_AB is within 0.05 m and 0.5 deg of all-to-all's;
  0 false localisations over the non-overlapping flight pairs (at least 10);
- nadir/oblique with take-off frames and the grid on the frame: R@90 at least 60 % over at least 100
  relevant pairs (hull IoU, the paper's protocol); on the centre-distance protocol (nadir/oblique,
  take-off frames, where the baseline runs) at least the SOS-Match-style baseline;
- seasons, pooled over the four season pairs: R@90 at least 80 % and at least the baseline, on the hull
  IoU and the centre-distance protocols.

``--markdown`` prints the tables for docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
from _common import ROOT, machine, write_json

import numpy as np

from vista_core.evaluation.protocol import pr_curve, recall_at_precision
from vista_core.experiments.model import METHOD_LABELS, PROTOCOLS
from vista_core.experiments.pooling import wilson_interval
from vista_core.experiments.registry import experiment
from vista_core.experiments.steps import match_folder, method_params, prompt_of, run_dir
from vista_core.localization.answer import localize
from vista_core.mapping.runs import load_run
from vista_core.matching.match_files import load_match

METHODS = ("vista", "vista-topk", "sos-match")
EXPERIMENTS = ("highbay", "seasons")
LEVELS = (100, 90, 80)
SAME_T_M, SAME_T_DEG = 0.05, 0.5
GRID_CONDITION = "highbay-1 nadir/oblique, takeoff frames, grid on the frame"
CENTRE_CONDITION = "highbay-1 nadir/oblique, takeoff frames"
SEASON_CONDITIONS = ("summer-1 vs summer-2", "winter-1 vs winter-2", "early-spring vs late-spring",
                     "late-spring vs summer-2")


def _labels(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "labels.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _recall(labels: list[dict], protocol: str) -> tuple[int, dict[str, float]]:
    cat = {k: np.concatenate([lab[k] for lab in labels]) for k in ("size", "pruned", "correct")}
    rel = np.concatenate([lab[f"relevant_{protocol}"] for lab in labels])
    curve = pr_curve(cat["size"], cat["pruned"], cat["correct"], rel)
    return int(rel.sum()), {str(lv): recall_at_precision(curve, lv / 100) for lv in LEVELS}


def pooled_recall(labels: list[dict], protocol: str, n_boot: int, rng: np.random.Generator) -> dict:
    """R@100/90/80 pooled over flight pairs' ``labels``, with a 95 % bootstrap interval over the flight pairs."""
    n_rel, recall = _recall(labels, protocol)
    boots = np.array([list(_recall([labels[i] for i in rng.integers(0, len(labels), len(labels))],
                                   protocol)[1].values()) for _ in range(n_boot)]) if n_boot else np.zeros((0, 3))
    ci = {str(lv): ([round(float(np.percentile(boots[:, j], 2.5)), 4), round(float(np.percentile(boots[:, j], 97.5)), 4)]
                    if len(boots) else None) for j, lv in enumerate(LEVELS)}
    return {"n_relevant": n_rel, "recall": {k: round(v, 4) for k, v in recall.items()}, "interval_95": ci}


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


@functools.lru_cache(maxsize=64)
def _run(folder: Path):
    """A run, loaded once for the methods that search it."""
    return load_run(folder)


def answer(out: Path, cond, k: int, method: str) -> dict:
    """The map-level answer of one flight pair and method, T_AB included (evaluation.json leaves it out)."""
    fa, fb = cond.flights(k)
    folder = match_folder(out, cond, k, method)
    ev = json.loads((folder / "evaluation.json").read_text(encoding="utf-8"))
    params = method_params(method, cond.params())
    if method == "sos-match":
        from vista_core.baselines.sos_match import SosParams
        params = SosParams().search_params(params)
    ra, rb = _run(run_dir(out, fa, prompt_of(method))), _run(run_dir(out, fb, prompt_of(method)))
    loc = localize(load_match(folder), ra.map.mu, rb.map.mu, ra.map.cov, rb.map.cov, params)
    assert loc.status == ev["localization"]["status"], (folder, loc.status)  # the experiment's own answer
    match = json.loads((folder / "match.json").read_text(encoding="utf-8"))
    return {"status": loc.status, "success": bool(ev["localization"]["success"]),
            "T_ab": None if loc.T_ab is None else loc.T_ab.tolist(), "error": ev["localization"]["error"],
            "search_s": match.get("wall_s"), "submap_pairs": match.get("n_pairs"),
            "ms_per_submap_pair": (match.get("time_per_pair_ms") or {}).get("mean")}


def condition_figures(out: Path, cond, seeds: int, n_boot: int, rng: np.random.Generator) -> dict:
    row: dict = {"overlapping": cond.overlapping, "methods": {}}
    for method in METHODS:
        if method not in cond.methods:
            continue
        ks = [k for k in range(seeds) if (match_folder(out, cond, k, method) / "labels.npz").exists()]
        if len(ks) < seeds:
            row["methods"][method] = {"missing_flight_pairs": [k for k in range(seeds) if k not in ks]}
            continue
        answers = [answer(out, cond, k, method) for k in ks]
        labels = [_labels(match_folder(out, cond, k, method)) for k in ks]
        ok = sum(a["success"] for a in answers)
        lo, hi = wilson_interval(ok, len(answers))
        errors = [a["error"] for a in answers if a["status"] == "localized" and a["error"]]
        row["methods"][method] = {
            "flight_pairs": len(ks), "success": ok, "success_wilson95": [round(lo, 3), round(hi, 3)],
            "localized": sum(a["status"] == "localized" for a in answers),
            "ambiguous": sum(a["status"] == "ambiguous" for a in answers),
            "false_localized": sum(a["status"] == "localized" for a in answers) if not cond.overlapping
            else sum(a["status"] == "localized" and not a["success"] for a in answers),
            "median_error": None if not errors else
            {"translation_m": round(float(np.median([e["translation_m"] for e in errors])), 4),
             "yaw_deg": round(float(np.median([e["yaw_deg"] for e in errors])), 3)},
            "protocols": {p: pooled_recall(labels, p, n_boot, rng) for p in PROTOCOLS},
            "search_s_total": round(float(sum(a["search_s"] or 0 for a in answers)), 1),
            "search_s_per_flight_pair": round(float(np.mean([a["search_s"] or 0 for a in answers])), 1),
            "ms_per_submap_pair": round(float(np.mean([a["ms_per_submap_pair"] or 0 for a in answers])), 2),
            "per_pair": answers, "_labels": labels}
    return row


def compare_maps(row: dict) -> dict | None:
    """vista-topk against all-to-all, flight pair by flight pair."""
    m = row["methods"]
    if "per_pair" not in m.get("vista", {}) or "per_pair" not in m.get("vista-topk", {}):
        return None
    verdicts = []
    for k, (a, b) in enumerate(zip(m["vista"]["per_pair"], m["vista-topk"]["per_pair"])):
        v = {"flight_pair": k, "all_to_all": a["status"], "topk": b["status"]}
        if a["status"] == "localized" and b["status"] == "localized":
            Ta, Tb = np.asarray(a["T_ab"]), np.asarray(b["T_ab"])
            v["dt_m"] = round(float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])), 4)
            v["dr_deg"] = round(_rotation_deg(Ta[:3, :3].T @ Tb[:3, :3]), 3)
            v["verdict"] = "same" if v["dt_m"] <= SAME_T_M and v["dr_deg"] <= SAME_T_DEG else "moved"
        elif a["status"] == b["status"]:
            v["verdict"] = "same"
        elif row["overlapping"] and b["success"] and not a["success"]:
            v["verdict"] = "better"
        else:
            v["verdict"] = "worse"
        verdicts.append(v)
    return {"per_pair": verdicts, "same_or_better": sum(v["verdict"] in ("same", "better") for v in verdicts),
            "flight_pairs": len(verdicts)}


def _pool(results: dict, exp: str, conditions: tuple[str, ...], method: str, protocol: str, n_boot: int,
          rng: np.random.Generator) -> dict | None:
    labels = []
    for c in conditions:
        m = results[exp]["conditions"].get(c, {}).get("methods", {}).get(method, {})
        if "_labels" not in m:
            return None
        labels += m["_labels"]
    return pooled_recall(labels, protocol, n_boot, rng)


def targets(results: dict, n_boot: int, rng: np.random.Generator) -> dict:
    out: dict = {}  # each target's "met": True, False, or None while its inputs are not all there
    # map level
    worse, compared, t_checked = [], 0, 0
    false_loc, non_overlap = 0, 0
    for exp, r in results.items():
        for name, row in r["conditions"].items():
            cmp = row.get("topk_vs_all_to_all")
            if cmp:
                compared += cmp["flight_pairs"]
                t_checked += sum("dt_m" in v for v in cmp["per_pair"])
                worse += [f"{name}, flight pair {v['flight_pair']}: {v['all_to_all']} -> {v['topk']}"
                          + (f" (dT {v['dt_m']} m, {v['dr_deg']} deg)" if "dt_m" in v else "")
                          for v in cmp["per_pair"] if v["verdict"] not in ("same", "better")]
            topk = row["methods"].get("vista-topk", {})
            if not row["overlapping"] and "flight_pairs" in topk:
                non_overlap += topk["flight_pairs"]
                false_loc += topk["false_localized"]
    out["map_level_unchanged"] = {"flight_pairs_compared": compared, "both_localised": t_checked,
                                  "not_same": worse, "met": None if compared == 0 else not worse}
    out["no_false_localisation"] = {"non_overlapping_flight_pairs": non_overlap, "false_localized": false_loc,
                                    "met": non_overlap >= 10 and false_loc == 0}
    grid = results["highbay"]["conditions"].get(GRID_CONDITION, {}).get("methods", {}).get("vista-topk", {})
    if "protocols" in grid:
        h = grid["protocols"]["hull_iou"]
        out["nadir_oblique_grid_r90"] = {"r90": h["recall"]["90"], "n_relevant": h["n_relevant"],
                                         "interval_95": h["interval_95"]["90"], "target": 0.6, "min_relevant": 100,
                                         "met": h["recall"]["90"] >= 0.6 and h["n_relevant"] >= 100}
    cen = results["highbay"]["conditions"].get(CENTRE_CONDITION, {}).get("methods", {})
    if "protocols" in cen.get("vista-topk", {}) and "protocols" in cen.get("sos-match", {}):
        a = cen["vista-topk"]["protocols"]["center_distance"]["recall"]["90"]
        b = cen["sos-match"]["protocols"]["center_distance"]["recall"]["90"]
        out["nadir_oblique_centre_distance_vs_baseline"] = {"topk_r90": a, "sos_match_r90": b, "met": a >= b}
    if "seasons" in results:
        for protocol in ("hull_iou", "center_distance"):
            t = _pool(results, "seasons", SEASON_CONDITIONS, "vista-topk", protocol, n_boot, rng)
            s = _pool(results, "seasons", SEASON_CONDITIONS, "sos-match", protocol, n_boot, rng)
            v = _pool(results, "seasons", SEASON_CONDITIONS, "vista", protocol, n_boot, rng)
            if t is None or s is None:
                continue
            out[f"seasons_{protocol}_r90"] = {
                "topk": t, "all_to_all": v, "sos_match": s, "target": 0.8,
                "met": t["recall"]["90"] >= 0.8 and t["recall"]["90"] >= s["recall"]["90"]}
    return out


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k != "_labels"}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def markdown(data: dict) -> str:
    def pct(x) -> str:
        return "–" if x is None else f"{100 * x:.1f}"

    def ci(iv) -> str:
        return "" if not iv else f" ({pct(iv[0])}-{pct(iv[1])})"

    lines = []
    for exp, r in data["experiments"].items():
        lines += [f"#### {exp}, {r['seeds']} flight pairs per condition", "",
                  "| condition | method | success (Wilson 95 %) | localised / ambiguous | false | "
                  "hull IoU: rel. pairs, R@100 / R@90 / R@80 (95 % CI of R@90) | shared objects: rel., R@90 | "
                  "centre distance: rel., R@90 | search s per flight pair | ms per submap pair |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, row in r["conditions"].items():
            for method, m in row["methods"].items():
                if "protocols" not in m:
                    lines.append(f"| {name} | {METHOD_LABELS[method]} | missing flight pairs {m['missing_flight_pairs']} |"
                                 " | | | | | | |")
                    continue
                h, s, c = (m["protocols"][p] for p in PROTOCOLS)
                lo, hi = m["success_wilson95"]
                lines.append(
                    f"| {name} | {METHOD_LABELS[method]} | {m['success']}/{m['flight_pairs']} ({pct(lo)}-{pct(hi)} %) | "
                    f"{m['localized']} / {m['ambiguous']} | {m['false_localized']} | {h['n_relevant']}: "
                    f"{pct(h['recall']['100'])} / {pct(h['recall']['90'])} / {pct(h['recall']['80'])}"
                    f"{ci(h['interval_95']['90'])} | {s['n_relevant']}: {pct(s['recall']['90'])}"
                    f"{ci(s['interval_95']['90'])} | {c['n_relevant']}: {pct(c['recall']['90'])}"
                    f"{ci(c['interval_95']['90'])} | {m['search_s_per_flight_pair']:g} | {m['ms_per_submap_pair']:g} |")
        lines.append("")
    lines += ["#### Targets", "", "| target | figure | met |", "|---|---|---|"]
    for key, t in data["targets"].items():
        shown = {k: v for k, v in t.items() if k not in ("met", "topk", "all_to_all", "sos_match")}
        if "topk" in t:
            shown.update(topk_r90=t["topk"]["recall"]["90"], topk_interval=t["topk"]["interval_95"]["90"],
                         sos_match_r90=t["sos_match"]["recall"]["90"],
                         all_to_all_r90=None if t["all_to_all"] is None else t["all_to_all"]["recall"]["90"])
        verdict = "pending (all-to-all not run yet)" if t["met"] is None else "met" if t["met"] else "**missed**"
        lines.append(f"| {key} | {json.dumps(shown)} | {verdict} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the experiments' --out folder")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "experiments_10seeds.json")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--bootstrap", type=int, default=500, help="resamples of the flight pairs for the intervals")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    results: dict = {}
    for exp in EXPERIMENTS:
        summary = args.data / f"results-{exp}.json"
        if not summary.exists():
            continue
        ran = json.loads(summary.read_text(encoding="utf-8"))
        conds = {}
        for cond in experiment(exp).conditions:
            row = condition_figures(args.data, cond, args.seeds, args.bootstrap, rng)
            row["topk_vs_all_to_all"] = compare_maps(row)
            conds[cond.name] = row
        results[exp] = {"seeds": args.seeds, "wall_s_of_last_run": ran.get("wall_s"), "conditions": conds}
    data = {"command": f"python benchmarks/experiments_10seeds.py --data {args.data}", "machine": machine(),
            "experiments": results, "targets": targets(results, args.bootstrap, rng) if "highbay" in results else {}}
    data = _strip(data)
    write_json(args.out, data)
    if args.markdown:
        print(markdown(data))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
