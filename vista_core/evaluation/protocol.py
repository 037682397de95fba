"""The paper's evaluation (§IV-B): precision/recall over S_max, recall at precision, map accuracy."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairSet, is_hypothesis, time_stats
from vista_core.data.geometry import roll_pitch_yaw
from vista_core.matching.registration import transform_error
from vista_core.params import EvaluationParams, VistaParams, from_dict
from vista_core.errors import VistaError
from vista_core.evaluation.landmarks import has_depth, landmark_accuracy
from vista_core.data.files import atomic_write_bytes, atomic_write_text
from vista_core.localization.answer import localization_error, localize, succeeded
from vista_core.mapping.runs import load_run
from vista_core.matching.match_files import check_against_maps, load_match


class EvaluationError(VistaError):
    """The evaluation cannot run (e.g. no ground truth); the message says what is missing."""


def world_points(points: np.ndarray, T_world_odom: np.ndarray) -> np.ndarray:
    return points @ T_world_odom[:3, :3].T + T_world_odom[:3, 3]


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def convex_hull(xy: np.ndarray) -> np.ndarray:
    """Convex hull of (N, 2) points, counter-clockwise, float64 (the footprints and submap extents of the protocol)."""
    h = cv2.convexHull(np.asarray(xy, np.float64).astype(np.float32))[:, 0, :].astype(float)
    return h[::-1] if len(h) >= 3 and _signed_area(h) < 0 else h


def _area(poly: np.ndarray) -> float:
    return abs(_signed_area(poly)) if len(poly) >= 3 else 0.0


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of two counter-clockwise convex polygons (Sutherland-Hodgman)."""
    out = subject
    for k in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[k], clip[(k + 1) % len(clip)]
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside (left of a->b)
        nxt = np.roll(out, -1, axis=0)
        side_n = np.roll(side, -1)
        pts = []
        for p, q, sp_, sq in zip(out, nxt, side, side_n):  # per hull vertex: a dozen or so
            if sp_ >= 0:
                pts.append(p)
            if (sp_ >= 0) != (sq >= 0):
                t = sp_ / (sp_ - sq)
                pts.append(p + t * (q - p))
        out = np.array(pts).reshape(-1, 2)
    return out


def footprint_iou(hulls_a: list[np.ndarray], hulls_b: list[np.ndarray], pairs_a: np.ndarray, pairs_b: np.ndarray) -> np.ndarray:
    """IoU of convex footprints for the listed pairs (boxes that do not touch are skipped)."""
    box_a = np.array([[h[:, 0].min(), h[:, 1].min(), h[:, 0].max(), h[:, 1].max()] for h in hulls_a]).reshape(-1, 4)
    box_b = np.array([[h[:, 0].min(), h[:, 1].min(), h[:, 0].max(), h[:, 1].max()] for h in hulls_b]).reshape(-1, 4)
    area_a = np.array([_area(h) for h in hulls_a])
    area_b = np.array([_area(h) for h in hulls_b])
    ba, bb = box_a[pairs_a], box_b[pairs_b]
    touch = (ba[:, 0] < bb[:, 2]) & (bb[:, 0] < ba[:, 2]) & (ba[:, 1] < bb[:, 3]) & (bb[:, 1] < ba[:, 3])
    iou = np.zeros(len(pairs_a))
    for k in np.flatnonzero(touch):  # only overlapping candidates, a small share of all pairs
        i, j = pairs_a[k], pairs_b[k]
        if area_a[i] <= 0 or area_b[j] <= 0:
            continue
        inter = _area(clip_convex(hulls_a[i], hulls_b[j]))
        union = area_a[i] + area_b[j] - inter
        iou[k] = inter / union if union > 0 else 0.0
    return iou


def pr_curve(size: np.ndarray, pruned: np.ndarray, correct: np.ndarray, relevant: np.ndarray) -> list[dict]:
    """Precision and recall for every S_max threshold, in S_max order (a hypothesis: |S| > S_max, not pruned).

    ``size`` is whatever strength the method thresholds: |S| for VISTA, RANSAC inliers for ORB.
    """
    n_rel = int(relevant.sum())
    pruned = np.asarray(pruned, bool)
    # beyond the largest pair that can be a hypothesis every point is empty (and pruned pairs' sizes do not matter)
    top = int(size[~pruned].max()) if (~pruned).any() else 0
    out = []
    for k in range(0, top + 1):
        hyp = is_hypothesis(size, pruned, k)
        n_hyp = int(hyp.sum())
        n_ok = int((hyp & correct).sum())
        precision = n_ok / n_hyp if n_hyp else 1.0
        recall = int((hyp & correct & relevant).sum()) / n_rel if n_rel else 0.0
        out.append({"s_max": k, "precision": precision, "recall": recall, "hypotheses": n_hyp})
    return out


def recall_at_precision(curve: list[dict], level: float) -> float:
    ok = [c["recall"] for c in curve if c["precision"] >= level - 1e-12 and c["hypotheses"] > 0]
    return max(ok) if ok else 0.0


def map_accuracy(landmarks_world: np.ndarray, objects_world: np.ndarray) -> dict:
    """Per ground-truth object its nearest landmark (horizontally)."""
    from scipy.spatial import cKDTree
    if len(landmarks_world) == 0 or len(objects_world) == 0:
        return {"rmse_xy_m": None, "rmse_m": None, "objects_within_0.2m_xy": 0.0, "objects": len(objects_world)}
    tree = cKDTree(landmarks_world[:, :2])
    dxy, idx = tree.query(objects_world[:, :2])
    d3 = np.linalg.norm(landmarks_world[idx] - objects_world, axis=1)
    near = dxy < 0.5
    return {"rmse_xy_m": float(np.sqrt(np.mean(dxy[near] ** 2))) if near.any() else None,
            "rmse_m": float(np.sqrt(np.mean(d3[near] ** 2))) if near.any() else None,
            "objects_within_0.2m_xy": float(np.mean(dxy < 0.2)),
            "objects": int(len(objects_world)), "objects_matched_within_0.5m": int(near.sum())}


def true_transform(seq_a, seq_b) -> np.ndarray:
    """T_AB from ground truth: B's odometry frame into A's."""
    return np.linalg.inv(seq_a.groundtruth.T_world_odom) @ seq_b.groundtruth.T_world_odom


RELEVANCE = ("hull_iou", "shared_objects", "center_distance")


def object_of_landmarks(points_world: np.ndarray, objects: np.ndarray, ids: np.ndarray, radius: float) -> np.ndarray:
    """Per landmark the id of the true object whose centre lies nearest within ``radius`` (0: none)."""
    from scipy.spatial import cKDTree
    if len(objects) == 0 or len(points_world) == 0:
        return np.zeros(len(points_world), np.int64)
    d, k = cKDTree(objects).query(points_world, distance_upper_bound=radius)
    return np.where(np.isfinite(d), ids[np.minimum(k, len(ids) - 1)], 0).astype(np.int64)


def _jaccard(members_a, members_b, obj_a: np.ndarray, obj_b: np.ndarray, sub_a: np.ndarray, sub_b: np.ndarray
             ) -> np.ndarray:
    """Per listed pair the Jaccard index of the two submaps' sets of true objects."""
    import scipy.sparse as sp

    def incidence(members, obj) -> sp.csr_matrix:
        rows = np.repeat(np.arange(len(members)), [len(m) for m in members])
        cols = obj[np.concatenate(members)] if members else np.zeros(0, np.int64)
        ok = cols > 0
        m = sp.csr_matrix((np.ones(int(ok.sum())), (rows[ok], cols[ok])), shape=(len(members), n_obj))
        m.data[:] = 1.0  # a set: duplicates (two landmarks of one object) count once
        m.sum_duplicates()
        m.data[:] = 1.0
        return m

    n_obj = int(max(obj_a.max(initial=0), obj_b.max(initial=0))) + 1
    ia, ib = incidence(members_a, obj_a), incidence(members_b, obj_b)
    inter = (ia @ ib.T).toarray()[sub_a, sub_b]
    na, nb = np.asarray(ia.sum(1)).ravel()[sub_a], np.asarray(ib.sum(1)).ravel()[sub_b]
    union = na + nb - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def pair_relevance(match, mu_a: np.ndarray, mu_b: np.ndarray, seq_a, seq_b, prm: EvaluationParams,
                   protocol: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per submap pair of ``match``: its overlap measure and whether it is relevant, under ``protocol``
    (default ``prm.relevance``). Needs no CLIPPER result.

    ``hull_iou``: IoU of the submaps' convex hulls in the world, relevant above θ_o (the paper);
    ``shared_objects``: Jaccard index of the true objects their landmarks stand for, relevant at θ_o or above;
    ``center_distance``: distance of the submaps' true centres (m), relevant below ``max_center_distance``.
    """
    protocol = protocol or prm.relevance
    if protocol not in RELEVANCE:
        raise EvaluationError(f"unknown relevance protocol {protocol!r} (known: {', '.join(RELEVANCE)})")
    Twa, Twb = seq_a.groundtruth.T_world_odom, seq_b.groundtruth.T_world_odom
    pa, pb = world_points(mu_a, Twa), world_points(mu_b, Twb)
    sa, sb, pairs = match.submaps_a, match.submaps_b, match.pairs
    if protocol == "hull_iou":
        hulls_a = [convex_hull(pa[m, :2]) for m in sa.members]
        hulls_b = [convex_hull(pb[m, :2]) for m in sb.members]
        iou = footprint_iou(hulls_a, hulls_b, pairs.sub_a, pairs.sub_b)
        return iou, iou > prm.overlap_threshold
    if protocol == "shared_objects":
        gt = seq_a.groundtruth
        obj_a = object_of_landmarks(pa, gt.centers(), gt.ids(), prm.object_match_distance)
        obj_b = object_of_landmarks(pb, seq_b.groundtruth.centers(), seq_b.groundtruth.ids(), prm.object_match_distance)
        jac = _jaccard(sa.members, sb.members, obj_a, obj_b, pairs.sub_a, pairs.sub_b)
        return jac, jac >= prm.overlap_threshold
    ca = np.concatenate([sa.centers, np.zeros((len(sa.centers), 1))], 1) @ Twa[:3, :3].T + Twa[:3, 3]
    cb = np.concatenate([sb.centers, np.zeros((len(sb.centers), 1))], 1) @ Twb[:3, :3].T + Twb[:3, 3]
    dist = np.linalg.norm((ca[pairs.sub_a] - cb[pairs.sub_b])[:, :2], axis=1)
    return dist, dist < prm.max_center_distance


def transform_errors(t_est: np.ndarray, t_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per transform of ``t_est`` (P, 4, 4): (|roll|, |pitch|, |yaw|) in degrees (P, 3) and translation (P,)
    of inv(t_true) @ T."""
    err = np.linalg.inv(t_true)[None] @ np.asarray(t_est, float).reshape(-1, 4, 4)
    return np.abs(np.degrees(roll_pitch_yaw(err[:, :3, :3]))), np.linalg.norm(err[:, :3, 3], axis=1)


def pair_correct(pairs: PairSet, t_true: np.ndarray, prm: EvaluationParams) -> np.ndarray:
    """Per pair: its T_AB lies within the error limits of the true one (pairs without a transform: no)."""
    rpy, trans = transform_errors(pairs.T_ab, t_true)
    ok = ((rpy[:, 0] < prm.max_roll_pitch_error) & (rpy[:, 1] < prm.max_roll_pitch_error)
          & (rpy[:, 2] < prm.max_yaw_error) & (trans < prm.max_translation_error))
    return ok & (pairs.size >= MIN_TRANSFORM_SIZE)


def pair_labels(match, mu_a: np.ndarray, mu_b: np.ndarray, seq_a, seq_b, prm: EvaluationParams
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per submap pair of ``match``: footprint IoU, relevant (IoU > θ_o), correct (T_AB within the error limits)."""
    check_against_maps(match, len(mu_a), len(mu_b))  # its indices address these maps
    iou, relevant = pair_relevance(match, mu_a, mu_b, seq_a, seq_b, prm)
    return iou, relevant, pair_correct(match.pairs, true_transform(seq_a, seq_b), prm)


def association_errors(mu_a: np.ndarray, mu_b: np.ndarray, assoc_a: np.ndarray, assoc_b: np.ndarray,
                       t_true: np.ndarray) -> np.ndarray:
    """Distance (m) between each associated landmark of A and its partner of B moved by the true T_AB."""
    pb = mu_b[assoc_b] @ t_true[:3, :3].T + t_true[:3, 3]
    return np.linalg.norm(mu_a[assoc_a] - pb, axis=1)


def summarize(pairs: PairSet, correct: np.ndarray, relevant: np.ndarray, s_max: int) -> dict:
    """Curve, recall at 100/90/80 % precision, and the counts at one S_max."""
    curve = pr_curve(pairs.size, pairs.pruned, correct, relevant)
    hyp = pairs.hypotheses(s_max)
    n_hyp = int(hyp.sum())
    return {"pr_curve": curve,
            "recall_at_precision": {str(int(100 * lv)): recall_at_precision(curve, lv) for lv in (1.0, 0.9, 0.8)},
            "hypotheses": n_hyp, "correct_hypotheses": int((hyp & correct).sum()),
            "precision": float((hyp & correct).sum() / n_hyp) if n_hyp else None,
            "recall": float((hyp & correct & relevant).sum() / relevant.sum()) if relevant.any() else None,
            "n_relevant": int(relevant.sum())}


def evaluate_localization(match, run_a, run_b, params: VistaParams, t_true: np.ndarray) -> dict:
    """The map-level answer of a search result and its error against the truth (see ``vista_core.localization.answer``)."""
    loc = localize(match, run_a.map.mu, run_b.map.mu, run_a.map.cov, run_b.map.cov, params)
    out = {"status": loc.status, "confidence": loc.confidence, "support": loc.support,
           "second_support": loc.second_support, "supporting_pairs": int(len(loc.supporting_pairs)),
           "associations": int(len(loc.associations)), "error": None, "success": False}
    if loc.candidate_T_ab is not None:  # the error of the strongest candidate; a success only when it is the answer
        err = localization_error(loc.candidate_T_ab, t_true, run_b.map.mu)
        out.update(error=err, success=loc.status == "localized" and succeeded(err, params.evaluation))
    return out


def landmark_accuracies(run_a, run_b, seq_a, seq_b) -> dict | None:
    """Depth accuracy and calibration of both maps' landmarks when both sequences have depth images, else None."""
    if not (has_depth(seq_a) and has_depth(seq_b)):
        return None
    return {"a": landmark_accuracy(run_a, seq_a), "b": landmark_accuracy(run_b, seq_b)}


def evaluate(match, run_a, run_b, prm: EvaluationParams, params: VistaParams | None = None) -> dict:
    """The evaluation JSON of a search result between two runs with ground truth.

    With ``params`` (the search's, with their localisation section) it also reports the map-level
    answer (``localization``): status, support, and its error against the truth. When both
    sequences have depth images, ``landmark_accuracy`` (``vista_core.evaluation.landmarks``); when
    they have depth but no groundtruth.json, that is all it reports.
    """
    return evaluate_labelled(match, run_a, run_b, prm, params)[0]


def evaluate_labelled(match, run_a, run_b, prm: EvaluationParams, params: VistaParams | None = None
                      ) -> tuple[dict, dict[str, np.ndarray]]:
    """``evaluate``'s JSON and the per-pair labels behind it: ``correct`` and ``relevant_PROTOCOL`` for
    every relevance protocol (boolean arrays over ``match.pairs``)."""
    check_against_maps(match, len(run_a.map), len(run_b.map))  # before the sequences are read
    seq_a, seq_b = run_a.sequence(), run_b.sequence()
    depth = landmark_accuracies(run_a, run_b, seq_a, seq_b)
    if (seq_a.groundtruth is None or seq_b.groundtruth is None) and depth is not None:
        # real imagery: depth images but no object boxes, so no precision/recall, only the landmarks
        return {"landmarks": {"a": len(run_a.map), "b": len(run_b.map)}, "landmark_accuracy": depth,
                "map_bytes": {"a": run_a.info.get("map_bytes"), "b": run_b.info.get("map_bytes")}}
    for run, seq in ((run_a, seq_a), (run_b, seq_b)):
        if seq.groundtruth is None:
            raise EvaluationError(f"{seq.root / 'groundtruth.json'}: missing; the evaluation needs ground truth "
                                  f"for both runs (run {run.root})")
    Twa, Twb = seq_a.groundtruth.T_world_odom, seq_b.groundtruth.T_world_odom
    pa, pb = world_points(run_a.map.mu, Twa), world_points(run_b.map.mu, Twb)
    iou, relevant, correct = pair_labels(match, run_a.map.mu, run_b.map.mu, seq_a, seq_b, prm)
    p = match.pairs
    curve = pr_curve(p.size, p.pruned, correct, relevant)
    protocols = {}
    labels = {"correct": correct}
    for protocol in RELEVANCE:
        rel = relevant if protocol == prm.relevance else \
            pair_relevance(match, run_a.map.mu, run_b.map.mu, seq_a, seq_b, prm, protocol)[1]
        labels[f"relevant_{protocol}"] = rel
        c = curve if protocol == prm.relevance else pr_curve(p.size, p.pruned, correct, rel)
        protocols[protocol] = {"n_relevant": int(rel.sum()),
                               "recall_at_precision": {str(int(100 * lv)): recall_at_precision(c, lv)
                                                       for lv in (1.0, 0.9, 0.8)}}
    out = {
        "recall_at_precision": {str(int(100 * lv)): recall_at_precision(curve, lv) for lv in (1.0, 0.9, 0.8)},
        "relevance": prm.relevance, "protocols": protocols,
        "pr_curve": curve,
        "n_pairs": int(len(iou)), "n_relevant": int(relevant.sum()),
        "n_correct": int(correct.sum()),
        "time_per_pair_ms": time_stats(p.seconds),
        "map_bytes": {"a": run_a.info.get("map_bytes"), "b": run_b.info.get("map_bytes")},
        "landmarks": {"a": len(run_a.map), "b": len(run_b.map)},
        "map_accuracy": {"a": map_accuracy(pa, seq_a.groundtruth.centers()),
                         "b": map_accuracy(pb, seq_b.groundtruth.centers())},
        "submaps": {"a": len(match.submaps_a), "b": len(match.submaps_b)},
    }
    if depth is not None:
        out["landmark_accuracy"] = depth
    if params is not None:
        out["localization"] = evaluate_localization(match, run_a, run_b, params.replace(evaluation=prm.to_dict()),
                                                    true_transform(seq_a, seq_b))
    return out, labels


def pr_points(curve: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recall, precision, S_max) of a curve's points that have hypotheses, in S_max order: what the plots draw."""
    pts = [c for c in curve if c["hypotheses"] > 0]
    return (np.array([c["recall"] for c in pts], float), np.array([c["precision"] for c in pts], float),
            np.array([c["s_max"] for c in pts], np.int64))


def plot_pr_curves(curves: dict[str, list[dict]], path: str | os.PathLike, title: str = "",
                   annotate: bool = False) -> None:
    """Precision-recall curves (label -> pr_curve) in one PNG; ``annotate`` marks S_max values."""
    import io
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 4), dpi=110)
    for label, curve in curves.items():
        rec, prec, s_max = pr_points(curve)
        ax.plot(rec, prec, "o-", ms=2 if len(curves) > 1 else 3, label=label)
        if annotate:
            for k in range(0, len(rec), max(1, len(rec) // 8)):
                ax.annotate(str(s_max[k]), (rec[k], prec[k]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def plot_pr(result: dict, path: str | os.PathLike, title: str = "") -> None:
    """The precision-recall curve of one evaluation as a PNG."""
    r = result["recall_at_precision"]
    plot_pr_curves({"VISTA": result["pr_curve"]}, path,
                   title or f"R@100 {r['100']:.2f}  R@90 {r['90']:.2f}  R@80 {r['80']:.2f}", annotate=True)


def run_evaluate(match_path: str | os.PathLike, json_path=None, plot_path=None,
                 params: VistaParams | None = None) -> dict:
    """``vista evaluate``: evaluate MATCH against the ground truth of its two runs."""
    match = load_match(match_path)
    prm = params if params is not None else from_dict(match.info.get("params", {}))
    run_a, run_b = load_run(match.info["run_a"]), load_run(match.info["run_b"])
    result = evaluate(match, run_a, run_b, prm.evaluation, prm)
    if json_path:
        atomic_write_text(json_path, json.dumps(result, indent=2) + "\n")
    if plot_path:
        plot_pr(result, plot_path, f"{Path(match.info['run_a']).name} vs {Path(match.info['run_b']).name}")
    return result
