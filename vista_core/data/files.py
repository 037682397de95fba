"""Files in and out: atomic writes (a reader never sees a half-written result) and guarded reads.

Temporary files and folders are named ``.NAME.PID.*.tmp`` beside their target, so a run
killed half-way leaves something the next run of the same output recognises as stale
(its process is gone) and removes.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator


# ----------------------------------------------------------------------------- reading

def path_state(path: str | os.PathLike) -> str:
    """What is at ``path``: "missing", "file", "dir", "other" (FIFO, socket, device), "dangling"
    (a symbolic link to nothing) or "loop" (symbolic links that point at each other)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "dangling" if os.path.islink(path) else "missing"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "loop"
        if exc.errno == errno.ENOTDIR:
            return "missing"
        raise
    if stat.S_ISREG(st.st_mode):
        return "file"
    if stat.S_ISDIR(st.st_mode):
        return "dir"
    return "other"


_STATE_PROBLEMS = {"missing": "file is missing", "dangling": "a symbolic link to a file that does not exist",
                   "loop": "a loop of symbolic links", "dir": "a folder, not a file",
                   "other": "not a regular file (a FIFO, socket or device)"}


def read_bytes(path: str | os.PathLike, limit: int, error: Callable[[str], Exception]) -> bytes:
    """The contents of a regular file of at most ``limit`` bytes.

    Anything else is refused by raising ``error(message)``: a missing file, a dangling or
    looping symbolic link, a folder, a FIFO or device (which would block a plain read
    forever), an unreadable or too large file, a name with a NUL byte.
    """
    try:
        state = path_state(path)
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror}") from None
    except ValueError:  # a NUL byte or a character the file system cannot encode (os.stat refuses)
        raise error("not a usable file name") from None
    if state != "file":
        raise error(_STATE_PROBLEMS[state])
    try:
        # O_NONBLOCK: should the file be swapped for a FIFO after the check, open() still returns
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(_STATE_PROBLEMS["other"])
        if st.st_size > limit:
            raise error(f"{st.st_size} bytes, more than the {limit} bytes a file of this kind may have")
        chunks, size = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
            if size > limit:
                raise error(f"more than the {limit} bytes a file of this kind may have")
        return b"".join(chunks)
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)


# JSON files of the project are shallow (a few levels); deeper is not one of them
MAX_JSON_DEPTH = 32


def json_depth(value: Any) -> int:
    """How deeply lists and objects nest in a parsed JSON value (0 for a scalar)."""
    depth, stack = 0, [(value, 1)]
    while stack:  # iterative: a hostile value must not exhaust the recursion limit here
        v, d = stack.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            depth = max(depth, d)
            stack.extend((x, d + 1) for x in v)
    return depth


def parse_json(data: bytes | str, error: Callable[[str], Exception], max_depth: int = MAX_JSON_DEPTH) -> Any:
    """The JSON value in ``data`` (UTF-8); text that is not JSON, or nests deeper than ``max_depth``,
    is refused by raising ``error(message)``."""
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
    except UnicodeDecodeError as exc:
        raise error(f"not UTF-8 text (byte {exc.start})") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise error("JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"not valid JSON ({short(exc)})") from None
    if json_depth(value) > max_depth:
        raise error(f"JSON nested more than {max_depth} levels deep")
    return value


def read_json(path: str | os.PathLike, limit: int, error: Callable[[str], Exception],
              max_depth: int = MAX_JSON_DEPTH) -> Any:
    """The JSON value of a file of at most ``limit`` bytes; refusals as ``read_bytes`` and ``parse_json``."""
    return parse_json(read_bytes(path, limit, error), error, max_depth)


def json_matrix(value: Any, rows: int = 4, cols: int = 4) -> "list[list[float]] | None":
    """A JSON value read as a rows x cols nested list of finite numbers, or None when it is not one.

    Checked before any conversion, so ragged rows, strings, bools and huge integers are refused,
    not raised on."""
    if not (isinstance(value, list) and len(value) == rows
            and all(isinstance(r, list) and len(r) == cols for r in value)):
        return None
    out = []
    for row in value:
        vals = []
        for x in row:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                return None
            try:
                f = float(x)
            except OverflowError:  # an integer of hundreds of digits
                return None
            if f != f or f in (float("inf"), float("-inf")):
                return None
            vals.append(f)
        out.append(vals)
    return out


def lf_line_ends(text: str) -> str:
    """``text`` with CRLF (Windows) and lone CR (old Mac) line ends turned into LF."""
    return text.replace("\r\n", "\n").replace("\r", "\n")


def short(value: Any, limit: int = 80) -> str:
    """``str(value)`` on one line, cut short: an error message never prints a huge input."""
    text = " ".join(str(value).split())
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


# ----------------------------------------------------------------------------- writing

def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_TEMPORARY = re.compile(r"([0-9]+)\.[^.]+\.tmp|old-([0-9]+)")


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete temporaries of ``path`` left by processes that no longer run; returns what was removed."""
    path = Path(path)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    prefix = f".{path.name}."
    for p in entries:
        name = p.name
        if not name.startswith(prefix):
            continue
        # exactly the names the writers below make: ".NAME.PID.RANDOM.tmp" (mkstemp's random part has
        # no dot) or ".NAME.old-PID"; so ".NAME.9.PID.RANDOM.tmp", output "NAME.9"'s, is not taken
        found = _TEMPORARY.fullmatch(name[len(prefix):])
        if found is None:
            continue
        pid = int(found[1] or found[2])
        if pid == os.getpid() or _pid_alive(pid):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                p.unlink()
        removed.append(p)
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``path`` only when the block succeeds.

    Raises FileExistsError when ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists (use --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
