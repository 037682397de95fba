"""What a search found per submap pair, as one typed set of arrays (the content of pairs.npz).

The hypothesis rule of the paper lives here, once: a pair is a hypothesis when
|S| > S_max and its transform is not pruned by θ_RP (``is_hypothesis``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Sequence

import numpy as np

# pairs with fewer associations have no transform (Arun needs three)
MIN_TRANSFORM_SIZE = 3


def is_hypothesis(size: np.ndarray, pruned: np.ndarray, s_max: int) -> np.ndarray:
    """The paper's success rule per pair: |S| > S_max and not pruned (roll/pitch within θ_RP)."""
    return (np.asarray(size) > s_max) & ~np.asarray(pruned, bool)


def is_pruned(rpy_deg: np.ndarray, max_roll_pitch: float) -> np.ndarray:
    """θ_RP pruning from roll/pitch (deg, (P, 3)); pairs without a transform (NaN) are pruned."""
    rpy = np.asarray(rpy_deg, float).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        return np.isnan(rpy[:, 0]) | (np.abs(rpy[:, 0]) > max_roll_pitch) | (np.abs(rpy[:, 1]) > max_roll_pitch)


@dataclass(frozen=True)
class PairResult:
    """One submap pair's answer: |S|, CLIPPER's score, T_AB and its angles, the θ_RP verdict."""

    size: int
    score: float
    T_ab: np.ndarray
    rpy_deg: np.ndarray
    pruned: bool
    seconds: float
    assoc: np.ndarray  # (|S|, 2) local indices (into submap a's, submap b's members)
    bounded: bool = False  # the solver was skipped: a bound proved |S| < MIN_TRANSFORM_SIZE
    filtered: bool = False  # not matched: the approximate prefilter left the pair out
    u_support: tuple[np.ndarray, np.ndarray, int] | None = None  # final u's nonzeros (index, value, of n), for warm starts


@dataclass(frozen=True)
class PairSet:
    """Per submap pair (P of them): indices, |S|, score, T_AB (B into A), roll/pitch/yaw, pruning, time,
    and the selected associations as landmark indices (pair k's are rows ``assoc_offsets[k]:[k+1]``)."""

    sub_a: np.ndarray          # (P,) int64, submap of A
    sub_b: np.ndarray          # (P,) int64, submap of B
    size: np.ndarray           # (P,) int64, |S|
    score: np.ndarray          # (P,) CLIPPER's objective u^T M u
    T_ab: np.ndarray           # (P, 4, 4), identity where |S| < 3
    rpy_deg: np.ndarray        # (P, 3), NaN where |S| < 3
    pruned: np.ndarray         # (P,) bool, θ_RP (or no transform)
    seconds: np.ndarray        # (P,) time per pair
    assoc_offsets: np.ndarray  # (P + 1,) int64
    assoc_a: np.ndarray        # (sum |S|,) landmark index in A
    assoc_b: np.ndarray        # (sum |S|,) landmark index in B
    bounded: np.ndarray        # (P,) bool, solver skipped by an exact bound (|S| < 3 proved)
    filtered: np.ndarray       # (P,) bool, not matched: left out by the approximate prefilter

    def __len__(self) -> int:
        return len(self.size)

    def hypotheses(self, s_max: int) -> np.ndarray:
        """Boolean mask of the hypotheses at ``s_max``."""
        return is_hypothesis(self.size, self.pruned, s_max)

    def associations(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Pair k's associations: landmark indices in A and in B."""
        s = slice(int(self.assoc_offsets[k]), int(self.assoc_offsets[k + 1]))
        return self.assoc_a[s], self.assoc_b[s]

    def index(self, i: int, j: int) -> int | None:
        """Row of submap pair (i, j), or None when the search did not hold it."""
        k = np.flatnonzero((self.sub_a == i) & (self.sub_b == j))
        return int(k[0]) if len(k) else None

    def ranked(self, limit: int | None = None) -> np.ndarray:
        """Rows of the pairs with a transform that is not pruned, strongest first (|S|, then score)."""
        idx = np.flatnonzero(~self.pruned & (self.size >= MIN_TRANSFORM_SIZE))
        idx = idx[np.lexsort((-self.score[idx], -self.size[idx]))]
        return idx if limit is None else idx[:limit]

    def repruned(self, max_roll_pitch: float) -> "PairSet":
        """The same pairs judged under another θ_RP."""
        return replace(self, pruned=is_pruned(self.rpy_deg, max_roll_pitch))

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name, as pairs.npz stores them."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_results(cls, sub_a: Sequence[int], sub_b: Sequence[int], results: Sequence[PairResult],
                     members_a: Sequence[np.ndarray], members_b: Sequence[np.ndarray]) -> "PairSet":
        """Assembled from per-pair results; local associations become landmark indices."""
        sub_a, sub_b = np.asarray(sub_a, np.int64), np.asarray(sub_b, np.int64)
        sizes = np.array([r.size for r in results], np.int64)
        assoc_a = [members_a[i][r.assoc[:, 0]] for i, r in zip(sub_a, results)]
        assoc_b = [members_b[j][r.assoc[:, 1]] for j, r in zip(sub_b, results)]
        empty = np.zeros(0, np.int64)
        return cls(
            sub_a=sub_a, sub_b=sub_b, size=sizes, score=np.array([r.score for r in results], float),
            T_ab=np.array([r.T_ab for r in results], float).reshape(-1, 4, 4),
            rpy_deg=np.array([r.rpy_deg for r in results], float).reshape(-1, 3),
            pruned=np.array([r.pruned for r in results], bool),
            seconds=np.array([r.seconds for r in results], float),
            assoc_offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            assoc_a=np.concatenate(assoc_a).astype(np.int64) if results else empty,
            assoc_b=np.concatenate(assoc_b).astype(np.int64) if results else empty,
            bounded=np.array([r.bounded for r in results], bool),
            filtered=np.array([r.filtered for r in results], bool))

    def result(self, k: int, members_a: np.ndarray, members_b: np.ndarray) -> PairResult:
        """Pair k as a PairResult, its associations local to the submaps with these members."""
        la, lb = self.associations(k)
        local = np.stack([np.searchsorted(members_a, la), np.searchsorted(members_b, lb)], 1).astype(np.int64)
        return PairResult(int(self.size[k]), float(self.score[k]), self.T_ab[k], self.rpy_deg[k], bool(self.pruned[k]),
                          float(self.seconds[k]), local, bool(self.bounded[k]), bool(self.filtered[k]))


# a pair the prefilter left out: no associations, no transform
FILTERED = PairResult(0, 0.0, np.eye(4), np.full(3, np.nan), True, 0.0, np.zeros((0, 2), np.int64), filtered=True)


def time_stats(seconds: np.ndarray) -> dict:
    """Mean and standard deviation of per-pair times, in ms."""
    secs = np.asarray(seconds, float)
    return {"mean": float(1000 * secs.mean()) if len(secs) else 0.0,
            "std": float(1000 * secs.std()) if len(secs) else 0.0}
