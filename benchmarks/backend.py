"""Back-end timings; writes JSON.

    python benchmarks/backend.py [--out benchmarks/results/backend.json] [--pairs 1000] [--data DIR]

- CLIPPER affinity and solve times at n = 20, 50, 100 (all-to-all, 60 % inliers, 10 m cube,
  σ = 0.05 m, ε = 0.1 m: the reference cases' generator, ``_common.generator_case``), best of
  5, on the compiled per-pair path the search uses (``engine.match_points``: candidates and
  scores, then graph assembly, gradient ascent and rounding), with the numpy path beside it
  for comparison (``clipper_reference.consistency_graph`` + ``solve_graph``, and that solve with its
  loop in numpy); the two paths' selections are checked to be the same;
- triangulation time per track and map bytes per landmark, highbay-1 nadir and oblique
  (groundtruth tracker, drift-free sequences simulated under ``--data``);
- search time per submap pair, highbay-1 nadir against oblique, with ``search.search`` (the
  ``vista match`` path, all cores) over ``--pairs`` pairs drawn at random (seed 0) from the
  all-to-all set (0 = all of them): per-pair time and wall x threads / pairs.

A few minutes on 2 cores when the sequences must be simulated, about a minute after that.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import _common
from vista_core.matching import submaps
from vista_core.mapping.runs import load_run, run_map
from vista_core.params import VistaParams
from vista_core.matching.search import search
from vista_core.simulation.simulate import SimulationConfig, simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/backend.json"))
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--data", type=Path, default=None, help="where to simulate and map (default: a temporary folder)")
    args = ap.parse_args()
    data = args.data or Path(tempfile.mkdtemp())
    out: dict = {"benchmark": "backend", "cores": os.cpu_count(), "machine": platform.processor() or platform.machine(),
                 "machine_info": _common.machine(), "command": _common.command()}
    _common.clipper_case_times(20, repeats=1)  # warm-up: numba's cached kernels load on first use
    out["clipper"] = [_common.clipper_case_times(n) for n in (20, 50, 100)]
    for r in out["clipper"]:
        print(f"CLIPPER n = {r['n']}: compiled {r['affinity_ms']:.2f} + {r['solve_ms']:.2f} ms; "
              f"numpy path {r['numpy_path']['affinity_ms']:.2f} + {r['numpy_path']['solve_ms']:.2f} ms "
              f"(numpy loop solve {r['numpy_loop_solve_ms']:.2f} ms); same selection {r['compiled_equals_numpy_path']}")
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
    sa = submaps.build(a.map.mu, prm.submaps, a.camera_tilt_deg, a.map.sigma_max)
    sb = submaps.build(b.map.mu, prm.submaps, b.camera_tilt_deg, b.map.sigma_max)
    pairs = np.stack(np.meshgrid(np.arange(len(sa)), np.arange(len(sb)), indexing="ij"), -1).reshape(-1, 2)
    if args.pairs and args.pairs < len(pairs):
        pairs = pairs[np.random.default_rng(0).choice(len(pairs), args.pairs, replace=False)]
    search(a.map.mu, b.map.mu, sa, sb, prm, pairs=pairs[:2])  # warm-up
    t0 = time.perf_counter()
    res = search(a.map.mu, b.map.mu, sa, sb, prm, pairs=pairs)
    wall = time.perf_counter() - t0
    out["search_nadir_oblique"] = {"submaps_a": len(sa), "submaps_b": len(sb), "all_pairs": len(sa) * len(sb),
                                   "pairs_timed": len(pairs), "time_per_pair_ms": res.info["time_per_pair_ms"],
                                   "per_pair_ms": _common.ms_stats(res.pairs.seconds),
                                   "wall_s": wall, "workers": res.info["workers"],
                                   "ms_per_pair_per_core": 1000 * wall * res.info["workers"] / len(pairs),
                                   "pairs_bounded": res.info["pairs_bounded"]}
    print(out["search_nadir_oblique"])
    _common.write_json(args.out, out)


if __name__ == "__main__":
    main()
