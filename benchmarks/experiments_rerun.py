"""The simulator experiments rerun after the triangulation change, against the previous round's tables; writes JSON.

    python benchmarks/experiments_rerun.py [--results DIR_OR_FILE ...] [--markdown] [--previous-code SRC]
                                           [--out benchmarks/results/experiments_rerun.json]

Reads DIR/results-highbay.json and DIR/results-seasons.json, written by
``vista experiment highbay --out DIR --seeds 3`` and ``vista experiment seasons --out DIR --seeds 2``
(docs/RESULTS.md's commands), and every flight's DIR/runs/*/run.json. Compares per experiment,
condition and method the map-level answers (``vista localize``: successes or false localisations,
localised / ambiguous, median T_AB error) and R@100/90/80 (hull IoU, pooled over the flight pairs)
with the previous round's figures (PREVIOUS_* below). Issue 19's criterion: the map-level answers
do not get worse (no fewer successes, no more false localisations) and R@90 stays within
R90_TOLERANCE points. ``--markdown`` prints the comparison as docs/RESULTS.md's table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import _common

from vista_core.experiments.model import METHOD_LABELS

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ("highbay", "seasons")
R90_TOLERANCE = 2.0  # points of R@90 the rerun may lose (issue 19, Done when)
PREVIOUS_FLIGHT_PAIRS = {"highbay": 3, "seasons": 2}  # --seeds of the previous round

# The previous round's figures, transcribed once from the tables of docs/RESULTS.md at commit 17fcaf3
# ("Tables and curves, as vista experiment wrote them"; made by commit b852c96's code: the ray-spread
# gate mapping.min_parallax = 2 deg, a fixed centroid sigma of 2 px), the paper's rows left out.
# (experiment, condition, method): (successes, or false localisations where the maps do not overlap,
#  flight pairs, localised, ambiguous, median error (m, deg) or None)
PREVIOUS_LOCALIZATION = {
    ('highbay', 'highbay-1 nadir/nadir', 'vista'): (3, 3, 3, 0, (0.064, 0.72)),
    ('highbay', 'highbay-1 nadir/nadir', 'vista-prefilter'): (3, 3, 3, 0, (0.062, 0.75)),
    ('highbay', 'highbay-1 nadir/nadir', 'sos-match'): (3, 3, 3, 0, (0.062, 0.66)),
    ('highbay', 'highbay-1 nadir/oblique', 'vista'): (3, 3, 3, 0, (0.047, 0.33)),
    ('highbay', 'highbay-1 nadir/oblique', 'vista-prefilter'): (1, 3, 1, 1, (0.071, 0.15)),
    ('highbay', 'highbay-1 nadir/oblique', 'sos-match'): (3, 3, 3, 0, (0.053, 0.22)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'vista'): (3, 3, 3, 0, (0.05, 0.63)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'vista-prefilter'): (2, 3, 2, 0, (0.058, 0.32)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'sos-match'): (3, 3, 3, 0, (0.053, 0.22)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames, grid on the frame', 'vista'): (3, 3, 3, 0, (0.042, 0.35)),
    ('highbay', 'highbay-1, maps that do not overlap', 'vista'): (0, 3, 0, 3, None),
    ('highbay', 'highbay-1, maps that do not overlap', 'vista-prefilter'): (0, 3, 0, 0, None),
    ('highbay', 'highbay-1, maps that do not overlap', 'sos-match'): (1, 3, 1, 1, (0.985, 7.81)),
    ('seasons', 'summer-1 vs summer-2', 'vista'): (2, 2, 2, 0, (0.819, 0.83)),
    ('seasons', 'summer-1 vs summer-2', 'vista-size'): (2, 2, 2, 0, (0.85, 0.68)),
    ('seasons', 'summer-1 vs summer-2', 'vista-prefilter'): (2, 2, 2, 0, (0.735, 0.68)),
    ('seasons', 'summer-1 vs summer-2', 'id-order'): (2, 2, 2, 0, (0.782, 0.66)),
    ('seasons', 'summer-1 vs summer-2', 'sos-match'): (2, 2, 2, 0, (0.82, 0.67)),
    ('seasons', 'winter-1 vs winter-2', 'vista'): (2, 2, 2, 0, (0.732, 0.31)),
    ('seasons', 'winter-1 vs winter-2', 'vista-size'): (2, 2, 2, 0, (0.779, 0.3)),
    ('seasons', 'winter-1 vs winter-2', 'vista-prefilter'): (2, 2, 2, 0, (0.675, 0.33)),
    ('seasons', 'winter-1 vs winter-2', 'id-order'): (2, 2, 2, 0, (0.818, 0.31)),
    ('seasons', 'winter-1 vs winter-2', 'sos-match'): (2, 2, 2, 0, (0.796, 0.33)),
    ('seasons', 'early-spring vs late-spring', 'vista'): (2, 2, 2, 0, (0.529, 0.18)),
    ('seasons', 'early-spring vs late-spring', 'vista-size'): (2, 2, 2, 0, (0.493, 0.26)),
    ('seasons', 'early-spring vs late-spring', 'vista-prefilter'): (2, 2, 2, 0, (0.451, 0.19)),
    ('seasons', 'early-spring vs late-spring', 'id-order'): (2, 2, 2, 0, (0.499, 0.13)),
    ('seasons', 'early-spring vs late-spring', 'sos-match'): (2, 2, 2, 0, (0.543, 0.24)),
    ('seasons', 'late-spring vs summer-2', 'vista'): (2, 2, 2, 0, (0.884, 0.47)),
    ('seasons', 'late-spring vs summer-2', 'vista-size'): (2, 2, 2, 0, (0.952, 0.57)),
    ('seasons', 'late-spring vs summer-2', 'vista-prefilter'): (2, 2, 2, 0, (0.819, 0.51)),
    ('seasons', 'late-spring vs summer-2', 'id-order'): (2, 2, 2, 0, (0.979, 0.54)),
    ('seasons', 'late-spring vs summer-2', 'sos-match'): (2, 2, 2, 0, (0.975, 0.61)),
    ('seasons', 'forest, maps that do not overlap', 'vista'): (0, 2, 0, 0, None),
    ('seasons', 'forest, maps that do not overlap', 'vista-prefilter'): (0, 2, 0, 0, None),
    ('seasons', 'forest, maps that do not overlap', 'sos-match'): (0, 2, 0, 0, None),
}
# (experiment, condition, method): (R@100, R@90, R@80 in %, relevant pairs (hull IoU),
#  (R@90, relevant) shared objects, (R@90, relevant) centre distance, (correct, k) of the ten strongest)
PREVIOUS_RECALL = {
    ('highbay', 'highbay-1 nadir/nadir', 'vista'): (94.1, 97.1, 97.1, 34, (100.0, 18), (23.9, 557), (30, 30)),
    ('highbay', 'highbay-1 nadir/nadir', 'vista-prefilter'): (82.4, 85.3, 85.3, 34, (94.4, 18), (11.8, 557), (30, 30)),
    ('highbay', 'highbay-1 nadir/nadir', 'sos-match'): (77.9, 79.1, 79.1, 263, (0.0, 0), (67.1, 483), (30, 30)),
    ('highbay', 'highbay-1 nadir/nadir', 'orb'): (100.0, 100.0, 100.0, 264, None, None, None),
    ('highbay', 'highbay-1 nadir/oblique', 'vista'): (33.3, 33.3, 33.3, 6, (0.0, 1), (1.4, 559), (17, 30)),
    ('highbay', 'highbay-1 nadir/oblique', 'vista-prefilter'): (16.7, 16.7, 16.7, 6, (0.0, 1), (0.5, 559), (5, 30)),
    ('highbay', 'highbay-1 nadir/oblique', 'sos-match'): (22.2, 22.2, 22.2, 18, (0.0, 0), (18.0, 289), (30, 30)),
    ('highbay', 'highbay-1 nadir/oblique', 'orb'): (0.0, 0.0, 0.0, 0, None, None, None),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'vista'): (100.0, 100.0, 100.0, 1, (100.0, 1), (1.3, 547), (20, 30)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'vista-prefilter'): (100.0, 100.0, 100.0, 1, (100.0, 1), (0.5, 547), (11, 30)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'sos-match'): (22.2, 22.2, 22.2, 18, (0.0, 0), (18.0, 289), (30, 30)),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames', 'orb'): (0.0, 0.0, 0.0, 0, None, None, None),
    ('highbay', 'highbay-1 nadir/oblique, takeoff frames, grid on the frame', 'vista'): (18.2, 27.3, 27.3, 22, (100.0, 1), (6.4, 472), (26, 30)),
    ('seasons', 'summer-1 vs summer-2', 'vista'): (28.6, 28.6, 28.6, 7, (0.0, 0), (17.7, 113), (20, 20)),
    ('seasons', 'summer-1 vs summer-2', 'vista-size'): (42.9, 42.9, 42.9, 7, (0.0, 0), (28.3, 113), (20, 20)),
    ('seasons', 'summer-1 vs summer-2', 'vista-prefilter'): (28.6, 28.6, 28.6, 7, (0.0, 0), (14.2, 113), (19, 20)),
    ('seasons', 'summer-1 vs summer-2', 'id-order'): (53.3, 60.0, 60.0, 30, (0.0, 0), (44.3, 70), (20, 20)),
    ('seasons', 'summer-1 vs summer-2', 'sos-match'): (63.3, 63.3, 63.3, 30, (0.0, 0), (54.3, 70), (20, 20)),
    ('seasons', 'summer-1 vs summer-2', 'orb'): (6.2, 7.5, 8.8, 80, None, None, None),
    ('seasons', 'winter-1 vs winter-2', 'vista'): (88.9, 88.9, 88.9, 9, (100.0, 1), (28.1, 114), (20, 20)),
    ('seasons', 'winter-1 vs winter-2', 'vista-size'): (100.0, 100.0, 100.0, 9, (100.0, 1), (43.0, 114), (20, 20)),
    ('seasons', 'winter-1 vs winter-2', 'vista-prefilter'): (77.8, 77.8, 77.8, 9, (100.0, 1), (25.4, 114), (20, 20)),
    ('seasons', 'winter-1 vs winter-2', 'id-order'): (60.3, 60.3, 63.8, 58, (0.0, 0), (38.6, 132), (20, 20)),
    ('seasons', 'winter-1 vs winter-2', 'sos-match'): (77.6, 79.3, 79.3, 58, (0.0, 0), (63.6, 132), (20, 20)),
    ('seasons', 'winter-1 vs winter-2', 'orb'): (7.5, 18.8, 23.8, 80, None, None, None),
    ('seasons', 'early-spring vs late-spring', 'vista'): (100.0, 100.0, 100.0, 3, (0.0, 0), (9.2, 131), (17, 20)),
    ('seasons', 'early-spring vs late-spring', 'vista-size'): (100.0, 100.0, 100.0, 3, (0.0, 0), (21.4, 131), (20, 20)),
    ('seasons', 'early-spring vs late-spring', 'vista-prefilter'): (33.3, 33.3, 33.3, 3, (0.0, 0), (4.6, 131), (13, 20)),
    ('seasons', 'early-spring vs late-spring', 'id-order'): (27.3, 36.4, 36.4, 22, (0.0, 0), (35.2, 54), (20, 20)),
    ('seasons', 'early-spring vs late-spring', 'sos-match'): (59.1, 59.1, 63.6, 22, (0.0, 0), (59.3, 54), (20, 20)),
    ('seasons', 'early-spring vs late-spring', 'orb'): (1.2, 1.2, 1.2, 80, None, None, None),
    ('seasons', 'late-spring vs summer-2', 'vista'): (66.7, 66.7, 66.7, 3, (0.0, 0), (10.6, 142), (19, 20)),
    ('seasons', 'late-spring vs summer-2', 'vista-size'): (100.0, 100.0, 100.0, 3, (0.0, 0), (23.9, 142), (20, 20)),
    ('seasons', 'late-spring vs summer-2', 'vista-prefilter'): (66.7, 66.7, 66.7, 3, (0.0, 0), (6.3, 142), (14, 20)),
    ('seasons', 'late-spring vs summer-2', 'id-order'): (68.8, 68.8, 68.8, 32, (0.0, 0), (49.3, 75), (20, 20)),
    ('seasons', 'late-spring vs summer-2', 'sos-match'): (87.5, 87.5, 87.5, 32, (0.0, 0), (69.3, 75), (20, 20)),
    ('seasons', 'late-spring vs summer-2', 'orb'): (3.8, 3.8, 6.2, 80, None, None, None),
}


def _pct(v: float | None) -> float | None:
    return None if v is None else round(100.0 * v, 1)


def load_results(paths: list[Path]) -> list[tuple[Path, dict]]:
    """Every results file among ``paths``: a results-NAME.json itself, or a folder holding such files."""
    files = []
    for p in paths:
        if p.is_dir():
            files += sorted(p.glob("results-*.json"))
        elif p.is_file():
            files.append(p)
        else:
            raise SystemExit(f"{p}: no such file or folder (run vista experiment --out there first)")
    out = []
    for path in files:
        try:
            res = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SystemExit(f"{path}: not a results file ({exc})") from None
        if not isinstance(res, dict) or not isinstance(res.get("conditions"), dict):
            raise SystemExit(f"{path}: not a results file (no conditions)")
        if res.get("experiment") in EXPERIMENTS:
            out.append((path, res))
    return out


def _pick(results: list[tuple[Path, dict]], exp: str, cond: str, method: str) -> tuple[Path | None, dict | None, dict | None]:
    """The rerun's row with the most flight pairs among the results files (the first on a tie)."""
    best: tuple[Path | None, dict | None, dict | None] = (None, None, None)
    for path, res in results:
        c = res["conditions"].get(cond) if res["experiment"] == exp else None
        row = None if c is None else c["methods"].get(method)
        if row is not None and (best[2] is None or row["flight_pairs"] > best[2]["flight_pairs"]):
            best = (path, c, row)
    return best


def compare_localization(key: tuple, new: dict | None, overlapping: bool) -> dict:
    """One row's map-level answers before and after, and whether they held (no fewer successes, no more false)."""
    ok, n, localized, ambiguous, err = PREVIOUS_LOCALIZATION[key]
    count = "success" if overlapping else "false"
    before = {count: ok, "n": n, "localized": localized, "ambiguous": ambiguous,
              "median_error_m": None if err is None else err[0], "median_error_deg": None if err is None else err[1]}
    if new is None:
        return {"before": before, "after": None, "held": None}
    loc = new["localization"]
    after_count = loc["success"] if overlapping else loc["localized"]
    after = {count: after_count, "n": loc["n"], "localized": loc["localized"], "ambiguous": loc["ambiguous"],
             "median_error_m": loc["median_translation_error_m"], "median_error_deg": loc["median_yaw_error_deg"],
             "per_flight_pair": [{"status": p["localization"]["status"], "success": p["localization"]["success"],
                                  "error": p["localization"]["error"]} for p in new["per_pair"]]}
    if loc["n"] == n:
        held = after_count >= ok if overlapping else after_count <= ok
        unchanged = (after_count, loc["localized"], loc["ambiguous"]) == (ok, localized, ambiguous)
    else:  # fewer flight pairs: each pair's previous answer is known only when every pair had the same one
        same = {"success": ok == n, "localized": localized == n, "ambiguous": ambiguous == n,
                "not_localized": localized == ambiguous == 0}
        status = [p["status"] for p in after["per_flight_pair"]]
        if overlapping and same["success"]:
            held = after_count == loc["n"]
        elif not overlapping and ok == 0:
            held = after_count == 0
        else:
            held = None
        was = next((k for k in ("localized", "ambiguous", "not_localized") if same[k]), None)
        unchanged = None if was is None else all(st == was for st in status) and (not overlapping or held)
    return {"before": before, "after": after, "flight_pairs": [loc["n"], n], "held": held, "unchanged": unchanged}


def compare_recall(key: tuple, new: dict | None) -> dict:
    """One row's R@100/90/80 (hull IoU) before and after, and whether R@90 stayed within R90_TOLERANCE points."""
    r100, r90, r80, rel, shared, centre, top = PREVIOUS_RECALL[key]
    before = {"R@100": r100, "R@90": r90, "R@80": r80, "relevant": rel,
              "R@90_shared_objects": shared, "R@90_centre_distance": centre, "top10_correct": top}
    if new is None:
        return {"before": before, "after": None, "held": None}
    pooled = new["pooled"]
    rec = pooled["hull_iou"]["recall"]
    after = {"R@100": _pct(rec["100"]), "R@90": _pct(rec["90"]), "R@80": _pct(rec["80"]),
             "relevant": pooled["hull_iou"]["n_relevant"]}
    for protocol, field in (("shared_objects", "R@90_shared_objects"), ("center_distance", "R@90_centre_distance")):
        after[field] = [_pct(pooled[protocol]["recall"]["90"]), pooled[protocol]["n_relevant"]] \
            if protocol in pooled else None
    top_new = new.get("top")
    after["top10_correct"] = None if not top_new else [top_new["correct"], top_new["k"]]
    delta = None if after["R@90"] is None or r90 is None else round(after["R@90"] - r90, 1)
    n_before = PREVIOUS_FLIGHT_PAIRS[key[0]]
    # on fewer flight pairs than before the pooled recall is another measurement: shown, not graded
    held = None if new["flight_pairs"] != n_before else (delta is not None and delta >= -R90_TOLERANCE)
    return {"before": before, "after": after, "R@90_delta": delta, "flight_pairs": [new["flight_pairs"], n_before],
            "held": held}


def compare(results: list[tuple[Path, dict]]) -> list[dict]:
    """Every row of the previous round's tables beside the rerun's figures (after None: not rerun)."""
    rows = []
    for key in dict.fromkeys([*PREVIOUS_LOCALIZATION, *PREVIOUS_RECALL]):
        exp, cond, method = key
        path, c, new = _pick(results, exp, cond, method)
        overlapping = c["overlapping"] if c is not None else "do not overlap" not in cond
        row = {"experiment": exp, "condition": cond, "method": method, "label": METHOD_LABELS[method],
               "overlapping": overlapping, "source": None if path is None else str(path),
               "flight_pairs": None if new is None else new["flight_pairs"]}
        if key in PREVIOUS_LOCALIZATION:
            row["localization"] = compare_localization(key, new, overlapping)
        if key in PREVIOUS_RECALL:
            row["recall"] = compare_recall(key, new)
        rows.append(row)
    return rows


def maps(runs: Path) -> list[dict]:
    """Every flight's map in the experiments' runs folder: landmarks, tracks, what triangulation dropped and why."""
    out = []
    for run_json in sorted(runs.glob("*/run.json")):
        try:
            info = json.loads(run_json.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SystemExit(f"{run_json}: not a run file ({exc})") from None
        tri = info.get("triangulation", {})
        out.append({"run": run_json.parent.name, "tracks": info.get("tracks"), "landmarks": info.get("landmarks"),
                    "dropped": tri.get("dropped", info.get("discarded")), "kept_parallax_deg": tri.get("kept_parallax_deg"),
                    "sequence_pixel_sigma": tri.get("sequence_pixel_sigma"),
                    "pose_warped_frames": info.get("tracking_timing", {}).get("pose_warped_frames"),
                    "mapping": info.get("params", {}).get("mapping")})
    return out


# run with the previous round's code on PYTHONPATH: its landmarks of each run's own tracks, into OUT/NAME.npz
_PREVIOUS_TRIANGULATION = """
import json, sys
from pathlib import Path
import numpy as np
from vista_core.data.sequence import load_sequence
from vista_core.frontend import tracks as tracks_mod
from vista_core.mapping.runs import build_map
from vista_core.params import from_dict
out = Path(sys.argv[1])
for run in sys.argv[2:]:
    info = json.loads((Path(run) / "run.json").read_text(encoding="utf-8"))
    seq = load_sequence(info["sequence"])
    tracks = tracks_mod.load(Path(run) / "tracks.npz", len(seq.poses))
    mapping = {k: v for k, v in info["params"]["mapping"].items() if k in ("min_detections", "chi2_quantile",
                                                                          "max_iterations")}
    lm, stats = build_map(seq, tracks, from_dict({"mapping": mapping}), workers=1)
    np.savez(out / (Path(run).name + ".npz"), track=lm.track, mu=lm.mu, cov=lm.cov)
    (out / (Path(run).name + ".json")).write_text(json.dumps(stats["discarded"]), encoding="utf-8")
"""


def previous_triangulation(runs: list[Path], code: Path) -> dict[str, dict]:
    """Each run's tracks triangulated by the previous round's code in \`\`code\`\`, beside the run's own map."""
    import numpy as np
    from scipy.spatial import cKDTree

    from vista_core.mapping.runs import load_run
    from vista_core.mapping.triangulation import subtended_angle
    if not (code / "vista_core" / "mapping" / "triangulation.py").is_file():
        raise SystemExit(f"{code}: no vista_core/mapping/triangulation.py (extract git archive 259332a vista_core there)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "PYTHONPATH": str(code)}
        subprocess.run([sys.executable, "-c", _PREVIOUS_TRIANGULATION, tmp, *map(str, runs)], check=True, env=env,
                       cwd=tmp)
        for run_dir in runs:
            run = load_run(run_dir)
            seq = run.sequence()
            with np.load(Path(tmp) / f"{run_dir.name}.npz") as z:
                old = {k: z[k] for k in z.files}
            m = run.map
            common, i_old, i_new = np.intersect1d(old["track"], m.track, return_indices=True)
            sig_old = np.sqrt(np.linalg.eigvalsh(old["cov"][i_old])[:, -1])
            sig_new = np.sqrt(np.linalg.eigvalsh(m.cov[i_new])[:, -1])
            ratio = sig_new / sig_old
            T = seq.groundtruth.T_world_odom
            tree = cKDTree(seq.groundtruth.centers())
            tracks = run.tracks()
            only = []
            for name, source, ids in (("new", m, np.setdiff1d(m.track, old["track"])),
                                      ("old", None, np.setdiff1d(old["track"], m.track))):
                for tid in ids:
                    mu = m.mu[m.track == tid][0] if source is not None else old["mu"][old["track"] == tid][0]
                    cov = m.cov[m.track == tid][0] if source is not None else old["cov"][old["track"] == tid][0]
                    frames, _ = tracks.detections(int(np.flatnonzero(tracks.track_id == tid)[0]))
                    only.append({"kept_by": name, "track": int(tid), "detections": int(len(frames)),
                                 "parallax_deg": round(float(subtended_angle(seq.poses[frames, :3, 3], mu)), 2),
                                 "sigma_max_m": round(float(np.sqrt(np.linalg.eigvalsh(cov)[-1])), 3),
                                 "nearest_object_m": round(float(tree.query(T[:3, :3] @ mu + T[:3, 3])[0]), 3)})
            out[run_dir.name] = {
                "landmarks_previous": int(len(old["track"])), "landmarks_now": len(m), "common": int(len(common)),
                "previous_dropped": json.loads((Path(tmp) / f"{run_dir.name}.json").read_text(encoding="utf-8")),
                "max_position_change_m": float(np.linalg.norm(old["mu"][i_old] - m.mu[i_new], axis=1).max())
                if len(common) else None,
                "sigma_max_ratio_now_over_previous": {"median": float(np.median(ratio)), "max": float(ratio.max()),
                                                      "share_larger_1pct": float(np.mean(ratio > 1.01))}
                if len(common) else None,
                "kept_by_one_only": only}
    return out


def _tally(parts: list[dict]) -> dict:
    """Rows held, missed, rerun but not graded (fewer flight pairs), and not rerun."""
    run = [x for x in parts if x["after"] is not None]
    return {"rows": len(parts), "held": sum(1 for x in run if x["held"] is True),
            "missed": sum(1 for x in run if x["held"] is False), "not_graded": sum(1 for x in run if x["held"] is None),
            "not_rerun": len(parts) - len(run)}


def summary(rows: list[dict]) -> dict:
    """Per experiment (and for VISTA's own rows): the answers' and R@90's tallies, the rows missed, the verdict
    (met: every row rerun and held; missed: some row missed; null: not every row graded yet)."""
    out = {}
    for exp in EXPERIMENTS:
        for scope, mine in ((exp, [r for r in rows if r["experiment"] == exp]),
                            (f"{exp}, VISTA", [r for r in rows if r["experiment"] == exp and r["method"] == "vista"])):
            answers = _tally([r["localization"] for r in mine if "localization" in r])
            recall = _tally([r["recall"] for r in mine if "recall" in r])
            missed = [f"{r['condition']} / {r['label']}: {k}" for r in mine for k in ("localization", "recall")
                      if k in r and r[k]["held"] is False]
            complete = all(t["held"] == t["rows"] for t in (answers, recall))
            out[scope] = {"answers": answers, "r90": recall, "missed": missed,
                          "met": False if missed else (True if complete else None)}
    return out


def _answer(x: dict | None, overlapping: bool) -> str:
    if x is None:
        return "not rerun"
    count = "success" if overlapping else "false"
    err = "" if x["median_error_m"] is None else f", {x['median_error_m']:.3f} m {x['median_error_deg']:.2f}°"
    head = f"{x[count]}/{x['n']}" if overlapping else f"{x[count]}/{x['n']} false"
    return f"{head} ({x['localized']} / {x['ambiguous']}{err})"


def _rec(x: dict | None) -> str:
    if x is None:
        return "not rerun"
    cells = ["–" if x[k] is None else f"{x[k]:.1f}" for k in ("R@100", "R@90", "R@80")]
    return f"{' / '.join(cells)} ({x['relevant']})"


def markdown(rows: list[dict]) -> str:
    """The rerun rows as a Markdown table: answers and R@100/90/80 before and after, and the verdict."""
    lines = ["| experiment | condition | method | answer before | answer after | R@100 / 90 / 80 (relevant) before "
             "| after | R@90 Δ | held |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        loc, rec = r.get("localization"), r.get("recall")
        parts = [x for x in (loc, rec) if x is not None and x["after"] is not None]
        if not parts:
            continue
        held = [x["held"] for x in parts]
        verdict = "**no**" if False in held else "yes" if all(h is True for h in held) else \
            "answer yes, R@90 not graded" if held[0] is True else "not graded"
        if r["flight_pairs"] != PREVIOUS_FLIGHT_PAIRS[r["experiment"]]:
            verdict += f" ({r['flight_pairs']} of {PREVIOUS_FLIGHT_PAIRS[r['experiment']]} flight pairs)"
        delta = "–" if rec is None or rec.get("R@90_delta") is None else f"{rec['R@90_delta']:+.1f}"
        lines.append(f"| {r['experiment']} | {r['condition']} | {r['label']} | "
                     f"{'–' if loc is None else _answer(loc['before'], r['overlapping'])} | "
                     f"{'–' if loc is None else _answer(loc['after'], r['overlapping'])} | "
                     f"{'–' if rec is None else _rec(rec['before'])} | {'–' if rec is None else _rec(rec['after'])} | "
                     f"{delta} | {verdict} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", type=Path, nargs="+", default=[Path("/tmp/exp-rerun/sim")],
                    help="the experiments' --out folders or results-NAME.json files; per row the one with the "
                         "most flight pairs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "experiments_rerun.json")
    ap.add_argument("--markdown", action="store_true", help="also print the comparison as a Markdown table")
    ap.add_argument("--control", type=Path, nargs="*", default=[],
                    help="results-NAME.json of a control (e.g. the same search on maps with the previous round's "
                         "landmarks): its rows are stored beside the comparison, not graded")
    ap.add_argument("--previous-code", type=Path, help="the previous round's vista_core (git archive 259332a "
                                                       "vista_core, extracted): triangulate the rerun's tracks with it")
    args = ap.parse_args()
    results = load_results(args.results)
    rows = compare(results)
    out = {"command": _common.command(), "machine": _common.machine(), "results": [str(p) for p, _ in results],
           "previous": "docs/RESULTS.md at commit 17fcaf3 (tables of b852c96's run)",
           "criterion": f"map-level answers no worse (successes >= before, false localisations <= before) and "
                        f"R@90 (hull IoU, pooled) >= before - {R90_TOLERANCE} points, on every row",
           "runs": {str(p): {"experiment": r["experiment"], "seeds": r["seeds"], "wall_s": r.get("wall_s"),
                             "methods": sorted({m for c in r["conditions"].values() for m in c["methods"]}),
                             "pending": r.get("pending", [])} for p, r in results},
           "summary": summary(rows), "rows": rows,
           "maps": [m for runs in dict.fromkeys((p.parent / "runs").resolve() for p, _ in results) for m in maps(runs)]}
    if args.control:
        out["control"] = {str(p): {"conditions": {c: {m: {"localization": r.get("localization"),
                                                         "pooled": r["pooled"], "top": r.get("top"),
                                                         "per_pair": r["per_pair"]} for m, r in v["methods"].items()}
                                                 for c, v in res["conditions"].items()}, "seeds": res["seeds"]}
                          for p, res in load_results(args.control)}
    if args.previous_code is not None:
        runs = sorted({(Path(p).parent / "runs" / m["run"]).resolve() for p, _ in results for m in maps(Path(p).parent / "runs")})
        out["previous_triangulation"] = {"code": str(args.previous_code), "runs": previous_triangulation(runs, args.previous_code)}
    _common.write_json(args.out, out)
    for name, s in out["summary"].items():
        a, r = s["answers"], s["r90"]
        print(f"{name}: answers held {a['held']}/{a['rows']} (missed {a['missed']}, not graded {a['not_graded']}, "
              f"not rerun {a['not_rerun']}); R@90 within {R90_TOLERANCE} points {r['held']}/{r['rows']} (missed "
              f"{r['missed']}, not graded {r['not_graded']}, not rerun {r['not_rerun']}); met: {s['met']}"
              + (f"; missed: {'; '.join(s['missed'])}" if s["missed"] else ""))
    if args.markdown:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
