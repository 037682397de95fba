"""Where one viewer draws map B: beside A, moved by the localisation, by the selected pair's T_AB, or by the truth.

A choice that cannot be honoured now (no answer yet, during a re-match; a pair too small for a
transform) leaves B beside A and says why under the dropdown; an answer that may still change
(the search is running) says so.
"""

from __future__ import annotations


import numpy as np

from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer.view_surface import ViewSurface



class Placement:
    """Map B's placement for one view (its own choice; the answer it follows is shared)."""

    def __init__(self, view: ViewSurface):
        self.view = view

    def transform_and_reason(self) -> tuple[np.ndarray, str]:
        """(the transform B is drawn with, a note when it is not the chosen one or may still change, else "")."""
        v = self.view
        data = v.data
        if not data.pair:
            return np.eye(4), ""
        beside = S.beside_transform(data.maps[0].mu, data.maps[1].mu, gap=2.0 * data.unit)
        choice = v.pairs.placement.value
        snap = v.snapshot
        if choice == P.BY_LOCALIZATION:
            loc = snap.localization
            if loc is not None and loc.T_ab is not None:
                return loc.T_ab, ("*map B is placed by the answer so far: the search is running, it may change*"
                                  if snap.partial else "")
            if snap.partial:
                why = "no answer yet: the search is running"
            elif loc is None:
                why = "no answer: there is no search result" if snap.result is None else "no answer"
            else:
                why = "the maps are not localised against each other (no answer to move B by)"
            return beside, f"*map B stays beside A: {why}*"
        if choice == P.BY_PAIR:
            if v.selected_pair is None:
                return beside, "*map B stays beside A: no submap pair is selected*"
            geo = v.pair_geometry()
            if geo is None or geo.T_ab is None:
                return beside, "*map B stays beside A: the selected pair has too few associations for a transform*"
            return geo.T_ab, ""
        if choice == P.BY_TRUTH and data.t_true is not None:
            return data.t_true, ""
        return beside, ""

    def transform(self) -> np.ndarray:
        return self.transform_and_reason()[0]

    def apply(self) -> None:
        """Move B's frame and say why when it is not where the choice says."""
        v = self.view
        if len(v.maps) < 2:
            return
        T, why = self.transform_and_reason()
        v.maps[1].place(T)
        if v.pairs.placement_note.content != why:
            v.pairs.placement_note.content = why

    def world(self, key: str, points: np.ndarray) -> np.ndarray:
        """Map-frame points of map ``key`` where they are drawn (B moves with its placement)."""
        if key == "b":
            return S.transform_points(self.transform(), points)
        return np.asarray(points, float)
