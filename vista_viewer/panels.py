"""The inspector's GUI panels for one view, built with viser's GUI API (per browser connection).

Each function adds one folder and returns its handles; the view (``vista_viewer.app``)
wires them. The live thresholds come from the parameter definitions (symbol, unit, slider
range), so they are never restated here; a slider's range always holds every valid value
it starts with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from vista_core.params import VistaParams, gui_label, live_thresholds
from vista_viewer import state as ST

if TYPE_CHECKING:
    from viser import (GuiButtonHandle, GuiCheckboxHandle, GuiDropdownHandle, GuiImageHandle, GuiMarkdownHandle,
                       GuiSliderHandle, GuiUplotHandle)
    from viser._gui_handles import GuiProgressBarHandle

BESIDE, BY_LOCALIZATION, BY_PAIR, BY_TRUTH = ("beside A", "moved by the localisation", "moved by the pair's T_AB",
                                              "ground truth")
PLACEMENTS = (BESIDE, BY_LOCALIZATION, BY_PAIR, BY_TRUTH)
NO_TRACK = "(none)"
PANEL_LABEL = "VISTA inspector"
PR_TITLE = "precision / recall over S_max"
FRAMINGS = ("both maps", "map A", "map B", "selection")


def slider_key(section: str, name: str) -> str:
    """How the Thresholds panel keys a slider: "section.field" (two sections may share a field name)."""
    return f"{section}.{name}"


def threshold_specs(pair: bool) -> list[tuple[str, str, str, float, float, float]]:
    """(section, field, label, min, max, step) of the live thresholds (only Ω, w, α, n_max with one map)."""
    out = []
    for section, f in live_thresholds():
        if not pair and section != "submaps":
            continue
        lo, hi, step = f.metadata["ui"]
        out.append((section, f.name, gui_label(f), lo, hi, step))
    return out


@dataclass
class Header:
    """Above every folder, so it is the first screenful: how current the figures are, and the answer."""

    status: GuiMarkdownHandle
    progress: GuiProgressBarHandle
    answer: GuiMarkdownHandle       # the map-level answer: status, T_AB, confidence, support (empty with one map)


def add_header(gui, names: str) -> Header:
    gui.add_markdown(f"**VISTA** · {names}")
    return Header(gui.add_markdown("starting…"), gui.add_progress_bar(0.0, visible=False, animated=True),
                  gui.add_markdown(""))


@dataclass
class ViewPanel:
    framing: GuiDropdownHandle
    fit: GuiButtonHandle
    legend: GuiMarkdownHandle


def add_view_panel(gui, pair: bool) -> ViewPanel:
    with gui.add_folder("View"):
        framing = gui.add_dropdown("Frame", FRAMINGS if pair else FRAMINGS[1:2] + FRAMINGS[3:],
                                   initial_value=FRAMINGS[0] if pair else FRAMINGS[1])
        fit = gui.add_button("Fit", hint="move the camera to frame the choice above")
        legend = gui.add_markdown(ST.LEGEND)
    return ViewPanel(framing, fit, legend)


@dataclass
class TracksPanel:
    map: GuiDropdownHandle
    frame: GuiSliderHandle
    image: GuiImageHandle
    track: GuiDropdownHandle
    text: GuiMarkdownHandle


def add_tracks_panel(gui, data: ST.InspectorData) -> TracksPanel:
    with gui.add_folder("Tracks", expand_by_default=False):
        which = gui.add_dropdown("Map", tuple(f"{m.key.upper()}: {m.name}" for m in data.maps))
        seq = data.maps[0].sequence
        n = len(seq) if seq is not None else 1
        frame = gui.add_slider("Frame", min=0, max=max(n - 1, 1), step=1, initial_value=0)
        image = gui.add_image(np.zeros((48, 64, 3), np.uint8), label="tracked masks")
        track = gui.add_dropdown("Track", (NO_TRACK,))
        text = gui.add_markdown("")
    return TracksPanel(which, frame, image, track, text)


@dataclass
class LandmarksPanel:
    k_sigma: GuiSliderHandle
    ellipsoids: GuiCheckboxHandle
    windows: GuiCheckboxHandle
    all_windows: GuiCheckboxHandle
    frustums: GuiCheckboxHandle
    text: GuiMarkdownHandle


def add_landmarks_panel(gui, data: ST.InspectorData) -> LandmarksPanel:
    with gui.add_folder("Landmarks"):
        k = gui.add_slider("k-sigma", min=0.5, max=5.0, step=0.5, initial_value=2.0)
        ell = gui.add_checkbox("Ellipsoids", True)
        win = gui.add_checkbox("Submap windows", False, hint="the selected pair's windows")
        allw = gui.add_checkbox("All windows", False, hint="every submap window of both maps")
        fr = gui.add_checkbox("Camera frustums", True)
        text = gui.add_markdown(ST.map_text(data, data.params))
    return LandmarksPanel(k, ell, win, allw, fr, text)


@dataclass
class PairsPanel:
    pick: GuiDropdownHandle
    placement: GuiDropdownHandle
    placement_note: GuiMarkdownHandle   # why map B is not where the choice says (empty when it is)
    support: GuiCheckboxHandle
    text: GuiMarkdownHandle


def add_pairs_panel(gui, data: ST.InspectorData, placement: str = BY_LOCALIZATION) -> PairsPanel:
    with gui.add_folder("Correspondences"):
        pick = gui.add_dropdown("Submap pair", (ST.NO_PAIR,))
        options = PLACEMENTS if data.t_true is not None else PLACEMENTS[:3]
        choice = gui.add_dropdown("Map B", options, initial_value=placement)
        note = gui.add_markdown("")
        support = gui.add_checkbox("Localisation's pairs", False,
                                   hint="the windows of the submap pairs behind the answer, in teal")
        text = gui.add_markdown("no pair selected")
    return PairsPanel(pick, choice, note, support, text)


@dataclass
class ThresholdsPanel:
    note: GuiMarkdownHandle
    sliders: dict[str, GuiSliderHandle] = field(default_factory=dict)   # "section.field" -> slider


def add_thresholds_panel(gui, params: VistaParams, pair: bool, shared: bool) -> ThresholdsPanel:
    with gui.add_folder("Thresholds"):
        note = gui.add_markdown("*shared by every viewer of this server: a change here re-runs the search for all*"
                                if shared else "")
        sliders = {}
        for section, name, label, lo, hi, step in threshold_specs(pair):
            value = getattr(getattr(params, section), name)
            lo, hi = min(lo, value), max(hi, value)  # every valid value fits its slider
            sliders[slider_key(section, name)] = gui.add_slider(label, min=lo, max=hi, step=step, initial_value=value)
    return ThresholdsPanel(note, sliders)


@dataclass
class ResultsPanel:
    text: GuiMarkdownHandle
    plot: GuiUplotHandle
    definitions: GuiMarkdownHandle


def add_results_panel(gui) -> ResultsPanel:
    with gui.add_folder("Results"):
        text = gui.add_markdown("computing…")
        plot = gui.add_uplot(
            (np.array([0.0, 1.0]), np.array([np.nan, np.nan]), np.array([np.nan, np.nan])),
            ({"label": "recall"},
             {"label": "precision", "stroke": "rgb(255,140,30)", "width": 2, "points": {"show": True, "size": 4}},
             {"label": "current S_max", "stroke": "rgb(255,0,200)", "width": 0,
              "points": {"show": True, "size": 11, "fill": "rgb(255,0,200)"}}),
            title=PR_TITLE, aspect=1.3, legend={"show": False},
            axes=({"label": "recall"}, {"label": "precision"}),
            scales={"x": {"time": False, "range": (0.0, 1.0)}, "y": {"range": (0.0, 1.02)}})
        definitions = gui.add_markdown(f"<small>{ST.PR_KEY}</small>\n\n<small>{ST.PR_DEFINITIONS}</small>")
    return ResultsPanel(text, plot, definitions)
