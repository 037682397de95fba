"""The search's per-pair path, compiled: affinity, solve and rounding on plain arrays, pairs on threads.

For each submap pair the consistency graph of all-to-all associations is built straight from
the two point sets (``clipper_jit.candidates``: sorted distances, no m x m work), CLIPPER's
gradient ascent runs on it (``clipper_jit.solve_pair``), and Arun's method gives T_AB. No
scipy.sparse object is built. This is the product's one implementation of the per-pair maths
(the object-size term is ``size_term``, the node compaction ``compact``); the answers are the
NumPy reference's (``clipper_reference.match_submaps``, for tests and benchmarks) to the last bit: the same pairs and scores (the scores' exp is numpy's own, so it is taken
between the two compiled steps), the same iterates, the same rounding. A batch of pairs
runs on threads that release the GIL, so the cores share one process and its arrays.

With ``association.top_k`` > 0 the associations are descriptor-proposed (``descriptors``: each
landmark's top k in the other submap) and the graph is the all-to-all graph restricted to them
(``clipper_jit.candidates_among``: the same pairs and scores, the nodes in all-to-all order, only
the edges listed in another order, which no product of the solve depends on; the k-core pruning's
greedy clique may break ties differently). CLIPPER's affinity and solve are unchanged. top_k = 0
is the all-to-all path above, untouched.

``PairEngine.cancel()`` stops a running batch at once, from any thread, even inside a
long solve. A pair whose consistency graph would exceed ``search.max_pair_edges`` is
refused (``PairTooLarge``) before anything is allocated for it.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from vista_core.errors import VistaError
from vista_core.matching import clipper
from vista_core.matching import descriptors as landmark_descriptors
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairResult
from vista_core.matching.registration import transform_of
from vista_core.params import ClipperParams, VistaParams

ROUNDING_CODES = {"dsd_heu": 0, "nonzero": 1, "dsd": 1}  # dsd refines the nonzero support in Python


class Cancelled(Exception):
    """The batch was cancelled (``PairEngine.cancel``)."""


class PairTooLarge(VistaError):
    """A submap pair's consistency graph would be too large to build; the message says how large."""


_KERNELS: list = []


def kernels():
    """The compiled kernels (imported on first use: numba's import and first compile take seconds)."""
    if not _KERNELS:
        from vista_core.matching import clipper_jit  # lazy: numba's import and first compile take seconds
        _KERNELS.append(clipper_jit)
    return _KERNELS[0]


@dataclass(frozen=True)
class PairInputs:
    """Everything the pairs of one search read, sent once: points, submap members, optional object sizes."""

    points_a: np.ndarray
    points_b: np.ndarray
    members_a: tuple[np.ndarray, ...]
    members_b: tuple[np.ndarray, ...]
    params: VistaParams
    sizes_a: np.ndarray | None = None
    sizes_b: np.ndarray | None = None
    descriptors_a: np.ndarray | None = None  # (N_a, D) per-landmark descriptors when associations are proposed
    descriptors_b: np.ndarray | None = None


@dataclass
class EngineStats:
    """Where a batch's time went (seconds summed over pairs) and how much the solver worked."""

    pairs: int = 0
    bounded: int = 0
    affinity_s: float = 0.0      # candidates (compiled) + scores (numpy exp) + size term
    solve_s: float = 0.0         # graph assembly, bound, gradient ascent, rounding (compiled)
    transform_s: float = 0.0     # Arun + roll/pitch/yaw + θ_RP
    gradients: int = 0
    entries_visited: int = 0
    edges: int = 0
    associations: int = 0        # CLIPPER's nodes (after the proposals and the size term)

    def add(self, other: "EngineStats") -> None:
        for k, v in vars(other).items():
            setattr(self, k, getattr(self, k) + v)


class PairEngine:
    """Matches submap pairs of one ``PairInputs`` with the compiled path, on ``threads`` threads."""

    def __init__(self, inputs: PairInputs, threads: int = 1, skip_bounded: bool = True):
        self.inputs = inputs
        self.threads = max(1, int(threads))
        self.skip_bounded = skip_bounded
        self._cancel = np.zeros(1, np.int64)
        self.stats = EngineStats()
        self._lock = threading.Lock()
        self._size_term = uses_size_term(inputs.params, inputs.sizes_a, inputs.sizes_b)

    def cancel(self) -> None:
        """Stop every running and pending pair of this engine (they raise Cancelled)."""
        self._cancel[0] = 1

    @property
    def cancelled(self) -> bool:
        return bool(self._cancel[0])

    # ------------------------------------------------------------------ one pair
    def match(self, i: int, j: int, warm: PairResult | None = None) -> PairResult:
        """Submap i of A against submap j of B (``warm``: a start point, see ``match_points``)."""
        if self._cancel[0]:
            raise Cancelled()
        inp = self.inputs
        ma, mb = inp.members_a[i], inp.members_b[j]
        sa = inp.sizes_a[ma] if self._size_term else None
        sb = inp.sizes_b[mb] if self._size_term else None
        desc = None
        if inp.params.association.proposes and inp.descriptors_a is not None and inp.descriptors_b is not None:
            desc = (inp.descriptors_a[ma], inp.descriptors_b[mb],
                    None if inp.sizes_a is None else inp.sizes_a[ma], None if inp.sizes_b is None else inp.sizes_b[mb])
        result, stats = match_points(inp.points_a[ma], inp.points_b[mb], inp.params, sa, sb, self._cancel,
                                     self.skip_bounded, where=(i, j), warm=warm, descriptors=desc)
        with self._lock:
            self.stats.add(stats)
        return result

    # ------------------------------------------------------------------ a batch
    def match_batch(self, jobs: Sequence[tuple[int, int]],
                    on_result: Callable[[int, PairResult], None] | None = None,
                    warm: Sequence[PairResult | None] | None = None) -> list[PairResult]:
        """Every (i, j) of ``jobs``, in order; ``on_result(k, result)`` as each finishes (any thread).

        ``warm``: per job a start point for the solver (see ``match_points``), or None.
        """
        jobs = [(int(i), int(j)) for i, j in jobs]
        out: list[PairResult | None] = [None] * len(jobs)

        def run(k: int) -> None:
            r = self.match(*jobs[k], warm=None if warm is None else warm[k])
            out[k] = r
            if on_result is not None:
                on_result(k, r)

        if self.threads == 1 or len(jobs) < 2:
            for k in range(len(jobs)):
                run(k)
            return out  # type: ignore[return-value]
        counter = itertools.count()  # each thread takes the next job: the cores stay busy however pairs differ
        errors: list[BaseException] = []

        def worker() -> None:
            while not errors:
                k = next(counter)
                if k >= len(jobs):
                    return
                try:
                    run(k)
                except BaseException as exc:  # noqa: BLE001 - handed to the caller below
                    errors.append(exc)
                    self.cancel()  # the others stop at once instead of finishing their pairs

        threads = [threading.Thread(target=worker, name=f"vista-pairs-{t}", daemon=True)
                   for t in range(min(self.threads, len(jobs)))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            first = next((e for e in errors if not isinstance(e, Cancelled)), errors[0])
            raise first
        return out  # type: ignore[return-value]


def compact(p: np.ndarray, q: np.ndarray, s: np.ndarray, keep: np.ndarray
            ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """The consistency graph (edges p < q with scores s) on the nodes ``keep`` marks, renumbered 0..: the kept
    nodes' old indices (None when every node is kept, the edges then as they are) and the edges between them."""
    if keep.all():
        return None, p, q, s
    rank = np.cumsum(keep) - 1
    both = keep[p] & keep[q]
    return np.flatnonzero(keep), rank[p[both]].astype(np.int32), rank[q[both]].astype(np.int32), s[both]


def uses_size_term(params: VistaParams, sizes_a: np.ndarray | None, sizes_b: np.ndarray | None) -> bool:
    """Whether the object-size term applies: sizes given, and ``size_weighting`` or ``min_size_ratio`` set."""
    c = params.clipper
    return sizes_a is not None and sizes_b is not None and (c.size_weighting != "none" or c.min_size_ratio > 0)


def size_term(p: np.ndarray, q: np.ndarray, s: np.ndarray, sizes_a: np.ndarray, sizes_b: np.ndarray,
              c: ClipperParams, among: np.ndarray | None = None
              ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """The object-size term on the consistency graph of all-to-all associations (node i n_b + j pairs point i
    of A with point j of B; ``among``: of those associations only, node t being ``among[t]``): the nodes whose
    size ratio w = min / max is below ``min_size_ratio`` dropped (``compact``), then with
    ``size_weighting = geometric`` each score s_pq times sqrt(w_p w_q), the off-diagonal of D^1/2 S D^1/2,
    D = diag(w). Returns the kept nodes (None: all) and the edges."""
    if among is None:
        w = size_similarity(np.repeat(sizes_a, len(sizes_b)), np.tile(sizes_b, len(sizes_a)))
    else:
        w = size_similarity(sizes_a[among // len(sizes_b)], sizes_b[among % len(sizes_b)])
    nodes, p, q, s = compact(p, q, s, w >= c.min_size_ratio)
    if c.size_weighting == "geometric":
        w = w if nodes is None else w[nodes]
        s = s * np.sqrt(w[p] * w[q])
    return nodes, p, q, s


def size_similarity(size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """min / max of paired sizes, elementwise; 1 where either size is unknown (the geometry alone decides)."""
    a, b = np.asarray(size_a, float), np.asarray(size_b, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.minimum(a, b) / np.maximum(a, b)
    return np.where(np.isfinite(w), w, 1.0)


def proposed(points_a: np.ndarray, points_b: np.ndarray, params: VistaParams,
             descriptors: tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """A submap pair's proposed associations (all-to-all numbers i n_b + j, increasing: ``descriptors.proposals``
    on the two submaps' landmark descriptors and sizes; None: the descriptors of these points alone) and their
    descriptor distances."""
    prm = params.association
    if descriptors is None:
        descriptors = (landmark_descriptors.map_descriptors(points_a, prm),
                       landmark_descriptors.map_descriptors(points_b, prm), None, None)
    da, db, sa, sb = descriptors
    dist = landmark_descriptors.descriptor_distances(da, db, prm, sa, sb)
    nodes = landmark_descriptors.proposals(dist, prm)
    return nodes, dist.ravel()[nodes]


def _check(cancel: np.ndarray) -> None:
    if cancel[0]:
        raise Cancelled()


def match_points(points_a: np.ndarray, points_b: np.ndarray, params: VistaParams,
                 sizes_a: np.ndarray | None = None, sizes_b: np.ndarray | None = None,
                 cancel: np.ndarray | None = None, skip_bounded: bool = True,
                 where: tuple[int, int] | None = None, warm: PairResult | None = None,
                 descriptors: tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None] | None = None
                 ) -> tuple[PairResult, EngineStats]:
    """The compiled path on one pair of submaps (points in their own maps' frames): the NumPy reference's answer.

    The solver options of ``params.clipper`` (tolerance_scale, kcore_pruning) change the iterates;
    ``warm`` (the pair's result under other CLIPPER parameters) is the start point when
    ``clipper.warm_start`` is on. With ``association.top_k`` > 0 CLIPPER runs on the proposed associations
    (``descriptors.proposals``) instead of all-to-all; ``descriptors``: the two submaps' landmark
    descriptors and object sizes (None: the descriptors of these points alone).
    """
    k = kernels()
    t0 = time.perf_counter()
    c, st = params.clipper, clipper.SolverSettings()
    stats = EngineStats(pairs=1)
    cancel = np.zeros(1, np.int64) if cancel is None else cancel
    pa = np.ascontiguousarray(points_a, float).reshape(-1, 3)
    pb = np.ascontiguousarray(points_b, float).reshape(-1, 3)
    n1, n2 = len(pa), len(pb)
    limit = params.search.max_pair_edges
    among = None  # the proposed associations (all-to-all numbers), None: all-to-all
    if params.association.proposes:
        among, among_dist = proposed(pa, pb, params, descriptors)
        p, q, cdiff, total = k.candidates_among(pa, pb, among, c.epsilon, c.min_pair_distance, limit, cancel)
    else:
        p, q, cdiff, total = k.candidates(pa, pb, c.epsilon, c.min_pair_distance, limit, cancel)
    if total < 0:
        raise Cancelled()
    if total > limit:
        at = f"submap pair A{where[0]} × B{where[1]}" if where else "a submap pair"
        raise PairTooLarge(f"{at} ({n1} × {n2} landmarks) would hold {total:,} consistent association pairs, "
                           f"more than search.max_pair_edges = {limit:,} (about {24 * total / 1e9:.1f} GB): "
                           f"lower n_max (submaps.max_landmarks), ε (clipper.epsilon) or w")
    # the scores with numpy's exp, as the numpy path computes them (a huge graph's steps take a while: a
    # cancellation is looked at between them)
    s = np.exp(-0.5 * cdiff * cdiff / (c.sigma * c.sigma))
    _check(cancel)
    ok = (cdiff < c.epsilon) & (s > clipper.AFFINITY_EPS)
    _check(cancel)
    p, q, s = p[ok], q[ok], s[ok]
    _check(cancel)
    keep_assoc = None
    if sizes_a is not None and sizes_b is not None:
        keep_assoc, p, q, s = size_term(p, q, s, sizes_a, sizes_b, c, among)
    if among is not None:
        if params.association.prior_scale > 0:  # the descriptor prior: s_pq sqrt(w_p w_q), w = exp(-distance / τ)
            w = np.exp(-(among_dist if keep_assoc is None else among_dist[keep_assoc]) / params.association.prior_scale)
            s = s * np.sqrt(w[p] * w[q])
        keep_assoc = among if keep_assoc is None else among[keep_assoc]  # the nodes' all-to-all numbers
    n = n1 * n2 if keep_assoc is None else len(keep_assoc)
    stats.edges, stats.associations = len(p), n
    t1 = time.perf_counter()
    stats.affinity_s = t1 - t0
    counters = np.zeros(k.STATS, np.int64)
    u_support = None
    if n == 0:
        sel_nodes, F, bounded = np.zeros(0, np.int64), 0.0, False
    else:
        # the solver's own nodes: all associations kept so far, or those the k-core test leaves
        solve_nodes = None
        if c.kcore_pruning == "on" and len(p):
            solve_nodes, p, q, s = compact(p, q, s, k.kcore_keep(p, q, n))
        m = n if solve_nodes is None else len(solve_nodes)
        u0 = np.zeros(0)
        if c.warm_start == "on" and warm is not None and warm.u_support is not None and warm.u_support[2] == n \
                and len(warm.u_support[0]):
            u0 = np.zeros(n)
            u0[warm.u_support[0]] = warm.u_support[1]
            u0 = u0 if solve_nodes is None else u0[solve_nodes]
            if not u0.any():
                u0 = np.zeros(0)
        skip = MIN_TRANSFORM_SIZE if (skip_bounded and c.rounding == "dsd_heu") else 0
        sel_nodes, F, _, _, status, u = k.solve_pair(
            p, q, s, m, u0, st.eps, st.tol_u * c.tolerance_scale, st.tol_F * c.tolerance_scale,
            st.max_inner_iterations, st.max_outer_iterations, st.beta, st.max_line_search_iterations, st.rescale_u0,
            ROUNDING_CODES[c.rounding], skip, cancel, counters)
        if status == k.CANCELLED:
            raise Cancelled()
        bounded = status == k.BOUNDED
        if c.rounding == "dsd" and len(sel_nodes):
            upper = sp.coo_matrix((s, (p, q)), shape=(m, m)).tocsr()
            sel_nodes = clipper.densest_subgraph(upper, sel_nodes)
        nz = np.flatnonzero(u)
        u_support = (nz if solve_nodes is None else solve_nodes[nz], u[nz], n)
        if solve_nodes is not None:
            sel_nodes = solve_nodes[sel_nodes]
    t2 = time.perf_counter()
    stats.solve_s = t2 - t1
    stats.gradients, stats.entries_visited, stats.bounded = int(counters[0]), int(counters[2]), int(bounded)
    nodes = sel_nodes if keep_assoc is None else keep_assoc[sel_nodes]
    sel = np.stack([nodes // n2, nodes % n2], 1).astype(np.int64) if len(nodes) else np.zeros((0, 2), np.int64)
    T, rpy, pruned = transform_of(pa, pb, sel, params.search.max_roll_pitch)
    t3 = time.perf_counter()
    stats.transform_s = t3 - t2
    score = 0.0 if bounded else float(F)
    return PairResult(len(sel), score, T, rpy, pruned, t3 - t0, sel, bounded=bounded, u_support=u_support), stats
