"""Where a stage's work runs: threads in this process (the default), or a Dask cluster.

Two backends behind one small interface (``LocalExecutor``, ``DaskExecutor``), opened from a
spec string by ``open_cluster`` (a context manager) and named on the command line by
``add_cluster_argument``:

- ``local`` (or no ``--cluster``): today's behaviour, the pairs on threads of this process;
- ``local:N``: a ``distributed.LocalCluster`` of N worker processes on this machine, each
  with ``threads_per_worker(N)`` threads so that N x threads does not exceed the cores;
- ``tcp://HOST:PORT``: a running Dask scheduler (``dask scheduler``; ``dask worker tcp://...``).

Both give ``map(work, shared, jobs)``: ``work(shared, job)`` per job, results in job order; the
caller brings the work as a module-level callable and its shared inputs, so this module knows
nothing of what runs (the search's batches are ``vista_core.matching.search``'s). On Dask,
``shared`` (for a search the points, submap members, sizes and parameters) is scattered to
every worker once, not sent with each task, and each job is one task (for a search a batch
of a few hundred submap pairs: ``batch_size``, ``batch_bounds``). Tasks must be pure: a worker
that dies costs only the jobs it held, which Dask runs again elsewhere, and the result is the
same. ``map(..., prepare=f)`` runs ``f()`` once on each new worker before its first job (the
search loads its compiled kernels there); ``map(..., cancel=event)`` stops at once when the
event is set (``concurrent.futures.CancelledError``), nothing of the call left on the cluster.

Each Dask thread runs one task at a time and each task one thread of work: a worker's
``--nthreads`` is its share of the cores, as Dask means it. Library thread pools (numba,
OpenMP, BLAS) are held to the worker's threads so that workers do not oversubscribe the
machine. Before the first job every worker is checked to run this very VISTA code (a
digest of the search's sources), so that a result never depends on where it ran.
``dask`` and ``distributed`` are imported only when a Dask backend is opened.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import threading
import time
import uuid
from concurrent.futures import CancelledError
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

import vista_core
from vista_core.data.provenance import search_code_digest
from vista_core.errors import VistaError
from vista_core.runtime.parallel import worker_count

# connecting to a scheduler that is not there fails after this long, not after Dask's 30 s
CONNECT_TIMEOUT_S = 5.0
# a scheduler without workers would queue the tasks forever; refuse after this long
WORKER_WAIT_S = 20.0
SCATTER_TRIES = 3          # a broadcast that a dying worker broke is tried again this often
# batches per Dask thread, so that a slow batch or a lost worker leaves the others busy
BATCHES_PER_THREAD = 4
# pairs per batch at most: a lost batch costs little, and results stream back as they finish
MAX_BATCH_PAIRS = 256
MAX_LOCAL_WORKERS = 256
SCHEMES = ("tcp://", "tls://")
# no dashboard; the scheduler's HTTP routes (health, metrics) on a free port, not on 8787, which
# another cluster or program on the machine may hold
LOCAL_CLUSTER_QUIET = {"dashboard_address": None, "scheduler_kwargs": {"dashboard_address": ":0"}}


class ClusterError(VistaError):
    """The cluster cannot be used: unreachable, without workers, or workers without this VISTA."""


# ----------------------------------------------------------------------------- specs

@dataclass(frozen=True)
class ClusterSpec:
    """A parsed ``--cluster`` value: ``kind`` is "local", "local-dask" (N processes) or "scheduler"."""

    kind: str
    workers: int = 0
    address: str = ""

    def __str__(self) -> str:
        return {"local": "local", "local-dask": f"local:{self.workers}"}.get(self.kind, self.address)


def parse_cluster_spec(text: str | None) -> ClusterSpec:
    """``local`` / None, ``local:N`` or ``tcp://HOST:PORT``; anything else is a ClusterError saying what is meant."""
    if text is None or text.strip() in ("", "local"):
        return ClusterSpec("local")
    text = text.strip()
    if text.startswith("local:"):
        n = text[len("local:"):]
        if not n.isdigit() or not 1 <= int(n) <= MAX_LOCAL_WORKERS:
            raise ClusterError(f"cluster {text!r}: local:N needs a number of worker processes N in 1..{MAX_LOCAL_WORKERS}")
        return ClusterSpec("local-dask", workers=int(n))
    if text.startswith(SCHEMES):
        host, _, port = text.split("://", 1)[1].rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ClusterError(f"cluster {text!r}: a scheduler address is tcp://HOST:PORT (PORT in 1..65535)")
        return ClusterSpec("scheduler", address=text)
    raise ClusterError(f"cluster {text!r}: expected local, local:N (N worker processes here) "
                       f"or tcp://HOST:PORT (a running Dask scheduler)")


def add_cluster_argument(parser: argparse.ArgumentParser) -> None:
    """``--cluster SPEC`` on a sub-command; ``args.cluster`` is then a ClusterSpec (local by default)."""
    def spec(text: str) -> ClusterSpec:
        try:
            return parse_cluster_spec(text)
        except ClusterError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument(
        "--cluster", type=spec, default=ClusterSpec("local"), metavar="SPEC",
        help="where the work runs: local (default: threads of this process, --workers of them); "
             "local:N (a Dask cluster of N worker processes on this machine, the cores shared among them); "
             "tcp://HOST:PORT (a running Dask scheduler, started with `dask scheduler`, its workers with "
             "`dask worker tcp://HOST:PORT`; they must run this VISTA code). The inputs go to every worker "
             "once; a lost worker's batches are rerun elsewhere and the results are the same")


def cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def threads_per_worker(n_workers: int, n_cores: int | None = None) -> int:
    """Threads per worker process so that ``n_workers`` x threads does not exceed the cores (at least 1)."""
    return max(1, (n_cores or cores()) // max(1, n_workers))


def worker_environment(threads: int) -> dict[str, str]:
    """Library thread pools of a worker process: numba's held to its ``threads``, BLAS and OpenMP to 1
    (the solves are tiny; their pools would only compete with the worker's threads)."""
    return {"NUMBA_NUM_THREADS": str(threads), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1"}


# ----------------------------------------------------------------------------- batches

def batch_size(n_jobs: int, threads: int, max_batch: int = MAX_BATCH_PAIRS) -> int:
    """Jobs per batch: ``BATCHES_PER_THREAD`` batches per thread at least, ``max_batch`` jobs at most."""
    return max(1, min(max_batch, -(-n_jobs // max(1, BATCHES_PER_THREAD * threads))))


def batch_bounds(run: np.ndarray, size: int) -> list[tuple[int, int]]:
    """Contiguous ranges of the jobs holding ``size`` jobs to run each (the last fewer); jobs not to run
    (``run`` false: for a search the prefiltered pairs) ride along with their neighbours, so the ranges
    cover every job, in order."""
    n = len(run)
    if n == 0:
        return []
    edges = [0, *np.flatnonzero(run)[::size][1:].tolist(), n]
    return list(zip(edges[:-1], edges[1:]))


# ----------------------------------------------------------------------------- the local backend

class LocalExecutor:
    """This process: the caller runs its work on its own threads (``threads`` of them; 0: the caller's default)."""

    label = "local"

    def __init__(self, threads: int = 0):
        self.threads = threads

    def thread_count(self) -> int:
        """Threads the work runs on (``threads``, every core when 0)."""
        return worker_count(self.threads)

    def map(self, work: Callable[[Any, Any], Any], shared: Any, jobs: Sequence,
            on_done: Callable[[int], None] | None = None, prepare: Callable[[], Any] | None = None,
            cancel: threading.Event | None = None, on_result: Callable[[int, Any], None] | None = None) -> list:
        """``[work(shared, job) for job in jobs]``, here; ``on_done(k)`` and ``on_result(k, result)`` after job
        k; CancelledError once ``cancel`` is set (between jobs). ``prepare`` is not needed here: this process
        loads what it uses."""
        out = []
        for k, job in enumerate(jobs):
            if cancel is not None and cancel.is_set():
                raise CancelledError()
            out.append(work(shared, job))
            if on_result is not None:
                on_result(k, out[-1])
            if on_done is not None:
                on_done(k)
        return out

    def close(self) -> None:
        pass


# ----------------------------------------------------------------------------- the Dask backend

def code_digest() -> str:
    """Digest of the code a batch runs (the search's import closure and this module), to compare machines."""
    return hashlib.sha256(search_code_digest().encode() + Path(__file__).read_bytes()).hexdigest()


def _probe() -> dict:
    """On a worker: where its VISTA code comes from and its digest (quick: no numba)."""
    return {"path": str(Path(vista_core.__file__).resolve().parent), "digest": code_digest(), "pid": os.getpid()}


def _prepared(prepare: Callable[[], Any]) -> int:
    """On a worker, as a task: the caller's ``prepare()``; the worker's pid."""
    prepare()
    return os.getpid()


def cluster_failure(exc: BaseException, label: str) -> ClusterError | None:
    """A ClusterError for what the cluster did wrong; None for anything else (a task's own VistaError,
    a bug), which the caller re-raises as it is."""
    from distributed import KilledWorker  # lazy: distributed only with a Dask backend
    if isinstance(exc, VistaError):
        return None
    if isinstance(exc, KilledWorker):
        return ClusterError(f"cluster {label}: the workers running a batch died too often ({exc}); "
                            f"are they running out of memory?")
    if isinstance(exc, ImportError):
        return ClusterError(f"cluster {label}: a worker cannot import the code of a batch ({exc}); "
                            f"start the workers with this VISTA on their PYTHONPATH")
    if isinstance(exc, CancelledError):
        return ClusterError(f"cluster {label}: the scheduler dropped the work ({type(exc).__name__}: {exc}); "
                            f"was it restarted, or did every worker holding the inputs die?")
    if isinstance(exc, OSError):  # comm errors and timeouts: the scheduler went away
        return ClusterError(f"cluster {label}: lost the scheduler ({type(exc).__name__}: {exc})")
    return None


class DaskExecutor:
    """A ``distributed.Client``'s workers; ``close`` ends the client (and the cluster, when given)."""

    def __init__(self, client: Any, label: str | None = None, cluster: Any = None,
                 worker_wait_s: float = WORKER_WAIT_S, max_batch: int = MAX_BATCH_PAIRS):
        self.client = client
        self.label = label or str(client.scheduler.address)
        self._cluster = cluster
        self.worker_wait_s = worker_wait_s
        self.max_batch = max_batch
        self._digest = code_digest()
        self._checked: set[str] = set()
        self._prepared: set[tuple[str, str]] = set()
        self._scheduler_checked = False

    # ------------------------------------------------------------------ workers
    def check_workers(self, prepare: Callable[[], Any] | None = None) -> dict[str, int]:
        """Worker address -> threads, once at least one worker is there; the scheduler and the workers not
        seen before are checked to run this VISTA code, and ``prepare()`` run once on each worker that has not
        run it yet. A ClusterError otherwise."""
        try:
            self.client.wait_for_workers(1, timeout=self.worker_wait_s)
        except TimeoutError:
            raise ClusterError(f"cluster {self.label}: no Dask worker joined within {self.worker_wait_s:g} s; "
                               f"start some with `dask worker {self.label}`") from None
        if not self._scheduler_checked:
            self._check_scheduler()
        nthreads = dict(self.client.nthreads())
        new = [w for w in nthreads if w not in self._checked]
        if new:
            self._probe_workers(new)
        if prepare is not None:
            name = f"{getattr(prepare, '__module__', '?')}.{getattr(prepare, '__qualname__', repr(prepare))}"
            self._prepare_workers([w for w in nthreads if (w, name) not in self._prepared], prepare, name)
        return nthreads

    def _probe_workers(self, new: list[str]) -> None:
        probed = self.client.run(_probe, workers=new, on_error="return")
        bad = []
        for w in new:
            r = probed.get(w)
            if isinstance(r, BaseException):
                bad.append(f"worker {w} cannot import VISTA ({type(r).__name__}: {r})")
            elif isinstance(r, dict) and r.get("digest") != self._digest:
                bad.append(f"worker {w} runs other VISTA code (from {r.get('path')})")
        if bad:
            raise ClusterError(f"cluster {self.label}: " + "; ".join(bad) + "; start the workers with this "
                               f"checkout ({Path(__file__).resolve().parents[2]}) on their PYTHONPATH")
        self._checked.update(new)

    def _prepare_workers(self, workers: list[str], prepare: Callable[[], Any], name: str) -> None:
        # a task, not Client.run: preparing (e.g. loading compiled kernels) takes a second, which must not
        # block a worker's event loop
        futures = [self.client.submit(_prepared, prepare, workers=[w], allow_other_workers=False, pure=False)
                   for w in workers]
        for w, fut in zip(workers, futures):
            try:
                fut.result(timeout=self.worker_wait_s)
            except Exception as exc:  # noqa: BLE001 - whatever it is, this worker cannot run the work
                raise ClusterError(f"cluster {self.label}: worker {w} cannot prepare for the work ({name}: "
                                   f"{type(exc).__name__}: {exc})") from None
            self._prepared.add((w, name))

    def _check_scheduler(self) -> None:
        """The scheduler unpickles the tasks, so it too must run this VISTA code."""
        try:
            r = self.client.run_on_scheduler(_probe)
        except Exception as exc:  # noqa: BLE001 - the scheduler's own error, as it sent it
            raise ClusterError(f"cluster {self.label}: the scheduler cannot import VISTA ({type(exc).__name__}: "
                               f"{exc}); start it with this checkout ({Path(__file__).resolve().parents[2]}) "
                               f"on its PYTHONPATH") from None
        if r.get("digest") != self._digest:
            raise ClusterError(f"cluster {self.label}: the scheduler runs other VISTA code (from {r.get('path')}); "
                               f"start it with this checkout ({Path(__file__).resolve().parents[2]}) "
                               f"on its PYTHONPATH")
        self._scheduler_checked = True

    def thread_count(self) -> int:
        """Threads of all workers together."""
        return sum(self.check_workers().values())

    # ------------------------------------------------------------------ work
    def _broadcast(self, shared: Any) -> Any:
        """``shared`` scattered to every worker. A worker that dies while it receives it breaks the broadcast
        (its connection closes): tried again on the workers left, a lost scheduler reported after the last try."""
        for attempt in range(SCATTER_TRIES):
            try:
                # in a list, so that a shared list or dict is never split; hash=False: no pass over large arrays
                return self.client.scatter([shared], broadcast=True, hash=False)[0]
            except OSError as exc:
                if attempt == SCATTER_TRIES - 1:
                    raise cluster_failure(exc, self.label) from None
                time.sleep(0.5 * (attempt + 1))

    def map(self, work: Callable[[Any, Any], Any], shared: Any, jobs: Sequence,
            on_done: Callable[[int], None] | None = None, prepare: Callable[[], Any] | None = None,
            cancel: threading.Event | None = None, on_result: Callable[[int, Any], None] | None = None) -> list:
        """``work(shared, job)`` per job, one task each, results in job order; ``on_result(k, result)`` and
        ``on_done(k)`` as job k's result arrives. ``shared`` goes to every worker once; ``prepare()`` runs once per worker before its
        first job. ``work`` and ``prepare`` must be importable on the workers and ``work`` pure: a task whose
        worker dies is run again elsewhere. Once ``cancel`` is set, the call's tasks are cancelled and it
        raises CancelledError."""
        from distributed import as_completed  # lazy: distributed only with a Dask backend
        self.check_workers(prepare)
        if not len(jobs):
            return []
        client = self.client
        ref = self._broadcast(shared)
        token = uuid.uuid4().hex[:12]
        name = getattr(work, "__name__", "work").strip("_")
        futures = [client.submit(work, ref, job, key=f"vista-{name}-{token}-{k}") for k, job in enumerate(jobs)]
        index = {f.key: k for k, f in enumerate(futures)}
        out: list = [None] * len(jobs)
        finished = threading.Event()
        results = as_completed(futures, loop=client.loop, with_results=True)

        def watch() -> None:  # a cancellation stops the call at once, even while a long task runs
            while not finished.wait(0.05):
                if cancel.is_set():
                    results.clear()
                    client.cancel([f for f in futures if not f.done()])
                    return

        if cancel is not None:
            threading.Thread(target=watch, name="vista-cluster-cancel", daemon=True).start()
        try:
            for fut, result in results:
                k = index[fut.key]
                out[k] = result
                fut.release()  # the worker may drop the result now
                if on_result is not None:
                    on_result(k, result)
                if on_done is not None:
                    on_done(k)
            if cancel is not None and cancel.is_set():
                raise CancelledError()
        except Exception as exc:
            if cancel is not None and cancel.is_set():
                raise CancelledError() from None
            failure = cluster_failure(exc, self.label)
            if failure is None:
                raise
            raise failure from None
        finally:  # also on Ctrl+C: nothing of this call is left running on the cluster
            finished.set()
            client.cancel([f for f in futures if not f.done()] + [ref])
        return out

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


# ----------------------------------------------------------------------------- opening

def connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S, worker_wait_s: float = WORKER_WAIT_S) -> DaskExecutor:
    """A DaskExecutor on the scheduler at ``address``; a ClusterError within ``timeout_s`` when none is there."""
    from distributed import Client  # lazy: distributed only with a Dask backend
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cluster {address}: cannot reach a Dask scheduler there within {timeout_s:g} s "
                           f"({type(exc).__name__}: {exc}); start one with `dask scheduler` and its workers "
                           f"with `dask worker {address}`") from None
    try:
        ex = DaskExecutor(client, address, worker_wait_s=worker_wait_s)
        ex.check_workers()
    except BaseException:
        client.close()
        raise
    return ex


def start_local(n_workers: int, threads: int | None = None) -> DaskExecutor:
    """A DaskExecutor on a new ``LocalCluster`` of ``n_workers`` processes of ``threads`` threads
    (default ``threads_per_worker``); closing it ends the cluster."""
    from distributed import Client, LocalCluster  # lazy: distributed only with a Dask backend
    threads = threads or threads_per_worker(n_workers)
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=threads, processes=True,
                           **LOCAL_CLUSTER_QUIET, env=worker_environment(threads))
    try:
        client = Client(cluster, set_as_default=False)
        try:
            ex = DaskExecutor(client, f"local:{n_workers}", cluster)
            ex.check_workers()
        except BaseException:
            client.close()
            raise
    except BaseException:
        cluster.close()
        raise
    return ex


@contextmanager
def open_cluster(spec: "str | ClusterSpec | None", threads: int = 0) -> Iterator[LocalExecutor | DaskExecutor]:
    """The executor ``spec`` names (see ``parse_cluster_spec``), closed on leaving; ``threads``: the local
    backend's threads (0: the caller's default, e.g. the search's search.workers, then every core)."""
    spec = spec if isinstance(spec, ClusterSpec) else parse_cluster_spec(spec)
    if spec.kind == "local":
        ex: LocalExecutor | DaskExecutor = LocalExecutor(threads)
    elif spec.kind == "local-dask":
        ex = start_local(spec.workers)
    else:
        ex = connect(spec.address)
    try:
        yield ex
    finally:
        ex.close()


@contextmanager
def executor_for(cluster: "str | ClusterSpec | LocalExecutor | DaskExecutor | None", threads: int = 0
                 ) -> Iterator[LocalExecutor | DaskExecutor | None]:
    """What a stage's ``cluster`` argument names: None stays None (the stage's own threads); a spec is
    opened here and closed on leaving; an open executor is used as it is (its opener closes it)."""
    if cluster is None:
        yield None
    elif isinstance(cluster, (str, ClusterSpec)):
        with open_cluster(cluster, threads) as ex:
            yield ex
    else:
        yield cluster
