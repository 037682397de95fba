"""Scene layouts: which objects a scene holds, their meshes, and where they stand.

A layout depends only on the scene name and the world seed, so every camera, trajectory
and season of a scene sees the same objects at the same places. How they look in a season
is ``vista_core.simulation.appearance``'s business; faces carry only a material code.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np

SCENES = ("highbay-0", "highbay-1", "forest")

# materials of mesh faces: the season decides their colour
GENERIC, DECIDUOUS, CONIFER, TRUNK, ROCK, BUSH = range(6)

Mesh = tuple[np.ndarray, np.ndarray]          # vertices (V, 3), faces (F, 3)
Part = tuple[Mesh, int, np.ndarray]           # mesh, material, offset from the object's foot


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

def _box(sx: float, sy: float, sz: float) -> Mesh:
    import trimesh
    m = trimesh.creation.box(extents=(sx, sy, sz))
    m.apply_translation((0, 0, sz / 2))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _cylinder(r: float, h: float, sections: int = 10) -> Mesh:
    import trimesh
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    m.apply_translation((0, 0, h / 2))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _cone(r: float, h: float, sections: int = 10) -> Mesh:
    import trimesh
    m = trimesh.creation.cone(radius=r, height=h, sections=sections)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _ellipsoid(rx: float, ry: float, rz: float, subdivisions: int = 1,
               rng: np.random.Generator | None = None, jitter: float = 0.0) -> Mesh:
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices).copy()
    if rng is not None and jitter > 0:
        v *= (1 + rng.uniform(-jitter, jitter, size=(len(v), 1)))
    return v * np.array([rx, ry, rz]), np.asarray(m.faces)


class _MeshBuilder:
    """Collects the meshes of a scene's standing objects, and those objects' ground truth."""

    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.n = 0
        self.objects: list[SceneObject] = []

    def add(self, part: Mesh, obj_index: int, material: int, offset: np.ndarray, yaw: float = 0.0) -> None:
        v, f = part
        c, s = np.cos(yaw), np.sin(yaw)
        r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        self.v.append(v @ r.T + offset)
        self.f.append(f + self.n)
        self.n += len(v)
        self.obj.append(np.full(len(f), obj_index, np.int32))
        self.mat.append(np.full(len(f), material, np.int8))

    def add_object(self, label: str, parts: Sequence[Part], color, xy: np.ndarray, yaw: float) -> None:
        """Add an object made of (mesh, material, offset) parts standing at ``xy``, with its ground truth."""
        index = len(self.objects)
        first = len(self.v)
        for part, mat, off in parts:
            self.add(part, index, mat, np.array([xy[0], xy[1], 0.0]) + off, yaw)
        v = np.concatenate(self.v[first:])
        lo, hi = v.min(0), v.max(0)
        self.objects.append(SceneObject(index + 1, label, (lo + hi) / 2, hi - lo, np.asarray(color, float) / 255))

    def arrays(self) -> tuple[np.ndarray, ...]:
        if not self.v:
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                    np.zeros(0, np.int32), np.zeros(0, np.int8))
        return (np.concatenate(self.v).astype(np.float32), np.concatenate(self.f).astype(np.int32),
                np.concatenate(self.obj), np.concatenate(self.mat))


# ----------------------------------------------------------------------------- placement

class _Placer:
    """Rejection sampling of non-overlapping discs inside the bounds, outside forbidden polygons."""

    def __init__(self, bounds, rng: np.random.Generator, forbidden: Sequence[np.ndarray] = ()):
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
        # the shape's size first, then its place (the random draws keep this order), then its outline
        shape: Callable[[np.ndarray], np.ndarray]
        if label in ("tape", "log"):
            length = rng.uniform(0.08, 0.25) * scale * (1.8 if label == "log" else 1)
            width = rng.uniform(0.035, 0.06) * scale * (1.4 if label == "log" else 1)
            reach = length / 2
            shape = functools.partial(_rect, length=length, width=width, yaw=yaw)
        elif label in ("tile", "paper"):
            side = rng.uniform(0.10, 0.22) * scale if label == "tile" else rng.uniform(0.07, 0.16) * scale
            aspect = 1.0 if label == "tile" else rng.uniform(0.6, 1.0)
            reach = side * 0.72
            shape = functools.partial(_rect, length=side, width=side * aspect, yaw=yaw)
        else:
            reach = rng.uniform(0.04, 0.10) * scale
            shape = functools.partial(_blob, radius=reach, rng=rng)
        p = placer.place(reach, 0.02 * scale)
        if p is None:
            failures += 1
            continue
        out.append(_polygon_object(first_id + len(out), label, shape(p), color))
    return out


# ----------------------------------------------------------------------------- layouts

def _highbay(name: str, seed: int) -> Layout:
    rng = np.random.default_rng([seed, 1 if name == "highbay-1" else 0])
    bounds = (-5.0, 5.0, -5.0, 5.0)
    placer = _Placer(bounds, rng)
    mb = _MeshBuilder()
    pad_colours = [(40, 70, 160), (60, 60, 70), (200, 90, 30), (150, 30, 40), (30, 120, 90), (90, 60, 140)]
    for _ in range(18):
        sx, sy = rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.8)
        xy = placer.place(0.5 * np.hypot(sx, sy), 0.15, edge=0.2)
        if xy is None:
            raise RuntimeError("could not place pads")
        mb.add_object("pad", [(_box(sx, sy, 0.03), GENERIC, np.zeros(3))],
                      pad_colours[rng.integers(len(pad_colours))], xy, rng.uniform(0, np.pi))
    if name == "highbay-1":
        for _ in range(5):  # small potted trees
            h = rng.uniform(0.8, 1.2)
            cr = rng.uniform(0.22, 0.32)
            xy = placer.place(cr + 0.05, 0.3, edge=0.3)
            parts = [(_cylinder(0.12, 0.25), GENERIC, np.zeros(3)),
                     (_cylinder(0.025, h - cr, 6), TRUNK, np.zeros(3)),
                     (_ellipsoid(cr, cr, cr * 0.9, 1, rng, 0.12), DECIDUOUS, np.array([0, 0, h - cr * 0.9]))]
            mb.add_object("small-tree", parts, (60, 130, 50), xy, rng.uniform(0, np.pi))
        for _ in range(5):  # tall poles
            h = rng.uniform(1.3, 2.0)
            r = rng.uniform(0.04, 0.06)
            xy = placer.place(0.2, 0.3, edge=0.3)
            col = [(240, 120, 30), (235, 235, 235), (210, 40, 40), (240, 210, 40)][rng.integers(4)]
            mb.add_object("pole", [(_cylinder(0.15, 0.04, 12), GENERIC, np.zeros(3)),
                                   (_cylinder(r, h, 12), GENERIC, np.zeros(3))], col, xy, 0.0)
        for _ in range(4):  # cardboard boxes
            sx, sy, sz = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.5)
            xy = placer.place(0.5 * np.hypot(sx, sy), 0.2, edge=0.2)
            mb.add_object("box", [(_box(sx, sy, sz), GENERIC, np.zeros(3))],
                          (165 + rng.integers(-15, 15), 125, 80), xy, rng.uniform(0, np.pi))
        for _ in range(4):  # backpacks: a rounded body with a top flap
            xy = placer.place(0.3, 0.2, edge=0.2)
            col = [(30, 60, 130), (40, 40, 45), (160, 40, 50), (60, 110, 60)][rng.integers(4)]
            body = _ellipsoid(0.17, 0.12, 0.22, 1)
            mb.add_object("backpack", [(body, GENERIC, np.array([0, 0, 0.22])),
                                       (_box(0.26, 0.18, 0.05), GENERIC, np.array([0, 0, 0.36]))],
                          col, xy, rng.uniform(0, np.pi))
    objects = mb.objects + _small_things(placer, rng, 1300, HIGHBAY_SMALL, 1.0, len(mb.objects) + 1)
    v, f, fo, fm = mb.arrays()
    return Layout(name, bounds, 5.0, 0.006, True, objects, v, f, fo, fm, seed=seed)


def _tint(rng: np.random.Generator, sd: float, lo: float, hi: float) -> np.ndarray:
    """A base colour (RGB 0..255) around mid-grey; the season's material colour scales it."""
    return 255 * (1 + rng.normal(0, sd, 3)).clip(lo, hi) * 0.5


@dataclass(frozen=True)
class _Mound:
    """A kind of object that is one jittered ellipsoid sunk into the ground (bushes, rocks)."""

    label: str
    material: int
    count: int
    radius: tuple[float, float]   # m, uniform
    gap: float                    # m, free space around it
    height: tuple[float, float]   # half-height as a share of the radius
    depth: tuple[float, float]    # y radius as a share of the x radius
    jitter: float                 # vertex jitter share
    lift: float                   # centre height as a share of the half-height
    tint: tuple[float, float, float]  # colour sd, clip low, clip high


FOREST_MOUNDS = (
    _Mound("bush", BUSH, 160, (0.8, 2.0), 0.5, (0.5, 0.8), (0.7, 1.0), 0.2, 0.9, (0.06, 0.8, 1.2)),
    _Mound("rock", ROCK, 90, (0.5, 1.5), 0.3, (0.4, 0.7), (0.6, 1.0), 0.25, 0.7, (0.05, 0.85, 1.15)),
)


def _add_mounds(kind: _Mound, mb: _MeshBuilder, placer: _Placer, rng: np.random.Generator) -> None:
    """Up to ``kind.count`` mounds, as long as the placer finds room."""
    for _ in range(kind.count):
        r = rng.uniform(*kind.radius)
        xy = placer.place(r, kind.gap)
        if xy is None:
            break
        hz = r * rng.uniform(*kind.height)
        mesh = _ellipsoid(r, r * rng.uniform(*kind.depth), hz, 1, rng, kind.jitter)
        mb.add_object(kind.label, [(mesh, kind.material, np.array([0, 0, hz * kind.lift]))],
                      _tint(rng, *kind.tint), xy, rng.uniform(0, 2 * np.pi))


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
    for _ in range(320):
        conifer = rng.uniform() < 0.55
        h = rng.uniform(8, 20)
        r = h * rng.uniform(0.18, 0.26) if conifer else h * rng.uniform(0.25, 0.35)
        xy = placer.place(r, 0.5)
        if xy is None:
            break
        colour = _tint(rng, 0.06, 0.8, 1.2)
        if conifer:
            trunk_h = 0.15 * h
            parts = [(_cylinder(0.05 * h * 0.3, trunk_h + 0.5, 6), TRUNK, np.zeros(3)),
                     (_cone(r, h - trunk_h, 10), CONIFER, np.array([0, 0, trunk_h]))]
            mb.add_object("conifer", parts, colour, xy, rng.uniform(0, 2 * np.pi))
        else:
            cz = 0.65 * h
            rz = 0.35 * h
            parts = [(_cylinder(0.05 * h * 0.3, cz, 6), TRUNK, np.zeros(3)),
                     (_ellipsoid(r, r * rng.uniform(0.8, 1.0), rz, 1, rng, 0.15), DECIDUOUS, np.array([0, 0, cz]))]
            mb.add_object("deciduous", parts, colour, xy, rng.uniform(0, 2 * np.pi))
    for kind in FOREST_MOUNDS:
        _add_mounds(kind, mb, placer, rng)
    # small things share space with the large ones' placer so nothing overlaps
    small_placer.xy, small_placer.r = placer.xy.copy(), placer.r.copy()
    objects = mb.objects + _small_things(small_placer, rng, 900, FOREST_SMALL, 8.0, len(mb.objects) + 1)
    v, f, fo, fm = mb.arrays()
    return Layout("forest", bounds, 40.0, 0.08, False, objects, v, f, fo, fm, [lake], patches, seed)


@functools.lru_cache(maxsize=4)
def build_layout(scene: str, seed: int = 0) -> Layout:
    """The object layout of ``scene`` (one of SCENES) for a world seed."""
    if scene in ("highbay-0", "highbay-1"):
        return _highbay(scene, seed)
    if scene == "forest":
        return _forest(seed)
    raise ValueError(f"unknown scene {scene!r} (known: {', '.join(SCENES)})")
