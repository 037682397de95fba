"""The match stage's folder: ``vista match`` writes it, the evaluation and the inspector read it.

::

    MATCH/
      match.json    runs, parameters, counts, time per pair (mean, std)
      pairs.npz     per pair: sub_a, sub_b, size |S|, score, T_ab (4x4), rpy_deg, pruned, seconds,
                    bounded; associations as landmark indices assoc_a/assoc_b with assoc_offsets
      submaps.npz   per map: window centres, members (flattened with offsets), inlier flags, window size
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from vista_core.matching import submaps as submaps_mod
from vista_core.matching.pairs import PairSet
from vista_core.matching.search import SearchError, SearchResult, search
from vista_core.params import VistaParams, to_dict

PAIR_KEYS = tuple(PairSet.__dataclass_fields__)
# written by older versions without these arrays; read as all-false
OPTIONAL_PAIR_KEYS = ("bounded", "filtered")


def _submaps_arrays(s: submaps_mod.Submaps, prefix: str) -> dict:
    lengths = np.array([len(m) for m in s.members], np.int64)
    return {f"{prefix}_centers": s.centers, f"{prefix}_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            f"{prefix}_members": np.concatenate(s.members).astype(np.int64) if s.members else np.zeros(0, np.int64),
            f"{prefix}_inliers": s.inliers}


def _submaps_from(z, prefix: str, window: float) -> submaps_mod.Submaps:
    off, mem = z[f"{prefix}_offsets"], z[f"{prefix}_members"]
    members = tuple(mem[off[k]:off[k + 1]] for k in range(len(off) - 1))
    return submaps_mod.Submaps(z[f"{prefix}_centers"], members, window, z[f"{prefix}_inliers"])


def save_match(result: SearchResult, out: str | os.PathLike, extra: dict, overwrite: bool = False) -> None:
    """Write MATCH (whole or not at all); ``extra`` joins match.json (runs, parameters, method)."""
    from vista_core.io_utils import atomic_directory, atomic_write_bytes, atomic_write_text
    with atomic_directory(out, overwrite) as tmp:
        buf = io.BytesIO()
        np.savez_compressed(buf, **result.pairs.arrays())
        atomic_write_bytes(tmp / "pairs.npz", buf.getvalue())
        buf = io.BytesIO()
        np.savez_compressed(buf, window_size=np.array(result.submaps_a.window_size),
                            **_submaps_arrays(result.submaps_a, "a"), **_submaps_arrays(result.submaps_b, "b"))
        atomic_write_bytes(tmp / "submaps.npz", buf.getvalue())
        atomic_write_text(tmp / "match.json", json.dumps({**extra, **result.info}, indent=2) + "\n")


def load_match(path: str | os.PathLike) -> SearchResult:
    """Read MATCH; a missing or damaged file is a SearchError naming it."""
    path = Path(path)
    try:
        info = json.loads((path / "match.json").read_text(encoding="utf-8"))
        with np.load(path / "pairs.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in PAIR_KEYS if k in z or k not in OPTIONAL_PAIR_KEYS}
        with np.load(path / "submaps.npz", allow_pickle=False) as z:
            w = float(z["window_size"])
            sa, sb = _submaps_from(z, "a", w), _submaps_from(z, "b", w)
    except FileNotFoundError as exc:
        raise SearchError(f"{exc.filename}: missing (is {path} a folder made by `vista match`?)") from None
    except (KeyError, ValueError, OSError) as exc:
        raise SearchError(f"{path}: damaged match files ({exc})") from None
    n = len(arrays["size"])
    for key in OPTIONAL_PAIR_KEYS:
        arrays.setdefault(key, np.zeros(n, bool))
    if any(len(arrays[k]) != n for k in ("sub_a", "sub_b", "score", "T_ab", "pruned")) or \
            arrays["assoc_offsets"][-1] != len(arrays["assoc_a"]):
        raise SearchError(f"{path / 'pairs.npz'}: arrays disagree in length")
    return SearchResult(PairSet(**arrays), sa, sb, info)


def run_match(run_a: str | os.PathLike, run_b: str | os.PathLike, out: str | os.PathLike, params: VistaParams,
              overwrite: bool = False, workers: int = 0, progress: bool = True) -> dict:
    """``vista match``: search RUN_A x RUN_B, write MATCH; returns match.json's content."""
    from vista_core.mapping.runs import load_run
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (use --overwrite to replace it)")
    a, b = load_run(run_a), load_run(run_b)
    need = params.submaps.min_landmarks
    for name, r in (("A", a), ("B", b)):
        if len(r.map) < need:
            raise SearchError(f"{r.root / 'map.vmap'}: map {name} has {len(r.map)} landmarks, fewer than the "
                              f"{need} a submap needs")
    sa = submaps_mod.build(a.map.mu, params.submaps, a.camera_tilt_deg)
    sb = submaps_mod.build(b.map.mu, params.submaps, b.camera_tilt_deg)
    res = search(a.map.mu, b.map.mu, sa, sb, params, workers, progress)
    extra = {"run_a": str(Path(run_a).resolve()), "run_b": str(Path(run_b).resolve()), "params": to_dict(params)}
    save_match(res, out, extra, overwrite)
    return {**extra, **res.info}
