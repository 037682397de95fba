"""Write a simulated camera sequence in the dataset layout, with full ground truth."""

from __future__ import annotations

import json
import os
import time
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from vista_core.errors import VistaError
from vista_core.data.sequence import Camera, GroundTruthObject, format_tum, write_camera, write_groundtruth
from vista_core.data.geometry import invert_pose, make_pose, rot_z
from vista_core.data.files import atomic_directory, atomic_write_text
from vista_core.runtime.parallel import imap, worker_count
from vista_core.runtime.progress import bar as progress_bar
from vista_core.simulation import render as render_mod
from vista_core.simulation.appearance import INDOOR_SEASON, SEASONS, appearance_for
from vista_core.simulation.layout import SCENES, build_layout
from vista_core.simulation.trajectories import TRAJECTORIES, generate


class SimulationError(VistaError):
    """A simulation cannot be made as configured; the message says which setting."""


@dataclass(frozen=True)
class SimulationConfig:
    """One simulated sequence. ``None`` fields take the scene's defaults."""

    scene: str = "highbay-1"
    camera: str = "nadir"                # nadir | oblique
    season: str | None = None            # forest seasons; the highbay is 'indoor'
    trajectory: str | None = None        # lawnmower (nadir default) | lawnmower-cross | loop (oblique default) | random
    frames: int | None = None
    seed: int = 0                        # odometry frame, drift, sensor noise
    world_seed: int = 0                  # object layout, shared by all sequences of a scene
    width: int = 640
    height: int = 480
    fx: float = 500.0
    fy: float = 500.0
    distortion: tuple[float, ...] = ()
    tilt: float | None = None            # deg off nadir; oblique default 45
    altitude: float | None = None        # m above the ground
    drift: float = 1.0                   # multiplies the scene's odometry drift; 0 = perfect odometry
    odom_frame: str = "random"           # random: a yaw and offset of its own per flight | takeoff: the shared pad's
    coverage: float = 1.0                # share of the object area's width and length the flight covers (centred)
    noise: float = 2.5                   # sensor read noise, grey levels (std)
    fps: float = 10.0
    image_format: str = "jpg"            # jpg | png
    workers: int = 0                     # render processes; 0 = all cores

    def resolved(self) -> "SimulationConfig":
        if self.scene not in SCENES:
            raise SimulationError(f"unknown scene {self.scene!r} (known: {', '.join(SCENES)})")
        if self.camera not in ("nadir", "oblique"):
            raise SimulationError(f"unknown camera {self.camera!r} (use nadir or oblique)")
        indoor = self.scene.startswith("highbay")
        season = self.season or (INDOOR_SEASON if indoor else "summer-1")
        if indoor and season != INDOOR_SEASON:
            raise SimulationError(f"scene {self.scene} is indoors and has no seasons (got --season {season})")
        if not indoor and season not in SEASONS:
            raise SimulationError(f"unknown season {season!r} (known: {', '.join(SEASONS)})")
        traj = self.trajectory or ("lawnmower" if self.camera == "nadir" else "loop")
        if traj not in TRAJECTORIES:
            raise SimulationError(f"unknown trajectory {traj!r} (known: {', '.join(TRAJECTORIES)})")
        tilt = self.tilt if self.tilt is not None else (0.0 if self.camera == "nadir" else 45.0)
        if not 0 <= tilt < 80:
            raise SimulationError("tilt must be in [0, 80) degrees off nadir")
        alt = self.altitude or ((3.5 if self.camera == "nadir" else 3.0) if indoor else (40.0 if self.camera == "nadir" else 35.0))
        frames = self.frames or (300 if indoor else 400)
        if frames < 2:
            raise SimulationError("frames must be at least 2")
        if self.image_format not in ("jpg", "png"):
            raise SimulationError("image format must be jpg or png")
        if self.width < 16 or self.height < 16:
            raise SimulationError("image size must be at least 16 x 16")
        if self.drift < 0 or self.noise < 0:
            raise SimulationError("drift and noise must not be negative")
        if not 0.05 <= self.coverage <= 1.0:
            raise SimulationError(f"coverage must be in [0.05, 1] (a share of the area's sides), got {self.coverage}")
        if self.odom_frame not in ODOM_FRAMES:
            raise SimulationError(f"unknown odometry frame {self.odom_frame!r} (use {' or '.join(ODOM_FRAMES)})")
        return replace(self, season=season, trajectory=traj, tilt=float(tilt), altitude=float(alt), frames=int(frames))

    def camera_model(self) -> Camera:
        return Camera(self.width, self.height, self.fx, self.fy, (self.width - 1) / 2, (self.height - 1) / 2,
                      tuple(self.distortion))

    def sequence_seed(self) -> int:
        """Seed of the odometry frame, drift and sensor noise: differs for every flight."""
        key = f"{self.seed}/{self.scene}/{self.camera}/{self.season}/{self.trajectory}".encode()
        return zlib.crc32(key)

    def path_seed(self) -> int:
        """Seed of the flown path: the same seed flies the same path in every season."""
        return zlib.crc32(f"{self.seed}/{self.scene}/{self.camera}/{self.trajectory}".encode())


# odometry drift per scene: position random walk (m per sqrt(m) travelled), yaw random walk (deg per sqrt(m))
DRIFT = {"highbay": (0.01, 0.1), "forest": (0.04, 0.02)}

# where a flight's odometry frame lies: its own random yaw and offset near its start (the honest global
# localisation case), or the shared take-off pad's, as VIO frames of flights from one spot are
ODOM_FRAMES = ("random", "takeoff")
TAKEOFF_HEADING_SD_DEG = 2.0     # heading spread of flights started from one pad
TAKEOFF_POSITION_SD = 0.02       # position spread, times the scene's scale (altitude)


def covered_bounds(bounds: tuple[float, float, float, float], coverage: float) -> tuple[float, float, float, float]:
    """The part of the object area (xmin, xmax, ymin, ymax) a flight of this coverage flies over: centred."""
    if coverage >= 1.0:
        return bounds
    x0, x1, y0, y1 = bounds
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, coverage * (x1 - x0) / 2, coverage * (y1 - y0) / 2
    return cx - hx, cx + hx, cy - hy, cy + hy


def takeoff_pad(bounds: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(x, y, heading) of a scene's take-off pad: the object area's south-west corner, facing +x."""
    return float(bounds[0]), float(bounds[2]), 0.0


def odometry_frame(kind: str, start: np.ndarray, bounds, scale: float, rng: np.random.Generator,
                   sequence_seed: int) -> np.ndarray:
    """T_world_odom of a flight starting at ``start``: its own random frame, or the take-off pad's."""
    frame = make_pose(rot_z(rng.uniform(-np.pi, np.pi)),
                      [start[0] + rng.normal(0, 0.1 * scale), start[1] + rng.normal(0, 0.1 * scale), 0.0])
    if kind == "random":
        return frame
    pad = np.random.default_rng([sequence_seed, 7411])  # its own stream: the random frame's draws stay as they were
    x, y, heading = takeoff_pad(bounds)
    return make_pose(rot_z(heading + np.radians(pad.normal(0, TAKEOFF_HEADING_SD_DEG))),
                     [x + pad.normal(0, TAKEOFF_POSITION_SD * scale), y + pad.normal(0, TAKEOFF_POSITION_SD * scale), 0.0])


def odometry(poses_world: np.ndarray, rng: np.random.Generator, pos_walk: float, yaw_walk_deg: float) -> np.ndarray:
    """Camera poses as a VIO would estimate them in the world: drift on position and yaw only.

    Each step's true displacement is rotated by the current yaw error, and a random-walk
    position error is added; roll and pitch stay exact (gravity is observable).
    """
    p = poses_world[:, :3, 3]
    step = np.diff(p, axis=0)
    dist = np.linalg.norm(step, axis=1)
    yaw_err = np.concatenate([[0.0], np.cumsum(rng.normal(0, 1, len(dist)) * np.radians(yaw_walk_deg) * np.sqrt(dist))])
    pos_noise = rng.normal(0, 1, (len(dist), 3)) * pos_walk * np.sqrt(dist)[:, None] * np.array([1, 1, 0.3])
    rz = rot_z(yaw_err[1:])
    est_steps = np.einsum("nij,nj->ni", rz, step) + pos_noise
    est_p = np.vstack([p[:1], p[:1] + np.cumsum(est_steps, axis=0)])
    est_r = rot_z(yaw_err) @ poses_world[:, :3, :3]
    return make_pose(est_r, est_p)


# ----------------------------------------------------------------------------- rendering

class _FrameWriter:
    """Renders and writes frames; sent once to each pool worker, which builds its renderer on first use."""

    def __init__(self, appearance, camera: Camera, poses: np.ndarray, seed: int, noise: float, out: Path, fmt: str):
        self.appearance, self.camera, self.poses = appearance, camera, poses
        self.seed, self.noise, self.out, self.format = seed, noise, out, fmt
        self._renderer = None
        self._sensor = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_renderer": None, "_sensor": None}

    def write(self, index: int) -> int:
        if self._renderer is None:
            self._renderer = render_mod.Renderer(self.appearance, self.camera)
            self._sensor = render_mod.Sensor(self.camera, self.noise, self.seed)
        rgb, ids, _ = self._renderer.render(self.poses[index])
        img = self._sensor(rgb, np.random.default_rng([self.seed, index]))
        stem = f"{index:06d}"
        if self.format == "jpg":
            ok = cv2.imwrite(str(self.out / "images" / f"{stem}.jpg"), img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 94])
        else:
            ok = cv2.imwrite(str(self.out / "images" / f"{stem}.png"), img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
        ok &= cv2.imwrite(str(self.out / "masks" / f"{stem}.png"), ids, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise OSError(f"could not write frame {stem} to {self.out}")
        return index


def _write_frame(writer: _FrameWriter, index: int) -> int:
    return writer.write(index)


def _one_opencv_thread() -> None:
    cv2.setNumThreads(1)  # a pool worker: the pool already uses every core


@dataclass
class SimulationResult:
    path: Path
    config: SimulationConfig
    frames: int
    objects: int
    path_length_m: float
    seconds: float
    render_fps: float
    extra: dict = field(default_factory=dict)


def simulate(config: SimulationConfig, out: str | os.PathLike, overwrite: bool = False,
             progress: bool = True) -> SimulationResult:
    """Render ``config`` into the sequence folder ``out`` (written whole, or not at all)."""
    cfg = config.resolved()
    t0 = time.perf_counter()
    layout = build_layout(cfg.scene, cfg.world_seed)
    appearance = appearance_for(cfg.scene, cfg.world_seed, cfg.season)
    camera = cfg.camera_model()
    footprint = cfg.width * cfg.altitude / cfg.fx * (1 if cfg.tilt < 1 else 0.8)
    poses_world = generate(cfg.trajectory, covered_bounds(layout.bounds, cfg.coverage), cfg.frames, cfg.altitude,
                           cfg.tilt, footprint, np.random.default_rng(cfg.path_seed()))
    rng = np.random.default_rng(cfg.sequence_seed())
    pos_walk, yaw_walk = DRIFT["highbay" if layout.indoor else "forest"]
    est_world = odometry(poses_world, rng, pos_walk * cfg.drift, yaw_walk * cfg.drift)
    t_world_odom = odometry_frame(cfg.odom_frame, poses_world[0, :3, 3], layout.bounds, layout.scale, rng,
                                  cfg.sequence_seed())
    poses_odom = invert_pose(t_world_odom)[None] @ est_world
    stamps = np.arange(cfg.frames) / cfg.fps

    with atomic_directory(out, overwrite) as tmp:
        (tmp / "images").mkdir()
        (tmp / "masks").mkdir()
        write_camera(tmp / "camera.json", camera)
        atomic_write_text(tmp / "poses.txt", format_tum(stamps, poses_odom, "camera-to-odometry, simulated VIO"))
        atomic_write_text(tmp / "groundtruth_poses.txt", format_tum(stamps, poses_world, "camera-to-world, ground truth"))
        write_groundtruth(tmp / "groundtruth.json", t_world_odom,
                          [GroundTruthObject(o.id, tuple(o.center), tuple(o.size), o.label) for o in layout.objects])
        writer = _FrameWriter(appearance, camera, poses_world, cfg.sequence_seed(), cfg.noise, tmp, cfg.image_format)
        workers = worker_count(cfg.workers)
        t_render = time.perf_counter()
        done_at: list[float] = []
        bar = progress_bar(cfg.frames, f"rendering {Path(out).name}", "frame") if progress else None
        try:
            for _ in imap(_write_frame, range(cfg.frames), writer, workers, min_jobs=17, chunksize=4, ordered=False,
                          setup=_one_opencv_thread if workers > 1 else None):
                done_at.append(time.perf_counter())
                if bar:
                    bar.update()
        finally:
            if bar:
                bar.close()
        render_s = time.perf_counter() - t_render
        meta = {"generator": "vista simulate", **asdict(cfg), "sequence_seed": cfg.sequence_seed(), "path_seed": cfg.path_seed(),
                "drift_position_walk_m_per_sqrt_m": pos_walk * cfg.drift,
                "drift_yaw_walk_deg_per_sqrt_m": yaw_walk * cfg.drift,
                "bounds": list(layout.bounds)}
        atomic_write_text(tmp / "simulation.json", json.dumps(meta, indent=2) + "\n")
    length = float(np.linalg.norm(np.diff(poses_world[:, :3, 3], axis=0), axis=1).sum())
    # steady state: from the first finished chunk on, so pool start-up is not counted
    k = min(len(done_at) - 1, max(1, len(done_at) // 10))
    steady = (len(done_at) - 1 - k) / (done_at[-1] - done_at[k]) if len(done_at) > k + 1 and done_at[-1] > done_at[k] else 0.0
    return SimulationResult(Path(out), cfg, cfg.frames, len(layout.objects), length,
                            time.perf_counter() - t0, cfg.frames / render_s if render_s > 0 else 0.0,
                            {"steady_frames_per_s": steady})
