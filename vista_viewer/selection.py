"""One viewer's selected submap pair: the pair list, its drawing (lines, matched landmarks, windows), the
windows behind the answer, and the selection kept across a rebuild of the windows.

A change of Ω, w, α or n_max rebuilds the windows and renumbers them. The selection then
follows its two windows where the new grid still has them (the same landmarks), and is
cleared, with a note in the Correspondences panel, where it does not.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vista_core.errors import VistaError
from vista_core.evaluation import protocol as evaluation
from vista_viewer import scene as S
from vista_viewer import state as ST
from vista_viewer.view_surface import ViewSurface

if TYPE_CHECKING:
    from vista_core.params import VistaParams


class PairSelection:
    """The selected pair (i, j) of one view, or None, and everything drawn for it."""

    def __init__(self, view: ViewSurface):
        self.view = view
        self.pair: tuple[int, int] | None = None
        self.windows = None      # the window thresholds (params.submaps) the pair's numbers refer to
        self.note = ""           # why a selection was cleared or moved, until the next selection

    # ------------------------------------------------------------------ the pair list
    def set_options(self, options: tuple[str, ...]) -> None:
        """The dropdown's strongest pairs; the selection stays listed, labelled by its latest result."""
        v = self.view
        pick = v.pairs.pick
        wanted = (ST.NO_PAIR,) + options
        if self.pair is not None:
            mine = [o for o in options if ST.parse_pair_label(o) == self.pair]
            if not mine:
                snap = v.snapshot
                k = snap.result.pairs.index(*self.pair) if snap.result is not None else None
                label = ST.pair_label(snap, k) if k is not None else f"A{self.pair[0]} × B{self.pair[1]}"
                wanted = wanted + (label,)
                mine = [label]
        else:
            mine = [ST.NO_PAIR]
        if tuple(pick.options) != wanted or pick.value != mine[0]:
            with v.syncing():
                pick.options = wanted
                pick.value = mine[0]

    def select(self, pair: tuple[int, int] | None, note: str = "", windows=None) -> None:
        """Select (i, j) of the windows of ``windows`` (a ``SubmapParams``; default: the shown snapshot's).

        The dropdown follows at once when ``windows`` are the shown snapshot's, else with the next one
        (the shown labels name the old windows)."""
        v = self.view
        self.pair, self.note = pair, note
        shown = v.snapshot.params.submaps
        self.windows = windows if windows is not None else shown
        if v.pairs is not None and ST.parse_pair_label(v.pairs.pick.value) != pair and \
                (pair is None or self.windows == shown):
            self.set_options(ST.pair_options(v.snapshot) if self.windows == shown else ())

    # ------------------------------------------------------------------ across a rebuild of the windows
    def carry(self, old: "VistaParams", new: "VistaParams") -> None:
        """Follow the selected windows from ``old``'s windows to ``new``'s (by their landmarks), or clear it."""
        if self.pair is None or old.submaps == new.submaps:
            return
        rematcher = self.view.app.recomputer.rematcher
        try:
            before, after = rematcher.submaps(old), rematcher.submaps(new)
        except VistaError:
            return  # the new windows cannot be built: the status line says why, the selection waits
        label = f"A{self.pair[0]} × B{self.pair[1]}"
        moved = S.carried_pair(before, after, self.pair)
        if moved is None:
            self.select(None, windows=new.submaps,
                        note=f"*the selection {label} was cleared: the windows were rebuilt (Ω, w, α or n_max "
                             f"changed) and none of the new ones holds the same landmarks as its windows*")
        elif moved != self.pair:
            self.select(moved, windows=new.submaps,
                        note=f"*the selection {label} is now A{moved[0]} × B{moved[1]}: the same windows, "
                             f"renumbered when the windows were rebuilt*")
        else:
            self.select(moved, note=self.note, windows=new.submaps)

    # ------------------------------------------------------------------ drawing
    def draw(self) -> None:
        """The selected pair's lines (green / red by verdict), its matched landmarks and its two windows."""
        v = self.view
        if v.pairs is None:
            return
        v.placement.apply()
        geo = v.pair_geometry()
        note = f"\n\n{self.note}" if self.note else ""
        if geo is None:
            v.pair_layer.set(None, None)
            for m in v.maps:
                m.set_matched(None, None)
                m.set_selected_window(None, 0.0)
            text = "no pair selected" if self.pair is None else ST.pair_details(v.data, v.snapshot, self.pair)
            v.pairs.text.content = text + note
            return
        a, b = v.data.maps
        la, lb = geo.landmarks_a, geo.landmarks_b
        segs = S.correspondence_segments(a.mu[la], b.mu[lb], v.placement.transform())
        colors = np.tile(np.array(S.UNKNOWN, np.uint8), (len(segs), 1))
        if v.data.t_true is not None and len(segs):
            err = evaluation.association_errors(a.mu, b.mu, la, lb, v.data.t_true)
            good = err < v.snapshot.params.evaluation.max_association_error
            colors[good], colors[~good] = S.CORRECT, S.WRONG
        v.pair_layer.set(segs, colors)
        v.maps[0].set_matched(a.mu[la], colors)
        v.maps[1].set_matched(b.mu[lb], colors)
        i, j = self.pair
        sa, sb = geo.submaps_a, geo.submaps_b
        v.maps[0].set_selected_window(sa.centers[i] if i < len(sa) else None, sa.window_size)
        v.maps[1].set_selected_window(sb.centers[j] if j < len(sb) else None, sb.window_size)
        v.pairs.text.content = ST.pair_details(v.data, v.snapshot, self.pair) + note

    def draw_support(self) -> None:
        """The windows of the submap pairs behind the localisation (both maps), when asked for."""
        v = self.view
        if v.pairs is None:
            return
        snap = v.snapshot
        loc = snap.localization
        on = v.pairs.support.value and loc is not None and snap.result is not None and len(loc.supporting_pairs)
        for k, m in enumerate(v.maps):
            if not on:
                m.set_support(None, 0.0)
                continue
            subs = snap.result.submaps_a if k == 0 else snap.result.submaps_b
            idx = np.unique(loc.supporting_pairs[:, k])
            m.set_support(subs.centers[idx[idx < len(subs)]], subs.window_size)

    def draw_windows(self) -> None:
        """Every window (when asked for); the selected pair's when asked for or when a pair is selected."""
        v = self.view
        lm = v.landmarks
        snap = v.snapshot
        subs = None
        if snap.result is not None:
            subs = (snap.result.submaps_a, snap.result.submaps_b)
        elif not v.data.pair:
            subs = (v.app.single_submaps(snap.params),)
        for k, m in enumerate(v.maps):
            sm = subs[k] if subs is not None and k < len(subs) else None
            m.set_windows(sm.centers if sm is not None else None, sm.window_size if sm is not None else 0.0,
                          lm.all_windows.value)
            if sm is not None and not v.data.pair:
                m.set_inliers(sm.inliers)
        if not (lm.windows.value or lm.all_windows.value or self.pair is not None):
            for m in v.maps:
                m.selected_window.visible = False
