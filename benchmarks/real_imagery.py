"""Real imagery: the shared TUM part and Brighton photos imported, mapped and measured.

    python benchmarks/real_imagery.py [--data ../shared/data] [--work /tmp/vista-real] [--out benchmarks/results/real_imagery.json] [--only tum|brighton|orb]

TUM (tum-fr1-rpy-part): landmarks, share of tracks kept and why the rest were dropped, depth
error (median, p90, share within 10 %) and calibration (share within 1σ/2σ along the ray, NEES)
against the Kinect depth images, for the default triangulation and, from the same tracks, without
the camera mount's uncertainty, the fixed σ without a parallax gate and with it, and the paper's
centroid detections.
Brighton (brighton-beach): map size and extent; the photos split into two disjoint halves (first
and second half of the flight), the second half's poses moved by a known rigid offset, each
half mapped and localised against the other (`vista localize`, preset field); the answer's
error against the offset. The GPS is the only truth: no surveyed poses, no object positions.
ORB + RANSAC (``orb``, ``--only orb``): the same halves of both sets (TUM: frames 0-119 and
120-239), every keyframe pair scored by its RANSAC inliers; pair-level only (it gives no
transform between the maps). A pair's overlap: Brighton, the footprints on the ground (the
paper's camera-projection protocol, from the GPS poses); TUM, what the two views see according
to the Kinect depth images (``orb_ransac.depth_overlaps``).
Data sets that are absent are skipped (and said so in the JSON).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vista_core.baselines.orb_ransac import OrbParams, depth_overlaps, run_orb, summarize  # noqa: E402
from vista_core.data.files import atomic_write_text  # noqa: E402
from vista_core.data.geometry import make_pose  # noqa: E402
from vista_core.data.sequence import format_tum, load_sequence, read_tum  # noqa: E402
from vista_core.evaluation.landmarks import calibration, depth_truth, track_centres  # noqa: E402
from vista_core.frontend.tracker import track_sequence  # noqa: E402
from vista_core.localization.answer import localization_error  # noqa: E402
from vista_core.mapping.runs import build_map, load_run  # noqa: E402
from vista_core.params import EvaluationParams, from_dict, preset  # noqa: E402

# the rigid offset applied to the second half of the Brighton photos: yaw 30 deg, 25 m east, -15 m north, 2 m up
OFFSET_YAW_DEG, OFFSET_T = 30.0, np.array([25.0, -15.0, 2.0])


def vista(*args: str) -> str:
    """Run the CLI, return its stdout; a failure is reported with its stderr."""
    res = subprocess.run([sys.executable, "-m", "vista_core.cli", *args], cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"vista {' '.join(args)}: {res.stderr.strip().splitlines()[-1] if res.stderr else res.returncode}")
    return res.stdout


def tum(data: Path, work: Path) -> dict:
    seq_dir, run_dir = work / "tum", work / "tum-run"
    t0 = time.perf_counter()
    vista("import", "tum", str(data / "tum-fr1-rpy-part"), "--camera", "fr1", "--out", str(seq_dir), "--overwrite",
          "--quiet")
    vista("map", str(seq_dir), "--out", str(run_dir), "--preset", "desk", "--overwrite", "--quiet")
    run, seq = load_run(run_dir), load_sequence(seq_dir)
    tracks = run.tracks()
    out = {"commands": [f"vista import tum {data / 'tum-fr1-rpy-part'} --camera fr1 --out {seq_dir}",
                        f"vista map {seq_dir} --out {run_dir} --preset desk",
                        f"vista track-quality {run_dir}"], "variants": {}}
    # the same masks with the paper's centroid detections (the desk preset anchors them)
    centroid_params = from_dict({"tracking": {"detection_point": "centroid"}}, preset("desk"))
    centroid_tracks = track_sequence(seq, centroid_params)[0]
    variants = {"default": ({}, tracks), "mount_not_carried": ({"camera_mount": "pose"}, tracks),
                "fixed_sigma": ({"noise_model": "fixed"}, tracks),
                "no_parallax_gate": ({"noise_model": "fixed", "min_parallax": 0.0}, tracks),
                "centroid_detections": ({}, centroid_tracks)}
    for name, (mapping, variant_tracks) in variants.items():
        lm, stats = build_map(seq, variant_tracks, from_dict({"mapping": mapping}, preset("desk")), workers=1)
        view = types.SimpleNamespace(map=lm, tracks=lambda t=variant_tracks: t, labels=run.labels, info=run.info)
        truth = depth_truth(view, seq, seq.depth)
        cal = calibration(lm.mu, lm.cov, truth, track_centres(view, seq.poses))
        out["variants"][name] = {"mapping": mapping,
                                 "detection_point": variant_tracks.meta.get("detection_point", "centroid"),
                                 "triangulation": stats["triangulation"], "accuracy": cal}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def subset_sequence(src: Path, dst: Path, frames: range, offset: np.ndarray | None,
                    truth: np.ndarray | None = None) -> None:
    """A sequence of ``src``'s ``frames`` (camera.json, images, depth when there, poses), the poses moved by
    ``offset`` (odometry frame); ``truth``: all of ``src``'s ground-truth poses, written for ``frames``."""
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "images").mkdir(parents=True)
    shutil.copy(src / "camera.json", dst / "camera.json")
    images = sorted((src / "images").iterdir())
    depth = sorted((src / "depth").iterdir()) if (src / "depth").is_dir() else None
    if depth is not None:
        (dst / "depth").mkdir()
    ts, poses = read_tum(src / "poses.txt")
    for i in frames:
        shutil.copy(images[i], dst / "images" / images[i].name)
        if depth is not None:
            shutil.copy(depth[i], dst / "depth" / depth[i].name)
    P = poses[list(frames)]
    if offset is not None:
        P = offset[None] @ P
    header = f"# frames {frames.start}-{frames.stop - 1} of {src}"
    atomic_write_text(dst / "poses.txt", format_tum(ts[list(frames)], P, header))
    if truth is not None:
        atomic_write_text(dst / "groundtruth_poses.txt", format_tum(ts[list(frames)], truth[list(frames)], header))


def orb_halves(seq_dir: Path, work: Path, name: str, orb: OrbParams, truth: np.ndarray, overlap: str) -> dict:
    """ORB + RANSAC between the first and second half of ``seq_dir`` (every keyframe pair, pair-level):
    the inliers of overlapping and of disjoint pairs, recall at precision, and whether each keyframe's
    best-scoring partner truly overlaps it. ``overlap``: "footprint" (the paper's camera-projection
    protocol on the ground z = 0) or "depth" (``orb_ransac.depth_overlaps``, from the depth images)."""
    n = len(load_sequence(seq_dir))
    halves = [(work / f"{name}-orb-a", range(0, n // 2)), (work / f"{name}-orb-b", range(n // 2, n))]
    for sub, frames in halves:
        subset_sequence(seq_dir, sub, frames, None, truth)
    out = work / f"{name}-orb"
    eval_prm = EvaluationParams()
    res = run_orb(halves[0][0], halves[1][0], out, orb, eval_prm, workers=1, overwrite=True)
    with np.load(out / "pairs.npz") as z:
        pairs = {k: z[k] for k in z.files}
    if overlap == "depth":
        sa, sb = load_sequence(halves[0][0]), load_sequence(halves[1][0])
        pairs["iou"] = depth_overlaps(sa, np.unique(pairs["frame_a"]), sb, np.unique(pairs["frame_b"]),
                                      pairs["ka"], pairs["kb"])
        pairs["relevant"] = pairs["iou"] > eval_prm.overlap_threshold
        pairs["correct"] = pairs["iou"] > orb.correct_overlap
        res = {**res, **summarize(pairs["score"], pairs["seconds"], pairs["relevant"], pairs["correct"])}
    score, iou, correct = pairs["score"], pairs["iou"], pairs["correct"]
    best = []  # per keyframe of A that overlaps some keyframe of B: does its best-scoring partner overlap it?
    for ka in np.unique(pairs["ka"][correct]):
        rows = np.flatnonzero(pairs["ka"] == ka)
        best.append(bool(correct[rows[np.argmax(score[rows])]]))

    def stats(mask: np.ndarray) -> dict:
        s = score[mask]
        return {"pairs": int(mask.sum()), "inliers_median": float(np.median(s)) if len(s) else None,
                "inliers_max": int(s.max()) if len(s) else None}

    r = res["recall_at_precision"]
    return {"command": f"python -m vista_core.baselines.orb_ransac {halves[0][0]} {halves[1][0]} {out} "
                       f"--keyframe-every {orb.keyframe_every} --max-range {orb.max_range:g}"
                       + ("; the pairs then labelled by orb_ransac.depth_overlaps" if overlap == "depth" else ""),
            "overlap": overlap, "frames": {"a": f"{halves[0][1].start}-{halves[0][1].stop - 1}",
                                           "b": f"{halves[1][1].start}-{halves[1][1].stop - 1}"},
            "keyframes": res["keyframes"], "params": {"keyframe_every": orb.keyframe_every, "max_range": orb.max_range,
                                                      "model": orb.model, "theta_o": eval_prm.overlap_threshold,
                                                      "correct_overlap": orb.correct_overlap},
            "n_pairs": res["n_pairs"], "n_relevant": res["n_relevant"], "n_correct": res["n_correct"],
            "recall_at_precision": r,
            # relevant = any overlap (IoU above correct_overlap): how many overlapping pairs a threshold finds
            "recall_at_precision_any_overlap": summarize(score, pairs["seconds"], correct, correct)["recall_at_precision"],
            "iou_max": round(float(iou.max()), 3) if len(iou) else None,
            "relevant": stats(pairs["relevant"]), "overlapping_not_relevant": stats(correct & ~pairs["relevant"]),
            "disjoint": stats(~correct),
            "best_partner_correct": {"keyframes": len(best), "correct": int(sum(best))},
            "time_per_pair_ms": res["time_per_pair_ms"]["mean"]}


def extent(points: np.ndarray) -> list[float]:
    return [round(float(v), 2) for v in (points.max(axis=0) - points.min(axis=0))]


def brighton(data: Path, work: Path) -> dict:
    seq_dir, run_dir = work / "brighton", work / "brighton-run"
    t0 = time.perf_counter()
    # --yaw first: the gimbal yaw tags of photos 6-11 disagree with the GPS track (`--check-motion` says so)
    vista("import", "images", str(data / "brighton-beach" / "images"), "--max-width", "1000", "--yaw", "first",
          "--out", str(seq_dir), "--overwrite", "--quiet")
    summary = vista("map", str(seq_dir), "--out", str(run_dir), "--preset", "field", "--overwrite", "--quiet")
    run, seq = load_run(run_dir), load_sequence(seq_dir)
    out = {"commands": [f"vista import images {data / 'brighton-beach' / 'images'} --max-width 1000 --yaw first --out {seq_dir}",
                        f"vista map {seq_dir} --out {run_dir} --preset field"],
           "map": {"photos": len(seq), "landmarks": len(run.map), "triangulation": run.info["triangulation"],
                   "tracking_timing": run.info["tracking_timing"], "extent_m": extent(run.map.mu),
                   "camera_extent_m": extent(seq.poses[:, :3, 3]),
                   "landmark_height_below_camera_m": round(float(np.median(seq.poses[:, 2, 3]) - np.median(run.map.mu[:, 2])), 2),
                   "summary": summary.strip().splitlines()[-2:]}}
    never = work / "stills-never.yaml"
    never.write_text("tracking: {stills: never}\n")
    try:
        vista("map", str(seq_dir), "--out", str(work / "brighton-flow-only"), "--preset", "field", "--params", str(never),
              "--overwrite", "--quiet")
        out["flow_only"] = {"landmarks": len(load_run(work / "brighton-flow-only").map)}
    except RuntimeError as exc:
        out["flow_only"] = {"landmarks": 0, "error": str(exc)}
    out["commands"].append(f"vista map {seq_dir} --out {work / 'brighton-flow-only'} --preset field --params {never}"
                           "  # stills: never")
    n = len(seq)
    half = n // 2
    yaw = np.radians(OFFSET_YAW_DEG)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    offset = make_pose(R[None], OFFSET_T[None])[0]
    halves = {}
    for name, frames, T in (("a", range(0, half), None), ("b", range(half, n), offset)):
        sub = work / f"brighton-{name}"
        subset_sequence(seq_dir, sub, frames, T)
        try:
            vista("map", str(sub), "--out", str(work / f"brighton-{name}-run"), "--preset", "field", "--overwrite",
                  "--quiet")
            halves[name] = {"photos": len(frames), "landmarks": len(load_run(work / f"brighton-{name}-run").map)}
        except RuntimeError as exc:
            halves[name] = {"photos": len(frames), "error": str(exc)}
    out["halves"] = halves
    out["offset"] = {"yaw_deg": OFFSET_YAW_DEG, "translation_m": OFFSET_T.tolist(),
                     "note": "applied to the second half's poses: T_odomB_odomA"}
    if all("landmarks" in h for h in halves.values()):
        loc_dir = work / "brighton-loc"
        try:
            vista("localize", str(work / "brighton-a-run"), str(work / "brighton-b-run"), "--out", str(loc_dir),
                  "--preset", "field", "--overwrite", "--quiet")
            loc = json.loads((loc_dir / "loc.json").read_text())
            res = {"status": loc["status"], "support": loc["support"], "second_support": loc["second_support"],
                   "supporting_pairs": len(loc["supporting_pairs"])}
            if loc["T_ab"] is not None:
                # B's odometry = offset @ A's, so the true T_AB (B's frame into A's) is offset⁻¹
                mu_b = load_run(work / "brighton-b-run").map.mu
                res["error"] = {k: round(v, 3) for k, v in
                                localization_error(np.array(loc["T_ab"]), np.linalg.inv(offset), mu_b).items()}
            out["localization"] = res
            out["commands"].append(f"vista localize {work / 'brighton-a-run'} {work / 'brighton-b-run'} --out {loc_dir} "
                                   "--preset field")
        except RuntimeError as exc:
            out["localization"] = {"error": str(exc)}
    out["truth"] = "the photos' GPS (and DJI attitude tags) is the only truth: no surveyed poses, no object positions"
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


# Brighton's photos are 10-20 m apart from ~40 m: every photo a keyframe, and the footprint's border
# rays (about 56 m to the ground at the image corners) kept whole
BRIGHTON_ORB = OrbParams(keyframe_every=1, max_range=200.0)
TUM_ORB = OrbParams()  # every 5th of the 30 Hz frames, as on the simulator's 10 fps flights


def orb(data: Path, work: Path) -> dict:
    """ORB + RANSAC between the two halves of each set (imported as ``tum`` and ``brighton`` do it)."""
    t0 = time.perf_counter()
    out: dict = {"note": "pair-level: ORB + RANSAC scores keyframe pairs, it gives no map-level transform"}
    b_dir, t_dir = work / "brighton", work / "tum"
    if (data / "brighton-beach").is_dir():
        vista("import", "images", str(data / "brighton-beach" / "images"), "--max-width", "1000", "--yaw", "first",
              "--out", str(b_dir), "--overwrite", "--quiet")
        # the GPS poses, as imported, are the truth of both halves (the offset is for VISTA's maps only)
        out["brighton"] = orb_halves(b_dir, work, "brighton", BRIGHTON_ORB, read_tum(b_dir / "poses.txt")[1],
                                     "footprint")
    if (data / "tum-fr1-rpy-part").is_dir():
        vista("import", "tum", str(data / "tum-fr1-rpy-part"), "--camera", "fr1", "--out", str(t_dir), "--overwrite",
              "--quiet")
        # a hand-held camera at a desk sees no ground: the overlap comes from the Kinect depth images
        out["tum"] = orb_halves(t_dir, work, "tum", TUM_ORB, read_tum(t_dir / "groundtruth_poses.txt")[1], "depth")
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/vista-real"))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_imagery.json")
    ap.add_argument("--only", choices=("tum", "brighton", "orb"), default=None)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    result: dict = {}
    for name, folder, fn in (("tum", "tum-fr1-rpy-part", tum), ("brighton", "brighton-beach", brighton)):
        if args.only not in (None, name):
            continue
        if not (args.data / folder).is_dir():
            result[name] = {"skipped": f"{args.data / folder} is absent"}
            continue
        result[name] = fn(args.data, args.work)
        print(f"[real_imagery] {name} done", flush=True)
    if args.only in (None, "orb"):
        result["orb_ransac"] = orb(args.data, args.work)
        print("[real_imagery] orb done", flush=True)
    old = json.loads(args.out.read_text()) if args.out.exists() and args.only else {}
    old.update(result)
    atomic_write_text(args.out, json.dumps(old, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
