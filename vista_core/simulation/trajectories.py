"""Camera trajectories over a scene: lawnmower, loop and smooth random paths."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from vista_core.data.geometry import make_pose

TRAJECTORIES = ("lawnmower", "lawnmower-cross", "loop", "random")


def _lawnmower(bounds, spacing: float, inset: float, along_y: bool) -> np.ndarray:
    x0, x1, y0, y1 = bounds
    if along_y:
        x0, x1, y0, y1 = y0, y1, x0, x1
    a0, a1 = x0 + inset, x1 - inset
    b0, b1 = y0 + inset, y1 - inset
    lanes = max(2, int(np.ceil((b1 - b0) / spacing)) + 1)
    ys = np.linspace(b0, b1, lanes)
    pts = []
    for k, y in enumerate(ys):
        xs = (a0, a1) if k % 2 == 0 else (a1, a0)
        pts += [(xs[0], y), (xs[1], y)]
    pts = np.array(pts)
    return pts[:, ::-1] if along_y else pts


def _loop(bounds, inset: float, laps: int) -> np.ndarray:
    x0, x1, y0, y1 = bounds
    half = min(x1 - x0, y1 - y0) / 2
    pts = []
    for k in range(laps):
        d = inset + k * (half - inset) * 0.55
        pts += [(x0 + d, y0 + d), (x1 - d, y0 + d), (x1 - d, y1 - d), (x0 + d, y1 - d)]
    pts.append(pts[0])
    return np.array(pts)


def _random(bounds, inset: float, rng: np.random.Generator, waypoints: int = 10) -> np.ndarray:
    x0, x1, y0, y1 = bounds
    return np.stack([rng.uniform(x0 + inset, x1 - inset, waypoints), rng.uniform(y0 + inset, y1 - inset, waypoints)], 1)


def _resample(waypoints: np.ndarray, frames: int, turn_radius: float) -> np.ndarray:
    """``frames`` points at equal arc length along the polyline, corners rounded."""
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    step = max(turn_radius / 20, s[-1] / 20000)
    dense_s = np.arange(0, s[-1] + step / 2, step)
    dense = np.stack([np.interp(dense_s, s, waypoints[:, i]) for i in range(2)], 1)
    sigma = turn_radius / step
    dense = gaussian_filter1d(dense, sigma, axis=0, mode="nearest")
    ds = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(ds)])
    target = np.linspace(0, arc[-1], frames)
    return np.stack([np.interp(target, arc, dense[:, i]) for i in range(2)], 1)


def camera_rotation(yaw: np.ndarray, tilt: float) -> np.ndarray:
    """Camera-to-world rotations (OpenCV axes) for headings ``yaw`` (rad) and a tilt off nadir (rad).

    Image top points along the heading; tilt 0 looks straight down.
    """
    yaw = np.atleast_1d(yaw)
    f = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1)
    left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], 1)
    up = np.array([0.0, 0.0, 1.0])
    z = -np.cos(tilt) * up + np.sin(tilt) * f
    x = -left
    y = np.cross(z, x)
    return np.stack([x, y, z], 2)


def generate(kind: str, bounds, frames: int, altitude: float, tilt_deg: float, footprint: float,
             rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world poses (frames, 4, 4) flying ``kind`` over ``bounds`` at ``altitude``.

    ``footprint`` is the across-track width the camera sees on the ground (m); lawnmower
    lanes overlap by 40 % of it. Oblique cameras face along the path; nadir cameras hold
    their heading, as survey drones do.
    """
    if kind not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {kind!r} (known: {', '.join(TRAJECTORIES)})")
    if frames < 2:
        raise ValueError("a trajectory needs at least 2 frames")
    span = min(bounds[1] - bounds[0], bounds[3] - bounds[2])
    inset = 0.12 * span
    turn = 0.06 * span
    if kind == "lawnmower":
        wp = _lawnmower(bounds, 0.6 * footprint, inset, False)
    elif kind == "lawnmower-cross":
        wp = _lawnmower(bounds, 0.6 * footprint, inset, True)
    elif kind == "loop":
        wp = _loop(bounds, inset, 2)
    else:
        wp = _random(bounds, inset, rng)
    xy = _resample(wp, frames, turn)
    tilt = np.radians(tilt_deg)
    d = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    heading = gaussian_filter1d(heading, max(1.0, frames / 150), mode="nearest")
    if kind == "loop" and tilt_deg >= 1e-6:
        # an oblique camera on a loop keeps the middle of the area in view
        cx, cy = (bounds[0] + bounds[1]) / 2, (bounds[2] + bounds[3]) / 2
        heading = np.unwrap(np.arctan2(cy - xy[:, 1], cx - xy[:, 0]))
        heading = gaussian_filter1d(heading, max(1.0, frames / 150), mode="nearest")
    if tilt_deg < 1e-6:
        # a nadir survey keeps its heading, with a slow wander
        base = {"lawnmower": 0.0, "lawnmower-cross": np.pi / 2}.get(kind, heading[0])
        heading = base + np.radians(3) * np.sin(np.linspace(0, 3 * np.pi, frames) + rng.uniform(0, 6.28))
    z = altitude * (1 + 0.02 * np.sin(np.linspace(0, 4 * np.pi, frames) + rng.uniform(0, 6.28)))
    pos = np.column_stack([xy, z])
    return make_pose(camera_rotation(heading, tilt), pos)
