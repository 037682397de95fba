"""SOS-Match style object baseline (Thomas et al. 2024), on VISTA's maps and search machinery.

Two differences from VISTA's search (vista_core.matching.search):

* submaps are runs of consecutive object ids in creation order (first frame seen, then
  track id), not geometric windows (``vista_core.matching.submaps.by_id_order``);
* objects carry a size: per detection sqrt(mask area) * depth / f, the side of a square of
  the mask's area back-projected at the landmark's depth along the optical axis (odometry
  pose), and per landmark the median over its detections. An association (i, a) has the
  size similarity w = min(s_i, s_a) / max(s_i, s_a); associations with w below
  ``size_threshold`` are dropped before CLIPPER, and each remaining pairwise score
  s(x_pq) becomes s(x_pq) * sqrt(w_p w_q). The geometric mean keeps the affinity symmetric
  and within [0, 1], leaves pairs of equal-sized objects unchanged, and is the off-diagonal
  of D^1/2 S D^1/2 with D = diag(w): a pair is down-weighted as much as its worse-sized
  member would be on its own. With dsd_heu rounding the selected set has round(u^T M u)
  members, so down-weighting also shrinks it a little, as it would in the reference CLIPPER.

Then, as in VISTA: CLIPPER with u0 = 1, Arun's method on the selected set, pruned when roll
or pitch exceeds θ_RP. The result is a ``vista_core.search.SearchResult`` with the same
``pairs`` arrays, so ``save_match``, ``vista evaluate`` and ``evaluation.evaluate`` take it
unchanged.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from vista_core.matching import clipper
from vista_core.params import ParameterError, VistaParams, _check_field, _p
from vista_core.matching.search import PairResult, SearchError, SearchResult, pair_arrays, time_stats, transform_of


@dataclass(frozen=True)
class SosParams:
    """SOS-Match's object-size term."""

    size_threshold: float = _p(0.5, "", "ratio", "drop an association when min(s_i, s_a) / max(s_i, s_a) of its "
                                                 "objects' sizes is below this (0: keep all)", 0.0, 1.0)
    weighting: str = _p("geometric", "", "", "pairwise scores times sqrt(w_p w_q) (geometric) or unchanged (none)",
                        choices=("geometric", "none"))
    order: str = _p("creation", "", "", "submap id order: creation (first frame seen, then track id; the classical "
                                        "tracker's ids are already in this order) or track_id (the ids as stored; the "
                                        "groundtruth tracker's are object ids, in no spatial order)",
                    choices=("creation", "track_id"))
    min_depth: float = _p(0.05, "", "m", "detections whose landmark lies closer along the optical axis do not "
                                        "vote on its size", 0.0, 1e6)

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_field("sos", f, getattr(self, f.name))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SosParams":
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ParameterError(f"unknown parameter sos.{unknown[0]} (known: {', '.join(known)})")
        values = {k: float(v) if known[k].type in ("float", float) and isinstance(v, int) and not isinstance(v, bool)
                  else v for k, v in data.items()}
        return cls(**values)


# ----------------------------------------------------------------------------- object sizes

def _group_median(values: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
    """Median of ``values`` per group id in 0..n-1 (NaN for empty groups), without a Python loop."""
    order = np.lexsort((values, group))
    v, g = values[order], group[order]
    counts = np.bincount(g, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.full(n, np.nan)
    ok = counts > 0
    lo = starts[ok] + (counts[ok] - 1) // 2
    hi = starts[ok] + counts[ok] // 2
    out[ok] = 0.5 * (v[lo] + v[hi])
    return out


def object_sizes(mu: np.ndarray, track_ids: np.ndarray, tracks, poses: np.ndarray, camera,
                 min_depth: float = 0.05) -> np.ndarray:
    """Per landmark (position ``mu``, source track ``track_ids``) its metric size (m), NaN when unknown.

    For each detection of the landmark's track: sqrt(mask area, px) * depth / f with depth
    the landmark's coordinate along the camera's optical axis (camera-to-odometry ``poses``)
    and f = sqrt(fx fy); the median over the detections.
    """
    mu = np.asarray(mu, float).reshape(-1, 3)
    track_ids = np.asarray(track_ids, np.int64)
    pos = np.minimum(np.searchsorted(tracks.track_id, track_ids), max(0, len(tracks) - 1))
    found = tracks.track_id[pos] == track_ids if len(tracks) else np.zeros(len(mu), bool)
    if not np.all(found):
        raise SearchError(f"{int((~found).sum())} landmarks name tracks that are not in the tracks file "
                          f"(e.g. track {int(track_ids[~found][0])})")
    starts, lengths = tracks.offsets[pos], tracks.lengths[pos]
    group = np.repeat(np.arange(len(mu)), lengths)
    rows = np.arange(int(lengths.sum())) + np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
    T = np.asarray(poses, float)[tracks.frame[rows]]
    depth = np.einsum("ni,ni->n", mu[group] - T[:, :3, 3], T[:, :3, 2])  # along the optical axis (camera z)
    size = np.sqrt(tracks.area[rows].astype(float)) * depth / np.sqrt(camera.fx * camera.fy)
    ok = depth > min_depth
    return _group_median(size[ok], group[ok], len(mu))


def run_object_sizes(run, min_depth: float = 0.05) -> np.ndarray:
    """``object_sizes`` of a run's landmarks, from its tracks and its sequence's odometry and camera."""
    seq = run.sequence()
    return object_sizes(run.map.mu, run.map.track, run.tracks(), seq.poses, seq.camera, min_depth)


def landmark_order(lm, order: str = "creation") -> np.ndarray:
    """The ids ``by_id_order`` sorts by: creation ranks (first frame, then track id) or the track ids."""
    if order == "track_id":
        return np.asarray(lm.track, np.int64)
    rank = np.empty(len(lm), np.int64)
    rank[np.lexsort((lm.track, lm.first_frame))] = np.arange(len(lm))
    return rank


def size_similarity(size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """min / max of paired sizes, elementwise; 1 where either size is unknown (the geometry alone decides)."""
    a, b = np.asarray(size_a, float), np.asarray(size_b, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.minimum(a, b) / np.maximum(a, b)
    return np.where(np.isfinite(w), w, 1.0)


# ----------------------------------------------------------------------------- one pair

def match_submaps(points_a: np.ndarray, points_b: np.ndarray, sizes_a: np.ndarray, sizes_b: np.ndarray,
                  params: VistaParams, sos: SosParams) -> tuple[PairResult, int]:
    """CLIPPER with the size term + Arun on one pair of submaps; also the number of associations kept."""
    t0 = time.perf_counter()
    c = params.clipper
    assoc = clipper.all_to_all(len(points_a), len(points_b))
    w = size_similarity(sizes_a[assoc[:, 0]], sizes_b[assoc[:, 1]])
    keep = w >= sos.size_threshold
    assoc, w = assoc[keep], w[keep]
    graph = clipper.consistency_graph(points_a, points_b, assoc, c.sigma, c.epsilon, c.min_pair_distance)
    if sos.weighting == "geometric" and graph.upper.nnz:
        import scipy.sparse as sp
        up = graph.upper
        rows = np.repeat(np.arange(up.shape[0]), np.diff(up.indptr))
        data = up.data * np.sqrt(w[rows] * w[up.indices])
        graph = clipper.ConsistencyGraph(sp.csr_matrix((data, up.indices.copy(), up.indptr.copy()), shape=up.shape))
    res = clipper.solve_graph(graph, u0=np.ones(graph.size), rounding=c.rounding)
    sel = assoc[res.selected] if len(assoc) else np.zeros((0, 2), np.int64)
    T, rpy, pruned = transform_of(points_a, points_b, sel, params.search.max_roll_pitch)
    return PairResult(len(sel), float(res.score), T, rpy, pruned, time.perf_counter() - t0, sel), int(keep.sum())


# ----------------------------------------------------------------------------- the pool

_W: dict = {}


def _init(pa, pb, sa, sb, ma, mb, params, sos) -> None:
    _W.update(pa=pa, pb=pb, sa=sa, sb=sb, ma=ma, mb=mb, params=params, sos=sos)


def _pair(job: tuple[int, int]):
    i, j = job
    ma, mb = _W["ma"][i], _W["mb"][j]
    r, kept = match_submaps(_W["pa"][ma], _W["pb"][mb], _W["sa"][ma], _W["sb"][mb], _W["params"], _W["sos"])
    return i, j, r, kept / max(1, len(ma) * len(mb))


def sos_search(run_a, run_b, params: VistaParams, sos: SosParams, workers: int = 0, progress: bool = False,
               pairs: np.ndarray | None = None) -> SearchResult:
    """Every id-order submap of A against every one of B (or only ``pairs``, (P, 2) submap indices)."""
    from vista_core.matching import submaps as submaps_mod
    from vista_core.parallel import parallel_map
    need = params.submaps.min_landmarks
    for name, r in (("A", run_a), ("B", run_b)):
        if len(r.map) < need:
            raise SearchError(f"{r.root / 'map.vmap'}: map {name} has {len(r.map)} landmarks, fewer than the "
                              f"{need} a submap needs")
    pa, pb = run_a.map.mu, run_b.map.mu
    size_a, size_b = run_object_sizes(run_a, sos.min_depth), run_object_sizes(run_b, sos.min_depth)
    sub_a = submaps_mod.by_id_order(pa, landmark_order(run_a.map, sos.order), params.submaps, run_a.oblique)
    sub_b = submaps_mod.by_id_order(pb, landmark_order(run_b.map, sos.order), params.submaps, run_b.oblique)
    if len(sub_a) == 0 or len(sub_b) == 0:
        raise SearchError(f"map {'A' if len(sub_a) == 0 else 'B'} has no id-order submap with at least {need} inliers")
    if pairs is None:
        ii, jj = np.meshgrid(np.arange(len(sub_a)), np.arange(len(sub_b)), indexing="ij")
        pairs = np.stack([ii.ravel(), jj.ravel()], 1)
    jobs = [(int(i), int(j)) for i, j in np.asarray(pairs).reshape(-1, 2)]
    t0 = time.perf_counter()
    workers = workers or params.search.workers or os.cpu_count() or 1
    state = (pa, pb, size_a, size_b, sub_a.members, sub_b.members, params, sos)
    out = parallel_map(_pair, jobs, _init, state, workers, min_jobs=64,
                       progress="matching id-order submap pairs" if progress else None, unit="pair")
    wall = time.perf_counter() - t0
    arrays = pair_arrays([r[0] for r in out], [r[1] for r in out], [r[2] for r in out], sub_a.members, sub_b.members)
    kept = np.array([r[3] for r in out], float)
    info = {"method": "sos-match", "sos": asdict(sos),
            "n_pairs": len(out), "submaps_a": len(sub_a), "submaps_b": len(sub_b), "wall_s": round(wall, 3),
            "workers": workers,
            "time_per_pair_ms": time_stats(arrays["seconds"]),
            "hypotheses_at_default_s_max": int(((arrays["size"] > params.search.min_correspondences)
                                                & ~arrays["pruned"]).sum()),
            "associations_kept_by_size": float(kept.mean()) if len(kept) else 0.0,
            "object_size_m_median": {"a": float(np.nanmedian(size_a)) if np.isfinite(size_a).any() else None,
                                     "b": float(np.nanmedian(size_b)) if np.isfinite(size_b).any() else None}}
    return SearchResult(arrays, sub_a, sub_b, info)


def run_sos(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
            sos: SosParams, overwrite: bool = False, workers: int = 0, progress: bool = False) -> dict:
    """SOS-Match between two run folders, written as a MATCH folder that ``vista evaluate`` reads.

    Returns match.json's content.
    """
    from vista_core.mapping.runs import load_run
    from vista_core.params import to_dict
    from vista_core.matching.search import save_match
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use overwrite to replace it)")
    res = sos_search(load_run(run_a), load_run(run_b), params, sos, workers, progress)
    extra = {"run_a": str(Path(run_a).resolve()), "run_b": str(Path(run_b).resolve()), "params": to_dict(params)}
    save_match(res, out, extra, overwrite)
    return {**extra, **res.info}


def main(argv: list[str] | None = None) -> int:
    """``python -m vista_core.baselines.sos_match RUN_A RUN_B OUT [--params FILE] [--evaluate]``."""
    import argparse
    import json
    from vista_core import params as P
    p = argparse.ArgumentParser(prog="python -m vista_core.baselines.sos_match", description=__doc__.split("\n")[0])
    p.add_argument("run_a")
    p.add_argument("run_b")
    p.add_argument("out")
    p.add_argument("--params", help="a VISTA parameter file (.yaml/.toml)")
    p.add_argument("--size-threshold", type=float, default=SosParams.size_threshold)
    p.add_argument("--weighting", choices=("geometric", "none"), default=SosParams.weighting)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--evaluate", action="store_true", help="also write OUT/evaluation.json")
    args = p.parse_args(argv)
    prm = P.load(args.params) if args.params else VistaParams()
    info = run_sos(args.run_a, args.run_b, args.out, prm, SosParams(args.size_threshold, args.weighting),
                   args.overwrite, args.workers, progress=True)
    print(f"{info['n_pairs']} pairs, {info['time_per_pair_ms']['mean']:.1f} ms per pair")
    if args.evaluate:
        from vista_core.evaluation import run_evaluate
        res = run_evaluate(args.out, Path(args.out) / "evaluation.json", params=prm)
        print(json.dumps(res["recall_at_precision"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
