"""Fuzzing the loaders: mutated files must load or be refused with a VistaError naming them.

Fixed seed, fixed case counts, in-process. Every file kind starts from a small valid file
made here by hand (no simulation); mutations are byte-level (bit flips, overwrites,
truncations, insertions, deletions, duplications) and structure-aware (map records and
headers behind a recomputed CRC, npy members re-zipped with honest CRCs, JSON/YAML/TOML
values replaced by hostile ones), so the semantic checks are reached, not only the
checksums. Anything but success or a VistaError fails the test, with the case to replay.
"""

from __future__ import annotations

import io
import json
import random
import shutil
import struct
import time
import traceback
import zlib
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from tests.forge import deflate, raw_zip
from vista_core import params as P
from vista_core.errors import VistaError
from vista_core.frontend import tracks as T
from vista_core.mapping import landmark_map as LM
from vista_core.mapping.runs import load_run
from vista_core.matching import submaps as SM
from vista_core.matching.match_files import check_against_maps, load_match, save_match
from vista_core.matching.pairs import PairResult, PairSet
from vista_core.matching.search import SearchResult

SEED = 20240611
CASES = 600             # per file kind
BUDGET_S = 3.0          # per file kind; the eight kinds stay under 30 s
N_LANDMARKS = 40
FRAMES = 50


# ----------------------------------------------------------------------------- valid seeds

def _map(n: int = N_LANDMARKS) -> LM.LandmarkMap:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(n, 3, 3)) * 0.05
    first = rng.integers(0, 25, n)
    return LM.LandmarkMap(np.arange(1, n + 1, dtype=np.uint32), rng.uniform(-3, 3, (n, 3)),
                          a @ np.swapaxes(a, 1, 2) + 1e-4 * np.eye(3), rng.integers(3, 20, n), np.arange(n) + 1,
                          first, first + rng.integers(0, 25, n), {"sequence": "/seq", "camera_tilt_deg": 12.5})


def _tracks() -> T.Tracks:
    rng = np.random.default_rng(2)
    track = np.repeat(np.arange(1, 13), 4)
    frame = np.concatenate([np.sort(rng.choice(FRAMES, 4, replace=False)) for _ in range(12)])
    return T.from_detections(track, frame, rng.uniform(0, 400, (len(track), 2)), rng.integers(5, 900, len(track)),
                             {t: t + 100 for t in range(1, 13)},
                             {"tracker": "groundtruth", "frames": FRAMES, "width": 640, "height": 480})


def _match(m: LM.LandmarkMap) -> SearchResult:
    prm = P.VistaParams().replace(submaps={"window_size": 3.0, "window_step": 1.5, "max_landmarks": 12,
                                           "min_landmarks": 3})
    s = SM.build(m.mu, prm.submaps)
    rng = np.random.default_rng(3)
    pairs = [(i, j) for i in range(len(s)) for j in range(len(s))][:12]
    results = []
    for i, j in pairs:
        k = int(rng.integers(0, 1 + min(len(s.members[i]), len(s.members[j]))))
        assoc = np.stack([rng.permutation(len(s.members[i]))[:k], rng.permutation(len(s.members[j]))[:k]], 1)
        results.append(PairResult(k, float(rng.uniform(0, 5)), np.eye(4), np.array([0.5, -0.2, 30.0]) if k >= 3
                                  else np.full(3, np.nan), k < 3, 0.001, assoc.reshape(-1, 2), k < 2))
    ps = PairSet.from_results([p[0] for p in pairs], [p[1] for p in pairs], results, s.members, s.members)
    info = {"n_pairs": len(ps), "submaps_a": len(s), "submaps_b": len(s)}
    return SearchResult(ps, s, s, info)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, Path | bytes]:
    """Valid files of every kind; a run folder and a match folder built on the same map."""
    root = tmp_path_factory.mktemp("fuzz")
    m = _map()
    run = root / "run"
    run.mkdir()
    LM.save(m, run / "map.vmap")
    T.save(_tracks(), run / "tracks.npz")
    (run / "run.json").write_text(json.dumps({"sequence": "/seq", "tracker": "groundtruth", "frames": FRAMES,
                                              "camera_tilt_deg": 12.5, "map_bytes": 2500,
                                              "params": P.to_dict(P.VistaParams())}, indent=2))
    save_match(_match(m), root / "match", {"run_a": str(run), "run_b": str(run), "params": P.to_dict(P.VistaParams())})
    P.save(P.VistaParams(), root / "p.yaml")
    P.save(P.VistaParams(), root / "p.toml")
    return {"root": root, "run": run, "match": root / "match", "yaml": root / "p.yaml", "toml": root / "p.toml"}


# ----------------------------------------------------------------------------- mutations

HOSTILE_VALUES = [None, True, -1, 0, 2**64, 10**30, 1e308, float("inf"), float("nan"), -0.0, "", "x" * 300, "\0",
                  [], {}, [[[[[]]]]], {"a": {"b": 1}}, [1, 2, 3], "../../etc/passwd", 3.5]


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    """One to three random byte-level edits."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(6)
        k = rng.randrange(len(b) + 1)
        if op == 0 and b:                                   # bit flips
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:                                 # overwrite with random or special bytes
            n = rng.randint(1, 8)
            b[k:k + n] = bytes(rng.choice([0, 0xFF, 0x7F, 0x80, rng.randrange(256)]) for _ in range(n))
        elif op == 2:                                       # truncate
            del b[k:]
        elif op == 3:                                       # insert
            b[k:k] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 4:                                       # delete a range
            del b[k:k + rng.randint(1, 32)]
        else:                                               # duplicate a range
            b[k:k] = b[k:k + rng.randint(1, 64)]
    return bytes(b)


def mutate_json(value, rng: random.Random):
    """The JSON value with one random node replaced by a hostile value (or a key dropped)."""
    if isinstance(value, dict) and value and rng.random() < 0.8:
        key = rng.choice(list(value))
        out = dict(value)
        if rng.random() < 0.15:
            del out[key]
        else:
            out[key] = mutate_json(value[key], rng)
        return out
    if isinstance(value, list) and value and rng.random() < 0.8:
        out = list(value)
        k = rng.randrange(len(out))
        out[k] = mutate_json(out[k], rng)
        return out
    return rng.choice(HOSTILE_VALUES)


def mutate_map(data: bytes, rng: random.Random) -> bytes:
    """Byte edits, then for half of the cases a recomputed CRC; sometimes a forged record or header."""
    (hlen,) = struct.unpack_from("<I", data, 12)
    if rng.random() < 0.3:  # one byte of one field of one record
        body = bytearray(data[16 + hlen:-4])
        dtype, offset = LM.RECORD.fields[rng.choice(LM.RECORD.names)][:2]
        row = rng.randrange(len(body) // LM.RECORD.itemsize)
        body[row * LM.RECORD.itemsize + offset + rng.randrange(dtype.itemsize)] = rng.randrange(256)
        data = data[:16 + hlen] + bytes(body) + data[-4:]
    elif rng.random() < 0.3:
        header = mutate_json(json.loads(data[16:16 + hlen]), rng)
        h = json.dumps(header).encode()
        data = data[:12] + struct.pack("<I", len(h)) + h + data[16 + hlen:]
    else:
        data = mutate_bytes(data, rng)
    if rng.random() < 0.5 and len(data) >= 4:
        data = data[:-4] + struct.pack("<I", zlib.crc32(data[:-4]))
    return data


def _members(data: bytes) -> list[tuple[str, bytes]]:
    import zipfile
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return [(i.filename, z.read(i)) for i in z.infolist()]


HOSTILE_NUMBERS = [-1, 0, 1, 2**31 - 1, 2**31, -2**31, 2**62, np.nan, np.inf, -np.inf, 1e300, 0.5]


def mutate_values(arrays: dict[str, np.ndarray], rng: random.Random) -> None:
    """One array of a valid file edited in value, dtype or shape (the consistency checks' domain)."""
    key = rng.choice(list(arrays))
    a = arrays[key]
    op = rng.randrange(6)
    if op == 0 and a.size and a.dtype.kind in "iufb":     # one element set to a hostile number
        a = a.astype(float) if rng.random() < 0.3 else a.copy()
        with np.errstate(invalid="ignore", over="ignore"):
            a.reshape(-1)[rng.randrange(a.size)] = np.array(rng.choice(HOSTILE_NUMBERS)).astype(a.dtype)
    elif op == 1 and a.ndim:                              # shortened, lengthened or shuffled
        a = rng.choice([a[:-1], np.concatenate([a, a[:1]]), np.random.default_rng(rng.randrange(99)).permutation(a)])
    elif op == 2 and a.dtype.kind in "iuf":               # another dtype or byte order
        with np.errstate(invalid="ignore", over="ignore"):
            a = a.astype(rng.choice(["<f4", "<i2", ">i8", "<u8", "<i8", "|b1"]))
    elif op == 3:                                         # 0-d, or one more dimension
        a = np.array(a.reshape(-1)[0]) if a.size else a[..., None]
    elif op == 4:
        a = np.zeros((0,) + a.shape[1:], a.dtype)
    else:
        a = a.T.copy() if a.ndim > 1 else np.asfortranarray(a)
    arrays[key] = a


def mutate_npz(data: bytes, rng: random.Random) -> bytes:
    """Byte edits of the archive; or values of one array changed, re-saved by numpy; or one npy
    member edited and re-zipped with an honest CRC and size (so the npy and consistency checks
    are reached); or members dropped, duplicated or renamed."""
    r = rng.random()
    if r < 0.25:
        return mutate_bytes(data, rng)
    if r < 0.6:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        mutate_values(arrays, rng)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()
    members = _members(data)
    if r < 0.85:
        k = rng.randrange(len(members))
        name, raw = members[k]
        # the header (first 128 bytes) half of the time, else anywhere
        if rng.random() < 0.5 and len(raw) > 128:
            raw = mutate_bytes(raw[:128], rng) + raw[128:]
        else:
            raw = mutate_bytes(raw, rng)
        members[k] = (name, raw)
    elif r < 0.95:
        k = rng.randrange(len(members))
        op = rng.randrange(3)
        if op == 0:
            del members[k]
        elif op == 1:
            members.append(members[k])
        else:
            members[k] = (rng.choice(["x.npy", "../a.npy", members[k][0].upper(), members[k][0] + "\0"]), members[k][1])
    else:  # a value array swapped for another member's (wrong dtype or shape)
        i, j = rng.randrange(len(members)), rng.randrange(len(members))
        members[i] = (members[i][0], members[j][1])
    return raw_zip([(n.split("\0")[0], deflate(raw), zlib.crc32(raw), len(raw), 8) for n, raw in members])


def mutate_text(data: bytes, rng: random.Random, fmt: str) -> bytes:
    """Byte edits of a YAML/TOML/JSON file, or one value replaced by a hostile one."""
    if rng.random() < 0.5:
        return mutate_bytes(data, rng)
    lines = data.decode().splitlines(keepends=True)
    k = rng.randrange(len(lines))
    line = lines[k]
    sep = {"yaml": ":", "toml": "=", "json": ":"}[fmt]
    if sep in line:
        head = line.split(sep, 1)[0]
        value = rng.choice(["", "[", "{", "-1", "1e999", "nan", "*a", "&a [1]", "!!python/object:os.system",
                            '"\\ud800"', "[" * 300, "0x7f", "true", "~", "'unterminated", "9" * 5000])
        lines[k] = f"{head}{sep} {value}\n"
    else:
        lines.insert(k, rng.choice(["[x]\n", "x: [\n", "%YAML 9\n", "---\n", "\t\n", "[[submaps]]\n"]))
    return "".join(lines).encode("utf-8", "surrogatepass")


# ----------------------------------------------------------------------------- targets

def _folder_case(kind: str, name: str, mutate: Callable[[bytes, random.Random], bytes]):
    """A target that mutates file ``name`` of a copy of the seed folder ``kind``, then loads the folder."""
    def prepare(tmp: Path, seeds, rng: random.Random) -> Callable[[], object]:
        dst = tmp / kind
        if not dst.exists():
            shutil.copytree(seeds[kind], dst)
        (dst / name).write_bytes(mutate((seeds[kind] / name).read_bytes(), rng))
        if kind == "match":
            return lambda: check_against_maps(load_match(dst), N_LANDMARKS, N_LANDMARKS)
        return lambda: load_run(dst).tracks()
    return prepare


def _params_case(fmt: str):
    def prepare(tmp: Path, seeds, rng: random.Random) -> Callable[[], object]:
        path = tmp / f"p.{fmt}"
        path.write_bytes(mutate_text(seeds[fmt].read_bytes(), rng, fmt))
        return lambda: P.load(path)
    return prepare


def _map_case(tmp: Path, seeds, rng: random.Random) -> Callable[[], object]:
    data = mutate_map((seeds["run"] / "map.vmap").read_bytes(), rng)
    return lambda: LM.from_bytes(data, tmp / "map.vmap")


def _json_mutation(data: bytes, rng: random.Random) -> bytes:
    if rng.random() < 0.5:
        return json.dumps(mutate_json(json.loads(data), rng)).encode()
    return mutate_text(data, rng, "json")


TARGETS = {
    "map.vmap": _map_case,
    "tracks.npz": _folder_case("run", "tracks.npz", mutate_npz),
    "pairs.npz": _folder_case("match", "pairs.npz", mutate_npz),
    "submaps.npz": _folder_case("match", "submaps.npz", mutate_npz),
    "match.json": _folder_case("match", "match.json", _json_mutation),
    "run.json": _folder_case("run", "run.json", _json_mutation),
    "params.yaml": _params_case("yaml"),
    "params.toml": _params_case("toml"),
}


@pytest.mark.parametrize("target", list(TARGETS))
def test_mutated_files_load_or_are_refused(target, seeds, tmp_path):
    prepare = TARGETS[target]
    outcomes = {"loaded": 0, "refused": 0}
    bugs = []
    t0 = time.perf_counter()
    for case in range(CASES):
        if time.perf_counter() - t0 > BUDGET_S:
            break
        rng = random.Random(f"{SEED}-{target}-{case}")  # one case replays from its number
        load = prepare(tmp_path, seeds, rng)
        try:
            load()
            outcomes["loaded"] += 1
        except VistaError as exc:
            outcomes["refused"] += 1
            if "\n" in str(exc).strip() or not str(exc).startswith(str(tmp_path)):
                bugs.append(f"case {case}: message does not start with the file: {exc!r}"[:400])
        except Exception:  # the property under test: nothing else may escape a loader
            bugs.append(f"case {case}:\n{traceback.format_exc(limit=6)}")
    assert not bugs, f"{len(bugs)} of {case + 1} mutated {target} files escaped the loader:\n" + "\n".join(bugs[:3])
    # the mutations must reach the loaders' refusals, and not all of them may be refused
    print(target, outcomes, f"{time.perf_counter() - t0:.2f} s")
    assert outcomes["refused"] >= 0.3 * sum(outcomes.values()) and sum(outcomes.values()) >= 50, outcomes
