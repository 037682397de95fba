"""CLIPPER's parts that both the compiled path (``engine``, ``clipper_jit``) and the NumPy reference
(``clipper_reference``) use: the reference implementation's solver settings, the affinity floor,
and the ``dsd`` rounding (the densest subgraph of the selected support, Goldberg's method).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

AFFINITY_EPS = 1e-4  # scores at or below this are dropped (reference: affinityeps)


@dataclass(frozen=True)
class SolverSettings:
    """The reference solver's defaults."""

    tol_u: float = 1e-8
    tol_F: float = 1e-9
    max_inner_iterations: int = 200
    max_outer_iterations: int = 1000
    beta: float = 0.25
    max_line_search_iterations: int = 99
    eps: float = 1e-9
    rescale_u0: bool = True


# ----------------------------------------------------------------------------- densest subgraph

def _max_flow_cut(cap: np.ndarray, src: int, dst: int) -> np.ndarray:
    """Source side of the minimum cut (reachable from src in the residual graph); Dinic's algorithm."""
    n = len(cap)
    flow = np.zeros_like(cap)
    while True:
        # BFS levels on the residual graph
        level = np.full(n, -1)
        level[src] = 0
        frontier = np.array([src])
        while len(frontier):
            res = cap[frontier] - flow[frontier] > 0
            nxt = np.unique(np.nonzero(res)[1])
            nxt = nxt[level[nxt] < 0]
            level[nxt] = level[frontier[0]] + 1
            frontier = nxt
        if level[dst] < 0:
            return level >= 0
        # blocking flow by depth-first search along level edges
        ptr = np.zeros(n, dtype=np.int64)
        while True:
            path = [src]
            pushed = False
            while path:
                v = path[-1]
                if v == dst:
                    edges = list(zip(path[:-1], path[1:]))
                    df = min(cap[a, b] - flow[a, b] for a, b in edges)
                    for a, b in edges:
                        flow[a, b] += df
                        flow[b, a] -= df
                    pushed = True
                    break
                advanced = False
                while ptr[v] < n:
                    w = ptr[v]
                    if level[w] == level[v] + 1 and cap[v, w] - flow[v, w] > 0:
                        path.append(w)
                        advanced = True
                        break
                    ptr[v] += 1
                if not advanced:
                    path.pop()
                    if path:
                        ptr[path[-1]] += 1
            if not pushed:
                break


def densest_subgraph(upper: sp.csr_matrix, subset: np.ndarray) -> np.ndarray:
    """Densest edge-weighted subgraph of (upper + upper^T) within ``subset`` (Goldberg's binary search on density).

    Vertices outside the subset only connect to the source and sink, so they never join
    the cut; the search runs on the subset alone but keeps the reference's stopping rule,
    which counts every vertex.
    """
    n_all = upper.shape[0]
    s = np.sort(np.asarray(subset, dtype=np.int64))
    k = len(s)
    if k == 0:
        return s
    w = sp.csr_matrix(upper)[s][:, s].toarray()
    w = w + w.T
    np.fill_diagonal(w, 0.0)
    m = k * k - k
    degree = w.sum(1)
    lower, upper = 0.0, float(m // 2)
    best = None
    while n_all * (n_all - 1) * (upper - lower) >= 1:
        g = (upper + lower) / 2
        cap = np.zeros((k + 2, k + 2))
        cap[1:k + 1, 1:k + 1] = w
        cap[0, 1:k + 1] = m // 2
        cap[1:k + 1, k + 1] = m // 2 + 2 * g - degree
        cut = _max_flow_cut(cap, 0, k + 1)
        if cut.sum() == 1:
            upper = g
        else:
            lower = g
            best = cut.copy()
    if best is None:
        return np.zeros(0, np.int64)
    return s[np.flatnonzero(best[1:k + 1])]
