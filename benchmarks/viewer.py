"""Inspector re-matching timings on the demo maps; writes JSON.

    python benchmarks/viewer.py [--data data] [--out benchmarks/results/viewer.json] [--skip-full]

On the demo's maps and match (made by ``vista demo`` if missing), through
``vista_core.matching.rematch.Rematcher`` seeded with the saved match, as the inspector is:

- an S_max or θ_RP change: every pair from the cache, re-pruned and re-evaluated;
- a γ change (+0.1 m), the selected pair re-matched first: each of the 30 largest pairs
  alone, median and max (target ≤ 100 ms);
- a γ change, the whole all-to-all on all cores with partial results every second
  (``Rematcher.search(..., on_partial=..., partial_every_s=1.0)``): time to the first
  partial update (target ≤ 1 s) and to the full re-match (target ≤ 30 s);
- ``vista_viewer.state.Recomputer`` (the inspector's worker, with its own Rematcher seeded
  the same way) driven once the same way: a γ change with the largest pair selected; times
  from the request to its snapshot of the selected pair, its first partial snapshot (with
  the search's progress), and its final snapshot, with the worker's own timing.

``--skip-full`` stops both searches right after their first partial result (a smoke run of
about a minute); otherwise the script runs two whole re-matches of the demo's 5,795 pairs,
each as long as a search (several minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.evaluation import protocol as evaluation
from vista_core.matching.rematch import Cancelled, Rematcher

TARGETS = {"selected_pair_ms": 100.0, "first_partial_s": 1.0, "full_rematch_s": 30.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "viewer.json")
    ap.add_argument("--skip-full", action="store_true", help="stop each search after its first partial result")
    ap.add_argument("--partial-every", type=float, default=1.0, help="seconds between partial results")
    args = ap.parse_args()
    demo = _common.load_demo(args.data)
    a, b, match, params = demo.run_a, demo.run_b, demo.match, demo.params
    seq_a, seq_b = demo.seq_a, demo.seq_b
    r = Rematcher.for_runs(a, b)
    r.seed(match, params)
    out: dict = {"benchmark": "viewer", "machine": _common.machine(), "command": _common.command(),
                 "targets": TARGETS, "pairs": int(len(match.pairs.size)),
                 "landmarks": {"a": len(a.map), "b": len(b.map)}, "workers": r.threads(params)}

    def update(prm) -> float:
        t0 = time.perf_counter()
        res = r.search(prm)
        evaluation.pair_labels(res, a.map.mu, b.map.mu, seq_a, seq_b, prm.evaluation)
        return time.perf_counter() - t0

    update(params)  # warm-up
    cached = [update(params.replace(search={"min_correspondences": k})) for k in (3, 5, 6, 4)]
    cached += [update(params.replace(search={"max_roll_pitch": v})) for v in (3.0, 10.0, 6.0)]
    out["cached_update_s"] = {"median": float(np.median(cached)), "max": float(np.max(cached))}
    print(f"S_max / θ_RP change (cached): median {out['cached_update_s']['median']:.3f} s")

    gamma = params.replace(clipper={"min_pair_distance": params.clipper.min_pair_distance + 0.1})
    top = np.argsort(-match.pairs.size, kind="stable")[:30]
    # the first compiled call loads numba and its cached kernels: the inspector's first γ change pays it once
    from vista_core.matching import engine
    t0 = time.perf_counter()
    engine.match_points(a.map.mu[:5], b.map.mu[:5], gamma)
    out["first_compiled_call_s"] = time.perf_counter() - t0
    single = []
    for k in top:
        t0 = time.perf_counter()
        r.match_pair(gamma, int(match.pairs.sub_a[k]), int(match.pairs.sub_b[k]))
        single.append(time.perf_counter() - t0)
    sel_ms = {"median": 1000 * float(np.median(single)), "max": 1000 * float(np.max(single)),
              "pairs": len(single), "sizes": [int(match.pairs.size[k]) for k in top]}
    sel_ms["meets_target"] = sel_ms["median"] <= TARGETS["selected_pair_ms"]
    sel_ms["max_meets_target"] = sel_ms["max"] <= TARGETS["selected_pair_ms"]
    out["selected_pair_rematch_ms"] = sel_ms
    print(f"γ change, selected pair: median {sel_ms['median']:.0f} ms, max {sel_ms['max']:.0f} ms "
          f"(target ≤ {TARGETS['selected_pair_ms']:.0f} ms)")

    # the whole re-match with partial results
    partials: list[tuple[float, int, int]] = []
    t_start = [0.0]
    stop = threading.Event()

    def on_partial(res, prog) -> None:
        partials.append((time.perf_counter() - t_start[0], prog.done, prog.total))
        if args.skip_full:
            stop.set()

    t_start[0] = time.perf_counter()
    try:
        res = r.search(gamma, should_stop=stop.is_set, on_partial=on_partial, partial_every_s=args.partial_every)
        full_s = time.perf_counter() - t_start[0]
    except Cancelled:
        res, full_s = None, None
    first = partials[0][0] if partials else None
    out["first_partial_s"] = first
    out["first_partial_meets_target"] = first is not None and first <= TARGETS["first_partial_s"]
    out["partial_every_s"] = args.partial_every
    out["partials"] = {"count": len(partials),
                       "first_done": partials[0][1] if partials else None,
                       "intervals_s": _common.count_stats(np.diff([0.0] + [p[0] for p in partials])) if partials else None}
    out["first_partial_note"] = ("Rematcher.search publishes its first partial only after waiting partial_every_s, then "
                                 "assembling the result so far: it cannot come before partial_every_s")
    if res is not None:
        computed = int(res.info["n_pairs"] - res.info["pairs_from_cache"])
        out["full_rematch_s"] = full_s
        out["full_rematch_meets_target"] = full_s <= TARGETS["full_rematch_s"]
        out["full_rematch_pairs_computed"] = computed
        out["full_rematch_ms_per_pair_per_core"] = 1000 * full_s * r.threads(params) / max(1, computed)
    r.close()
    print(f"γ change, whole search: first partial after {first if first is None else round(first, 3)} s "
          f"(target ≤ {TARGETS['first_partial_s']:.0f} s); "
          + (f"full re-match {full_s:.1f} s for {out['full_rematch_pairs_computed']} pairs, "
             f"{out['full_rematch_ms_per_pair_per_core']:.1f} ms per pair per core (target ≤ "
             f"{TARGETS['full_rematch_s']:.0f} s)" if res is not None else "stopped after it (--skip-full)"))

    out["recomputer"] = recomputer(demo, gamma, (int(match.pairs.sub_a[top[0]]), int(match.pairs.sub_b[top[0]])),
                                   args.partial_every, args.skip_full)
    rc = out["recomputer"]
    print("Recomputer, γ change with the largest pair selected: " + ", ".join(
        f"{k} {v:.3f} s" for k, v in rc.items() if k.endswith("_s") and isinstance(v, float)))
    _common.write_json(args.out, out)
    return 0


def recomputer(demo, gamma, selected: tuple[int, int], partial_every: float, skip_full: bool) -> dict:
    """The inspector's worker on the demo: load, settle on the saved match, then one γ change with a pair selected."""
    from vista_viewer.state import Recomputer, load_data
    t0 = time.perf_counter()
    data = load_data(demo.paths.run("nadir"), demo.paths.run("oblique"), demo.paths.match)
    load_s = time.perf_counter() - t0
    events: list = []
    lock = threading.Lock()
    partial_seen = threading.Event()
    mark = [time.perf_counter()]

    def on_snapshot(snap) -> None:
        with lock:
            events.append((time.perf_counter() - mark[0], snap))
        if snap.partial and snap.progress is not None:
            partial_seen.set()

    rec = Recomputer(data, on_snapshot=on_snapshot, partial_every_s=partial_every)
    t0 = time.perf_counter()
    settled = rec.wait_idle(600)
    start_s = time.perf_counter() - t0
    with lock:
        events.clear()
        mark[0] = time.perf_counter()
    rec.request(gamma, selected)
    if skip_full:
        partial_seen.wait(600)
        rec.stop()
    else:
        rec.wait_idle(3600)
        rec.close()
    with lock:
        evs = [(t, s) for t, s in events if s.params == gamma]
    first_selected = next((t for t, s in evs if s.selected is not None and s.progress is None and s.partial), None)
    first_partial = next((t for t, s in evs if s.partial and s.progress is not None), None)
    final = next(((t, s) for t, s in evs if not s.partial), None)
    row = {"load_data_s": load_s, "initial_settle_s": start_s, "initial_settled": settled,
           "selected": list(selected), "snapshots": len(evs),
           "selected_pair_snapshot_s": first_selected, "first_partial_snapshot_s": first_partial,
           "final_snapshot_s": final[0] if final else None,
           "partial_snapshots": sum(1 for _, s in evs if s.partial and s.progress is not None)}
    if final:
        snap = final[1]
        row["worker_timing_s"] = {k: float(v) for k, v in snap.timing.items()}
        row["final_status"] = snap.status
        row["final_problem"] = snap.problem
        if snap.summary is not None and "recall_at_precision" in snap.summary:
            row["final_recall_at_precision"] = snap.summary["recall_at_precision"]
    return row


if __name__ == "__main__":
    raise SystemExit(main())
