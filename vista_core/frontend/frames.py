"""What the tracker hands its backends: a frame (with derived images computed once) and a segmentation."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable, Hashable

import cv2
import numpy as np


@dataclass(frozen=True)
class Segmentation:
    labels: np.ndarray     # (H, W) int32, 0 = no mask, k = mask k
    scores: np.ndarray     # (K + 1,) score per mask (index 0 unused)
    areas: np.ndarray      # (K + 1,) px

    @property
    def count(self) -> int:
        return len(self.areas) - 1


class Frame:
    """One RGB frame and images derived from it, each computed once and shared by the backends."""

    def __init__(self, rgb: np.ndarray):
        self.rgb = rgb
        self._derived: dict[Hashable, Any] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[:2]

    @cached_property
    def gray(self) -> np.ndarray:
        return cv2.cvtColor(self.rgb, cv2.COLOR_RGB2GRAY)

    def derived(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """``compute()`` the first time ``key`` is asked for, the same object afterwards."""
        if key not in self._derived:
            self._derived[key] = compute()
        return self._derived[key]
