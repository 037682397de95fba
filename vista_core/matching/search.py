"""All-to-all submap correspondence search (paper §III-B).

For every pair of submaps (one from each map): CLIPPER on all-to-all associations of their
landmarks, Arun's method on the selected set for T_AB (B's frame into A's), pruned when its
roll or pitch exceeds θ_RP. The pair is a hypothesis when |S| > S_max; the search keeps
every pair so that the evaluation can sweep S_max.

Output folder::

    MATCH/
      match.json    runs, parameters, counts, time per pair (mean, std)
      pairs.npz     per pair: sub_a, sub_b, size |S|, score, T_ab (4x4), rpy (deg), pruned,
                    seconds; associations as landmark indices assoc_a/assoc_b with offsets
      submaps.npz   per map: window centres, members (flattened with offsets), window size
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.matching import clipper
from vista_core.matching import submaps as submaps_mod
from vista_core.geometry import roll_pitch_yaw
from vista_core.parallel import parallel_map
from vista_core.params import VistaParams, to_dict
from vista_core.matching.registration import arun
from vista_core.errors import VistaError


class SearchError(VistaError):
    """The search cannot run on these inputs; the message says why."""


@dataclass(frozen=True)
class PairResult:
    size: int
    score: float
    T_ab: np.ndarray
    rpy_deg: np.ndarray
    pruned: bool
    seconds: float
    assoc: np.ndarray  # (|S|, 2) local indices (into submap a's, submap b's members)


def match_submaps(points_a: np.ndarray, points_b: np.ndarray, params: VistaParams) -> PairResult:
    """CLIPPER + Arun on one pair of submaps (points in their own maps' frames)."""
    t0 = time.perf_counter()
    c = params.clipper
    assoc = clipper.all_to_all(len(points_a), len(points_b))
    graph = clipper.consistency_graph(points_a, points_b, assoc, c.sigma, c.epsilon, c.min_pair_distance)
    res = clipper.solve_graph(graph, u0=np.ones(graph.size), rounding=c.rounding)
    sel = assoc[res.selected]
    T, rpy, pruned = transform_of(points_a, points_b, sel, params.search.max_roll_pitch)
    return PairResult(len(sel), float(res.score), T, rpy, pruned, time.perf_counter() - t0, sel)


def transform_of(points_a: np.ndarray, points_b: np.ndarray, sel: np.ndarray, max_roll_pitch: float
                 ) -> tuple[np.ndarray, np.ndarray, bool]:
    """T_AB by Arun's method on the selected associations, its roll/pitch/yaw (deg), and whether
    θ_RP prunes it (fewer than 3 associations: identity, NaN, pruned)."""
    if len(sel) < 3:
        return np.eye(4), np.full(3, np.nan), True
    T = arun(points_b[sel[:, 1]], points_a[sel[:, 0]])
    rpy = np.degrees(roll_pitch_yaw(T[:3, :3]))
    return T, rpy, bool(is_pruned(rpy, max_roll_pitch)[0])


def is_pruned(rpy_deg: np.ndarray, max_roll_pitch: float) -> np.ndarray:
    """θ_RP pruning from roll/pitch (deg, (P, 3)); pairs without a transform (NaN) are pruned."""
    rpy = np.asarray(rpy_deg, float).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        return np.isnan(rpy[:, 0]) | (np.abs(rpy[:, 0]) > max_roll_pitch) | (np.abs(rpy[:, 1]) > max_roll_pitch)


# ----------------------------------------------------------------------------- the pool

_W: dict = {}


def _init(pa, pb, ma, mb, params) -> None:
    _W.update(pa=pa, pb=pb, ma=ma, mb=mb, params=params)


def _pair(job: tuple[int, int]) -> tuple[int, int, PairResult]:
    i, j = job
    ma, mb = _W["ma"][i], _W["mb"][j]
    return i, j, match_submaps(_W["pa"][ma], _W["pb"][mb], _W["params"])


def time_stats(seconds: np.ndarray) -> dict:
    """Mean and standard deviation of per-pair times, in ms."""
    secs = np.asarray(seconds, float)
    return {"mean": float(1000 * secs.mean()) if len(secs) else 0.0,
            "std": float(1000 * secs.std()) if len(secs) else 0.0}


def pair_arrays(sub_a: np.ndarray, sub_b: np.ndarray, results: list[PairResult], members_a, members_b,
                pruned: np.ndarray | None = None) -> dict:
    """The arrays of pairs.npz from per-pair results (local associations become landmark indices).

    ``pruned`` replaces the results' own pruning flags (e.g. under another θ_RP).
    """
    sub_a, sub_b = np.asarray(sub_a, np.int64), np.asarray(sub_b, np.int64)
    sizes = np.array([r.size for r in results], np.int64)
    assoc_a = [members_a[i][r.assoc[:, 0]] for i, r in zip(sub_a, results)]
    assoc_b = [members_b[j][r.assoc[:, 1]] for j, r in zip(sub_b, results)]
    return {
        "sub_a": sub_a, "sub_b": sub_b, "size": sizes, "score": np.array([r.score for r in results], float),
        "T_ab": np.array([r.T_ab for r in results], float).reshape(-1, 4, 4),
        "rpy_deg": np.array([r.rpy_deg for r in results], float).reshape(-1, 3),
        "pruned": np.array([r.pruned for r in results], bool) if pruned is None else np.asarray(pruned, bool),
        "seconds": np.array([r.seconds for r in results], float),
        "assoc_offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "assoc_a": np.concatenate(assoc_a).astype(np.int64) if results else np.zeros(0, np.int64),
        "assoc_b": np.concatenate(assoc_b).astype(np.int64) if results else np.zeros(0, np.int64),
    }


@dataclass(frozen=True)
class SearchResult:
    pairs: dict          # arrays, as in pairs.npz
    submaps_a: submaps_mod.Submaps
    submaps_b: submaps_mod.Submaps
    info: dict


def search(points_a: np.ndarray, points_b: np.ndarray, sub_a: submaps_mod.Submaps, sub_b: submaps_mod.Submaps,
           params: VistaParams, workers: int = 0, progress: bool = False, pairs: np.ndarray | None = None
           ) -> SearchResult:
    """Match every submap of A with every submap of B (or only ``pairs``, (P, 2) submap indices)."""
    if len(sub_a) == 0 or len(sub_b) == 0:
        which = "A" if len(sub_a) == 0 else "B"
        raise SearchError(f"map {which} has no submap with at least {params.submaps.min_landmarks} landmarks "
                          f"(w = {params.submaps.window_size} m): nothing to match")
    if pairs is None:
        ii, jj = np.meshgrid(np.arange(len(sub_a)), np.arange(len(sub_b)), indexing="ij")
        pairs = np.stack([ii.ravel(), jj.ravel()], 1)
    jobs = [(int(i), int(j)) for i, j in pairs]
    t0 = time.perf_counter()
    workers = workers or params.search.workers or os.cpu_count() or 1
    state = (points_a, points_b, sub_a.members, sub_b.members, params)
    out = parallel_map(_pair, jobs, _init, state, workers, min_jobs=64,
                       progress="matching submap pairs" if progress else None, unit="pair")
    wall = time.perf_counter() - t0
    arrays = pair_arrays([r[0] for r in out], [r[1] for r in out], [r[2] for r in out], sub_a.members, sub_b.members)
    info = {"n_pairs": len(out), "submaps_a": len(sub_a), "submaps_b": len(sub_b), "wall_s": round(wall, 3),
            "workers": workers, "time_per_pair_ms": time_stats(arrays["seconds"]),
            "hypotheses_at_default_s_max": int(((arrays["size"] > params.search.min_correspondences)
                                                & ~arrays["pruned"]).sum())}
    return SearchResult(arrays, sub_a, sub_b, info)


# ----------------------------------------------------------------------------- files

def _submaps_arrays(s: submaps_mod.Submaps, prefix: str) -> dict:
    lengths = np.array([len(m) for m in s.members], np.int64)
    return {f"{prefix}_centers": s.centers, f"{prefix}_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            f"{prefix}_members": np.concatenate(s.members).astype(np.int64) if s.members else np.zeros(0, np.int64),
            f"{prefix}_inliers": s.inliers}


def _submaps_from(z, prefix: str, window: float) -> submaps_mod.Submaps:
    off, mem = z[f"{prefix}_offsets"], z[f"{prefix}_members"]
    members = tuple(mem[off[k]:off[k + 1]] for k in range(len(off) - 1))
    return submaps_mod.Submaps(z[f"{prefix}_centers"], members, window, z[f"{prefix}_inliers"])


def save_match(result: SearchResult, out: str | os.PathLike, extra: dict, overwrite: bool = False) -> None:
    from vista_core.io_utils import atomic_directory, atomic_write_bytes, atomic_write_text
    with atomic_directory(out, overwrite) as tmp:
        buf = io.BytesIO()
        np.savez_compressed(buf, **result.pairs)
        atomic_write_bytes(tmp / "pairs.npz", buf.getvalue())
        buf = io.BytesIO()
        np.savez_compressed(buf, window_size=np.array(result.submaps_a.window_size),
                            **_submaps_arrays(result.submaps_a, "a"), **_submaps_arrays(result.submaps_b, "b"))
        atomic_write_bytes(tmp / "submaps.npz", buf.getvalue())
        atomic_write_text(tmp / "match.json", json.dumps({**extra, **result.info}, indent=2) + "\n")


PAIR_KEYS = ("sub_a", "sub_b", "size", "score", "T_ab", "rpy_deg", "pruned", "seconds", "assoc_offsets", "assoc_a", "assoc_b")


def load_match(path: str | os.PathLike) -> SearchResult:
    path = Path(path)
    try:
        info = json.loads((path / "match.json").read_text(encoding="utf-8"))
        with np.load(path / "pairs.npz", allow_pickle=False) as z:
            pairs = {k: z[k] for k in PAIR_KEYS}
        with np.load(path / "submaps.npz", allow_pickle=False) as z:
            w = float(z["window_size"])
            sa, sb = _submaps_from(z, "a", w), _submaps_from(z, "b", w)
    except FileNotFoundError as exc:
        raise SearchError(f"{exc.filename}: missing (is {path} a folder made by `vista match`?)") from None
    except (KeyError, ValueError, OSError) as exc:
        raise SearchError(f"{path}: damaged match files ({exc})") from None
    n = len(pairs["size"])
    if any(len(pairs[k]) != n for k in ("sub_a", "sub_b", "score", "T_ab", "pruned")) or pairs["assoc_offsets"][-1] != len(pairs["assoc_a"]):
        raise SearchError(f"{path / 'pairs.npz'}: arrays disagree in length")
    return SearchResult(pairs, sa, sb, info)


def run_match(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
              overwrite: bool = False, workers: int = 0, progress: bool = True) -> dict:
    """``vista match``: search RUN_A x RUN_B, write MATCH; returns match.json's content."""
    from vista_core.mapping.runs import load_run
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    a, b = load_run(run_a), load_run(run_b)
    need = params.submaps.min_landmarks
    for name, r in (("A", a), ("B", b)):
        if len(r.map) < need:
            raise SearchError(f"{r.root / 'map.vmap'}: map {name} has {len(r.map)} landmarks, fewer than the "
                              f"{need} a submap needs")
    sa = submaps_mod.build(a.map.mu, params.submaps, a.oblique)
    sb = submaps_mod.build(b.map.mu, params.submaps, b.oblique)
    res = search(a.map.mu, b.map.mu, sa, sb, params, workers, progress)
    extra = {"run_a": str(Path(run_a).resolve()), "run_b": str(Path(run_b).resolve()), "params": to_dict(params)}
    save_match(res, out, extra, overwrite)
    return {**extra, **res.info}
