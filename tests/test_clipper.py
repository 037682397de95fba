"""CLIPPER against the reference C++ implementation's outputs in tests/data/clipper-reference."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from vista_core.matching import clipper_reference as clipper

REF = Path(__file__).resolve().parent / "data" / "clipper-reference"  # PROVENANCE.md, LICENSE.md there

ROUNDINGS = {"NONZERO": "nonzero", "DSD": "dsd", "DSD_HEU": "dsd_heu"}


def _load(name):
    return dict(np.load(REF / f"{name}.npz"))


def _runs(d):
    """(u0 name, rescale) pairs present in a case."""
    out = []
    for key in d:
        if key.endswith("_DSD_HEU_nodes"):
            tag = key[len("out_"):-len("_DSD_HEU_nodes")]
            out.append(tag)
    return sorted(out)


BACKENDS = pytest.mark.parametrize("backend", ["auto", "numpy"])  # auto = the numba loop when C is M's pattern


def _check_runs(d, M, C, backend="auto"):
    m = M.shape[0]
    for tag in _runs(d):
        rescale = not tag.endswith("_norescale")
        u0_name = tag.replace("_norescale", "")
        u0 = d[f"u0_{u0_name}"] if f"u0_{u0_name}" in d else np.ones(m)
        settings = clipper.SolverSettings(rescale_u0=rescale)
        for ref_name, ours in ROUNDINGS.items():
            res = clipper.solve(M, C, u0=u0, rounding=ours, settings=settings, backend=backend)
            expected = d[f"out_{tag}_{ref_name}_nodes"]
            if ours == "dsd_heu":  # the reference lists these by decreasing u: same order
                assert res.selected.tolist() == expected.tolist(), (tag, ref_name)
            else:
                assert sorted(res.selected.tolist()) == sorted(expected.tolist()), (tag, ref_name)
        assert res.score == pytest.approx(float(d[f"out_{tag}_score"]), rel=1e-6)
        assert np.allclose(res.u, d[f"out_{tag}_u"], atol=1e-6)
        assert res.iterations == int(d[f"out_{tag}_ifinal"])


@BACKENDS
@pytest.mark.parametrize("name", ["pts_n20_s0", "pts_n50_s0"])
def test_point_cloud_cases_match_the_reference(name, backend):
    d = _load(name)
    prm = json.loads(str(d["params_json"]))
    D1, D2, A = d["D1"].T, d["D2"].T, d["A"]
    M, C = clipper.euclidean_affinity(D1, D2, A, prm["sigma"], prm["epsilon"], prm["mindist"])
    m = len(A)
    ref = sp.coo_matrix((d["M_v"], (d["M_i"], d["M_j"])), shape=(m, m)).toarray()
    ref = ref + ref.T + np.eye(m)
    assert np.abs(M.toarray() - ref).max() < 1e-9
    assert np.array_equal(C.toarray() > 0, ref > 0)
    _check_runs(d, M, C, backend)
    # the true inliers are found
    res = clipper.solve(M, C, u0=d["u0_ones"], rounding="nonzero")
    assert set(res.selected.tolist()) == set(d["gt_idx"].tolist())


def test_weighted_matrix_case_matches_the_reference():
    d = _load("matrix20_dsdtest")
    _check_runs(d, d["M"], d["C"])
    # sparse input gives the same answer as dense
    a = clipper.solve(sp.csr_matrix(d["M"]), sp.csr_matrix(d["C"]), u0=d["u0_rand"], rounding="dsd")
    b = clipper.solve(d["M"], d["C"], u0=d["u0_rand"], rounding="dsd")
    assert a.selected.tolist() == b.selected.tolist()


@BACKENDS
def test_unit_case_matches_the_reference(backend):
    d = _load("unittest_4x3")
    M, C = clipper.euclidean_affinity(d["D1"].T, d["D2"].T, d["A"], 0.01, 0.06)
    assert np.abs(M.toarray() - d["M_full"]).max() < 1e-9
    _check_runs(d, M, C, backend)


def _random_problem(rng, n, inliers, noise=0.01, side=10.0):
    a = rng.uniform(0, side, (n, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    b = rng.uniform(0, side, (n, 3))
    b[:inliers] = a[:inliers] @ q.T + [1, 2, 3] + rng.normal(0, noise, (inliers, 3))
    return a, b


def test_fast_affinity_equals_the_every_pair_definition():
    rng = np.random.default_rng(0)
    a, b = _random_problem(rng, 25, 10)
    A = clipper.all_to_all(25, 25)
    for mindist in (0.0, 1.5):
        fast = clipper._consistent_pairs_all(a, b, np.arange(625).reshape(25, 25), 0.05, 0.1, mindist)
        slow = clipper._consistent_pairs_listed(a, b, A, 0.05, 0.1, mindist)
        f = sp.csr_matrix((fast[2], (fast[0], fast[1])), shape=(625, 625)).toarray()
        s = sp.csr_matrix((slow[2], (slow[0], slow[1])), shape=(625, 625)).toarray()
        assert np.abs(f - s).max() < 1e-12 and (f > 0).sum() > 100


def test_min_pair_distance_forbids_close_points_in_one_map():
    # two map-A points 0.05 m apart, both matched: gamma = 0.1 keeps them from being chosen together
    a = np.array([[0, 0, 0], [0.05, 0, 0], [3, 0, 0], [0, 4, 0]], float)
    A = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
    M0, _ = clipper.euclidean_affinity(a, a, A, 0.05, 0.1, 0.0)
    M1, _ = clipper.euclidean_affinity(a, a, A, 0.05, 0.1, 0.1)
    assert M0[0, 1] > 0.99 and M1[0, 1] == 0.0 and M1[0, 2] > 0.99


def test_subset_of_associations_and_empty_inputs():
    rng = np.random.default_rng(1)
    a, b = _random_problem(rng, 15, 8)
    A = np.array([[i, i] for i in range(15)] + [[0, 3], [4, 9]])
    M, C = clipper.euclidean_affinity(a, b, A, 0.05, 0.1)
    res = clipper.solve(M, C, u0=np.ones(len(A)))
    assert set(res.selected.tolist()) == set(range(8))
    M, C = clipper.euclidean_affinity(a, b, np.zeros((0, 2), int), 0.05, 0.1)
    assert clipper.solve(M, C).selected.size == 0
    with pytest.raises(ValueError, match="do not exist"):
        clipper.euclidean_affinity(a, b, np.array([[0, 99]]), 0.05, 0.1)
    with pytest.raises(ValueError, match="rounding"):
        clipper.solve(M, C, rounding="best")


def test_compiled_loop_gives_the_numpy_loops_iterates():
    pytest.importorskip("numba")
    rng = np.random.default_rng(5)
    for n, inl in ((8, 4), (25, 10), (40, 6), (50, 30)):
        a, b = _random_problem(rng, n, inl, side=3.0)
        g = clipper.consistency_graph(a, b, clipper.all_to_all(n, n), 0.05, 0.1, 0.2)
        for u0 in (np.ones(g.size), rng.uniform(0, 1, g.size)):
            fast = clipper.solve_graph(g, u0=u0)
            slow = clipper.solve_graph(g, u0=u0, backend="numpy")
            assert np.array_equal(fast.u, slow.u) and fast.selected.tolist() == slow.selected.tolist()
            assert fast.iterations == slow.iterations and fast.score == slow.score and fast.d == slow.d
    with pytest.raises(ValueError):
        clipper.solve_graph(g, backend="fortran")


def test_compiled_sum_is_numpys_pairwise_sum():
    pytest.importorskip("numba")
    from vista_core.matching.clipper_jit import _pairwise_sum
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 8, 9, 127, 128, 129, 200, 1000, 2500, 10007):
        a = rng.uniform(0, 1, n) * 10.0 ** rng.uniform(-8, 8, n)
        assert _pairwise_sum(a, 0, n) == a.sum(), n


def test_a_cold_kernel_cache_is_announced_once(tmp_path):
    # a fresh numba cache (as after an install): importing the kernels says they compile; once one
    # kernel's compiled code is on disk the next import is silent
    import os
    import subprocess
    import sys
    from vista_core.matching.clipper_jit import COLD_CACHE_NOTICE
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    code = ("import numpy as np; from vista_core.matching import clipper_jit as J; "
            "print(J._block_sum(np.ones(3), 0, 3))")

    def run():
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)

    first, second = run(), run()
    assert first.stdout.strip() == second.stdout.strip() == "3.0"
    assert COLD_CACHE_NOTICE in first.stderr.splitlines()
    assert COLD_CACHE_NOTICE not in second.stderr
