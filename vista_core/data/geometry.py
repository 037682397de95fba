"""Rigid-body helpers: quaternions, SE(3) matrices, roll/pitch/yaw."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from unit quaternions (..., 4) in (qx, qy, qz, qw) order."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (qx, qy, qz, qw) order, qw >= 0, from rotation matrices."""
    r = np.asarray(r, dtype=float)
    flat = r.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):  # per pose, not per pixel: a handful of thousands at most
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            out[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            out[i] = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            out[i] = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            out[i] = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 3] < 0] *= -1
    return out.reshape(r.shape[:-2] + (4,))


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 (or (..., 4, 4)) homogeneous transforms from rotations and translations."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    t = np.zeros(rotation.shape[:-2] + (4, 4))
    t[..., :3, :3] = rotation
    t[..., :3, 3] = translation
    t[..., 3, 3] = 1.0
    return t


def invert_pose(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    t = np.asarray(t, dtype=float)
    r = np.swapaxes(t[..., :3, :3], -1, -2)
    return make_pose(r, -np.einsum("...ij,...j->...i", r, t[..., :3, 3]))


def rot_z(yaw: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def roll_pitch_yaw(r: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw in radians of rotations R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r = np.asarray(r, dtype=float)
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([roll, pitch, yaw], -1)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def interpolate_poses(timestamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses (M, 4, 4) at times ``query``: rotation along the geodesic and position linearly between the two
    neighbouring poses (N, 4, 4) at sorted ``timestamps`` (N,); continued from the end segments outside them."""
    from scipy.spatial.transform import Rotation

    timestamps = np.asarray(timestamps, float)
    poses = np.asarray(poses, float)
    query = np.asarray(query, float)
    if len(poses) < 2:
        return np.repeat(poses[:1], len(query), axis=0)
    i = np.clip(np.searchsorted(timestamps, query, side="right") - 1, 0, len(poses) - 2)
    span = timestamps[i + 1] - timestamps[i]
    u = np.where(span > 0, (query - timestamps[i]) / np.where(span > 0, span, 1.0), 0.0)
    r0, r1 = poses[i, :3, :3], poses[i + 1, :3, :3]
    step = Rotation.from_matrix(np.einsum("nji,njk->nik", r0, r1)).as_rotvec()       # r0ᵀ r1
    rot = r0 @ Rotation.from_rotvec(step * u[:, None]).as_matrix()
    pos = poses[i, :3, 3] + u[:, None] * (poses[i + 1, :3, 3] - poses[i, :3, 3])
    return make_pose(rot, pos)


def rolling_shutter_poses(timestamps: np.ndarray, poses: np.ndarray, frames: np.ndarray, rows: np.ndarray,
                          height: int, readout_s: float, offset_s: float = 0.0, row_centre: float = 0.5) -> np.ndarray:
    """The camera pose (M, 4, 4) when each detection's image row was read: a frame's timestamp plus ``offset_s``
    is taken as the time of its row ``row_centre`` * height (the middle one by default), row v read
    (v / height - row_centre) * ``readout_s`` later; with both 0 the frames' poses."""
    frames = np.asarray(frames, np.int64)
    if readout_s == 0.0 and offset_s == 0.0:
        return np.asarray(poses, float)[frames]
    t = np.asarray(timestamps, float)[frames] + offset_s + (np.asarray(rows, float) / height - row_centre) * readout_s
    return interpolate_poses(timestamps, poses, t)
