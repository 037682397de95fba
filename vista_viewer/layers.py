"""The inspector's scene, as layers that keep the handles viser returns and update them in place.

One set of layers per view (each browser connection has its own). Names, one per node::

    /map_a, /map_b                 each map's frame (B's is moved by the placement)
      landmarks                    points: Ω inliers in the map's colour, the rest grey
      ellipsoids                   k-sigma covariance ellipsoids, low-polygon (one batched mesh)
      trajectory, frustums/fNNN    the camera path and a few cameras
      current_camera               the frame shown in the Tracks panel, with its image
      windows                      submap windows (all, or only the selected pair's)
      matched, selected_window     the selected pair's landmarks and windows
      support_windows              the windows of the pairs behind the localisation
      track/...                    the selected track: landmark, full ellipsoid, cameras, rays (made once)
    /matches/lines                 the selected pair's associations, A to B as B is placed
"""

from __future__ import annotations

import numpy as np

from vista_core.mapping.landmark_map import ellipsoid_instances
from vista_viewer import scene as S
from vista_viewer.state import MapData

MAX_FRUSTUMS = 16
GREY = (110, 110, 110)
LOW_POLY = 0      # icosphere subdivisions for the many ellipsoids: 20 faces each
FULL_POLY = 2     # for the selected neighbourhood: 320 faces each
TRACK_CAMERAS = 12      # the cameras drawn for a selected track, at most
MAX_ELLIPSOIDS = 20_000  # beyond this many landmarks, points only (a weak GPU would not cope)


def _sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.uint32)


class MapLayer:
    """One map's nodes under /map_{key}."""

    def __init__(self, scene, m: MapData, unit: float, k_sigma: float, show_frustums: bool = True,
                 show_ellipsoids: bool = True):
        self.scene, self.m, self.unit = scene, m, unit
        self.root = f"/map_{m.key}"
        self.color = np.array(S.MAP_COLORS[m.key], np.uint8)
        self.frame = scene.add_frame(self.root, show_axes=False)
        mu = m.mu.astype(np.float32) if len(m.mu) else np.zeros((1, 3), np.float32)
        self.points = scene.add_point_cloud(f"{self.root}/landmarks", mu, np.tile(self.color, (len(mu), 1)),
                                            point_size=0.04 * unit, point_shape="circle", visible=len(m.mu) > 0)
        self.ellipsoids = None
        if 0 < len(m.mu) <= MAX_ELLIPSOIDS:
            v, f = _sphere(LOW_POLY)
            wxyz, radii = ellipsoid_instances(m.run.map.cov, k_sigma)
            self.ellipsoids = scene.add_batched_meshes_simple(
                f"{self.root}/ellipsoids", v, f, batched_wxyzs=wxyz.astype(np.float32),
                batched_positions=mu, batched_scales=np.maximum(radii, 1e-4).astype(np.float32),
                batched_colors=tuple(int(x) for x in self.color), opacity=0.3, lod="off", cast_shadow=False,
                receive_shadow=False, visible=show_ellipsoids)
        self.trajectory = None
        self.frustums = []
        self.current = None
        if m.sequence is not None:
            poses = m.sequence.poses
            self.trajectory = scene.add_line_segments(f"{self.root}/trajectory",
                                                      S.viser_segments(S.polyline_segments(poses[:, :3, 3])),
                                                      tuple(int(x) for x in self.color), thickness=2.0,
                                                      thickness_units="screen")
            cam = m.sequence.camera
            fov = float(2 * np.arctan2(cam.height / 2, cam.fy))
            for k in S.subsample(len(poses), MAX_FRUSTUMS):
                wxyz, pos = S.pose_wxyz_position(poses[k])
                self.frustums.append(scene.add_camera_frustum(
                    f"{self.root}/frustums/f{k:06d}", fov=fov, aspect=cam.width / cam.height, scale=0.15 * unit,
                    wxyz=wxyz, position=pos, color=tuple(int(x) for x in self.color), thickness=1.5,
                    thickness_units="screen", visible=show_frustums))
        z = (float(m.mu[:, 2].min()), float(m.mu[:, 2].max())) if len(m.mu) else (0.0, 0.0)
        self.z_range = z
        self.windows = scene.add_line_segments(f"{self.root}/windows", S.viser_segments(np.zeros((0, 2, 3))),
                                               tuple(int(x) for x in self.color), thickness=1.0,
                                               thickness_units="screen", visible=False)
        self.selected_window = scene.add_line_segments(f"{self.root}/selected_window",
                                                       S.viser_segments(np.zeros((0, 2, 3))),
                                                       S.HIGHLIGHT, thickness=3.0, thickness_units="screen",
                                                       visible=False)
        self.support = scene.add_line_segments(f"{self.root}/support_windows", S.viser_segments(np.zeros((0, 2, 3))),
                                               S.SUPPORT, thickness=2.0, thickness_units="screen", visible=False)
        self.matched = scene.add_point_cloud(f"{self.root}/matched", np.zeros((1, 3), np.float32),
                                             np.zeros((1, 3), np.uint8), point_size=0.1 * unit,
                                             point_shape="diamond", visible=False)
        self._inliers = None

    # ------------------------------------------------------------------ updates
    def place(self, T: np.ndarray) -> None:
        wxyz, pos = S.pose_wxyz_position(T)
        self.frame.wxyz, self.frame.position = wxyz, pos

    def set_inliers(self, inliers: np.ndarray | None) -> None:
        """Landmarks left out of the submaps (by Ω or the σ gate) in grey (only when the verdict changed)."""
        if inliers is None or len(self.m.mu) == 0:
            return
        inliers = np.asarray(inliers, bool)
        if self._inliers is not None and np.array_equal(inliers, self._inliers):
            return
        colors = np.tile(np.array(GREY, np.uint8), (len(inliers), 1))
        colors[inliers] = self.color
        self.points.colors = colors
        self._inliers = inliers

    def set_ellipsoid_scale(self, k_sigma: float) -> None:
        if self.ellipsoids is not None:
            _, radii = ellipsoid_instances(self.m.run.map.cov, k_sigma)
            self.ellipsoids.batched_scales = np.maximum(radii, 1e-4).astype(np.float32)

    def show_ellipsoids(self, on: bool) -> None:
        if self.ellipsoids is not None:
            self.ellipsoids.visible = on

    def show_frustums(self, on: bool) -> None:
        for f in self.frustums:
            f.visible = on

    def set_windows(self, centers: np.ndarray | None, size: float, visible: bool) -> None:
        if not visible or centers is None or len(centers) == 0:
            self.windows.visible = False
            return
        self.windows.points = S.viser_segments(S.window_boxes(centers, size, self.z_range))
        self.windows.visible = True

    def set_support(self, centers: np.ndarray | None, size: float) -> None:
        """The windows of the pairs behind the localisation (None: hidden)."""
        if centers is None or len(centers) == 0:
            self.support.visible = False
            return
        self.support.points = S.viser_segments(S.window_boxes(centers, size, self.z_range))
        self.support.visible = True

    def set_selected_window(self, center: np.ndarray | None, size: float) -> None:
        if center is None:
            self.selected_window.visible = False
            return
        self.selected_window.points = S.viser_segments(S.window_boxes(np.asarray(center)[None], size, self.z_range))
        self.selected_window.visible = True

    def set_matched(self, points: np.ndarray | None, colors: np.ndarray | None) -> None:
        if points is None or len(points) == 0:
            self.matched.visible = False
            return
        self.matched.points = np.asarray(points, np.float32)
        self.matched.colors = np.asarray(colors, np.uint8)
        self.matched.visible = True

    def set_current_camera(self, pose: np.ndarray, image: np.ndarray) -> None:
        cam = self.m.sequence.camera
        wxyz, pos = S.pose_wxyz_position(pose)
        if self.current is None:
            self.current = self.scene.add_camera_frustum(
                f"{self.root}/current_camera", fov=float(2 * np.arctan2(cam.height / 2, cam.fy)),
                aspect=cam.width / cam.height, scale=0.4 * self.unit, wxyz=wxyz, position=pos, image=image,
                color=S.HIGHLIGHT, thickness=2.0, thickness_units="screen")
        else:
            self.current.wxyz, self.current.position, self.current.image = wxyz, pos, image


class PairLayer:
    """The selected pair's association lines (world frame: A's landmark to B's where B is placed), each in its
    verdict's colour (created with per-vertex colours: see ``scene.segment_colors``)."""

    def __init__(self, scene):
        self.lines = scene.add_line_segments("/matches/lines", S.viser_segments(np.zeros((0, 2, 3))),
                                             S.segment_colors(S.UNKNOWN, 1), thickness=3.0,
                                             thickness_units="screen", visible=False)

    def set(self, segments: np.ndarray | None, colors: np.ndarray | None) -> None:
        if segments is None or len(segments) == 0:
            self.lines.visible = False
            return
        self.lines.points = np.asarray(segments, np.float32)
        self.lines.colors = S.segment_colors(colors, len(segments))
        self.lines.visible = True

    def move(self, segments: np.ndarray) -> None:
        """The same lines between moved end points (B placed elsewhere): only the points are sent."""
        self.lines.points = np.asarray(segments, np.float32)


class _TrackNodes:
    """One map's nodes for a selected track, made once and then updated in place."""

    def __init__(self, scene, m: MapData, unit: float):
        root = f"/map_{m.key}/track"
        one = np.zeros((1, 3), np.float32)
        self.landmark = scene.add_point_cloud(f"{root}/landmark", one, np.array([S.HIGHLIGHT], np.uint8),
                                              point_size=0.12 * unit, point_shape="circle", visible=False)
        v, f = _sphere(FULL_POLY)
        self.ellipsoid = scene.add_batched_meshes_simple(
            f"{root}/ellipsoid", v, f, batched_wxyzs=np.array([[1.0, 0, 0, 0]], np.float32), batched_positions=one,
            batched_scales=np.full((1, 3), 1e-4, np.float32), batched_colors=S.HIGHLIGHT, opacity=0.6, lod="off",
            visible=False)
        self.cameras = []
        if m.sequence is not None:
            cam = m.sequence.camera
            fov = float(2 * np.arctan2(cam.height / 2, cam.fy))
            self.cameras = [scene.add_camera_frustum(f"{root}/cameras/c{k:02d}", fov=fov, aspect=cam.width / cam.height,
                                                     scale=0.12 * unit, color=S.HIGHLIGHT, thickness=1.5,
                                                     thickness_units="screen", visible=False)
                            for k in range(TRACK_CAMERAS)]
        self.rays = scene.add_line_segments(f"{root}/rays", S.viser_segments(np.zeros((0, 2, 3))), S.HIGHLIGHT,
                                            thickness=1.0, thickness_units="screen", visible=False)

    def handles(self) -> list:
        return [self.landmark, self.ellipsoid, *self.cameras, self.rays]

    def hide(self) -> None:
        for h in self.handles():
            h.visible = False


class TrackLayer:
    """The selected track of one map: its landmark, its ellipsoid in full, the cameras that saw it, their rays.

    Each map's nodes are made the first time one of its tracks is shown, then moved and shown or
    hidden in place: picking another track sends poses and points, not new nodes."""

    def __init__(self, scene, unit: float = 1.0):
        self.scene, self.unit = scene, unit
        self._nodes: dict[str, _TrackNodes] = {}
        self._shown: str | None = None   # the key of the map whose track is shown
        self._ellipsoid = None           # (handle, covariance (1, 3, 3)) of the shown landmark

    @property
    def handles(self) -> list:
        """The visible nodes of the shown track."""
        nodes = self._nodes.get(self._shown)
        return [] if nodes is None else [h for h in nodes.handles() if h.visible]

    def clear(self) -> None:
        for nodes in self._nodes.values():
            nodes.hide()
        self._shown = None
        self._ellipsoid = None

    def set_k_sigma(self, k_sigma: float) -> None:
        """Rescale the shown ellipsoid in place (only its scales are sent, not the track's nodes again)."""
        if self._ellipsoid is not None:
            handle, cov = self._ellipsoid
            _, radii = ellipsoid_instances(cov, k_sigma)
            handle.batched_scales = np.maximum(radii, 1e-4).astype(np.float32)

    def show(self, m: MapData, track: int, k_sigma: float) -> None:
        if m.tracks is None or track not in m.track_rows:
            self.clear()
            return
        if self._shown is not None and self._shown != m.key:
            self._nodes[self._shown].hide()
        nodes = self._nodes.get(m.key)
        if nodes is None:
            nodes = self._nodes[m.key] = _TrackNodes(self.scene, m, self.unit)
        self._shown = m.key
        lm = m.landmark_of.get(track)
        frames, _ = m.tracks.detections(m.track_rows[track])
        self._ellipsoid = None
        if lm is not None:
            p = m.mu[lm][None].astype(np.float32)
            nodes.landmark.points = p
            wxyz, radii = ellipsoid_instances(m.run.map.cov[lm][None], k_sigma)
            nodes.ellipsoid.batched_positions = p
            nodes.ellipsoid.batched_wxyzs = wxyz.astype(np.float32)
            nodes.ellipsoid.batched_scales = np.maximum(radii, 1e-4).astype(np.float32)
            self._ellipsoid = (nodes.ellipsoid, m.run.map.cov[lm][None])
        nodes.landmark.visible = nodes.ellipsoid.visible = lm is not None
        seen = frames[S.subsample(len(frames), TRACK_CAMERAS)] if m.sequence is not None else frames[:0]
        for k, handle in enumerate(nodes.cameras):
            if k < len(seen):
                handle.wxyz, handle.position = S.pose_wxyz_position(m.sequence.poses[seen[k]])
            handle.visible = k < len(seen)
        if lm is not None and len(seen):
            centres = m.sequence.poses[seen, :3, 3]
            nodes.rays.points = np.stack([centres, np.repeat(m.mu[lm][None], len(centres), 0)], 1).astype(np.float32)
        nodes.rays.visible = lm is not None and len(seen) > 0

    def points(self, m: MapData, track: int) -> np.ndarray:
        """What framing the track shows: its landmark and the cameras that saw it (map frame)."""
        out = []
        lm = m.landmark_of.get(track)
        if lm is not None:
            out.append(m.mu[lm][None])
        if m.sequence is not None and m.tracks is not None and track in m.track_rows:
            frames, _ = m.tracks.detections(m.track_rows[track])
            out.append(m.sequence.poses[frames, :3, 3])
        return np.concatenate(out) if out else np.zeros((0, 3))


# ----------------------------------------------------------------------------- framing

def framing(points: np.ndarray, fov: float = np.radians(60.0), elevation_deg: float = 55.0,
            azimuth_deg: float = -90.0, margin: float = 1.0) -> tuple[np.ndarray, np.ndarray] | None:
    """(camera position, look-at point) that frames ``points`` (N, 3; world), seen from above at an angle."""
    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return None
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.5)
    dist = margin * radius / np.sin(fov / 2)
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return centre + dist * direction, centre
