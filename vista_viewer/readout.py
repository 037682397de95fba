"""One viewer's readout of the shared search: the status line, the panel's title (the re-match's progress,
in view however far the panel is scrolled), the answer under the title, and the Results folder."""

from __future__ import annotations


from vista_viewer import panels as P
from vista_viewer import state as ST
from vista_viewer.view_surface import ViewSurface



def pr_title(snap: ST.Snapshot) -> str:
    """The PR plot's title, marked partial (with the share of pairs done) while a re-match runs."""
    prog = snap.progress
    if not snap.partial:
        return P.PR_TITLE
    done = "" if prog is None else f", {prog.done:,} of {prog.total:,} pairs"
    return f"PARTIAL{done} · {P.PR_TITLE}"


def _set(markdown, text: str) -> None:
    """Send a markdown block only when its text changed."""
    if markdown.content != text:
        markdown.content = text


class Readout:
    """How current the figures are, the answer, hypotheses and precision-recall, for one view."""

    def __init__(self, view: ViewSurface):
        self.view = view
        self._label = None

    def show(self, snap: ST.Snapshot) -> None:
        v = self.view
        header = v.header
        _set(header.status, ST.status_text(snap))
        prog = snap.progress
        header.progress.visible = bool(snap.partial)
        if prog is not None:
            header.progress.value = 100.0 * prog.done / max(prog.total, 1)
        label = ST.panel_label(snap)
        if label != self._label:
            v.gui.set_panel_label(label)
            self._label = label
        if snap.result is not None:
            v.maps[0].set_inliers(snap.result.submaps_a.inliers)
            if len(v.maps) > 1:
                v.maps[1].set_inliers(snap.result.submaps_b.inliers)
        if v.results is None:
            return
        _set(header.answer, ST.localization_text(v.data, snap))
        _set(v.results.text, ST.results_text(v.data, snap))
        plot = ST.pr_plot_data(snap)
        if plot is not None:
            v.results.plot.data = plot
        title = pr_title(snap)
        if v.results.plot.title != title:
            v.results.plot.title = title
