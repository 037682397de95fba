"""``vista experiment NAME --out DIR``: the paper's tables on the simulated world, VISTA beside the baselines.

Each experiment is a list of comparisons (two sequences and a parameter preset) and the
methods to run on them. Every step writes its own folder under DIR and is skipped when
that folder exists, so an interrupted run resumes where it stopped::

    DIR/sequences/NAME/          simulated sequences (`vista simulate`)
    DIR/runs/NAME-PROMPT/        maps (`vista map`, the default tracker with that prompt)
    DIR/matches/CMP-METHOD/      searches (`vista match` or a baseline) + evaluation.json
    DIR/orb/CMP/                 the ORB + RANSAC baseline
    DIR/results-NAME.json, DIR/results-NAME.md, DIR/pr-NAME-CMP.png

Experiments may share DIR: what one has made (e.g. highbay's maps and searches) is reused
by the next (ablation, cost).

Simulation and mapping run in parallel over sequences (one process each); the searches
then use all cores in turn. A nadir/nadir pair is the same lawnmower flown twice (another
odometry frame, drift and sensor noise: ``seed``): the camera-footprint relevance test of
the ORB baseline needs similar headings (a footprint turned by 90° never reaches IoU 0.667).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.errors import VistaError
from vista_core.params import VistaParams, preset

METHODS = ("vista", "vista-box", "vista-point", "id-order", "sos-match", "orb")
METHOD_LABELS = {"vista": "VISTA", "vista-box": "VISTA, box prompts", "vista-point": "VISTA, point prompts",
                 "id-order": "VISTA, id-ordered submaps", "sos-match": "SOS-Match (style)", "orb": "ORB + RANSAC"}

# The paper's published figures (recall at 100/90/80 % precision, %) for the baselines that
# need model weights; listed for reference, never measured here.
PAPER = {
    "highbay-1 nadir/oblique": {"SOS-Match": (None, 0.4, 0.8), "ORB + RANSAC": (None, 0.2, 4.0),
                                "AnyLoc": (0.03, 1.0, 5.0), "SuperPoint + SuperGlue": (0.1, 11.0, 18.0),
                                "LoFTR": (0.3, 3.0, 4.0), "VISTA": (33.3, 33.3, 40.1)},
    "highbay-0 nadir/oblique": {"SOS-Match": (8.0, 8.0, 8.0), "ORB + RANSAC": (0.0, 4.0, 10.0),
                                "AnyLoc": (0.0, 0.3, 0.5), "SuperPoint + SuperGlue": (1.0, 18.0, 25.0),
                                "LoFTR": (0.03, 6.0, 7.0), "VISTA": (17.0, 36.0, 41.0)},
    "highbay-1 nadir/nadir": {"VISTA": (83.5, 88.6, 88.6)},
    "highbay-0 nadir/nadir": {"VISTA": (85.0, 90.0, 90.0)},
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


@dataclass(frozen=True)
class Seq:
    """A simulated sequence of the benchmark."""

    scene: str
    camera: str = "nadir"
    trajectory: str = "lawnmower"
    season: str | None = None
    seed: int = 0
    frames: int | None = None

    @property
    def name(self) -> str:
        parts = [self.scene, self.season, self.camera, self.trajectory, f"s{self.seed}",
                 f"f{self.frames}" if self.frames else None]
        return "-".join(p for p in parts if p)

    def config(self, workers: int = 1):
        from vista_core.simulation.simulate import SimulationConfig
        return SimulationConfig(scene=self.scene, camera=self.camera, trajectory=self.trajectory, season=self.season,
                                seed=self.seed, frames=self.frames, workers=workers)


@dataclass(frozen=True)
class Comparison:
    name: str        # e.g. "highbay-1 nadir/oblique"
    a: Seq
    b: Seq
    preset: str = "exp1"
    methods: tuple[str, ...] = ("vista", "sos-match", "orb")
    overrides: tuple = ()   # ((section, field, value), ...) over the preset

    @property
    def slug(self) -> str:
        return self.name.replace(" ", "_").replace("/", "-")

    def params(self) -> VistaParams:
        changes: dict = {}
        for section, key, value in self.overrides:
            changes.setdefault(section, {})[key] = value
        return preset(self.preset).replace(**changes) if changes else preset(self.preset)


def _highbay(scene: str, exp: str, methods=("vista", "sos-match", "orb"), frames=None) -> list[Comparison]:
    n = Seq(scene, "nadir", "lawnmower", frames=frames)
    return [Comparison(f"{scene} nadir/nadir", n, Seq(scene, "nadir", "lawnmower", seed=1, frames=frames), exp, methods),
            Comparison(f"{scene} nadir/oblique", n, Seq(scene, "oblique", "loop", seed=1, frames=frames), exp, methods)]


def _season(a: str, b: str) -> Comparison:
    return Comparison(f"{a} vs {b}", Seq("forest", "nadir", "lawnmower", a), Seq("forest", "nadir", "lawnmower", b, seed=1),
                      "forest")


EXPERIMENTS: dict[str, list[Comparison]] = {
    "highbay": _highbay("highbay-1", "exp1") + _highbay("highbay-0", "exp0"),
    "seasons": [_season("summer-1", "summer-2"), _season("winter-1", "winter-2"),
                _season("early-spring", "late-spring"), _season("late-spring", "summer-2")],
    "ablation": [Comparison("highbay-1 nadir/oblique", Seq("highbay-1", "nadir", "lawnmower"),
                            Seq("highbay-1", "oblique", "loop", seed=1), "exp1",
                            ("vista", "vista-box", "vista-point", "id-order"))],
    # small versions of every table, for the tests: 60 frames, small submaps
    "quick": [Comparison("highbay-1 nadir/nadir", Seq("highbay-1", "nadir", "lawnmower", frames=60),
                         Seq("highbay-1", "nadir", "lawnmower", seed=1, frames=60), "exp1",
                         ("vista", "vista-point", "id-order", "sos-match", "orb"),
                         (("submaps", "max_landmarks", 15),))],
}
EXPERIMENTS["cost"] = EXPERIMENTS["highbay"]
TABLES = {"highbay": ("recall",), "seasons": ("recall",), "cost": ("cost",), "ablation": ("ablation", "recall"),
          "quick": ("recall", "cost", "ablation")}


# ----------------------------------------------------------------------------- steps

def _prompt(method: str) -> str:
    return {"vista-box": "box", "vista-point": "point"}.get(method, "mask")


def _run_dir(out: Path, seq: Seq, prompt: str) -> Path:
    return out / "runs" / f"{seq.name}-{prompt}"


def _simulate_and_map(_shared, job: tuple) -> str:
    """One sequence: simulate (if missing), then map with each prompt (if missing)."""
    out, seq, prompts, params_by_prompt = job
    from vista_core.mapping.runs import run_map
    from vista_core.simulation.simulate import simulate
    out = Path(out)
    root = out / "sequences" / seq.name
    if not (root / "simulation.json").exists():
        simulate(seq.config(workers=1), root, overwrite=True, progress=False)
    for prompt in prompts:
        run = _run_dir(out, seq, prompt)
        if not (run / "run.json").exists():
            run_map(root, run, params_by_prompt[prompt], overwrite=True, workers=1, progress=False)
    return seq.name


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[experiment] {msg}", flush=True)


def _recall_table(curve: list[dict]) -> dict:
    from vista_core.evaluation import recall_at_precision
    return {str(lv): recall_at_precision(curve, lv / 100) for lv in (100, 90, 80, 50)}


def _match_method(out: Path, cmp: Comparison, method: str, workers: int, quiet: bool) -> dict:
    from vista_core.evaluation import evaluate
    from vista_core.io_utils import atomic_write_text
    from vista_core.mapping.runs import load_run
    from vista_core.matching import submaps as submaps_mod
    from vista_core.matching.match_files import load_match, save_match
    from vista_core.matching.search import search
    from vista_core.params import to_dict
    params = cmp.params()
    prompt = _prompt(method)
    ra, rb = load_run(_run_dir(out, cmp.a, prompt)), load_run(_run_dir(out, cmp.b, prompt))
    folder = out / "matches" / f"{cmp.slug}-{method}"
    if not (folder / "evaluation.json").exists():
        t0 = time.perf_counter()
        if method == "sos-match":
            from vista_core.baselines.sos_match import SosParams, sos_search
            res = sos_search(ra, rb, params, SosParams(), workers, progress=not quiet)
        else:
            if method == "id-order":  # SOS-Match's submaps (creation order), VISTA's plain consistency
                from vista_core.baselines.sos_match import id_order_submaps
                sa, sb = id_order_submaps(ra, params), id_order_submaps(rb, params)
            else:
                sa = submaps_mod.build(ra.map.mu, params.submaps, ra.camera_tilt_deg)
                sb = submaps_mod.build(rb.map.mu, params.submaps, rb.camera_tilt_deg)
            res = search(ra.map.mu, rb.map.mu, sa, sb, params, workers, progress=not quiet)
        extra = {"run_a": str(ra.root.resolve()), "run_b": str(rb.root.resolve()), "params": to_dict(params),
                 "method": method}
        save_match(res, folder, extra, overwrite=True)
        ev = evaluate(load_match(folder), ra, rb, params.evaluation)
        ev["wall_s"] = round(time.perf_counter() - t0, 2)
        atomic_write_text(folder / "evaluation.json", json.dumps(ev, indent=2) + "\n")
        _log(f"{cmp.name}: {METHOD_LABELS[method]} done in {ev['wall_s']:.0f} s", quiet)
    ev = json.loads((folder / "evaluation.json").read_text(encoding="utf-8"))
    top = top_hypotheses(load_match(folder), ra, rb, params)
    secs = ev["time_per_pair_ms"]
    n_pairs = ev["n_pairs"]
    return {"recall": _recall_table(ev["pr_curve"]), "pr_curve": ev["pr_curve"], "n_pairs": n_pairs,
            "n_relevant": ev["n_relevant"], "time_per_pair_ms": secs,
            "map_mb": [ev["map_bytes"]["a"] / 1e6, ev["map_bytes"]["b"] / 1e6],
            "map_accuracy": ev.get("map_accuracy"), "wall_s": ev.get("wall_s"), "top": top}


def top_hypotheses(match, run_a, run_b, params: VistaParams, k: int = 10) -> dict:
    """How many of the k strongest hypotheses (largest |S|, then score; not pruned) carry a correct
    T_AB: the question a user asks (where does B sit in A?), whatever the relevance test says."""
    from vista_core.evaluation import pair_labels
    _, _, correct = pair_labels(match, run_a.map.mu, run_b.map.mu, run_a.sequence(), run_b.sequence(),
                                params.evaluation)
    idx = match.pairs.ranked(k)
    return {"k": int(len(idx)), "correct": int(correct[idx].sum()),
            "first_correct": bool(correct[idx[0]]) if len(idx) else False}


def _orb_method(out: Path, cmp: Comparison, workers: int, quiet: bool) -> dict:
    from vista_core.baselines.orb_ransac import OrbParams, run_orb
    from vista_core.io_utils import atomic_write_text
    folder = out / "orb" / cmp.slug
    if not (folder / "wall.json").exists():
        t0 = time.perf_counter()
        run_orb(out / "sequences" / cmp.a.name, out / "sequences" / cmp.b.name, folder, OrbParams(),
                cmp.params().evaluation, workers, progress=not quiet)
        wall = round(time.perf_counter() - t0, 2)
        atomic_write_text(folder / "wall.json", json.dumps({"wall_s": wall}) + "\n")
        _log(f"{cmp.name}: ORB + RANSAC done in {wall:.0f} s", quiet)
    res = json.loads((folder / "result.json").read_text(encoding="utf-8"))
    res["wall_s"] = json.loads((folder / "wall.json").read_text(encoding="utf-8"))["wall_s"]
    return {"recall": _recall_table(res["pr_curve"]), "pr_curve": res["pr_curve"], "n_pairs": res["n_pairs"],
            "n_relevant": res["n_relevant"], "time_per_pair_ms": res["time_per_pair_ms"],
            "map_mb": [res["map_bytes"]["a"] / 1e6, res["map_bytes"]["b"] / 1e6], "wall_s": res["wall_s"]}


def run_experiment(name: str, out: str | os.PathLike, workers: int = 0, quiet: bool = False) -> dict:
    """Run experiment ``name`` into ``out`` (resuming what is there); returns results.json's content."""
    from vista_core.io_utils import atomic_write_text
    from vista_core.parallel import parallel_map
    if name not in EXPERIMENTS:
        raise VistaError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or os.cpu_count() or 1
    comparisons = EXPERIMENTS[name]
    t0 = time.perf_counter()
    # sequences and the prompts each needs
    needs: dict[Seq, set[str]] = {}
    params_of: dict[Seq, VistaParams] = {}
    for cmp in comparisons:
        for seq in (cmp.a, cmp.b):
            needs.setdefault(seq, set()).update(_prompt(m) for m in cmp.methods if m != "orb")
            params_of[seq] = cmp.params()
    jobs = [(str(out), seq, sorted(prompts),
             {p: params_of[seq].replace(tracking={"prompt": p}) for p in prompts}) for seq, prompts in needs.items()]
    _log(f"{name}: {len(jobs)} sequences to simulate and map, {sum(len(c.methods) for c in comparisons)} searches", quiet)
    parallel_map(_simulate_and_map, jobs, None, workers, min_jobs=2, chunksize=1,
                 progress=None if quiet else "simulating and mapping", unit="sequence")
    results: dict = {"experiment": name, "comparisons": {}, "machine": {"cores": os.cpu_count()},
                     "pending": [c.name for c in comparisons]}

    def write() -> None:  # after every comparison, so an interrupted run still shows what it has
        results["wall_s"] = round(time.perf_counter() - t0, 1)
        atomic_write_text(out / f"results-{name}.json", json.dumps(results, indent=2) + "\n")
        atomic_write_text(out / f"results-{name}.md", markdown(results, TABLES[name]))

    for cmp in comparisons:
        row = {}
        for method in cmp.methods:
            row[method] = _orb_method(out, cmp, workers, quiet) if method == "orb" else \
                _match_method(out, cmp, method, workers, quiet)
        results["comparisons"][cmp.name] = {"a": cmp.a.name, "b": cmp.b.name, "preset": cmp.preset, "methods": row}
        results["pending"].remove(cmp.name)
        _plot(out / f"pr-{name}-{cmp.slug}.png", cmp.name, row)
        write()
    write()
    _log(f"{name}: results in {out / f'results-{name}.md'} ({results['wall_s']:.0f} s)", quiet)
    return results


# ----------------------------------------------------------------------------- reporting

def _plot(path: Path, title: str, row: dict) -> None:
    from vista_core.evaluation import plot_pr_curves
    plot_pr_curves({METHOD_LABELS[m]: r["pr_curve"] for m, r in row.items()}, path, title)


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def markdown(results: dict, tables: tuple[str, ...]) -> str:
    """The results as Markdown tables (recall in %), with the paper's figures beside them."""
    lines = [f"# Experiment `{results['experiment']}`", ""]
    comps = results["comparisons"]
    if "recall" in tables:
        lines += ["## Recall at precision (%)", ""]
        for name, c in comps.items():
            lines += [f"### {name}", "", f"`{c['a']}` vs `{c['b']}` (preset {c['preset']})", "",
                      "| method | R@100 | R@90 | R@80 | relevant / pairs | top-10 hypotheses correct | source |",
                      "|---|---|---|---|---|---|---|"]
            for method, r in c["methods"].items():
                rec = r["recall"]
                top = r.get("top")
                tops = "–" if not top else f"{top['correct']} / {top['k']}" + (" (1st ✓)" if top["first_correct"] else "")
                lines.append(f"| {METHOD_LABELS[method]} | {_pct(rec['100'])} | {_pct(rec['90'])} | {_pct(rec['80'])} "
                             f"| {r['n_relevant']} / {r['n_pairs']} | {tops} | measured |")
            for method, vals in PAPER.get(name, {}).items():
                cells = " | ".join("–" if v is None else f"{v:.1f}" for v in vals)
                lines.append(f"| {method} | {cells} | | | paper (real data) |")
            lines.append("")
    if "ablation" in tables:
        lines += ["## Ablation: prompts and submaps (recall %, at 100 / 90 / 50 % precision)", "",
                  "| comparison | method | R@100 | R@90 | R@50 |", "|---|---|---|---|---|"]
        for name, c in comps.items():
            for method, r in c["methods"].items():
                if method == "orb":
                    continue
                rec = r["recall"]
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {_pct(rec['100'])} | {_pct(rec['90'])} | {_pct(rec['50'])} |")
        lines.append("")
    if "cost" in tables:
        lines += ["## Map size and search time", "",
                  "| comparison | method | map size (MB, A / B) | time per comparison (ms, mean ± std) | comparisons "
                  "| whole search (s, 2 cores) |",
                  "|---|---|---|---|---|---|"]
        for name, c in comps.items():
            for method, r in c["methods"].items():
                t = r["time_per_pair_ms"]
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {r['map_mb'][0]:.3f} / {r['map_mb'][1]:.3f} "
                             f"| {t['mean']:.1f} ± {t['std']:.1f} | {r['n_pairs']} | {r.get('wall_s') or 0:.0f} |")
        lines += ["", "A comparison is one submap pair (VISTA, SOS-Match) or one keyframe pair (ORB). "
                  "The paper's figures (real data; map size MB, runtime per comparison s ± std): " +
                  "; ".join(f"{k} {v[0]} MB, {v[1]} ± {v[2]} s" for k, v in PAPER_COST.items()), ""]
    if results.get("pending"):
        lines.append(f"Not run yet (the command resumes): {', '.join(results['pending'])}.")
        lines.append("")
    lines.append(f"Wall time {results['wall_s']:.0f} s on {results['machine']['cores']} cores.")
    return "\n".join(lines) + "\n"
