"""Re-matching for interactive tuning: rerun only what a parameter change invalidates.

The landmark filter and submaps depend on the ``submaps`` section; a pair's CLIPPER result
on the ``clipper`` section and the two submaps' member sets; pruning on θ_RP only (from
the cached roll and pitch); the hypotheses on S_max only. Caches are keyed by the frozen
parameter sections themselves, so a field added to a section can never serve a stale
result. Pair results are keyed by (clipper section, members of A's submap, members of B's
submap): a change that leaves most windows as they were (Ω, n_max) reruns few pairs, and
going back to earlier values reruns none. Long searches run on a persistent process pool
in small batches and stop early when asked to.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vista_core.matching import submaps as submaps_mod
from vista_core.matching.pairs import PairResult, PairSet, time_stats
from vista_core.matching.search import SearchResult, all_pairs, match_submaps
from vista_core.parallel import worker_count
from vista_core.params import VistaParams

MAX_CACHED_PAIRS = 500_000


class Cancelled(Exception):
    """A newer request made this one stale."""


def _pair_job(job: tuple) -> PairResult:
    points_a, points_b, params = job
    return match_submaps(points_a, points_b, params)


@dataclass
class Progress:
    done: int
    total: int
    cached: int


class Rematcher:
    """Submaps and all-to-all search of two maps, recomputed incrementally as parameters change."""

    def __init__(self, points_a: np.ndarray, points_b: np.ndarray, tilt_a_deg: float = 0.0, tilt_b_deg: float = 0.0,
                 workers: int = 0):
        self.points_a = np.asarray(points_a, float).reshape(-1, 3)
        self.points_b = np.asarray(points_b, float).reshape(-1, 3)
        self.tilts = (float(tilt_a_deg), float(tilt_b_deg))
        self.workers = worker_count(workers)
        self._pairs: dict[tuple, PairResult] = {}
        self._submaps: dict[tuple, submaps_mod.Submaps] = {}
        self._pool = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ submaps
    def submaps(self, params: VistaParams) -> tuple[submaps_mod.Submaps, submaps_mod.Submaps]:
        """A's and B's submaps under ``params`` (cached per submap section)."""
        out = []
        for which, (pts, tilt) in enumerate(((self.points_a, self.tilts[0]), (self.points_b, self.tilts[1]))):
            key = (which, params.submaps)
            if key not in self._submaps:
                self._submaps[key] = submaps_mod.build(pts, params.submaps, tilt)
            out.append(self._submaps[key])
        return out[0], out[1]

    # ------------------------------------------------------------------ pairs
    @staticmethod
    def _key(params: VistaParams, ma: np.ndarray, mb: np.ndarray) -> tuple:
        return (params.clipper, ma.tobytes(), mb.tobytes())

    def seed(self, result: SearchResult, params: VistaParams) -> int:
        """Fill the cache from a saved search made with ``params``; returns the pairs taken."""
        p = result.pairs
        ma_all, mb_all = result.submaps_a.members, result.submaps_b.members
        for k in range(len(p)):
            ma, mb = ma_all[p.sub_a[k]], mb_all[p.sub_b[k]]
            self._pairs[self._key(params, ma, mb)] = p.result(k, ma, mb)
        return len(p)

    def match_pair(self, params: VistaParams, i: int, j: int) -> PairResult:
        """One pair (submap i of A, submap j of B), in this process."""
        sa, sb = self.submaps(params)
        ma, mb = sa.members[i], sb.members[j]
        key = self._key(params, ma, mb)
        hit = self._pairs.get(key)
        if hit is None:
            hit = match_submaps(self.points_a[ma], self.points_b[mb], params)
            self._store(key, hit)
        return hit

    def _store(self, key: tuple, value: PairResult) -> None:
        with self._lock:
            if len(self._pairs) >= MAX_CACHED_PAIRS:
                self._pairs.clear()
            self._pairs[key] = value

    def _get_pool(self):
        if self._pool is None:
            self._pool = mp.get_context("spawn").Pool(self.workers)
        return self._pool

    def search(self, params: VistaParams, should_stop: Callable[[], bool] | None = None,
               on_progress: Callable[[Progress], None] | None = None, batch: int = 0) -> SearchResult:
        """All-to-all search under ``params``; raises Cancelled as soon as ``should_stop()`` is true."""
        t0 = time.perf_counter()
        sa, sb = self.submaps(params)
        n_a, n_b = len(sa), len(sb)
        keys = [[self._key(params, sa.members[i], sb.members[j]) for j in range(n_b)] for i in range(n_a)]
        todo = [(i, j) for i in range(n_a) for j in range(n_b) if keys[i][j] not in self._pairs]
        total = n_a * n_b
        cached = total - len(todo)
        if on_progress:
            on_progress(Progress(cached, total, cached))
        batch = batch or 16 * self.workers
        done = cached
        for s in range(0, len(todo), batch):
            if should_stop and should_stop():
                raise Cancelled()
            chunk = todo[s:s + batch]
            jobs = [(self.points_a[sa.members[i]], self.points_b[sb.members[j]], params) for i, j in chunk]
            if self.workers > 1 and len(todo) > batch:
                results = self._get_pool().map(_pair_job, jobs, chunksize=max(1, len(jobs) // (4 * self.workers)))
            else:
                results = [_pair_job(j) for j in jobs]
            for (i, j), r in zip(chunk, results):
                self._store(keys[i][j], r)
            done += len(chunk)
            if on_progress:
                on_progress(Progress(done, total, cached))
        return self._assemble(params, sa, sb, keys, time.perf_counter() - t0, cached)

    def _assemble(self, params, sa, sb, keys, wall: float, cached: int) -> SearchResult:
        n_a, n_b = len(sa), len(sb)
        res = [self._pairs[keys[i][j]] for i in range(n_a) for j in range(n_b)]
        pairs = all_pairs(n_a, n_b)
        found = PairSet.from_results(pairs[:, 0], pairs[:, 1], res, sa.members, sb.members)
        found = found.repruned(params.search.max_roll_pitch)  # under this θ_RP, not the cached one
        info = {"n_pairs": len(res), "submaps_a": n_a, "submaps_b": n_b, "wall_s": round(wall, 3),
                "pairs_from_cache": cached, "workers": self.workers, "time_per_pair_ms": time_stats(found.seconds)}
        return SearchResult(found, sa, sb, info)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
