"""What the search benchmarks share: this checkout's vista_core, machine info, the demo pair, labels, comparisons.

Not a benchmark itself. The scripts next to it import it first (``import _common``), which puts
this checkout ahead of any installed VISTA on ``sys.path``: ``python benchmarks/x.py`` then
measures the code beside it, not another checkout's editable install.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import vista_core  # noqa: E402
from vista_core.evaluation import protocol as evaluation  # noqa: E402
from vista_core.matching.pairs import PairResult, PairSet  # noqa: E402
from vista_core.params import VistaParams  # noqa: E402

LEVELS = (1.0, 0.9, 0.8)


# ----------------------------------------------------------------------------- machine and output

def machine() -> dict:
    """Cores, platform, versions, the code measured (path and commit) and the load when the run started."""
    import numba
    import scipy
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "vista_core"],
                                    capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {"cores": os.cpu_count(), "cores_usable": affinity, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
            "vista_core": str(Path(vista_core.__file__).resolve().parent), "commit": commit,
            "vista_core_modified": dirty, "load_average_at_start": list(os.getloadavg()),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def write_json(path: Path, obj: dict) -> None:
    from vista_core.data.files import atomic_write_text
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=2, default=_plain) + "\n")
    print(f"wrote {path}")


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON")


def ms_stats(seconds) -> dict:
    """Mean, median, spread and extremes of per-pair times, in ms."""
    s = 1000.0 * np.asarray(seconds, float)
    if not len(s):
        return {"n": 0}
    return {"n": int(len(s)), "mean": float(s.mean()), "median": float(np.median(s)), "std": float(s.std()),
            "p90": float(np.percentile(s, 90)), "min": float(s.min()), "max": float(s.max()), "sum": float(s.sum())}


def count_stats(values) -> dict:
    v = np.asarray(values, float)
    if not len(v):
        return {"n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()), "total": float(v.sum())}


# ----------------------------------------------------------------------------- the demo pair

@dataclass
class Demo:
    """The demo's two runs, their sequences (ground truth), its saved match and the parameters it was made with."""

    paths: object
    run_a: object
    run_b: object
    match: object
    params: VistaParams
    seq_a: object
    seq_b: object

    @property
    def mu_a(self) -> np.ndarray:
        return self.run_a.map.mu

    @property
    def mu_b(self) -> np.ndarray:
        return self.run_b.map.mu

    @property
    def sub_a(self):
        return self.match.submaps_a

    @property
    def sub_b(self):
        return self.match.submaps_b

    @property
    def n_pairs(self) -> int:
        return len(self.sub_a) * len(self.sub_b)


def load_demo(data: Path) -> Demo:
    """``vista_core.experiments.demo.prepare(data)`` (every stage cached; it runs the demo when something is missing)."""
    from vista_core.experiments import demo
    from vista_core.mapping.runs import load_run
    from vista_core.matching.match_files import load_match
    from vista_core.params import from_dict
    paths = demo.prepare(data, quiet=True)
    a, b = load_run(paths.run("nadir")), load_run(paths.run("oblique"))
    match = load_match(paths.match)
    params = from_dict(match.info["params"])
    return Demo(paths, a, b, match, params, a.sequence(), b.sequence())


def sample_jobs(n_a: int, n_b: int, k: int, seed: int = 0) -> np.ndarray:
    """A fixed random sample of ``k`` submap pairs (all of them when k <= 0 or k >= n_a n_b), A-major order."""
    from vista_core.matching.search import all_pairs
    jobs = all_pairs(n_a, n_b)
    if 0 < k < len(jobs):
        jobs = jobs[np.sort(np.random.default_rng(seed).choice(len(jobs), k, replace=False))]
    return jobs


def relevant_jobs(demo: Demo) -> np.ndarray:
    """The demo's relevant submap pairs (footprints overlapping by more than θ_o under ground truth): (R, 2)."""
    m = demo.match
    _, rel = evaluation.pair_relevance(m, demo.mu_a, demo.mu_b, demo.seq_a, demo.seq_b, demo.params.evaluation)
    return np.stack([m.pairs.sub_a[rel], m.pairs.sub_b[rel]], 1).astype(np.int64)


def with_jobs(jobs: np.ndarray, extra: np.ndarray, n_b: int) -> np.ndarray:
    """``jobs`` and ``extra`` together, each pair once, A-major order."""
    code = np.union1d(jobs[:, 0] * n_b + jobs[:, 1], extra[:, 0] * n_b + extra[:, 1])
    return np.stack([code // n_b, code % n_b], 1).astype(np.int64)


class Labels:
    """Relevance of the demo's submap pairs (depends on the submaps only, so computed once per set of pairs) and
    correctness and recall-at-precision of any search result on them."""

    def __init__(self, demo: Demo, result):
        self.demo = demo
        self.iou, self.relevant = evaluation.pair_relevance(result, demo.mu_a, demo.mu_b, demo.seq_a, demo.seq_b,
                                                            demo.params.evaluation)
        self.t_true = evaluation.true_transform(demo.seq_a, demo.seq_b)
        self.sub = (result.pairs.sub_a.copy(), result.pairs.sub_b.copy())

    def figures(self, pairs: PairSet) -> dict:
        """PR curve and R@100/90/80 of ``pairs`` (the same submap pairs, in the same order)."""
        if not (np.array_equal(pairs.sub_a, self.sub[0]) and np.array_equal(pairs.sub_b, self.sub[1])):
            raise ValueError("labels were computed for other submap pairs")
        correct = evaluation.pair_correct(pairs, self.t_true, self.demo.params.evaluation)
        curve = evaluation.pr_curve(pairs.size, pairs.pruned, correct, self.relevant)
        return {"recall_at_precision": {str(int(100 * lv)): evaluation.recall_at_precision(curve, lv) for lv in LEVELS},
                "n_relevant": int(self.relevant.sum()), "n_correct": int(correct.sum()),
                "hypotheses_at_s_max": int(pairs.hypotheses(self.demo.params.search.min_correspondences).sum()),
                "pr_curve": curve}


def recall_delta(fig: dict, ref: dict) -> dict:
    return {k: fig["recall_at_precision"][k] - ref["recall_at_precision"][k] for k in ref["recall_at_precision"]}


# ----------------------------------------------------------------------------- comparing answers

def same_result(a: PairResult, b: PairResult) -> bool:
    """Bit for bit the same answer: |S|, the selected associations in order, score, T_AB, θ_RP verdict."""
    return (a.size == b.size and np.array_equal(a.assoc, b.assoc) and a.score == b.score
            and np.array_equal(a.T_ab, b.T_ab) and a.pruned == b.pruned)


def _assoc_codes(p: PairSet, k: int, n_b: int) -> np.ndarray:
    lo, hi = int(p.assoc_offsets[k]), int(p.assoc_offsets[k + 1])
    return p.assoc_a[lo:hi] * n_b + p.assoc_b[lo:hi]


def compare_pairsets(p: PairSet, ref: PairSet, n_landmarks_b: int) -> dict:
    """Per pair of two results on the same submap pairs: the same selected set (as a set), and the same answer
    bit for bit (|S|, associations in order, score, T_AB, pruning). Returns counts, shares and the masks."""
    if not (np.array_equal(p.sub_a, ref.sub_a) and np.array_equal(p.sub_b, ref.sub_b)):
        raise ValueError("the two results hold other submap pairs")
    n = len(p)
    same_set = np.zeros(n, bool)
    same_all = np.zeros(n, bool)
    for k in range(n):
        a, b = _assoc_codes(p, k, n_landmarks_b), _assoc_codes(ref, k, n_landmarks_b)
        same_set[k] = len(a) == len(b) and np.array_equal(np.sort(a), np.sort(b))
        same_all[k] = (same_set[k] and np.array_equal(a, b) and p.score[k] == ref.score[k]
                       and np.array_equal(p.T_ab[k], ref.T_ab[k]) and p.pruned[k] == ref.pruned[k])
    return {"pairs": n, "identical_selected_set": int(same_set.sum()),
            "identical_selected_set_share": float(same_set.mean()) if n else 1.0,
            "bit_identical": int(same_all.sum()), "bit_identical_share": float(same_all.mean()) if n else 1.0,
            "size_larger": int((p.size > ref.size).sum()), "size_smaller": int((p.size < ref.size).sum()),
            "_same_set": same_set, "_same_all": same_all}


def public(d: dict) -> dict:
    """A comparison without its masks (keys starting with _), for JSON."""
    return {k: v for k, v in d.items() if not k.startswith("_")}


# ----------------------------------------------------------------------------- CLIPPER cases

def generator_case(n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The reference cases' generator (as benchmarks/backend.py has always made them): n points in a 10 m cube,
    60 % of them inliers of a translation by (1, 2, 3) m with 1 cm noise; all-to-all associations."""
    rng = np.random.default_rng(n)
    a = rng.uniform(0, 10, (n, 3))
    b = rng.uniform(0, 10, (n, 3))
    k = int(0.6 * n)
    b[:k] = a[:k] + [1, 2, 3] + rng.normal(0, 0.01, (k, 3))
    return a, b, k


GENERATOR_CLIPPER = {"sigma": 0.05, "epsilon": 0.1, "min_pair_distance": 0.0}


def clipper_case_times(n: int, repeats: int = 5, numpy_loop: bool = True) -> dict:
    """CLIPPER affinity + solve on the generator's case at n, best of ``repeats``: the compiled per-pair path
    (``engine.match_points``: its own affinity_s / solve_s split) and the NumPy reference (``clipper_reference.consistency_graph``
    + ``clipper.solve_graph``, whose loop is itself compiled unless ``backend="numpy"``). Checks that the paths
    select the same associations with the same score."""
    from vista_core.matching import clipper_reference as clipper
    from vista_core.matching.engine import match_points
    a, b, k = generator_case(n)
    prm = VistaParams().replace(clipper=GENERATOR_CLIPPER)
    c = prm.clipper
    assoc = clipper.all_to_all(n, n)
    truth = np.arange(k) * n + np.arange(k)
    ca, cs, na, ns, nl = [], [], [], [], []
    ours = ref = loop = st = None
    for _ in range(repeats):
        ours, st = match_points(a, b, prm, skip_bounded=False)
        ca.append(st.affinity_s)
        cs.append(st.solve_s)
        t0 = time.perf_counter()
        g = clipper.consistency_graph(a, b, assoc, c.sigma, c.epsilon, c.min_pair_distance)
        t1 = time.perf_counter()
        ref = clipper.solve_graph(g, u0=np.ones(g.size), rounding=c.rounding)
        t2 = time.perf_counter()
        na.append(t1 - t0)
        ns.append(t2 - t1)
        if numpy_loop:
            t2 = time.perf_counter()
            loop = clipper.solve_graph(g, u0=np.ones(g.size), rounding=c.rounding, backend="numpy")
            nl.append(time.perf_counter() - t2)
    nodes = ours.assoc[:, 0] * n + ours.assoc[:, 1]
    out = {"n": n, "associations": n * n, "consistent_pairs": int(st.edges), "gradients": int(st.gradients),
           "entries_visited": int(st.entries_visited), "repeats": repeats,
           "path": "compiled per-pair path (engine.match_points: affinity_s, solve_s)",
           "affinity_ms": 1000 * min(ca), "solve_ms": 1000 * min(cs), "total_ms": 1000 * (min(ca) + min(cs)),
           "numpy_path": {"affinity_ms": 1000 * min(na), "solve_ms": 1000 * min(ns), "total_ms": 1000 * (min(na) + min(ns)),
                          "note": "clipper_reference.consistency_graph + solve_graph (its loop compiled: solve_unit)"},
           "selected": int(len(nodes)), "true_inliers_selected": int(np.isin(nodes, truth).sum()),
           "compiled_equals_numpy_path": bool(np.array_equal(nodes, ref.selected) and ours.score == float(ref.score)
                                              and int(g.upper.nnz) == st.edges)}
    if numpy_loop:
        out["numpy_loop_solve_ms"] = 1000 * min(nl)
        out["numpy_loop_equals_compiled"] = bool(np.array_equal(loop.selected, ref.selected)
                                                 and float(loop.score) == float(ref.score))
    return out


def command() -> str:
    """How this run was started, for the JSON."""
    return " ".join(["python", *sys.argv])


def take(p: PairSet, rows: np.ndarray) -> PairSet:
    """The pairs ``rows`` of ``p`` (their associations with them), in that order."""
    rows = np.asarray(rows, np.int64)
    lo, hi = p.assoc_offsets[rows], p.assoc_offsets[rows + 1]
    idx = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if len(rows) else np.zeros(0, np.int64)
    idx = idx.astype(np.int64)
    sizes = hi - lo
    return PairSet(sub_a=p.sub_a[rows], sub_b=p.sub_b[rows], size=p.size[rows], score=p.score[rows],
                   T_ab=p.T_ab[rows], rpy_deg=p.rpy_deg[rows], pruned=p.pruned[rows], seconds=p.seconds[rows],
                   assoc_offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
                   assoc_a=p.assoc_a[idx], assoc_b=p.assoc_b[idx], bounded=p.bounded[rows], filtered=p.filtered[rows])


def rows_of(p: PairSet, jobs: np.ndarray, n_b: int) -> np.ndarray:
    """Rows of ``p`` holding the submap pairs ``jobs`` (each must be there)."""
    code = p.sub_a * n_b + p.sub_b
    order = np.argsort(code, kind="stable")
    want = jobs[:, 0] * n_b + jobs[:, 1]
    pos = np.searchsorted(code[order], want)
    rows = order[np.minimum(pos, len(order) - 1)]
    if not np.array_equal(code[rows], want):
        raise ValueError("the result does not hold every submap pair asked for")
    return rows
