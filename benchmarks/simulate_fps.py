"""Rendering speed of `vista simulate` at 640x480 on this machine; writes JSON.

    python benchmarks/simulate_fps.py [--frames 300] [--out benchmarks/results/simulate.json]

Per scene and camera: frames/s of a whole `simulate` run (pool start-up included) and the
single-process time per frame split into ray casting + shading and the sensor/encode step.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from vista_core.simulation import render as R
from vista_core.simulation.appearance import appearance_for
from vista_core.simulation.layout import build_layout
from vista_core.simulation.simulate import SimulationConfig, simulate
from vista_core.simulation.trajectories import generate


def single_process(cfg: SimulationConfig, frames: int = 30) -> dict:
    cfg = cfg.resolved()
    layout = build_layout(cfg.scene, cfg.world_seed)
    app = appearance_for(cfg.scene, cfg.world_seed, cfg.season)
    cam = cfg.camera_model()
    poses = generate(cfg.trajectory, layout.bounds, cfg.frames, cfg.altitude, cfg.tilt,
                     cfg.width * cfg.altitude / cfg.fx, np.random.default_rng(0))
    renderer, sensor = R.Renderer(app, cam), R.Sensor(cam, cfg.noise, 0)
    renderer.render(poses[0])
    t_render = t_sensor = 0.0
    for i in np.linspace(0, len(poses) - 1, frames).astype(int):
        t0 = time.perf_counter()
        rgb, _, _ = renderer.render(poses[i])
        t1 = time.perf_counter()
        sensor(rgb, np.random.default_rng(i))
        t_sensor += time.perf_counter() - t1
        t_render += t1 - t0
    return {"render_ms": 1000 * t_render / frames, "sensor_ms": 1000 * t_sensor / frames}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/simulate.json"))
    args = ap.parse_args()
    results = []
    tmp = Path(tempfile.mkdtemp())
    try:
        for scene, camera, season in [("highbay-1", "nadir", None), ("highbay-1", "oblique", None),
                                      ("forest", "nadir", "summer-1"), ("forest", "oblique", "winter-1")]:
            cfg = SimulationConfig(scene=scene, camera=camera, season=season, frames=args.frames)
            res = simulate(cfg, tmp / f"{scene}-{camera}", progress=False)
            row = {"scene": scene, "camera": camera, "season": res.config.season, "frames": res.frames,
                   "width": cfg.width, "height": cfg.height, "total_s": round(res.seconds, 2),
                   "frames_per_s": round(res.render_fps, 1),
                   "steady_frames_per_s": round(res.extra["steady_frames_per_s"], 1),
                   **{k: round(v, 2) for k, v in single_process(cfg).items()}}
            print(row)
            results.append(row)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"benchmark": "simulate", "cores": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
