"""Online localisation: the API against the offline pipeline, the command, killed and garbage streams."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vista_core.data.sequence import load_sequence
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
