"""What a View's parts (placement, selection, readout, track browser) use of their View.

A Protocol, so that the parts need not import the app that builds them: ``app.View`` satisfies it.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any, Protocol

from vista_viewer import layers as L
from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer import state as ST
from vista_viewer.camera import CameraRig


class ViewSurface(Protocol):
    """One viewer's panels, layers and state, as its parts read and drive them."""

    app: Any                              # the ViewerApp: shared params, single_submaps(params)
    data: ST.InspectorData
    gui: Any                              # viser's GUI API of this viewer
    snapshot: ST.Snapshot
    header: P.Header
    tracks: P.TracksPanel
    landmarks: P.LandmarksPanel
    pairs: P.PairsPanel | None
    results: P.ResultsPanel | None
    maps: list[L.MapLayer]
    pair_layer: L.PairLayer | None
    track_layer: L.TrackLayer
    camera_rig: CameraRig
    placement: Any                        # its Placement part

    @property
    def selected_pair(self) -> tuple[int, int] | None: ...

    def pair_geometry(self) -> S.PairGeometry | None: ...

    def syncing(self) -> AbstractContextManager[None]: ...
