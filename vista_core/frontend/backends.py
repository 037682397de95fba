"""The contract between the tracker and its backends, and how a backend is made from its name.

A segmenter turns a frame into masks of distinct objects (segment-everything); a propagator
carries the current masks from one frame to the next. Each is a class registered by name in
``vista_core.frontend.registry`` with its parameter section as ``Params``; the tracker builds the
ones ``tracking.segmenter`` and ``tracking.propagator`` name.

Optionally a segmenter keeps ``last_stats`` (counts of its last ``segment`` call, ``max_*``
entries maxima) and a propagator ``counts`` (running totals); ``track_sequence`` sums them into
run.json's ``tracking_counts``, and ``vista map`` names them when no track triangulates.

Adding a backend: write a module with a class that follows ``Segmenter`` (or
``Propagator``) below, give it a ``Params`` section (a frozen ``ParamSection`` dataclass,
``section`` = the backend's name), and add one line ``"name": "module:Class"`` to
``components.SEGMENTERS`` (or ``PROPAGATORS``).
"""

from __future__ import annotations

from typing import ClassVar, Protocol, Self, runtime_checkable

import numpy as np

from vista_core.frontend import registry as components
from vista_core.frontend.frames import Frame, Segmentation
from vista_core.params import ParamSection, ParameterError, VistaParams


@runtime_checkable
class Backend(Protocol):
    """What every backend has: its registered name, its parameter section, and a way to be built."""

    name: ClassVar[str]
    Params: ClassVar[type[ParamSection]]

    @classmethod
    def from_params(cls, params: VistaParams) -> Self:
        """The backend configured by ``params`` (its own section and ``params.tracking``)."""


@runtime_checkable
class Segmenter(Backend, Protocol):
    """Segment-everything: masks of the distinct objects in a frame."""

    def segment(self, frame: Frame) -> Segmentation:
        """The frame's masks as one label image (0 = no mask)."""


@runtime_checkable
class Propagator(Backend, Protocol):
    """Carries object masks from frame to frame, keeping their ids."""

    def start(self, frame: Frame, labels: np.ndarray) -> None:
        """Begin a group of frames with the objects of ``labels`` (pixel = track id) in ``frame``."""

    def add(self, frame: Frame, labels: np.ndarray) -> None:
        """Take over ``frame``'s labels after new objects were added to them."""

    def step(self, frame: Frame, labels: np.ndarray) -> np.ndarray:
        """The objects of ``labels`` (the previous frame's) in ``frame``, with the same ids."""


def _make(kind: str, table: dict[str, str], name: str, params: VistaParams):
    if name not in table:
        raise ParameterError(f"tracking.{kind} = {name!r} is not a registered {kind} (known: {', '.join(table)})")
    return components.load(table[name]).from_params(params)


def make_segmenter(params: VistaParams) -> Segmenter:
    """The segmenter named by ``params.tracking.segmenter``."""
    return _make("segmenter", components.SEGMENTERS, params.tracking.segmenter, params)


def make_propagator(params: VistaParams) -> Propagator:
    """The propagator named by ``params.tracking.propagator``."""
    return _make("propagator", components.PROPAGATORS, params.tracking.propagator, params)
