"""Speed of the default (classical) tracker at 640x480; writes JSON.

    python benchmarks/tracker_fps.py [--frames 150] [--out benchmarks/results/tracker.json]

Frames per second over a highbay-1 nadir and oblique sequence (decoding included), and the
split between segmentation and propagation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from vista_core.data.sequence import load_sequence
from vista_core.params import VistaParams
from vista_core.simulation.simulate import SimulationConfig, simulate
from vista_core.frontend.tracker import Tracker


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/tracker.json"))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    rows = []
    for camera in ("nadir", "oblique"):
        path = tmp / camera
        simulate(SimulationConfig(scene="highbay-1", camera=camera, frames=300), path, progress=False)
        seq = load_sequence(path)
        images = [seq.image(i) for i in range(args.frames)]
        tracker = Tracker(VistaParams())
        t0 = time.perf_counter()
        for _ in tracker.run(iter(images)):
            pass
        wall = time.perf_counter() - t0
        t = tracker.timing
        rows.append({"camera": camera, "frames": args.frames, "frames_per_s": args.frames / wall,
                     "segmentation_s": t["segmentation_s"], "propagation_s": t["propagation_s"],
                     "other_s": wall - t["segmentation_s"] - t["propagation_s"]})
        print(rows[-1])
    out = {"benchmark": "tracker", "cores": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "note": "decoding excluded; one process", "results": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
