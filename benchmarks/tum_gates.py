"""TUM part: how the parallax gate's choice of point selects the landmarks, measured against depth.

    python benchmarks/tum_gates.py [--data ../shared/data] [--work /tmp/vista-gates] [--out benchmarks/results/tum_gates.json]

Every track of the TUM part with at least n_min detections is triangulated without a gate
(desk preset, σ fixed at σ_px), once with the paper's centroid detections and once with the
desk preset's anchored ones (the same masks). The landmarks are then kept by a parallax gate
β >= β_min, the angle the track's camera centres subtend at a point, for three choices of the
point: the estimate (what the method can compute and uses), the depth-derived truth (what no
method has: it shows the selection the estimate's noise makes), and the camera baseline over the
sequence's median estimated depth (a gate that ignores the track's own estimate). For each: the
landmarks kept and their signed and absolute depth error, share within 10 % and within 2σ.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vista_core.data.files import atomic_write_text  # noqa: E402
from vista_core.data.sequence import load_sequence  # noqa: E402
from vista_core.evaluation.landmarks import depth_truth  # noqa: E402
from vista_core.frontend.tracker import track_sequence  # noqa: E402
from vista_core.mapping.runs import load_run  # noqa: E402
from vista_core.mapping.triangulation import OK, subtended_angle, triangulate_track, undistort  # noqa: E402
from vista_core.params import from_dict, preset  # noqa: E402

THRESHOLDS = (1.5, 2.0, 3.0, 4.0)


def solve_all(seq, tracks, prm) -> dict[str, np.ndarray]:
    """Every track triangulated without a gate: its row, estimate, covariance, mean centre, camera centres."""
    rows, mu, cov, centre, parallax_est, baseline = [], [], [], [], [], []
    for t in range(len(tracks)):
        frames, uv = tracks.detections(t)
        if len(frames) < prm.min_detections:
            continue
        poses = seq.poses[frames]
        status, x, c, _ = triangulate_track(poses, seq.camera.K, undistort(seq.camera, uv), prm)
        if status != OK:
            continue
        centres = poses[:, :3, 3]
        rows.append(t)
        mu.append(x)
        cov.append(c)
        centre.append(centres.mean(axis=0))
        parallax_est.append(subtended_angle(centres, x))
        baseline.append(float(np.linalg.norm(centres[:, None] - centres[None], axis=2).max()))
    return {"rows": np.array(rows, int), "mu": np.array(mu).reshape(-1, 3), "cov": np.array(cov).reshape(-1, 3, 3),
            "centre": np.array(centre).reshape(-1, 3), "parallax_est": np.array(parallax_est),
            "baseline": np.array(baseline)}


def gates(seq, run, tracks, prm) -> dict:
    s = solve_all(seq, tracks, prm)
    view = types.SimpleNamespace(map=_Map(tracks.track_id[s["rows"]]), tracks=lambda: tracks, labels=run.labels)
    truth = depth_truth(view, seq, seq.depth)
    ok = np.all(np.isfinite(truth), axis=1)
    ray = truth - s["centre"]
    depth = np.linalg.norm(ray, axis=1)
    r = ray / np.maximum(depth, 1e-12)[:, None]
    signed = np.einsum("ni,ni->n", s["mu"] - truth, r) / np.maximum(depth, 1e-12)
    sigma = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, s["cov"], r), 0)) / np.maximum(depth, 1e-12)
    parallax_true = np.array([subtended_angle(seq.poses[tracks.detections(t)[0], :3, 3], x) if good else np.nan
                              for t, x, good in zip(s["rows"], truth, ok)])
    est_depth = np.linalg.norm(s["mu"] - s["centre"], axis=1)
    median_depth = float(np.median(est_depth))
    parallax_baseline = np.degrees(2 * np.arctan(s["baseline"] / (2 * median_depth)))
    out = {"tracks_solved": int(len(s["rows"])), "with_depth_truth": int(ok.sum()),
           "median_estimated_depth_m": round(median_depth, 3), "gates": {}}
    for name, beta in (("at_the_estimate", s["parallax_est"]), ("at_the_truth", parallax_true),
                       ("baseline_over_median_depth", parallax_baseline)):
        out["gates"][name] = {}
        for th in THRESHOLDS:
            k = ok & (beta >= th)
            if k.sum() == 0:
                continue
            e = signed[k]
            out["gates"][name][str(th)] = {
                "landmarks": int(k.sum()), "signed_depth_error_median": round(float(np.median(e)), 4),
                "depth_error_median": round(float(np.median(np.abs(e))), 4),
                "within_10_percent": round(float(np.mean(np.abs(e) <= 0.10)), 4),
                "within_2_sigma": round(float(np.mean(np.abs(e) <= 2 * sigma[k])), 4)}
    return out


class _Map:
    def __init__(self, track: np.ndarray):
        self.track = track

    def __len__(self) -> int:
        return len(self.track)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/vista-gates"))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "tum_gates.json")
    args = ap.parse_args()
    src = args.data / "tum-fr1-rpy-part"
    if not src.is_dir():
        print(f"{src} is absent: nothing to measure", file=sys.stderr)
        return 2
    seq_dir, run_dir = args.work / "tum", args.work / "tum-run"
    cli = [sys.executable, "-m", "vista_core.cli"]
    subprocess.run([*cli, "import", "tum", str(src), "--camera", "fr1", "--out", str(seq_dir), "--overwrite", "--quiet"],
                   cwd=ROOT, check=True)
    subprocess.run([*cli, "map", str(seq_dir), "--out", str(run_dir), "--preset", "desk", "--overwrite", "--quiet"],
                   cwd=ROOT, check=True)
    seq, run = load_sequence(seq_dir), load_run(run_dir)
    prm = dataclasses.replace(preset("desk").mapping, min_parallax=0.0, noise_model="fixed")
    result = {"commands": [f"vista import tum {src} --camera fr1 --out {seq_dir}",
                           f"vista map {seq_dir} --out {run_dir} --preset desk"],
              "triangulation": {"min_parallax": 0.0, "noise_model": "fixed", "pixel_sigma": prm.pixel_sigma}}
    centroid = track_sequence(seq, from_dict({"tracking": {"detection_point": "centroid"}}, preset("desk")))[0]
    for name, tracks in (("anchored", run.tracks()), ("centroid", centroid)):
        result[name] = gates(seq, run, tracks, prm)
        print(f"[tum_gates] {name} done", flush=True)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
