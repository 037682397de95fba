"""One way to run a stage's jobs: a spawned process pool on all cores, or in-process when small.

A stage hands over a module-level function ``work(shared, job)``, its jobs, and one ``shared``
object (the large arrays every job reads). ``shared`` goes to each worker once, when the
worker starts, not with every job; no stage keeps worker globals of its own.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
from typing import Any, Callable, Iterator, Sequence

# the ``shared`` object of the pool this worker belongs to (set once per worker process)
_SHARED: list[Any] = [None]


def _die_with_parent(parent: int) -> None:
    """End this worker quietly as soon as the process that started it is gone.

    Without it, workers of a killed parent run on for seconds and print BrokenPipeError
    tracebacks. Linux gets the kernel's parent-death signal; elsewhere a thread polls.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(0)

    def watch() -> None:
        import time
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


def _call(item: tuple[Callable[[Any, Any], Any], Any]) -> Any:
    work, job = item
    return work(_SHARED[0], job)


def worker_count(workers: int = 0) -> int:
    """``workers``, or every core when 0."""
    return workers if workers > 0 else (os.cpu_count() or 1)


def imap(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any = None, workers: int = 0,
         min_jobs: int = 64, chunksize: int | None = None, ordered: bool = True,
         setup: Callable[[], None] | None = None) -> Iterator[Any]:
    """``work(shared, job)`` for every job, yielded as they finish (in job order when ``ordered``).

    Spawned, not forked: forking a process whose libraries hold thread pools can deadlock.
    Runs in-process when there is one worker or fewer than ``min_jobs`` jobs. ``setup``
    runs once in every pool worker before its first job (e.g. to set library thread counts);
    not in this process.
    """
    workers = worker_count(workers)
    if workers > 1 and len(jobs) >= min_jobs:
        size = chunksize or max(1, min(64, len(jobs) // (8 * workers)))
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, _worker_init, (os.getpid(), shared, setup)) as pool:
            items = ((work, j) for j in jobs)
            it = pool.imap(_call, items, chunksize=size) if ordered else pool.imap_unordered(_call, items, chunksize=size)
            yield from it
    else:
        for j in jobs:
            yield work(shared, j)


def parallel_map(work: Callable[[Any, Any], Any], jobs: Sequence, shared: Any = None, workers: int = 0,
                 min_jobs: int = 64, chunksize: int | None = None, progress: str | None = None,
                 unit: str = "job", setup: Callable[[], None] | None = None) -> list:
    """``[work(shared, j) for j in jobs]`` on a pool (see ``imap``); ``progress`` names a progress bar."""
    bar = None
    if progress:
        from vista_core.progress import bar as make_bar
        bar = make_bar(len(jobs), progress, unit)
    out = []
    try:
        for r in imap(work, jobs, shared, workers, min_jobs, chunksize, setup=setup):
            out.append(r)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()
    return out
