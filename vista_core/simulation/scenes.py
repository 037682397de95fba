"""Scene layouts (where every object is) and their appearance per season.

A layout depends only on the scene name and the world seed, so every camera, trajectory
and season of a scene sees the same objects at the same places. The appearance (colours,
snow, sun, shadows, the ground texture) depends on the season.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

SCENES = ("highbay-0", "highbay-1", "forest")
SEASONS = ("summer-1", "summer-2", "winter-1", "winter-2", "early-spring", "late-spring")
INDOOR_SEASON = "indoor"

# materials of mesh faces: the season decides their colour
GENERIC, DECIDUOUS, CONIFER, TRUNK, ROCK, BUSH = range(6)


@dataclass
class SceneObject:
    id: int
    label: str
    center: np.ndarray        # (3,) world, centre of the axis-aligned box
    size: np.ndarray          # (3,) extents of the axis-aligned box
    color: np.ndarray         # (3,) base RGB in [0, 1]
    polygon: np.ndarray | None = None  # (K, 2) for flat ground objects (decals)


@dataclass
class Layout:
    """Where everything is. ``bounds`` = (xmin, xmax, ymin, ymax) of the object area (m)."""

    name: str
    bounds: tuple[float, float, float, float]
    margin: float                     # ground drawn this far beyond bounds (m)
    resolution: float                 # ground texel size (m)
    indoor: bool
    objects: list[SceneObject]
    vertices: np.ndarray              # (V, 3) float32, all meshes
    faces: np.ndarray                 # (F, 3) int32
    face_object: np.ndarray           # (F,) index into objects
    face_material: np.ndarray         # (F,) material code
    water: list[np.ndarray] = field(default_factory=list)    # polygons (K, 2)
    patches: list[np.ndarray] = field(default_factory=list)  # open patches, polygons (K, 2)
    seed: int = 0

    @property
    def extent(self) -> tuple[float, float, float, float]:
        x0, x1, y0, y1 = self.bounds
        m = self.margin
        return x0 - m, x1 + m, y0 - m, y1 + m

    @property
    def scale(self) -> float:
        """Typical flying altitude of the scene (m): distances scale with it."""
        return 3.5 if self.indoor else 40.0


# ----------------------------------------------------------------------------- meshes

def _box(sx: float, sy: float, sz: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh
    m = trimesh.creation.box(extents=(sx, sy, sz))
    m.apply_translation((0, 0, sz / 2))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _cylinder(r: float, h: float, sections: int = 10) -> tuple[np.ndarray, np.ndarray]:
    import trimesh
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    m.apply_translation((0, 0, h / 2))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _cone(r: float, h: float, sections: int = 10) -> tuple[np.ndarray, np.ndarray]:
    import trimesh
    m = trimesh.creation.cone(radius=r, height=h, sections=sections)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _ellipsoid(rx: float, ry: float, rz: float, subdivisions: int = 1,
               rng: np.random.Generator | None = None, jitter: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices).copy()
    if rng is not None and jitter > 0:
        v *= (1 + rng.uniform(-jitter, jitter, size=(len(v), 1)))
    return v * np.array([rx, ry, rz]), np.asarray(m.faces)


class _MeshBuilder:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.n = 0

    def add(self, part: tuple[np.ndarray, np.ndarray], obj_index: int, material: int,
            offset: np.ndarray, yaw: float = 0.0) -> None:
        v, f = part
        c, s = np.cos(yaw), np.sin(yaw)
        r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        self.v.append(v @ r.T + offset)
        self.f.append(f + self.n)
        self.n += len(v)
        self.obj.append(np.full(len(f), obj_index, np.int32))
        self.mat.append(np.full(len(f), material, np.int8))

    def add_object(self, index: int, label: str, parts, color, xy, yaw: float) -> "SceneObject":
        """Add an object made of (mesh, material, offset) parts standing at ``xy``; its ground truth."""
        first = len(self.v)
        for part, mat, off in parts:
            self.add(part, index, mat, np.array([xy[0], xy[1], 0.0]) + off, yaw)
        v = np.concatenate(self.v[first:])
        lo, hi = v.min(0), v.max(0)
        return SceneObject(index + 1, label, (lo + hi) / 2, hi - lo, np.asarray(color, float) / 255)

    def arrays(self) -> tuple[np.ndarray, ...]:
        if not self.v:
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                    np.zeros(0, np.int32), np.zeros(0, np.int8))
        return (np.concatenate(self.v).astype(np.float32), np.concatenate(self.f).astype(np.int32),
                np.concatenate(self.obj), np.concatenate(self.mat))


# ----------------------------------------------------------------------------- placement

class _Placer:
    """Rejection sampling of non-overlapping discs inside the bounds, outside forbidden polygons."""

    def __init__(self, bounds, rng: np.random.Generator, forbidden: list[np.ndarray] = ()):
        self.bounds = bounds
        self.rng = rng
        self.xy = np.zeros((0, 2))
        self.r = np.zeros(0)
        self.forbidden = [p.astype(np.float32) for p in forbidden]

    def place(self, radius: float, gap: float, edge: float = 0.0, tries: int = 60) -> np.ndarray | None:
        x0, x1, y0, y1 = self.bounds
        for _ in range(tries):
            p = np.array([self.rng.uniform(x0 + radius + edge, x1 - radius - edge),
                          self.rng.uniform(y0 + radius + edge, y1 - radius - edge)])
            if len(self.r) and np.any(np.hypot(*(self.xy - p).T) < self.r + radius + gap):
                continue
            if any(cv2.pointPolygonTest(poly, (float(p[0]), float(p[1])), True) > -radius for poly in self.forbidden):
                continue
            self.xy = np.vstack([self.xy, p])
            self.r = np.append(self.r, radius)
            return p
        return None


def _polygon_object(oid: int, label: str, poly: np.ndarray, color, thickness: float = 0.002) -> SceneObject:
    lo, hi = poly.min(0), poly.max(0)
    # centroid of the polygon area, so the centre lies on convex shapes
    m = cv2.moments(poly.astype(np.float32))
    c = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]) if abs(m["m00"]) > 1e-12 else poly.mean(0)
    return SceneObject(oid, label, np.array([c[0], c[1], thickness / 2]),
                       np.array([hi[0] - lo[0], hi[1] - lo[1], thickness]), np.asarray(color, float) / 255, poly)


def _rect(center: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[-length, -width], [length, -width], [length, width], [-length, width]]) / 2
    return pts @ np.array([[c, s], [-s, c]]) + center


def _blob(center: np.ndarray, radius: float, rng: np.random.Generator, k: int = 9, irregularity: float = 0.35) -> np.ndarray:
    """A star-shaped convex-ish polygon; convex hull keeps the centroid inside."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    rad = radius * (1 - irregularity * rng.uniform(0, 1, k))
    pts = center + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1)
    return cv2.convexHull(pts.astype(np.float32))[:, 0, :].astype(float)


HIGHBAY_SMALL = (  # label, share, colours (RGB)
    ("tape", 0.35, [(230, 200, 40), (236, 236, 230), (40, 90, 200), (200, 45, 40), (40, 160, 70), (25, 25, 28)]),
    ("tile", 0.2, [(95, 95, 98), (205, 205, 200), (120, 110, 100), (180, 185, 195)]),
    ("debris", 0.25, [(45, 35, 30), (70, 55, 40), (30, 30, 35), (110, 80, 50)]),
    ("paper", 0.2, [(245, 245, 240), (240, 220, 160), (200, 225, 245), (245, 200, 210)]),
)

FOREST_SMALL = (
    ("stone", 0.4, [(150, 148, 140), (120, 118, 112), (175, 170, 160)]),
    ("leaf-pile", 0.25, [(150, 100, 45), (125, 85, 40), (170, 130, 60)]),
    ("stump", 0.2, [(95, 70, 45), (120, 95, 60)]),
    ("log", 0.15, [(85, 65, 45), (110, 90, 65)]),
)


def _small_things(placer: _Placer, rng: np.random.Generator, count: int, kinds, scale: float,
                  first_id: int) -> list[SceneObject]:
    """Many small flat objects; ``scale`` = 1 for indoor sizes (m), ~10 for the forest."""
    shares = np.array([k[1] for k in kinds])
    out: list[SceneObject] = []
    failures = 0
    while len(out) < count and failures < 200:
        label, _, colours = kinds[rng.choice(len(kinds), p=shares / shares.sum())]
        color = np.array(colours[rng.integers(len(colours))], float) + rng.normal(0, 6, 3)
        color = np.clip(color, 0, 255)
        yaw = rng.uniform(0, np.pi)
        if label in ("tape", "log"):
            length = rng.uniform(0.08, 0.25) * scale * (1.8 if label == "log" else 1)
            width = rng.uniform(0.035, 0.06) * scale * (1.4 if label == "log" else 1)
            p = placer.place(length / 2, 0.02 * scale)
            if p is None:
                failures += 1
                continue
            poly = _rect(p, length, width, yaw)
        elif label in ("tile", "paper"):
            side = rng.uniform(0.10, 0.22) * scale if label == "tile" else rng.uniform(0.07, 0.16) * scale
            aspect = 1.0 if label == "tile" else rng.uniform(0.6, 1.0)
            p = placer.place(side * 0.72, 0.02 * scale)
            if p is None:
                failures += 1
                continue
            poly = _rect(p, side, side * aspect, yaw)
        else:
            radius = rng.uniform(0.04, 0.10) * scale
            p = placer.place(radius, 0.02 * scale)
            if p is None:
                failures += 1
                continue
            poly = _blob(p, radius, rng)
        out.append(_polygon_object(first_id + len(out), label, poly, color))
    return out


# ----------------------------------------------------------------------------- layouts

def _highbay(name: str, seed: int) -> Layout:
    rng = np.random.default_rng([seed, 1 if name == "highbay-1" else 0])
    bounds = (-5.0, 5.0, -5.0, 5.0)
    placer = _Placer(bounds, rng)
    mb = _MeshBuilder()
    objects: list[SceneObject] = []

    def add_mesh_object(label: str, parts, color, xy, yaw) -> None:
        objects.append(mb.add_object(len(objects), label, parts, color, xy, yaw))

    pad_colours = [(40, 70, 160), (60, 60, 70), (200, 90, 30), (150, 30, 40), (30, 120, 90), (90, 60, 140)]
    for _ in range(18):
        sx, sy = rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.8)
        xy = placer.place(0.5 * np.hypot(sx, sy), 0.15, edge=0.2)
        if xy is None:
            raise RuntimeError("could not place pads")
        add_mesh_object("pad", [(_box(sx, sy, 0.03), GENERIC, np.zeros(3))],
                        pad_colours[rng.integers(len(pad_colours))], xy, rng.uniform(0, np.pi))
    if name == "highbay-1":
        for _ in range(5):  # small potted trees
            h = rng.uniform(0.8, 1.2)
            cr = rng.uniform(0.22, 0.32)
            xy = placer.place(cr + 0.05, 0.3, edge=0.3)
            parts = [(_cylinder(0.12, 0.25), GENERIC, np.zeros(3)),
                     (_cylinder(0.025, h - cr, 6), TRUNK, np.zeros(3)),
                     (_ellipsoid(cr, cr, cr * 0.9, 1, rng, 0.12), DECIDUOUS, np.array([0, 0, h - cr * 0.9]))]
            add_mesh_object("small-tree", parts, (60, 130, 50), xy, rng.uniform(0, np.pi))
        for _ in range(5):  # tall poles
            h = rng.uniform(1.3, 2.0)
            r = rng.uniform(0.04, 0.06)
            xy = placer.place(0.2, 0.3, edge=0.3)
            col = [(240, 120, 30), (235, 235, 235), (210, 40, 40), (240, 210, 40)][rng.integers(4)]
            add_mesh_object("pole", [(_cylinder(0.15, 0.04, 12), GENERIC, np.zeros(3)),
                                     (_cylinder(r, h, 12), GENERIC, np.zeros(3))], col, xy, 0.0)
        for _ in range(4):  # cardboard boxes
            sx, sy, sz = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.5)
            xy = placer.place(0.5 * np.hypot(sx, sy), 0.2, edge=0.2)
            add_mesh_object("box", [(_box(sx, sy, sz), GENERIC, np.zeros(3))],
                            (165 + rng.integers(-15, 15), 125, 80), xy, rng.uniform(0, np.pi))
        for _ in range(4):  # backpacks: a rounded body with a top flap
            xy = placer.place(0.3, 0.2, edge=0.2)
            col = [(30, 60, 130), (40, 40, 45), (160, 40, 50), (60, 110, 60)][rng.integers(4)]
            body = _ellipsoid(0.17, 0.12, 0.22, 1)
            add_mesh_object("backpack", [(body, GENERIC, np.array([0, 0, 0.22])),
                                         (_box(0.26, 0.18, 0.05), GENERIC, np.array([0, 0, 0.36]))],
                            col, xy, rng.uniform(0, np.pi))
    n_large = len(objects)
    objects += _small_things(placer, rng, 1300, HIGHBAY_SMALL, 1.0, n_large + 1)
    v, f, fo, fm = mb.arrays()
    return Layout(name, bounds, 5.0, 0.006, True, objects, v, f, fo, fm, seed=seed)


def _forest(seed: int) -> Layout:
    rng = np.random.default_rng([seed, 7])
    bounds = (-80.0, 80.0, -60.0, 60.0)
    # a lake and two open patches (clearings); no object stands on either
    lake = _blob(np.array([rng.uniform(-40, 40), rng.uniform(-25, 25)]), 16.0, rng, 14, 0.3)
    patches = [_blob(np.array([rng.uniform(-65, 65), rng.uniform(-45, 45)]), rng.uniform(9, 14), rng, 12, 0.35)
               for _ in range(2)]
    placer = _Placer(bounds, rng, [lake] + patches)
    # clearings still carry small things; only the lake is empty
    small_placer = _Placer(bounds, rng, [lake])
    mb = _MeshBuilder()
    objects: list[SceneObject] = []

    def add_mesh_object(label: str, parts, color, xy, yaw) -> None:
        objects.append(mb.add_object(len(objects), label, parts, color, xy, yaw))

    for _ in range(320):
        conifer = rng.uniform() < 0.55
        h = rng.uniform(8, 20)
        r = h * rng.uniform(0.18, 0.26) if conifer else h * rng.uniform(0.25, 0.35)
        xy = placer.place(r, 0.5)
        if xy is None:
            break
        jitter = (1 + rng.normal(0, 0.06, 3)).clip(0.8, 1.2)
        if conifer:
            trunk_h = 0.15 * h
            parts = [(_cylinder(0.05 * h * 0.3, trunk_h + 0.5, 6), TRUNK, np.zeros(3)),
                     (_cone(r, h - trunk_h, 10), CONIFER, np.array([0, 0, trunk_h]))]
            add_mesh_object("conifer", parts, 255 * jitter * 0.5, xy, rng.uniform(0, 2 * np.pi))
        else:
            cz = 0.65 * h
            rz = 0.35 * h
            parts = [(_cylinder(0.05 * h * 0.3, cz, 6), TRUNK, np.zeros(3)),
                     (_ellipsoid(r, r * rng.uniform(0.8, 1.0), rz, 1, rng, 0.15), DECIDUOUS, np.array([0, 0, cz]))]
            add_mesh_object("deciduous", parts, 255 * jitter * 0.5, xy, rng.uniform(0, 2 * np.pi))
    for _ in range(160):
        r = rng.uniform(0.8, 2.0)
        xy = placer.place(r, 0.5)
        if xy is None:
            break
        hz = r * rng.uniform(0.5, 0.8)
        add_mesh_object("bush", [(_ellipsoid(r, r * rng.uniform(0.7, 1.0), hz, 1, rng, 0.2), BUSH, np.array([0, 0, hz * 0.9]))],
                        255 * (1 + rng.normal(0, 0.06, 3)).clip(0.8, 1.2) * 0.5, xy, rng.uniform(0, 2 * np.pi))
    for _ in range(90):
        r = rng.uniform(0.5, 1.5)
        xy = placer.place(r, 0.3)
        if xy is None:
            break
        hz = r * rng.uniform(0.4, 0.7)
        add_mesh_object("rock", [(_ellipsoid(r, r * rng.uniform(0.6, 1.0), hz, 1, rng, 0.25), ROCK, np.array([0, 0, hz * 0.7]))],
                        255 * (1 + rng.normal(0, 0.05, 3)).clip(0.85, 1.15) * 0.5, xy, rng.uniform(0, 2 * np.pi))
    # small things share space with the large ones' placer so nothing overlaps
    small_placer.xy, small_placer.r = placer.xy.copy(), placer.r.copy()
    objects += _small_things(small_placer, rng, 900, FOREST_SMALL, 8.0, len(objects) + 1)
    v, f, fo, fm = mb.arrays()
    return Layout("forest", bounds, 40.0, 0.08, False, objects, v, f, fo, fm, [lake], patches, seed)


@functools.lru_cache(maxsize=2)
def appearance_for(scene: str, world_seed: int, season: str) -> "Appearance":
    """The cached appearance of a scene's layout in a season."""
    return build_appearance(build_layout(scene, world_seed), season)


@functools.lru_cache(maxsize=4)
def build_layout(scene: str, seed: int = 0) -> Layout:
    """The object layout of ``scene`` (one of SCENES) for a world seed."""
    if scene in ("highbay-0", "highbay-1"):
        return _highbay(scene, seed)
    if scene == "forest":
        return _forest(seed)
    raise ValueError(f"unknown scene {scene!r} (known: {', '.join(SCENES)})")


# ----------------------------------------------------------------------------- appearance

@dataclass(frozen=True)
class Season:
    """How a season looks: sun, shadows, colours (RGB 0..255), snow cover."""

    sun_elevation: float        # deg above the horizon
    sun_azimuth: float          # deg, counter-clockwise from +x
    shadow_blur: float          # m (forest) or m (indoor), Gaussian sigma of the shadow edge
    shadow_strength: float      # 0..1 darkening in full shadow
    ambient: float              # 0..1 share of light that is not direct sun
    brightness: float
    ground: tuple
    deciduous: tuple
    conifer: tuple
    bush: tuple
    trunk: tuple
    rock: tuple
    water: tuple
    patch: tuple
    snow: float                 # 0..1 share of the ground under snow
    snow_on_objects: float      # 0..1 whiteness of upward faces


SEASON_LOOKS: dict[str, Season] = {
    "summer-1": Season(55, 135, 0.15, 0.55, 0.45, 1.0, (92, 118, 52), (58, 122, 44), (34, 82, 40), (70, 128, 48),
                       (92, 72, 52), (132, 128, 120), (34, 52, 66), (150, 160, 84), 0.0, 0.0),
    "summer-2": Season(42, 220, 0.3, 0.5, 0.45, 1.05, (104, 124, 60), (70, 130, 50), (38, 86, 42), (80, 134, 54),
                       (92, 72, 52), (136, 132, 124), (38, 58, 72), (160, 165, 90), 0.0, 0.0),
    "winter-1": Season(26, 170, 0.15, 0.4, 0.55, 1.0, (234, 238, 246), (108, 98, 88), (30, 58, 36), (120, 110, 100),
                       (70, 58, 48), (110, 108, 104), (196, 206, 218), (240, 242, 248), 1.0, 0.7),
    "winter-2": Season(18, 200, 3.0, 0.25, 0.75, 0.85, (226, 230, 236), (100, 92, 84), (34, 62, 40), (115, 108, 100),
                       (72, 60, 50), (112, 110, 106), (188, 198, 208), (232, 235, 240), 1.0, 0.6),
    "early-spring": Season(28, 150, 0.4, 0.5, 0.5, 0.95, (118, 102, 74), (116, 102, 86), (36, 70, 40), (104, 96, 70),
                           (80, 64, 50), (128, 124, 116), (44, 62, 74), (134, 124, 84), 0.35, 0.15),
    "late-spring": Season(48, 160, 0.25, 0.5, 0.5, 1.0, (100, 132, 58), (118, 172, 70), (40, 90, 44), (96, 150, 62),
                          (92, 74, 54), (134, 130, 122), (40, 60, 74), (150, 176, 88), 0.0, 0.0),
    # the highbay: overhead lights, soft shadows
    INDOOR_SEASON: Season(78, 30, 0.08, 0.35, 0.6, 1.0, (150, 147, 141), (60, 130, 50), (40, 90, 40), (70, 128, 48),
                          (95, 75, 55), (130, 128, 120), (40, 60, 80), (150, 147, 141), 0.0, 0.0),
}


@dataclass
class Appearance:
    """Everything the renderer needs for one (layout, season)."""

    layout: Layout
    season_name: str
    sun: np.ndarray               # (3,) unit vector towards the sun
    face_rgb: np.ndarray          # (F, 3) float32 shaded colour 0..255 per face
    face_texture: np.ndarray      # (F,) float32 texture amplitude
    face_label: np.ndarray        # (F,) uint16 object id
    ground_rgb: np.ndarray        # (H, W, 3) uint8
    ground_label: np.ndarray      # (H, W) uint16
    origin: tuple[float, float]   # world xy of texel (0, 0)'s corner
    resolution: float
    border_rgb: tuple[int, int, int]
    sky_rgb: tuple[np.ndarray, np.ndarray]  # horizon, zenith


def _value_noise(shape: tuple[int, int], cells: float, rng: np.random.Generator, channels: int = 1) -> np.ndarray:
    """Smooth noise in [-1, 1] with about ``cells`` features across the larger side."""
    h, w = shape
    gh = max(2, int(round(cells * h / max(h, w))) + 2)
    gw = max(2, int(round(cells * w / max(h, w))) + 2)
    grid = rng.uniform(-1, 1, size=(gh, gw, channels)).astype(np.float32)
    out = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    return out.reshape(h, w, channels)


def _to_texels(poly: np.ndarray, origin, res) -> np.ndarray:
    return np.round((poly - np.asarray(origin)) / res * 16).astype(np.int32)  # 4 fractional bits


def build_appearance(layout: Layout, season: str) -> Appearance:
    """Colours, shading and the ground texture (with baked shadows) of ``layout`` in ``season``."""
    if layout.indoor and season != INDOOR_SEASON:
        raise ValueError(f"scene {layout.name} is indoors: its only season is '{INDOOR_SEASON}'")
    if not layout.indoor and season not in SEASONS:
        raise ValueError(f"unknown season {season!r} for {layout.name} (known: {', '.join(SEASONS)})")
    look = SEASON_LOOKS[season]
    rng = np.random.default_rng([layout.seed, 99, SEASONS.index(season) if season in SEASONS else 42])
    el, az = np.radians(look.sun_elevation), np.radians(look.sun_azimuth)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    # --- mesh faces: albedo by material, snow on upward faces, Lambert shading with the sun
    v, f = layout.vertices.astype(float), layout.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    obj_color = np.array([o.color for o in layout.objects]).reshape(-1, 3)
    base = obj_color[layout.face_object] * 255 if len(f) else np.zeros((0, 3))
    material_rgb = {DECIDUOUS: look.deciduous, CONIFER: look.conifer, TRUNK: look.trunk, ROCK: look.rock, BUSH: look.bush}
    albedo = base.copy()
    tex = np.full(len(f), 0.12, np.float32)
    for mat, rgb in material_rgb.items():
        sel = layout.face_material == mat
        if layout.indoor and mat != TRUNK:
            albedo[sel] = base[sel]  # indoor objects keep their own colour
        else:
            albedo[sel] = np.asarray(rgb, float) * base[sel] / 127.5
        tex[sel] = {DECIDUOUS: 0.35, CONIFER: 0.3, TRUNK: 0.15, ROCK: 0.2, BUSH: 0.3}[mat]
    if look.snow_on_objects > 0:
        snow_w = look.snow_on_objects * np.clip(n[:, 2], 0, 1) ** 2
        snow_w[layout.face_material == DECIDUOUS] *= 0.3  # bare branches hold little snow
        albedo = albedo * (1 - snow_w[:, None]) + np.array([240, 244, 250]) * snow_w[:, None]
    lambert = np.clip(n @ sun, 0, 1)
    shade = look.brightness * (look.ambient + (1 - look.ambient) * lambert)
    face_rgb = np.clip(albedo * shade[:, None], 0, 255).astype(np.float32)
    face_label = np.array([o.id for o in layout.objects], np.uint16)[layout.face_object] if len(f) else np.zeros(0, np.uint16)

    # --- the ground raster: texture, small flat objects, water, snow, shadows
    x0, x1, y0, y1 = layout.extent
    res = layout.resolution
    W, H = int(np.ceil((x1 - x0) / res)), int(np.ceil((y1 - y0) / res))
    origin = (x0, y0)
    ground_tint = np.asarray(look.ground, np.float32)
    if layout.indoor:
        rgb = np.empty((H, W, 3), np.float32)
        rgb[:] = ground_tint
        rgb += 14 * _value_noise((H, W), 12, rng)
        rgb += 7 * _value_noise((H, W), 160, rng)
        rgb += rng.normal(0, 6, size=(H, W, 1)).astype(np.float32)
    else:
        rgb = ground_tint * (1 + 0.22 * _value_noise((H, W), 25, rng, 3) + 0.1 * _value_noise((H, W), 250, rng))
        rgb += rng.normal(0, 7, size=(H, W, 1)).astype(np.float32)
        patch_mask = np.zeros((H, W), np.uint8)
        for poly in layout.patches:
            cv2.fillPoly(patch_mask, [_to_texels(poly, origin, res)], 255, cv2.LINE_AA, shift=4)
        pm = cv2.GaussianBlur(patch_mask, (0, 0), 1.0 / res).astype(np.float32)[..., None] / 255
        rgb = rgb * (1 - pm) + pm * (np.asarray(look.patch, np.float32) * (1 + 0.08 * _value_noise((H, W), 400, rng)))
    label = np.zeros((H, W), np.uint16)
    snow = float(look.snow)
    for o in layout.objects:
        if o.polygon is None:
            continue
        pts = _to_texels(o.polygon, origin, res)
        col = o.color * 255
        cv2.fillPoly(rgb, [pts], tuple(float(c) for c in col), cv2.LINE_8, shift=4)
        cv2.fillPoly(label, [pts], int(o.id), cv2.LINE_8, shift=4)
    if not layout.indoor:
        # decals get a little texture of their own
        on = label > 0
        rgb[on] *= (1 + 0.08 * _value_noise((H, W), 300, rng))[on]
    if snow > 0:
        cover = _value_noise((H, W), 18, rng)[..., 0]
        thresh = np.quantile(cover[:: 8, :: 8], snow) if snow < 1 else 2.0
        sm = cv2.GaussianBlur((cover < thresh).astype(np.float32), (0, 0), 1.5 / res) if snow < 1 else np.ones((H, W), np.float32)
        sm = sm[..., None] * np.where(label[..., None] > 0, 0.6, 1.0)  # small things show faintly through snow
        snow_rgb = np.array([236, 240, 247], np.float32) * (1 + 0.03 * _value_noise((H, W), 300, rng))
        rgb = rgb * (1 - sm) + snow_rgb * sm
    for poly in layout.water:  # water: flat, without texture
        cv2.fillPoly(rgb, [_to_texels(poly, origin, res)], tuple(float(c) for c in look.water), cv2.LINE_AA, shift=4)
    # shadows of the meshes on the ground, cast along the sun direction
    if len(f):
        shadow = np.zeros((H, W), np.float32)
        vv = layout.vertices.astype(float)
        proj = vv[:, :2] - (vv[:, 2:3] / sun[2]) * sun[:2]
        order = np.argsort(layout.face_object, kind="stable")
        fo_sorted = layout.face_object[order]
        starts = np.searchsorted(fo_sorted, np.arange(len(layout.objects) + 1))
        for k in range(len(layout.objects)):
            fidx = order[starts[k]:starts[k + 1]]
            if len(fidx) == 0:
                continue
            pts = proj[np.unique(layout.faces[fidx])]
            hull = cv2.convexHull(_to_texels(pts, origin, res).astype(np.int32))
            cv2.fillConvexPoly(shadow, hull, 1.0, cv2.LINE_AA, shift=4)
        blur = max(look.shadow_blur / res, 0.5)
        shadow = cv2.GaussianBlur(shadow, (0, 0), blur)
        light = (1 - look.shadow_strength * shadow)[..., None]
        rgb *= light
    # the ground's irradiance, softened so that low winter sun does not turn snow grey
    ground_light = look.brightness * (look.ambient + (1 - look.ambient) * np.sqrt(sun[2]))
    rgb = np.clip(rgb * ground_light, 0, 255).astype(np.uint8)
    if layout.indoor:
        border, sky = (88, 90, 96), (np.array([70, 72, 78.0]), np.array([40, 42, 46.0]))
    else:
        border = tuple(int(c * 0.55 * ground_light) for c in look.conifer)
        sky = (np.array([200, 215, 235.0]) * look.brightness, np.array([120, 160, 220.0]) * look.brightness)
    return Appearance(layout, season, sun, face_rgb, tex, face_label, rgb, label, origin, res, border, sky)
