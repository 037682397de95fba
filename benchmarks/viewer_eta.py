"""How far the inspector's "time left" drifts over a re-match, replayed from a saved match; writes JSON.

    python benchmarks/viewer_eta.py [--match assets/demo/match] [--threads 2] [--out benchmarks/results/viewer_eta.json]

Replays the search of MATCH (its pairs in the grid order the re-match visits them, each
taking the time it took when the match was made, on THREADS threads that each take the next
pair) and samples, once a second as the inspector's partial results arrive, two estimates of
the time left against the true time left:

- ``pairs``: the rate in pairs per second since the start (the re-match's own Progress.remaining_s);
- ``work``: ``vista_viewer.eta.RunningEta``, the rate of (n_a n_b)^2 work over the last 30 s.

Reported per estimate: the ratio estimate / truth at its extremes and 5th/95th percentiles,
while more than 10 s are left, and max/min (the drift). No CLIPPER run: it takes seconds.
"""

from __future__ import annotations

import argparse
import heapq
import json
from pathlib import Path

import numpy as np


def replay(seconds: np.ndarray, threads: int) -> np.ndarray:
    """Finish time of each pair, in order, when ``threads`` threads each take the next one."""
    free = [0.0] * threads
    finish = np.zeros(len(seconds))
    for k, s in enumerate(seconds):
        t = heapq.heappop(free)
        finish[k] = t + s
        heapq.heappush(free, t + s)
    return finish


def main() -> None:
    from vista_core.matching.match_files import load_match
    from vista_viewer.eta import RunningEta, pair_costs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--match", default="assets/demo/match")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/viewer_eta.json")
    args = ap.parse_args()
    m = load_match(args.match)
    order = np.lexsort((m.pairs.sub_b, m.pairs.sub_a))           # the re-match's grid order
    seconds, cost = m.pairs.seconds[order], pair_costs(m)[order]
    finish = replay(seconds, args.threads)
    total_s = float(finish.max())
    eta = RunningEta()
    ratios: dict[str, list[float]] = {"pairs": [], "work": []}
    for t in np.arange(0.5, total_s, 1.0):
        done = finish <= t
        left = total_s - t
        n = int(done.sum())
        pairs = t / n * (len(done) - n) if n >= max(3, len(done) // 100) else None
        work = eta.update(0, t, float(cost[done].sum()), float(cost.sum()))
        if left > 10:
            for name, est in (("pairs", pairs), ("work", work)):
                if est is not None:
                    ratios[name].append(est / left)
    out = {"match": args.match, "n_pairs": len(seconds), "threads": args.threads,
           "replayed_search_s": round(total_s, 1)}
    for name, r in ratios.items():
        r = np.array(r)
        out[name] = {"min": round(float(r.min()), 3), "p5": round(float(np.percentile(r, 5)), 3),
                     "p95": round(float(np.percentile(r, 95)), 3), "max": round(float(r.max()), 3),
                     "drift_max_over_min": round(float(r.max() / r.min()), 2), "samples": len(r)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
