"""The match stage's folder: ``vista match`` writes it, the evaluation and the inspector read it.

::

    MATCH/
      match.json    runs, parameters, counts, time per pair (mean, std)
      pairs.npz     per pair: sub_a, sub_b, size |S|, score, T_ab (4x4), rpy_deg, pruned, seconds,
                    bounded; associations as landmark indices assoc_a/assoc_b with assoc_offsets
      submaps.npz   per map: window centres, members (flattened with offsets), inlier flags, window size

``load_match`` refuses (``SearchError`` naming the file) anything but a folder whose
match.json is a JSON object with ``run_a``/``run_b`` non-empty strings, ``params`` (if
present) a table ``vista_core.params.from_dict`` accepts and counts (if present) that agree
with the arrays; whose npz files hold exactly their arrays (``vista_core.data.npz``: dtype kinds,
shapes, sizes); and whose arrays agree: per map, submap offsets start at 0, grow by at
least one and end at the member count, members are strictly ascending within a submap
and index the map's inlier flags (one per landmark); per pair, sub_a/sub_b index the
submaps, |S| equals the association count, transforms and times are finite, and every
associated landmark is a member of the pair's submaps. ``check_against_maps`` adds that
the submaps were built on maps of the given sizes; whatever indexes maps with a match
calls it first.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_core.data.files import atomic_directory, atomic_write_bytes, atomic_write_text, read_json, short
from vista_core.mapping.runs import load_run
from vista_core.matching import submaps as submaps_mod
from vista_core.matching.pairs import PairSet
from vista_core.matching.search import Executor, SearchError, SearchResult, search
from vista_core.data.npz import Member, read_npz
from vista_core.params import VistaParams, check_recorded, to_dict

PAIR_KEYS = tuple(PairSet.__dataclass_fields__)
# written by older versions without these arrays; read as all-false
OPTIONAL_PAIR_KEYS = ("bounded", "filtered")
# match.json holds runs, parameters and counts: a few KiB
MAX_JSON_BYTES = 4 << 20
# a search of millions of pairs stays below this; a 1 GB member is refused unread
MAX_FILE_BYTES = 512 << 20
MAX_ARRAY_BYTES = 512 << 20
_INDEX, _FLOAT, _BOOL = "iu", "f", "b"
PAIR_MEMBERS = {"sub_a": Member(_INDEX, 1), "sub_b": Member(_INDEX, 1), "size": Member(_INDEX, 1),
                "score": Member(_FLOAT, 1), "T_ab": Member(_FLOAT, 3, (4, 4)), "rpy_deg": Member(_FLOAT, 2, (3,)),
                "pruned": Member(_BOOL, 1), "seconds": Member(_FLOAT, 1), "assoc_offsets": Member(_INDEX, 1),
                "assoc_a": Member(_INDEX, 1), "assoc_b": Member(_INDEX, 1),
                "bounded": Member(_BOOL, 1, optional=True), "filtered": Member(_BOOL, 1, optional=True)}
SUBMAP_MEMBERS = {"window_size": Member("fiu", 0),
                  **{f"{p}_{k}": m for p in "ab" for k, m in (("centers", Member(_FLOAT, 2, (2,))),
                                                            ("offsets", Member(_INDEX, 1)),
                                                            ("members", Member(_INDEX, 1)),
                                                            ("inliers", Member(_BOOL, 1)))}}


@dataclass(frozen=True)
class LoadedMatch(SearchResult):
    """A search result read from a MATCH folder, which it remembers for error messages."""

    folder: Path | None = None


def _submaps_arrays(s: submaps_mod.Submaps, prefix: str) -> dict:
    lengths = np.array([len(m) for m in s.members], np.int64)
    return {f"{prefix}_centers": s.centers, f"{prefix}_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            f"{prefix}_members": np.concatenate(s.members).astype(np.int64) if s.members else np.zeros(0, np.int64),
            f"{prefix}_inliers": s.inliers}


def save_match(result: SearchResult, out: str | os.PathLike, extra: dict, overwrite: bool = False) -> None:
    """Write MATCH (whole or not at all); ``extra`` joins match.json (runs, parameters, method)."""
    with atomic_directory(out, overwrite) as tmp:
        buf = io.BytesIO()
        np.savez_compressed(buf, **result.pairs.arrays())
        atomic_write_bytes(tmp / "pairs.npz", buf.getvalue())
        buf = io.BytesIO()
        np.savez_compressed(buf, window_size=np.array(result.submaps_a.window_size),
                            **_submaps_arrays(result.submaps_a, "a"), **_submaps_arrays(result.submaps_b, "b"))
        atomic_write_bytes(tmp / "submaps.npz", buf.getvalue())
        atomic_write_text(tmp / "match.json", json.dumps({**extra, **result.info}, indent=2) + "\n")


def _check_info(info: object, where: Path) -> dict:
    """match.json's content, if it is an object naming two runs with usable parameters."""
    if not isinstance(info, dict):
        raise SearchError(f"{where}: not a JSON object")
    for key in ("run_a", "run_b"):
        v = info.get(key)
        if not isinstance(v, str) or not v or "\0" in v:
            raise SearchError(f"{where}: {key} must be the path of a run folder, got {short(repr(v), 60)}")
    check_recorded(info, lambda msg: SearchError(f"{where}: {msg}"))
    return info


def _submaps(arrays: dict[str, np.ndarray], prefix: str, where: Path) -> submaps_mod.Submaps:
    """Map ``prefix``'s submaps, if its arrays agree (see the module docstring)."""
    def fail(msg: str) -> SearchError:
        return SearchError(f"{where}: map {prefix.upper()}: {msg}")

    centers, off = arrays[f"{prefix}_centers"], arrays[f"{prefix}_offsets"]
    mem, inl = arrays[f"{prefix}_members"], arrays[f"{prefix}_inliers"]
    if len(off) != len(centers) + 1 or off[0] != 0 or off[-1] != len(mem):
        raise fail(f"{len(off)} member offsets for {len(centers)} submaps of {len(mem)} members")
    if np.any(off[1:] <= off[:-1]):
        raise fail("member offsets do not grow by at least one per submap")
    if not np.all(np.isfinite(centers)):
        raise fail("non-finite window centres")
    if len(mem) and mem.max() >= len(inl):
        raise fail(f"member {int(mem.max())} beyond the {len(inl)} landmarks of the inlier flags")
    if np.any(mem < 0):
        raise fail("negative members")
    off, mem = off.astype(np.int64), mem.astype(np.int64)
    start = np.zeros(len(mem), bool)
    start[off[:-1]] = True
    if np.any((np.diff(mem) <= 0) & ~start[1:]):
        raise fail("members are not strictly ascending within a submap")
    w = float(arrays["window_size"])
    if not np.isfinite(w) or w <= 0:
        raise SearchError(f"{where}: window_size must be a positive number, got {w}")
    members = tuple(np.split(mem, off[1:-1])) if len(centers) else ()  # np.split always gives one piece
    return submaps_mod.Submaps(centers, members, w, inl)


def _membership(assoc: np.ndarray, sub: np.ndarray, size: np.ndarray, s: submaps_mod.Submaps) -> np.ndarray:
    """Per association row: is its landmark a member of its pair's submap?"""
    n = len(s.inliers)
    lengths = np.array([len(m) for m in s.members], np.int64)
    # (submap, landmark) as one sorted key: members ascend within a submap, submaps in order
    keys = np.repeat(np.arange(len(s), dtype=np.int64), lengths) * n + np.concatenate(s.members or (np.zeros(0, np.int64),))
    want = np.repeat(sub, size) * n + assoc
    pos = np.minimum(np.searchsorted(keys, want), max(len(keys) - 1, 0))
    return (keys[pos] == want) if len(keys) else np.zeros(len(want), bool)


def _pairs(arrays: dict[str, np.ndarray], sa: submaps_mod.Submaps, sb: submaps_mod.Submaps, where: Path) -> PairSet:
    """The pairs, if their arrays agree with each other and with the submaps (see the module docstring)."""
    def fail(msg: str) -> SearchError:
        return SearchError(f"{where}: {msg}")

    n = len(arrays["size"])
    for key in OPTIONAL_PAIR_KEYS:
        arrays.setdefault(key, np.zeros(n, bool))
    short_ones = [k for k in PAIR_KEYS if k not in ("assoc_offsets", "assoc_a", "assoc_b") and len(arrays[k]) != n]
    if short_ones:
        raise fail(f"arrays disagree in length ({short_ones[0]} has {len(arrays[short_ones[0]])}, size {n})")
    off, size = arrays["assoc_offsets"], arrays["size"]
    if len(off) != n + 1 or off[0] != 0 or off[-1] != len(arrays["assoc_a"]) or \
            len(arrays["assoc_a"]) != len(arrays["assoc_b"]):
        raise fail("arrays disagree in length (association offsets and associations)")
    if np.any(off[1:] < off[:-1]) or np.any(np.diff(off.astype(np.int64)) != size):
        raise fail("association offsets do not follow the pairs' |S|")
    for key, s in (("sub_a", sa), ("sub_b", sb)):
        sub = arrays[key]
        if n and (sub.min() < 0 or sub.max() >= len(s)):
            bad = int(sub.min() if sub.min() < 0 else sub.max())
            raise fail(f"{key} names submap {bad}, submaps.npz has {len(s)}")
    if not np.all(np.isfinite(arrays["T_ab"])):
        raise fail("non-finite transforms")
    if np.any(np.isinf(arrays["score"])) or np.any(np.isinf(arrays["rpy_deg"])):
        raise fail("infinite scores or angles")
    if not np.all(np.isfinite(arrays["seconds"])) or np.any(arrays["seconds"] < 0):
        raise fail("times per pair must be finite and >= 0")
    size, sub_a, sub_b = (arrays[k].astype(np.int64) for k in ("size", "sub_a", "sub_b"))
    for key, sub, s in (("assoc_a", sub_a, sa), ("assoc_b", sub_b, sb)):
        assoc = arrays[key]
        if len(assoc) and (assoc.min() < 0 or assoc.max() >= len(s.inliers)):
            raise fail(f"{key} names landmarks outside the map (0 to {len(s.inliers) - 1})")
        inside = _membership(assoc.astype(np.int64), sub, size, s)
        if not np.all(inside):
            raise fail(f"{key}: landmark {int(assoc[~inside][0])} is not in its pair's submap")
    ints = {k: arrays[k].astype(np.int64) for k in ("sub_a", "sub_b", "size", "assoc_offsets", "assoc_a", "assoc_b")}
    return PairSet(**{**arrays, **ints})


def load_match(path: str | os.PathLike) -> LoadedMatch:
    """Read MATCH, after the checks of the module docstring; anything else is a SearchError naming the file."""
    path = Path(path)
    if not path.is_dir():
        raise SearchError(f"{path}: not a folder (a MATCH folder is written by `vista match`)")
    where = path / "match.json"
    info = _check_info(read_json(where, MAX_JSON_BYTES, lambda msg: SearchError(f"{where}: {msg}")), where)
    files = {}
    for name, members in (("submaps.npz", SUBMAP_MEMBERS), ("pairs.npz", PAIR_MEMBERS)):
        f = path / name
        files[name] = read_npz(f, members, lambda msg, f=f: SearchError(f"{f}: {msg}"), MAX_FILE_BYTES, MAX_ARRAY_BYTES)
    sa = _submaps(files["submaps.npz"], "a", path / "submaps.npz")
    sb = _submaps(files["submaps.npz"], "b", path / "submaps.npz")
    pairs = _pairs(files["pairs.npz"], sa, sb, path / "pairs.npz")
    for key, value in (("n_pairs", len(pairs)), ("submaps_a", len(sa)), ("submaps_b", len(sb))):
        if key in info and info[key] != value:
            raise SearchError(f"{where}: {key} is {short(repr(info[key]), 40)}, the npz files hold {value}")
    return LoadedMatch(pairs, sa, sb, info, path)


def check_against_maps(match: SearchResult, n_landmarks_a: int, n_landmarks_b: int) -> None:
    """Raise SearchError unless ``match`` was made on maps of these sizes (its indices then fit them)."""
    where = match.folder / "submaps.npz" if isinstance(match, LoadedMatch) and match.folder else "match"
    for name, s, n in (("A", match.submaps_a, n_landmarks_a), ("B", match.submaps_b, n_landmarks_b)):
        if len(s.inliers) != n:
            raise SearchError(f"{where}: made for a map {name} of {len(s.inliers)} landmarks, this map {name} has "
                              f"{n} (the match was made from other runs)")
        members = np.concatenate(s.members) if s.members else np.zeros(0, np.int64)
        top = int(members.max()) if len(members) else -1
        if top >= n:
            raise SearchError(f"{where}: submaps of map {name} name landmark {top}, the map has {n}")


def search_runs(a, b, params: VistaParams, workers: int = 0, progress: bool | str = False,
                cluster: Executor | None = None,
                submaps: tuple[submaps_mod.Submaps, submaps_mod.Submaps] | None = None) -> SearchResult:
    """Search two loaded runs (``mapping.runs.load_run``) over their window submaps, or over ``submaps`` (A's, B's)."""
    if submaps is None:
        submaps = (submaps_mod.build(a.map.mu, params.submaps, a.camera_tilt_deg, a.map.sigma_max),
                   submaps_mod.build(b.map.mu, params.submaps, b.camera_tilt_deg, b.map.sigma_max))
    return search(a.map.mu, b.map.mu, *submaps, params, workers, progress, sizes=(a.map.sizes, b.map.sizes),
                  cluster=cluster)


def save_run_match(result: SearchResult, run_a: str | os.PathLike, run_b: str | os.PathLike, params: VistaParams,
                   out: str | os.PathLike, overwrite: bool = False, extra: dict | None = None) -> dict:
    """Write MATCH for a search of RUN_A x RUN_B made with ``params``; returns match.json's content.

    ``extra`` joins match.json after the runs and the parameters (e.g. an experiment's method)."""
    info = {"run_a": str(Path(run_a).resolve()), "run_b": str(Path(run_b).resolve()), "params": to_dict(params),
            **(extra or {})}
    save_match(result, out, info, overwrite)
    return {**info, **result.info}


def run_match(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
              overwrite: bool = False, workers: int = 0, progress: bool = True,
              cluster: Executor | None = None) -> dict:
    """``vista match``: search RUN_A x RUN_B, write MATCH; returns match.json's content.

    ``cluster``: where the pairs run: None (``workers`` threads here) or an open executor
    (``vista_core.runtime.cluster.open_cluster``; its opener closes it).
    """
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    a, b = load_run(run_a), load_run(run_b)
    need = params.submaps.min_landmarks
    for name, r in (("A", a), ("B", b)):
        if len(r.map) < need:
            raise SearchError(f"{r.root / 'map.vmap'}: map {name} has {len(r.map)} landmarks, fewer than the "
                              f"{need} a submap needs")
    label = f"matching {a.root.name} x {b.root.name}" if progress else False
    res = search_runs(a, b, params, workers, label, cluster)
    return save_run_match(res, run_a, run_b, params, out, overwrite)
