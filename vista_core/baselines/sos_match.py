"""SOS-Match style object baseline (Thomas et al. 2024): VISTA's one search with two hooks set.

* submaps are runs of consecutive object ids in creation order (first frame seen, then
  track id), not geometric windows (``vista_core.matching.submaps.by_id_order``);
* the object-size term is on: objects carry a size (``vista_core.mapping.sizes``); an
  association (i, a) has the size similarity w = min(s_i, s_a) / max(s_i, s_a);
  associations with w below ``size_threshold`` are dropped before CLIPPER, and each
  remaining pairwise score s(x_pq) becomes s(x_pq) * sqrt(w_p w_q). The geometric mean
  keeps the affinity symmetric and within [0, 1], leaves pairs of equal-sized objects
  unchanged, and is the off-diagonal of D^1/2 S D^1/2 with D = diag(w). With dsd_heu
  rounding the selected set has round(u^T M u) members, so down-weighting also shrinks it
  a little, as it would in the reference CLIPPER.

Everything else is VISTA's search: CLIPPER with u0 = 1, Arun's method, θ_RP pruning. The
result is a ``SearchResult`` that ``save_match`` and ``vista evaluate`` take unchanged.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from vista_core.mapping.sizes import run_object_sizes
from vista_core.matching import submaps as submaps_mod
from vista_core.matching.search import SearchError, SearchResult, search
from vista_core.params import ParamSection, VistaParams, param
from vista_core import params as P
from vista_core.evaluation.protocol import run_evaluate
from vista_core.mapping.runs import load_run
from vista_core.matching.match_files import save_run_match


@dataclass(frozen=True)
class SosParams(ParamSection):
    """SOS-Match's submaps and object-size term."""

    section: ClassVar[str] = "sos"
    size_threshold: float = param(0.5, "", "ratio", "drop an association when min(s_i, s_a) / max(s_i, s_a) of its "
                                                    "objects' sizes is below this (0: keep all)", 0.0, 1.0)
    weighting: str = param("geometric", "", "", "pairwise scores times sqrt(w_p w_q) (geometric) or unchanged (none)",
                           choices=("geometric", "none"))
    order: str = param("creation", "", "", "submap id order: creation (first frame seen, then track id; the auto "
                                           "tracker's ids are already in this order) or track_id (the ids as stored; "
                                           "the groundtruth tracker's are object ids, in no spatial order)",
                       choices=("creation", "track_id"))
    min_depth: float = param(0.05, "", "m", "detections whose landmark lies closer along the optical axis do not "
                                           "vote on its size", 0.0, 1e6)

    def search_params(self, params: VistaParams) -> VistaParams:
        """VISTA's parameters with the size term set as SOS-Match uses it."""
        return params.replace(clipper={"size_weighting": self.weighting, "min_size_ratio": self.size_threshold})


def landmark_order(lm, order: str = "creation") -> np.ndarray:
    """The ids ``by_id_order`` sorts by: creation ranks (first frame, then track id) or the track ids."""
    if order == "track_id":
        return np.asarray(lm.track, np.int64)
    rank = np.empty(len(lm), np.int64)
    rank[np.lexsort((lm.track, lm.first_frame))] = np.arange(len(lm))
    return rank


def id_order_submaps(run, params: VistaParams, order: str = "creation") -> submaps_mod.Submaps:
    """A run's SOS-Match style submaps (runs of consecutive ids)."""
    return submaps_mod.by_id_order(run.map.mu, landmark_order(run.map, order), params.submaps, run.camera_tilt_deg,
                                   run.map.sigma_max)


def sos_search(run_a, run_b, params: VistaParams, sos: SosParams, workers: int = 0, progress: bool = False,
               pairs: np.ndarray | None = None) -> SearchResult:
    """Every id-order submap of A against every one of B (or only ``pairs``, (P, 2) submap indices)."""
    need = params.submaps.min_landmarks
    for name, r in (("A", run_a), ("B", run_b)):
        if len(r.map) < need:
            raise SearchError(f"{r.root / 'map.vmap'}: map {name} has {len(r.map)} landmarks, fewer than the "
                              f"{need} a submap needs")
    size_a, size_b = run_object_sizes(run_a, sos.min_depth), run_object_sizes(run_b, sos.min_depth)
    sub_a, sub_b = id_order_submaps(run_a, params, sos.order), id_order_submaps(run_b, params, sos.order)
    if len(sub_a) == 0 or len(sub_b) == 0:
        raise SearchError(f"map {'A' if len(sub_a) == 0 else 'B'} has no id-order submap with at least {need} inliers")
    res = search(run_a.map.mu, run_b.map.mu, sub_a, sub_b, sos.search_params(params), workers, progress, pairs,
                 sizes=(size_a, size_b))
    info = {"method": "sos-match", "sos": asdict(sos), **res.info,
            "object_size_m_median": {"a": float(np.nanmedian(size_a)) if np.isfinite(size_a).any() else None,
                                     "b": float(np.nanmedian(size_b)) if np.isfinite(size_b).any() else None}}
    return SearchResult(res.pairs, res.submaps_a, res.submaps_b, info)


def run_sos(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
            sos: SosParams, overwrite: bool = False, workers: int = 0, progress: bool = False) -> dict:
    """SOS-Match between two run folders, written as a MATCH folder that ``vista evaluate`` reads.

    Returns match.json's content.
    """
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use overwrite to replace it)")
    res = sos_search(load_run(run_a), load_run(run_b), params, sos, workers, progress)
    return save_run_match(res, run_a, run_b, sos.search_params(params), out, overwrite)


def main(argv: list[str] | None = None) -> int:
    """``python -m vista_core.baselines.sos_match RUN_A RUN_B OUT [--params FILE] [--evaluate]``."""
    import argparse
    import json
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
        res = run_evaluate(args.out, Path(args.out) / "evaluation.json", params=prm)
        print(json.dumps(res["recall_at_precision"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
