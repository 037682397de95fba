"""One viewer's camera: framed moves, eased over CAMERA_MOVE_S, a newer move taking over from an older one."""

from __future__ import annotations

import threading
import time

import numpy as np

from vista_viewer import layers as L

CAMERA_MOVE_S = 0.6
CAMERA_STEPS = 12


class CameraRig:
    """Moves a browser's camera (viser's ``CameraHandle``) to frame points; does nothing without one (headless)."""

    def __init__(self, camera=None):
        self.camera = camera
        self._move = 0

    def stop(self) -> None:
        """End any glide in progress (the view is closing)."""
        self._move += 1

    def frame(self, points: np.ndarray, smooth: bool = True) -> None:
        """Frame ``points`` (world), gliding there unless ``smooth`` is False."""
        if self.camera is None:
            return
        target = L.framing(points)
        if target is None:
            return
        pos1, look1 = target
        self._move += 1
        move = self._move
        cam = self.camera
        if not smooth:
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position, cam.look_at = pos1, look1
            return
        pos0, look0 = np.asarray(cam.position, float), np.asarray(cam.look_at, float)

        def animate() -> None:
            for s in range(1, CAMERA_STEPS + 1):
                if move != self._move:
                    return  # a newer move took over
                w = 0.5 - 0.5 * np.cos(np.pi * s / CAMERA_STEPS)
                cam.position, cam.look_at = pos0 + w * (pos1 - pos0), look0 + w * (look1 - look0)
                time.sleep(CAMERA_MOVE_S / CAMERA_STEPS)

        threading.Thread(target=animate, name="vista-camera", daemon=True).start()
