"""Job functions for the pool tests: importable by spawned workers without pytest."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def scaled(factor: int, job: int) -> tuple[int, int]:
    """(job, factor * job), slow enough on early jobs that unordered results come out of order."""
    if job < 4:
        time.sleep(0.05 * (4 - job))
    return job, factor * job


def die_on(target: int, job: int) -> int:
    """Kill this worker the way a segfault in native code would end it: no Python cleanup."""
    if job == target:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.01)
    return job


def exit_at_start() -> None:
    """A worker setup that ends its process, as a worker that cannot start does."""
    os._exit(3)


def fail_on(target: int, job: int) -> int:
    if job == target:
        raise KeyError(f"job {job}")
    return job


def note_and_sleep(folder: str, job: int) -> int:
    """Leave this worker's pid in ``folder``, then take far longer than any test waits."""
    (Path(folder) / f"{os.getpid()}.pid").write_text(str(job))
    time.sleep(120)
    return job


def first_fast(folder: str, job: int) -> int:
    """Job 0 at once, every other one as slowly as ``note_and_sleep``."""
    (Path(folder) / f"{os.getpid()}.pid").write_text(str(job))
    if job:
        time.sleep(120)
    return job


def run_parent(folder: str) -> None:
    """A parent for the parent-death test: a pool of two workers on slow jobs."""
    from vista_core.runtime.parallel import parallel_map
    parallel_map(note_and_sleep, list(range(8)), folder, workers=2, min_jobs=1, chunksize=1)
