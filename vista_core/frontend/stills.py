"""Mask propagation between frames far apart (sparse stills): the known relative pose instead of optical flow.

The previous frame is warped into the next by the homography of a horizontal plane (normal:
the odometry frame's z, gravity-aligned poses), at the plane depth D below the previous camera
that makes the warped image agree best with the next one (normalised cross-correlation over
a geometric grid of D, at low resolution): the ground, or whatever fills the view. The warp
moves the masks by the bulk of a 200-400 px jump; the flow propagator then carries them over
the residual motion (objects above the plane, pose error) and accepts each one only by its
overlap with the next frame's own regions.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# the plane depths tried, as multiples of the baseline between the frames: parallax from ~70 deg down to ~0.2 deg
DEPTH_GRID = np.geomspace(0.7, 300.0, 33)
# the correlation is computed at this width (px)
SEARCH_WIDTH = 256


@dataclass(frozen=True)
class PlaneWarp:
    H: np.ndarray          # (3, 3) previous frame's pixels -> next frame's pixels
    depth: float           # m, the plane's depth below the previous camera
    motion_px: float       # median displacement of the image under H (full resolution)
    ncc: float             # correlation of the warped previous frame with the next one


def plane_homography(K: np.ndarray, T_prev: np.ndarray, T_next: np.ndarray, depth: float,
                     shape: tuple[int, int]) -> np.ndarray | None:
    """The homography of the plane z = z_prev - depth (odometry frame) from the previous camera to the next one,
    or None when it is not seen from both cameras (camera-to-odometry poses, pinhole K)."""
    h, w = shape
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 5), np.linspace(0, h - 1, 5))
    px = np.column_stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    rays = (T_prev[:3, :3] @ (np.linalg.inv(K) @ px.T)).T
    plane_z = T_prev[2, 3] - depth
    down = rays[:, 2] < -1e-6
    if down.sum() < 4:
        return None
    s = (plane_z - T_prev[2, 3]) / rays[down, 2]
    X = T_prev[:3, 3] + s[:, None] * rays[down]
    T_cn = np.linalg.inv(T_next)
    pc = X @ T_cn[:3, :3].T + T_cn[:3, 3]
    front = pc[:, 2] > 1e-6
    if front.sum() < 4:
        return None
    uv = (pc[front] @ K.T)
    uv = uv[:, :2] / uv[:, 2:]
    H, _ = cv2.findHomography(px[down][front, :2], uv, 0)
    return H


def _scaled(H: np.ndarray, f: float) -> np.ndarray:
    S = np.diag([f, f, 1.0])
    return S @ H @ np.linalg.inv(S)


def _ncc(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> float:
    if valid.sum() < 100:
        return -1.0
    x, y = a[valid].astype(float), b[valid].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / max(np.sqrt((x * x).sum() * (y * y).sum()), 1e-9))


def fit_plane_warp(K: np.ndarray, T_prev: np.ndarray, T_next: np.ndarray, gray_prev: np.ndarray,
                   gray_next: np.ndarray) -> PlaneWarp | None:
    """The plane warp whose depth best explains the two images; None when no plane is seen from both."""
    h, w = gray_prev.shape
    f = min(1.0, SEARCH_WIDTH / w)
    small = (max(1, int(round(w * f))), max(1, int(round(h * f))))
    a = cv2.GaussianBlur(cv2.resize(gray_prev, small, interpolation=cv2.INTER_AREA), (5, 5), 1.5)
    b = cv2.GaussianBlur(cv2.resize(gray_next, small, interpolation=cv2.INTER_AREA), (5, 5), 1.5)
    ones = np.ones_like(a)
    baseline = max(float(np.linalg.norm(T_next[:3, 3] - T_prev[:3, 3])), 1e-6)
    best: PlaneWarp | None = None
    for depth in baseline * DEPTH_GRID:
        H = plane_homography(K, T_prev, T_next, depth, (h, w))
        if H is None:
            continue
        Hs = _scaled(H, f)
        warped = cv2.warpPerspective(a, Hs, small, flags=cv2.INTER_LINEAR)
        valid = cv2.warpPerspective(ones, Hs, small, flags=cv2.INTER_NEAREST) > 0
        score = _ncc(warped, b, valid)
        if best is None or score > best.ncc:
            best = PlaneWarp(H, float(depth), 0.0, score)
    if best is None:
        return None
    return PlaneWarp(best.H, best.depth, image_motion(best.H, (h, w)), best.ncc)


def image_motion(H: np.ndarray, shape: tuple[int, int]) -> float:
    """Median displacement (px) of a grid of the image under homography ``H``."""
    h, w = shape
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 7), np.linspace(0, h - 1, 7))
    p = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
    q = cv2.perspectiveTransform(p[None], H)[0]
    return float(np.median(np.linalg.norm(q - p, axis=1)))


def warp_labels(labels: np.ndarray, H: np.ndarray) -> np.ndarray:
    """``labels`` (pixel = track id) moved by ``H``; pixels from outside the frame get 0."""
    h, w = labels.shape
    return cv2.warpPerspective(labels.astype(np.float32), H, (w, h), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int32)


def warp_gray(gray: np.ndarray, H: np.ndarray) -> np.ndarray:
    h, w = gray.shape
    return cv2.warpPerspective(gray, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
