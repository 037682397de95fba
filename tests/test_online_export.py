"""The export of an online run (``vista view LOC --export DIR``): a recording of the stream, one step per event."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _vista(*args: str):
    return subprocess.run([sys.executable, "-m", "vista_core.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)


def decode(recording: bytes) -> dict:
    """A .viser file's messages and the lengths of its binary buffers (viser's layout: sizes, zstd, msgpack)."""
    import msgspec
    import zstandard
    inner = zstandard.ZstdDecompressor().decompress(recording[8:], max_output_size=int.from_bytes(recording[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8:8 + n])


def _points(rec: dict, props: dict) -> int:
    p = props["points"]
    return rec["binaryBufferLengths"][p["__binary_index"]] // (3 * np.dtype(p["dtype"]).itemsize)


@pytest.fixture(scope="session")
def exported_online(online_loc, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("online-export-out") / "story"
    return out, _vista("view", str(online_loc), "--export", str(out))


def test_the_export_plays_one_step_per_event_map_b_growing_and_the_status_changing(online_loc, exported_online):
    from vista_core.localization.replay import read_events
    from vista_viewer.export import RECORDING, client_build
    out, r = exported_online
    assert r.returncode == 0, r.stderr
    assert "exported the online run" in r.stdout and "serve it: python3 -m http.server" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(["README.txt", RECORDING] + [
        p.name for p in client_build().iterdir()])
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "VISTA online" in page and "first localisation: frame" in page and "__VISER_EMBED_DATA__" in page
    events = read_events(online_loc / "events.jsonl")
    assert len(events) >= 3 and events[-1].final
    rec = decode((out / RECORDING).read_bytes())
    messages = rec["messages"]
    assert not {m["type"] for _, m in messages if m["type"].startswith("Gui")}
    # one step per event: the status label changes once per event, at increasing times, after the opening
    steps = [(t, m["updates"]["text"]) for t, m in messages
             if m.get("name") == "/live/hud/status" and m["type"] == "SceneNodeUpdateMessage"]
    assert len(steps) == len(events)
    times = [t for t, _ in steps]
    assert times[0] > 0 and all(b > a for a, b in zip(times, times[1:])) and rec["durationSeconds"] > times[-1]
    for (t, text), e in zip(steps, events):
        assert text.startswith(e.status) and f"frame {e.frame} " in text and f"map B: {e.landmarks_b} landmarks" in text
    assert len({text.split()[0] for _, text in steps}) >= 2  # the status changes
    first = next(e for e in events if e.status == "localized")
    assert f"first localisation: frame {first.frame} " in steps[-1][1] and "not yet" in steps[0][1]
    # map B grows: each step adds the new landmarks as a part of B; all of them by the end
    drawn, total = [], 0
    for t in times:
        total += sum(_points(rec, m["props"]) for s, m in messages
                     if s == t and m["type"] == "PointCloudMessage" and m["name"].startswith("/live/map_b/part"))
        drawn.append(total)
    assert drawn == sorted(drawn) and drawn[0] > 0 and drawn[-1] > drawn[0]
    assert drawn[-1] == events[-1].landmarks_b
    assert drawn == [e.landmarks_b for e in events]  # here the stream's map held exactly the final map's tracks
    # B beside A until localised, then moved by T_AB
    placed = {t: m["position"] for t, m in messages if m.get("name") == "/live/map_b" and m["type"] == "SetPositionMessage"}
    k = events.index(first)
    assert np.allclose(placed[times[k]], np.asarray(first.T_ab)[:3, 3], atol=1e-6)
    assert not np.allclose(placed[times[0]], np.asarray(first.T_ab)[:3, 3], atol=0.5)
    timeline = [t for t, m in messages if m.get("name") == "/live/hud/timeline" and m["type"] == "SceneNodeUpdateMessage"]
    assert set(timeline) <= set(times) and len(timeline) >= 2
    frames = [t for t, m in messages if m.get("name") == "/live/hud/frame" and m["type"] == "SceneNodeUpdateMessage"]
    # the frame of each event, with its masks (the final event's frame is the last one's: nothing to send)
    assert frames == [t for i, t in enumerate(times) if i == 0 or events[i].frame != events[i - 1].frame]


def test_without_the_sequence_the_story_is_told_without_frames(online_loc):
    import dataclasses
    from tests.browser import free_port
    import viser
    from vista_viewer.online_export import load_story, overlay_html, record_story
    story = dataclasses.replace(load_story(online_loc), sequence=None, sequence_note="the sequence is gone")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        recording, duration = record_story(story, server)
    finally:
        server.stop()
    names = {m.get("name") for _, m in decode(recording)["messages"]}
    assert "/live/hud/status" in names and "/live/hud/frame" not in names and duration > 0
    assert "(no frames: the sequence is gone)" in overlay_html(story)


def test_the_solved_tracks_replay_the_stream_s_rule(online_loc):
    from vista_core.localization.online import solved_at_events
    from vista_core.localization.replay import read_events
    from vista_core.mapping.runs import load_run
    from vista_core.params import VistaParams
    run = load_run(online_loc / "run")
    events = read_events(online_loc / "events.jsonl")
    g = VistaParams().tracking.group_size
    got = solved_at_events(run.tracks(), events, g, run.labels)
    sizes = [len(ids) for ids in got]
    assert sizes == sorted(sizes) and set(got[-1]) == set(run.tracks().track_id)
    assert all(set(a) <= set(b) for a, b in zip(got, got[1:]))
    # without the label images, the detections stand in for them: never more tracks than the labels allow
    rough = solved_at_events(run.tracks(), events, g, lambda k: None)
    assert all(set(a) <= set(b) for a, b in zip(got, rough))


def _loc_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage", ["truncated", "empty", "missing", "not_an_event", "no_loc_json", "moved_reference"])
def test_a_broken_loc_folder_is_refused_in_one_line_naming_the_file(online_loc, tmp_path, damage, capsys):
    loc = _loc_copy(online_loc, tmp_path / "loc")
    events = loc / "events.jsonl"
    text = events.read_text(encoding="utf-8")
    if damage == "truncated":  # a stream killed while writing its last line
        events.write_text(text[:len(text) - 40], encoding="utf-8")
        expected = f"{events}:{text.count(chr(10))}: the last line is cut short"
    elif damage == "empty":
        events.write_text("", encoding="utf-8")
        expected = f"{events}: no event"
    elif damage == "missing":
        events.unlink()
        expected = f"{events}: file is missing"
    elif damage == "not_an_event":
        lines = text.splitlines()
        bad = json.loads(lines[1])
        bad["frame"] = -3
        lines[1] = json.dumps(bad)
        events.write_text("\n".join(lines) + "\n", encoding="utf-8")
        expected = f"{events}:2: frame must be a whole number from 0"
    elif damage == "no_loc_json":
        (loc / "loc.json").unlink()
        expected = f"{loc / 'loc.json'}: file is missing (the stream did not finish"
    else:
        info = json.loads((loc / "loc.json").read_text(encoding="utf-8"))
        info["run_a"] = str(tmp_path / "gone")
        (loc / "loc.json").write_text(json.dumps(info), encoding="utf-8")
        expected = f"{loc / 'loc.json'}: run_a: {tmp_path / 'gone'}"
    out = tmp_path / "out"
    from vista_core.cli import main
    assert main(["view", str(loc), "--export", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and expected in err, err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_an_online_run_without_export_and_an_existing_target_are_refused(online_loc, exported_online, capsys):
    from vista_core.cli import main
    assert main(["view", str(online_loc)]) == 2
    err = capsys.readouterr().err
    assert "add --export DIR" in err and len(err.strip().splitlines()) == 1
    out, _ = exported_online
    assert main(["view", str(online_loc), "--export", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_read_events_refuses_hostile_lines(tmp_path):
    from vista_core.localization.replay import EventsError, read_events
    good = {"frame": 3, "timestamp": 0.3, "wall_time": 1.0, "status": "not_localized", "T_ab": None,
            "confidence": 0.0, "support": 0.0, "supporting_pairs": [], "landmarks_b": 0, "submaps_b": 0,
            "pairs_searched": 0, "pairs_run": 0, "pairs_cached": 0, "latency_s": 0.1, "final": False}
    cases = {
        "not json": ("{frame", ":1: not valid JSON"),
        "NaN": (json.dumps({**good, "timestamp": float("nan")}), ":1: timestamp must be a finite number"),
        "huge": (json.dumps(good).replace('"frame": 3', '"frame": ' + "9" * 400), ":1: frame must be"),
        "deep": ("[" * 5000 + "]" * 5000, ":1: JSON nested"),
        "status": (json.dumps({**good, "status": "lost"}), ":1: status lost is none of"),
        "T ragged": (json.dumps({**good, "T_ab": [[1, 0], [0, 1]]}), "T_ab must be a 4 x 4"),
        "pairs": (json.dumps({**good, "supporting_pairs": [[1, "x"]]}), "supporting_pairs must be"),
        "back": (json.dumps(good) + "\n" + json.dumps({**good, "frame": 1}), ":2: frame 1 comes after frame 3"),
        "after final": (json.dumps({**good, "final": True}) + "\n" + json.dumps(good), ":2: an event after the final"),
        "missing key": (json.dumps({k: v for k, v in good.items() if k != "support"}), ":1: the event has no 'support'"),
        "flag": (json.dumps({**good, "awaiting_confirmation": "yes"}), ":1: awaiting_confirmation must be true or false"),
        "awaiting but localized": (json.dumps({**good, "status": "localized", "awaiting_confirmation": True}),
                                   ":1: an event awaiting confirmation is not_localized"),
    }
    for name, (text, expected) in cases.items():
        path = tmp_path / f"{name}.jsonl"
        path.write_text(text + "\n", encoding="utf-8")
        with pytest.raises(EventsError) as err:
            read_events(path)
        assert str(err.value).startswith(str(path)) and expected in str(err.value), (name, str(err.value))
    (tmp_path / "ok.jsonl").write_text(json.dumps({**good, "T_ab": np.eye(4).tolist()}) + "\n", encoding="utf-8")
    ok = read_events(tmp_path / "ok.jsonl")[0]
    assert ok.frame == 3 and ok.T_ab is None  # a transform that is no answer places nothing
    assert not ok.awaiting_confirmation       # older files have no such key
    (tmp_path / "wait.jsonl").write_text(json.dumps({**good, "awaiting_confirmation": True}) + "\n", encoding="utf-8")
    assert read_events(tmp_path / "wait.jsonl")[0].awaiting_confirmation
    import os
    fifo = tmp_path / "fifo.jsonl"
    os.mkfifo(fifo)
    with pytest.raises(EventsError, match="FIFO"):
        read_events(fifo)


def test_view_online_export_streams_then_exports_and_leaves_no_stream_behind(viewer_runs, tmp_path, capsys):
    from tests.test_online import ONLINE_PARAMS, _short_stream
    from vista_core.mapping.runs import load_run
    stream = _short_stream(load_run(viewer_runs["oblique"]).sequence_path, tmp_path / "stream", 10)
    (tmp_path / "p.yaml").write_text(ONLINE_PARAMS)
    site = tmp_path / "site" / "story"
    r = _vista("view", str(viewer_runs["nadir"]), "--online", str(stream), "--export", str(site),
               "--params", str(tmp_path / "p.yaml"), "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "[view] frame 4 " in r.stdout and "exported the online run" in r.stdout
    rec = decode((site / "scene.viser").read_bytes())
    steps = [m for _, m in rec["messages"] if m.get("name") == "/live/hud/status" and m["type"] == "SceneNodeUpdateMessage"]
    assert len(steps) == 3 and "final" in steps[-1]["updates"]["text"]  # frames 4, 9 (g = 10) and the final update
    assert sorted(p.name for p in site.parent.iterdir()) == ["story"]  # the stream's LOC folder is gone
    from vista_core.cli import main
    assert main(["view", str(viewer_runs["nadir"]), "--online", str(stream), "--match", str(viewer_runs["match"]),
                 "--export", str(tmp_path / "x")]) == 2
    assert "no RUN_B or --match" in capsys.readouterr().err and not (tmp_path / "x").exists()
