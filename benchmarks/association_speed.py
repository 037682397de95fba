"""Descriptor-proposed associations (``association.top_k``) against all-to-all on the demo maps; writes JSON.

    python benchmarks/association_speed.py [--data data] [--k 0 3 5 8 12] [--full 3 5 8 12] [--pairs 300]
                                           [--seed 0] [--workers 0] [--out benchmarks/results/association_speed.json]

For every k of ``--k`` (0 is the paper's all-to-all):

(a) per pair, on a fixed sample of ``--pairs`` submap pairs (seed ``--seed``) plus every relevant pair,
    on one thread (``engine.PairEngine``, the search's per-pair path): associations (CLIPPER's nodes),
    consistent association pairs (edges), gradient evaluations and time per pair (ms per pair per core);
    the share of true correspondences (landmarks within ``evaluation.max_association_error`` under the
    ground truth, mutually nearest) among the proposals of the relevant pairs. k = 0 is checked bit for
    bit against the demo's saved all-to-all match on the sample.
(b) for the k of ``--full``, the whole search (``search.search``, the ``vista match`` path, ``--workers``
    threads) on every demo pair: wall time, ms per pair per core (wall x threads / pairs), the pair-level
    R@100/90/80 (the demo's hull-IoU protocol, ``_common.Labels``; under ``by_protocol`` also the
    shared-objects and centre-distance protocols) and the map-level answer
    (``localization.answer.localize``: status, T_AB, its difference from all-to-all's, its error against the
    ground truth). All-to-all's answers are those of the saved match (the same, bit for bit: (a) checks a
    sample, ``benchmarks/shipped_identity.py`` more), its whole-search time the estimate from (a).
    Then the inspector's full re-match after a γ change (γ + 0.1 m; ``rematch.Rematcher`` seeded with that
    search, as ``vista view`` seeds it with the saved match).

The whole demo search estimate on 2 cores is (a)'s ms per pair per core (CPU time of the one thread: the
machine is shared, so its wall time is not one core's; the wall figures are beside it) x pairs / 2 +
the descriptors' time; the issue's targets (<= 30 s on 2 cores, <= 5 ms per pair per core) are marked met or missed.
The machine is shared: the load average at the start is in ``machine``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import _common
import numpy as np

from vista_core.evaluation import protocol as evaluation
from vista_core.localization.answer import localize, localization_error
from vista_core.matching import descriptors as D
from vista_core.matching.engine import PairEngine
from vista_core.matching.pairs import PairSet
from vista_core.matching.rematch import Rematcher
from vista_core.matching.search import pair_inputs, search
from vista_core.runtime.parallel import worker_count

TARGET_WHOLE_S, TARGET_MS_PER_PAIR = 30.0, 5.0
PROTOCOLS = ("hull_iou", "shared_objects", "center_distance")


def true_partners(demo, max_error: float) -> np.ndarray:
    """Per landmark of A its true partner in B (mutually nearest under the ground truth, within ``max_error``), or -1."""
    T = evaluation.true_transform(demo.seq_a, demo.seq_b)
    bt = demo.mu_b @ T[:3, :3].T + T[:3, 3]
    d = np.sqrt(((demo.mu_a[:, None, :] - bt[None, :, :]) ** 2).sum(-1))
    nn = d.argmin(1)
    ok = (d[np.arange(len(nn)), nn] < max_error) & (d.argmin(0)[nn] == np.arange(len(nn)))
    return np.where(ok, nn, -1)


def truth_kept(demo, params, inputs, rel_jobs: np.ndarray, partner: np.ndarray) -> dict:
    """Share of the relevant pairs' true correspondences among the proposals."""
    hit = total = 0
    for i, j in rel_jobs:
        ma, mb = demo.sub_a.members[i], demo.sub_b.members[j]
        if params.association.proposes:
            dist = D.descriptor_distances(inputs.descriptors_a[ma], inputs.descriptors_b[mb], params.association,
                                          inputs.sizes_a[ma], inputs.sizes_b[mb])
            nodes = D.proposals(dist, params.association)
        else:
            nodes = np.arange(len(ma) * len(mb))
        pos = {int(b): t for t, b in enumerate(mb)}
        truth = [t * len(mb) + pos[int(partner[a])] for t, a in enumerate(ma) if int(partner[a]) in pos]
        hit += int(np.isin(truth, nodes).sum())
        total += len(truth)
    return {"true_correspondences": total, "kept": hit, "share_kept": hit / total if total else None}


def answer_of(demo, result, params, t_true) -> dict:
    loc = localize(result, demo.mu_a, demo.mu_b, demo.run_a.map.cov, demo.run_b.map.cov, params)
    out = {"status": loc.status, "support": loc.support, "T_ab": None if loc.T_ab is None else loc.T_ab.tolist()}
    if loc.T_ab is not None:
        out["error_vs_truth"] = localization_error(loc.T_ab, t_true, demo.mu_b)
    return out


def t_difference(T: list | None, T_ref: list | None, mu_b: np.ndarray) -> dict | None:
    """Translation (m, at B's landmark centroid) and rotation (deg) between two T_AB; None unless both exist."""
    if T is None or T_ref is None:
        return None
    T, T_ref = np.asarray(T), np.asarray(T_ref)
    c = mu_b.mean(0)
    dt = float(np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (T_ref[:3, :3] @ c + T_ref[:3, 3])))
    R = T[:3, :3] @ T_ref[:3, :3].T
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return {"translation_m": dt, "rotation_deg": ang, "within_0.05_m_0.5_deg": dt <= 0.05 and ang <= 0.5}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--k", type=int, nargs="+", default=[0, 3, 5, 8, 12])
    ap.add_argument("--full", type=int, nargs="*", default=[3, 5, 8, 12], help="k of a whole search (k > 0)")
    ap.add_argument("--mutual", choices=("off", "on"), default="off")
    ap.add_argument("--ratio", type=float, default=1.0)
    ap.add_argument("--prior", type=float, default=0.0, help="association.prior_scale τ (0: no prior)")
    ap.add_argument("--pairs", type=int, default=300, help="(a): pairs sampled (0: every pair)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0, help="(b): threads (0: every core)")
    ap.add_argument("--rematch", type=int, nargs="*", default=[3], help="k of --full whose re-match is timed")
    ap.add_argument("--full-k0", action="store_true", help="(b) also for k = 0 (a whole all-to-all search, slow)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "association_speed.json")
    args = ap.parse_args()
    workers = worker_count(args.workers)
    demo = _common.load_demo(args.data)
    base = demo.params
    sizes = (demo.run_a.map.sizes, demo.run_b.map.sizes)
    n_a, n_b = len(demo.sub_a), len(demo.sub_b)
    P = n_a * n_b
    rel = _common.relevant_jobs(demo)
    jobs = _common.with_jobs(_common.sample_jobs(n_a, n_b, args.pairs, args.seed), rel, n_b)
    saved = demo.match.pairs
    t_true = evaluation.true_transform(demo.seq_a, demo.seq_b)
    labels = {proto: _common.Labels(dataclasses.replace(demo, params=base.replace(evaluation={"relevance": proto})),
                                    demo.match) for proto in PROTOCOLS}
    partner = true_partners(demo, base.evaluation.max_association_error)
    ref_figs = {proto: lab.figures(saved) for proto, lab in labels.items()}
    ref_fig = ref_figs["hull_iou"]
    ref_answer = answer_of(demo, demo.match, base, t_true)
    out: dict = {"benchmark": "association_speed", "machine": _common.machine(), "command": _common.command(),
                 "workers": workers, "demo_pairs": P, "relevant_pairs": int(len(rel)),
                 "sample": {"pairs": int(len(jobs)), "seed": args.seed,
                            "note": f"{args.pairs} pairs drawn with seed {args.seed} plus every relevant pair, one thread"},
                 "targets": {"whole_demo_search_s_on_2_cores": TARGET_WHOLE_S, "ms_per_pair_per_core": TARGET_MS_PER_PAIR},
                 "all_to_all": {"recall_at_precision": ref_fig["recall_at_precision"], "answer": ref_answer,
                                "hypotheses_at_s_max": ref_fig["hypotheses_at_s_max"], "n_correct": ref_fig["n_correct"],
                                "by_protocol": {proto: {"recall_at_precision": f["recall_at_precision"],
                                                        "n_relevant": f["n_relevant"]} for proto, f in ref_figs.items()},
                                "source": "the demo's saved match"},
                 "by_k": {}}

    def save() -> None:
        _common.write_json(args.out, out)

    warm = pair_inputs(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, base.replace(association={"top_k": 3}), sizes)
    PairEngine(warm).match_batch(jobs[:4])  # numba's cached kernels loaded (both paths)
    PairEngine(pair_inputs(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, base, sizes)).match_batch(jobs[:2])
    for k in args.k:
        params = base.replace(association={"top_k": k, "mutual": args.mutual, "ratio": args.ratio,
                                           "prior_scale": args.prior}) if k else base
        t0 = time.perf_counter()
        inputs = pair_inputs(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, params, sizes)
        desc_s = time.perf_counter() - t0
        eng = PairEngine(inputs, threads=1)
        t0, c0 = time.perf_counter(), time.process_time()
        found = eng.match_batch(jobs)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        got = PairSet.from_results(jobs[:, 0], jobs[:, 1], found, demo.sub_a.members, demo.sub_b.members)
        st = eng.stats
        ms_wall = 1000 * wall / len(jobs)
        ms = 1000 * cpu / len(jobs)  # CPU time: the machine is shared, its wall time per pair is not one core's
        row = {"association": params.association.to_dict(),
               "per_pair": {"associations_mean": st.associations / st.pairs, "edges_mean": st.edges / st.pairs,
                            "gradients_mean": st.gradients / st.pairs,
                            "gradients_mean_unbounded": st.gradients / max(1, st.pairs - st.bounded),
                            "pairs_bounded": st.bounded, "ms_per_pair_per_core": ms, "ms_per_pair_wall_one_thread": ms_wall,
                            "ms": _common.ms_stats(got.seconds),
                            "affinity_ms_mean": 1000 * st.affinity_s / st.pairs,
                            "solve_ms_mean": 1000 * st.solve_s / st.pairs},
               "descriptors_s": desc_s if k else 0.0,
               "truth_among_proposals_relevant_pairs": truth_kept(demo, params, inputs, rel, partner)}
        est = ms * P / 2 / 1000 + row["descriptors_s"]
        row["whole_demo_search_estimate_s_on_2_cores"] = est
        row["targets_met"] = {"whole_demo_search_30_s": est <= TARGET_WHOLE_S, "ms_per_pair_5": ms <= TARGET_MS_PER_PAIR}
        if k == 0:
            cmp = _common.compare_pairsets(got, _common.take(saved, _common.rows_of(saved, jobs, n_b)), len(demo.mu_b))
            row["sample_vs_saved_match"] = _common.public(cmp)
        print(f"k = {k}: {row['per_pair']['associations_mean']:.0f} associations, {row['per_pair']['edges_mean']:.0f} "
              f"edges, {row['per_pair']['gradients_mean']:.0f} gradients, {ms:.2f} ms per pair per core; truth kept "
              f"{row['truth_among_proposals_relevant_pairs']['share_kept']}; whole demo ~{est:.1f} s on 2 cores",
              flush=True)
        if (k and k in args.full) or (k == 0 and args.full_k0):
            t0, c0 = time.perf_counter(), time.process_time()
            res = search(demo.mu_a, demo.mu_b, demo.sub_a, demo.sub_b, params, workers=workers, sizes=sizes)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            figs = {proto: lab.figures(res.pairs) for proto, lab in labels.items()}
            fig = figs["hull_iou"]
            ans = answer_of(demo, res, params, t_true)
            row["whole_search"] = {
                "wall_s": wall, "cpu_s": cpu, "threads": workers, "ms_per_pair_per_core_wall": 1000 * wall * workers / P,
                "ms_per_pair_per_core_cpu": 1000 * cpu / P, "whole_search_s_on_2_free_cores_from_cpu": cpu / 2,
                "recall_at_precision": fig["recall_at_precision"], "recall_change": _common.recall_delta(fig, ref_fig),
                "hypotheses_at_s_max": fig["hypotheses_at_s_max"], "n_correct": fig["n_correct"],
                "by_protocol": {proto: {"recall_at_precision": f["recall_at_precision"], "n_relevant": f["n_relevant"],
                                        "recall_change": _common.recall_delta(f, ref_figs[proto])}
                                for proto, f in figs.items()},
                "answer": ans, "same_status_as_all_to_all": ans["status"] == ref_answer["status"],
                "T_ab_vs_all_to_all": t_difference(ans["T_ab"], ref_answer["T_ab"], demo.mu_b)}
        if k and k in args.full and k in args.rematch:
            # the inspector's full re-match after a γ change, the search above seeding its cache
            rm = Rematcher.for_runs(demo.run_a, demo.run_b, workers)
            rm.seed(res, params)
            gamma = params.replace(clipper={"min_pair_distance": params.clipper.min_pair_distance + 0.1})
            t0, c0 = time.perf_counter(), time.process_time()
            again = rm.search(gamma)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            row["whole_search"]["rematch_after_gamma_change"] = {
                "wall_s": wall, "cpu_s": cpu, "s_on_2_free_cores_from_cpu": cpu / 2,
                "pairs_from_cache": again.info["pairs_from_cache"], "gamma_m": gamma.clipper.min_pair_distance}
            print(f"  re-match after a γ change: {wall:.1f} s wall, {cpu:.1f} s CPU", flush=True)
        if "whole_search" in row:
            ans, fig = row["whole_search"]["answer"], row["whole_search"]
            r = fig["recall_at_precision"]
            print(f"  whole search {fig['wall_s']:.1f} s on {workers} threads ({fig['cpu_s']:.1f} s CPU); R@100/90/80 {r['100']:.3f}/{r['90']:.3f}/"
                  f"{r['80']:.3f} (all-to-all {ref_fig['recall_at_precision']['90']:.3f} at 90); answer "
                  f"{ans['status']} (all-to-all {ref_answer['status']}); T_AB vs all-to-all "
                  f"{row['whole_search']['T_ab_vs_all_to_all']}", flush=True)
        out["by_k"][str(k)] = row
        save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
