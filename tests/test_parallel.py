"""The process pool: same results as in-process, and no hang or stray process when a worker
or the parent dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests import pool_jobs
from vista_core.errors import VistaError
from vista_core.runtime.parallel import WorkerDied, imap, parallel_map

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to see processes end")


def _gone(pid: int) -> bool:
    """True once ``pid`` has ended (a zombie waiting to be reaped counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def _wait_for(predicate, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def _pids(folder: Path) -> set[int]:
    return {int(p.stem) for p in folder.glob("*.pid")}


def _within(seconds: float, call):
    """``call()``'s result or exception, failing the test instead of hanging when it takes longer."""
    box: dict = {}

    def run() -> None:
        try:
            box["value"] = call()
        except BaseException as exc:  # handed to the test thread, which re-raises it
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t0 = time.monotonic()
    t.start()
    t.join(seconds)
    if t.is_alive():
        pytest.fail(f"still running after {seconds} s: the pool hangs")
    if "error" in box:
        raise box["error"]
    return box["value"], time.monotonic() - t0


@pytest.mark.parametrize("ordered", [True, False])
def test_pool_gives_the_in_process_results(ordered):
    jobs = list(range(23))
    out = list(imap(pool_jobs.scaled, jobs, 3, workers=2, min_jobs=1, chunksize=2, ordered=ordered))
    assert sorted(out) == [(j, 3 * j) for j in jobs]
    if ordered:
        assert out == [(j, 3 * j) for j in jobs]
    else:  # the first chunks sleep longest: later ones overtake them
        assert out != sorted(out)
    assert list(imap(pool_jobs.scaled, jobs, 3, workers=1)) == [(j, 3 * j) for j in jobs]


def test_an_exception_in_a_job_reaches_the_caller_as_raised():
    with pytest.raises(KeyError, match="job 5"):
        parallel_map(pool_jobs.fail_on, list(range(12)), 5, workers=2, min_jobs=1, chunksize=1)


def test_a_worker_killed_mid_stage_is_a_clear_error_not_a_hang():
    with pytest.raises(WorkerDied) as info:
        _within(60, lambda: parallel_map(pool_jobs.die_on, list(range(40)), 7, workers=2, min_jobs=1,
                                         chunksize=1, progress="test stage"))
    message = str(info.value)
    assert isinstance(info.value, VistaError)
    assert message.startswith("test stage (tests.pool_jobs.die_on): a worker process died (killed by SIGKILL)")
    assert "\n" not in message


def test_a_dead_worker_is_reported_within_seconds():
    t0 = time.monotonic()
    with pytest.raises(WorkerDied, match=r"tests\.pool_jobs\.die_on: .*killed by SIGKILL"):
        _within(60, lambda: list(imap(pool_jobs.die_on, list(range(40)), 0, workers=2, min_jobs=1, chunksize=1)))
    # job 0 dies at once: what remains is spawning the workers and noticing the death
    assert time.monotonic() - t0 < 15


def test_a_worker_that_cannot_start_is_a_clear_error_not_a_hang():
    with pytest.raises(WorkerDied, match=r"a worker process died \(exit status 3\) .*the worker's own error output"):
        _within(60, lambda: parallel_map(pool_jobs.scaled, list(range(10)), 1, workers=2, min_jobs=1,
                                         setup=pool_jobs.exit_at_start))


def test_a_consumer_that_stops_early_leaves_no_worker_running(tmp_path):
    it = imap(pool_jobs.first_fast, list(range(8)), str(tmp_path), workers=2, min_jobs=1, chunksize=1)
    assert next(it) == 0
    assert _wait_for(lambda: len(_pids(tmp_path)) == 2, 30), "the second worker did not start"
    pids = _pids(tmp_path)
    t0 = time.monotonic()
    it.close()  # as a break out of the loop, or Ctrl+C, would: nobody reads the slow jobs
    assert time.monotonic() - t0 < 5
    assert _wait_for(lambda: all(_gone(p) for p in pids), 2), "workers outlived their pool"


def test_workers_end_with_a_killed_parent_and_print_nothing(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", "import sys; from tests.pool_jobs import run_parent; "
                               "run_parent(sys.argv[1])", str(tmp_path)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert _wait_for(lambda: len(_pids(tmp_path)) == 2, 60), "the pool's workers did not start"
        pids = _pids(tmp_path)
        os.kill(parent.pid, signal.SIGKILL)
        t0 = time.monotonic()
        assert _wait_for(lambda: all(_gone(p) for p in pids), 2), \
            f"workers still running {time.monotonic() - t0:.1f} s after their parent was killed"
        # the workers wrote to the parent's stderr; it reaches its end once every holder is gone
        _, err = parent.communicate(timeout=10)
    finally:
        parent.kill()
        parent.wait()
    assert parent.returncode == -signal.SIGKILL
    assert b"Traceback" not in err and b"Error" not in err, err.decode(errors="replace")
