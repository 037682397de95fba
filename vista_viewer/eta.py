"""The time left of a running search, from a running rate of work done (not of pairs done).

Pairs differ in cost by orders of magnitude: a pair of small edge windows solves in a
millisecond, two full windows in a fifth of a second, and the grid visits them in order
(the first rows of A are the map's thin edge). A rate in pairs per second therefore
drifts tenfold over a search (``benchmarks/viewer_eta.py``). Here each pair weighs what
CLIPPER's consistency graph costs, (n_a n_b)^2 for windows of n_a and n_b landmarks (its
n_a n_b candidate associations, all pairs of them), and the rate is that work per second
over the last ``window_s`` seconds, so it also follows a machine that gets busier.
"""

from __future__ import annotations

from collections import deque

import numpy as np

WINDOW_S = 30.0


def pair_costs(result) -> np.ndarray:
    """Each pair's work, (n_a n_b)^2, from the sizes of its two windows (a ``SearchResult``)."""
    na = np.array([len(m) for m in result.submaps_a.members], float)
    nb = np.array([len(m) for m in result.submaps_b.members], float)
    p = result.pairs
    return (na[p.sub_a] * nb[p.sub_b]) ** 2


def pending_pairs(result) -> np.ndarray:
    """The pairs of a partial result that have no result yet: the re-match fills them with zero time,
    while every solved, cached or prefiltered pair carries its own (or is marked filtered)."""
    p = result.pairs
    return (p.seconds <= 0) & ~p.filtered


class RunningEta:
    """Seconds left of the search a run of partial results comes from (one search per ``generation``)."""

    def __init__(self, window_s: float = WINDOW_S):
        self.window_s = window_s
        self._key = None
        self._samples: deque[tuple[float, float]] = deque()   # (elapsed s, work done)

    def update(self, generation: int, elapsed_s: float, work_done: float, work_total: float) -> float | None:
        """Add a sample (the search's elapsed time and the work done so far); the estimate, or None until
        two samples show work being done."""
        if self._key != generation or (self._samples and elapsed_s < self._samples[-1][0]):
            self._key = generation
            self._samples.clear()
        self._samples.append((float(elapsed_s), float(work_done)))
        while len(self._samples) > 2 and self._samples[1][0] <= elapsed_s - self.window_s:
            self._samples.popleft()
        (t0, w0), (t1, w1) = self._samples[0], self._samples[-1]
        if t1 <= t0 or w1 <= w0:
            return None
        return max(work_total - w1, 0.0) / ((w1 - w0) / (t1 - t0))

    def observe(self, generation: int, result, elapsed_s: float) -> float | None:
        """``update`` from a partial ``SearchResult``."""
        cost = pair_costs(result)
        done = ~pending_pairs(result)
        return self.update(generation, elapsed_s, float(cost[done].sum()), float(cost.sum()))
