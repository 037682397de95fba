"""The embedded front end: classical segmenter, flow propagator, tracker, tracking quality."""

import json
import cv2
import numpy as np
import pytest

from vista_core.cli import main
from vista_core.data.sequence import load_sequence
from vista_core.params import TrackingParams, VistaParams
from vista_core.frontend.classical import grid_prompts, segment
from vista_core.frontend.quality import track_quality
from vista_core.frontend.tracker import Tracker


def _recall(seq, frames, prm):
    hits, floor = [], []
    for f in frames:
        s = segment(seq.image(f), prm)
        gt = seq.mask(f)
        n = s.count + 1
        ids, cnt = np.unique(gt, return_counts=True)
        joint = np.bincount(gt.astype(np.int64).ravel() * n + s.labels.ravel(), minlength=(int(ids.max()) + 1) * n)
        for i, c in zip(ids.astype(int), cnt):
            if i == 0 or c < 400:
                continue
            row = joint[i * n:(i + 1) * n].copy()
            row[0] = 0
            j = int(row.argmax())
            iou = row[j] / (c + s.areas[j] - row[j]) if j > 0 else 0.0
            hits.append(iou >= 0.5)
        floor.append(np.mean(s.labels[gt == 0] > 0))
    return float(np.mean(hits)), float(np.mean(floor)), len(hits)


def test_classical_segmenter_finds_objects_not_floor_texture(small_sequence):
    seq = load_sequence(small_sequence)
    recall, floor, n = _recall(seq, range(len(seq)), TrackingParams())
    assert n > 100
    assert recall >= 0.8
    assert floor < 0.02


def test_grid_prompts_cover_the_image():
    p = grid_prompts(640, 480, 32)
    assert p.shape == (1024, 2) and p[:, 0].min() >= 0 and p[:, 0].max() < 640 and p[:, 1].max() < 480


def test_segmenter_on_a_synthetic_image():
    img = np.full((120, 160, 3), 128, np.uint8)
    img += np.random.default_rng(0).integers(0, 6, img.shape, dtype=np.uint8)
    cv2.rectangle(img, (20, 20), (50, 45), (220, 30, 30), -1)
    cv2.circle(img, (110, 70), 18, (30, 30, 220), -1)
    s = segment(img, TrackingParams(grid_points=16, min_mask_area=50))
    assert s.count == 2
    assert set(np.unique(s.labels[20:46, 20:51])) == {1} or set(np.unique(s.labels[22:44, 22:49])) == {s.labels[30, 30]}
    assert s.labels[70, 110] > 0 and s.labels[70, 110] != s.labels[30, 30]
    assert np.all(s.scores[1:] >= 0.5)


@pytest.fixture(scope="module")
def tracked(make_sequence):
    seq = load_sequence(make_sequence(scene="highbay-1", camera="nadir", frames=300))
    return seq


@pytest.mark.parametrize("prompt, min_purity", [("mask", 0.95), ("box", 0.8), ("point", 0.8)])
def test_tracker_keeps_tracks_pure(tracked, prompt, min_purity):
    seq = tracked
    prm = TrackingParams(prompt=prompt)
    frames = range(60)
    labels = [lab.copy() for _, lab in Tracker(VistaParams(tracking=prm)).run(seq.image(i) for i in frames)]
    q = track_quality(zip(labels, (seq.mask(i) for i in frames)))
    assert q["tracks"] > 100
    assert q["purity"] >= min_purity
    # tracks carry across frames: most last well beyond n_min
    ids, counts = np.unique(np.concatenate([np.unique(l[l > 0]) for l in labels]), return_counts=True)
    assert np.median(counts) >= 5


def test_new_masks_only_on_unsegmented_area(tracked):
    seq = tracked
    prm = TrackingParams(group_size=1000)
    out = [lab.copy() for _, lab in Tracker(VistaParams(tracking=prm)).run(seq.image(i) for i in range(5))]
    first = set(np.unique(out[0])) - {0}
    for lab in out[1:]:
        # existing tracks keep their ids; new ids are larger than every earlier one
        new = set(np.unique(lab)) - {0} - first
        assert all(n > max(first) for n in new)


def test_track_quality_on_synthetic_labels():
    gt = np.zeros((10, 10), np.uint16)
    gt[2:5, 2:5] = 7
    gt[6:9, 6:9] = 8
    lab_good = np.where(gt == 7, 1, np.where(gt == 8, 2, 0)).astype(np.int32)
    lab_swap = np.where(gt == 7, 2, np.where(gt == 8, 1, 0)).astype(np.int32)
    q = track_quality([(lab_good, gt)] * 12, min_frames_seen=10, min_area=1)
    assert q["purity"] == 1.0 and q["id_switches"] == 0 and q["coverage"] == 1.0 and q["fragmentation"] == 1.0
    q = track_quality([(lab_good, gt)] * 6 + [(lab_swap, gt)] * 6, min_frames_seen=10, min_area=1)
    assert q["purity"] == 0.5 and q["id_switches"] == 2


def test_cli_map_with_the_classical_tracker_and_track_quality(make_sequence, tmp_path, capsys):
    seq = make_sequence(scene="highbay-1", camera="nadir", frames=60, drift=0.0)
    assert main(["map", str(seq), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert len(list((tmp_path / "r" / "masks").iterdir())) == 60
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert (info["tracker"], info["segmenter"], info["propagator"]) == ("auto", "classical", "flow")
    assert main(["track-quality", str(tmp_path / "r"), "--json", str(tmp_path / "q.json")]) == 0
    out = capsys.readouterr().out
    assert "purity" in out and (tmp_path / "q.json").exists()


def test_sparse_stills_are_bridged_by_the_pose_warp(make_sequence):
    """Frames ~250 px apart: flow alone ends nearly every track after one frame; the pose warp carries them."""
    seq = load_sequence(make_sequence(scene="highbay-1", camera="nadir", frames=24))
    frames = range(10)

    def run(stills: str):
        tracker = Tracker(VistaParams(tracking=TrackingParams(stills=stills)))
        labels = [lab.copy() for _, lab in tracker.run((seq.image(i) for i in frames), seq.poses, seq.camera.K)]
        ids, counts = np.unique(np.concatenate([np.unique(lab[lab > 0]) for lab in labels]), return_counts=True)
        q = track_quality(zip(labels, (seq.mask(i) for i in frames)))
        return int((counts >= 3).sum()), q["purity"], tracker.timing["pose_warped_frames"]

    flow_only, _, warped_none = run("never")
    bridged, purity, warped = run("auto")
    assert warped_none == 0 and warped == len(frames) - 1
    assert bridged >= 30 and bridged >= 5 * max(flow_only, 1)
    assert purity >= 0.9
