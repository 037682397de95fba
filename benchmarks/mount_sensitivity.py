"""How much the TUM calibration rests on the camera-mount rule's one constant (``MOUNT_DEPTH_CHANGE``).

    python benchmarks/mount_sensitivity.py --run RUN [--values 0.25 1.0] [--out benchmarks/results/mount_sensitivity.json]

RUN: a ``vista map SEQ --preset desk`` run of a sequence with depth images (``benchmarks/real_imagery.py --only
tum`` leaves one in its work folder as ``tum-run``). Its tracks are re-triangulated with the desk preset, the
image timing the run estimated, and each value of the search's depth-change bound; per value the landmarks'
depth error and calibration against the depth images, and the mount's uncertainty carried.
"""

from __future__ import annotations

import argparse
import json
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vista_core.data.files import atomic_write_text  # noqa: E402
from vista_core.evaluation.landmarks import calibration, depth_truth, track_centres  # noqa: E402
from vista_core.mapping import triangulation  # noqa: E402
from vista_core.mapping.runs import landmarks_of, load_run  # noqa: E402
from vista_core.params import from_dict  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--values", type=float, nargs="+", default=[0.25, 1.0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "mount_sensitivity.json")
    args = ap.parse_args()
    run = load_run(args.run)
    seq, tracks = run.sequence(), run.tracks()
    prm = from_dict(run.info["params"]).mapping
    t = run.info["triangulation"]["image_timing"]
    timing = triangulation.ImageTiming(t["offset_s"], t["readout_s"], t["offset_sigma_s"], t["readout_sigma_s"],
                                       t["offset_row"])
    out = {"run": str(args.run), "default": triangulation.MOUNT_DEPTH_CHANGE, "values": {}}
    for value in args.values:
        triangulation.MOUNT_DEPTH_CHANGE = value
        tri = triangulation.triangulate_tracks(tracks, seq.poses, seq.camera, prm, workers=1,
                                               timestamps=seq.timestamps, timing=timing)
        lm, stats = landmarks_of(tracks, tri, seq.poses, seq.camera, seq.root)
        view = types.SimpleNamespace(map=lm, tracks=lambda: tracks, labels=run.labels, info=run.info)
        out["values"][str(value)] = {"landmarks": len(lm), "camera_mount": tri.mount_summary(),
                                     "accuracy": calibration(lm.mu, lm.cov, depth_truth(view, seq, seq.depth),
                                                             track_centres(view, seq.poses))}
        print(f"[mount_sensitivity] {value}: {out['values'][str(value)]['accuracy']['calibration']}", flush=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
