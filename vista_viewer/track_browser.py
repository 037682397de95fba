"""One viewer's Tracks panel: the frame shown with its tracked masks, and the selected track in the scene."""

from __future__ import annotations


import numpy as np

from vista_viewer import panels as P
from vista_viewer import scene as S
from vista_viewer import state as ST
from vista_viewer.view_surface import ViewSurface



class TrackBrowser:
    """Frames and tracks of either map, for one view."""

    def __init__(self, view: ViewSurface):
        self.view = view

    def current_map(self) -> ST.MapData:
        t = self.view.tracks
        options = list(t.map.options)
        k = options.index(t.map.value) if t.map.value in options else 0
        return self.view.data.maps[k]

    def selected_track(self) -> int | None:
        v = self.view.tracks.track.value
        return None if v in (P.NO_TRACK, "", None) else int(v)

    def on_map(self) -> None:
        m = self.current_map()
        t = self.view.tracks
        n = len(m.sequence) if m.sequence is not None else 1
        t.frame.max = max(n - 1, 1)
        t.frame.value = min(int(t.frame.value), n - 1)
        self.show_frame()

    def show_frame(self) -> None:
        """The Tracks panel's frame: tinted masks, track ids, the camera in the scene."""
        v = self.view
        t = v.tracks
        m = self.current_map()
        k = int(t.frame.value)
        if m.sequence is None:
            t.text.content = f"map {m.key.upper()}: {m.problem}"
            return
        rgb = m.sequence.image(k)
        labels = m.run.labels(k, m.sequence)
        ids = np.zeros(0, np.int64) if labels is None else np.unique(labels)
        ids = ids[ids > 0]
        selected = self.selected_track()
        options = (P.NO_TRACK,) + tuple(str(int(i)) for i in ids)
        if selected is not None and str(selected) not in options:
            options = options + (str(selected),)
        path = None
        if selected is not None and m.tracks is not None and selected in m.track_rows:
            _, path = m.tracks.detections(m.track_rows[selected])
        img = rgb if labels is None else S.mask_overlay(rgb, labels, selected=selected, path=path)
        t.image.image = img
        if tuple(t.track.options) != options:
            t.track.options = options
        v.maps[v.data.maps.index(m)].set_current_camera(m.sequence.poses[k], img[::4, ::4])
        t.text.content = ST.track_text(m, k, len(ids), labels is not None, selected)

    def on_track(self) -> None:
        v = self.view
        self.show_frame()
        m = self.current_map()
        track = self.selected_track()
        if track is None:
            v.track_layer.clear()
            return
        v.track_layer.show(m, track, float(v.landmarks.k_sigma.value))
        pts = v.track_layer.points(m, track)
        if len(pts):
            v.camera_rig.frame(v.placement.world(m.key, pts))

    def on_k_sigma(self) -> None:
        v = self.view
        k = float(v.landmarks.k_sigma.value)
        for m in v.maps:
            m.set_ellipsoid_scale(k)
        v.track_layer.set_k_sigma(k)
