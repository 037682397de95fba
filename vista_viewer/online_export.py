"""``vista view LOC --export DIR``: an online run (``vista localize --online``'s LOC folder) as a recording.

The recording plays the story of the stream, one step per event of LOC/events.jsonl: map B growing over
map A (beside it until localised, then moved by T_AB), B's submap windows searched so far, the windows
of both maps behind the answer highlighted, and, above map A, the status and the answer (a label) and the timeline of
the status against the frames with the first localisation marked (an image). The frames are drawn by the
live view's own ``live.OnlineScene`` on a viser server no browser joins, recorded with viser's serializer;
the folder is the static export's (``export.write_export``): viser's client, scene.viser, README.txt.
Beside the timeline, the frame of each event with its masks, when the streamed sequence is still where
the run says.

Made after the fact from the finished LOC folder alone (and the reference run that loc.json names): the
events give each update's status, answer and counts; map B at each event is the final map's landmarks of
the tracks the stream had solved by then (``online.solved_at_events``, from LOC/run's tracks and label
images), where the final map puts them (a track's solution depends on it alone); B's submaps are built on
them as the stream built them. Before the end, the stream's map differs from that by the landmarks near
the noise model's gate (the gate of the ended tracks, not of all): the counts written are the events',
the points drawn the final map's.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vista_core.errors import VistaError
from vista_core.localization.online import Event, first_localized, solved_at_events
from vista_core.data.sequence import Sequence
from vista_core.mapping.runs import Run
from vista_core.matching.submaps import Submaps
from vista_core.params import VistaParams
from vista_viewer import scene as S
from vista_viewer.export import OVERLAY_CSS, STATUS_WORDS, Exported, Recorder, free_port, quiet, write_export
from vista_viewer.live import FIRST_FIX, NO_EVENT, STATUS_COLORS, OnlineScene, frame_picture

STORY_S = 40.0      # the stream's flight time is squeezed into at most this long a recording
MIN_STEP_S = 0.4    # every event stays on screen at least this long
OPEN_HOLD_S = 1.5   # map A alone before the first event
END_HOLD_S = 4.0    # the final answer before the loop starts again
FRAMING_MARGIN = 0.75  # of layers.framing: its bounding sphere leaves room enough around the maps and the HUD


class OnlineExportError(VistaError):
    """A LOC folder that cannot be exported; the message names the file."""


@dataclass(frozen=True)
class OnlineStory:
    """A finished online run read back: what the recording is made of."""

    loc: Path
    reference: Run
    run_b: Run
    params: VistaParams
    events: list[Event]
    frames: int                    # frames of the stream
    t0: float                      # the stream's first timestamp (s)
    tracks_at: list[np.ndarray]    # per event, the track ids of map B then
    sequence: Sequence | None      # the streamed sequence, for its frames (None when it is not there)
    sequence_note: str = ""        # why not


def is_online_run(path: Path) -> bool:
    """Whether ``path`` is an online run's LOC folder (it holds events.jsonl, or loc.json beside run/)."""
    path = Path(path)
    return (path / "events.jsonl").exists() or ((path / "loc.json").is_file() and (path / "run").is_dir())


def load_story(loc: str | Path) -> OnlineStory:
    """LOC's events, final answer, map B and reference run, checked (an OnlineExportError, or the loaders'
    errors, naming the file)."""
    from vista_core.localization.answer import load_localization
    from vista_core.localization.replay import read_events
    from vista_core.mapping.runs import load_run
    from vista_core.params import ParameterError, from_dict
    loc = Path(loc)
    if not loc.is_dir():
        raise OnlineExportError(f"{loc}: not a folder (an online run's LOC folder, from vista localize --online)")
    events = read_events(loc / "events.jsonl")
    where = loc / "loc.json"
    if not where.exists():
        raise OnlineExportError(f"{where}: file is missing (the stream did not finish; only a finished online run "
                                f"is exported)")
    info = load_localization(where)
    if not events[-1].final:
        raise OnlineExportError(f"{loc / 'events.jsonl'}: has no final event, though {where} exists")
    if not isinstance(info.get("run_a"), str) or not isinstance(info.get("params"), dict):
        raise OnlineExportError(f"{where}: not an online run's answer (needs run_a and params)")
    try:
        params = from_dict(info["params"])
    except ParameterError as exc:
        raise OnlineExportError(f"{where}: params: {exc}") from None
    run_b = load_run(loc / "run")
    try:
        reference = load_run(info["run_a"])
    except VistaError as exc:  # moved, or another machine's path: say where it was named
        raise OnlineExportError(f"{where}: run_a: {' '.join(str(exc).split())}") from None
    online = info.get("online") if isinstance(info.get("online"), dict) else {}
    frames = online.get("frames", run_b.frames)
    if isinstance(frames, bool) or not isinstance(frames, int) or not 0 < frames < 1 << 31:
        raise OnlineExportError(f"{where}: online.frames must be a positive whole number, got {frames!r}")
    if events[-1].frame >= frames:
        raise OnlineExportError(f"{loc / 'events.jsonl'}: an event at frame {events[-1].frame}, past the "
                                f"{frames} frames of the stream ({where})")
    tracks_at = solved_at_events(run_b.tracks(), events, params.tracking.group_size, run_b.labels)
    try:  # the frames are shown when the sequence is still where the stream read it
        sequence, note = run_b.sequence(), ""
    except VistaError as exc:
        sequence, note = None, " ".join(str(exc).split())
    t0 = _stream_start(events, online.get("first_localized_s"), sequence)
    return OnlineStory(loc, reference, run_b, params, events, frames, t0, tracks_at, sequence, note)


def _stream_start(events: list[Event], first_localized_s: object, sequence: Sequence | None) -> float:
    """The stream's first timestamp (s): the sequence's; else the first fix's less loc.json's seconds to it;
    else the first event's."""
    if sequence is not None and len(sequence.timestamps):
        return float(sequence.timestamps[0])
    first = first_localized(events)
    if first is not None and isinstance(first_localized_s, (int, float)) and not isinstance(first_localized_s, bool):
        try:
            seconds = float(first_localized_s)
        except OverflowError:
            seconds = float("nan")
        if np.isfinite(seconds):
            return first.timestamp - seconds
    return events[0].timestamp


def frame_at(story: OnlineStory, k: int) -> np.ndarray | None:
    """Frame k with its masks (``live.frame_picture``), or None without the sequence or its image."""
    if story.sequence is None:
        return None
    try:
        return frame_picture(story.sequence.image(k), story.run_b.labels(k))
    except VistaError:
        return None


def map_b_at(story: OnlineStory) -> Iterator[tuple[Event, np.ndarray, np.ndarray, Submaps | None]]:
    """Per event: (the event, map B's track ids, their landmarks in B's frame, B's submaps) then."""
    from vista_core.matching import submaps as submaps_mod
    lm = story.run_b.map
    track = lm.track.astype(np.int64)
    sigma_max = lm.sigma_max  # once for the whole map: a landmark's σ does not change as B grows
    for event, ids in zip(story.events, story.tracks_at):
        rows = np.isin(track, ids)
        mu = lm.mu[rows].astype(float)
        sub = submaps_mod.build(mu, story.params.submaps, story.run_b.camera_tilt_deg, sigma_max[rows]) \
            if len(mu) else None
        yield event, track[rows], mu, sub


def stream_name(story: OnlineStory) -> str:
    """The streamed sequence's folder name (the LOC folder's, when its run does not say)."""
    seq = story.run_b.info.get("sequence")
    return Path(seq).name if isinstance(seq, str) and seq else story.loc.name


def step_times(events: list[Event]) -> np.ndarray:
    """When each event comes in the recording (s): at its stream time, squeezed into ``STORY_S``, every event
    at least ``MIN_STEP_S`` after the one before."""
    t = np.array([e.timestamp for e in events], float)
    flight = float(t[-1] - t[0]) if len(t) else 0.0
    scale = min(1.0, STORY_S / flight) if flight > 0 else 1.0
    gaps = np.maximum(np.diff(t, prepend=t[:1]) * scale, MIN_STEP_S)
    gaps[0] = OPEN_HOLD_S
    return np.cumsum(gaps)


def record_story(story: OnlineStory, server) -> tuple[bytes, float]:
    """The recording of ``story`` on ``server`` (no client): (the .viser bytes, its length in s)."""
    from vista_viewer import layers as L
    mu_a = story.reference.map.mu
    from vista_core.matching import submaps as submaps_mod
    cam = story.sequence.camera if story.sequence is not None else None
    submaps_a = submaps_mod.build(mu_a, story.params.submaps, story.reference.camera_tilt_deg,
                                  story.reference.map.sigma_max)
    drawing = OnlineScene(server, mu_a, story.frames, story.t0, hud=True,
                          title=f"VISTA online · {stream_name(story)} against {story.reference.root.name}",
                          frame_shape=None if cam is None else (cam.height, cam.width), submaps_a=submaps_a)
    lm_b = story.run_b.map.mu
    beside = S.transform_points(S.beside_transform(mu_a, lm_b), lm_b)
    top = drawing.hud_top()
    start = L.framing(np.concatenate([mu_a, beside, top[None]]), margin=FRAMING_MARGIN)
    if start is None:
        raise OnlineExportError(f"{story.reference.root}: map A has no landmarks: nothing to export")
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.position, server.initial_camera.look_at = start
    rec = Recorder(server)
    rec.camera(*start)  # every loop starts from here
    times = step_times(story.events)
    for k, (event, tracks, mu, sub) in enumerate(map_b_at(story)):
        rec.sleep(float(times[k]) - rec.t)
        drawing.show(event, story.events[:k + 1], tracks, mu, sub, frame_at(story, event.frame))
    rec.sleep(END_HOLD_S)
    return rec.serializer.serialize(), rec.t


# the overlay sits low on the left, clear of the status label and the timeline above map A
_BELOW = "#vista-overlay{top:auto;bottom:56px;max-width:min(30em,44vw)}#vista-overlay h1{font-size:15px}"


def overlay_html(story: OnlineStory) -> str:
    """The export's overlay: the title, the final answer, the first localisation and the legend."""
    esc = html.escape
    last, first = story.events[-1], first_localized(story.events)
    head = f"Map B: {STATUS_WORDS.get(last.status, last.status)} in map A at the end, confidence " \
           f"{last.confidence:.2f}"
    lines = [f"{len(story.events)} updates over {story.frames} frames; map B {last.landmarks_b} landmarks, "
             f"{last.submaps_b} submaps, {last.pairs_searched} submap pairs searched",
             "first localisation: " + ("never" if first is None else
                                      f"frame {first.frame}, {first.timestamp - story.t0:.2f} s into the flight"),
             "above map A: the answer at each update, the status against the frames"
             + (" and the frame with its masks" if story.sequence is not None else
                f" (no frames: {story.sequence_note})")]
    legend = [(S.MAP_COLORS["a"], "map A"), (S.MAP_COLORS["b"], "map B"), ((90, 90, 160), "B's submap windows"),
              (S.SUPPORT, "windows of both maps behind the answer")] + \
             [(STATUS_COLORS[s], STATUS_WORDS[s].split(" (")[0]) for s in STATUS_COLORS] + \
             [(NO_EVENT, "no answer yet, frames to come"), (FIRST_FIX, "first localisation")]
    items = "".join(f'<li><span style="background:rgb{tuple(int(c) for c in rgb)}"></span>{esc(text)}</li>'
                    for rgb, text in legend)
    body = "".join(f"<p>{esc(x)}</p>" for x in lines)
    return (f"<style>{OVERLAY_CSS}{_BELOW}</style><div id=\"vista-overlay\" role=\"note\">"
            f"<h1>VISTA online: map B localised in map A as it flies</h1>"
            f"<p class=\"sub\">{esc(stream_name(story))} streamed against {esc(story.reference.root.name)}</p>"
            f"<p class=\"answer\"><b>{esc(head)}</b></p>{body}<ul>{items}</ul></div>")


def export_online(loc: str | Path, out_dir: str | Path, overwrite: bool = False) -> Exported:
    """Write the recording of the online run ``loc`` to ``out_dir`` (see the module docstring), whole or not
    at all."""
    import viser
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    story = load_story(loc)
    with quiet():
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), label="VISTA online export")
    try:
        recording, duration = record_story(story, server)
    finally:
        with quiet():
            server.stop()
    return write_export(out, recording, duration, overlay_html(story), overwrite, "VISTA online run",
                        "the story")

