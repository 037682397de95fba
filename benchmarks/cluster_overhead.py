"""The cost of Dask: the same search on this process's threads and on ``--cluster local:N``; writes JSON.

    python benchmarks/cluster_overhead.py [--out benchmarks/results/cluster.json] [--workers 2]
        [--points 400] [--side 12] [--max-landmarks 20] [--pairs 0] [--repeats 3] [--runs RUN_A RUN_B]

The input is a synthetic pair of maps (``--points`` random landmarks over ``--side`` m, the second
map a rotated and shifted copy with 1 cm noise), or two run folders (``--runs``). The local search
uses every core; the cluster has ``--workers`` processes with the cores shared among them. Times
are the best of ``--repeats``: ``local_s``, ``cluster_s`` (a running cluster: the inputs scattered,
the batches run, the PairSet assembled) and ``cluster_start_s`` (starting the cluster, checking and
warming its workers), apart. ``ratio`` = cluster_s / local_s (target <= 1.2); ``identical`` says
whether every PairSet array but the times agreed bit for bit. Measure on a quiet machine: the JSON
records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vista_core.runtime.cluster import cores, open_cluster
from vista_core.data.geometry import make_pose, rot_z
from vista_core.data.files import atomic_write_text
from vista_core.matching import submaps
from vista_core.matching.search import all_pairs, search
from vista_core.params import VistaParams

TARGET_RATIO = 1.2


def synthetic(n: int, side: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Landmarks of A and the same from B's frame (a = T b, 1 cm noise); both seen from above."""
    rng = np.random.default_rng(seed)
    a = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n), rng.uniform(0, 0.5, n)])
    T = make_pose(rot_z(0.7), np.array([2.0, -1.0, 0.0]))
    return a, (a - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.01, a.shape), 0.0, 0.0


def same_pairs(x, y) -> bool:
    """Every PairSet array but the measured times, bit for bit."""
    return all(v.dtype == getattr(y, k).dtype and v.tobytes() == getattr(y, k).tobytes()
               for k, v in x.arrays().items() if k != "seconds")


def best(f, repeats: int):
    """The fastest of ``repeats`` calls of ``f``: (seconds, its result)."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = f()
        runs.append((time.perf_counter() - t0, r))
    return min(runs, key=lambda t: t[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/cluster.json"))
    ap.add_argument("--workers", type=int, default=2, help="Dask worker processes (local:N)")
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--side", type=float, default=12.0, help="m")
    ap.add_argument("--max-landmarks", type=int, default=20, help="n_max per submap")
    ap.add_argument("--pairs", type=int, default=0, help="match this many pairs drawn at random (0 = all)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", nargs=2, type=Path, default=None, metavar=("RUN_A", "RUN_B"),
                    help="two run folders instead of the synthetic maps (their own parameters are not read)")
    args = ap.parse_args()

    params = VistaParams().replace(submaps={"max_landmarks": args.max_landmarks})
    if args.runs:
        from vista_core.mapping.runs import load_run
        ra, rb = load_run(args.runs[0]), load_run(args.runs[1])
        a, b, tilt_a, tilt_b = ra.map.mu, rb.map.mu, ra.camera_tilt_deg, rb.camera_tilt_deg
        source = {"runs": [str(p) for p in args.runs]}
    else:
        a, b, tilt_a, tilt_b = synthetic(args.points, args.side)
        source = {"synthetic": {"points": args.points, "side_m": args.side}}
    sa, sb = submaps.build(a, params.submaps, tilt_a), submaps.build(b, params.submaps, tilt_b)
    pairs = all_pairs(len(sa), len(sb))
    if args.pairs and args.pairs < len(pairs):
        pairs = pairs[np.sort(np.random.default_rng(0).choice(len(pairs), args.pairs, replace=False))]
    print(f"{len(sa)} x {len(sb)} submaps, {len(pairs)} pairs to match", flush=True)

    search(a, b, sa, sb, params, pairs=pairs[:4])  # numba's import and kernels, here as on the workers
    local_s, local = best(lambda: search(a, b, sa, sb, params, pairs=pairs), args.repeats)
    print(f"local: {local_s:.2f} s on {local.info['workers']} threads", flush=True)
    t0 = time.perf_counter()
    with open_cluster(f"local:{args.workers}") as ex:
        start_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        first = search(a, b, sa, sb, params, pairs=pairs, cluster=ex)
        first_s = time.perf_counter() - t0
        cluster_s, dask = best(lambda: search(a, b, sa, sb, params, pairs=pairs, cluster=ex), args.repeats)
    print(f"local:{args.workers}: started in {start_s:.2f} s, first search {first_s:.2f} s, best {cluster_s:.2f} s",
          flush=True)
    out = {"benchmark": "cluster_overhead", "cores": cores(), "machine": platform.processor() or platform.machine(),
           "load_average_1min": round(os.getloadavg()[0], 2), "input": source,
           "submaps_a": len(sa), "submaps_b": len(sb), "pairs": len(pairs), "repeats": args.repeats,
           "local_s": round(local_s, 4), "local_threads": local.info["workers"],
           "cluster": f"local:{args.workers}", "cluster_threads": dask.info["workers"],
           "batches": dask.info["batches"], "pairs_per_batch": dask.info["pairs_per_batch"],
           "cluster_start_s": round(start_s, 4), "cluster_first_s": round(first_s, 4), "cluster_s": round(cluster_s, 4),
           "ratio": round(cluster_s / local_s, 3), "ratio_with_start": round((start_s + cluster_s) / local_s, 3),
           "target_ratio": TARGET_RATIO,
           "identical": same_pairs(local.pairs, dask.pairs) and same_pairs(local.pairs, first.pairs)}
    print(json.dumps(out, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
