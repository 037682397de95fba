"""Back-end timings; writes JSON.

    python benchmarks/backend.py [--out benchmarks/results/backend.json] [--pairs 1000] [--data DIR]

- CLIPPER affinity and solve times at n = 20, 50, 100 (all-to-all, 60 % inliers, 10 m cube,
  σ = 0.05 m, ε = 0.1 m: the reference cases' generator), best of 5;
- triangulation time per track and map bytes per landmark, highbay-1 nadir and oblique
  (groundtruth tracker);
- search time per submap pair, highbay-1 nadir against oblique, over ``--pairs`` pairs
  drawn at random from the all-to-all set (0 = all of them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from vista_core.matching import clipper
from vista_core.matching import submaps
from vista_core.mapping.runs import load_run, run_map
from vista_core.params import VistaParams
from vista_core.matching.search import search
from vista_core.simulation.simulate import SimulationConfig, simulate


def clipper_times(n: int, repeats: int = 5) -> dict:
    rng = np.random.default_rng(n)
    a = rng.uniform(0, 10, (n, 3))
    b = rng.uniform(0, 10, (n, 3))
    k = int(0.6 * n)
    b[:k] = a[:k] + [1, 2, 3] + rng.normal(0, 0.01, (k, 3))
    assoc = clipper.all_to_all(n, n)
    ta, ts = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        g = clipper.consistency_graph(a, b, assoc, 0.05, 0.1)
        t1 = time.perf_counter()
        res = clipper.solve_graph(g, u0=np.ones(g.size))
        ta.append(t1 - t0)
        ts.append(time.perf_counter() - t1)
    return {"n": n, "associations": n * n, "consistent_pairs": int(g.upper.nnz), "affinity_ms": 1000 * min(ta),
            "solve_ms": 1000 * min(ts), "total_ms": 1000 * (min(ta) + min(ts)),
            "selected": int(len(res.selected)), "true_inliers_selected": int(np.sum(np.isin(res.selected, np.arange(k) * n + np.arange(k))))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/backend.json"))
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--data", type=Path, default=None, help="where to simulate and map (default: a temporary folder)")
    args = ap.parse_args()
    data = args.data or Path(tempfile.mkdtemp())
    out: dict = {"benchmark": "backend", "cores": os.cpu_count(), "machine": platform.processor() or platform.machine()}
    out["clipper"] = [clipper_times(n) for n in (20, 50, 100)]
    print(out["clipper"])
    prm = VistaParams()
    runs = {}
    for camera in ("nadir", "oblique"):
        seq = data / f"highbay-1-{camera}"
        if not (seq / "simulation.json").exists():
            simulate(SimulationConfig(scene="highbay-1", camera=camera, drift=0.0), seq, overwrite=True, progress=False)
        run = data / f"run-{camera}"
        info = run_map(seq, run, prm, "groundtruth", overwrite=True, progress=False)
        out[f"mapping_{camera}"] = {k: info[k] for k in ("tracks", "landmarks", "discarded", "triangulation_ms_per_track",
                                                          "map_bytes", "map_bytes_per_landmark")}
        print(out[f"mapping_{camera}"])
        runs[camera] = load_run(run)
    a, b = runs["nadir"], runs["oblique"]
    sa, sb = submaps.build(a.map.mu, prm.submaps, a.oblique), submaps.build(b.map.mu, prm.submaps, b.oblique)
    pairs = np.stack(np.meshgrid(np.arange(len(sa)), np.arange(len(sb)), indexing="ij"), -1).reshape(-1, 2)
    if args.pairs and args.pairs < len(pairs):
        pairs = pairs[np.random.default_rng(0).choice(len(pairs), args.pairs, replace=False)]
    t0 = time.perf_counter()
    res = search(a.map.mu, b.map.mu, sa, sb, prm, pairs=pairs)
    out["search_nadir_oblique"] = {"submaps_a": len(sa), "submaps_b": len(sb), "all_pairs": len(sa) * len(sb),
                                   "pairs_timed": len(pairs), "time_per_pair_ms": res.info["time_per_pair_ms"],
                                   "wall_s": time.perf_counter() - t0, "workers": res.info["workers"]}
    print(out["search_nadir_oblique"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
