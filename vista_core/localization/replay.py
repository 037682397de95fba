"""``vista localize REF_RUN --online SEQUENCE --out LOC``: a sequence folder replayed as a stream.

Frames are pushed to an ``online.OnlineLocalizer`` at their timestamps (``speed`` times faster; ``max``:
at once; a frame that comes while the last one is still being worked on waits, none is dropped). ::

    LOC/
      events.jsonl   one JSON object per update (``online.Event``), appended and flushed as it is made
      run/           map B as a run folder (``mapping.runs``): masks/ per frame as it is tracked; the tracks,
                     map and run.json (``online``: frames done, complete or not) rewritten, each file
                     atomically, at the end of every tracker group and at the end
      match/         the final search (``vista match``'s folder), at the end
      loc.json       the final answer (``vista localize``'s), with ``online``: first fix, updates, timing

A stream that stops, is killed or meets a bad frame (wrong size, corrupt image, a pose going back in time:
refused in one line naming the frame, exit 2) keeps every event already written and a run readable up
to the last finished group.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from vista_core.data.files import atomic_write_bytes, atomic_write_text
from vista_core.data.sequence import open_stream
from vista_core.errors import VistaError
from vista_core.localization.answer import STATUSES
from vista_core.localization.online import Event, OnlineLocalizer, OnlineResult, first_localized
from vista_core.mapping.runs import load_run, run_info, save_run_files
from vista_core.matching.match_files import save_run_match
from vista_core.params import VistaParams, to_dict
from vista_core.runtime.cluster import executor_for


def parse_speed(text: str) -> float:
    """``--speed``: a positive factor over real time, or ``max`` (as fast as it can: inf)."""
    if text == "max":
        return float("inf")
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or value <= 0:
        raise VistaError(f"--speed must be a positive number or max, got {text!r}")
    return value


def paced(timestamps: np.ndarray, speed: float) -> Iterator[int]:
    """Frame indices, each once the wall clock has reached its timestamp (``speed`` times faster than real
    time; inf: at once). A frame late because the last one took long comes at once: none is dropped."""
    wall0, t0 = time.monotonic(), float(timestamps[0]) if len(timestamps) else 0.0
    for k in range(len(timestamps)):
        wait = wall0 + (float(timestamps[k]) - t0) / speed - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        yield k


def event_line(e: Event) -> str:
    """The line printed when the status changes."""
    where = ""
    if e.T_ab is not None:
        yaw = float(np.degrees(np.arctan2(e.T_ab[1][0], e.T_ab[0][0])))
        where = f", yaw {yaw:.1f}°, t = ({e.T_ab[0][3]:.2f}, {e.T_ab[1][3]:.2f}, {e.T_ab[2][3]:.2f}) m"
    status = f"{e.status}, awaiting confirmation" if e.awaiting_confirmation else e.status
    return (f"frame {e.frame} (t = {e.timestamp:.2f} s): {status} (confidence {e.confidence:.2f}, support "
            f"{e.support:.0f} from {len(e.supporting_pairs)} submap pairs){where}; {e.landmarks_b} landmarks in B, "
            f"{e.pairs_searched} pairs searched{' [final]' if e.final else ''}")


class _RunWriter:
    """LOC/run as the stream goes: masks per frame, the rest at group ends (see the module docstring)."""

    def __init__(self, root: Path, ol: OnlineLocalizer, sequence_frames: int, params: VistaParams):
        self.root, self.ol, self.n, self.params = root, ol, sequence_frames, params
        (root / "masks").mkdir(parents=True, exist_ok=True)

    def frame(self, k: int, labels: np.ndarray) -> None:
        ok, png = cv2.imencode(".png", labels.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise VistaError(f"{self.root / 'masks'}: cannot encode the label image of frame {k}")
        atomic_write_bytes(self.root / "masks" / f"{k:06d}.png", png.tobytes())

    def snapshot(self, complete: bool) -> None:
        last = self.ol.last
        if last is None or not len(last[1]):
            return
        tracks, lm, stats = last[:3]
        tracks = replace(tracks, meta={**tracks.meta, "frames": self.n})  # a run of the whole sequence, so far
        online = {"frames_done": self.ol.frames, "complete": complete}
        save_run_files(self.root, tracks, lm, lambda map_bytes: run_info(
            self.ol.sequence_root, "auto", self.params, self.n, (self.ol.sequence_root / "groundtruth.json").exists(),
            lm, stats, map_bytes, online=online,
            tracking_timing={k: round(v, 3) for k, v in self.ol.tracker.timing.items()}))


def run_online(reference: str | os.PathLike, sequence: str | os.PathLike, out: str | os.PathLike,
               params: VistaParams, speed: float = float("inf"), overwrite: bool = False, workers: int = 0,
               cluster=None, say: Callable[[str], None] | None = None) -> dict:
    """Replay SEQUENCE against REF_RUN into LOC (see the module docstring); returns loc.json's content.
    ``say``: called with a line per change of status."""
    out = Path(out)
    ref = load_run(reference)
    seq = open_stream(sequence)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    if out.exists():
        shutil.rmtree(out) if out.is_dir() and not out.is_symlink() else out.unlink()
    out.mkdir(parents=True)
    t_start = time.perf_counter()
    with executor_for(cluster, workers) as executor:
        ol = OnlineLocalizer(ref, params, seq.camera, seq.root, workers, executor)
        writer = _RunWriter(out / "run", ol, len(seq), params)
        status = None
        with open(out / "events.jsonl", "a", encoding="utf-8") as log:
            def emit(events: list[Event]) -> None:
                nonlocal status
                for e in events:
                    log.write(json.dumps(e.to_json()) + "\n")
                    log.flush()
                    os.fsync(log.fileno())
                    if (e.status, e.awaiting_confirmation) != status or e.final:
                        status = (e.status, e.awaiting_confirmation)
                        if say is not None:
                            say(event_line(e))

            try:
                for k in paced(seq.timestamps, speed):
                    name = f"{seq.image_paths[k]}: frame {k}"
                    events = ol.push(seq.image(k), seq.poses[k], float(seq.timestamps[k]), name=name)
                    writer.frame(k, ol.labels)
                    if (k + 1) % params.tracking.group_size == 0:
                        writer.snapshot(complete=False)
                    emit(events)
                result = ol.finish()
                emit(result.events[-1:])
            finally:
                ol.close()
    writer.snapshot(complete=True)
    return _write_answer(out, ref.root, result, params, time.perf_counter() - t_start, seq.timestamps)


def _write_answer(out: Path, reference: Path, result: OnlineResult, params: VistaParams, wall_s: float,
                  stamps: np.ndarray) -> dict:
    """LOC/match and LOC/loc.json of the finished stream."""
    match_where = None
    if result.search is not None:
        save_run_match(result.search, reference, out / "run", params, out / "match", overwrite=True)
        match_where = str((out / "match").resolve())
    loc = result.localization
    first = first_localized(result.events)
    flight_s = float(stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    online = {"frames": int(len(stamps)), "updates": len(result.events),
              "first_localized_frame": None if first is None else first.frame,
              "first_localized_s": None if first is None else round(first.timestamp - float(stamps[0]), 3),
              "flight_s": round(flight_s, 3), "wall_s": round(wall_s, 3),
              "real_time_factor": round(flight_s / wall_s, 4) if wall_s > 0 else None,
              "timing": {k: round(v, 3) for k, v in result.timing.items()}}
    info = {**loc.to_json(params.localization), "run_a": str(Path(reference).resolve()),
            "run_b": str((out / "run").resolve()), "match": match_where, "s_max": params.search.min_correspondences,
            "online": online, "params": to_dict(params)}
    atomic_write_text(out / "loc.json", json.dumps(info, indent=2) + "\n")
    return info


# ----------------------------------------------------------------------------- reading a LOC folder back

MAX_EVENTS_BYTES = 1 << 28


class EventsError(VistaError):
    """A LOC/events.jsonl that cannot be read back; the message names the file and the line."""


_EVENT_NUMBERS = ("timestamp", "wall_time", "confidence", "support", "latency_s")
_EVENT_COUNTS = ("frame", "landmarks_b", "submaps_b", "pairs_searched", "pairs_run", "pairs_cached")


def _event(value: object, fail: Callable[[str], EventsError]) -> Event:
    """One line's JSON object as an Event, every field checked."""
    from vista_core.data.files import json_matrix, short
    if not isinstance(value, dict):
        raise fail(f"not a JSON object, got {short(value)}")
    missing = [k for k in ("status", "T_ab", "supporting_pairs", *_EVENT_NUMBERS, *_EVENT_COUNTS) if k not in value]
    if missing:
        raise fail(f"the event has no {missing[0]!r}")
    if value["status"] not in STATUSES:
        raise fail(f"status {short(value['status'])} is none of {', '.join(STATUSES)}")
    for k in _EVENT_COUNTS:
        v = value[k]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 1 << 53:
            raise fail(f"{k} must be a whole number from 0, got {short(v)}")
    for k in _EVENT_NUMBERS:
        v = value[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(float(v)):
            raise fail(f"{k} must be a finite number, got {short(v)}")
    T = value["T_ab"]
    if T is not None and json_matrix(T) is None:
        raise fail("T_ab must be a 4 x 4 nested list of finite numbers or null")
    if value["status"] != "localized":  # a transform that is no answer places nothing (as load_localization)
        T = None
    pairs = value["supporting_pairs"]
    if not isinstance(pairs, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                        and 0 <= x < 1 << 31 for x in p) for p in pairs):
        raise fail("supporting_pairs must be a list of [i, j] submap indices")
    flags = {k: value.get(k, False) for k in ("final", "awaiting_confirmation")}  # absent in older files: false
    for k, v in flags.items():
        if not isinstance(v, bool):
            raise fail(f"{k} must be true or false, got {short(v)}")
    if flags["awaiting_confirmation"] and value["status"] != "not_localized":
        raise fail(f"an event awaiting confirmation is not_localized, not {short(value['status'])}")
    return Event(status=value["status"], T_ab=json_matrix(T) if T is not None else None, supporting_pairs=pairs,
                 **flags, **{k: float(value[k]) for k in _EVENT_NUMBERS}, **{k: value[k] for k in _EVENT_COUNTS})


def read_events(path: str | os.PathLike) -> list[Event]:
    """A LOC/events.jsonl as written by ``run_online``: one event per line, frames in order. A truncated
    last line, a line that is not an event, frames going back or no event at all is an EventsError naming
    the file (and the line)."""
    from vista_core.data.files import parse_json, read_bytes
    path = Path(path)
    data = read_bytes(path, MAX_EVENTS_BYTES, lambda msg: EventsError(f"{path}: {msg}"))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise EventsError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    lines = text.split("\n")
    if lines[-1]:
        raise EventsError(f"{path}:{len(lines)}: the last line is cut short (no line end): a stream killed "
                          f"while writing it")
    events: list[Event] = []
    for n, line in enumerate(lines[:-1], 1):
        def fail(msg: str, n: int = n) -> EventsError:
            return EventsError(f"{path}:{n}: {msg}")

        e = _event(parse_json(line, fail), fail)
        if events and e.frame < events[-1].frame:
            raise fail(f"frame {e.frame} comes after frame {events[-1].frame}")
        if events and events[-1].final:
            raise fail("an event after the final one")
        events.append(e)
    if not events:
        raise EventsError(f"{path}: no event (the stream made no update)")
    return events
