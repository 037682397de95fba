"""Ray-cast renderer: Embree for the object meshes, an analytic plane for the textured ground.

Every pixel casts one ray. The first mesh hit wins over the ground (objects stand on it),
so occlusion, perspective and the masks come from the same rays. Flat ground objects live
in the ground raster, rendered with the ground.
"""

from __future__ import annotations

import cv2
import numpy as np

from vista_core.data.sequence import Camera
from vista_core.simulation.appearance import Appearance


def pixel_rays(camera: Camera) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the camera frame through every pixel centre (row-major)."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1)
    if camera.distortion:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        src, dist = pts.reshape(-1, 1, 2), np.array(camera.distortion)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            und = cv2.undistortPointsIter(src, camera.K, dist, None, None, crit)
        else:  # OpenCV 5 folded the iterative variant into undistortPoints
            und = cv2.undistortPoints(src, camera.K, dist, R=None, P=None, criteria=crit)
        und = und.reshape(-1, 2)
    else:
        und = np.stack([(pts[:, 0] - camera.cx) / camera.fx, (pts[:, 1] - camera.cy) / camera.fy], 1)
    d = np.column_stack([und, np.ones(len(und))])
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


class Renderer:
    """Renders colour, object ids and depth of an Appearance through a Camera."""

    def __init__(self, appearance: Appearance, camera: Camera):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.app = appearance
        self.camera = camera
        self.rays_cam = pixel_rays(camera)
        self._origins = np.zeros_like(self.rays_cam)
        lay = appearance.layout
        self.scene = None
        # per-object boxes, for casting mesh rays only where a mesh can be
        n_obj = len(lay.objects)
        self._obj_lo = np.full((n_obj, 3), np.inf)
        self._obj_hi = np.full((n_obj, 3), -np.inf)
        if len(lay.faces):
            fv = lay.vertices[lay.faces].astype(float)  # (F, 3, 3)
            np.minimum.at(self._obj_lo, lay.face_object, fv.min(1))
            np.maximum.at(self._obj_hi, lay.face_object, fv.max(1))
        meshed = np.isfinite(self._obj_lo[:, 0])
        self._box_lo, self._box_hi = self._obj_lo[meshed], self._obj_hi[meshed]
        # a tileable noise in [-1, 1], 16 texels per texture unit
        rng = np.random.default_rng(5)
        tile = rng.uniform(-1, 1, (16, 16)).astype(np.float32)
        tile = cv2.resize(np.tile(tile, (3, 3)), (768, 768), interpolation=cv2.INTER_CUBIC)[256:512, 256:512]
        self._noise_tile = np.clip(tile * 1.3, -1, 1).astype(np.float32)
        if len(lay.faces):
            self.scene = rtcore_scene.EmbreeScene()
            TriangleMesh(self.scene, np.ascontiguousarray(lay.vertices, np.float32),
                         np.ascontiguousarray(lay.faces, np.int32))

    def _mesh_candidates(self, T_world_cam: np.ndarray) -> np.ndarray | None:
        """Boolean (H*W,) of pixels whose ray may hit a mesh; None = all of them."""
        if not len(self._box_lo):
            return np.zeros(self.camera.width * self.camera.height, bool)
        cam = self.camera
        corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
        pts = self._box_lo[:, None, :] + corners[None] * (self._box_hi - self._box_lo)[:, None, :]  # (B, 8, 3)
        r, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        pc = (pts - t) @ r  # world -> camera
        z = pc[..., 2]
        front = z.max(1) > 1e-3
        if not front.any():
            return np.zeros(cam.width * cam.height, bool)
        if (z[front].min(1) <= 1e-3).any():
            return None  # a box straddles the camera plane: cast everything
        pc = pc[front]
        margin = 2.0 if not cam.distortion else 0.25 * cam.width  # distortion moves pixels
        u = cam.fx * pc[..., 0] / pc[..., 2] + cam.cx
        v = cam.fy * pc[..., 1] / pc[..., 2] + cam.cy
        u0 = np.clip(np.floor(u.min(1) - margin), 0, cam.width).astype(int)
        u1 = np.clip(np.ceil(u.max(1) + margin), 0, cam.width).astype(int)
        v0 = np.clip(np.floor(v.min(1) - margin), 0, cam.height).astype(int)
        v1 = np.clip(np.ceil(v.max(1) + margin), 0, cam.height).astype(int)
        keep = (u1 > u0) & (v1 > v0)
        mask = np.zeros((cam.height, cam.width), bool)
        for a, b, c, d in zip(u0[keep], u1[keep], v0[keep], v1[keep]):  # per object box, not per pixel
            mask[c:d, a:b] = True
        return mask.ravel()

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb float32 (H, W, 3) in 0..255, ids uint16 (H, W), range float32 (H, W), inf = sky)."""
        cam = self.camera
        h, w = cam.height, cam.width
        app = self.app
        r = T_world_cam[:3, :3].astype(np.float32)
        o = T_world_cam[:3, 3].astype(np.float32)
        rc = self.rays_cam
        # elementwise rather than a BLAS call: render workers run side by side, one thread each
        d = np.empty_like(rc)
        for i in range(3):
            d[:, i] = rc[:, 0] * r[i, 0] + rc[:, 1] * r[i, 1] + rc[:, 2] * r[i, 2]
        npx = len(d)
        prim = np.full(npx, -1, np.int32)
        tfar = np.full(npx, np.inf, np.float32)
        if self.scene is not None:
            cand = self._mesh_candidates(T_world_cam)
            idx = np.arange(npx) if cand is None else np.flatnonzero(cand)
            if len(idx):
                origins = self._origins[: len(idx)]
                origins[:] = o
                res = self.scene.run(origins, np.ascontiguousarray(d[idx]), output=1)
                hit = res["primID"] >= 0
                prim[idx[hit]] = res["primID"][hit]
                tfar[idx[hit]] = res["tfar"][hit]
        hit_obj = prim >= 0
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(dz < -1e-6, -o[2] / dz, np.inf).astype(np.float32)
        hit_ground = ~hit_obj & np.isfinite(tg)
        gx = o[0] + tg * d[:, 0]
        gy = o[1] + tg * d[:, 1]
        mx = ((gx - app.origin[0]) / app.resolution - 0.5).astype(np.float32)
        my = ((gy - app.origin[1]) / app.resolution - 0.5).astype(np.float32)
        mx[~hit_ground] = -1e6
        my[~hit_ground] = -1e6
        mx, my = mx.reshape(h, w), my.reshape(h, w)
        ground = cv2.remap(app.ground_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=app.border_rgb).reshape(-1, 3).astype(np.float32)
        ids = cv2.remap(app.ground_label, np.round(mx).astype(np.float32), np.round(my).astype(np.float32),
                        cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(-1)
        rgb = ground
        # sky / background where nothing is hit
        sky = ~hit_obj & ~hit_ground
        if sky.any():
            t = np.clip(d[sky, 2], 0, 1)[:, None]
            horizon, zenith = app.sky_rgb
            rgb[sky] = horizon * (1 - t) + zenith * t
        ids = np.where(hit_ground, ids, 0).astype(np.uint16)
        oi = np.flatnonzero(hit_obj)
        if len(oi):
            p = prim[oi]
            t = tfar[oi]
            dd = d[oi]
            # procedural surface texture: a noise tile looked up at the hit point, scaled to the scene
            scale = np.float32(1.0 / (0.04 * app.layout.scale))
            pz = o[2] + t * dd[:, 2]
            tu = np.zeros((h * w,), np.float32)
            tv = np.zeros((h * w,), np.float32)
            tu[oi] = (o[0] + t * dd[:, 0] + 0.7 * pz) * scale * 16
            tv[oi] = (o[1] + t * dd[:, 1] + 0.5 * pz) * scale * 16
            tex = cv2.remap(self._noise_tile, tu.reshape(h, w), tv.reshape(h, w), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP).reshape(-1)[oi]
            rgb[oi] = app.face_rgb[p] * (1 + app.face_texture[p] * tex)[:, None]
            ids[oi] = app.face_label[p]
        rng = np.where(hit_obj, tfar, np.where(hit_ground, tg, np.inf)).astype(np.float32)
        return rgb.reshape(h, w, 3), ids.reshape(h, w), rng.reshape(h, w)


class Sensor:
    """Exposure, vignetting and Gaussian read noise.

    The noise comes from a bank of pre-drawn fields, each frame taking one at a random
    shift: the same statistics as fresh draws at a fraction of the cost.
    """

    def __init__(self, camera: Camera, noise_std: float, seed: int, bank: int = 4, vignette: float = 0.15):
        rng = np.random.default_rng([seed, 1234])
        self.noise_std = noise_std
        shape = (camera.height, camera.width, 3)
        self.bank = [rng.standard_normal(shape, dtype=np.float32) * noise_std for _ in range(bank)] if noise_std > 0 else []
        u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
        r2 = ((u - camera.cx) / camera.fx) ** 2 + ((v - camera.cy) / camera.fy) ** 2
        self.vignette = (1 - vignette * np.clip(r2, 0, 1.5) / 1.5).astype(np.float32)[..., None]

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = rgb * (self.vignette * np.float32(1.0 + 0.01 * rng.standard_normal()))
        if self.bank:
            field = self.bank[rng.integers(len(self.bank))]
            dy, dx = rng.integers(field.shape[0]), rng.integers(field.shape[1])
            out += np.roll(field, (dy, dx), axis=(0, 1))
        return np.clip(out, 0, 255).astype(np.uint8)

