"""One way to run a stage's jobs: a spawned process pool on all cores, or in-process when small.

A stage hands over a module-level function ``work(shared, job)``, its jobs, and one ``shared``
object (the large arrays every job reads). ``shared`` goes to each worker once, when the
worker starts, not with every job; no stage keeps worker globals of its own.

A worker that dies (a crash in native code such as OpenCV, the out-of-memory killer) stops
the stage with ``WorkerDied`` naming it, instead of leaving the parent waiting forever; the
workers of a parent that dies end with it.
"""

from __future__ import annotations

import collections
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator, Sequence

from vista_core.errors import VistaError
from vista_core.runtime.progress import bar as make_bar


class WorkerDied(VistaError):
    """A pool worker ended abruptly while the stage ran; the message names the stage and how it ended."""


# the ``shared`` object of the pool this worker belongs to (set once per worker process)
_SHARED: list[Any] = [None]


def _die_with_parent(parent: int) -> None:
    """End this worker quietly as soon as the process that started it is gone.

    Without it, workers of a killed parent run on for seconds and print BrokenPipeError
    tracebacks. Linux gets the kernel's parent-death signal; elsewhere a thread polls.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(0)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="vista-parent-watch", daemon=True).start()


def _worker_init(parent: int, shared: Any, setup: Callable[[], None] | None) -> None:
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C is the parent's to handle
    _SHARED[0] = shared
    if setup is not None:
        setup()


def _call_chunk(work: Callable[[Any, Any], Any], chunk: list) -> list:
    return [work(_SHARED[0], job) for job in chunk]


def worker_count(workers: int = 0) -> int:
    """``workers``, or every core when 0."""
    return workers if workers > 0 else (os.cpu_count() or 1)


def _stage_name(work: Callable, stage: str | None) -> str:
    where = f"{getattr(work, '__module__', '?')}.{getattr(work, '__qualname__', repr(work))}"
    return f"{stage} ({where})" if stage else where


def _how_they_ended(processes: Sequence[mp.process.BaseProcess]) -> str:
    """How the pool's workers ended, e.g. "killed by SIGKILL" (call once they are joined)."""
    codes = {p.exitcode for p in processes} - {None, 0}
    # once one worker is dead the executor terminates the others: SIGTERM is theirs, not the cause
    if codes - {-signal.SIGTERM}:
        codes -= {-signal.SIGTERM}
    how = []
    for code in sorted(codes):
        if code < 0:
            try:
                how.append(f"killed by {signal.Signals(-code).name}")
            except ValueError:
                how.append(f"killed by signal {-code}")
        else:
            how.append(f"exit status {code}")
    return ", ".join(how) or "ended abruptly"


def _pooled(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any, workers: int, size: int,
            ordered: bool, setup: Callable[[], None] | None, stage: str | None) -> Iterator[Any]:
    """``work(shared, job)`` for every job on a spawned pool of ``workers``, in chunks of ``size``."""
    n = len(jobs)
    chunks = ([jobs[k] for k in range(i, min(i + size, n))] for i in range(0, n, size))
    pool = ProcessPoolExecutor(workers, mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(), shared, setup))
    # every worker the pool started, to say how one died (the executor keeps them in a private
    # dict; without it the message only lacks the signal)
    processes: dict[int, mp.process.BaseProcess] = {}
    # chunks in flight: every worker stays busy, yet results wait for a slow consumer in bounded number
    window = 4 * workers
    pending: collections.deque[Future] = collections.deque()
    finished = False

    def submit_more() -> None:
        while len(pending) < window:
            chunk = next(chunks, None)
            if chunk is None:
                return
            pending.append(pool.submit(_call_chunk, work, chunk))
            processes.update(getattr(pool, "_processes", None) or {})

    try:
        submit_more()
        while pending:
            if ordered:
                done = [pending.popleft()]
            else:
                ready, _ = wait(pending, return_when=FIRST_COMPLETED)
                done = [f for f in pending if f in ready]  # in submission order
                for f in done:
                    pending.remove(f)
            for f in done:
                results = f.result()
                submit_more()
                yield from results
        finished = True
    except BrokenProcessPool:
        pool.shutdown(wait=True, cancel_futures=True)
        how = _how_they_ended(list(processes.values()))
        why = ("a crash in native code or the out-of-memory killer ends a worker so" if "killed" in how
               else "the worker's own error output says why")
        raise WorkerDied(f"{_stage_name(work, stage)}: a worker process died ({how}) while running the "
                         f"stage's jobs; the stage was stopped ({why})") from None
    finally:
        if not finished:
            # an error, Ctrl+C or a consumer that stopped early: do not wait for jobs nobody will read
            for p in processes.values():
                if p.is_alive():
                    p.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


def _imap(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any, workers: int, min_jobs: int,
          chunksize: int | None, ordered: bool, setup: Callable[[], None] | None, stage: str | None
          ) -> Iterator[Any]:
    workers = worker_count(workers)
    if workers > 1 and len(jobs) >= min_jobs:
        size = chunksize or max(1, min(64, len(jobs) // (8 * workers)))
        yield from _pooled(work, jobs, shared, workers, size, ordered, setup, stage)
    else:
        for j in jobs:
            yield work(shared, j)


def imap(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any = None, workers: int = 0,
         min_jobs: int = 64, chunksize: int | None = None, ordered: bool = True,
         setup: Callable[[], None] | None = None) -> Iterator[Any]:
    """``work(shared, job)`` for every job, yielded as they finish (in job order when ``ordered``).

    Spawned, not forked: forking a process whose libraries hold thread pools can deadlock.
    Runs in-process when there is one worker or fewer than ``min_jobs`` jobs. ``setup``
    runs once in every pool worker before its first job (e.g. to set library thread counts);
    not in this process. A worker that dies raises ``WorkerDied``; an exception of ``work``
    is raised here as it was raised there.
    """
    return _imap(work, jobs, shared, workers, min_jobs, chunksize, ordered, setup, None)


def parallel_map(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any = None, workers: int = 0,
                 min_jobs: int = 64, chunksize: int | None = None, progress: str | None = None,
                 unit: str = "job", setup: Callable[[], None] | None = None) -> list:
    """``[work(shared, j) for j in jobs]`` on a pool (see ``imap``); ``progress`` names a progress bar
    (and the stage, should a worker die)."""
    bar = None
    if progress:
        bar = make_bar(len(jobs), progress, unit)
    out = []
    try:
        for r in _imap(work, jobs, shared, workers, min_jobs, chunksize, True, setup, progress):
            out.append(r)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()
    return out
