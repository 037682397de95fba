"""One way to run a stage's jobs: a spawned process pool on all cores, or in-process when small."""

from __future__ import annotations

import multiprocessing as mp
import os
from typing import Any, Callable, Sequence


def parallel_map(work: Callable[[Any], Any], jobs: Sequence, init: Callable[..., None], initargs: tuple,
                 workers: int = 0, min_jobs: int = 64, chunksize: int | None = None,
                 progress: str | None = None, unit: str = "job") -> list:
    """``[work(j) for j in jobs]`` in order, after ``init(*initargs)`` in every process.

    Spawned, not forked: forking a process whose libraries hold thread pools can deadlock.
    Runs in-process when there is one worker or fewer than ``min_jobs`` jobs. ``progress``
    names a progress bar.
    """
    workers = workers or os.cpu_count() or 1
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc=progress, unit=unit, leave=False)
    out = []
    try:
        if workers > 1 and len(jobs) >= min_jobs:
            size = chunksize or max(1, min(64, len(jobs) // (8 * workers)))
            with mp.get_context("spawn").Pool(workers, init, initargs) as pool:
                for r in pool.imap(work, jobs, chunksize=size):
                    out.append(r)
                    if bar:
                        bar.update()
        else:
            init(*initargs)
            for j in jobs:
                out.append(work(j))
                if bar:
                    bar.update()
    finally:
        if bar:
            bar.close()
    return out
