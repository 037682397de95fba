"""An experiment's results as Markdown tables, beside the paper's figures, and its precision-recall plots."""

from __future__ import annotations

from pathlib import Path

from vista_core.evaluation.protocol import plot_pr_curves
from vista_core.experiments.model import METHOD_LABELS
from vista_core.experiments.registry import PAPER, PAPER_COST


def plot(path: Path, title: str, row: dict) -> None:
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
