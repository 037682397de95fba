"""An experiment's figures from its steps' folders: curves pooled over the flight pairs, map-level success
with a Wilson interval, costs; a fleet's placements against the truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vista_core.evaluation.protocol import pr_curve, recall_at_precision
from vista_core.experiments.model import PROTOCOLS, FleetCase
from vista_core.localization.fleet import placement_errors
from vista_core.mapping.runs import load_run


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a proportion (95 % by default)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _recall(curve: list[dict]) -> dict:
    return {str(lv): recall_at_precision(curve, lv / 100) for lv in (100, 90, 80, 50)}


def pool_method(folders: list[Path], orb: bool = False) -> dict:
    """Figures of one method over the flight pairs' folders: pooled curves, localisation, cost."""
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


def evaluate_fleet(fleet: dict, folder: Path, case: FleetCase | None = None) -> dict:
    """A fleet's maps against the truth (placement errors, see ``fleet.placement_errors``) and its costs:
    per map pair the search's submap pairs and seconds, per map its mapping time."""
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
