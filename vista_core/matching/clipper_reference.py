"""CLIPPER in NumPy/SciPy (Lusk et al.): the REFERENCE path, for tests and benchmarks only.

The product runs the compiled path (``engine.match_points`` with ``clipper_jit``); this module
is what it is compared against, bit for bit. ``euclidean_affinity`` builds the weighted
consistency graph M and its constraint matrix C for candidate associations between two point
sets; ``solve`` runs CLIPPER's projected gradient ascent with homotopy on d and rounds the
result; ``match_submaps`` is one submap pair end to end (affinity, the object-size term of
``engine.size_term``, solve, Arun). They follow the reference C++ implementation
(mit-acl/clipper v0.2.4) step for step, so the same inputs select the same associations; the
affinity is built from sorted pairwise distances, touching only pairs that can be consistent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from vista_core.matching.clipper import AFFINITY_EPS, SolverSettings, densest_subgraph
from vista_core.matching.engine import size_term, uses_size_term
from vista_core.matching.pairs import PairResult
from vista_core.matching.registration import transform_of
from vista_core.params import VistaParams


@dataclass(frozen=True)
class ClipperResult:
    selected: np.ndarray   # indices into the associations, int64
    u: np.ndarray          # final characteristic vector
    score: float           # objective F = u^T M_d u
    iterations: int        # outer iterations (reference: ifinal)
    d: float               # final homotopy penalty


# ----------------------------------------------------------------------------- affinity

def _pair_distances(points: np.ndarray) -> np.ndarray:
    diff = points[:, None, :] - points[None, :, :]
    return np.sqrt((diff * diff).sum(-1))


def _consistent_pairs_all(p1, p2, assoc_index, sigma, epsilon, mindist):
    """Consistent association pairs found through sorted distances (no m x m work).

    ``assoc_index`` maps (i, j) to the association's row, -1 where there is none; None
    means the associations are all-to-all in row-major order.
    """
    n1, n2 = len(p1), len(p2)
    d1, d2 = _pair_distances(p1), _pair_distances(p2)
    i, k = np.triu_indices(n1, 1)
    l1 = d1[i, k]
    j, l = np.nonzero(~np.eye(n2, dtype=bool))
    l2 = d2[j, l]
    if mindist > 0:
        keep = l1 >= mindist
        i, k, l1 = i[keep], k[keep], l1[keep]
        keep = l2 >= mindist
        j, l, l2 = j[keep], l[keep], l2[keep]
    order = np.argsort(l2, kind="stable")
    j, l, l2 = j[order], l[order], l2[order]
    # a slightly wide window, then the exact test below
    slack = epsilon * (1 + 1e-9) + 1e-12
    lo = np.searchsorted(l2, l1 - slack, "left")
    hi = np.searchsorted(l2, l1 + slack, "right")
    counts = hi - lo
    total = int(counts.sum())
    if total == 0:
        return (np.zeros(0, np.int64),) * 2 + (np.zeros(0),)
    rows = np.repeat(np.arange(len(l1)), counts)
    cols = np.arange(total) + np.repeat(lo - (np.cumsum(counts) - counts), counts)
    c = np.abs(l1[rows] - l2[cols])
    s = np.exp(-0.5 * c * c / (sigma * sigma))
    ok = (c < epsilon) & (s > AFFINITY_EPS)
    if not ok.all():
        rows, cols, s = rows[ok], cols[ok], s[ok]
    if assoc_index is None:
        return i[rows] * n2 + j[cols], k[rows] * n2 + l[cols], s  # i < k, so p < q
    p = assoc_index[i[rows], j[cols]]
    q = assoc_index[k[rows], l[cols]]
    ok = (p >= 0) & (q >= 0)
    p, q, s = p[ok], q[ok], s[ok]
    return np.minimum(p, q), np.maximum(p, q), s


def _consistent_pairs_listed(p1, p2, a, sigma, epsilon, mindist, chunk=2_000_000):
    """Consistent pairs among few associations: every pair, in vectorised chunks."""
    m = len(a)
    ii, jj = np.triu_indices(m, 1)
    out_i, out_j, out_s = [], [], []
    for s0 in range(0, len(ii), chunk):
        p, q = ii[s0:s0 + chunk], jj[s0:s0 + chunk]
        ap, aq, bp, bq = a[p, 0], a[q, 0], a[p, 1], a[q, 1]
        distinct = (ap != aq) & (bp != bq)
        p, q, ap, aq, bp, bq = p[distinct], q[distinct], ap[distinct], aq[distinct], bp[distinct], bq[distinct]
        l1 = np.sqrt(((p1[ap] - p1[aq]) ** 2).sum(-1))
        l2 = np.sqrt(((p2[bp] - p2[bq]) ** 2).sum(-1))
        c = np.abs(l1 - l2)
        s = np.where(c < epsilon, np.exp(-0.5 * c * c / (sigma * sigma)), 0.0)
        if mindist > 0:
            s[(l1 < mindist) | (l2 < mindist)] = 0.0
        ok = s > AFFINITY_EPS
        out_i.append(p[ok]), out_j.append(q[ok]), out_s.append(s[ok])
    return np.concatenate(out_i), np.concatenate(out_j), np.concatenate(out_s)


def all_to_all(n1: int, n2: int) -> np.ndarray:
    """Every (i, j) pair, row k = i * n2 + j, as the reference orders them."""
    i, j = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    return np.stack([i.ravel(), j.ravel()], 1).astype(np.int64)


@dataclass(frozen=True)
class ConsistencyGraph:
    """The strict upper triangle of the affinity (scores of consistent pairs); C is its pattern."""

    upper: sp.csr_matrix

    @property
    def size(self) -> int:
        return self.upper.shape[0]


def _upper_csr(p: np.ndarray, q: np.ndarray, s: np.ndarray, m: int) -> sp.csr_matrix:
    """CSR of the strict upper triangle from (row, col, value) triplets without duplicates."""
    out = sp.coo_matrix((s.astype(float), (p.astype(np.int32), q.astype(np.int32))), shape=(m, m)).tocsr()
    return out


def consistency_graph(points_a: np.ndarray, points_b: np.ndarray, associations: np.ndarray,
                      sigma: float, epsilon: float, mindist: float = 0.0) -> ConsistencyGraph:
    """The consistency graph of ``associations`` between two point sets; see ``euclidean_affinity``."""
    p1 = np.asarray(points_a, dtype=float).reshape(-1, 3)
    p2 = np.asarray(points_b, dtype=float).reshape(-1, 3)
    a = np.asarray(associations, dtype=np.int64).reshape(-1, 2)
    m = len(a)
    if m and (a.min() < 0 or a[:, 0].max() >= len(p1) or a[:, 1].max() >= len(p2)):
        raise ValueError("associations index points that do not exist")
    if not (sigma > 0 and epsilon > 0):
        raise ValueError("sigma and epsilon must be positive")
    if m == 0:
        return ConsistencyGraph(sp.csr_matrix((0, 0)))
    if len(np.unique(a[:, 0] * len(p2) + a[:, 1])) != m:
        raise ValueError("associations contain duplicates")
    if m == len(p1) * len(p2) and np.array_equal(a, all_to_all(len(p1), len(p2))):
        i, j, s = _consistent_pairs_all(p1, p2, None, sigma, epsilon, mindist)
    elif m >= 0.05 * len(p1) * len(p2) or m > 3000:
        assoc_index = np.full((len(p1), len(p2)), -1, np.int64)
        assoc_index[a[:, 0], a[:, 1]] = np.arange(m)
        i, j, s = _consistent_pairs_all(p1, p2, assoc_index, sigma, epsilon, mindist)
    else:
        i, j, s = _consistent_pairs_listed(p1, p2, a, sigma, epsilon, mindist)
    return ConsistencyGraph(_upper_csr(i, j, s, m))


def euclidean_affinity(points_a: np.ndarray, points_b: np.ndarray, associations: np.ndarray,
                       sigma: float, epsilon: float, mindist: float = 0.0) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Affinity M (m x m, symmetric, unit diagonal) and constraint C (its pattern) of associations.

    Two associations (a_p, b_p), (a_q, b_q) score s(x) = exp(-x² / 2σ²) for x = | |a_p - a_q| -
    |b_p - b_q| | < ε, and 0 when they share a point, when x >= ε, or when either pair of
    points lies closer than ``mindist`` (the paper's γ) in its own map.
    """
    upper = consistency_graph(points_a, points_b, associations, sigma, epsilon, mindist).upper
    m = upper.shape[0]
    M = (upper + upper.T + sp.identity(m, format="csr")).tocsr()
    M.sort_indices()
    C = M.copy()
    C.data[:] = 1.0
    return M, C


# ----------------------------------------------------------------------------- solver

def _strict_upper(x) -> sp.csr_matrix:
    u = sp.triu(sp.csr_matrix(x, dtype=float), k=1, format="csr")
    u.eliminate_zeros()
    return u


def _k_largest(u: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest entries, ordered by decreasing (value, index) as the reference's heap."""
    k = max(0, min(int(k), len(u)))
    if k == 0:
        return np.zeros(0, np.int64)
    idx = np.arange(len(u))
    first = np.lexsort((idx, -u))[:k]  # ties: the earlier index is kept
    return first[np.lexsort((-first, -u[first]))].astype(np.int64)


def solve(M, C, u0: np.ndarray | None = None, rounding: str = "dsd_heu",
          settings: SolverSettings = SolverSettings(), seed: int = 0, backend: str = "auto") -> ClipperResult:
    """Densest consistent set of the graph (M, C): CLIPPER's projected gradient ascent.

    M and C are symmetric (dense or scipy.sparse); their diagonals are taken as 1. ``u0``
    defaults to a uniform random vector drawn with ``seed``. ``rounding``: ``dsd_heu`` keeps
    the round(F) largest entries of u, ``nonzero`` every positive entry, ``dsd`` the densest
    subgraph among the positive entries. ``backend``: ``auto`` runs the loop compiled with
    numba when C is M's pattern and numba is installed, ``numpy`` always the numpy loop.
    """
    mu, cu = _strict_upper(M), _strict_upper(C)
    if mu.shape != cu.shape or mu.shape[0] != mu.shape[1]:
        raise ValueError("M and C must be square and of the same size")
    same = mu.nnz == cu.nnz and np.array_equal(mu.indptr, cu.indptr) and np.array_equal(mu.indices, cu.indices)
    unit = same and bool(np.all(cu.data == 1.0))
    return _solve_upper(mu, None if unit else cu, u0, rounding, settings, seed, backend)


def solve_graph(graph: ConsistencyGraph, u0: np.ndarray | None = None, rounding: str = "dsd_heu",
                settings: SolverSettings = SolverSettings(), seed: int = 0, backend: str = "auto") -> ClipperResult:
    """``solve`` on a consistency graph (C = the pattern of M), without building full matrices."""
    return _solve_upper(graph.upper, None, u0, rounding, settings, seed, backend)


def _symmetric_csc(upper: sp.csr_matrix) -> sp.csc_matrix:
    """U + U^T as CSC for a strict upper triangle U (CSR), column by column without sorting.

    Column j of U + U^T is column j of U followed by row j of U; both come as contiguous
    runs (U's CSC form, and U's CSR arrays themselves), so they are interleaved in place.
    """
    m = upper.shape[0]
    a = upper.tocsc()  # column j of U
    na, nb = np.diff(a.indptr), np.diff(upper.indptr)
    indptr = np.zeros(m + 1, np.int64)
    np.cumsum(na + nb, out=indptr[1:])
    pos_a = np.arange(a.nnz) + np.repeat(indptr[:-1] - a.indptr[:-1], na)
    pos_b = np.arange(upper.nnz) + np.repeat(indptr[:-1] + na - upper.indptr[:-1], nb)
    indices = np.empty(a.nnz + upper.nnz, np.int32)
    data = np.empty(a.nnz + upper.nnz)
    indices[pos_a], data[pos_a] = a.indices, a.data
    indices[pos_b], data[pos_b] = upper.indices, upper.data
    out = sp.csc_matrix((data, indices, indptr), shape=(m, m))
    out.has_sorted_indices = False
    return out


class _SymmetricOperator:
    """x -> A x for a symmetric CSC matrix A.

    A product only reads the columns where x is nonzero (the others add exact zeros), and
    the column slice is kept while the support of x stays the same, which it does for most
    of CLIPPER's iterations.
    """

    def __init__(self, structure: sp.csc_matrix, data: np.ndarray):
        self.full = sp.csc_matrix((data, structure.indices, structure.indptr), shape=structure.shape)
        self._key: bytes | None = None
        self._slice = None
        self._cols = None

    @property
    def data(self) -> np.ndarray:
        return self.full.data

    def invalidate(self) -> None:
        self._key = None

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        support = x != 0
        key = np.packbits(support).tobytes()
        if key != self._key:
            self._cols = np.flatnonzero(support)
            # slicing pays off on large graphs only; small ones are cheaper to multiply whole
            small = len(self._cols) < 0.7 * len(x) and self.full.nnz > 200_000
            self._slice = self.full[:, self._cols] if small else None
            self._key = key
        if self._slice is None:
            return self.full @ x
        return self._slice @ x[self._cols]


def _solve_upper(mu: sp.csr_matrix, cu: sp.csr_matrix | None, u0, rounding: str,
                 st: SolverSettings, seed: int, backend: str = "auto") -> ClipperResult:
    if rounding not in ("dsd_heu", "nonzero", "dsd"):
        raise ValueError(f"unknown rounding {rounding!r} (use dsd_heu, nonzero or dsd)")
    if backend not in ("auto", "numpy"):
        raise ValueError(f"unknown backend {backend!r} (use auto or numpy)")
    n = mu.shape[0]
    if n == 0:
        return ClipperResult(np.zeros(0, np.int64), np.zeros(0), 0.0, 0, 0.0)
    if u0 is None:
        u0 = np.random.default_rng(seed).uniform(0.0, 1.0, n)
    u0 = np.asarray(u0, dtype=float)
    if u0.shape != (n,):
        raise ValueError(f"u0 must have {n} entries")
    eps = st.eps
    sym = _symmetric_csc(mu)
    if cu is None and backend != "numpy" and _jit() is not None:
        u, F, i, d = _jit().solve_unit(sym.indptr.astype(np.int64), sym.indices.astype(np.int32), sym.data, u0, eps,
                                       st.tol_u, st.tol_F, st.max_inner_iterations, st.max_outer_iterations,
                                       st.beta, st.max_line_search_iterations, st.rescale_u0)
        return _rounded(mu, u, float(F), int(i), float(d), rounding)
    Mop = _SymmetricOperator(sym, sym.data)
    if cu is None:  # C is M's pattern: one structure for M, C and K = M_off + d C_off
        Cop = _SymmetricOperator(sym, np.ones_like(sym.data))
        Kop = _SymmetricOperator(sym, sym.data.copy())
    else:
        csym = _symmetric_csc(cu)
        Cop = _SymmetricOperator(csym, csym.data)
        Kop = None

    def set_penalty(d: float):
        nonlocal Kop
        if cu is None:
            np.add(sym.data, d, out=Kop.data)
            Kop.invalidate()
        else:
            k = _symmetric_csc(sp.csr_matrix(mu + d * cu))
            Kop = _SymmetricOperator(k, k.data)

    u = Mop @ u0 + u0 if st.rescale_u0 else u0.copy()
    u = u / np.linalg.norm(u)

    def penalty_ratios(u: np.ndarray):
        cbu = u.sum() - Cop @ u - u
        idx = (cbu > eps) & (u > eps)
        if not idx.any():
            return None
        mu_ = Mop @ u + u
        return mu_[idx] / cbu[idx]

    ratios = penalty_ratios(u)
    d = float(ratios.mean()) if ratios is not None else 0.0
    set_penalty(d)

    def grad(u: np.ndarray) -> np.ndarray:
        return (1 + d) * u - d * u.sum() + Kop @ u

    F = 0.0
    i = 0
    for i in range(st.max_outer_iterations):
        g = grad(u)
        F = float(u @ g)
        for _ in range(st.max_inner_iterations):
            alpha = 1.0
            for _ in range(st.max_line_search_iterations):
                unew = np.maximum(u + alpha * g, 0.0)
                norm = np.linalg.norm(unew)
                if norm > 0:  # as Eigen's normalize(): a zero vector is left as it is
                    unew /= norm
                gnew = grad(unew)
                Fnew = float(unew @ gnew)
                deltaF = Fnew - F
                if deltaF < -eps:
                    alpha *= st.beta
                else:
                    break
            deltau = float(np.linalg.norm(unew - u))
            F, u, g = Fnew, unew, gnew
            if deltau < st.tol_u or abs(deltaF) < st.tol_F:
                break
        ratios = penalty_ratios(u)
        if ratios is None:
            break
        d += float(np.abs(ratios).mean())
        set_penalty(d)
    else:
        i = st.max_outer_iterations

    return _rounded(mu, u, F, i, d, rounding)


def _rounded(mu: sp.csr_matrix, u: np.ndarray, F: float, i: int, d: float, rounding: str) -> ClipperResult:
    if rounding == "nonzero":
        nodes = np.flatnonzero(u > 0.0)
    elif rounding == "dsd":
        nodes = densest_subgraph(mu, np.flatnonzero(u > 0.0))
    else:
        nodes = _k_largest(u, int(np.round(F)))
    return ClipperResult(nodes.astype(np.int64), u, F, i, d)


_JIT: list = []


def _jit():
    """The compiled solver loop (vista_core.matching.clipper_jit), or None when numba is unavailable."""
    if not _JIT:
        try:
            from vista_core.matching import clipper_jit  # lazy: numba, optional here
        except ImportError:  # numba missing: the numpy loop gives the same answers, slower
            clipper_jit = None
        _JIT.append(clipper_jit)
    return _JIT[0]


# ----------------------------------------------------------------------------- one submap pair

def match_submaps(points_a: np.ndarray, points_b: np.ndarray, params: VistaParams,
                  sizes_a: np.ndarray | None = None, sizes_b: np.ndarray | None = None) -> PairResult:
    """CLIPPER + Arun on one pair of submaps (points in their own maps' frames), in NumPy: the reference
    ``engine.match_points`` is checked against. ``sizes_a`` / ``sizes_b`` (one per point, NaN when unknown)
    feed the object-size term (``engine.size_term``) when ``params.clipper`` turns it on."""
    t0 = time.perf_counter()
    c = params.clipper
    points_a = np.asarray(points_a, float).reshape(-1, 3)
    points_b = np.asarray(points_b, float).reshape(-1, 3)
    assoc = all_to_all(len(points_a), len(points_b))
    graph = consistency_graph(points_a, points_b, assoc, c.sigma, c.epsilon, c.min_pair_distance)
    if uses_size_term(params, sizes_a, sizes_b):
        up = graph.upper.tocoo()
        kept, p, q, s = size_term(up.row, up.col, up.data, sizes_a, sizes_b, c)
        if kept is not None:
            assoc = assoc[kept]
        graph = ConsistencyGraph(_upper_csr(p, q, s, len(assoc)))
    res = solve_graph(graph, u0=np.ones(graph.size), rounding=c.rounding)
    sel = assoc[res.selected] if len(assoc) else np.zeros((0, 2), np.int64)
    T, rpy, pruned = transform_of(points_a, points_b, sel, params.search.max_roll_pitch)
    return PairResult(len(sel), float(res.score), T, rpy, pruned, time.perf_counter() - t0, sel)
