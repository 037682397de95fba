"""Re-matching for interactive tuning: rerun only what a parameter change invalidates.

The landmark filter and submaps depend on the ``submaps`` section; a pair's CLIPPER result
on the ``clipper`` section, the ``association`` section (as far as it changes a search:
``AssociationParams.effective``) and the two submaps' member sets; the landmark descriptors on
the ``association`` section; pruning on θ_RP only (from
the cached roll and pitch); the hypotheses on S_max only. Caches are keyed by the frozen
parameter sections themselves, so a field added to a section can never serve a stale
result. Pair results are keyed by (clipper section, association section, members of A's
submap, members of B's submap), a warm start by the last three: a change that leaves most windows as they were (Ω, n_max) reruns few pairs, and
going back to earlier values reruns none.

Map B may grow (online localisation, ``set_map_b``): then a B member is keyed by the name its
landmark keeps while B grows (its track id) instead of its index, and a landmark keeps its
position under that name, so the pairs of every B submap whose members are unchanged stay
cached, whatever indices they have in the grown map.

The pairs a search still needs run through ``search.PairRunner``, as ``vista match``'s do: the
same pair plan and size checks, prefilter, compiled engine and info, on this process's threads
or, given an executor (``vista view --cluster``), on a Dask cluster's workers; a result is the
search's bit for bit. ``cancel()`` stops the running pair or search at once, also in the
middle of a long solve or batch; a search hands out partial results (every pair done so far)
at a fixed pace while it runs.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vista_core.matching import submaps as submaps_mod
from vista_core.matching.descriptors import descriptor_settings, map_descriptors
from vista_core.matching.engine import Cancelled
from vista_core.matching.pairs import FILTERED, PairResult, PairSet
from vista_core.matching.prefilter import candidate_mask
from vista_core.matching.search import (Executor, PairRunner, SearchResult, pair_inputs, plan_pairs, prefilter_run,
                                        search_info, search_threads)
from vista_core.params import VistaParams

MAX_CACHED_PAIRS = 500_000
FIRST_PARTIAL_S = 0.5  # the first partial result comes this soon, the others at the asked pace
# a pair not computed yet, as partial results show it: no associations, no transform
PENDING = PairResult(0, 0.0, np.eye(4), np.full(3, np.nan), True, 0.0, np.zeros((0, 2), np.int64))

__all__ = ["Cancelled", "Progress", "Rematcher", "PENDING"]


@dataclass(frozen=True)
class Progress:
    done: int          # pairs with a result, cached ones included
    total: int
    cached: int        # pairs taken from the cache when this search began (not those the prefilter left out)
    elapsed_s: float
    remaining_s: float | None  # estimate from the pace so far; None until a few pairs are done

    @property
    def partial(self) -> bool:
        return self.done < self.total


class Rematcher:
    """Submaps and all-to-all search of two maps, recomputed incrementally as parameters change."""

    def __init__(self, points_a: np.ndarray, points_b: np.ndarray, tilt_a_deg: float = 0.0, tilt_b_deg: float = 0.0,
                 workers: int = 0, sizes: tuple[np.ndarray, np.ndarray] | None = None,
                 executor: Executor | None = None,
                 sigma_max: tuple[np.ndarray | None, np.ndarray | None] = (None, None)):
        """``workers``: threads here (0: ``search.workers``, then every core); ``executor``: where a search's
        pairs run instead (``runtime.cluster``; its opener closes it); ``sizes``: per-landmark object sizes
        of A and B, as ``vista match`` passes them; ``sigma_max``: per landmark of A and B its largest
        standard deviation (m; ``LandmarkMap.sigma_max``) for the submaps' certainty gate, None: all certain."""
        self.points_a = np.ascontiguousarray(points_a, float).reshape(-1, 3)
        self.points_b = np.ascontiguousarray(points_b, float).reshape(-1, 3)
        self.sigma_max = tuple(None if s is None else np.asarray(s, float).reshape(-1) for s in sigma_max)
        self.tilts = (float(tilt_a_deg), float(tilt_b_deg))
        self.sizes = sizes
        self.workers = workers
        self.executor = executor
        self._keys_b: np.ndarray | None = None  # B's landmark names for the pair keys; None: their indices
        self._pairs: dict[tuple, PairResult] = {}
        self._latest: dict[tuple, PairResult] = {}  # by association section and members: a pair's warm start
        self._submaps: dict[tuple, submaps_mod.Submaps] = {}
        self._lock = threading.Lock()
        self._runners: set[PairRunner] = set()

    @classmethod
    def for_runs(cls, run_a, run_b, workers: int = 0, executor: Executor | None = None) -> "Rematcher":
        """A re-matcher of two loaded runs (``mapping.runs.load_run``) given what ``vista match`` gives the search:
        the landmarks, the camera tilts, the object sizes and the landmarks' certainty."""
        return cls(run_a.map.mu, run_b.map.mu, run_a.camera_tilt_deg, run_b.camera_tilt_deg, workers,
                   (run_a.map.sizes, run_b.map.sizes), executor, (run_a.map.sigma_max, run_b.map.sigma_max))

    def set_map_b(self, points_b: np.ndarray, tilt_b_deg: float, keys_b: np.ndarray,
                  sizes_b: np.ndarray | None = None, sigma_max_b: np.ndarray | None = None) -> None:
        """Map B replaced by a grown one (``keys_b``: per landmark the name it keeps while B grows, e.g. its track
        id, ascending with the index, so that a submap's members and their names come in one order; ``sizes_b``: its object sizes when A's were given; ``sigma_max_b``: its landmarks' largest standard deviations,
        m). B's submaps and the prefilter are rebuilt on
        the next search; cached pairs stay valid. A ValueError when a landmark named before moved."""
        points_b = np.ascontiguousarray(points_b, float).reshape(-1, 3)
        keys_b = np.ascontiguousarray(keys_b, np.int64).reshape(-1)
        if len(keys_b) != len(points_b) or np.any(np.diff(keys_b) <= 0):
            raise ValueError("map B needs one key per landmark, ascending with the index (as track ids in a map)")
        with self._lock:
            if self._keys_b is not None:
                _, old, new = np.intersect1d(self._keys_b, keys_b, assume_unique=True, return_indices=True)
                if not np.array_equal(self.points_b[old], points_b[new]):
                    raise ValueError("a landmark of map B moved under the same key: its cached pairs would be stale")
            self.points_b, self._keys_b = points_b, keys_b
            self.sigma_max = (self.sigma_max[0], None if sigma_max_b is None else np.asarray(sigma_max_b, float))
            self.tilts = (self.tilts[0], float(tilt_b_deg))
            if self.sizes is not None:
                self.sizes = (self.sizes[0], np.asarray(sizes_b, float))
            self._submaps = {k: v for k, v in self._submaps.items() if k[0] == 0}

    def _b_bytes(self, members: np.ndarray, params: VistaParams) -> bytes:
        """The pair key's part for B's submap of these members: their names when B grows, and then, when
        descriptors propose the associations, also their descriptors (a landmark's changes with its neighbours)."""
        if self._keys_b is None:
            return members.tobytes()
        names = self._keys_b[members].tobytes()
        descriptors = self.descriptors(params)
        return names if descriptors is None else names + descriptors[1][members].tobytes()

    # ------------------------------------------------------------------ submaps
    def submaps(self, params: VistaParams) -> tuple[submaps_mod.Submaps, submaps_mod.Submaps]:
        """A's and B's submaps under ``params`` (cached per submap section)."""
        out = []
        for which, (pts, tilt) in enumerate(((self.points_a, self.tilts[0]), (self.points_b, self.tilts[1]))):
            key = (which, params.submaps)
            with self._lock:
                hit = self._submaps.get(key)
            if hit is None:
                hit = submaps_mod.build(pts, params.submaps, tilt, self.sigma_max[which])
                with self._lock:
                    self._submaps[key] = hit
            out.append(hit)
        return out[0], out[1]

    # ------------------------------------------------------------------ the cache
    def _key(self, params: VistaParams, ma: np.ndarray, mb: np.ndarray) -> tuple:
        return (params.clipper, params.association.effective(), ma.tobytes(), self._b_bytes(mb, params))

    def cached(self, params: VistaParams, i: int, j: int) -> PairResult | None:
        """The cached result of pair (i, j) under ``params``, or None."""
        sa, sb = self.submaps(params)
        key = self._key(params, sa.members[i], sb.members[j])  # outside the lock: it may compute descriptors
        with self._lock:
            return self._pairs.get(key)

    def _store(self, key: tuple, value: PairResult) -> None:
        with self._lock:
            if len(self._pairs) >= MAX_CACHED_PAIRS:
                self._pairs.clear()
                self._latest.clear()
            self._pairs[key] = value
            self._latest[key[1:]] = value

    def seed(self, result: SearchResult, params: VistaParams) -> int:
        """Fill the cache from a saved search made with ``params``; returns the pairs taken."""
        p = result.pairs
        ma_all, mb_all = result.submaps_a.members, result.submaps_b.members
        for k in range(len(p)):
            ma, mb = ma_all[p.sub_a[k]], mb_all[p.sub_b[k]]
            self._store(self._key(params, ma, mb), p.result(k, ma, mb))
        return len(p)

    def _prefilter(self, params: VistaParams, sa, sb) -> np.ndarray | None:
        """The prefilter's (n_a, n_b) mask under ``params`` (cached), or None when it is off."""
        if params.search.prefilter_top_k <= 0:
            return None
        key = ("prefilter", params.submaps, params.search.prefilter_top_k)
        with self._lock:
            hit = self._submaps.get(key)
        if hit is None:
            hit = candidate_mask(self.points_a, self.points_b, sa, sb, params.search.prefilter_top_k)
            with self._lock:
                self._submaps[key] = hit
        return hit

    # ------------------------------------------------------------------ running
    def descriptors(self, params: VistaParams) -> tuple[np.ndarray, np.ndarray] | None:
        """A's and B's landmark descriptors under ``params.association`` (cached), None when all-to-all."""
        if not params.association.proposes:
            return None
        key = ("descriptors", descriptor_settings(params.association))
        with self._lock:
            hit = self._submaps.get(key)
        if hit is None:
            hit = (map_descriptors(self.points_a, params.association), map_descriptors(self.points_b, params.association))
            with self._lock:
                self._submaps[key] = hit
        return hit

    def _runner(self, params: VistaParams, sa, sb, threads: int, executor: Executor | None) -> PairRunner:
        runner = PairRunner(pair_inputs(self.points_a, self.points_b, sa, sb, params, self.sizes,
                                        self.descriptors(params)), threads, executor)
        with self._lock:
            self._runners.add(runner)
        return runner

    def _release(self, runner: PairRunner) -> None:
        with self._lock:
            self._runners.discard(runner)

    def cancel(self) -> None:
        """Stop whatever runs now (its caller gets Cancelled); later calls run normally."""
        with self._lock:
            for runner in self._runners:
                runner.cancel()

    def threads(self, params: VistaParams) -> int:
        """Threads a search runs on here (on a cluster: its workers' threads)."""
        return search_threads(self.workers, params, self.executor)

    def match_pair(self, params: VistaParams, i: int, j: int) -> PairResult:
        """One pair (submap i of A, submap j of B), on this thread (the selected pair: no cluster round trip);
        cached."""
        sa, sb = self.submaps(params)
        ma, mb = sa.members[i], sb.members[j]
        key = self._key(params, ma, mb)
        with self._lock:
            hit = self._pairs.get(key)
            warm = self._latest.get(key[1:])
        if hit is not None:
            return hit
        runner = self._runner(params, sa, sb, 1, None)
        got: list[PairResult] = []
        try:
            runner.run(np.array([[i, j]], np.int64), np.ones(1, bool), on_done=lambda _rows, rs: got.extend(rs),
                       warm=[warm])
        finally:
            self._release(runner)
        self._store(key, got[0])
        return got[0]

    def search(self, params: VistaParams, should_stop: Callable[[], bool] | None = None,
               on_progress: Callable[[Progress], None] | None = None,
               on_partial: Callable[[SearchResult, Progress], None] | None = None,
               partial_every_s: float = 1.0, pairs: np.ndarray | None = None) -> SearchResult:
        """All-to-all search under ``params`` (or only ``pairs``, (P, 2) submap indices), as ``search.search``.

        Raises Cancelled as soon as ``should_stop()`` is true or ``cancel()`` is called.
        ``on_progress`` is called after every pair; ``on_partial`` with the result so far (pairs
        not done yet have no associations) every ``partial_every_s`` seconds while it runs.
        """
        t0 = time.perf_counter()
        sa, sb = self.submaps(params)
        pairs = plan_pairs(sa, sb, params, pairs)
        # one bytes object per submap, shared by its pairs' keys
        bytes_a, bytes_b = [m.tobytes() for m in sa.members], [self._b_bytes(m, params) for m in sb.members]
        assoc = params.association.effective()
        keys = [(params.clipper, assoc, bytes_a[i], bytes_b[j]) for i, j in pairs.tolist()]
        with self._lock:
            results: list[PairResult | None] = [self._pairs.get(k) for k in keys]
            warm = [self._latest.get(k[1:]) if r is None else None for k, r in zip(keys, results)]
        cached = sum(r is not None for r in results)
        run = prefilter_run(self.points_a, self.points_b, sa, sb, pairs, params, self._prefilter(params, sa, sb))
        results = [FILTERED if r is None and not ok else r for r, ok in zip(results, run)]
        todo = np.array([r is None for r in results], bool)
        n_todo = int(todo.sum())
        state = {"done": len(pairs) - n_todo, "new": 0}  # cached and prefiltered pairs are done
        lock = threading.Lock()

        def progress() -> Progress:
            elapsed = time.perf_counter() - t0
            new = state["new"]
            remaining = elapsed / new * (n_todo - new) if new >= max(3, n_todo // 100) else None
            return Progress(state["done"], len(pairs), cached, elapsed, remaining)

        if on_progress:
            on_progress(progress())
        threads = self.threads(params)
        extra: dict = {"workers": threads}
        if n_todo:
            runner = self._runner(params, sa, sb, threads, self.executor)
            finished = threading.Event()

            def watch() -> None:  # a stale request stops even inside a long solve
                while not finished.wait(0.05):
                    if should_stop is not None and should_stop():
                        runner.cancel()
                        return

            def publish() -> None:  # partial results at a steady pace, off the pairs' threads
                wait = min(partial_every_s, FIRST_PARTIAL_S)  # the first one early: the page shows work at once
                while not finished.wait(wait):
                    wait = partial_every_s
                    with lock:
                        prog, snapshot = progress(), list(results)
                    if prog.done < prog.total:
                        partial = self._assemble(params, sa, sb, pairs, snapshot, prog.elapsed_s, cached, threads)
                        if not finished.is_set():  # assembling a huge search can outlast it
                            on_partial(partial, prog)

            helpers = [threading.Thread(target=watch, name="vista-rematch-watch", daemon=True)]
            if on_partial is not None:
                helpers.append(threading.Thread(target=publish, name="vista-rematch-partial", daemon=True))
            for h in helpers:
                h.start()

            def done(rows: np.ndarray, found: list[PairResult]) -> None:
                for k, r in zip(rows.tolist(), found):
                    self._store(keys[k], r)
                with lock:
                    for k, r in zip(rows.tolist(), found):
                        results[k] = r
                    state["done"] += len(found)
                    state["new"] += len(found)
                    prog = progress()
                if on_progress:
                    on_progress(prog)

            try:
                _, extra = runner.run(pairs, todo, on_done=done,
                                      warm=warm if params.clipper.warm_start == "on" else None)
            finally:
                finished.set()
                self._release(runner)
            if should_stop is not None and should_stop():
                raise Cancelled()
        return self._assemble(params, sa, sb, pairs, results, time.perf_counter() - t0, cached, **extra)

    def _assemble(self, params: VistaParams, sa, sb, pairs: np.ndarray, results: list[PairResult | None],
                  wall: float, cached: int, workers: int, **extra) -> SearchResult:
        """The SearchResult of ``results`` (None: not done yet), judged under this θ_RP, with ``search``'s info
        and the re-match's own keys (pairs_from_cache, pairs_done, partial)."""
        pending = np.array([r is None for r in results], bool)
        res = [PENDING if r is None else r for r in results]
        found = PairSet.from_results(pairs[:, 0], pairs[:, 1], res, sa.members, sb.members)
        found = found.repruned(params.search.max_roll_pitch)  # under this θ_RP, not the cached one
        done = len(res) - int(pending.sum())
        info = search_info(found, sa, sb, params, wall, workers, timed=~pending, **extra,
                           pairs_from_cache=cached, pairs_done=done, partial=done < len(res))
        return SearchResult(found, sa, sb, info)

    def close(self) -> None:
        self.cancel()
