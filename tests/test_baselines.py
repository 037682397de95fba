"""The baselines: ORB + RANSAC keyframe matching and the SOS-Match style object search."""

import json
import re
import shutil

import numpy as np
import pytest

from vista_core.frontend import tracks as tracks_mod
from vista_core.baselines import orb_ransac as O
from vista_core.baselines import sos_match as S
from vista_core.data.sequence import Camera, DatasetError, load_sequence
from vista_core.evaluation.protocol import _area, evaluate
from vista_core.data.geometry import make_pose
from vista_core.params import EvaluationParams, ParameterError, VistaParams
from vista_core.mapping import sizes as sizes_mod
from vista_core.matching.match_files import PAIR_KEYS, load_match, save_match
from vista_core.matching.engine import size_similarity
from vista_core.matching.clipper_reference import match_submaps
from vista_core.simulation.trajectories import camera_rotation

ORB = O.OrbParams(keyframe_every=3)
CAMERA = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)


@pytest.fixture(scope="module")
def seqs(make_sequence):
    a = make_sequence(scene="highbay-1", camera="nadir", frames=30, drift=0.0)
    b = make_sequence(scene="highbay-1", camera="nadir", trajectory="lawnmower-cross", frames=30, drift=0.0)
    return a, b


@pytest.fixture(scope="module")
def orb_out(seqs, tmp_path_factory):
    out = tmp_path_factory.mktemp("orb") / "a_vs_b"
    result = O.run_orb(seqs[0], seqs[1], out, ORB, EvaluationParams(), workers=1)
    return out, result


# ----------------------------------------------------------------------------- ORB + RANSAC

def test_orb_inliers_separate_overlapping_from_disjoint_keyframes(orb_out):
    out, _ = orb_out
    with np.load(out / "pairs.npz") as z:
        score, iou, matches = z["score"], z["iou"], z["matches"]
    overlap, disjoint = iou > 0.3, iou == 0
    assert overlap.sum() >= 5 and disjoint.sum() >= 20
    assert score[overlap].min() > 3 * score[disjoint].max()
    assert np.all(score <= matches)
    kf = O.load_keyframes(out / "keyframes_a.npz")
    for k in (0, 4):  # a keyframe against itself: nearly every feature survives the ratio test and RANSAC
        xy, d = kf.features(k)
        assert O.match_pair(xy, d, xy, d, ORB)[1] >= 0.9 * len(d)


def test_orb_files_result_and_recall(orb_out, seqs):
    out, res = orb_out
    assert res == json.loads((out / "result.json").read_text())
    assert set(res["recall_at_precision"]) == {"100", "90", "80", "50"}
    assert all(0.0 <= v <= 1.0 for v in res["recall_at_precision"].values())
    kf_a, kf_b = O.load_keyframes(out / "keyframes_a.npz"), O.load_keyframes(out / "keyframes_b.npz")
    assert np.array_equal(kf_a.frames, np.arange(0, 30, 3)) and len(kf_b) == 10
    assert kf_a.descriptors.dtype == np.uint8 and kf_a.descriptors.shape[1] == 32 and kf_a.xy.dtype == np.float32
    assert np.diff(kf_a.offsets).max() <= 500
    assert res["map_bytes"] == {"a": kf_a.nbytes, "b": kf_b.nbytes} and kf_a.nbytes == 40 * len(kf_a.xy)
    assert res["n_pairs"] == 100 and res["time_per_pair_ms"]["mean"] > 0
    hyps = [c["hypotheses"] for c in res["pr_curve"]]
    assert hyps == sorted(hyps, reverse=True)
    # the same sequence against itself: every keyframe's twin is relevant and scores highest
    a = load_sequence(seqs[0])
    kf = O.extract_keyframes(a, ORB)
    pairs = O.match_keyframes(kf, kf, ORB, workers=1)
    hulls = O.keyframe_footprints(a, kf.frames, ORB)
    _, relevant, correct = O.pair_labels(hulls, hulls, pairs["ka"], pairs["kb"], ORB, EvaluationParams())
    assert relevant.sum() >= 10 and np.all(relevant[pairs["ka"] == pairs["kb"]])
    summary = O.summarize(pairs["score"], pairs["seconds"], relevant, correct)
    assert summary["recall_at_precision"]["100"] == 1.0


def test_orb_pool_gives_the_in_process_scores(orb_out, monkeypatch):
    out, _ = orb_out
    kf_a, kf_b = O.load_keyframes(out / "keyframes_a.npz"), O.load_keyframes(out / "keyframes_b.npz")
    with np.load(out / "pairs.npz") as z:
        score = z["score"]
    monkeypatch.setattr(O, "_POOL_MIN_PAIRS", 0)
    pooled = O.match_keyframes(kf_a, kf_b, ORB, workers=2)
    assert np.array_equal(pooled["score"], score)


def test_footprints_follow_pinhole_geometry(seqs):
    z = 3.5
    nadir = make_pose(camera_rotation(np.array([0.3]), 0.0)[0], [1.0, -2.0, z])
    hull = O.footprints(nadir[None], CAMERA, 30.0)[0]
    assert _area(hull) == pytest.approx((640 * z / 500) * (480 * z / 500), rel=1e-5)
    assert np.allclose(hull.mean(0), [1.0, -2.0], atol=0.5)
    # tilted past the horizon: the upper rays end at the range limit
    steep = make_pose(camera_rotation(np.array([0.0]), np.radians(80))[0], [0.0, 0.0, 3.0])
    hull = O.footprints(steep[None], CAMERA, 30.0)[0]
    assert np.linalg.norm(hull, axis=1).max() <= 30.0 + 1e-6 and hull[:, 0].max() > 25
    # each keyframe of a simulated nadir flight, at its own altitude
    seq = load_sequence(seqs[0])
    frames = np.arange(0, 30, 3)
    areas = np.array([_area(h) for h in O.keyframe_footprints(seq, frames, ORB)])
    alt = seq.groundtruth_poses[frames, 2, 3]
    assert np.allclose(areas, (640 * alt / 500) * (480 * alt / 500), rtol=1e-3)


def test_orb_bad_input_names_the_path(seqs, tmp_path):
    missing = tmp_path / "no-such-sequence"
    with pytest.raises(DatasetError, match=re.escape(str(missing))):
        O.run_orb(missing, seqs[1], tmp_path / "out", ORB, EvaluationParams(), workers=1)
    assert not (tmp_path / "out").exists()
    bare = tmp_path / "bare"
    shutil.copytree(seqs[0], bare)
    (bare / "groundtruth_poses.txt").unlink()
    with pytest.raises(O.OrbError, match="groundtruth_poses.txt"):
        O.run_orb(bare, seqs[1], tmp_path / "out", ORB, EvaluationParams(), workers=1)
    broken = tmp_path / "kf.npz"
    broken.write_bytes(b"not a zip")
    with pytest.raises(O.OrbError, match=re.escape(str(broken))):
        O.load_keyframes(broken)
    with pytest.raises(ParameterError, match="orb.ratio"):
        O.OrbParams(ratio=1.5)
    with pytest.raises(ParameterError, match="orb.nfeatures"):
        O.OrbParams.from_dict({"nfeatures": 100})


# ----------------------------------------------------------------------------- SOS-Match

@pytest.fixture(scope="module")
def gt_run(seqs, tmp_path_factory):
    from vista_core.mapping.runs import load_run, run_map
    out = tmp_path_factory.mktemp("sos") / "run"
    run_map(seqs[0], out, VistaParams(), tracker="groundtruth", workers=1, progress=False)
    return load_run(out)


def test_object_size_of_a_synthetic_track():
    # a camera 2 m above a landmark at the origin, looking down: a 0.3 m square covers (0.3 f / 2)² px
    pose = make_pose(camera_rotation(np.array([0.0]), 0.0)[0], [0.0, 0.0, 2.0])
    poses = np.repeat(pose[None], 3, 0)
    area = np.array([(0.3 * 500 / 2) ** 2, (0.3 * 500 / 2) ** 2, 1.0])  # one outlier detection
    tr = tracks_mod.from_detections(np.full(3, 7), np.arange(3), np.zeros((3, 2)), area)
    size = sizes_mod.object_sizes(np.zeros((1, 3)), np.array([7]), tr, poses, CAMERA)
    assert size[0] == pytest.approx(0.3, rel=1e-3)
    with pytest.raises(ValueError, match="track 8"):
        sizes_mod.object_sizes(np.zeros((1, 3)), np.array([8]), tr, poses, CAMERA)
    rng = np.random.default_rng(0)
    v, g = rng.normal(size=200), rng.integers(0, 7, 200)
    assert np.allclose(sizes_mod.group_median(v, g, 8)[:7], [np.median(v[g == k]) for k in range(7)])
    assert np.isnan(sizes_mod.group_median(v, g, 8)[7])


def test_object_sizes_match_the_ground_truth(gt_run):
    size = sizes_mod.run_object_sizes(gt_run)
    seq = gt_run.sequence()
    objects = {o.id: o for o in seq.groundtruth.objects}
    true = np.array([np.sqrt(objects[int(t)].size[0] * objects[int(t)].size[1]) for t in gt_run.map.track])
    assert np.all(np.isfinite(size)) and len(size) > 500
    ratio = size / true  # ground-truth sizes are axis-aligned extents, larger than a rotated object's area
    assert 0.6 < np.median(ratio) < 1.2
    assert np.mean((ratio > 0.5) & (ratio < 1.5)) > 0.8
    assert np.corrcoef(np.log(size), np.log(true))[0, 1] > 0.8


def test_size_filter_and_weights():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 3, (12, 3)) * [1, 1, 0.2]
    sizes = rng.uniform(0.1, 0.3, 12)
    prm = VistaParams()
    # without the size term (SOS with threshold 0 and no weighting) the plain pair matching is reproduced
    off = S.SosParams(size_threshold=0.0, weighting="none").search_params(prm)
    plain = match_submaps(pts, pts, off, sizes, sizes)
    ref = match_submaps(pts, pts, prm)
    assert np.array_equal(plain.assoc, ref.assoc) and plain.score == ref.score
    # object 0 looks three times larger in B: its (correct) association is dropped, the others stay
    other = sizes.copy()
    other[0] *= 3
    r = match_submaps(pts, pts, S.SosParams().search_params(prm), sizes, other)
    assert 0 not in r.assoc[:, 1] and len(r.assoc) >= 9
    assert np.all(r.assoc[:, 0] == r.assoc[:, 1]) and np.allclose(r.T_ab, np.eye(4), atol=1e-9)
    # sizes are ignored unless the size term is on
    assert np.array_equal(match_submaps(pts, pts, prm, sizes, other).assoc, ref.assoc)
    assert np.allclose(size_similarity([0.2, np.nan], [0.1, 0.3]), [0.5, 1.0])
    with pytest.raises(ParameterError, match="sos.weighting"):
        S.SosParams(weighting="cubic")


def test_sos_search_on_itself_saves_and_evaluates(gt_run, tmp_path):
    prm = VistaParams().replace(submaps={"max_landmarks": 20})
    ii, jj = np.meshgrid(np.arange(12), np.arange(12), indexing="ij")
    res = S.sos_search(gt_run, gt_run, prm, S.SosParams(), workers=2, pairs=np.stack([ii.ravel(), jj.ravel()], 1))
    p = res.pairs
    assert set(p.arrays()) == set(PAIR_KEYS) and len(p) == 144
    diag = p.sub_a == p.sub_b
    assert np.all(p.size[diag] >= 10) and not p.pruned[diag].any()
    assert np.abs(p.T_ab[diag] - np.eye(4)).max() < 1e-6
    assert np.median(p.size[~diag]) < np.median(p.size[diag]) / 2
    # the associations are landmark indices: on the diagonal each landmark with itself
    for k in np.flatnonzero(diag):
        la, lb = p.associations(k)
        assert np.array_equal(la, lb)
    save_match(res, tmp_path / "match", {"run_a": str(gt_run.root), "run_b": str(gt_run.root)})
    ev = evaluate(load_match(tmp_path / "match"), gt_run, gt_run, prm.evaluation)
    assert ev["n_pairs"] == 144 and ev["n_relevant"] >= 12
    assert all(0.0 <= v <= 1.0 for v in ev["recall_at_precision"].values())
    assert ev["recall_at_precision"]["100"] >= 0.5


def test_depth_overlaps_of_a_wall_seen_shifted_turned_and_hidden(tmp_path):
    import cv2
    from vista_core.data.sequence import format_tum, write_camera
    # a wall 2 m in front of frame 0; frame 1 moved by half the wall's visible width, frame 2 turned
    # away (its own wall 2 m behind frame 0), frame 3 at frame 0's pose with something 1 m in front
    shift = 0.5 * 640 * 2.0 / 500.0
    turned = np.diag([-1.0, 1.0, -1.0])
    poses = np.stack([make_pose(np.eye(3), [0.0, 0, 0]), make_pose(np.eye(3), [shift, 0, 0]),
                      make_pose(turned, [0.0, 0, 0]), make_pose(np.eye(3), [0.0, 0, 0])])
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    write_camera(tmp_path / "camera.json", CAMERA)
    for k, metres in enumerate((2.0, 2.0, 2.0, 1.0)):
        assert cv2.imwrite(str(tmp_path / "images" / f"{k:06d}.png"), np.zeros((480, 640, 3), np.uint8))
        assert cv2.imwrite(str(tmp_path / "depth" / f"{k:06d}.png"), np.full((480, 640), 1000 * metres, np.uint16))
    for name in ("poses.txt", "groundtruth_poses.txt"):
        (tmp_path / name).write_text(format_tum(np.arange(4.0), poses))
    seq = load_sequence(tmp_path)
    iou = O.depth_overlaps(seq, np.array([0]), seq, np.arange(4), np.zeros(4, np.int64), np.arange(4))
    assert iou[0] == pytest.approx(1.0) and iou[1] == pytest.approx(1 / 3, abs=0.02)
    assert iou[2] == 0.0 and iou[3] == 0.0
