"""The compiled per-pair path gives the numpy path's answers, bit for bit; skipping, cancelling, refusing."""

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from vista_core.evaluation.protocol import pair_labels, pr_curve, recall_at_precision, summarize
from vista_core.matching import clipper_reference as clipper
from vista_core.matching import submaps as SM
from vista_core.matching.engine import Cancelled, PairEngine, PairInputs, PairTooLarge, match_points
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairSet
from vista_core.matching.clipper_reference import match_submaps
from vista_core.matching.search import search
from vista_core.params import VistaParams

REF = Path(__file__).resolve().parent / "data" / "clipper-reference"


def _same(a, b) -> bool:
    return (a.size == b.size and np.array_equal(a.assoc, b.assoc) and a.score == b.score
            and np.array_equal(a.T_ab, b.T_ab) and a.pruned == b.pruned)


@pytest.mark.parametrize("name", ["pts_n20_s0", "pts_n50_s0"])
@pytest.mark.parametrize("rounding", ["dsd_heu", "nonzero"])
def test_compiled_path_matches_the_numpy_path_and_the_reference(name, rounding):
    d = dict(np.load(REF / f"{name}.npz"))
    prm_ref = json.loads(str(d["params_json"]))
    pa, pb = d["D1"].T, d["D2"].T
    params = VistaParams().replace(clipper={"sigma": prm_ref["sigma"], "epsilon": prm_ref["epsilon"],
                                            "min_pair_distance": prm_ref["mindist"], "rounding": rounding})
    ours, stats = match_points(pa, pb, params, skip_bounded=False)
    ref = match_submaps(pa, pb, params)
    assert _same(ours, ref)
    assert stats.gradients > 0 and stats.edges > 0
    expected = d[f"out_ones_{rounding.upper()}_nodes"]
    nodes = ours.assoc[:, 0] * len(pb) + ours.assoc[:, 1]
    if rounding == "dsd_heu":
        assert nodes.tolist() == expected.tolist()
    else:
        assert sorted(nodes.tolist()) == sorted(expected.tolist())
    assert ours.score == pytest.approx(float(d["out_ones_score"]), rel=1e-6)


def test_compiled_path_matches_the_numpy_path_on_every_pair_of_a_simulated_match(viewer_pair):
    ra, rb, m, params = viewer_pair
    sa, sb = m.submaps_a, m.submaps_b
    rng = np.random.default_rng(0)
    sizes_a, sizes_b = rng.uniform(0.05, 0.5, len(ra.map)), rng.uniform(0.05, 0.5, len(rb.map))
    sized = params.replace(clipper={"size_weighting": "geometric", "min_size_ratio": 0.4})
    for k in range(len(m.pairs)):
        i, j = int(m.pairs.sub_a[k]), int(m.pairs.sub_b[k])
        pa, pb = ra.map.mu[sa.members[i]], rb.map.mu[sb.members[j]]
        ours, _ = match_points(pa, pb, params, skip_bounded=False)
        assert _same(ours, match_submaps(pa, pb, params)), k
        if m.pairs.bounded[k]:  # the search skipped it, a bound having proved |S| too small for a transform
            assert m.pairs.size[k] == 0 and ours.size < MIN_TRANSFORM_SIZE, k
            continue
        assert ours.size == m.pairs.size[k] and ours.score == m.pairs.score[k]
        if k % 5 == 0:  # the size term drops and re-weights associations: the same on both paths
            za, zb = sizes_a[sa.members[i]], sizes_b[sb.members[j]]
            assert _same(match_points(pa, pb, sized, za, zb, skip_bounded=False)[0],
                         match_submaps(pa, pb, sized, za, zb)), k


def test_threads_give_the_single_thread_answers(viewer_pair):
    ra, rb, m, params = viewer_pair
    one = search(ra.map.mu, rb.map.mu, m.submaps_a, m.submaps_b, params, workers=1)
    two = search(ra.map.mu, rb.map.mu, m.submaps_a, m.submaps_b, params, workers=2)
    for name in ("sub_a", "sub_b", "size", "score", "T_ab", "assoc_a", "assoc_b", "pruned"):
        assert np.array_equal(getattr(one.pairs, name), getattr(two.pairs, name)), name
        assert np.array_equal(getattr(one.pairs, name), getattr(m.pairs, name)), name


def test_exact_skipping_leaves_the_evaluation_unchanged(viewer_pair):
    ra, rb, _, params = viewer_pair
    # small windows with few, sparse landmarks: some pairs' graphs are provably too small for a transform
    prm = params.replace(submaps={"window_size": 0.75, "window_step": 0.5, "max_landmarks": 8},
                         clipper={"epsilon": 0.04, "sigma": 0.02})
    sa = SM.build(ra.map.mu, prm.submaps, ra.camera_tilt_deg)
    sb = SM.build(rb.map.mu, prm.submaps, rb.camera_tilt_deg)
    inputs = PairInputs(ra.map.mu, rb.map.mu, sa.members, sb.members, prm)
    jobs = np.stack(np.meshgrid(np.arange(len(sa)), np.arange(len(sb)), indexing="ij"), -1).reshape(-1, 2)
    with_skip = PairEngine(inputs, threads=2, skip_bounded=True).match_batch(jobs)
    without = PairEngine(inputs, threads=2, skip_bounded=False).match_batch(jobs)
    bounded = np.array([r.bounded for r in with_skip])
    assert bounded.sum() >= 10, "the case must exercise the bound"
    assert all(r.size < 3 for r, b in zip(without, bounded) if b)  # the bound was right every time
    sets = [PairSet.from_results(jobs[:, 0], jobs[:, 1], res, sa.members, sb.members) for res in (with_skip, without)]

    class Match:  # what pair_labels reads
        def __init__(self, pairs):
            self.pairs, self.submaps_a, self.submaps_b = pairs, sa, sb

    seq_a, seq_b = ra.sequence(), rb.sequence()
    _, relevant, correct = pair_labels(Match(sets[0]), ra.map.mu, rb.map.mu, seq_a, seq_b, prm.evaluation)
    _, relevant2, correct2 = pair_labels(Match(sets[1]), ra.map.mu, rb.map.mu, seq_a, seq_b, prm.evaluation)
    assert np.array_equal(relevant, relevant2) and np.array_equal(correct, correct2)
    curves = [pr_curve(s.size, s.pruned, correct, relevant) for s in sets]
    assert curves[0] == curves[1]
    for lv in (1.0, 0.9, 0.8):
        assert recall_at_precision(curves[0], lv) == recall_at_precision(curves[1], lv)
    for s_max in range(0, 8):
        assert np.array_equal(sets[0].hypotheses(s_max), sets[1].hypotheses(s_max))
        assert summarize(sets[0], correct, relevant, s_max)["hypotheses"] == \
            summarize(sets[1], correct, relevant, s_max)["hypotheses"]


def _dense_pair(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 2, (n, 3)) * [1, 1, 0.1]
    return pts, pts + rng.normal(0, 0.005, pts.shape)


def test_a_long_pair_is_cancelled_at_once():
    pa, pb = _dense_pair(110)  # 12,100 associations, 23 M consistent pairs: about 10 s to solve
    prm = VistaParams().replace(clipper={"epsilon": 0.3, "sigma": 0.15})
    eng = PairEngine(PairInputs(pa, pb, (np.arange(110),), (np.arange(110),), prm), threads=1)
    out = {}

    def run():
        t0 = time.perf_counter()
        try:
            eng.match(0, 0)
            out["result"] = "finished"
        except Cancelled:
            out["result"] = "cancelled"
        out["s"] = time.perf_counter() - t0

    th = threading.Thread(target=run)
    th.start()
    time.sleep(3.0)  # inside the solve (building the graph takes about 2 s)
    t_cancel = time.perf_counter()
    eng.cancel()
    th.join(10)
    assert out["result"] == "cancelled"
    assert time.perf_counter() - t_cancel < 1.0
    with pytest.raises(Cancelled):
        eng.match(0, 0)


def test_a_pair_too_large_for_memory_is_refused_before_it_is_built():
    pa, pb = _dense_pair(60)
    prm = VistaParams().replace(clipper={"epsilon": 0.4, "sigma": 0.2}, search={"max_pair_edges": 1000})
    with pytest.raises(PairTooLarge, match=r"search\.max_pair_edges = 1,000"):
        match_points(pa, pb, prm)


def test_the_prefilter_keeps_the_true_pairs_and_records_the_rest(viewer_pair):
    ra, _, _, params = viewer_pair
    prm = params.replace(search={"prefilter_top_k": 3})
    sa = SM.build(ra.map.mu, prm.submaps, ra.camera_tilt_deg)
    res = search(ra.map.mu, ra.map.mu, sa, sa, prm, workers=2)
    p = res.pairs
    n = len(sa)
    assert p.filtered.sum() == n * n - 3 * n and res.info["pairs_filtered"] == n * n - 3 * n
    diag = p.sub_a == p.sub_b
    assert not p.filtered[diag].any()  # a submap's own copy is always among its most similar
    assert np.all(p.size[p.filtered] == 0) and np.all(p.pruned[p.filtered])
    full = search(ra.map.mu, ra.map.mu, sa, sa, params.replace(search={"prefilter_top_k": n}), workers=2)
    assert not full.pairs.filtered.any()
