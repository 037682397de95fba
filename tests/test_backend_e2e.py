"""End to end on simulated highbay-1: map with the groundtruth tracker, search, evaluate; and bad input."""

import json
import shutil

import numpy as np
import pytest

from vista_core.mapping import landmark_map as LM
from vista_core.matching import submaps as SM
from vista_core.cli import main
from vista_core.evaluation.protocol import evaluate, world_points
from vista_core.mapping.runs import RunError, load_run
from vista_core.params import VistaParams
from vista_core.matching.match_files import load_match, save_match
from vista_core.matching.search import search


@pytest.fixture(scope="module")
def runs(make_sequence, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    a = make_sequence(scene="highbay-1", camera="nadir", frames=300, drift=0.0)
    b = make_sequence(scene="highbay-1", camera="nadir", trajectory="lawnmower-cross", frames=300, drift=0.0)
    for name, seq in (("a", a), ("b", b)):
        assert main(["map", str(seq), "--out", str(root / name), "--quiet", "--tracker", "groundtruth"]) == 0
    return root


def test_map_is_accurate_compact_and_exported(runs):
    run = load_run(runs / "a")
    info = json.loads((runs / "a" / "run.json").read_text())
    assert info["landmarks"] > 1200 and info["map_bytes_per_landmark"] <= 64 and info["status"] == "ok"
    assert sum(v for k, v in info["discarded"].items() if k != "ok") == info["tracks"] - info["landmarks"]
    for f in ("tracks.npz", "map.ply", "map_ellipsoids.glb"):
        assert (runs / "a" / f).stat().st_size > 0
    seq = run.sequence()
    from vista_core.evaluation.protocol import map_accuracy
    acc = map_accuracy(world_points(run.map.mu, seq.groundtruth.T_world_odom), seq.groundtruth.centers())
    assert acc["rmse_xy_m"] < 0.1
    assert acc["objects_within_0.2m_xy"] >= 0.9
    # covariances are honest: most true errors lie within 3 sigma
    t = run.tracks()
    by_id = {o.id: o for o in seq.groundtruth.objects}
    src = {int(tid): int(s) for tid, s in zip(t.track_id, t.source_id)}
    pw = world_points(run.map.mu, seq.groundtruth.T_world_odom)
    flat = [k for k in range(len(run.map)) if by_id[src[int(run.map.track[k])]].size[2] < 0.01]
    err = np.array([pw[k] - by_id[src[int(run.map.track[k])]].center for k in flat])
    r = seq.groundtruth.T_world_odom[:3, :3]
    cov_w = r @ run.map.cov[flat] @ r.T
    m2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov_w), err)
    assert np.mean(m2 < 14.16) > 0.8  # chi-square(3) 99.7 %


def test_nadir_nadir_search_finds_the_overlaps(runs, tmp_path):
    a, b = load_run(runs / "a"), load_run(runs / "b")
    prm = VistaParams().replace(submaps={"max_landmarks": 30})  # smaller submaps keep the test short
    sa = SM.build(a.map.mu, prm.submaps, a.camera_tilt_deg)
    sb = SM.build(b.map.mu, prm.submaps, b.camera_tilt_deg)
    # a central 5 m x 5 m of both maps; the full all-to-all is measured by benchmarks/backend.py
    twa, twb = a.sequence().groundtruth.T_world_odom, b.sequence().groundtruth.T_world_odom
    ca = (np.column_stack([sa.centers, np.zeros(len(sa))]) @ twa[:3, :3].T + twa[:3, 3])[:, :2]
    cb = (np.column_stack([sb.centers, np.zeros(len(sb))]) @ twb[:3, :3].T + twb[:3, 3])[:, :2]
    ia = np.flatnonzero(np.all(np.abs(ca) < 2.5, axis=1))
    ib = np.flatnonzero(np.all(np.abs(cb) < 2.5, axis=1))
    pairs = np.stack(np.meshgrid(ia, ib, indexing="ij"), -1).reshape(-1, 2)
    res = search(a.map.mu, b.map.mu, sa, sb, prm, pairs=pairs)
    save_match(res, tmp_path / "m", {"run_a": str(runs / "a"), "run_b": str(runs / "b")})
    out = evaluate(load_match(tmp_path / "m"), a, b, prm.evaluation)
    assert out["n_relevant"] >= 3
    assert out["recall_at_precision"]["90"] >= 0.9
    assert out["time_per_pair_ms"]["mean"] > 0


def test_cli_match_and_evaluate_and_their_refusals(runs, tmp_path, capsys):
    # a small map pair through the CLI: crop both maps to keep the all-to-all short
    for name in ("a", "b"):
        src = runs / name
        dst = tmp_path / name
        shutil.copytree(src, dst)
        run = load_run(dst)
        keep = np.all(np.abs(run.map.mu[:, :2] - np.median(run.map.mu[:, :2], 0)) < 1.2, axis=1)
        LM.save(run.map.subset(keep), dst / "map.vmap")
    (tmp_path / "p.yaml").write_text("submaps:\n  max_landmarks: 30\n")
    assert main(["match", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"), "--quiet",
                 "--params", str(tmp_path / "p.yaml")]) == 0
    assert main(["evaluate", str(tmp_path / "m"), "--json", str(tmp_path / "e.json"), "--plot", str(tmp_path / "pr.png")]) == 0
    res = json.loads((tmp_path / "e.json").read_text())
    for key in ("recall_at_precision", "pr_curve", "n_pairs", "n_relevant", "time_per_pair_ms", "map_bytes",
                "landmarks", "map_accuracy"):
        assert key in res
    assert set(res["recall_at_precision"]) == {"100", "90", "80"}
    assert all(0 <= c["precision"] <= 1 and 0 <= c["recall"] <= 1 for c in res["pr_curve"])
    assert (tmp_path / "pr.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    # an existing MATCH is not overwritten
    before = (tmp_path / "m" / "pairs.npz").read_bytes()
    assert main(["match", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"), "--quiet"]) == 2
    assert (tmp_path / "m" / "pairs.npz").read_bytes() == before
    # a tampered map
    data = bytearray((tmp_path / "b" / "map.vmap").read_bytes())
    data[100] ^= 0x55
    (tmp_path / "b" / "map.vmap").write_bytes(bytes(data))
    assert main(["match", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m2"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "map.vmap" in err and "checksum" in err and not (tmp_path / "m2").exists()
    # a map with fewer landmarks than a submap needs
    run = load_run(tmp_path / "a")
    LM.save(run.map.subset(np.arange(len(run.map)) < 2), tmp_path / "b" / "map.vmap")
    assert main(["match", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m3"), "--quiet"]) == 2
    assert "fewer than the 3 a submap needs" in capsys.readouterr().err
    assert not (tmp_path / "m3").exists()
    # a folder that is not a run
    assert main(["match", str(tmp_path), str(tmp_path / "a"), "--out", str(tmp_path / "m4"), "--quiet"]) == 2
    assert "run.json" in capsys.readouterr().err


def test_evaluate_refuses_runs_without_ground_truth(make_sequence, tmp_path, capsys):
    seq = tmp_path / "seq"
    shutil.copytree(make_sequence(scene="highbay-0", camera="nadir", frames=80), seq)
    assert main(["map", str(seq), "--out", str(tmp_path / "r"), "--quiet", "--tracker", "groundtruth"]) == 0
    run = load_run(tmp_path / "r")
    keep = np.all(np.abs(run.map.mu[:, :2] - np.median(run.map.mu[:, :2], 0)) < 1.0, axis=1)
    LM.save(run.map.subset(keep), tmp_path / "r" / "map.vmap")  # a small map: a short search
    (seq / "groundtruth.json").unlink()
    assert main(["match", str(tmp_path / "r"), str(tmp_path / "r"), "--out", str(tmp_path / "m"), "--quiet",
                 "--allow-self"]) == 0  # deliberately A x A: a search with matches, no ground truth
    assert main(["evaluate", str(tmp_path / "m"), "--json", str(tmp_path / "e.json")]) == 2
    err = capsys.readouterr().err
    assert "groundtruth.json" in err and "missing" in err
    assert not (tmp_path / "e.json").exists()


def test_map_refuses_sequences_where_nothing_triangulates(small_sequence, tmp_path, capsys):
    import cv2
    seq = tmp_path / "seq"
    shutil.copytree(small_sequence, seq)
    for m in (seq / "masks").iterdir():
        cv2.imwrite(str(m), np.zeros((480, 640), np.uint16))
    assert main(["map", str(seq), "--out", str(tmp_path / "r"), "--quiet", "--tracker", "groundtruth"]) == 2
    err = capsys.readouterr().err
    assert "no track could be triangulated (no tracks)" in err and "--allow-empty" in err
    assert not (tmp_path / "r").exists()
    # --allow-empty: the run is written, marked empty, with a warning; the loader takes it, a search refuses it
    assert main(["map", str(seq), "--out", str(tmp_path / "r"), "--quiet", "--tracker", "groundtruth",
                 "--allow-empty"]) == 0
    out, err = capsys.readouterr()
    assert "warning" in err and "has no landmarks" in err and "0 landmarks from 0 tracks" in out
    run = load_run(tmp_path / "r")
    assert run.info["status"] == "empty" and run.info["empty_reason"] == "no tracks" and len(run.map) == 0
    assert len(run.tracks()) == 0
    import trimesh   # the exports of an empty map are valid, empty files
    assert len(trimesh.load(tmp_path / "r" / "map_ellipsoids.glb").geometry) == 0
    assert b"element vertex 0\n" in (tmp_path / "r" / "map.ply").read_bytes()
    assert main(["match", str(tmp_path / "r"), str(tmp_path / "r"), "--out", str(tmp_path / "m"), "--quiet",
                 "--allow-self"]) == 2
    assert "fewer than the 3 a submap needs" in capsys.readouterr().err and not (tmp_path / "m").exists()
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    (tmp_path / "r" / "run.json").write_text(json.dumps({**info, "status": "done"}))
    with pytest.raises(RunError, match="status must be one of ok, empty, got 'done'"):
        load_run(tmp_path / "r")
    (seq / "masks" / sorted(p.name for p in (seq / "masks").iterdir())[0]).unlink()
    assert main(["map", str(seq), "--out", str(tmp_path / "r"), "--quiet", "--tracker", "groundtruth"]) == 2
    assert "no mask for image" in capsys.readouterr().err
