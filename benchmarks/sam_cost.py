"""Cost of the ONNX backends on this CPU, on the graphs of scripts/export_reference_graphs.py; writes JSON.

    python benchmarks/sam_cost.py --graphs /work/graphs --image FRAME.png [--out benchmarks/results/sam_cost.json]

For each SAM graph set (the ``sam`` segmenter): ms for the encoder on one frame, and for one
grid of 1,024 prompts decoded as the segmenter decodes them (batches of 64 when the decoder's
batch axis is free, else one prompt per run). For the SAM 2 video set (the ``sam2``
propagator): ms for the encoder, for memory attention / decoder / memory encoder per object
with a full memory bank (7 frames, 16 object pointers), and for one propagation step with 1,
10 and 50 tracked objects. Then the tracker's frames per second at 640 x 480 with SAM + SAM 2
against the weight-free default (classical + flow, run on the same frames), the memory each
set takes (peak RSS of a process that loads and runs it), and onnxruntime's session options
(intra-op threads, graph optimisation level, CPU memory arena) measured on two graphs.

Random-weight graphs cost what trained ones cost (same operators and shapes). Each set runs
in its own process, so its peak RSS is its own. Steps that would take long are timed on part of
the work and scaled; the JSON says which (``scaled_from``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (this checkout first on sys.path)
import cv2
import numpy as np

from vista_core.frontend.frames import Frame
from vista_core.params import TrackingParams, VistaParams

SAM_SETS = {"sam_vit_b": ("sam_vit_b.encoder.onnx", "sam_vit_b.decoder.onnx"),
            "sam_vit_b4": ("sam_vit_b4.encoder.onnx", "sam_vit_b4.decoder.onnx"),
            "sam2.1_tiny_image": ("sam2.1_hiera_tiny.encoder.onnx", "sam2.1_hiera_tiny.decoder.onnx")}
VIDEO_SET = "sam2.1_tiny_video"
OBJECT_COUNTS = (1, 10, 50)
GRID = 32


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(fn, repeats: int) -> dict:
    """ms of ``fn()``: one warm-up run, then ``repeats`` timed runs."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"ms_median": float(np.median(ts)), "ms_min": float(min(ts)), "runs": repeats}


def load_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


# ------------------------------------------------------------------ one set per process
def bench_sam(folder: Path, rgb: np.ndarray, repeats: int) -> dict:
    from vista_core.frontend.classical import grid_prompts
    from vista_core.frontend.sam import SamSegmenter
    base = rss_mb()
    t0 = time.perf_counter()
    enc, dec = SAM_SETS[folder.name]
    seg = SamSegmenter(str(folder / enc), str(folder / dec), TrackingParams(grid_points=GRID))
    load_s = time.perf_counter() - t0
    h, w = rgb.shape[:2]
    feats, rh, rw = seg._encode(rgb)
    encoder = timed(lambda: seg._encode(rgb), repeats)
    pts = grid_prompts(w, h, GRID).astype(np.float64) * np.array([rw / w, rh / h])
    step = seg._batch_limit(h, w)
    runs_total = -(-len(pts) // step)
    runs_timed = min(runs_total, 4 if step > 1 else 64)
    seg._decode(feats, pts[:step], h, w)   # warm-up
    t0 = time.perf_counter()
    for k in range(runs_timed):
        seg._decode(feats, pts[k * step:(k + 1) * step], h, w)
    per_run = (time.perf_counter() - t0) * 1e3 / runs_timed
    return {"layout": seg.layout, "load_s": load_s, "encoder": encoder,
            "grid_1024": {"ms": per_run * runs_total, "prompts_per_run": step, "runs": runs_total,
                          "scaled_from": f"{runs_timed} of {runs_total} runs", "ms_per_run": per_run},
            "rss_growth_mb": rss_mb() - base, "peak_rss_mb": peak_mb()}


def bench_video(folder: Path, rgb: np.ndarray, repeats: int) -> dict:
    from vista_core.frontend.sam2 import MAX_OBJECT_POINTERS, Sam2Propagator
    base = rss_mb()
    t0 = time.perf_counter()
    prop = Sam2Propagator(str(folder), TrackingParams(min_track_area=1))
    load_s = time.perf_counter() - t0
    frames = [Frame(rgb), Frame(np.ascontiguousarray(rgb[:, ::-1]))]
    encoder = timed(lambda: prop._encoded(Frame(rgb)), repeats)
    h, w = rgb.shape[:2]
    # one object with a full memory bank: conditioning frame + 6 recent, 16 pointers
    lab = np.zeros((h, w), np.int32)
    lab[h // 4:h // 2, w // 4:w // 2] = 1
    prop.start(frames[0], lab)
    enc = prop._encoded(frames[1])
    track = prop._tracks[1]
    mem = track.cond
    for _ in range(prop._n_recent()):
        track.recent.appendleft(mem)
    ptr = np.full((1, prop.pointer_dim), 0.01, np.float32)
    for _ in range(MAX_OBJECT_POINTERS - 1):
        track.ptrs.appendleft(ptr)
    track.cond_ptr = ptr
    attention = timed(lambda: prop._attend(enc, track), repeats)
    fused = prop._attend(enc, track)
    decoder = timed(lambda: prop._decode(enc, fused), repeats)
    _, mfm, _, _ = prop._decode(enc, fused)
    memory_encoder = timed(lambda: prop._remember(mfm, enc), repeats)
    per_object = attention["ms_median"] + decoder["ms_median"] + memory_encoder["ms_median"]
    steps = {}
    for n in OBJECT_COUNTS:   # encoder once per frame, the three modules per object
        steps[str(n)] = {"ms": encoder["ms_median"] + n * per_object, "scaled_from": "encoder + n x per-object"}
    # one real step of 10 objects (memory of 1-2 frames) to check the model above
    labs = np.zeros((h, w), np.int32)
    for k in range(10):
        labs[(k // 5) * h // 2 + 10:(k // 5 + 1) * h // 2 - 10, (k % 5) * w // 5 + 5:(k % 5 + 1) * w // 5 - 5] = k + 1
    prop.start(frames[0], labs)
    prop.step(frames[1], labs)
    t0 = time.perf_counter()
    out = prop.step(frames[0], labs)
    real10 = (time.perf_counter() - t0) * 1e3
    return {"load_s": load_s, "encoder": encoder, "per_object": {
        "memory_attention": attention, "decoder": decoder, "memory_encoder": memory_encoder, "ms": per_object,
        "memory_bank": f"{1 + prop._n_recent()} frames, {MAX_OBJECT_POINTERS} object pointers"},
        "step": steps, "measured_step_10_objects": {"ms": real10, "objects_after": len(np.unique(out)) - 1,
                                                    "memory_bank": "2 frames, 1 pointer"},
        "rss_growth_mb": rss_mb() - base, "peak_rss_mb": peak_mb()}


def bench_default(frames: list[Path]) -> dict:
    from vista_core.frontend.tracker import Tracker
    images = [load_rgb(p) for p in frames]
    tracker = Tracker(VistaParams())
    list(tracker.run(iter(images[:2])))   # warm-up (numba)
    tracker = Tracker(VistaParams())
    t0 = time.perf_counter()
    for _ in tracker.run(iter(images)):
        pass
    wall = time.perf_counter() - t0
    return {"frames": len(images), "frames_per_s": len(images) / wall, "peak_rss_mb": peak_mb(),
            "size": list(images[0].shape[:2])}


def bench_options(graphs: Path, repeats: int) -> list[dict]:
    """onnxruntime session options on the SAM 2 memory attention (full bank) and a SAM decoder run."""
    from vista_core.frontend.onnx_models import open_session
    rng = np.random.default_rng(0)
    att_feed = {"current_vision_feat": rng.standard_normal((1, 256, 64, 64), np.float32),
                "current_vision_pos_embed": rng.standard_normal((4096, 1, 256), np.float32),
                "memory_0": rng.standard_normal((16, 256), np.float32),
                "memory_1": rng.standard_normal((7, 64, 64, 64), np.float32),
                "memory_pos_embed": rng.standard_normal((7 * 4096 + 64, 1, 64), np.float32)}
    dec_feed = {"image_embeddings": rng.standard_normal((1, 256, 64, 64), np.float32),
                "point_coords": np.array([[[300.0, 200.0], [0.0, 0.0]]], np.float32),
                "point_labels": np.array([[1.0, -1.0]], np.float32),
                "mask_input": np.zeros((1, 1, 256, 256), np.float32), "has_mask_input": np.zeros(1, np.float32),
                "orig_im_size": np.array([480.0, 640.0], np.float32)}
    models = [("memory_attention", graphs / VIDEO_SET / "memory_attention.onnx", att_feed),
              ("sam_decoder", graphs / "sam_vit_b4" / "sam_vit_b4.decoder.onnx", dec_feed)]
    configs = [dict(threads=2, optimization="all", mem_arena=True), dict(threads=1, optimization="all", mem_arena=True),
               dict(threads=2, optimization="extended", mem_arena=True),
               dict(threads=2, optimization="basic", mem_arena=True),
               dict(threads=2, optimization="disabled", mem_arena=True),
               dict(threads=2, optimization="all", mem_arena=False)]
    rows = []
    for name, path, feed in models:
        if not path.exists():
            continue
        for cfg in configs:
            t0 = time.perf_counter()
            sess = open_session(path, "benchmark", name, **cfg)
            load = time.perf_counter() - t0
            r = timed(lambda: sess.run(None, feed), repeats)
            rows.append({"model": name, **cfg, "session_s": load, **r})
            print(rows[-1], flush=True)
            del sess
    return rows


def child(kind: str, graphs: Path, image: Path, frames: list[Path], repeats: int) -> dict:
    rgb = load_rgb(image)
    if kind == "default":
        return bench_default(frames)
    if kind == "options":
        return {"rows": bench_options(graphs, repeats)}
    if kind == VIDEO_SET:
        return bench_video(graphs / kind, rgb, repeats)
    return bench_sam(graphs / kind, rgb, repeats)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--graphs", type=Path, required=True, help="--out folder of scripts/export_reference_graphs.py")
    ap.add_argument("--image", type=Path, required=True, help="a 640 x 480 frame (e.g. a TUM rgb image)")
    ap.add_argument("--frames", type=Path, nargs="*", default=[], help="frames for the default tracker's fps")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/sam_cost.json"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.graphs, args.image, args.frames, args.repeats)))
        return
    kinds = args.only or [*SAM_SETS, VIDEO_SET, "default", "options"]
    results = json.loads(args.out.read_text()).get("results", {}) if args.out.exists() and args.only else {}
    machine = _common.machine()
    for kind in kinds:
        if kind not in ("default", "options") and not (args.graphs / kind).is_dir():
            print(f"skip {kind}: no {args.graphs / kind}")
            continue
        cmd = [sys.executable, __file__, "--child", kind, "--graphs", str(args.graphs), "--image", str(args.image),
               "--repeats", str(args.repeats), "--frames", *map(str, args.frames or [args.image])]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not line:
            raise SystemExit(f"{kind} failed:\n{proc.stderr[-3000:]}")
        results[kind] = {**json.loads(line[0][7:]), "wall_s": time.perf_counter() - t0,
                         "load_average_after": list(os.getloadavg())}
        print(kind, json.dumps(results[kind])[:400], flush=True)
    summary = tracker_fps(results)
    out = {"benchmark": "sam_cost", "machine": machine, "image": str(args.image.name), "size": "640x480",
           "note": "random-weight graphs (scripts/export_reference_graphs.py); same cost as trained ones. The "
                   "machine is shared: see load averages.", "results": results, "tracker_fps": summary}
    _common.write_json(args.out, out)
    print(json.dumps(summary, indent=1))
    print(f"wrote {args.out}")


def tracker_fps(results: dict) -> dict:
    """Frames per second of SAM + SAM 2 from the measured parts: a SAM 2 step every frame, the SAM
    segmentation (encoder + 1,024-prompt grid) on every frame (worst case: the tracker re-segments a
    frame whose tracked masks cover less than area_threshold) or once per 50-frame group (best case)."""
    video = results.get(VIDEO_SET)
    out = {"default_classical_flow": results.get("default", {}).get("frames_per_s")}
    if not video:
        return out
    for name in SAM_SETS:
        r = results.get(name)
        if not r:
            continue
        seg_ms = r["encoder"]["ms_median"] + r["grid_1024"]["ms"]
        for n in OBJECT_COUNTS:
            step = video["step"][str(n)]["ms"]
            out[f"{name}+sam2, {n} objects"] = {
                "segment_every_frame_fps": 1e3 / (step + seg_ms),
                "segment_every_50_frames_fps": 1e3 / (step + seg_ms / 50)}
    return out


if __name__ == "__main__":
    main()
