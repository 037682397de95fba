"""All-to-all submap correspondence search (paper §III-B).

For every pair of submaps (one from each map): CLIPPER on all-to-all associations of their
landmarks, Arun's method on the selected set for T_AB (B's frame into A's), pruned when its
roll or pitch exceeds θ_RP. The pair is a hypothesis when |S| > S_max; the search keeps
every pair so that the evaluation can sweep S_max.

There is one search and one way to run it. Its variants differ in two hooks: how the
submaps were built (the caller passes them: geometric windows, or the SOS-Match style
id-order runs) and an optional object-size term on the associations
(``ClipperParams.size_weighting`` and ``min_size_ratio``, with per-landmark sizes passed as
``sizes``). ``search`` (``vista match``) and the inspector's re-match (``rematch.Rematcher``)
share every step: the pairs (``plan_pairs``: size checks), the prefilter (``prefilter_run``),
the per-pair engine on this process's threads or on a cluster's workers (``PairRunner``),
and the info (``search_info``). The per-pair maths is ``engine`` (compiled); its NumPy
reference, for tests and benchmarks, is ``clipper_reference``. With ``association.top_k`` > 0
CLIPPER runs on descriptor-proposed associations instead of all-to-all (``descriptors``; the
maps' descriptors are computed once, in ``pair_inputs``); top_k = 0 is the paper's all-to-all.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import CancelledError
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from vista_core.errors import VistaError
from vista_core.matching import submaps as submaps_mod
from vista_core.matching.descriptors import map_descriptors
from vista_core.matching.engine import Cancelled, PairEngine, PairInputs, match_points
from vista_core.matching.pairs import FILTERED, PairResult, PairSet, time_stats
from vista_core.matching.prefilter import candidate_mask
from vista_core.params import VistaParams
from vista_core.runtime.cluster import DaskExecutor, LocalExecutor, batch_bounds, batch_size
from vista_core.runtime.parallel import worker_count
from vista_core.runtime.progress import bar as progress_bar

Executor = LocalExecutor | DaskExecutor


class SearchError(VistaError):
    """The search cannot run on these inputs; the message says why."""


@dataclass(frozen=True)
class SearchResult:
    pairs: PairSet
    submaps_a: submaps_mod.Submaps
    submaps_b: submaps_mod.Submaps
    info: dict


# ----------------------------------------------------------------------------- which pairs

def all_pairs(n_a: int, n_b: int) -> np.ndarray:
    """Every (i, j) submap pair, A-major: (n_a * n_b, 2)."""
    ii, jj = np.meshgrid(np.arange(n_a), np.arange(n_b), indexing="ij")
    return np.stack([ii.ravel(), jj.ravel()], 1).astype(np.int64)


def check_search_size(n_pairs: int, params: VistaParams) -> None:
    """Refuse a search of more submap pairs than ``search.max_pairs`` before any work starts."""
    if n_pairs > params.search.max_pairs:
        raise SearchError(f"{n_pairs:,} submap pairs to match, more than search.max_pairs = {params.search.max_pairs:,}: "
                          f"raise α (submaps.window_step) or w, or raise the limit")


def plan_pairs(sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps, params: VistaParams,
               pairs: np.ndarray | None = None) -> np.ndarray:
    """The submap pairs a search matches ((P, 2): all of them, A-major, or ``pairs``), refused (SearchError)
    when a map has no submap or they are more than ``search.max_pairs``."""
    if len(sub_a) == 0 or len(sub_b) == 0:
        which = "A" if len(sub_a) == 0 else "B"
        raise SearchError(f"map {which} has no submap with at least {params.submaps.min_landmarks} landmarks "
                          f"(w = {params.submaps.window_size} m): nothing to match")
    pairs = all_pairs(len(sub_a), len(sub_b)) if pairs is None else np.asarray(pairs, np.int64).reshape(-1, 2)
    check_search_size(len(pairs), params)
    return pairs


def prefilter_run(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps,
                  sub_b: submaps_mod.Submaps, pairs: np.ndarray, params: VistaParams,
                  mask: np.ndarray | None = None) -> np.ndarray:
    """Which of ``pairs`` run: all, or those the approximate prefilter keeps (``search.prefilter_top_k``;
    ``mask``: its (n_a, n_b) answer when already known)."""
    if params.search.prefilter_top_k <= 0:
        return np.ones(len(pairs), bool)
    if mask is None:
        mask = candidate_mask(points_a, points_b, sub_a, sub_b, params.search.prefilter_top_k)
    return mask[pairs[:, 0], pairs[:, 1]]


def pair_inputs(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps,
                params: VistaParams, sizes: tuple[np.ndarray, np.ndarray] | None = None,
                descriptors: tuple[np.ndarray, np.ndarray] | None = None) -> PairInputs:
    """What every pair of a search reads; with ``association.top_k`` > 0 the maps' landmark descriptors too
    (``descriptors``: already computed with ``params.association``, else computed here, once per map)."""
    if params.association.proposes and descriptors is None:
        descriptors = map_descriptors(points_a, params.association), map_descriptors(points_b, params.association)
    if not params.association.proposes:
        descriptors = None
    return PairInputs(np.ascontiguousarray(points_a, float), np.ascontiguousarray(points_b, float),
                      sub_a.members, sub_b.members, params, *(sizes if sizes is not None else (None, None)),
                      *(descriptors if descriptors is not None else (None, None)))


# ----------------------------------------------------------------------------- running the pairs

def warm_worker() -> None:
    """On a cluster worker before its first batch: numba and the cached kernels loaded by one tiny pair."""
    a = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.5, 0.0], [0.5, 0.5, 1.0], [2.0, 1.0, 0.5]])
    match_points(a, a + 0.5, VistaParams())


def match_batch(inputs: PairInputs, job: tuple[np.ndarray, np.ndarray, Sequence | None]) -> dict[str, np.ndarray]:
    """One batch, on a cluster worker: its pairs on one engine thread; the batch's PairSet arrays but the pair
    indices (the client has them)."""
    pairs, run, warm = job
    results = PairEngine(inputs, threads=1).match_batch(pairs[run], warm=warm)
    arrays = assemble(inputs, pairs, run, results).arrays()
    del arrays["sub_a"], arrays["sub_b"]
    return arrays


def assemble(inputs: PairInputs, pairs: np.ndarray, run: np.ndarray, matched: Sequence[PairResult]) -> PairSet:
    """The PairSet of ``pairs``: ``matched`` (in order) for those that ran, FILTERED for the others."""
    results = [FILTERED] * len(pairs)
    for k, r in zip(np.flatnonzero(run), matched):
        results[k] = r
    return PairSet.from_results(pairs[:, 0], pairs[:, 1], results, inputs.members_a, inputs.members_b)


def concat_pairs(pairs: np.ndarray, parts: Sequence[dict[str, np.ndarray]]) -> PairSet:
    """The PairSet of ``pairs`` from the arrays of its consecutive batches (``match_batch``), in pair order."""
    names = [k for k in PairSet.__dataclass_fields__ if k not in ("sub_a", "sub_b", "assoc_offsets")]
    out = {k: np.concatenate([p[k] for p in parts]) for k in names}
    shift, offsets = 0, [np.zeros(1, np.int64)]
    for p in parts:
        offsets.append(p["assoc_offsets"][1:] + shift)
        shift += int(p["assoc_offsets"][-1])
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    return PairSet(sub_a=pairs[:, 0].copy(), sub_b=pairs[:, 1].copy(),
                   assoc_offsets=np.concatenate(offsets).astype(np.int64), **out)


class PairRunner:
    """Runs the submap pairs of one search (``PairInputs``): on ``threads`` threads of this process with the
    compiled engine (``executor`` None or local), or in batches on a Dask executor's workers. Every caller
    (``search``, the inspector's ``Rematcher``) runs its pairs through one of these. ``cancel()`` stops it
    at once from any thread (``run`` raises Cancelled), also in the middle of a long solve or batch."""

    def __init__(self, inputs: PairInputs, threads: int = 1, executor: Executor | None = None):
        self.inputs = inputs
        self.executor = executor if isinstance(executor, DaskExecutor) else None
        self.threads = max(1, int(threads))
        self._engine = PairEngine(inputs, threads=self.threads)
        self._cancel = threading.Event()

    def cancel(self) -> None:
        self._cancel.set()
        self._engine.cancel()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def run(self, pairs: np.ndarray, run: np.ndarray,
            on_done: Callable[[np.ndarray, list[PairResult]], None] | None = None,
            warm: Sequence[PairResult | None] | None = None) -> tuple[PairSet, dict]:
        """The PairSet of ``pairs`` (those not ``run`` FILTERED), in pair order, and what to add to the info
        (``workers``, and on a cluster its name and batches). ``on_done(rows, results)``: the rows of
        ``pairs`` just finished and their results (here one by one, from any thread; on a cluster a batch at
        a time). ``warm``: per pair a solver start point (``engine.match_points``) or None."""
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        run = np.asarray(run, bool)
        rows = np.flatnonzero(run)
        if self.cancelled:
            raise Cancelled()
        if self.executor is None or not len(rows):
            tick = None if on_done is None else (lambda t, r: on_done(rows[t:t + 1], [r]))
            matched = self._engine.match_batch(pairs[rows], on_result=tick,
                                               warm=None if warm is None else [warm[k] for k in rows])
            return assemble(self.inputs, pairs, run, matched), {"workers": self.threads}
        return self._run_on_cluster(pairs, run, on_done, warm)

    def _run_on_cluster(self, pairs: np.ndarray, run: np.ndarray,
                        on_done: Callable[[np.ndarray, list[PairResult]], None] | None,
                        warm: Sequence[PairResult | None] | None) -> tuple[PairSet, dict]:
        ex = self.executor
        nthreads = ex.check_workers(warm_worker)
        threads = sum(nthreads.values())
        size = batch_size(int(run.sum()), threads, ex.max_batch)
        bounds = batch_bounds(run, size)
        jobs = [(pairs[lo:hi], run[lo:hi], None if warm is None else [warm[k] for k in range(lo, hi) if run[k]])
                for lo, hi in bounds]
        members_a, members_b = self.inputs.members_a, self.inputs.members_b

        def arrived(b: int, arrays: dict[str, np.ndarray]) -> None:  # a batch's results, pair by pair
            lo, hi = bounds[b]
            part = concat_pairs(pairs[lo:hi], [arrays])
            local = np.flatnonzero(run[lo:hi])
            on_done(lo + local, [part.result(k, members_a[part.sub_a[k]], members_b[part.sub_b[k]]) for k in local])

        try:
            parts = ex.map(match_batch, self.inputs, jobs, prepare=warm_worker, cancel=self._cancel,
                           on_result=None if on_done is None else arrived)
        except CancelledError:
            raise Cancelled() from None
        return concat_pairs(pairs, parts), {"workers": threads, "cluster": ex.label, "cluster_workers": len(nthreads),
                                            "batches": len(bounds), "pairs_per_batch": size}


def search_info(found: PairSet, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps, params: VistaParams,
                wall_s: float, workers: int, timed: np.ndarray | None = None, **extra) -> dict:
    """A search's info (match.json's counts and timing): pairs, submaps, wall time, threads, time per pair
    (over the pairs ``timed`` marks, all by default), bounded and filtered pairs, hypotheses at S_max; ``extra``
    added."""
    seconds = found.seconds if timed is None else found.seconds[timed]
    return {"n_pairs": len(found), "submaps_a": len(sub_a), "submaps_b": len(sub_b), "wall_s": round(wall_s, 3),
            "workers": workers, "time_per_pair_ms": time_stats(seconds),
            "pairs_bounded": int(found.bounded.sum()), "pairs_filtered": int(found.filtered.sum()),
            "hypotheses_at_default_s_max": int(found.hypotheses(params.search.min_correspondences).sum()), **extra}


def search_threads(workers: int, params: VistaParams, executor: Executor | None = None) -> int:
    """Threads of this process a search runs its pairs on: the local executor's, else ``workers``, else
    ``search.workers``, else every core."""
    if isinstance(executor, LocalExecutor) and executor.threads:
        workers = executor.threads
    return worker_count(workers or params.search.workers)


# ----------------------------------------------------------------------------- the search

def search(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps,
           params: VistaParams, workers: int = 0, progress: bool | str = False, pairs: np.ndarray | None = None,
           sizes: tuple[np.ndarray, np.ndarray] | None = None, cluster: Executor | None = None) -> SearchResult:
    """Match every submap of A with every submap of B (or only ``pairs``, (P, 2) submap indices).

    The pairs run on the compiled path (``engine``), ``workers`` threads (0: ``search.workers``, then every
    core), or on ``cluster`` when given (``vista_core.runtime.cluster.open_cluster``: a Dask cluster's
    workers; a local executor's own threads). ``sizes``: per-landmark object sizes of A and B for the size
    term (see module docstring).
    """
    pairs = plan_pairs(sub_a, sub_b, params, pairs)
    t0 = time.perf_counter()
    run = prefilter_run(points_a, points_b, sub_a, sub_b, pairs, params)
    runner = PairRunner(pair_inputs(points_a, points_b, sub_a, sub_b, params, sizes),
                        search_threads(workers, params, cluster), cluster)
    bar = None
    if progress:
        bar = progress_bar(int(run.sum()), progress if isinstance(progress, str) else "matching submap pairs", "pair")
    lock = threading.Lock()

    def tick(rows: np.ndarray, _results: list[PairResult]) -> None:
        with lock:
            bar.update(len(rows))

    try:
        found, extra = runner.run(pairs, run, tick if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    workers = extra.pop("workers")
    return SearchResult(found, sub_a, sub_b, search_info(found, sub_a, sub_b, params, time.perf_counter() - t0,
                                                         workers, **extra))
