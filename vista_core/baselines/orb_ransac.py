"""ORB + RANSAC: the appearance baseline of the paper (§IV-A).

Every k-th frame of a sequence is a keyframe with at most 500 ORB features. Each keyframe
of A is matched with each keyframe of B: brute-force Hamming k-NN (k = 2), Lowe's ratio
test, then RANSAC geometric verification; a pair's score is its number of verified
inliers. The evaluation follows the camera-projection protocol of SOS-Match: a keyframe's
footprint is where its image border's rays hit the ground plane z = 0 (ground-truth
camera-to-world pose), a pair is *relevant* when the footprints' IoU exceeds θ_o and
*correct* when they overlap at all (IoU above ``correct_overlap``); a pair is a hypothesis
when its score exceeds the threshold, which is swept for the precision-recall curve.

Verification model: the fundamental matrix (``cv2.findFundamentalMat``, ``FM_RANSAC``) by
default, the two-view constraint that holds for any scene structure and any pair of
viewpoints (nadir vs oblique over objects that stand off the floor); ``model = homography``
(``cv2.findHomography``, RANSAC) is the stricter planar-scene alternative.

Where the camera does not look at the ground (a hand-held camera at a desk) the footprint says
nothing; ``depth_overlaps`` is the same IoU over what two views see, from depth images.

Output folder::

    OUT/
      keyframes_a.npz   per keyframe: frame index; ORB keypoints (float32 xy) and
      keyframes_b.npz   descriptors (uint8, 32 bytes), flattened with offsets
      pairs.npz         per keyframe pair: ka, kb, frame_a, frame_b, score (inliers),
                        matches (after the ratio test), seconds, iou, relevant, correct
      result.json       recall at precision, curve, counts, time per pair, map bytes
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from vista_core.errors import VistaError
from vista_core.data.npz import Member, read_npz
from vista_core.params import EvaluationParams, ParamSection, param
from vista_core.data.files import atomic_directory, atomic_write_bytes, atomic_write_text, parse_json
from vista_core.data.sequence import load_sequence
from vista_core.evaluation.protocol import convex_hull, footprint_iou, pr_curve, recall_at_precision
from vista_core.mapping.triangulation import undistort
from vista_core.matching.pairs import time_stats
from vista_core.runtime.parallel import parallel_map, worker_count

DESCRIPTOR_BYTES = 32
PRECISION_LEVELS = (1.0, 0.9, 0.8, 0.5)
_POOL_MIN_PAIRS = 2000  # fewer pairs run in-process: a spawned pool costs about a second to start


class OrbError(VistaError):
    """The ORB baseline cannot run on these inputs, or a keyframe file is damaged; the message names the file."""


@dataclass(frozen=True)
class OrbParams(ParamSection):
    """ORB + RANSAC keyframe matching and its camera-projection evaluation."""

    section: ClassVar[str] = "orb"
    keyframe_every: int = param(5, "k", "frames", "every k-th frame is a keyframe (0.5 s at the simulator's 10 fps)",
                             1, 10**6)
    n_features: int = param(500, "", "features", "most ORB features per keyframe (the paper: 500)", 1, 100000)
    ratio: float = param(0.8, "", "ratio", "Lowe's ratio test: keep a match when its distance is below this share of the "
                                        "second-best one (the paper gives no value; Lowe's 0.8)", 0.0, 1.0)
    model: str = param("fundamental", "", "", "RANSAC verification model", choices=("fundamental", "homography"))
    ransac_threshold: float = param(3.0, "", "px", "RANSAC inlier threshold (epipolar distance, or reprojection "
                                                "error for the homography)", 1e-3, 1e3)
    ransac_confidence: float = param(0.99, "", "probability", "RANSAC confidence", 0.5, 1.0 - 1e-9)
    ransac_iterations: int = param(1000, "", "iterations", "most RANSAC iterations (OpenCV's default for F); pairs "
                                                        "that share no view use them all", 1, 10**6)
    min_matches: int = param(8, "", "matches", "pairs with fewer ratio-test matches score 0", 8, 100000)
    max_range: float = param(30.0, "", "m", "footprint: a border ray is cut at this range, or here when it "
                                       "misses the ground", 1e-3, 1e6)
    footprint_samples: int = param(8, "", "rays per side", "footprint: rays cast through each side of the image "
                                                        "border (the hull of their ground points)", 1, 1000)
    correct_overlap: float = param(0.05, "", "IoU", "a keyframe pair is a correct match when its footprints' IoU "
                                                 "exceeds this (they truly see common ground)", 0.0, 1.0)
    seed: int = param(0, "", "", "RANSAC random seed (set per pair, so results do not depend on the pool)", 0, 2**31 - 1)



# ----------------------------------------------------------------------------- keyframes

@dataclass(frozen=True)
class Keyframes:
    """ORB features of a sequence's keyframes; keyframe k owns rows ``offsets[k]:offsets[k + 1]``."""

    frames: np.ndarray       # (K,) int64 frame indices
    offsets: np.ndarray      # (K + 1,) int64
    xy: np.ndarray           # (F, 2) float32 keypoint positions (px)
    descriptors: np.ndarray  # (F, 32) uint8
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def features(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        s = slice(self.offsets[k], self.offsets[k + 1])
        return self.xy[s], self.descriptors[s]

    @property
    def nbytes(self) -> int:
        """The map's size: stored descriptors plus keypoints."""
        return int(self.descriptors.nbytes + self.xy.nbytes)


def extract_keyframes(sequence, prm: OrbParams, progress: bool = False) -> Keyframes:
    """ORB features (at most n_features, on the grey image) of every k-th frame of ``sequence``."""
    import cv2
    frames = np.arange(0, len(sequence), prm.keyframe_every, dtype=np.int64)
    orb = cv2.ORB_create(nfeatures=prm.n_features)
    it = frames
    if progress:
        from tqdm import tqdm
        it = tqdm(frames, desc="ORB keyframes", unit="frame", leave=False)
    xys, descs, counts = [], [], []
    t0 = time.perf_counter()
    for f in it:
        grey = cv2.cvtColor(sequence.image(int(f)), cv2.COLOR_RGB2GRAY)
        kp, d = orb.detectAndCompute(grey, None)
        n = len(kp) if d is not None else 0
        xys.append(np.array([k.pt for k in kp[:n]], np.float32).reshape(-1, 2))
        descs.append(d[:n] if n else np.zeros((0, DESCRIPTOR_BYTES), np.uint8))
        counts.append(n)
    seconds = time.perf_counter() - t0
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    meta = {"sequence": str(Path(sequence.root).resolve()), "frames": len(sequence),
            "width": sequence.camera.width, "height": sequence.camera.height,
            "extraction_ms_per_keyframe": round(1000 * seconds / max(1, len(frames)), 3), "params": asdict(prm)}
    return Keyframes(frames, offsets, np.concatenate(xys) if xys else np.zeros((0, 2), np.float32),
                     np.concatenate(descs) if descs else np.zeros((0, DESCRIPTOR_BYTES), np.uint8), meta)


def keyframes_bytes(kf: Keyframes) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, frames=kf.frames, offsets=kf.offsets, xy=kf.xy, descriptors=kf.descriptors,
                        meta=np.array(json.dumps(kf.meta)))
    return buf.getvalue()


def save_keyframes(kf: Keyframes, path: str | os.PathLike) -> None:
    atomic_write_bytes(path, keyframes_bytes(kf))


KEYFRAME_MEMBERS = {"frames": Member("iu", 1), "offsets": Member("iu", 1), "xy": Member("f", 2, (2,)),
                    "descriptors": Member("u", 2, (DESCRIPTOR_BYTES,)), "meta": Member("U", 0)}
# 500 features of 40 bytes per keyframe: thousands of keyframes stay far below this
MAX_KEYFRAME_BYTES = 512 << 20


def load_keyframes(path: str | os.PathLike) -> Keyframes:
    """A keyframe file (read by ``vista_core.data.npz.read_npz``, then checked); else an OrbError naming it."""
    path = Path(path)

    def fail(msg: str) -> OrbError:
        return OrbError(f"{path}: {msg}")

    data = read_npz(path, KEYFRAME_MEMBERS, fail, MAX_KEYFRAME_BYTES, MAX_KEYFRAME_BYTES)
    off, n = data["offsets"], len(data["xy"])
    if len(off) != len(data["frames"]) + 1 or off[0] != 0 or off[-1] != n or np.any(off[1:] < off[:-1]):
        raise OrbError(f"{path}: offsets do not match the features")
    if len(data["descriptors"]) != n or data["descriptors"].dtype != np.uint8:
        raise OrbError(f"{path}: keypoint and descriptor arrays disagree")
    if np.any(data["frames"] < 0) or not np.all(np.isfinite(data["xy"])):
        raise OrbError(f"{path}: negative frames or non-finite keypoints")
    meta = parse_json(str(data["meta"]), lambda msg: fail(f"meta: {msg}"))
    if not isinstance(meta, dict):
        raise OrbError(f"{path}: meta is not a JSON object")
    return Keyframes(data["frames"].astype(np.int64), off.astype(np.int64), data["xy"].astype(np.float32),
                     data["descriptors"], meta)


# ----------------------------------------------------------------------------- matching

def match_pair(xy_a: np.ndarray, desc_a: np.ndarray, xy_b: np.ndarray, desc_b: np.ndarray,
               prm: OrbParams) -> tuple[int, int]:
    """(ratio-test matches, RANSAC inliers) of two keyframes; inliers are 0 below ``min_matches`` matches."""
    import cv2
    if len(desc_a) < 2 or len(desc_b) < 2:
        return 0, 0
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_a, desc_b, k=2)
    good = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < prm.ratio * m[1].distance]
    if len(good) < prm.min_matches:
        return len(good), 0
    idx = np.array(good, np.int64)
    pa = xy_a[idx[:, 0]].astype(np.float64)
    pb = xy_b[idx[:, 1]].astype(np.float64)
    cv2.setRNGSeed(prm.seed)
    if prm.model == "fundamental":
        _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, prm.ransac_threshold, prm.ransac_confidence,
                                         prm.ransac_iterations)
    else:
        _, mask = cv2.findHomography(pa, pb, cv2.RANSAC, prm.ransac_threshold,
                                     maxIters=prm.ransac_iterations, confidence=prm.ransac_confidence)
    return len(good), int(mask.sum()) if mask is not None else 0


def _one_opencv_thread() -> None:
    import cv2
    cv2.setNumThreads(1)  # a pool worker: the pool already uses every core


def _row(shared: tuple[Keyframes, Keyframes, OrbParams], ka: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Keyframe ``ka`` of A against every keyframe of B: matches, inliers, seconds."""
    a, b, prm = shared
    xa, da = a.features(ka)
    n = len(b)
    matches, inliers, secs = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n)
    for kb in range(n):
        t0 = time.perf_counter()
        xb, db = b.features(kb)
        matches[kb], inliers[kb] = match_pair(xa, da, xb, db, prm)
        secs[kb] = time.perf_counter() - t0
    return ka, matches, inliers, secs


def match_keyframes(kf_a: Keyframes, kf_b: Keyframes, prm: OrbParams, workers: int = 0,
                    progress: bool = False) -> dict[str, np.ndarray]:
    """Every keyframe of A against every keyframe of B (a process pool over A's keyframes when there are many pairs)."""
    workers = worker_count(workers)
    if len(kf_a) * len(kf_b) < _POOL_MIN_PAIRS:
        workers = 1
    out = parallel_map(_row, list(range(len(kf_a))), (kf_a, kf_b, prm), workers, min_jobs=2, chunksize=1,
                       progress="ORB keyframe pairs (rows of A)" if progress else None, unit="keyframe",
                       setup=_one_opencv_thread if workers > 1 else None)
    nb = len(kf_b)
    ka = np.repeat(np.arange(len(kf_a), dtype=np.int64), nb)
    kb = np.tile(np.arange(nb, dtype=np.int64), len(kf_a))

    def cat(k: int, dtype) -> np.ndarray:
        return np.concatenate([r[k] for r in out]).astype(dtype) if out else np.zeros(0, dtype)

    return {"ka": ka, "kb": kb, "frame_a": kf_a.frames[ka], "frame_b": kf_b.frames[kb],
            "score": cat(2, np.int64), "matches": cat(1, np.int64), "seconds": cat(3, float)}


# ----------------------------------------------------------------------------- footprints

def border_pixels(width: int, height: int, per_side: int) -> np.ndarray:
    """``4 * per_side`` points around the image border (pixel edges, OpenCV pixel centres at integers)."""
    t = np.arange(per_side) / per_side
    x0, y0, x1, y1 = -0.5, -0.5, width - 0.5, height - 0.5
    top = np.column_stack([x0 + t * (x1 - x0), np.full(per_side, y0)])
    right = np.column_stack([np.full(per_side, x1), y0 + t * (y1 - y0)])
    bottom = np.column_stack([x1 - t * (x1 - x0), np.full(per_side, y1)])
    left = np.column_stack([np.full(per_side, x0), y1 - t * (y1 - y0)])
    return np.concatenate([top, right, bottom, left])


def footprints(poses_world: np.ndarray, camera, max_range: float, per_side: int = 8) -> list[np.ndarray]:
    """Per camera-to-world pose the convex polygon (world xy, counter-clockwise) it sees of the ground z = 0.

    Rays through the image border run from the camera centre to the ground; a ray is cut
    at ``max_range`` (m, along the ray) when it hits the ground farther away or not at all,
    and the point where it ends, dropped onto the ground, is used instead.
    """
    import cv2
    px = border_pixels(camera.width, camera.height, per_side)
    if camera.distortion:
        und = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.K, np.array(camera.distortion)).reshape(-1, 2)
    else:
        und = np.column_stack([(px[:, 0] - camera.cx) / camera.fx, (px[:, 1] - camera.cy) / camera.fy])
    rays = np.column_stack([und, np.ones(len(und))])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    poses = np.asarray(poses_world, float).reshape(-1, 4, 4)
    d = np.einsum("nij,rj->nri", poses[:, :3, :3], rays)           # (N, R, 3) world directions
    c = poses[:, None, :3, 3]                                        # (N, 1, 3) camera centres
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hit = np.where(d[..., 2] < 0, -c[..., 2] / d[..., 2], np.inf)
    t = np.where((t_hit > 0) & (t_hit <= max_range), t_hit, max_range)
    xy = (c + t[..., None] * d)[..., :2]
    return [convex_hull(p) for p in xy]


def depth_points(sequence, frame: int, step: int) -> np.ndarray:
    """(N, 3) world points of ``frame``'s depth image on a ``step``-pixel grid (ground-truth pose), where it measures."""
    depth = sequence.depth(frame)
    v, u = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    d = depth[v, u].ravel()
    ok = np.isfinite(d) & (d > 0)
    uv = undistort(sequence.camera, np.column_stack([u.ravel()[ok], v.ravel()[ok]]).astype(float))
    pc = np.column_stack([(uv[:, 0] - sequence.camera.cx) / sequence.camera.fx,
                          (uv[:, 1] - sequence.camera.cy) / sequence.camera.fy, np.ones(len(uv))]) * d[ok, None]
    T = sequence.groundtruth_poses[frame]
    return pc @ T[:3, :3].T + T[:3, 3]


def seen_share(points_world: np.ndarray, sequence, frame: int, tolerance: float) -> float:
    """Share of ``points_world`` that ``frame`` sees: in its image, in front, and within ``tolerance``
    (relative) of its measured depth there (so not hidden behind a nearer surface)."""
    import cv2
    if not len(points_world):
        return 0.0
    T = np.linalg.inv(sequence.groundtruth_poses[frame])
    pc = points_world @ T[:3, :3].T + T[:3, 3]
    front = pc[:, 2] > 1e-6
    if not front.any():
        return 0.0
    cam = sequence.camera
    px, _ = cv2.projectPoints(pc[front], np.zeros(3), np.zeros(3), cam.K,
                              np.array(cam.distortion if cam.distortion else [], float))
    px = px.reshape(-1, 2)
    depth = sequence.depth(frame)
    # points far outside the view can project to nonsense under the distortion model: only finite, near ones
    near = np.all(np.isfinite(px) & (np.abs(px) < 4 * max(depth.shape)), axis=1)
    uv = np.where(near[:, None], np.round(np.where(near[:, None], px, 0)), -1).astype(np.int64)
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    measured = np.full(len(u), np.nan)
    measured[inside] = depth[v[inside], u[inside]]
    with np.errstate(invalid="ignore"):
        seen = np.abs(pc[front, 2] - measured) <= tolerance * measured
    return float(seen.sum() / len(points_world))


def depth_overlaps(seq_a, frames_a: np.ndarray, seq_b, frames_b: np.ndarray, ka: np.ndarray, kb: np.ndarray,
                   step: int = 8, tolerance: float = 0.05) -> np.ndarray:
    """Per keyframe pair, the IoU of what the two views see, from their depth images and ground-truth poses
    (the footprint's analogue where the camera does not look at the ground, e.g. a hand-held camera at a desk).

    Each view's depth pixels (a ``step`` grid) are put in the world and projected into the other view;
    s_ab is the share of A's points that B sees (``seen_share``), s_ba the reverse, and the IoU is
    I / (n_a + n_b - I) with I = (s_ab n_a + s_ba n_b) / 2.
    """
    pts_a = [depth_points(seq_a, int(f), step) for f in frames_a]
    pts_b = [depth_points(seq_b, int(f), step) for f in frames_b]
    out = np.zeros(len(ka))
    for k, (i, j) in enumerate(zip(ka.tolist(), kb.tolist())):  # per keyframe pair: a few hundred at most
        na, nb = len(pts_a[i]), len(pts_b[j])
        if not na or not nb:
            continue
        inter = 0.5 * (seen_share(pts_a[i], seq_b, int(frames_b[j]), tolerance) * na
                       + seen_share(pts_b[j], seq_a, int(frames_a[i]), tolerance) * nb)
        out[k] = inter / (na + nb - inter)
    return out


def keyframe_footprints(sequence, frames: np.ndarray, prm: OrbParams) -> list[np.ndarray]:
    if sequence.groundtruth_poses is None:
        raise OrbError(f"{Path(sequence.root) / 'groundtruth_poses.txt'}: missing; the evaluation needs "
                       f"ground-truth camera poses")
    return footprints(sequence.groundtruth_poses[frames], sequence.camera, prm.max_range, prm.footprint_samples)


def pair_labels(hulls_a: list[np.ndarray], hulls_b: list[np.ndarray], ka: np.ndarray, kb: np.ndarray,
                prm: OrbParams, eval_prm: EvaluationParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per keyframe pair: footprint IoU, relevant (IoU > θ_o), correct (IoU > correct_overlap)."""
    iou = footprint_iou(hulls_a, hulls_b, ka, kb)
    return iou, iou > eval_prm.overlap_threshold, iou > prm.correct_overlap


def summarize(score: np.ndarray, seconds: np.ndarray, relevant: np.ndarray, correct: np.ndarray) -> dict:
    """The evaluation keys VISTA's result has: curve over the inlier threshold, recall at precision, counts, time."""
    curve = pr_curve(score, np.zeros(len(score), bool), correct, relevant)
    recall = {str(int(round(100 * lv))): recall_at_precision(curve, lv) for lv in PRECISION_LEVELS}
    return {"recall_at_precision": recall,
            "pr_curve": curve, "n_pairs": int(len(score)), "n_relevant": int(relevant.sum()),
            "n_correct": int(correct.sum()),
            "time_per_pair_ms": time_stats(seconds)}


# ----------------------------------------------------------------------------- the entry point

def _load_with_groundtruth(path: str | os.PathLike):
    seq = load_sequence(path)  # DatasetError naming the path when it is missing or bad
    if seq.groundtruth_poses is None:
        raise OrbError(f"{seq.root / 'groundtruth_poses.txt'}: missing; the evaluation needs ground-truth camera poses")
    return seq


def run_orb(seq_a_path: str | os.PathLike, seq_b_path: str | os.PathLike, out_dir: str | os.PathLike,
            prm: OrbParams, eval_prm: EvaluationParams, workers: int = 0, progress: bool = False,
            overwrite: bool = False) -> dict:
    """ORB + RANSAC between two sequences, evaluated; writes ``out_dir`` and returns result.json's content."""
    if Path(out_dir).exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already exists (use overwrite to replace it)")
    seq_a, seq_b = _load_with_groundtruth(seq_a_path), _load_with_groundtruth(seq_b_path)
    t0 = time.perf_counter()
    kf_a = extract_keyframes(seq_a, prm, progress)
    kf_b = extract_keyframes(seq_b, prm, progress)
    t1 = time.perf_counter()
    pairs = match_keyframes(kf_a, kf_b, prm, workers, progress)
    t2 = time.perf_counter()
    hulls_a = keyframe_footprints(seq_a, kf_a.frames, prm)
    hulls_b = keyframe_footprints(seq_b, kf_b.frames, prm)
    iou, relevant, correct = pair_labels(hulls_a, hulls_b, pairs["ka"], pairs["kb"], prm, eval_prm)
    pairs = {**pairs, "iou": iou, "relevant": relevant, "correct": correct}
    result = {
        "method": "orb+ransac",
        **summarize(pairs["score"], pairs["seconds"], relevant, correct),
        "score": "RANSAC inliers; a pair is a hypothesis when its score exceeds s_max",
        "map_bytes": {"a": kf_a.nbytes, "b": kf_b.nbytes},
        "keyframes": {"a": len(kf_a), "b": len(kf_b)},
        "features_per_keyframe": {"a": float(np.diff(kf_a.offsets).mean()) if len(kf_a) else 0.0,
                                  "b": float(np.diff(kf_b.offsets).mean()) if len(kf_b) else 0.0},
        "extraction_ms_per_keyframe": {"a": kf_a.meta["extraction_ms_per_keyframe"],
                                       "b": kf_b.meta["extraction_ms_per_keyframe"]},
        "extraction_s": round(t1 - t0, 3), "matching_wall_s": round(t2 - t1, 3),
        "sequence_a": str(seq_a.root.resolve()), "sequence_b": str(seq_b.root.resolve()),
        "params": asdict(prm), "evaluation_params": asdict(eval_prm),
    }
    with atomic_directory(out_dir, overwrite) as tmp:
        atomic_write_bytes(tmp / "keyframes_a.npz", keyframes_bytes(kf_a))
        atomic_write_bytes(tmp / "keyframes_b.npz", keyframes_bytes(kf_b))
        buf = io.BytesIO()
        np.savez_compressed(buf, **pairs)
        atomic_write_bytes(tmp / "pairs.npz", buf.getvalue())
        atomic_write_text(tmp / "result.json", json.dumps(result, indent=2) + "\n")
    return result


def main(argv: list[str] | None = None) -> int:
    """``python -m vista_core.baselines.orb_ransac SEQ_A SEQ_B OUT``."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m vista_core.baselines.orb_ransac", description=__doc__.split("\n")[0])
    p.add_argument("seq_a")
    p.add_argument("seq_b")
    p.add_argument("out")
    p.add_argument("--keyframe-every", type=int, default=OrbParams.keyframe_every)
    p.add_argument("--model", choices=("fundamental", "homography"), default=OrbParams.model)
    p.add_argument("--max-range", type=float, default=OrbParams.max_range,
                   help="footprint: border rays cut at this range (m); above the flight height for aerial photos")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    res = run_orb(args.seq_a, args.seq_b, args.out, OrbParams(keyframe_every=args.keyframe_every, model=args.model,
                                                                    max_range=args.max_range),
                  EvaluationParams(), args.workers, progress=True, overwrite=args.overwrite)
    r = res["recall_at_precision"]
    print(f"R@100/90/80/50 = {r['100']:.3f}/{r['90']:.3f}/{r['80']:.3f}/{r['50']:.3f} "
          f"({res['n_relevant']} relevant of {res['n_pairs']} pairs, "
          f"{res['time_per_pair_ms']['mean']:.2f} ms per pair)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
