"""Where a submap pair's search time goes, on the demo maps; writes JSON.

    python benchmarks/search_profile.py [--data data] [--pairs 200] [--seed 0] [--threads 1 2]
                                        [--repeats 1] [--no-numpy-loop] [--out benchmarks/results/search_profile.json]

On a fixed random sample of the demo's submap pairs (``--pairs``, seed ``--seed``; made by
``vista demo`` under ``--data`` if missing), per pair:

- the compiled path (``engine.match_points`` / ``PairEngine.match_batch``), on 1 and 2
  threads. Its parts, timed kernel by kernel on the same inputs (``clipper_jit.candidates``;
  numpy's exp and the score filter; ``symmetric_graph``, the CSC assembly; ``spectral_bound``,
  the exact skip test; ``solve_core``, the gradient ascent; ``top_k``, the rounding;
  ``search.transform_of``, Arun + θ_RP), each pair timed whole right before
  (``match_points``, whose ``EngineStats`` gives affinity / solve / transform); "other" is that
  whole minus its kernels (the glue between them; timing noise can make it slightly negative:
  ``--repeats R`` keeps each part's fastest of R runs). The thread overhead comes from a separate
  ``PairEngine.match_batch`` of the same pairs: batch wall x threads minus the sum of its
  per-pair times (the threads' start, the job counter, idle tails, the GIL). On 2 threads the
  kernel-by-kernel pass runs on 2 threads too, so contention shows in the parts.
- the numpy path (``clipper_reference.match_submaps``, the old per-pair cost, one thread): affinity
  (``clipper_reference.consistency_graph``), assembly (``clipper_reference._symmetric_csc``), solve (its loop is
  compiled: ``clipper_jit.solve_unit``), rounding and transform; and, unless
  ``--no-numpy-loop``, the solve with ``backend="numpy"`` (the loop in numpy).
- counts: associations, consistent pairs (edges), gradient evaluations, matrix entries
  visited, inner iterations, pairs skipped by the bound.

Every answer is checked bit for bit (|S|, associations in order, score, T_AB, pruning):
compiled (each thread count, and the kernel-by-kernel replica) against the numpy path. A pair
the bound skips has no solve on the compiled path; it is checked to have |S| < 3 on the
numpy path. About 2-3 minutes on 2 quiet cores for 200 pairs.
"""

from __future__ import annotations

import argparse
import itertools
import threading
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.matching import clipper_reference as clipper
from vista_core.matching import engine
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairResult
from vista_core.matching.registration import transform_of
from vista_core.matching.clipper_reference import match_submaps
from vista_core.matching.search import pair_inputs

COMPILED_PARTS = ("candidates", "exp_filter", "assembly", "bound", "solve", "rounding", "transform", "other")
NUMPY_PARTS = ("affinity", "assembly", "solve", "rounding", "transform", "other")


def compiled_split(pa: np.ndarray, pb: np.ndarray, params, skip_bounded: bool = True) -> tuple[dict, dict, PairResult]:
    """``engine.match_points`` on one pair (no size term, default solver options), each kernel timed on its own.

    Returns (seconds per part, counts, the answer) - the answer must be match_points' own."""
    k = engine.kernels()
    c, st = params.clipper, clipper.SolverSettings()
    cancel = np.zeros(1, np.int64)
    n1, n2 = len(pa), len(pb)
    n = n1 * n2
    t = [time.perf_counter()]
    p, q, cdiff, total = k.candidates(pa, pb, c.epsilon, c.min_pair_distance, params.search.max_pair_edges, cancel)
    t.append(time.perf_counter())
    s = np.exp(-0.5 * cdiff * cdiff / (c.sigma * c.sigma))
    ok = (cdiff < c.epsilon) & (s > clipper.AFFINITY_EPS)
    p, q, s = p[ok], q[ok], s[ok]
    t.append(time.perf_counter())
    indptr, indices, data = k.symmetric_graph(p, q, s, n, cancel)
    t.append(time.perf_counter())
    bounded = False
    if skip_bounded and c.rounding == "dsd_heu":
        bounded = k.spectral_bound(indptr, indices, data) < MIN_TRANSFORM_SIZE - 0.5
    t.append(time.perf_counter())
    counters = np.zeros(k.STATS, np.int64)
    if bounded:
        sel_nodes, F = np.zeros(0, np.int64), 0.0
        t += [time.perf_counter()] * 2
    else:
        u, F, _, _, status = k.solve_core(indptr, indices, data, np.ones(n), st.eps, st.tol_u * c.tolerance_scale,
                                          st.tol_F * c.tolerance_scale, st.max_inner_iterations,
                                          st.max_outer_iterations, st.beta, st.max_line_search_iterations,
                                          st.rescale_u0, cancel, counters)
        t.append(time.perf_counter())
        sel_nodes = k.top_k(u, int(np.rint(F)))
        t.append(time.perf_counter())
    sel = np.stack([sel_nodes // n2, sel_nodes % n2], 1).astype(np.int64) if len(sel_nodes) else np.zeros((0, 2), np.int64)
    T, rpy, pruned = transform_of(pa, pb, sel, params.search.max_roll_pitch)
    t.append(time.perf_counter())
    d = np.diff(t)
    parts = dict(zip(COMPILED_PARTS[:-1], d.tolist()))
    counts = {"associations": n, "edges": int(len(p)), "gradients": int(counters[0]), "entries_visited": int(counters[2]),
              "inner_iterations": int(counters[3]), "bounded": int(bounded), "selected": int(len(sel))}
    res = PairResult(len(sel), 0.0 if bounded else float(F), T, rpy, pruned, float(t[-1] - t[0]), sel, bounded=bounded)
    return parts, counts, res


def numpy_split(pa: np.ndarray, pb: np.ndarray, params, numpy_loop: bool) -> tuple[dict, PairResult, float | None, bool]:
    """``clipper_reference.match_submaps`` on one pair, step by step as it runs (consistency graph, the solver's CSC, its
    compiled loop, rounding, Arun). Returns (seconds per part, the answer, numpy-loop solve seconds, whether the
    numpy loop gave the same selection and score)."""
    c, st = params.clipper, clipper.SolverSettings()
    t = [time.perf_counter()]
    assoc = clipper.all_to_all(len(pa), len(pb))
    graph = clipper.consistency_graph(pa, pb, assoc, c.sigma, c.epsilon, c.min_pair_distance)
    t.append(time.perf_counter())
    sym = clipper._symmetric_csc(graph.upper)
    t.append(time.perf_counter())
    u, F, _, _ = clipper._jit().solve_unit(sym.indptr.astype(np.int64), sym.indices.astype(np.int32), sym.data,
                                           np.ones(graph.size), st.eps, st.tol_u, st.tol_F, st.max_inner_iterations,
                                           st.max_outer_iterations, st.beta, st.max_line_search_iterations,
                                           st.rescale_u0)
    t.append(time.perf_counter())
    res = clipper._rounded(graph.upper, u, float(F), 0, 0.0, c.rounding)
    t.append(time.perf_counter())
    sel = assoc[res.selected]
    T, rpy, pruned = transform_of(pa, pb, sel, params.search.max_roll_pitch)
    t.append(time.perf_counter())
    parts = dict(zip(NUMPY_PARTS[:-1], np.diff(t).tolist()))
    loop_s, loop_same = None, True
    if numpy_loop:
        t0 = time.perf_counter()
        lr = clipper.solve_graph(graph, u0=np.ones(graph.size), rounding=c.rounding, backend="numpy")
        loop_s = time.perf_counter() - t0
        loop_same = bool(np.array_equal(lr.selected, res.selected) and float(lr.score) == float(res.score))
    return parts, PairResult(len(sel), float(res.score), T, rpy, pruned, t[-1] - t[0], sel), loop_s, loop_same


def on_threads(n_jobs: int, threads: int, fn) -> float:
    """fn(k) for k < n_jobs on ``threads`` threads (each takes the next job, as PairEngine does); wall seconds."""
    counter = itertools.count()
    errors: list[BaseException] = []

    def worker():
        while not errors:
            k = next(counter)
            if k >= n_jobs:
                return
            try:
                fn(k)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                errors.append(exc)

    t0 = time.perf_counter()
    ts = [threading.Thread(target=worker) for _ in range(threads)]
    for th in ts:
        th.start()
    for th in ts:
        th.join()
    if errors:
        raise errors[0]
    return time.perf_counter() - t0


def breakdown(parts: dict[str, np.ndarray], overhead_per_pair_s: float | None) -> dict:
    """Mean and median ms per pair of each part and its share of the mean total (thread overhead included)."""
    total = sum(v for v in parts.values())
    mean_total = float(np.mean(total)) + (overhead_per_pair_s or 0.0)
    out = {}
    for name, v in parts.items():
        out[name] = {"mean_ms": 1000 * float(np.mean(v)), "median_ms": 1000 * float(np.median(v)),
                     "share": float(np.mean(v)) / mean_total if mean_total > 0 else 0.0}
    if overhead_per_pair_s is not None:
        out["thread_overhead"] = {"mean_ms": 1000 * overhead_per_pair_s, "median_ms": None,
                                  "share": overhead_per_pair_s / mean_total if mean_total > 0 else 0.0,
                                  "note": "batch wall x threads - sum of per-pair times, per pair (no median)"}
    out["total"] = {"mean_ms": 1000 * mean_total, "median_ms": 1000 * float(np.median(total)), "share": 1.0}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--pairs", type=int, default=200, help="submap pairs sampled (0: every pair)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=1,
                    help="time each pair's parts this many times and keep each part's fastest (batches run once)")
    ap.add_argument("--no-numpy-loop", action="store_true", help="skip the numpy-loop solve (backend='numpy')")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "search_profile.json")
    args = ap.parse_args()
    out: dict = {"benchmark": "search_profile", "machine": _common.machine(), "command": _common.command()}
    demo = _common.load_demo(args.data)
    prm = demo.params
    c = prm.clipper
    if c.size_weighting != "none" or c.min_size_ratio > 0 or c.kcore_pruning != "off" or c.rounding != "dsd_heu":
        raise SystemExit("the kernel-by-kernel split follows the default clipper options only")
    jobs = _common.sample_jobs(len(demo.sub_a), len(demo.sub_b), args.pairs, args.seed)
    P = len(jobs)
    inputs = pair_inputs(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, prm)
    pts = [(np.ascontiguousarray(demo.mu_a[demo.sub_a.members[i]]), np.ascontiguousarray(demo.mu_b[demo.sub_b.members[j]]))
           for i, j in jobs]
    out["sample"] = {"pairs": P, "of": demo.n_pairs, "seed": args.seed, "submaps_a": len(demo.sub_a),
                     "submaps_b": len(demo.sub_b)}
    print(f"{P} of {demo.n_pairs} demo pairs (seed {args.seed})")

    # warm up: numba's cached kernels load on first call
    engine.match_points(*pts[0], prm)
    compiled_split(*pts[0], prm)
    numpy_split(*pts[0], prm, not args.no_numpy_loop)

    # the numpy path, one thread: the reference answers
    t0 = time.perf_counter()
    np_parts = {k: np.zeros(P) for k in NUMPY_PARTS}
    np_res: list[PairResult] = []
    loop_s, loop_same = np.zeros(P), np.ones(P, bool)
    for k, (pa, pb) in enumerate(pts):
        whole_s, parts, ls = np.inf, None, None
        for _ in range(args.repeats):
            tw = time.perf_counter()
            whole = match_submaps(pa, pb, prm)
            whole_s = min(whole_s, time.perf_counter() - tw)
            sp, rep, lr, same = numpy_split(pa, pb, prm, not args.no_numpy_loop)
            parts = sp if parts is None else {n: min(v, sp[n]) for n, v in parts.items()}
            ls = lr if ls is None else min(ls, lr)
        if not _common.same_result(whole, rep):
            raise SystemExit(f"pair {tuple(jobs[k])}: the numpy path's step-by-step replica differs from match_submaps")
        for name, v in parts.items():
            np_parts[name][k] = v
        np_parts["other"][k] = whole_s - sum(parts.values())
        np_res.append(whole)
        loop_s[k], loop_same[k] = (ls or 0.0), same
    print(f"numpy path: {time.perf_counter() - t0:.1f} s")
    numpy_block = {"threads": 1, "per_pair_ms": _common.ms_stats(sum(np_parts.values())),
                   "breakdown": breakdown(np_parts, None),
                   "note": "match_submaps; its solve loop is compiled (clipper_jit.solve_unit); 'other' = match_submaps "
                           "timed whole minus its steps timed one by one right after"}
    if not args.no_numpy_loop:
        numpy_block["numpy_loop_solve_ms"] = _common.ms_stats(loop_s)
        numpy_block["numpy_loop_identical"] = int(loop_same.sum())
    out["numpy_path"] = numpy_block

    checks: dict = {"pairs": P, "numpy_loop_identical_to_compiled_loop": None if args.no_numpy_loop else int(loop_same.sum())}
    out["compiled"] = {}
    counts_all = None
    for threads in args.threads:
        # kernel by kernel, every pair timed whole right before its kernels
        parts = {k: np.zeros(P) for k in COMPILED_PARTS}
        eng_parts = {k: np.zeros(P) for k in ("affinity", "solve", "transform")}
        counts = {}
        wrong: list = []

        def one(k: int) -> None:
            pa, pb = pts[k]
            best, sp = np.inf, None
            for _ in range(args.repeats):
                whole, st = engine.match_points(pa, pb, prm)
                best = min(best, whole.seconds)
                one_sp, cnt, rep = compiled_split(pa, pb, prm)
                sp = one_sp if sp is None else {n: min(v, one_sp[n]) for n, v in sp.items()}
            for name, v in sp.items():
                parts[name][k] = v
            parts["other"][k] = best - sum(sp.values())
            eng_parts["affinity"][k], eng_parts["solve"][k], eng_parts["transform"][k] = \
                st.affinity_s, st.solve_s, st.transform_s
            cnt["engine_gradients"], cnt["engine_entries"] = st.gradients, st.entries_visited
            counts[k] = cnt
            if not _common.same_result(whole, rep) or whole.bounded != rep.bounded:
                wrong.append(("replica", k))

        split_wall = on_threads(P, threads, one)
        # the batch as the search runs it
        eng = engine.PairEngine(inputs, threads=threads)
        t0 = time.perf_counter()
        batch = eng.match_batch(jobs)
        wall = time.perf_counter() - t0
        secs = np.array([r.seconds for r in batch])
        overhead = (wall * threads - secs.sum()) / P
        # answers: the batch's against the numpy path's
        bounded_ok, identical, bounded = 0, 0, 0
        for k, r in enumerate(batch):
            if r.bounded:
                bounded += 1
                bounded_ok += int(np_res[k].size < MIN_TRANSFORM_SIZE and np_res[k].pruned and r.pruned)
            elif _common.same_result(r, np_res[k]):
                identical += 1
            else:
                wrong.append(("numpy", k))
        if any(counts[k]["gradients"] != counts[k]["engine_gradients"] for k in range(P)):
            wrong.append(("counters", -1))
        st = eng.stats
        block = {
            "threads": threads,
            "batch_wall_s": wall, "batch_ms_per_pair_per_core": 1000 * wall * threads / P,
            "batch_per_pair_ms": _common.ms_stats(secs),
            "engine_stats_ms_per_pair": {"affinity": 1000 * st.affinity_s / P, "solve": 1000 * st.solve_s / P,
                                         "transform": 1000 * st.transform_s / P,
                                         "other": 1000 * (secs.sum() - st.affinity_s - st.solve_s - st.transform_s) / P,
                                         "thread_overhead": 1000 * overhead},
            "breakdown": breakdown(parts, overhead),
            "breakdown_note": "parts from the kernel-by-kernel pass (affinity = candidates + exp_filter; the engine's "
                              "solve = assembly + bound + solve + rounding); thread_overhead from the batch",
            "split_pass_wall_s": split_wall,
            "split_pass_engine_ms_per_pair": {k: 1000 * float(v.mean()) for k, v in eng_parts.items()},
        }
        out["compiled"][str(threads)] = block
        checks[f"threads_{threads}"] = {"identical_to_numpy_path": identical, "bounded": bounded,
                                        "bounded_with_numpy_size_below_3": bounded_ok,
                                        "mismatches": [[w, int(k), *map(int, jobs[k])] if k >= 0 else [w] for w, k in wrong]}
        if counts_all is None:
            counts_all = counts
        b = block["breakdown"]
        print(f"compiled, {threads} thread(s): batch {wall:.2f} s = {block['batch_ms_per_pair_per_core']:.1f} ms/pair/core; "
              + ", ".join(f"{n} {b[n]['mean_ms']:.2f}" for n in b if n != "total") + " (mean ms)")
    cnt = [counts_all[k] for k in range(P)]
    out["counts_per_pair"] = {name: _common.count_stats([x[name] for x in cnt])
                              for name in ("associations", "edges", "gradients", "entries_visited", "inner_iterations",
                                           "selected", "bounded")}
    out["counts_note"] = ("edges: consistent association pairs (the strict upper triangle's entries); gradients and "
                          "entries_visited: solve_core's counters (entries: the support cost of each line-search "
                          "gradient); bounded: pairs the spectral bound skips")
    out["checks"] = checks
    ok = all(not v["mismatches"] and v["bounded"] == v["bounded_with_numpy_size_below_3"]
             for k, v in checks.items() if k.startswith("threads_"))
    checks["all_identical"] = bool(ok and (args.no_numpy_loop or int(loop_same.sum()) == P))
    nb = out["numpy_path"]["breakdown"]
    print("numpy path (1 thread): " + ", ".join(f"{n} {nb[n]['mean_ms']:.2f}" for n in nb) + " (mean ms)")
    if not args.no_numpy_loop:
        print(f"numpy-loop solve: {out['numpy_path']['numpy_loop_solve_ms']['mean']:.2f} ms mean")
    print("counts (mean / median / max): " + "; ".join(
        f"{n} {v['mean']:.0f}/{v['median']:.0f}/{v['max']:.0f}" for n, v in out["counts_per_pair"].items()))
    print("checks:", {k: v for k, v in checks.items()})
    _common.write_json(args.out, out)
    return 0 if checks["all_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
