"""Inspector re-matching timings on the demo maps; writes JSON.

    python benchmarks/viewer.py [--data data] [--out benchmarks/results/viewer.json] [--skip-full]

On the demo's maps and match (made by ``vista demo`` if missing):
- an S_max or θ_RP change: every pair from the cache, re-pruned and re-evaluated;
- a γ change, the selected pair alone (the 30 largest pairs, one at a time);
- a γ change, the full all-to-all (unless --skip-full), on all cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vista_core import demo, evaluation
from vista_core.mapping.runs import load_run
from vista_core.params import from_dict
from vista_core.matching.rematch import Rematcher
from vista_core.matching.match_files import load_match


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "viewer.json")
    ap.add_argument("--skip-full", action="store_true")
    args = ap.parse_args()
    paths = demo.prepare(args.data)
    a, b = load_run(paths.run("nadir")), load_run(paths.run("oblique"))
    match = load_match(paths.match)
    params = from_dict(match.info["params"])
    seq_a, seq_b = a.sequence(), b.sequence()
    r = Rematcher(a.map.mu, b.map.mu, a.camera_tilt_deg, b.camera_tilt_deg)
    r.seed(match, params)
    out: dict = {"machine": {"cores": os.cpu_count(), "platform": platform.platform()},
                 "pairs": int(len(match.pairs.size)), "landmarks": {"a": len(a.map), "b": len(b.map)}}

    def update(prm) -> float:
        t0 = time.perf_counter()
        res = r.search(prm)
        evaluation.pair_labels(res, a.map.mu, b.map.mu, seq_a, seq_b, prm.evaluation)
        return time.perf_counter() - t0

    cached = [update(params.replace(search={"min_correspondences": k})) for k in (3, 5, 6, 4)]
    cached += [update(params.replace(search={"max_roll_pitch": v})) for v in (3.0, 10.0, 6.0)]
    out["cached_update_s"] = {"median": float(np.median(cached)), "max": float(np.max(cached))}
    gamma = params.replace(clipper={"min_pair_distance": params.clipper.min_pair_distance + 0.1})
    top = np.argsort(-match.pairs.size, kind="stable")[:30]
    single = []
    for k in top:
        t0 = time.perf_counter()
        r.match_pair(gamma, int(match.pairs.sub_a[k]), int(match.pairs.sub_b[k]))
        single.append(time.perf_counter() - t0)
    out["selected_pair_rematch_ms"] = {"median": 1000 * float(np.median(single)), "max": 1000 * float(np.max(single))}
    if not args.skip_full:
        t0 = time.perf_counter()
        res = r.search(gamma)
        out["full_rematch_s"] = time.perf_counter() - t0
        out["full_rematch_pairs_computed"] = int(res.info["n_pairs"] - res.info["pairs_from_cache"])
        out["full_rematch_ms_per_pair_per_core"] = 1000 * out["full_rematch_s"] * r.workers / max(1, out["full_rematch_pairs_computed"])
    r.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from vista_core.io_utils import atomic_write_text
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
