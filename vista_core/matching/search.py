"""All-to-all submap correspondence search (paper §III-B).

For every pair of submaps (one from each map): CLIPPER on all-to-all associations of their
landmarks, Arun's method on the selected set for T_AB (B's frame into A's), pruned when its
roll or pitch exceeds θ_RP. The pair is a hypothesis when |S| > S_max; the search keeps
every pair so that the evaluation can sweep S_max.

There is one search. Its variants differ in two hooks: how the submaps were built (the
caller passes them: geometric windows, or the SOS-Match style id-order runs) and an
optional object-size term on the associations (``ClipperParams.size_weighting`` and
``min_size_ratio``, with per-landmark sizes passed as ``sizes``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from vista_core.errors import VistaError
from vista_core.data.geometry import roll_pitch_yaw
from vista_core.matching import clipper
from vista_core.matching import submaps as submaps_mod
from vista_core.matching.engine import PairEngine, PairInputs, size_similarity
from vista_core.matching.pairs import FILTERED, MIN_TRANSFORM_SIZE, PairResult, PairSet, is_pruned, time_stats
from vista_core.matching.prefilter import candidate_mask
from vista_core.matching.registration import transform_of
from vista_core.runtime.parallel import worker_count
from vista_core.params import VistaParams


class SearchError(VistaError):
    """The search cannot run on these inputs; the message says why."""


# ----------------------------------------------------------------------------- the size term

def _size_weighted(graph: clipper.ConsistencyGraph, w: np.ndarray) -> clipper.ConsistencyGraph:
    """Each pairwise score s_pq times sqrt(w_p w_q): the off-diagonal of D^1/2 S D^1/2, D = diag(w)."""
    import scipy.sparse as sp
    up = graph.upper
    if not up.nnz:
        return graph
    rows = np.repeat(np.arange(up.shape[0]), np.diff(up.indptr))
    data = up.data * np.sqrt(w[rows] * w[up.indices])
    return clipper.ConsistencyGraph(sp.csr_matrix((data, up.indices.copy(), up.indptr.copy()), shape=up.shape))


# ----------------------------------------------------------------------------- one pair

def match_submaps(points_a: np.ndarray, points_b: np.ndarray, params: VistaParams,
                  sizes_a: np.ndarray | None = None, sizes_b: np.ndarray | None = None) -> PairResult:
    """CLIPPER + Arun on one pair of submaps (points in their own maps' frames).

    ``sizes_a`` / ``sizes_b`` (one per point, NaN when unknown) feed the object-size term
    when ``params.clipper`` turns it on.
    """
    t0 = time.perf_counter()
    c = params.clipper
    assoc = clipper.all_to_all(len(points_a), len(points_b))
    w = None
    if sizes_a is not None and sizes_b is not None and (c.size_weighting != "none" or c.min_size_ratio > 0):
        w = size_similarity(sizes_a[assoc[:, 0]], sizes_b[assoc[:, 1]])
        keep = w >= c.min_size_ratio
        assoc, w = assoc[keep], w[keep]
    graph = clipper.consistency_graph(points_a, points_b, assoc, c.sigma, c.epsilon, c.min_pair_distance)
    if w is not None and c.size_weighting == "geometric":
        graph = _size_weighted(graph, w)
    res = clipper.solve_graph(graph, u0=np.ones(graph.size), rounding=c.rounding)
    sel = assoc[res.selected] if len(assoc) else np.zeros((0, 2), np.int64)
    T, rpy, pruned = transform_of(points_a, points_b, sel, params.search.max_roll_pitch)
    return PairResult(len(sel), float(res.score), T, rpy, pruned, time.perf_counter() - t0, sel)


# ----------------------------------------------------------------------------- all pairs

@dataclass(frozen=True)
class SearchResult:
    pairs: PairSet
    submaps_a: submaps_mod.Submaps
    submaps_b: submaps_mod.Submaps
    info: dict


def all_pairs(n_a: int, n_b: int) -> np.ndarray:
    """Every (i, j) submap pair, A-major: (n_a * n_b, 2)."""
    ii, jj = np.meshgrid(np.arange(n_a), np.arange(n_b), indexing="ij")
    return np.stack([ii.ravel(), jj.ravel()], 1).astype(np.int64)


def pair_inputs(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps,
                params: VistaParams, sizes: tuple[np.ndarray, np.ndarray] | None = None) -> PairInputs:
    """What every pair of a search reads."""
    return PairInputs(np.ascontiguousarray(points_a, float), np.ascontiguousarray(points_b, float),
                      sub_a.members, sub_b.members, params, *(sizes if sizes is not None else (None, None)))


class PairExecutor(Protocol):
    """Where a search's pairs run (``vista_core.runtime.cluster``: threads here, or a Dask cluster)."""

    def match_pairs(self, inputs: PairInputs, pairs: np.ndarray, run: np.ndarray,
                    on_pairs: Callable[[int], None] | None = None) -> tuple[PairSet, dict]:
        """``run_pairs``' answer for these pairs, and what to add to the search's info (``workers``, ...)."""
        ...


def run_pairs(inputs: PairInputs, pairs: np.ndarray, run: np.ndarray, threads: int,
              on_pairs: Callable[[int], None] | None = None) -> PairSet:
    """Pairs ``pairs[run]`` matched on ``threads`` threads of this process, the others FILTERED, in pair order.

    ``on_pairs(1)`` as each pair finishes (from any thread).
    """
    eng = PairEngine(inputs, threads=threads)
    tick = (lambda _k, _r: on_pairs(1)) if on_pairs is not None else None
    matched = eng.match_batch(pairs[run], on_result=tick)
    results = [FILTERED] * len(pairs)
    for k, r in zip(np.flatnonzero(run), matched):
        results[k] = r
    return PairSet.from_results(pairs[:, 0], pairs[:, 1], results, inputs.members_a, inputs.members_b)


def search(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps,
           params: VistaParams, workers: int = 0, progress: bool | str = False, pairs: np.ndarray | None = None,
           sizes: tuple[np.ndarray, np.ndarray] | None = None, cluster: PairExecutor | None = None) -> SearchResult:
    """Match every submap of A with every submap of B (or only ``pairs``, (P, 2) submap indices).

    The pairs run on the compiled path (``engine``), ``workers`` threads (0: every core), or
    on ``cluster`` when given (``vista_core.runtime.cluster.open_cluster``; ``workers`` then does not apply).
    ``sizes``: per-landmark object sizes of A and B for the size term (see module docstring).
    """
    if len(sub_a) == 0 or len(sub_b) == 0:
        which = "A" if len(sub_a) == 0 else "B"
        raise SearchError(f"map {which} has no submap with at least {params.submaps.min_landmarks} landmarks "
                          f"(w = {params.submaps.window_size} m): nothing to match")
    pairs = all_pairs(len(sub_a), len(sub_b)) if pairs is None else np.asarray(pairs, np.int64).reshape(-1, 2)
    check_search_size(len(pairs), params)
    t0 = time.perf_counter()
    run = np.ones(len(pairs), bool)
    if params.search.prefilter_top_k > 0:
        mask = candidate_mask(points_a, points_b, sub_a, sub_b, params.search.prefilter_top_k)
        run = mask[pairs[:, 0], pairs[:, 1]]
    inputs = pair_inputs(points_a, points_b, sub_a, sub_b, params, sizes)
    bar = None
    if progress:
        from vista_core.runtime.progress import bar as make_bar
        bar = make_bar(int(run.sum()), progress if isinstance(progress, str) else "matching submap pairs", "pair")
    lock = threading.Lock()

    def tick(n: int) -> None:
        with lock:
            bar.update(n)

    try:
        if cluster is None:
            workers = worker_count(workers or params.search.workers)
            found, extra = run_pairs(inputs, pairs, run, workers, tick if bar is not None else None), {}
        else:
            found, extra = cluster.match_pairs(inputs, pairs, run, tick if bar is not None else None)
            workers = extra.pop("workers")
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    info = {"n_pairs": len(found), "submaps_a": len(sub_a), "submaps_b": len(sub_b), "wall_s": round(wall, 3),
            "workers": workers, "time_per_pair_ms": time_stats(found.seconds),
            "pairs_bounded": int(found.bounded.sum()), "pairs_filtered": int(found.filtered.sum()),
            "hypotheses_at_default_s_max": int(found.hypotheses(params.search.min_correspondences).sum()), **extra}
    return SearchResult(found, sub_a, sub_b, info)


def check_search_size(n_pairs: int, params: VistaParams) -> None:
    """Refuse a search of more submap pairs than ``search.max_pairs`` before any work starts."""
    if n_pairs > params.search.max_pairs:
        raise SearchError(f"{n_pairs:,} submap pairs to match, more than search.max_pairs = {params.search.max_pairs:,}: "
                          f"raise α (submaps.window_step) or w, or raise the limit")
