"""The map-level answer: where does map B sit inside map A (``vista localize``).

The search leaves one hypothesis per submap pair (|S| > S_max, roll and pitch within
θ_RP). Correct hypotheses agree with each other; wrong ones are scattered. So:

1. two hypotheses agree when their yaws differ by less than ``yaw_tolerance`` and they put
   map B's landmark centroid within ``translation_tolerance`` of each other;
2. each hypothesis's cluster is every hypothesis that agrees with it, its support the sum
   of their |S|; the strongest cluster wins;
3. T_AB is refined on all associations of the winning cluster's pairs (duplicates merged,
   those farther than ``inlier_distance`` under the cluster's transform left out) with
   Arun's method, weighted by the landmarks' covariances (twice: the second pass selects
   the inliers with the refined transform);
4. the status: ``localized`` when the cluster has at least ``min_supporting_pairs`` pairs and
   ``min_support`` support, and beats the strongest different answer by ``min_margin``;
   ``ambiguous`` when only the margin fails; else ``not_localized``. The confidence is
   1 - (second support / best support).

``LOC/loc.json`` holds: status, T_ab (4 x 4 nested list, row-major, B's odometry frame into
A's, as in pairs.npz; null whenever the status is not ``localized``), candidate_T_ab (the
strongest cluster's refined transform whatever the status, null without hypotheses: shown,
never an answer), confidence, support, second_support,
supporting_pairs ([i, j] submap pairs), associations ([landmark of A, landmark of B]) and
the parameters.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.data.files import atomic_directory, atomic_write_text, json_matrix, read_json
from vista_core.data.geometry import roll_pitch_yaw, wrap_angle
from vista_core.errors import VistaError
from vista_core.mapping.runs import load_run
from vista_core.matching.match_files import check_against_maps, load_match, run_match
from vista_core.matching.registration import arun
from vista_core.params import LocalizationParams, VistaParams, from_dict, to_dict
from vista_core.runtime.cluster import executor_for

STATUSES = ("localized", "ambiguous", "not_localized")
MAX_HYPOTHESES = 8000  # the strongest kept when there are more: the agreement matrix is square in them


class LocalizationError(VistaError):
    """A localisation cannot be made from these inputs; the message says why."""


@dataclass(frozen=True)
class Localization:
    status: str
    T_ab: np.ndarray | None          # B's odometry frame into A's; None unless the status is "localized"
    confidence: float
    support: float                   # sum of |S| over the winning cluster's pairs
    second_support: float            # the strongest answer that disagrees with it
    supporting_pairs: np.ndarray     # (K, 2) submap pairs (i, j)
    associations: np.ndarray         # (N, 2) landmark indices (A, B) used in the refinement
    n_hypotheses: int
    candidate_T_ab: np.ndarray | None = None  # the strongest cluster's transform, whatever the status: not an answer

    def to_json(self, params: LocalizationParams | None = None) -> dict:
        out = {"status": self.status,
               "T_ab": _nested(self.T_ab), "candidate_T_ab": _nested(self.candidate_T_ab),
               "confidence": float(self.confidence), "support": float(self.support),
               "second_support": float(self.second_support),
               "supporting_pairs": self.supporting_pairs.astype(int).tolist(),
               "associations": self.associations.astype(int).tolist(), "n_hypotheses": int(self.n_hypotheses)}
        if self.T_ab is not None:
            rpy = np.degrees(roll_pitch_yaw(self.T_ab[:3, :3]))
            out["roll_pitch_yaw_deg"] = [float(x) for x in rpy]
        if params is not None:
            out["params"] = params.to_dict()
        return out


def _nested(T: np.ndarray | None) -> list[list[float]] | None:
    return None if T is None else [[float(x) for x in row] for row in T]


def _yaw(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def agreement(T: np.ndarray, anchor: np.ndarray, prm: LocalizationParams) -> np.ndarray:
    """(H, H) bool: which hypotheses agree (yaw within tolerance, B's ``anchor`` point placed within tolerance)."""
    yaw = _yaw(T)
    dyaw = np.abs(wrap_angle(yaw[:, None] - yaw[None, :]))
    placed = T[:, :3, :3] @ anchor + T[:, :3, 3]
    dist = np.linalg.norm(placed[:, None, :] - placed[None, :, :], axis=-1)
    return (dyaw < np.radians(prm.yaw_tolerance)) & (dist < prm.translation_tolerance)


def _refine(T0: np.ndarray, la: np.ndarray, lb: np.ndarray, mu_a: np.ndarray, mu_b: np.ndarray, cov_a, cov_b,
            prm: LocalizationParams) -> tuple[np.ndarray, np.ndarray]:
    """T_AB on the associations within ``inlier_distance`` of ``T0`` (twice); returns (T, inlier mask)."""
    T = T0
    keep = np.zeros(len(la), bool)
    for _ in range(2):
        placed = mu_b[lb] @ T[:3, :3].T + T[:3, 3]
        ok = np.linalg.norm(mu_a[la] - placed, axis=1) < prm.inlier_distance
        if ok.sum() < 3:
            break
        keep = ok
        w = None
        if prm.weighting == "covariance":
            w = 1.0 / (np.trace(cov_a[la[ok]], axis1=1, axis2=2) + np.trace(cov_b[lb[ok]], axis1=1, axis2=2))
        T = arun(mu_b[lb[ok]], mu_a[la[ok]], w)
    return T, keep


def localize(match, mu_a: np.ndarray, mu_b: np.ndarray, cov_a: np.ndarray, cov_b: np.ndarray,
             params: VistaParams) -> Localization:
    """The map-level answer from a search result (see the module docstring)."""
    prm = params.localization
    p = match.pairs
    hyp = np.flatnonzero(p.hypotheses(params.search.min_correspondences))
    if len(hyp) > MAX_HYPOTHESES:
        hyp = hyp[np.argsort(-p.size[hyp], kind="stable")[:MAX_HYPOTHESES]]
    empty = Localization("not_localized", None, 0.0, 0.0, 0.0, np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64),
                         len(hyp))
    if len(hyp) == 0:
        return empty
    T = p.T_ab[hyp]
    weight = p.size[hyp].astype(float)
    anchor = np.asarray(mu_b, float).mean(0)
    agree = agreement(T, anchor, prm)
    support = agree.astype(float) @ weight
    best = int(np.argmax(support))
    members = agree[best]
    # the strongest answer that is a different one: hypotheses that disagree with every member of the winner
    others = ~agree[members].any(0)
    second = float(np.max(np.where(others, agree[:, others].astype(float) @ weight[others], 0.0))) if others.any() else 0.0
    # refine on the cluster's associations, then collect the pairs that agree with the refined transform
    rows = hyp[members]
    la = np.concatenate([p.associations(k)[0] for k in rows])
    lb = np.concatenate([p.associations(k)[1] for k in rows])
    uniq = np.unique(np.stack([la, lb], 1), axis=0)
    T_ref, keep = _refine(T[best], uniq[:, 0], uniq[:, 1], mu_a, mu_b, cov_a, cov_b, prm)
    final = agreement(np.concatenate([T_ref[None], T]), anchor, prm)[0, 1:]
    rows = hyp[final]
    total = float(weight[final].sum())
    enough = len(rows) >= prm.min_supporting_pairs and total >= prm.min_support
    margin_ok = second == 0.0 or total / second >= prm.min_margin
    status = "localized" if enough and margin_ok else ("ambiguous" if enough else "not_localized")
    confidence = 1.0 - second / total if total > 0 else 0.0
    pairs = np.stack([p.sub_a[rows], p.sub_b[rows]], 1).astype(np.int64)
    return Localization(status, T_ref if status == "localized" else None, max(0.0, confidence), total, second,
                        pairs, uniq[keep].astype(np.int64), len(hyp), candidate_T_ab=T_ref)


def localization_error(T_est: np.ndarray, T_true: np.ndarray, mu_b: np.ndarray) -> dict:
    """Translation error where B's landmarks are (at their centroid), yaw and roll/pitch errors (deg)."""
    c = np.asarray(mu_b, float).mean(0)
    d = np.linalg.norm((T_est[:3, :3] @ c + T_est[:3, 3]) - (T_true[:3, :3] @ c + T_true[:3, 3]))
    rel = np.linalg.inv(T_true) @ T_est
    r, pch, y = np.abs(np.degrees(roll_pitch_yaw(rel[:3, :3])))
    return {"translation_m": float(d), "yaw_deg": float(y), "roll_deg": float(r), "pitch_deg": float(pch)}


def succeeded(error: dict, prm) -> bool:
    """Whether a localisation error is within the evaluation's limits (EvaluationParams)."""
    return (error["translation_m"] < prm.max_localization_translation_error
            and error["yaw_deg"] < prm.max_localization_yaw_error
            and error["roll_deg"] < prm.max_localization_roll_pitch_error
            and error["pitch_deg"] < prm.max_localization_roll_pitch_error)


def run_localize(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
                 match: str | os.PathLike | None = None, overwrite: bool = False, workers: int = 0,
                 progress: bool = True, cluster=None) -> dict:
    """``vista localize``: LOC/loc.json from RUN_A, RUN_B and their match (searched into LOC/match when not given).

    ``cluster``: where that search's submap pairs run: None (``workers`` threads here), a spec such
    as "local:2" or "tcp://HOST:PORT" (opened once the runs are loaded, closed after the search),
    or an open executor (``vista_core.runtime.cluster.open_cluster``).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    a, b = load_run(run_a), load_run(run_b)
    with atomic_directory(out, overwrite) as tmp:
        if match is None:
            with executor_for(cluster, workers) as executor:
                run_match(run_a, run_b, tmp / "match", params, overwrite=True, workers=workers, progress=progress,
                          cluster=executor)
            found = load_match(tmp / "match")
            match_where = str((out / "match").resolve())
        else:
            found = load_match(match)
            match_where = str(Path(match).resolve())
            if found.info.get("params"):
                saved = from_dict(found.info["params"])
                params = saved.replace(localization=params.localization.to_dict(), evaluation=params.evaluation.to_dict())
        check_against_maps(found, len(a.map), len(b.map))
        loc = localize(found, a.map.mu, b.map.mu, a.map.cov, b.map.cov, params)
        info = {**loc.to_json(params.localization), "run_a": str(Path(run_a).resolve()),
                "run_b": str(Path(run_b).resolve()), "match": match_where,
                "s_max": params.search.min_correspondences, "params": to_dict(params)}
        atomic_write_text(tmp / "loc.json", json.dumps(info, indent=2) + "\n")
    return info


def load_localization(path: str | os.PathLike) -> dict:
    """A loc.json (or the LOC folder holding it), checked for the keys other tools read.

    A file written before T_ab was null for every non-answer hands its transform on as
    ``candidate_T_ab`` only: ``T_ab`` of the result is null unless the status is ``localized``."""
    path = Path(path)
    if path.is_dir():
        path = path / "loc.json"
    data = read_json(path, 1 << 26, lambda msg: LocalizationError(f"{path}: {msg}"))
    if not isinstance(data, dict) or data.get("status") not in STATUSES:
        raise LocalizationError(f"{path}: not a localisation (needs a status among {', '.join(STATUSES)})")
    for key in ("T_ab", "candidate_T_ab"):
        if data.get(key) is not None and json_matrix(data[key]) is None:
            raise LocalizationError(f"{path}: {key} must be a 4 x 4 nested list of finite numbers or null")
    if data["status"] != "localized" and data.get("T_ab") is not None:
        data = {**data, "T_ab": None, "candidate_T_ab": data.get("candidate_T_ab") or data["T_ab"]}
        data.pop("roll_pitch_yaw_deg", None)
    return data
