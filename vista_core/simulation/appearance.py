"""How a scene's layout looks in a season: face colours, the ground texture, snow, sun and shadows.

The appearance of a (layout, season) is drawn from its own seed (the world seed and the
season), so the same season always looks the same, and seasons of one world differ only
where the season says.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from vista_core.simulation.layout import BUSH, CONIFER, DECIDUOUS, ROCK, TRUNK, Layout, build_layout

SEASONS = ("summer-1", "summer-2", "winter-1", "winter-2", "early-spring", "late-spring")
INDOOR_SEASON = "indoor"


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

# texture amplitude of mesh faces by material (others: 0.12)
MATERIAL_TEXTURE = {DECIDUOUS: 0.35, CONIFER: 0.3, TRUNK: 0.15, ROCK: 0.2, BUSH: 0.3}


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


@dataclass(frozen=True)
class _Raster:
    """The ground raster's geometry: size in texels, world xy of texel (0, 0)'s corner, texel size."""

    height: int
    width: int
    origin: tuple[float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def texels(self, poly: np.ndarray) -> np.ndarray:
        """A world polygon in texel coordinates with 4 fractional bits (OpenCV's ``shift=4``)."""
        return np.round((poly - np.asarray(self.origin)) / self.resolution * 16).astype(np.int32)


def _ground_raster(layout: Layout) -> _Raster:
    x0, x1, y0, y1 = layout.extent
    res = layout.resolution
    return _Raster(int(np.ceil((y1 - y0) / res)), int(np.ceil((x1 - x0) / res)), (x0, y0), res)


# ----------------------------------------------------------------------------- phase 1: mesh faces

def _shade_faces(layout: Layout, look: Season, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per face: shaded colour (albedo by material, snow on upward faces, Lambert under the sun),
    texture amplitude and object id."""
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
        tex[sel] = MATERIAL_TEXTURE[mat]
    if look.snow_on_objects > 0:
        snow_w = look.snow_on_objects * np.clip(n[:, 2], 0, 1) ** 2
        snow_w[layout.face_material == DECIDUOUS] *= 0.3  # bare branches hold little snow
        albedo = albedo * (1 - snow_w[:, None]) + np.array([240, 244, 250]) * snow_w[:, None]
    lambert = np.clip(n @ sun, 0, 1)
    shade = look.brightness * (look.ambient + (1 - look.ambient) * lambert)
    face_rgb = np.clip(albedo * shade[:, None], 0, 255).astype(np.float32)
    face_label = np.array([o.id for o in layout.objects], np.uint16)[layout.face_object] if len(f) else np.zeros(0, np.uint16)
    return face_rgb, tex, face_label


# ----------------------------------------------------------------------------- phase 2: ground texture

def _paint_ground(layout: Layout, look: Season, raster: _Raster, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The unlit ground (float32 RGB) and its object ids: texture, clearings, small flat objects,
    snow, water. The draws from ``rng`` come in this fixed order."""
    H, W = raster.shape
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
            cv2.fillPoly(patch_mask, [raster.texels(poly)], 255, cv2.LINE_AA, shift=4)
        pm = cv2.GaussianBlur(patch_mask, (0, 0), 1.0 / raster.resolution).astype(np.float32)[..., None] / 255
        rgb = rgb * (1 - pm) + pm * (np.asarray(look.patch, np.float32) * (1 + 0.08 * _value_noise((H, W), 400, rng)))
    label = np.zeros((H, W), np.uint16)
    for o in layout.objects:
        if o.polygon is None:
            continue
        pts = raster.texels(o.polygon)
        col = o.color * 255
        cv2.fillPoly(rgb, [pts], tuple(float(c) for c in col), cv2.LINE_8, shift=4)
        cv2.fillPoly(label, [pts], int(o.id), cv2.LINE_8, shift=4)
    if not layout.indoor:
        # decals get a little texture of their own
        on = label > 0
        rgb[on] *= (1 + 0.08 * _value_noise((H, W), 300, rng))[on]
    snow = float(look.snow)
    if snow > 0:
        cover = _value_noise((H, W), 18, rng)[..., 0]
        thresh = np.quantile(cover[:: 8, :: 8], snow) if snow < 1 else 2.0
        sm = (cv2.GaussianBlur((cover < thresh).astype(np.float32), (0, 0), 1.5 / raster.resolution) if snow < 1
              else np.ones((H, W), np.float32))
        sm = sm[..., None] * np.where(label[..., None] > 0, 0.6, 1.0)  # small things show faintly through snow
        snow_rgb = np.array([236, 240, 247], np.float32) * (1 + 0.03 * _value_noise((H, W), 300, rng))
        rgb = rgb * (1 - sm) + snow_rgb * sm
    for poly in layout.water:  # water: flat, without texture
        cv2.fillPoly(rgb, [raster.texels(poly)], tuple(float(c) for c in look.water), cv2.LINE_AA, shift=4)
    return rgb, label


# ----------------------------------------------------------------------------- phase 3: shadows and light

def _shadow_light(layout: Layout, look: Season, sun: np.ndarray, raster: _Raster) -> np.ndarray | None:
    """(H, W, 1) share of sunlight the ground keeps under the meshes' shadows (cast along the
    sun direction, edges blurred); None when there are no meshes."""
    if not len(layout.faces):
        return None
    shadow = np.zeros(raster.shape, np.float32)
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
        hull = cv2.convexHull(raster.texels(pts).astype(np.int32))
        cv2.fillConvexPoly(shadow, hull, 1.0, cv2.LINE_AA, shift=4)
    blur = max(look.shadow_blur / raster.resolution, 0.5)
    shadow = cv2.GaussianBlur(shadow, (0, 0), blur)
    return (1 - look.shadow_strength * shadow)[..., None]


def _surroundings(layout: Layout, look: Season, ground_light: float
                  ) -> tuple[tuple[int, int, int], tuple[np.ndarray, np.ndarray]]:
    """The colour beyond the ground raster and the sky's (horizon, zenith) colours."""
    if layout.indoor:
        return (88, 90, 96), (np.array([70, 72, 78.0]), np.array([40, 42, 46.0]))
    border = tuple(int(c * 0.55 * ground_light) for c in look.conifer)
    return border, (np.array([200, 215, 235.0]) * look.brightness, np.array([120, 160, 220.0]) * look.brightness)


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
    face_rgb, tex, face_label = _shade_faces(layout, look, sun)
    raster = _ground_raster(layout)
    rgb, label = _paint_ground(layout, look, raster, rng)
    light = _shadow_light(layout, look, sun, raster)
    if light is not None:
        rgb *= light
    # the ground's irradiance, softened so that low winter sun does not turn snow grey
    ground_light = look.brightness * (look.ambient + (1 - look.ambient) * np.sqrt(sun[2]))
    ground = np.clip(rgb * ground_light, 0, 255).astype(np.uint8)
    border, sky = _surroundings(layout, look, ground_light)
    return Appearance(layout, season, sun, face_rgb, tex, face_label, ground, label, raster.origin,
                      raster.resolution, border, sky)


@functools.lru_cache(maxsize=2)
def appearance_for(scene: str, world_seed: int, season: str) -> Appearance:
    """The cached appearance of a scene's layout in a season."""
    return build_appearance(build_layout(scene, world_seed), season)
