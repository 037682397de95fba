"""The search on Dask: the same PairSet from threads here, a LocalCluster and a scheduler started by hand;
a worker killed mid-run costs only its batches; unreachable schedulers and foreign workers are refused."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from vista_core.runtime import cluster as C
from vista_core.data.geometry import make_pose, rot_z
from vista_core.matching import submaps as SM
from vista_core.matching.engine import Cancelled
from vista_core.matching.rematch import Rematcher
from vista_core.matching.search import PairRunner, all_pairs, pair_inputs, search
from vista_core.params import VistaParams

ROOT = Path(__file__).resolve().parents[1]
# every PairSet array must agree bit for bit, but the time per pair, which is measured
TIMED = ("seconds",)


def _maps(n: int, side: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Random landmarks of A and the same seen from B's frame (a = T b), with 1 cm noise."""
    rng = np.random.default_rng(seed)
    a = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n), rng.uniform(0, 0.3, n)])
    T = make_pose(rot_z(0.7), np.array([2.0, -1.0, 0.0]))
    return a, (a - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.01, a.shape)


@pytest.fixture(scope="module")
def small():
    """210 submap pairs of up to 12 landmarks: a fraction of a second of matching."""
    a, b = _maps(120, 6.0)
    params = VistaParams().replace(submaps={"max_landmarks": 12, "window_size": 2.0, "window_step": 1.5})
    return a, b, SM.build(a, params.submaps), SM.build(b, params.submaps), params


def _assert_same(got, ref) -> None:
    """Every array of two PairSets identical (dtype, shape, bytes); the timings only well-formed."""
    for name, want in ref.arrays().items():
        have = getattr(got, name)
        assert have.dtype == want.dtype and have.shape == want.shape, name
        if name in TIMED:
            assert np.all(np.isfinite(have)) and np.all(have >= 0), name
        else:
            assert have.tobytes() == want.tobytes(), name


@pytest.fixture(scope="module")
def dask_client():
    """A real LocalCluster: 2 worker processes of 1 thread each, no dashboard."""
    from distributed import Client, LocalCluster
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, **C.LOCAL_CLUSTER_QUIET,
                           env=C.worker_environment(1))
    client = Client(cluster, set_as_default=False)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


# ----------------------------------------------------------------------------- no cluster needed

def test_specs_threads_and_batches():
    assert C.parse_cluster_spec(None).kind == C.parse_cluster_spec("local").kind == "local"
    assert C.parse_cluster_spec("local:3") == C.ClusterSpec("local-dask", workers=3)
    assert str(C.parse_cluster_spec("tcp://10.0.0.5:8786")) == "tcp://10.0.0.5:8786"
    for bad in ("local:0", "local:x", "tcp://host", "tcp://:8786", "tcp://h:99999", "dask", "10.0.0.5:8786"):
        with pytest.raises(C.ClusterError, match="cluster"):
            C.parse_cluster_spec(bad)
    assert C.threads_per_worker(2, 2) == 1 and C.threads_per_worker(3, 16) == 5 and C.threads_per_worker(8, 2) == 1
    assert C.batch_size(210, 2) == 27 and C.batch_size(10**6, 16) == C.MAX_BATCH_PAIRS and C.batch_size(0, 4) == 1
    run = np.array([1, 0, 0, 1, 1, 0, 1, 1], bool)
    bounds = C.batch_bounds(run, 2)
    assert bounds == [(0, 4), (4, 7), (7, 8)] and [int(run[lo:hi].sum()) for lo, hi in bounds] == [2, 2, 1]
    assert C.batch_bounds(np.zeros(0, bool), 3) == []


def test_vista_core_imports_no_dask():
    code = ("import sys, vista_core.runtime.cluster, vista_core.cli, vista_core.matching.match_files; "
            "vista_core.runtime.cluster.parse_cluster_spec('local:2'); "
            "assert not {'dask', 'distributed'} & set(sys.modules), sorted({'dask', 'distributed'} & set(sys.modules))")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)


def test_the_local_executor_is_the_search_itself(small):
    a, b, sa, sb, params = small
    ref = search(a, b, sa, sb, params, workers=2)
    with C.open_cluster("local", threads=2) as ex:
        got = search(a, b, sa, sb, params, cluster=ex)
    _assert_same(got.pairs, ref.pairs)
    assert {k: v for k, v in got.info.items() if k not in ("wall_s", "time_per_pair_ms")} == \
        {k: v for k, v in ref.info.items() if k not in ("wall_s", "time_per_pair_ms")}


def test_the_rematch_is_the_search_bit_for_bit(small):
    """One orchestrator: the inspector's re-match gives run_match's PairSet and info on the same pairs, also with
    the prefilter, the object-size term and a subset of the pairs; cached pairs come back unchanged."""
    a, b, sa, sb, params = small
    rng = np.random.default_rng(5)
    sizes = (rng.uniform(0.2, 1.0, len(a)), rng.uniform(0.2, 1.0, len(b)))
    sized = params.replace(clipper={"size_weighting": "geometric", "min_size_ratio": 0.4})
    subset = all_pairs(len(sa), len(sb))[::3]
    for prm, pairs, sz in ((params, None, None), (params.replace(search={"prefilter_top_k": 3}), None, None),
                           (sized, subset, sizes)):
        ref = search(a, b, sa, sb, prm, workers=2, pairs=pairs, sizes=sz)
        r = Rematcher(a, b, workers=2, sizes=sz)
        got = r.search(prm, pairs=pairs)
        _assert_same(got.pairs, ref.pairs)
        shared = set(ref.info) - {"wall_s", "time_per_pair_ms"}
        assert shared <= set(got.info) and all(got.info[k] == ref.info[k] for k in shared), shared
        assert got.info["pairs_from_cache"] == 0 and not got.info["partial"]
        again = r.search(prm, pairs=pairs)  # every pair that ran from the cache, the same answers
        assert again.info["pairs_from_cache"] == len(ref.pairs) - ref.info["pairs_filtered"]
        _assert_same(again.pairs, ref.pairs)
    assert 0 < ref.pairs.size.sum() and (ref.pairs.size > 0).any()


def test_an_unreachable_scheduler_is_a_clear_error_within_seconds():
    with socket.socket() as s:  # a port nobody listens on: bound, never listened on, then freed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(C.ClusterError, match=rf"tcp://127\.0\.0\.1:{port}.*cannot reach a Dask scheduler"):
        with C.open_cluster(f"tcp://127.0.0.1:{port}"):
            pass
    assert time.perf_counter() - t0 < 10


# ----------------------------------------------------------------------------- a LocalCluster

def test_a_local_cluster_gives_the_local_pairs_bit_for_bit(small, dask_client):
    a, b, sa, sb, params = small
    ex = C.DaskExecutor(dask_client, "test-cluster")
    for prm in (params, params.replace(search={"prefilter_top_k": 3})):  # the second leaves pairs out
        ref = search(a, b, sa, sb, prm, workers=2)
        got = search(a, b, sa, sb, prm, cluster=ex)
        _assert_same(got.pairs, ref.pairs)
        assert got.info["cluster"] == "test-cluster" and got.info["workers"] == 2
        assert got.info["batches"] >= 2 * got.info["cluster_workers"] and got.info["n_pairs"] == len(ref.pairs)
    assert 0 < ref.info["pairs_filtered"] < ref.info["n_pairs"]
    # progress: every pair that runs is counted once; a subset of the pairs comes back in its order
    pairs = np.array([[3, 4], [0, 0], [13, 14], [5, 2], [0, 0]])
    inputs = pair_inputs(a, b, sa, sb, params)
    done = []
    found, _ = PairRunner(inputs, 1, ex).run(pairs, np.array([1, 0, 1, 1, 1], bool),
                                             lambda rows, results: done.append(len(rows)))
    assert sum(done) == 4 and found.filtered.tolist() == [False, True, False, False, False]
    _assert_same(found, PairRunner(inputs, 1).run(pairs, np.array([1, 0, 1, 1, 1], bool))[0])
    # the generic map: results in job order, a shared list sent whole (not split into pieces)
    import operator
    for executor in (ex, C.LocalExecutor()):
        seen = []
        assert executor.map(operator.getitem, [5, 6, 7], [2, 0, 1, 2], seen.append) == [7, 5, 6, 7]
        assert sorted(seen) == [0, 1, 2, 3] and executor.map(operator.add, 1, []) == []
    # a batch's own refusal reaches the caller as it is, and the other batches are cancelled
    from vista_core.matching.engine import PairTooLarge
    with pytest.raises(PairTooLarge, match="max_pair_edges"):
        search(a, b, sa, sb, params.replace(search={"max_pair_edges": 10}), cluster=ex)
    deadline = time.monotonic() + 10  # cancelling is asynchronous; then neither batches nor inputs are left
    while left := [k for k in dask_client.run_on_scheduler(_scheduler_keys) if k.startswith(("vista-", "PairInputs-"))]:
        assert time.monotonic() < deadline, left
        time.sleep(0.1)


def test_the_rematch_on_a_local_cluster_is_the_search(small, slow, dask_client):
    """The inspector's re-match with an executor runs its pairs on the cluster: the local search's PairSet, partial
    results while it runs, and a cancellation that stops it at once and leaves nothing on the cluster."""
    a, b, sa, sb, params = small
    a2, b2, _, _, slow_params, slow_pairs = slow
    ex = C.DaskExecutor(dask_client, "test-cluster")
    ref = search(a, b, sa, sb, params, workers=1)
    r = Rematcher(a, b, executor=ex)
    progress = []
    got = r.search(params, on_progress=progress.append)
    _assert_same(got.pairs, ref.pairs)
    assert got.info["cluster"] == "test-cluster" and got.info["workers"] == 2 and got.info["batches"] >= 2
    assert progress[-1].done == progress[-1].total == len(ref.pairs)
    # the selected pair runs here, from the cache once the search has it
    k = int(np.argmax(ref.pairs.size))
    assert r.match_pair(params, int(ref.pairs.sub_a[k]), int(ref.pairs.sub_b[k])).size == ref.pairs.size[k]
    # a stale request stops the cluster's batches at once: it turns stale when the first batch is back
    # (not after a fixed time, which a quiet machine can outrun), and the rest of the batches are dropped
    sa2, sb2 = SM.build(a2, slow_params.submaps), SM.build(b2, slow_params.submaps)
    r2 = Rematcher(a2, b2, executor=ex)
    stale = threading.Event()
    seen = []

    def first_batch_back(p) -> None:
        seen.append(p.done)
        if p.done > 0:
            stale.set()

    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        r2.search(slow_params, pairs=slow_pairs, should_stop=stale.is_set, on_progress=first_batch_back)
    assert seen[-1] < len(slow_pairs)  # stopped before the last batch came back
    assert time.perf_counter() - t0 < 10  # the whole run takes seconds more; the machine may be busy
    deadline = time.monotonic() + 10
    while left := [k for k in dask_client.run_on_scheduler(_scheduler_keys) if k.startswith(("vista-", "PairInputs-"))]:
        assert time.monotonic() < deadline, left
        time.sleep(0.1)
    # and the next search runs normally
    _assert_same(r2.search(slow_params, pairs=slow_pairs[:20]).pairs,
                 search(a2, b2, sa2, sb2, slow_params, workers=1, pairs=slow_pairs[:20]).pairs)


def _scheduler_keys(dask_scheduler) -> list[str]:
    """On the scheduler: the keys of the tasks it holds."""
    return [str(k) for k in dask_scheduler.tasks]


@pytest.fixture(scope="module")
def slow():
    """A few hundred pairs of up to 20 landmarks: seconds of work, so that a worker can die in the middle."""
    a, b = _maps(200, 8.0)
    params = VistaParams().replace(submaps={"max_landmarks": 20, "window_size": 3.0, "window_step": 1.0})
    sa, sb = SM.build(a, params.submaps), SM.build(b, params.submaps)
    pairs = all_pairs(len(sa), len(sb))[::8][:480]
    return a, b, sa, sb, params, pairs


def test_a_worker_killed_mid_run_costs_only_its_batches(slow, dask_client):
    a, b, sa, sb, params, pairs = slow
    ref = search(a, b, sa, sb, params, workers=2, pairs=pairs)
    dask_client.wait_for_workers(2, timeout=60)
    ex = C.DaskExecutor(dask_client, "test-cluster")
    ex.check_workers()
    pids = dask_client.run(os.getpid)
    killed: dict = {}

    def kill_once(_n: int) -> None:  # after the first batch is back, the others are running or queued
        if killed:
            return
        busy = {w: keys for w, keys in dask_client.processing().items() if keys}
        if not busy:  # between two batches: try again at the next one
            return
        victim = next(iter(busy))
        killed.update(worker=victim, pid=pids[victim], keys=list(busy[victim]))
        os.kill(pids[victim], signal.SIGKILL)

    inputs = pair_inputs(a, b, sa, sb, params)
    found, info = PairRunner(inputs, 1, ex).run(pairs, np.ones(len(pairs), bool),
                                                lambda rows, results: kill_once(len(rows)))
    assert killed and info["batches"] >= 8
    _assert_same(found, ref.pairs)
    # the killed worker's batches ran again: some of them went to processing twice
    story = dask_client.story(*killed["keys"])
    again = [k for k in killed["keys"] if sum(1 for s in story if s[1] == k and s[3] == "processing") >= 2]
    assert again, story
    # the nanny brought a new worker process; the next search uses it after checking it
    dask_client.wait_for_workers(2, timeout=60)
    assert killed["pid"] not in dask_client.run(os.getpid).values()
    _assert_same(search(a, b, sa, sb, params, cluster=ex, pairs=pairs[:40]).pairs,
                 search(a, b, sa, sb, params, workers=1, pairs=pairs[:40]).pairs)


# ----------------------------------------------------------------------------- a scheduler started by hand

def _wait_for(path: Path, pattern: str, proc: subprocess.Popen, timeout: float = 60.0) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = re.search(pattern, path.read_text(errors="replace"))
        if m:
            return m
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise AssertionError(f"{pattern!r} not in {path}:\n{path.read_text(errors='replace')[-3000:]}")


@contextmanager
def hand_started(tmp: Path, workers: list[tuple[Path, dict]]):
    """`dask scheduler` and one `dask worker` per (cwd, env) entry, as subprocesses; yields the address.
    All of them are shut down on leaving (through the scheduler, then by signal if need be). No nannies:
    they start faster, and the LocalCluster tests have them."""
    procs: list[subprocess.Popen] = []
    address = None
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    log = tmp / "scheduler.log"
    try:
        with open(log, "w") as f:  # the scheduler unpickles the tasks: it needs this VISTA too
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                           "--port", "0", "--no-dashboard", "--dashboard-address", ":0"], cwd=ROOT,
                                          env={**env, "PYTHONPATH": str(ROOT)}, stdout=f, stderr=f))
        address = _wait_for(log, r"Scheduler at:\s+(tcp://\S+)", procs[0]).group(1)
        for k, (cwd, extra) in enumerate(workers):
            with open(tmp / f"worker-{k}.log", "w") as f:
                procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                               "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"hand-{k}"],
                                              cwd=cwd, env={**env, **extra}, stdout=f, stderr=f))
        yield address
    finally:
        if address is not None and procs[0].poll() is None:
            from distributed import Client
            try:
                with Client(address, timeout=5, set_as_default=False) as c:
                    c.shutdown()
            except OSError:
                pass  # the signals below end them
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_a_scheduler_and_workers_started_by_hand_give_the_local_pairs(small, tmp_path):
    a, b, sa, sb, params = small
    ref = search(a, b, sa, sb, params, workers=2)
    here = {"PYTHONPATH": str(ROOT)}
    with hand_started(tmp_path, [(ROOT, here), (ROOT, here)]) as address:
        from distributed import Client
        with Client(address, timeout=10, set_as_default=False) as c:
            c.wait_for_workers(2, timeout=60)
        with C.open_cluster(address) as ex:
            got = search(a, b, sa, sb, params, cluster=ex)
    _assert_same(got.pairs, ref.pairs)
    assert got.info["cluster"] == address and got.info["cluster_workers"] == 2


def test_a_scheduler_without_workers_is_a_clear_error(tmp_path):
    with hand_started(tmp_path, []) as address:
        t0 = time.perf_counter()
        with pytest.raises(C.ClusterError, match="no Dask worker joined within 1 s"):
            C.connect(address, worker_wait_s=1.0)
        assert time.perf_counter() - t0 < 10


def test_workers_without_this_vista_are_refused(tmp_path):
    # one worker where `import vista_core` fails, one with a changed copy of the code
    broken = tmp_path / "broken"
    (broken / "vista_core").mkdir(parents=True)
    (broken / "vista_core" / "__init__.py").write_text('raise ImportError("no VISTA here")\n')
    other = tmp_path / "other"
    shutil.copytree(ROOT / "vista_core", other / "vista_core", ignore=shutil.ignore_patterns("__pycache__"))
    with open(other / "vista_core" / "matching" / "engine.py", "a") as f:
        f.write("\n# another version\n")
    with hand_started(tmp_path, [(broken, {}), (other, {})]) as address:
        from distributed import Client
        with Client(address, timeout=10, set_as_default=False) as c:
            c.wait_for_workers(2, timeout=60)
        with pytest.raises(C.ClusterError) as err:
            with C.open_cluster(address):
                pass
    msg = str(err.value)
    assert "cannot import VISTA" in msg and "no VISTA here" in msg, msg
    assert "runs other VISTA code" in msg and str(other / "vista_core") in msg, msg


# ----------------------------------------------------------------------------- the command line

def _run_folder(path: Path, points: np.ndarray) -> None:
    from vista_core.mapping import landmark_map as LM
    n = len(points)
    path.mkdir(parents=True)
    m = LM.LandmarkMap(np.arange(1, n + 1, dtype=np.uint32), points, np.tile(1e-4 * np.eye(3), (n, 1, 1)),
                       np.full(n, 5), np.arange(1, n + 1), np.zeros(n, np.int64), np.full(n, 9), {"camera_tilt_deg": 0.0})
    LM.save(m, path / "map.vmap")
    (path / "run.json").write_text(json.dumps({"sequence": "/none", "tracker": "groundtruth", "frames": 10,
                                               "camera_tilt_deg": 0.0}))


def test_vista_match_on_a_local_cluster_writes_the_same_pairs(small, tmp_path, capsys):
    from vista_core import params as P
    from vista_core.cli import main
    a, b, _, _, params = small
    _run_folder(tmp_path / "a", a)
    _run_folder(tmp_path / "b", b)
    P.save(params, tmp_path / "p.yaml")
    common = [str(tmp_path / "a"), str(tmp_path / "b"), "--params", str(tmp_path / "p.yaml"), "--quiet"]
    assert main(["match", *common, "--out", str(tmp_path / "here")]) == 0
    assert main(["match", *common, "--out", str(tmp_path / "dask"), "--cluster", "local:2"]) == 0
    with np.load(tmp_path / "here" / "pairs.npz") as here, np.load(tmp_path / "dask" / "pairs.npz") as there:
        assert sorted(here.files) == sorted(there.files)
        for name in here.files:
            if name not in TIMED:
                assert here[name].tobytes() == there[name].tobytes() and here[name].dtype == there[name].dtype, name
    info = json.loads((tmp_path / "dask" / "match.json").read_text())
    assert info["cluster"] == "local:2" and info["cluster_workers"] == 2
    assert "cluster" not in json.loads((tmp_path / "here" / "match.json").read_text())
    with pytest.raises(SystemExit) as exc:
        main(["match", *common, "--out", str(tmp_path / "x"), "--cluster", "local:none"])
    assert exc.value.code == 2 and "local:N needs a number" in capsys.readouterr().err
