"""Online localisation: the API against the offline pipeline, the command, killed and garbage streams."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vista_core.localization.answer import localize
from vista_core.localization.online import FrameError, OnlineLocalizer, check_frame
from vista_core.mapping.runs import load_run
from vista_core.matching.match_files import load_match
from vista_core.matching.rematch import Rematcher


@pytest.fixture(scope="session")
def online_pair(viewer_runs):
    """Reference run A (nadir), the oblique sequence B streamed, its offline run, their offline match."""
    ra, rb = load_run(viewer_runs["nadir"]), load_run(viewer_runs["oblique"])
    return ra, rb, rb.sequence(), load_match(viewer_runs["match"]), viewer_runs["params"]


@pytest.fixture(scope="session")
def online_result(online_pair):
    ra, _, seq, _, params = online_pair
    params = params.replace(online={"update_every": 30})
    ol = OnlineLocalizer(ra, params, seq.camera, seq.root, workers=2)
    pushed = [ol.push(seq.image(k), seq.poses[k], seq.timestamps[k]) for k in range(len(seq))]
    return ol.finish(), pushed


def test_the_final_online_answer_is_the_offline_one(online_pair, online_result):
    ra, rb, seq, match, params = online_pair
    res, pushed = online_result
    # the same map as `vista map` wrote, bit for bit
    assert len(res.map) == len(rb.map)
    for name in ("mu", "cov", "track", "first_frame", "last_frame", "n_obs"):
        assert np.array_equal(getattr(res.map, name), getattr(rb.map, name)), name
    assert np.array_equal(res.map.sizes, rb.map.sizes, equal_nan=True)
    # the same search and answer as `vista match` + `vista localize`
    for name in ("sub_a", "sub_b", "size", "T_ab", "assoc_a", "assoc_b"):
        assert np.array_equal(getattr(res.search.pairs, name), getattr(match.pairs, name)), name
    offline = localize(match, ra.map.mu, rb.map.mu, ra.map.cov, rb.map.cov, params)
    assert res.localization.status == offline.status == "localized"
    assert np.array_equal(res.localization.T_ab, offline.T_ab)
    assert np.array_equal(res.localization.supporting_pairs, offline.supporting_pairs)
    # events: at frames 29 and 59 (update_every 30), 49 (the end of the first group of g = 50) and the final one
    frames = [e.frame for events in pushed for e in events]
    assert frames == [29, 49, 59]
    assert res.events[-1].final and res.events[-1].status == "localized"
    json.dumps([e.to_json() for e in res.events])
    assert all(e.pairs_cached + e.pairs_run <= e.submaps_b * len(res.search.submaps_a) for e in res.events)
    assert res.events[-1].pairs_searched == sum(e.pairs_run for e in res.events)
    assert res.events[-1].landmarks_b == len(rb.map) and res.events[0].landmarks_b < len(rb.map)


def test_a_bad_frame_is_refused_naming_it_and_changes_nothing(online_pair):
    ra, _, seq, _, params = online_pair
    ol = OnlineLocalizer(ra, params, seq.camera, seq.root)
    ol.push(seq.image(0), seq.poses[0], seq.timestamps[0])
    small = seq.image(1)[:100]
    with pytest.raises(FrameError, match=r"^frame 1: the image is 640x100, the camera 640x480"):
        ol.push(small, seq.poses[1], seq.timestamps[1])
    with pytest.raises(FrameError, match=r"^x.jpg: timestamp -1 s goes back in time"):
        ol.push(seq.image(1), seq.poses[1], -1.0, name="x.jpg")
    bent = seq.poses[1].copy()
    bent[0, 0] = 2.0
    for pose in (bent, np.full((4, 4), np.nan), np.eye(3)):
        with pytest.raises(FrameError, match="pose"):
            ol.push(seq.image(1), pose, seq.timestamps[1])
    with pytest.raises(FrameError, match="RGB uint8"):
        ol.push(seq.image(1).astype(float), seq.poses[1], seq.timestamps[1])
    with pytest.raises(FrameError, match="timestamp must be a finite number"):
        ol.push(seq.image(1), seq.poses[1], float("nan"))
    assert ol.frames == 1 and ol.tracker.frames_seen == 1  # nothing of the refused frames reached the tracker
    ol.push(seq.image(1), seq.poses[1], seq.timestamps[1])
    assert ol.frames == 2


def test_check_frame_takes_a_good_frame(online_pair):
    _, _, seq, _, _ = online_pair
    img, T, t = check_frame(seq.image(0), seq.poses[0], seq.timestamps[0], seq.camera, None, "f")
    assert img.shape == (480, 640, 3) and T.shape == (4, 4) and t == seq.timestamps[0]


def test_a_grown_map_b_keeps_cached_pairs_and_refuses_a_moved_landmark(online_pair):
    ra, rb, _, _, params = online_pair
    params = params.replace(submaps={"grid_origin": "frame"})
    r = Rematcher(ra.map.mu, np.zeros((0, 3)), ra.camera_tilt_deg, workers=1)
    mu, keys = rb.map.mu, rb.map.track.astype(np.int64)
    r.set_map_b(mu, rb.camera_tilt_deg, keys)
    first = r.search(params)
    assert first.info["pairs_from_cache"] == 0
    # one landmark more, at B's centroid, in front: every other landmark has a new index, and the pairs of the
    # windows whose members did not change come from the cache
    r.set_map_b(np.vstack([mu.mean(0), mu]), rb.camera_tilt_deg, np.concatenate([[0], keys]))
    again = r.search(params)
    assert len(first.pairs) // 2 < again.info["pairs_from_cache"] < len(again.pairs)
    moved = mu.copy()
    moved[5] += 1.0
    with pytest.raises(ValueError, match="moved"):
        r.set_map_b(moved, rb.camera_tilt_deg, keys)
    with pytest.raises(ValueError, match="ascending"):
        r.set_map_b(mu[::-1], rb.camera_tilt_deg, keys[::-1])


# ----------------------------------------------------------------------------- the command

ONLINE_PARAMS = "tracking:\n  group_size: 10\nonline:\n  update_every: 5\nsubmaps:\n  max_landmarks: 15\n"


def _vista(*args: str, **kw):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "vista_core.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=Path(__file__).resolve().parents[1], **kw)


def _read_events(loc: Path) -> list[dict]:
    text = (loc / "events.jsonl").read_text(encoding="utf-8")
    assert text.endswith("\n")
    return [json.loads(line) for line in text.splitlines()]


def _short_stream(src: Path, dst: Path, frames: int) -> Path:
    """The first ``frames`` frames of sequence ``src`` as a sequence of their own."""
    (dst / "images").mkdir(parents=True)
    shutil.copy(src / "camera.json", dst / "camera.json")
    lines = [s for s in (src / "poses.txt").read_text().splitlines() if s and not s.startswith("#")]
    (dst / "poses.txt").write_text("\n".join(lines[:frames]) + "\n")
    for k in range(frames):
        shutil.copy(src / "images" / f"{k:06d}.jpg", dst / "images" / f"{k:06d}.jpg")
    return dst


@pytest.mark.parametrize("garbage", ["wrong_size", "corrupt", "back_in_time"])
def test_a_garbage_frame_stops_the_stream_naming_it_and_keeps_what_came_before(online_pair, viewer_runs, tmp_path,
                                                                              garbage):
    import cv2
    _, _, seq, _, _ = online_pair
    stream = _short_stream(seq.root, tmp_path / "stream", 14)
    bad = stream / "images" / "000012.jpg"
    if garbage == "wrong_size":
        cv2.imwrite(str(bad), np.zeros((240, 320, 3), np.uint8))
    elif garbage == "corrupt":
        bad.write_bytes(b"\xff\xd8\xff\xe0 this is not a JPEG")
    else:
        lines = (stream / "poses.txt").read_text().splitlines()
        lines[12] = "0.05 " + lines[12].split(" ", 1)[1]
        (stream / "poses.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "p.yaml").write_text(ONLINE_PARAMS)
    loc = tmp_path / "loc"
    r = _vista("localize", str(viewer_runs["nadir"]), "--online", str(stream), "--out", str(loc),
               "--params", str(tmp_path / "p.yaml"), "--quiet")
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "000012.jpg" in r.stderr, r.stderr
    assert {"wrong_size": "320x240", "corrupt": "decode", "back_in_time": "goes back in time"}[garbage] in r.stderr
    events = _read_events(loc)
    assert events and all(e["frame"] < 12 for e in events) and events[-1]["frame"] == 9
    run = load_run(loc / "run")  # the run up to the last finished group (frames 0-9)
    assert run.info["online"] == {"frames_done": 10, "complete": False}
    assert len(run.map) == events[-1]["landmarks_b"] and run.tracks().frame.max() <= 9
    assert run.labels(11) is not None and not (loc / "loc.json").exists()


def test_a_killed_stream_leaves_readable_events_and_run(online_pair, viewer_runs, tmp_path):
    import signal
    import subprocess
    import sys
    import time
    _, _, seq, _, _ = online_pair
    (tmp_path / "p.yaml").write_text(ONLINE_PARAMS)
    loc = tmp_path / "loc"
    proc = subprocess.Popen([sys.executable, "-m", "vista_core.cli", "localize", str(viewer_runs["nadir"]), "--online",
                             str(seq.root), "--out", str(loc), "--params", str(tmp_path / "p.yaml"), "--speed", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (loc / "run" / "run.json").exists() and (loc / "events.jsonl").exists() \
                    and (loc / "events.jsonl").read_text().count("\n") >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the stream ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    events = _read_events(loc)
    assert len(events) >= 2 and [e["frame"] for e in events] == sorted(e["frame"] for e in events)
    run = load_run(loc / "run")
    done = run.info["online"]["frames_done"]
    assert not run.info["online"]["complete"] and done % 10 == 0 and done < len(seq)
    assert len(run.tracks()) and run.tracks().frame.max() < done and len(run.map)
    assert not (loc / "loc.json").exists()


def test_the_command_writes_loc_json_run_and_match(online_pair, viewer_runs, tmp_path):
    from vista_core.localization.answer import load_localization
    _, _, seq, _, _ = online_pair
    stream = _short_stream(seq.root, tmp_path / "stream", 20)
    (tmp_path / "p.yaml").write_text(ONLINE_PARAMS)
    loc = tmp_path / "loc"
    r = _vista("localize", str(viewer_runs["nadir"]), "--online", str(stream), "--out", str(loc),
               "--params", str(tmp_path / "p.yaml"))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("[localize]") and lines[-1].startswith(f"wrote {loc / 'loc.json'}")
    events = _read_events(loc)
    assert events[-1]["final"] and load_localization(loc)["status"] == events[-1]["status"]
    said = [(e["status"], e["awaiting_confirmation"]) for e in events]
    changes = sum(1 for a, b in zip([None] + said, said) if a != b)
    assert len(lines) - 2 == changes + (said[-2] == said[-1])  # one line per change (or confirmation), the final
    run = load_run(loc / "run")
    assert run.info["online"] == {"frames_done": 20, "complete": True} and len(run.map) == events[-1]["landmarks_b"]
    assert (loc / "match" / "pairs.npz").exists()
    again = _vista("localize", str(viewer_runs["nadir"]), "--online", str(stream), "--out", str(loc))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = _vista("localize", str(viewer_runs["nadir"]), "--online", str(stream), "--out", str(tmp_path / "x"),
                 "--speed", "fast")
    assert bad.returncode == 2 and "--speed" in bad.stderr


def test_the_online_figures_count_first_fix_false_answers_and_flips():
    from vista_core.experiments.online import online_figures, pool_online
    events = [{"frame": f, "timestamp": 10.0 + f / 10, "status": s, "T_ab": None, "latency_s": lat}
              for f, s, lat in ((9, "not_localized", 0.5), (19, "localized", 1.0), (29, "localized", 3.0),
                                (39, "ambiguous", 1.5), (49, "localized", 2.0))]
    verdicts = ["none", "wrong", "correct", "none", "correct"]
    loc = {"status": "localized", "T_ab": np.eye(4).tolist(),
           "online": {"frames": 50, "flight_s": 4.9, "real_time_factor": 0.5, "wall_s": 9.8}}
    fig = online_figures(events, verdicts, 10.0, loc, {"status": "localized", "T_ab": np.eye(4).tolist()})
    assert fig["first_fix_frame"] == 29 and fig["first_fix_s"] == pytest.approx(2.9)
    assert fig["false_localized"] == 1 and fig["flips_after_first_fix"] == 2 and fig["final_equals_offline"]
    other = online_figures(events, ["none"] * 5, 10.0, loc, {"status": "localized", "T_ab": (2 * np.eye(4)).tolist()})
    assert other["first_fix_frame"] is None and other["flips_after_first_fix"] == 0 and not other["final_equals_offline"]
    pooled = pool_online([fig, other], True)
    assert pooled["fixed"] == 1 and pooled["false_localized"] == 1 and pooled["latency_median_s"] == 1.5
    assert pooled["first_fix_share_of_flight_median"] == pytest.approx(29 / 50) and pooled["final_equals_offline"] == 1


def test_localize_takes_either_two_runs_or_one_run_and_a_stream(viewer_runs, tmp_path, capsys):
    from vista_core.cli import main
    assert main(["localize", str(viewer_runs["nadir"]), "--out", str(tmp_path / "l")]) == 2
    assert "needs RUN_A and RUN_B" in capsys.readouterr().err
    assert main(["localize", str(viewer_runs["nadir"]), str(viewer_runs["oblique"]), "--online", str(tmp_path),
                 "--out", str(tmp_path / "l")]) == 2
    assert "takes one run" in capsys.readouterr().err
    assert main(["localize", str(viewer_runs["nadir"]), "--online", str(tmp_path / "nothing"),
                 "--out", str(tmp_path / "l"), "--quiet"]) == 2
    assert "nothing: sequence folder does not exist" in capsys.readouterr().err
    assert not (tmp_path / "l").exists()


def test_first_overlap_is_when_b_fills_one_of_a_s_windows():
    from vista_core.experiments.online import first_overlap_frame
    from vista_core.matching.submaps import Submaps
    sa = Submaps(np.array([[0.0, 0.0], [10.0, 0.0]]), (np.arange(3), np.arange(3)), 2.0, np.ones(3, bool))
    T = np.eye(4)
    T[0, 3] = 10.0  # B's frame is A's moved by 10 m in x
    mu_b = np.array([[0.0, 0.0, 0], [0.5, 0, 0], [-0.5, 0, 0], [-10.0, 0, 0], [-10.2, 0, 0], [-9.8, 0.1, 0]])
    last = np.array([30, 40, 50, 5, 7, 60])
    # window at x = 10 (B's x = 0) fills at frame 50; the one at x = 0 (B's x = -10) at frame 60
    assert first_overlap_frame(sa, mu_b, last, T, 3) == 50
    assert first_overlap_frame(sa, mu_b, last, T, 4) is None
    assert first_overlap_frame(sa, mu_b[:2], last[:2], T, 3) is None


def test_an_answer_is_reported_once_consecutive_updates_agree():
    from vista_core.localization.answer import Localization
    from vista_core.localization.online import confirmed
    from vista_core.params import LocalizationParams
    prm = LocalizationParams()
    empty = np.zeros((0, 2), np.int64)

    def answer(status, yaw_deg=0.0, x=0.0):
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        T = np.array([[c, -s, 0, x], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]) if status == "localized" else None
        return Localization(status, T, 0.5, 30.0, 0.0, empty, empty, 1)

    mu_b = np.array([[10.0, 0, 0], [12.0, 2, 0]])
    loc, none = answer("localized"), answer("not_localized")
    assert confirmed([none], mu_b, 2, prm) and confirmed([loc], mu_b, 1, prm)
    assert not confirmed([loc], mu_b, 2, prm)                    # the first answer waits for the next update
    assert not confirmed([none, loc], mu_b, 2, prm)
    assert confirmed([none, loc, answer("localized", 1.0, 0.1)], mu_b, 2, prm)  # agrees: reported
    assert not confirmed([loc, answer("localized", 10.0)], mu_b, 2, prm)        # yaw 10 deg apart
    # 3 deg of yaw moves B's centroid (11 m away) by 0.58 m: beyond the 0.5 m tolerance
    assert not confirmed([loc, answer("localized", 3.0)], mu_b, 2, prm)
    assert confirmed([answer("localized", 1.0), loc, loc], mu_b, 3, prm)       # 1 deg: 0.19 m, agrees
    assert confirmed([loc, loc, loc], mu_b, 3, prm) and not confirmed([none, loc, loc], mu_b, 3, prm)


def test_the_stream_reports_only_confirmed_answers(online_pair, online_result):
    _, _, _, _, params = online_pair
    res, _ = online_result
    assert params.online.confirm_updates == 2
    for prev, e in zip([None] + res.events[:-1], res.events):
        if e.status == "localized" and not e.final:
            assert prev is not None and (prev.status == "localized" or prev.awaiting_confirmation)
        if e.awaiting_confirmation:
            assert e.status == "not_localized" and e.T_ab is None and not e.final


def test_what_needs_the_whole_sequence_is_refused_online(online_pair):
    from vista_core.params import ParameterError
    ra, _, seq, _, params = online_pair
    for field in ("image_timing", "camera_mount"):
        with pytest.raises(ParameterError, match=f"mapping.{field}: estimate .* cannot run online"):
            OnlineLocalizer(ra, params.replace(mapping={field: "estimate"}), seq.camera, seq.root)
