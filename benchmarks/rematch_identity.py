"""The one search orchestrator on the demo maps: bit-identity and cost per pair; writes JSON.

    python benchmarks/rematch_identity.py [--data data] [--pairs 400] [--seed 0] [--workers 0]
                                          [--out benchmarks/results/rematch_identity.json]
                                          [--write-reference NPZ | --reference NPZ [--only-a]]

On a fixed sample of ``--pairs`` demo submap pairs (``_common.sample_jobs``, seed ``--seed``)
plus every relevant pair:

(a) ``search.search`` (the ``vista match`` path) under the demo's saved parameters, checked bit
    for bit against the demo's saved match (assets/demo, installed by ``vista demo``), and
    against ``--reference``: the same pairs' PairSet written by ``--write-reference`` from
    another checkout (e.g. the commit before a change, on the same maps; with
    ``--write-reference`` only (a) runs, with nothing newer than ``search.search``);
(b) ``rematch.Rematcher.search`` (the inspector's full re-match, unseeded, so that every pair
    runs) on the same pairs under the same parameters: its PairSet against (a), every array
    but the measured times, and against the saved match;
(c) the inspector's case, a γ change (+0.1 m): ``search.search`` and a Rematcher seeded with the
    saved match (so that nothing comes from its cache: γ is in the key; the seeding is not
    timed) on the same pairs, with partial results every second as the inspector asks for
    them: the PairSets against each other, and per pair of each the wall x threads and this
    process's CPU time, in alternating order.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.matching.pairs import PairSet
from vista_core.matching.rematch import Rematcher
from vista_core.matching.search import search
from vista_core.runtime.parallel import worker_count

TIMED = ("seconds",)


def same_arrays(got: PairSet, ref: PairSet) -> dict:
    """Which PairSet arrays differ (dtype, shape or bytes), the measured times aside."""
    differ = [k for k, want in ref.arrays().items() if k not in TIMED and (
        getattr(got, k).dtype != want.dtype or getattr(got, k).shape != want.shape
        or getattr(got, k).tobytes() != want.tobytes())]
    return {"all_arrays_identical": not differ, "arrays_differing": differ}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "rematch_identity.json")
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0, help="threads (0: every core)")
    ap.add_argument("--repeats", type=int, default=2, help="(c): timed runs of each path, alternating")
    ap.add_argument("--write-reference", type=Path, default=None, help="write (a)'s PairSet here and stop")
    ap.add_argument("--reference", type=Path, default=None, help="(a) also against this PairSet (npz)")
    ap.add_argument("--only-a", action="store_true", help="stop after (a)")
    args = ap.parse_args()
    workers = worker_count(args.workers)
    demo = _common.load_demo(args.data)
    prm = demo.params
    n_b = len(demo.sub_b)
    jobs = _common.with_jobs(_common.sample_jobs(len(demo.sub_a), n_b, args.pairs, args.seed),
                             _common.relevant_jobs(demo), n_b)
    saved = _common.take(demo.match.pairs, _common.rows_of(demo.match.pairs, jobs, n_b))
    nl_b = len(demo.mu_b)
    sizes = (demo.run_a.map.sizes, demo.run_b.map.sizes)
    out: dict = {"benchmark": "rematch_identity", "machine": _common.machine(), "command": _common.command(),
                 "workers": workers, "pairs": {"matched": len(jobs), "of": demo.n_pairs, "sample_seed": args.seed,
                                               "note": f"{args.pairs} pairs drawn with seed {args.seed} plus "
                                                       "every relevant pair"}}
    search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, prm, workers=workers, pairs=jobs[:4])  # numba warm-up

    # (a) vista match's path against the saved match
    t0 = time.perf_counter()
    exact = search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, prm, workers=workers, pairs=jobs, sizes=sizes)
    wall = time.perf_counter() - t0
    vs_saved = _common.compare_pairsets(exact.pairs, saved, nl_b)
    out["a_search_vs_saved"] = {**_common.public(vs_saved), **same_arrays(exact.pairs, saved), "wall_s": wall,
                                "ms_per_pair_per_core": 1000 * wall * workers / len(jobs)}
    print(f"(a) search vs saved match: {vs_saved['bit_identical']}/{len(jobs)} pairs bit-identical; "
          f"all arrays identical: {out['a_search_vs_saved']['all_arrays_identical']}")
    if args.write_reference is not None:
        np.savez(args.write_reference, **exact.pairs.arrays())
        print(f"wrote {args.write_reference}")
        return 0
    if args.reference is not None:
        with np.load(args.reference) as z:
            ref = PairSet(**{k: z[k] for k in z.files})
        vs_ref = _common.compare_pairsets(exact.pairs, ref, nl_b)
        out["a_search_vs_reference"] = {"reference": str(args.reference), **_common.public(vs_ref),
                                        **same_arrays(exact.pairs, ref)}
        print(f"(a) search vs {args.reference}: {vs_ref['bit_identical']}/{len(jobs)} pairs bit-identical; "
              f"all arrays identical: {out['a_search_vs_reference']['all_arrays_identical']}")
    if args.only_a:
        _common.write_json(args.out, out)
        return 0

    # (b) the re-matcher, nothing cached, against (a) and the saved match
    r = Rematcher.for_runs(demo.run_a, demo.run_b, workers)
    t0 = time.perf_counter()
    re = r.search(prm, pairs=jobs)
    wall_r = time.perf_counter() - t0
    out["b_rematch_vs_search"] = {**same_arrays(re.pairs, exact.pairs), "wall_s": wall_r,
                                  "ms_per_pair_per_core": 1000 * wall_r * workers / len(jobs),
                                  "pairs_from_cache": re.info["pairs_from_cache"]}
    out["b_rematch_vs_saved"] = same_arrays(re.pairs, saved)
    common = sorted(set(exact.info) & set(re.info) - {"wall_s", "time_per_pair_ms"})
    out["b_info_keys_shared"] = common
    out["b_info_equal_on_shared_keys"] = all(exact.info[k] == re.info[k] for k in common)
    print(f"(b) re-match vs search: identical {out['b_rematch_vs_search']['all_arrays_identical']}; vs saved: "
          f"{out['b_rematch_vs_saved']['all_arrays_identical']}; shared info equal {out['b_info_equal_on_shared_keys']}")

    # (c) the inspector's γ change: the same pairs through both, timed alternately
    gamma = prm.replace(clipper={"min_pair_distance": prm.clipper.min_pair_distance + 0.1})
    rows: dict[str, list[float]] = {"search": [], "rematch": []}
    cpu: dict[str, list[float]] = {"search": [], "rematch": []}
    results = {}
    for rep in range(args.repeats):
        for name in (("search", "rematch") if rep % 2 == 0 else ("rematch", "search")):
            if name == "rematch":  # the inspector's state before the γ change: seeded with the saved match
                rm = Rematcher.for_runs(demo.run_a, demo.run_b, workers)
                rm.seed(demo.match, prm)
            t0, c0 = time.perf_counter(), time.process_time()
            if name == "search":
                res = search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, gamma, workers=workers, pairs=jobs,
                             sizes=sizes)
            else:
                res = rm.search(gamma, on_partial=lambda _res, _prog: None, partial_every_s=1.0, pairs=jobs)
                assert res.info["pairs_from_cache"] == 0
            rows[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            results[name] = res
    per_pair = {k: 1000 * min(v) * workers / len(jobs) for k, v in rows.items()}
    cpu_per_pair = {k: 1000 * min(v) / len(jobs) for k, v in cpu.items()}
    out["c_gamma_change"] = {"gamma_m": gamma.clipper.min_pair_distance, "wall_s": rows, "cpu_s": cpu,
                             "ms_per_pair_per_core_best": per_pair,
                             "rematch_over_search": per_pair["rematch"] / per_pair["search"],
                             "cpu_ms_per_pair_best": cpu_per_pair,
                             "rematch_over_search_cpu": cpu_per_pair["rematch"] / cpu_per_pair["search"],
                             "note": "cpu: this process's CPU time (all threads) per pair, less sensitive than the "
                                     "wall to other load on the machine",
                             **same_arrays(results["rematch"].pairs, results["search"].pairs)}
    print(f"(c) γ + 0.1 m: search {per_pair['search']:.1f} ms, re-match {per_pair['rematch']:.1f} ms per pair per "
          f"core (best of {args.repeats}); CPU per pair: search {cpu_per_pair['search']:.1f} ms, re-match "
          f"{cpu_per_pair['rematch']:.1f} ms; identical {out['c_gamma_change']['all_arrays_identical']}")
    _common.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
