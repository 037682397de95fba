"""`vista fleet`: small highbay-1 fleets placed against the truth, the same frames on a real Dask
LocalCluster, a map of another world left unplaced, an interrupted fleet resuming, the pose graph's
rejections, refusals, and `vista view FLEET` built headless."""

from __future__ import annotations

import json
import shutil
import socket

import numpy as np
import pytest

from vista_core.localization import fleet as F
from vista_core.cli import main
from vista_core.data.geometry import make_pose, rot_z
from vista_core.mapping.runs import load_run
from vista_core.params import VistaParams

pytestmark = pytest.mark.slow

# three maps over the hall's middle (drift-free odometry, ground-truth tracks: the back end alone)
# and one of another world, which overlaps none of them
FLIGHTS = (dict(camera="nadir", trajectory="lawnmower", seed=0), dict(camera="nadir", trajectory="lawnmower-cross", seed=1),
           dict(camera="oblique", trajectory="loop", seed=2), dict(camera="nadir", trajectory="lawnmower", seed=3,
                                                                   world_seed=7))
TOLERANCE_M, TOLERANCE_DEG = 0.1, 1.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def fleet_runs(make_sequence, tmp_path_factory):
    from vista_core.mapping.runs import run_map
    root = tmp_path_factory.mktemp("fleet")
    params = VistaParams().replace(submaps={"max_landmarks": 12})
    runs = []
    for k, f in enumerate(FLIGHTS):
        seq = make_sequence(scene="highbay-1", frames=40, coverage=0.4, drift=0.0, workers=1, **f)
        run_map(seq, root / f"run{k}", params, "groundtruth", workers=1, progress=False)
        runs.append(root / f"run{k}")
    (root / "params.yaml").write_text("submaps:\n  max_landmarks: 12\n")
    return {"root": root, "runs": runs, "params": root / "params.yaml"}


def _fleet_cmd(runs, out, params, *extra) -> int:
    return main(["fleet", *map(str, runs), "--out", str(out), "--params", str(params), "--quiet", "--workers", "1",
                 *extra])


@pytest.fixture(scope="module")
def local_fleet(fleet_runs):
    out = fleet_runs["root"] / "fleet-local"
    assert _fleet_cmd(fleet_runs["runs"], out, fleet_runs["params"]) == 0
    return out


def _frames(data: dict) -> list:
    return [m["T_common_odom"] for m in data["maps"]]


def test_fleet_places_the_overlapping_maps_and_not_the_other_world(fleet_runs, local_fleet):
    data = F.load_fleet(local_fleet)
    assert [m["run"] for m in data["maps"]] == [str(r) for r in fleet_runs["runs"]]
    assert data["reference"] == 0 and data["placed"] == 3 and len(data["pairs"]) == 6
    assert np.allclose(data["maps"][0]["T_common_odom"], np.eye(4))
    runs = [load_run(r) for r in fleet_runs["runs"]]
    truth = [r.sequence().groundtruth.T_world_odom for r in runs]
    errors = F.placement_errors(data, truth, np.array([r.map.mu.mean(0) for r in runs]))
    for k in range(3):
        assert errors[k]["translation_m"] < TOLERANCE_M and errors[k]["rotation_deg"] < TOLERANCE_DEG, (k, errors[k])
    # the map of another world: no pair with it is used, and it has no frame
    assert data["maps"][3]["T_common_odom"] is None and errors[3] is None
    for p in data["pairs"]:
        assert p["used"] == (p["j"] < 3), p
        assert (p["reason"] is None) == p["used"]
        assert p["folder"] == f"pairs/{p['i']}-{p['j']}" and (local_fleet / p["folder"] / "loc.json").is_file()
        # a pair with the other world hands no transform on, in fleet.json and in its loc.json
        loc = json.loads((local_fleet / p["folder"] / "loc.json").read_text())
        assert (p["T_ab"] is None) == (p["status"] != "localized") == (loc["T_ab"] is None), p
    # the exports: every placed map's landmarks, coloured by map
    n = sum(len(r.map) for r in runs[:3])
    import trimesh
    cloud = trimesh.load(local_fleet / "landmarks.ply")
    assert len(cloud.vertices) == n == data["exports"]["landmarks"]
    assert len({tuple(c[:3]) for c in np.asarray(cloud.colors)}) == 3
    glb = trimesh.load(local_fleet / "landmarks.glb")
    assert sorted(glb.geometry) == ["map-0", "map-1", "map-2"]
    assert data["timings"]["pairs_computed"] == 6 and data["params"]["fleet"]["robust_kernel"] == "huber"


def test_fleet_on_a_local_dask_cluster_gives_the_same_frames(fleet_runs, local_fleet):
    out = fleet_runs["root"] / "fleet-dask"
    # three map pairs at once, each in its own process with its own client of the cluster
    assert _fleet_cmd(fleet_runs["runs"], out, fleet_runs["params"], "--cluster", "local:2", "--pairs-at-once", "3") == 0
    got, want = F.load_fleet(out), F.load_fleet(local_fleet)
    assert got["cluster"] == "local:2" and want["cluster"] == "local"
    assert got["timings"]["pairs_at_once"] == 3 and want["timings"]["pairs_at_once"] == 1
    assert all(json.loads((out / p["folder"] / "match" / "match.json").read_text())["cluster"] == "local:2"
               for p in got["pairs"])
    assert _frames(got) == _frames(want)  # bit for bit: the search is, and the rest is deterministic
    assert [(p["verdict"], p["T_ab"], p["support"]) for p in got["pairs"]] == \
        [(p["verdict"], p["T_ab"], p["support"]) for p in want["pairs"]]


def test_a_worker_killed_mid_fleet_costs_only_its_tasks(fleet_runs, local_fleet):
    import os
    import signal
    import threading
    from distributed import Client, LocalCluster
    from vista_core.runtime import cluster as C
    from vista_core.params import load
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, **C.LOCAL_CLUSTER_QUIET,
                           env=C.worker_environment(1))
    client = Client(cluster, set_as_default=False)
    stop, killed = threading.Event(), {}

    def kill_once() -> None:  # the first worker seen busy, once the first map pair is done
        while not stop.is_set() and not killed:
            if (out / "pairs" / "0-1" / "loc.json").exists():
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    killed.update(worker=busy[0], pid=pids[busy[0]])
                    os.kill(pids[busy[0]], signal.SIGKILL)
            stop.wait(0.05)

    try:
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)
        ex = C.DaskExecutor(client, "test-cluster")
        out = fleet_runs["root"] / "fleet-killed"
        killer = threading.Thread(target=kill_once, daemon=True)
        killer.start()
        data = F.run_fleet(fleet_runs["runs"], out, load(fleet_runs["params"]), cluster=ex, quiet=True)
        stop.set()
        killer.join(5)
        assert killed, "no worker was busy to be killed"
        assert _frames(data) == _frames(F.load_fleet(local_fleet))
        assert [p["verdict"] for p in data["pairs"]] == [p["verdict"] for p in F.load_fleet(local_fleet)["pairs"]]
        client.wait_for_workers(2, timeout=60)  # the nanny brought the worker back
        assert killed["pid"] not in client.run(os.getpid).values()
    finally:
        stop.set()
        client.close()
        cluster.close()


def test_fleet_experiment_on_a_cluster(tmp_path):
    assert main(["experiment", "fleet-quick", "--out", str(tmp_path), "--quiet", "--cluster", "local:2"]) == 0
    res = json.loads((tmp_path / "results-fleet-quick.json").read_text())
    (case,) = res["fleets"].values()
    assert res["cluster"] == "local:2" and not res["pending"] and case["placed"] == case["n_maps"] == 3
    # drifting odometry (the experiment's flights): the maps themselves are a little bent
    assert case["worst_error"]["translation_m"] < 0.2 and case["worst_error"]["rotation_deg"] < 2.0
    assert all(p["submap_pairs"] > 0 and p["time_per_submap_pair_ms"] > 0 for p in case["pairs"])
    md = (tmp_path / "results-fleet-quick.md").read_text()
    assert "| map | flight | landmarks | placed | translation error (m) | rotation error (°) |" in md
    assert (tmp_path / "fleets" / "highbay-1__2_nadir___1_oblique" / "fleet.json").is_file()


def test_pairs_at_once_only_on_a_dask_cluster():
    from vista_core.runtime.cluster import DaskExecutor, LocalExecutor, cores
    dask = DaskExecutor.__new__(DaskExecutor)  # no client needed: the rule looks at the kind only
    assert F.pairs_at_once(None, 4, 10) == F.pairs_at_once(LocalExecutor(2), 0, 10) == 1
    assert F.pairs_at_once(dask, 4, 10) == 4 and F.pairs_at_once(dask, 4, 2) == 2 and F.pairs_at_once(dask, 1, 9) == 1
    assert F.pairs_at_once(dask, 0, 100) == max(2, cores()) and F.pairs_at_once(dask, 0, 0) == 1


def test_interrupted_fleet_resumes_only_what_is_missing(fleet_runs, local_fleet):
    out = fleet_runs["root"] / "fleet-resume"
    shutil.copytree(local_fleet, out)
    (out / "fleet.json").unlink()
    shutil.rmtree(out / "pairs" / "0-2")
    stamps = {p.parent.name: p.stat().st_mtime_ns for p in (out / "pairs").glob("*/loc.json")}
    assert _fleet_cmd(fleet_runs["runs"], out, fleet_runs["params"]) == 0
    data = F.load_fleet(out)
    assert {p["folder"]: p["reused"] for p in data["pairs"]} == {f"pairs/{i}-{j}": (i, j) != (0, 2)
                                                                 for i, j in F.all_map_pairs(4)}
    assert data["timings"]["pairs_computed"] == 1
    assert all((out / "pairs" / k / "loc.json").stat().st_mtime_ns == t for k, t in stamps.items())
    assert _frames(data) == _frames(F.load_fleet(local_fleet))
    # other parameters of the search make the pairs stale; the graph's own do not
    (out / "fleet.json").unlink()
    graph_only = fleet_runs["root"] / "graph.yaml"
    graph_only.write_text("submaps:\n  max_landmarks: 12\nfleet:\n  robust_kernel: cauchy\n")
    assert _fleet_cmd(fleet_runs["runs"], out, graph_only) == 0
    data = F.load_fleet(out)
    assert data["timings"]["pairs_computed"] == 0 and data["params"]["fleet"]["robust_kernel"] == "cauchy"


def test_bad_fleets_are_refused_in_one_line(fleet_runs, tmp_path, capsys):
    runs, params = fleet_runs["runs"], fleet_runs["params"]
    assert _fleet_cmd(runs[:1], tmp_path / "f1", params) == 2
    assert "at least 2 runs" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        _fleet_cmd(runs[:2], tmp_path / "f0", params, "--pairs-at-once", "-1")
    assert exc.value.code == 2 and "whole number" in capsys.readouterr().err
    assert _fleet_cmd([runs[0], runs[1], runs[0]], tmp_path / "f2", params) == 2
    err = capsys.readouterr().err
    assert "given twice" in err and str(runs[0]) in err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert _fleet_cmd(runs[:2], other, params) == 2
    err = capsys.readouterr().err
    assert "not a fleet folder" in err and "runs.json" in err
    assert _fleet_cmd([runs[0], tmp_path / "nope"], tmp_path / "f3", params) == 2
    assert "nope" in capsys.readouterr().err
    with pytest.raises(F.FleetError, match="fleet.json: missing"):
        F.load_fleet(other)
    (other / "fleet.json").write_text('{"maps": 3}')
    with pytest.raises(F.FleetError, match="fleet.json: not a fleet"):
        F.load_fleet(other)
    (other / "fleet.json").write_text('{"maps": [{"run": "a", "T_common_odom": [[1, 0], [0]]}], "pairs": []}')
    with pytest.raises(F.FleetError, match=r"fleet.json: maps\[0\].T_common_odom"):  # ragged: refused, not raised on
        F.load_fleet(other)


def test_fleet_view_builds_headless(local_fleet):
    from vista_viewer.fleet_view import VERDICT_COLORS, FleetViewer, fleet_scene
    fs = fleet_scene(local_fleet)
    assert sorted(fs.points) == [0, 1, 2] and len(fs.links["used"]) == 3
    assert len(fs.links["rejected"]) == len(fs.links["not_localized"]) == 0  # the unplaced map has no centroid
    viewer = FleetViewer(local_fleet, port=_free_port())
    try:
        assert sorted(viewer.maps) == [0, 1, 2] and viewer.links["used"].visible
        assert "not placed" in viewer.maps_text.content and "| 0-3 | not localised |" in viewer.pairs_text.content
        viewer.toggles["used"].value = False
        assert not viewer.links["used"].visible
        assert set(viewer.links) == set(VERDICT_COLORS)
    finally:
        viewer.stop()


# ----------------------------------------------------------------------------- the pose graph alone

def _synthetic(n: int, seed: int = 0):
    """True frames of n maps, every pairwise T_ij = inv(X_i) X_j with a little noise, centroids at 5 m."""
    rng = np.random.default_rng(seed)
    X = [make_pose(rot_z(rng.uniform(-3, 3)), np.array([*rng.uniform(-5, 5, 2), 0.0])) for _ in range(n)]
    X = [np.linalg.inv(X[0]) @ x for x in X]
    edges = {}
    for i, j in F.all_map_pairs(n):
        T = np.linalg.inv(X[i]) @ X[j]
        T = T @ make_pose(rot_z(rng.normal(0, 0.002)), np.array([*rng.normal(0, 0.005, 2), 0.0]))
        edges[(i, j)] = F.Edge(i, j, T, 60.0)
    return X, edges, np.tile([5.0, 5.0, 0.0], (n, 1))


def test_pose_graph_rejects_an_answer_that_breaks_the_cycles():
    X, edges, c = _synthetic(5)
    bad = edges[(1, 3)]
    edges[(1, 3)] = F.Edge(1, 3, bad.T @ make_pose(rot_z(0.3), np.array([1.0, 0.0, 0.0])), 200.0)
    edges[(2, 4)] = F.Edge(2, 4, edges[(2, 4)].T, 10.0)  # too little support
    res = F.solve_fleet(5, edges, c, VistaParams().fleet)
    assert set(res.rejected) == {(1, 3), (2, 4)}
    assert res.rejected[(1, 3)].startswith("cycle:") and res.rejected[(2, 4)].startswith("support 10")
    assert res.triangles[(1, 3)]["inconsistent"] == 3 and res.triangles[(1, 3)]["consistent"] == 0
    for k in range(5):
        assert np.linalg.norm(res.poses[k][:3, 3] - X[k][:3, 3]) < 0.05


def test_pose_graph_drops_large_residuals_without_triangles_and_leaves_islands_unplaced():
    X, edges, c = _synthetic(5, seed=1)
    prm = VistaParams().fleet.from_dict({"cycle_translation": 1e6, "cycle_rotation": 180.0})  # no triangle test
    wrong = F.Edge(0, 2, edges[(0, 2)].T @ make_pose(rot_z(0.2), np.array([0.8, 0.0, 0.0])), 60.0)
    res = F.solve_fleet(5, {**edges, (0, 2): wrong}, c, prm)
    assert list(res.rejected) == [(0, 2)] and res.rejected[(0, 2)].startswith("residual:")
    assert all(r[0] < prm.residual_translation for r in res.residuals.values())
    # maps 3 and 4 only see each other: the first placed map's component is 0-1-2
    island = {k: e for k, e in edges.items() if k in ((0, 1), (1, 2), (0, 2), (3, 4))}
    res = F.solve_fleet(5, island, c, VistaParams().fleet)
    assert sorted(res.poses) == [0, 1, 2] and res.reference == 0
    assert res.rejected == {(3, 4): "not connected to the common frame's map 0"}
    # no edge at all: the first map alone is the common frame
    res = F.solve_fleet(3, {}, c[:3], VistaParams().fleet)
    assert list(res.poses) == [0] and res.reference == 0
