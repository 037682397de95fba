"""The search on the shipped demo's maps, bit for bit against the shipped match; writes JSON.

    python benchmarks/shipped_identity.py [--assets assets/demo] [--pairs 300] [--strongest 50] [--seed 0] [--workers 0]
                                          [--out benchmarks/results/shipped_identity.json]

``assets/demo`` holds both runs' maps and the all-to-all match made from them (demo.json names the
parameters and library versions). This runs ``search.search`` (the ``vista match`` path) on those
maps, under the match's own parameters, for a fixed sample of ``--pairs`` submap pairs plus the
``--strongest`` pairs of the largest saved |S|, and compares each pair's every array but the measured times with the
saved result. Point ``--assets`` at an older export (``git show``/``git worktree``) to check that a
code change left the answers as they were.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.mapping.landmark_map import load
from vista_core.matching.match_files import load_match
from vista_core.matching.search import search
from vista_core.params import from_dict
from vista_core.runtime.parallel import worker_count

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--assets", type=Path, default=ROOT / "assets" / "demo")
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--strongest", type=int, default=50, help="also the pairs of the largest saved |S|")
    ap.add_argument("--workers", type=int, default=0, help="threads (0: every core)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "shipped_identity.json")
    args = ap.parse_args()
    workers = worker_count(args.workers)
    meta = json.loads((args.assets / "demo.json").read_text(encoding="utf-8"))
    runs = sorted((args.assets / "runs").iterdir())
    map_a, map_b = (load(r / "map.vmap") for r in runs)
    match = load_match(args.assets / "match")
    params = from_dict(match.info["params"])
    sa, sb = match.submaps_a, match.submaps_b
    n_b = len(sb)
    hyp = np.argsort(-match.pairs.size, kind="stable")[:args.strongest]
    extra = np.stack([match.pairs.sub_a[hyp], match.pairs.sub_b[hyp]], axis=1).astype(np.int64)
    jobs = _common.with_jobs(_common.sample_jobs(len(sa), n_b, args.pairs, args.seed), extra, n_b)
    saved = _common.take(match.pairs, _common.rows_of(match.pairs, jobs, n_b))
    sizes = (map_a.sizes, map_b.sizes)
    search(map_a.mu, map_b.mu, sa, sb, params, workers=workers, pairs=jobs[:4], sizes=sizes)  # numba warm-up
    t0 = time.perf_counter()
    got = search(map_a.mu, map_b.mu, sa, sb, params, workers=workers, pairs=jobs, sizes=sizes)
    wall = time.perf_counter() - t0
    cmp = _common.compare_pairsets(got.pairs, saved, len(map_b.mu))
    arrays = {k: bool(np.array_equal(v, saved.arrays()[k], equal_nan=v.dtype.kind == "f"))
              for k, v in got.pairs.arrays().items() if k not in ("seconds",)}
    out = {"benchmark": "shipped_identity", "machine": _common.machine(), "command": _common.command(),
           "assets": str(args.assets), "made_with": meta.get("made_with"), "workers": workers,
           "pairs": {"matched": len(jobs), "of": len(sa) * n_b, "strongest_included": len(hyp),
                     "sample_seed": args.seed},
           **_common.public(cmp), "arrays_identical": arrays, "all_arrays_identical": all(arrays.values()),
           "wall_s": wall, "ms_per_pair_per_core": 1000 * wall * workers / len(jobs)}
    _common.write_json(args.out, out)
    print(f"{cmp['bit_identical']}/{len(jobs)} pairs bit-identical to the shipped match; all arrays identical: "
          f"{out['all_arrays_identical']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
