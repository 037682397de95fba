"""Search speed on the demo maps, and what each speed option costs in answers; writes JSON.

    python benchmarks/search_speed.py [--data data] [--out benchmarks/results/search_speed.json]
                                      [--parts abcde] [--workers 0] [--quick [--pairs 300] [--seed 0]]

(a) ``search.search`` (the ``vista match`` path) on every demo submap pair, on all cores:
    wall time, ms per pair per core (wall x threads / pairs), the per-pair times; checked bit
    for bit against the demo's saved match (made by ``vista demo``). This is the exact result
    (c), (d) and (e) compare with.
(b) CLIPPER affinity + solve on the reference generator's all-to-all cases at n = 50 and
    n = 100 (``_common.generator_case``, as benchmarks/backend.py makes them), best of 5 (2 with
    ``--quick``): the compiled per-pair path (``engine.match_points``) and the numpy path
    (``clipper_reference.consistency_graph`` + ``solve_graph``; also its loop in numpy), same selection checked.
(c) The solver options of ``ClipperParams`` on every pair: ``tolerance_scale`` 10 / 100 / 1000
    and ``kcore_pruning: on`` (each a ``search``), against (a); ``warm_start: on``: the pairs
    re-matched under γ + 0.1 m starting from their γ = 0.2 m solutions, through
    ``rematch.Rematcher`` (γ = 0.2 m search first, then γ + 0.1 m warm, then γ + 0.1 m from
    u0 = 1, the exact answer it is compared with). Per option: the share of pairs whose
    selected set is the exact path's (and bit-identical answers), R@100/90/80 and their change
    (``evaluation.pair_labels``-style labels: the demo's ground truth), time per pair.
(d) The exact skipping: ``PairEngine(..., skip_bounded=False)`` on every pair against (a)
    (skipping on): pairs bounded, each bounded pair's |S| < 3 without the skip, every other
    pair bit-identical, PR curve, R@p and hypotheses at every S_max identical, time.
(e) The approximate prefilter ``search.prefilter_top_k`` at K = 5, 10, 20 % of B's submaps:
    speed-up of the whole search over (a), R@100/90/80 lost, relevant pairs kept, and the
    matched pairs checked bit-identical to (a).

``--quick`` does all of it on a fixed sample of ``--pairs`` pairs (seed ``--seed``) plus
every relevant pair (the demo has only a handful; R@p on the sample is optimistic, its
precision lacking most false hypotheses); its warm-start part re-matches pair by pair on
one thread (``Rematcher.match_pair``). A smoke run of a few minutes.

The default, every pair, runs about ten whole searches of the demo's 5,795 pairs: (a) 1,
(c) 7 (tolerance x 3, faster; k-core, slower; the Rematcher's γ, warm and cold), (d) 1, (e)
about 0.35. One whole search takes about 3-5 minutes on 2 quiet cores (60-80 ms per pair
per core), so the whole script about 40-60 minutes, most of it in (c). ``--parts`` picks
parts ((a) runs whenever (c), (d) or (e) need it); the JSON is rewritten after each part.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.matching.engine import PairEngine
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairSet
from vista_core.matching.prefilter import candidate_mask
from vista_core.matching.rematch import Rematcher
from vista_core.matching.search import SearchResult, pair_inputs, search


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "search_speed.json")
    ap.add_argument("--parts", default="abcde", help="which parts to run, e.g. 'ab' (default: all)")
    ap.add_argument("--workers", type=int, default=0, help="threads (0: every core)")
    ap.add_argument("--quick", action="store_true", help="a sample of --pairs pairs instead of every pair")
    ap.add_argument("--pairs", type=int, default=300, help="with --quick: pairs sampled")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tolerance", type=float, nargs="+", default=[10.0, 100.0, 1000.0])
    ap.add_argument("--prefilter", type=float, nargs="+", default=[0.05, 0.10, 0.20],
                    help="prefilter K as fractions of B's submaps")
    ap.add_argument("--repeats", type=int, default=5, help="(b): best of this many")
    args = ap.parse_args()
    parts = set(args.parts.lower())
    from vista_core.runtime.parallel import worker_count
    workers = worker_count(args.workers)
    out: dict = {"benchmark": "search_speed", "machine": _common.machine(), "command": _common.command(),
                 "workers": workers, "quick": args.quick}

    def save() -> None:
        _common.write_json(args.out, out)

    if "b" in parts:
        print("(b) CLIPPER on the generator's all-to-all cases")
        _common.clipper_case_times(20, repeats=1)  # warm-up: numba's cached kernels load on first use
        rows = []
        for n in (50, 100):
            r = _common.clipper_case_times(n, repeats=2 if args.quick else args.repeats)
            rows.append(r)
            print(f"  n = {n}: compiled {r['affinity_ms']:.1f} + {r['solve_ms']:.1f} ms, "
                  f"numpy path {r['numpy_path']['affinity_ms']:.1f} + {r['numpy_path']['solve_ms']:.1f} ms "
                  f"(numpy loop solve {r.get('numpy_loop_solve_ms', float('nan')):.1f} ms); "
                  f"{r['consistent_pairs']:,} consistent pairs, same selection: {r['compiled_equals_numpy_path']}")
        out["b_clipper_cases"] = rows
        save()
    if not parts & set("acde"):
        return 0

    demo = _common.load_demo(args.data)
    prm = demo.params
    n_a, n_b = len(demo.sub_a), len(demo.sub_b)
    nl_b = len(demo.mu_b)
    jobs = _common.sample_jobs(n_a, n_b, args.pairs if args.quick else 0, args.seed)
    if args.quick:  # the demo has few relevant pairs: a sample without them has no recall to measure
        jobs = _common.with_jobs(jobs, _common.relevant_jobs(demo), n_b)
    P = len(jobs)
    sel_pairs = jobs if args.quick else None
    out["pairs"] = {"matched": P, "of": demo.n_pairs, "submaps_a": n_a, "submaps_b": n_b,
                    "sample_seed": args.seed if args.quick else None}
    if args.quick:
        out["pairs"]["note"] = (f"--quick: {args.pairs} pairs drawn with seed {args.seed} plus every relevant pair; "
                                "precision and R@p are the sample's (fewer false hypotheses than the whole search)")
    print(f"{P} of {demo.n_pairs} demo pairs, {workers} threads")

    def run_search(p) -> tuple[SearchResult, float]:
        t0 = time.perf_counter()
        res = search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, p, workers=workers, pairs=sel_pairs)
        return res, time.perf_counter() - t0

    def timing(res_pairs: PairSet, wall: float, matched: int | None = None) -> dict:
        m = P if matched is None else matched
        return {"wall_s": wall, "ms_per_pair_per_core": 1000 * wall * workers / max(1, m),
                "per_pair_ms": _common.ms_stats(res_pairs.seconds[~res_pairs.filtered]), "pairs_matched": m}

    # (a) the exact search
    search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, prm, workers=workers, pairs=jobs[:4])  # warm-up: numba's cached kernels load on first use
    exact, wall_exact = run_search(prm)
    labels = _common.Labels(demo, exact)
    exact_fig = labels.figures(exact.pairs)
    saved = demo.match.pairs
    saved_rows = _common.rows_of(saved, jobs, n_b)
    vs_saved = _common.compare_pairsets(exact.pairs, _common.take(saved, saved_rows), nl_b)
    out["a_search"] = {**timing(exact.pairs, wall_exact), "pairs_bounded": int(exact.pairs.bounded.sum()),
                       "identical_to_saved_match": _common.public(vs_saved),
                       **{k: v for k, v in exact_fig.items()}}
    ra = exact_fig["recall_at_precision"]
    print(f"(a) search: {wall_exact:.1f} s wall, {out['a_search']['ms_per_pair_per_core']:.1f} ms per pair per core; "
          f"R@100/90/80 {ra['100']:.3f}/{ra['90']:.3f}/{ra['80']:.3f}; bit-identical to the saved match: "
          f"{vs_saved['bit_identical']}/{P}")
    save()

    def judged(res_pairs: PairSet, wall: float, ref_pairs: PairSet, ref_fig: dict, ref_wall: float,
               matched: int | None = None) -> dict:
        cmp = _common.compare_pairsets(res_pairs, ref_pairs, nl_b)
        fig = labels.figures(res_pairs)
        return {**timing(res_pairs, wall, matched), "speedup_vs_exact": ref_wall / wall if wall > 0 else None,
                **_common.public(cmp), "recall_at_precision": fig["recall_at_precision"],
                "recall_change": _common.recall_delta(fig, ref_fig),
                "pr_curve_identical": fig["pr_curve"] == ref_fig["pr_curve"],
                "hypotheses_at_s_max": fig["hypotheses_at_s_max"]}

    if "c" in parts:
        print("(c) solver options")
        opts = [({"tolerance_scale": float(t)}, f"tolerance_scale={t:g}") for t in args.tolerance]
        opts.append(({"kcore_pruning": "on"}, "kcore_pruning=on"))
        rows = {}
        for change, name in opts:
            res, wall = run_search(prm.replace(clipper=change))
            rows[name] = judged(res.pairs, wall, exact.pairs, exact_fig, wall_exact)
            _print_option(name, rows[name])
            out["c_solver_options"] = rows
            save()
        rows["warm_start=on"] = warm_start(demo, prm, jobs, args.quick, workers, exact, labels, judged, nl_b)
        out["c_solver_options"] = rows
        save()

    if "d" in parts:
        eng = PairEngine(pair_inputs(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, prm), threads=workers,
                         skip_bounded=False)
        t0 = time.perf_counter()
        rs = eng.match_batch(jobs)
        noskip = PairSet.from_results(jobs[:, 0], jobs[:, 1], rs, demo.sub_a.members, demo.sub_b.members)
        wall = time.perf_counter() - t0
        b = exact.pairs.bounded
        cmp = _common.compare_pairsets(exact.pairs, noskip, nl_b)
        fig = labels.figures(noskip)
        hyp_same = all(np.array_equal(exact.pairs.hypotheses(s), noskip.hypotheses(s))
                       for s in range(0, int(noskip.size.max()) + 2))
        out["d_exact_skipping"] = {
            "skip_on": {**timing(exact.pairs, wall_exact), "pairs_bounded": int(b.sum())},
            "skip_off": {**timing(noskip, wall), "gradients": int(eng.stats.gradients),
                         "entries_visited": int(eng.stats.entries_visited)},
            "speedup_of_skipping": wall / wall_exact if wall_exact > 0 else None,
            "bounded_pairs_ms_with_skip": 1000 * float(exact.pairs.seconds[b].sum()),
            "bounded_pairs_ms_without_skip": 1000 * float(noskip.seconds[b].sum()),
            "note": "skip_on is (a)'s search (PairEngine with skip_bounded=True); the walls come from two runs, the "
                    "bounded pairs' own times from the same pairs in each",
            "bounded_pairs_with_size_below_3_without_skip": int((noskip.size[b] < MIN_TRANSFORM_SIZE).sum()),
            "bounded_pairs_size_without_skip": np.bincount(noskip.size[b], minlength=3).tolist() if b.any() else [],
            "unbounded_pairs_bit_identical": int(cmp["_same_all"][~b].sum()), "unbounded_pairs": int((~b).sum()),
            "pr_curve_identical": fig["pr_curve"] == exact_fig["pr_curve"],
            "recall_at_precision_identical": fig["recall_at_precision"] == exact_fig["recall_at_precision"],
            "hypotheses_identical_at_every_s_max": bool(hyp_same),
            "recall_at_precision": fig["recall_at_precision"]}
        d = out["d_exact_skipping"]
        print(f"(d) skipping: {int(b.sum())} of {P} pairs bounded; without it {wall:.1f} s vs {wall_exact:.1f} s; "
              f"bounded |S| < 3 without skip: {d['bounded_pairs_with_size_below_3_without_skip']}/{int(b.sum())}; "
              f"others identical {d['unbounded_pairs_bit_identical']}/{d['unbounded_pairs']}; PR curve identical "
              f"{d['pr_curve_identical']}; hypotheses identical at every S_max {hyp_same}")
        save()

    if "e" in parts:
        t0 = time.perf_counter()
        candidate_mask(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, 1)
        rows = {"descriptor_and_mask_s": time.perf_counter() - t0}
        rel = labels.relevant
        good = exact.pairs.hypotheses(prm.search.min_correspondences) & rel
        for frac in args.prefilter:
            k = max(1, int(round(frac * n_b)))
            res, wall = run_search(prm.replace(search={"prefilter_top_k": k}))
            kept = ~res.pairs.filtered
            row = judged(res.pairs, wall, exact.pairs, exact_fig, wall_exact, int(kept.sum()))
            cmp_kept = _common.compare_pairsets(_common.take(res.pairs, np.flatnonzero(kept)),
                                                _common.take(exact.pairs, np.flatnonzero(kept)), nl_b)
            row.update({"k": k, "fraction_of_b": frac, "pairs_kept": int(kept.sum()),
                        "matched_pairs_bit_identical": cmp_kept["bit_identical"],
                        "relevant_kept": int((rel & kept).sum()), "relevant": int(rel.sum()),
                        "relevant_hypotheses_at_s_max_kept": int((good & kept).sum()),
                        "relevant_hypotheses_at_s_max": int(good.sum())})
            rows[f"top_{k}"] = row
            _print_option(f"prefilter K={k} ({100 * frac:g} %)", row)
            print(f"      kept {row['pairs_kept']}/{P} pairs, {row['relevant_kept']}/{row['relevant']} relevant; "
                  f"matched pairs identical {row['matched_pairs_bit_identical']}/{row['pairs_kept']}")
            out["e_prefilter"] = rows
            save()
    save()
    return 0


def _print_option(name: str, row: dict) -> None:
    r, d = row["recall_at_precision"], row["recall_change"]
    print(f"  {name}: {row['wall_s']:.1f} s (x{row['speedup_vs_exact']:.2f}), {row['ms_per_pair_per_core']:.1f} ms/pair/core; "
          f"same set {row['identical_selected_set']}/{row['pairs']} ({100 * row['identical_selected_set_share']:.1f} %), "
          f"bit-identical {row['bit_identical']}; R@100/90/80 {r['100']:.3f}/{r['90']:.3f}/{r['80']:.3f} "
          f"(change {d['100']:+.3f}/{d['90']:+.3f}/{d['80']:+.3f})")


def warm_start(demo, prm, jobs, quick: bool, workers: int, exact, labels, judged, nl_b: int) -> dict:
    """γ + 0.1 m from the γ solutions (warm) against γ + 0.1 m from u0 = 1 (exact), through one Rematcher."""
    g = prm.clipper.min_pair_distance
    base_prm = prm
    cold_prm = prm.replace(clipper={"min_pair_distance": g + 0.1})
    warm_prm = prm.replace(clipper={"min_pair_distance": g + 0.1, "warm_start": "on"})
    r = Rematcher.for_runs(demo.run_a, demo.run_b, workers)
    sa, sb = r.submaps(prm)
    if not (all(np.array_equal(x, y) for x, y in zip(sa.members, demo.sub_a.members)) and len(sa) == len(demo.sub_a)
            and all(np.array_equal(x, y) for x, y in zip(sb.members, demo.sub_b.members)) and len(sb) == len(demo.sub_b)):
        raise SystemExit("the Rematcher's submaps are not the saved match's")
    walls, sets = {}, {}
    for name, p in (("base", base_prm), ("warm", warm_prm), ("cold", cold_prm)):  # warm before cold: see Rematcher
        t0 = time.perf_counter()
        if quick:
            rs = [r.match_pair(p, int(i), int(j)) for i, j in jobs]
            sets[name] = PairSet.from_results(jobs[:, 0], jobs[:, 1], rs, sa.members, sb.members)
        else:
            sets[name] = r.search(p).pairs
        walls[name] = time.perf_counter() - t0
    r.close()
    threads = 1 if quick else workers
    cold_fig = labels.figures(sets["cold"])
    base_cmp = _common.compare_pairsets(sets["base"], exact.pairs, nl_b)
    row = judged(sets["warm"], walls["warm"], sets["cold"], cold_fig, walls["cold"])
    row["ms_per_pair_per_core"] = 1000 * walls["warm"] * threads / len(jobs)
    row.update({
        "gamma_from_m": g, "gamma_to_m": g + 0.1, "threads": threads,
        "how": "Rematcher.match_pair pair by pair (--quick)" if quick else "Rematcher.search",
        "exact_is": "the same pairs under γ + 0.1 m from u0 = 1 (warm_start off)",
        "cold": {"wall_s": walls["cold"], "ms_per_pair_per_core": 1000 * walls["cold"] * threads / len(jobs),
                 "per_pair_ms": _common.ms_stats(sets["cold"].seconds),
                 "recall_at_precision": cold_fig["recall_at_precision"]},
        "base_gamma_search": {"wall_s": walls["base"], "bit_identical_to_search": base_cmp["bit_identical"]}})
    _print_option(f"warm_start=on (γ {g:g} -> {g + 0.1:g} m, vs cold {walls['cold']:.1f} s)", row)
    if base_cmp["bit_identical"] != len(jobs):
        print(f"  !! the Rematcher's γ = {g:g} m answers differ from search()'s on "
              f"{len(jobs) - base_cmp['bit_identical']} pairs")
    return row


if __name__ == "__main__":
    raise SystemExit(main())
