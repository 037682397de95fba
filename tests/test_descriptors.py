"""Descriptor-proposed associations (issue 20): invariance, tolerance, proposals, and k = 0 = all-to-all."""

from __future__ import annotations

import numpy as np
import pytest

from vista_core.matching import descriptors as D
from vista_core.matching.engine import match_points
from vista_core.matching.search import search
from vista_core.params import AssociationParams, ParameterError, VistaParams


def room_map(n: int = 600, side: float = 6.0, seed: int = 0) -> np.ndarray:
    """A seeded random room: n landmarks over side x side m, heights 0-2.5 m (about the demo's density)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, side, (n, 2)), rng.uniform(0, 2.5, n)])


def yaw_move(points: np.ndarray, yaw: float, t: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return points @ R.T + t


def test_descriptors_are_invariant_to_yaw_and_translation():
    pts = room_map()
    prm = AssociationParams(top_k=3)
    ref = D.map_descriptors(pts, prm)
    assert ref.shape == (len(pts), prm.radial_bins * prm.height_bins) and ref.sum() > 0
    rng = np.random.default_rng(1)
    for _ in range(5):
        moved = yaw_move(pts, rng.uniform(-np.pi, np.pi), rng.uniform(-50, 50, 3))
        np.testing.assert_allclose(D.map_descriptors(moved, prm), ref, rtol=0, atol=1e-9)


def test_a_landmark_stays_nearest_to_itself_when_a_fifth_of_its_neighbours_are_missing():
    pts = room_map()
    prm = AssociationParams(top_k=1)
    full = D.map_descriptors(pts, prm)
    keep = np.random.default_rng(2).random(len(pts)) >= 0.2
    keep[:100] = True  # the landmarks compared are in both maps
    part = D.map_descriptors(pts[keep], prm)
    idx_in_part = np.cumsum(keep)[:100] - 1
    dist = D.descriptor_distances(full[:100], part, prm)
    to_self = dist[np.arange(100), idx_in_part]
    others = dist.copy()
    others[np.arange(100), idx_in_part] = np.inf
    assert (to_self < others.min(1)).mean() >= 0.9


def test_proposals_of_an_overlapping_pair_hold_most_true_correspondences():
    rng = np.random.default_rng(3)
    a = room_map(seed=3)
    keep = rng.random(len(a)) >= 0.15                                        # B misses 15 % of A's objects ...
    extra = np.column_stack([rng.uniform(0, 6, (60, 2)), rng.uniform(0, 2.5, 60)])  # ... and has 60 of its own
    b_true = np.vstack([a[keep], extra]) + rng.normal(0, 0.01, (keep.sum() + 60, 3))
    b = yaw_move(b_true, 1.1, np.array([3.0, -2.0, 0.4]))
    prm = AssociationParams(top_k=5)
    da, db = D.map_descriptors(a, prm), D.map_descriptors(b, prm)
    # a 2 m window of A in the middle and B's landmarks of the same place
    ma = np.flatnonzero(np.all(np.abs(a[:, :2] - 3.0) <= 1.0, 1))
    mb = np.flatnonzero(np.all(np.abs(b_true[:, :2] - 3.0) <= 1.0, 1))
    nodes = D.proposals(D.descriptor_distances(da[ma], db[mb], prm), prm)
    true_b = np.full(len(a), -1)
    true_b[np.flatnonzero(keep)] = np.arange(keep.sum())
    pos_b = {j: t for t, j in enumerate(mb)}
    truth = [i * len(mb) + pos_b[true_b[a_i]] for i, a_i in enumerate(ma) if true_b[a_i] in pos_b]
    assert len(truth) > 20
    assert np.isin(truth, nodes).mean() >= 0.8
    assert len(nodes) < 0.3 * len(ma) * len(mb)  # and far fewer than all-to-all


def test_proposals_follow_k_mutual_and_ratio():
    dist = np.array([[0.0, 1.0, 5.0], [1.0, 0.5, 5.0], [9.0, 9.0, 9.0]])
    nodes = lambda **kw: D.proposals(dist, AssociationParams(**kw)).tolist()  # noqa: E731
    assert nodes(top_k=0) == list(range(9))
    assert nodes(top_k=1) == [0, 2, 4, 6]           # rows: 0, 4, 6 (ties: the first); columns: 0, 4, 2
    assert nodes(top_k=1, mutual="on") == [0, 4]
    assert nodes(top_k=1, ratio=0.6) == [0, 4]      # row 2's best (9) is not below 0.6 x its second (9)
    assert nodes(top_k=3) == list(range(9))


@pytest.mark.parametrize("bad", [{"top_k": -1}, {"ratio": 0.0}, {"ratio": -0.5}, {"ratio": 1.01},
                                 {"ratio": float("nan")}, {"radius": float("nan")}, {"radius": 0.0},
                                 {"radial_bins": 0}, {"height_bins": 1.5}, {"top_k": 2.0}, {"mutual": "yes"}])
def test_association_parameters_are_validated(bad):
    with pytest.raises(ParameterError, match="association"):
        VistaParams().replace(association=bad)


def test_the_subset_graph_on_every_association_is_the_all_to_all_graph():
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 2, (30, 3))
    b = np.vstack([a[:20] + [0.3, 0.1, 0.05] + rng.normal(0, 0.005, (20, 3)), rng.uniform(0, 2, (10, 3))])
    sizes = rng.uniform(0.1, 1.0, 30), rng.uniform(0.1, 1.0, 30)
    for clipper in ({}, {"size_weighting": "geometric", "min_size_ratio": 0.3}):
        base = VistaParams().replace(clipper=clipper)
        ref, st_ref = match_points(a, b, base, *sizes)
        got, st = match_points(a, b, base.replace(association={"top_k": 30}), *sizes)  # k >= n: every association
        assert st.edges == st_ref.edges and st.associations == st_ref.associations
        assert np.array_equal(got.assoc, ref.assoc) and got.score == ref.score and np.array_equal(got.T_ab, ref.T_ab)
        few, st_few = match_points(a, b, base.replace(association={"top_k": 3}), *sizes)
        assert st_few.associations < st_ref.associations and st_few.edges < st_ref.edges


def test_k_zero_is_the_all_to_all_search_bit_for_bit(viewer_pair):
    ra, rb, match, params = viewer_pair
    # every other association field set: with k = 0 none of them may change a bit
    odd = params.replace(association={"top_k": 0, "mutual": "on", "ratio": 0.3, "radius": 3.0, "radial_bins": 7,
                                      "height_bins": 1, "size_weight": 2.0})
    res = search(ra.map.mu, rb.map.mu, match.submaps_a, match.submaps_b, odd, workers=1,
                 sizes=(ra.map.sizes, rb.map.sizes))
    saved = match.pairs
    for name in ("size", "score", "T_ab", "rpy_deg", "pruned", "assoc_offsets", "assoc_a", "assoc_b", "bounded"):
        assert np.array_equal(getattr(res.pairs, name), getattr(saved, name), equal_nan=True), name
    # and the proposal mode runs on the same pairs, with fewer associations
    few = search(ra.map.mu, rb.map.mu, match.submaps_a, match.submaps_b, params.replace(association={"top_k": 3}),
                 workers=1, sizes=(ra.map.sizes, rb.map.sizes))
    assert len(few.pairs) == len(saved)


def test_the_rematch_cache_is_keyed_by_the_association_section(viewer_pair):
    from vista_core.matching.rematch import Rematcher
    ra, rb, match, params = viewer_pair
    rm = Rematcher.for_runs(ra, rb, workers=1)
    rm.seed(match, params)
    k3 = params.replace(association={"top_k": 3})
    got = rm.search(k3)
    assert got.info["pairs_from_cache"] == 0  # the all-to-all results seeded above are not the k = 3 ones
    ref = search(ra.map.mu, rb.map.mu, got.submaps_a, got.submaps_b, k3, workers=1, sizes=(ra.map.sizes, rb.map.sizes))
    for name in ("size", "score", "T_ab", "assoc_a", "assoc_b"):
        assert np.array_equal(getattr(got.pairs, name), getattr(ref.pairs, name)), name
    # with k = 0 the other association fields are moot: the seeded all-to-all results serve
    again = rm.search(params.replace(association={"radius": 2.5, "mutual": "on"}))
    assert again.info["pairs_from_cache"] == again.info["n_pairs"]
    # a descriptor field changes the k = 3 proposals: recomputed
    assert rm.search(k3.replace(association={"radius": 2.5})).info["pairs_from_cache"] == 0
    assert rm.search(k3).info["pairs_from_cache"] == got.info["n_pairs"]


def test_the_proposal_path_refuses_a_huge_graph_and_stops_when_cancelled():
    from vista_core.matching.engine import Cancelled, PairTooLarge
    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 2, (30, 3)), rng.uniform(0, 2, (30, 3))
    prm = VistaParams().replace(association={"top_k": 5})
    _, st = match_points(a, b, prm)
    assert st.edges > 10
    with pytest.raises(PairTooLarge, match="max_pair_edges"):
        match_points(a, b, prm.replace(search={"max_pair_edges": 10}))
    with pytest.raises(Cancelled):
        match_points(a, b, prm, cancel=np.ones(1, np.int64))
