"""Many maps in one frame (``vista fleet RUN... --out FLEET``).

Every pair of maps is localised as ``vista localize`` does it (the all-to-all search, then
``localization.localize``); the ``localized`` answers become the edges of a pose graph whose
nodes are the maps' odometry frames, and gtsam puts every map connected to the first placed
map into that map's frame (the common frame). Wrong pairwise answers are kept out in three
steps, each recorded in fleet.json with its reason:

1. support: a localised answer with less support than ``fleet.min_support`` is no edge;
2. cycles: for every triangle of edges (i, j, k) the composition T_ij T_jk T_ki should be the
   identity; it is consistent when it moves map i's landmark centroid less than
   ``cycle_translation`` and rotates less than ``cycle_rotation``. Edges in inconsistent
   triangles and in no consistent one are dropped, the worst first (most inconsistent
   triangles, then least support), until none is left;
3. residuals: the graph is solved (BetweenFactorPose3 per edge, its sigmas those of
   ``reference_support`` scaled by sqrt(reference_support / support), under a robust kernel;
   the first placed map fixed), and while an edge's residual exceeds ``residual_translation``
   (measured at its second map's landmark centroid) or ``residual_rotation``, the worst such
   edge is dropped and the graph solved again.

The first placed map is the first map (in the order given) with an edge left; maps not
connected to it get ``T_common_odom`` null.

::

    FLEET/
      runs.json          the runs, in order (marks the folder as a fleet's, so that it resumes)
      pairs/I-J/         map I x map J (0-based, I < J): loc.json and match/ (`vista localize`)
      fleet.json         maps (run, T_common_odom or null, colour, ...), pairs (status, used or
                         rejected and why, residuals), the reference map, parameters, timings
      landmarks.ply      every placed map's landmarks in the common frame, coloured by map
      landmarks.glb      the same as one point cloud per map (glTF binary)

A pair folder is reused when its loc.json was made from the same two runs with the same
search and localisation parameters; otherwise it is made again. On a Dask cluster the pairs
still to do run several at once, each in a process of this machine with its own client of the
cluster (``localize_pairs``); the answers are those of one pair after another. ``gtsam`` is
imported only to solve the graph.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.data.files import atomic_write_bytes, atomic_write_text, json_matrix, path_state, read_json
from vista_core.errors import VistaError
from vista_core.localization.answer import LocalizationError, load_localization, run_localize
from vista_core.mapping.runs import load_run
from vista_core.params import FleetParams, VistaParams, to_dict
from vista_core.runtime.cluster import DaskExecutor, connect, cores, executor_for
from vista_core.runtime.parallel import imap

RUNS_FILE = "runs.json"
FLEET_FILE = "fleet.json"
PAIRS_DIR = "pairs"
VERDICTS = ("used", "rejected", "not_localized")
# fleet.json holds a few 4 x 4 matrices per map and per pair: small even for hundreds of maps
MAX_JSON_BYTES = 64 << 20


class FleetError(VistaError):
    """A fleet cannot be made or read as asked; the message names the file."""


# ----------------------------------------------------------------------------- small helpers

def pair_name(i: int, j: int) -> str:
    return f"{i}-{j}"


def all_map_pairs(n: int) -> list[tuple[int, int]]:
    """Every (i, j), i < j, in order."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def map_colors(n: int) -> np.ndarray:
    """A distinct RGB colour per map ((n, 3) uint8): the inspector's A and B colours, then golden-ratio hues."""
    first = np.array([[255, 140, 30], [40, 150, 255]], np.uint8)
    h = (np.arange(n) * 0.6180339887 + 0.13) % 1.0 * 6.0
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None]) % 6.0
    rest = np.round(255 * (1.0 - 0.75 * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0))).astype(np.uint8)
    return np.concatenate([first[:n], rest[2:n]]) if n > 2 else first[:n]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (deg)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _nested(T: np.ndarray | None) -> list | None:
    return None if T is None else [[float(x) for x in row] for row in np.asarray(T, float)]


def _search_params(params: VistaParams) -> dict:
    """The parameters a pair's answer depends on (the fleet's own section only shapes the graph)."""
    d = to_dict(params)
    d.pop("fleet", None)
    return d


# ----------------------------------------------------------------------------- the pose graph

@dataclass(frozen=True)
class Edge:
    """A pairwise answer: map j's odometry frame into map i's (T_ij), with its support."""

    i: int
    j: int
    T: np.ndarray
    support: float


def _placed_error(T_ij: np.ndarray, T_pred: np.ndarray, c_j: np.ndarray) -> tuple[float, float]:
    """(translation at map j's centroid (m), rotation (deg)) between two transforms of j's frame into i's."""
    d = float(np.linalg.norm((T_ij[:3, :3] @ c_j + T_ij[:3, 3]) - (T_pred[:3, :3] @ c_j + T_pred[:3, 3])))
    return d, rotation_angle_deg(T_ij[:3, :3].T @ T_pred[:3, :3])


def triangle_errors(edges: dict[tuple[int, int], Edge], centroids: np.ndarray
                    ) -> list[tuple[tuple[int, int, int], float, float]]:
    """Per triangle (i < j < k) of edges: how far T_ij T_jk T_ki is from the identity, as
    (translation of map i's centroid (m), rotation (deg))."""
    out = []
    nodes = sorted({n for e in edges for n in e})
    for i in nodes:
        for j in nodes:
            if j <= i or (i, j) not in edges:
                continue
            for k in nodes:
                if k <= j or (j, k) not in edges or (i, k) not in edges:
                    continue
                C = edges[(i, j)].T @ edges[(j, k)].T @ np.linalg.inv(edges[(i, k)].T)
                d, a = _placed_error(np.eye(4), C, centroids[i])
                out.append(((i, j, k), d, a))
    return out


def reject_inconsistent_cycles(edges: dict[tuple[int, int], Edge], centroids: np.ndarray, prm: FleetParams
                               ) -> tuple[dict[tuple[int, int], str], dict[tuple[int, int], dict]]:
    """Edges dropped for their triangles ({edge: reason}) and each edge's triangle counts."""
    kept = dict(edges)
    rejected: dict[tuple[int, int], str] = {}
    counts: dict[tuple[int, int], dict] = {}
    while True:
        tris = triangle_errors(kept, centroids)
        good = {e: 0 for e in kept}
        bad: dict[tuple[int, int], list] = {e: [] for e in kept}
        for (i, j, k), d, a in tris:
            ok = d < prm.cycle_translation and a < prm.cycle_rotation
            for e in ((i, j), (j, k), (i, k)):
                if ok:
                    good[e] += 1
                else:
                    bad[e].append(((i, j, k), d, a))
        if not counts:  # the counts of the full graph, as reported
            counts = {e: {"consistent": good[e], "inconsistent": len(bad[e])} for e in kept}
        suspects = [e for e in kept if bad[e] and good[e] == 0]
        if not suspects:
            return rejected, counts
        # the worst: in the most inconsistent triangles, then the least support, then the later pair
        worst = min(suspects, key=lambda e: (-len(bad[e]), kept[e].support, -e[0], -e[1]))
        (i, j, k), d, a = max(bad[worst], key=lambda t: t[1] / max(prm.cycle_translation, 1e-12)
                              + t[2] / max(prm.cycle_rotation, 1e-12))
        rejected[worst] = (f"cycle: in {len(bad[worst])} inconsistent triangle(s) and no consistent one "
                           f"(e.g. {i}-{j}-{k}: {d:.3g} m, {a:.2f}° from closing; limits "
                           f"{prm.cycle_translation:g} m, {prm.cycle_rotation:g}°)")
        del kept[worst]


def component(n: int, edges: dict[tuple[int, int], Edge], start: int) -> list[int]:
    """Maps connected to ``start`` through ``edges`` (sorted)."""
    adj: dict[int, set[int]] = {k: set() for k in range(n)}
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)
    seen, todo = {start}, [start]
    while todo:
        for m in adj[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return sorted(seen)


def initial_poses(edges: dict[tuple[int, int], Edge], reference: int, nodes: list[int]) -> dict[int, np.ndarray]:
    """T_common_odom of every node along the maximum-support spanning tree from ``reference`` (Prim)."""
    poses = {reference: np.eye(4)}
    while len(poses) < len(nodes):
        best = None
        for (i, j), e in edges.items():
            if (i in poses) != (j in poses):
                key = (-e.support, i, j)
                if best is None or key < best[0]:
                    best = (key, e)
        if best is None:
            break
        e = best[1]
        if e.i in poses:
            poses[e.j] = poses[e.i] @ e.T
        else:
            poses[e.i] = poses[e.j] @ np.linalg.inv(e.T)
    return poses


def _noise(prm: FleetParams, support: float):
    import gtsam  # lazy: an optional, heavy dependency, only for the fleet graph
    scale = float(np.sqrt(prm.reference_support / max(support, 1e-9)))
    sig = np.array([np.radians(prm.rotation_sigma)] * 3 + [prm.translation_sigma] * 3) * scale
    base = gtsam.noiseModel.Diagonal.Sigmas(sig)
    if prm.robust_kernel == "none":
        return base
    kernel = {"huber": gtsam.noiseModel.mEstimator.Huber,
              "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[prm.robust_kernel].Create(prm.kernel_scale)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def optimise(edges: dict[tuple[int, int], Edge], reference: int, nodes: list[int], prm: FleetParams
             ) -> tuple[dict[int, np.ndarray], dict]:
    """The graph over ``nodes`` solved with Levenberg-Marquardt, ``reference`` fixed at the identity."""
    import gtsam  # lazy: an optional, heavy dependency, only for the fleet graph
    poses0 = initial_poses(edges, reference, nodes)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in nodes:
        values.insert(k, gtsam.Pose3(poses0[k]))
    graph.add(gtsam.PriorFactorPose3(reference, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for (i, j), e in sorted(edges.items()):
        graph.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(e.T), _noise(prm, e.support)))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(prm.max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
    result = opt.optimize()
    ref_inv = np.linalg.inv(result.atPose3(reference).matrix())
    # re-expressed in the reference's frame exactly (the prior holds it to 1e-6, not to 0)
    poses = {k: ref_inv @ result.atPose3(k).matrix() for k in nodes}
    poses[reference] = np.eye(4)
    info = {"iterations": int(opt.iterations()), "initial_error": float(graph.error(values)),
            "final_error": float(graph.error(result))}
    return poses, info


@dataclass(frozen=True)
class GraphResult:
    poses: dict[int, np.ndarray]              # T_common_odom of the placed maps
    reference: int
    rejected: dict[tuple[int, int], str]      # localised answers not used, and why
    residuals: dict[tuple[int, int], tuple[float, float]]
    triangles: dict[tuple[int, int], dict]
    info: dict


def solve_fleet(n: int, edges: dict[tuple[int, int], Edge], centroids: np.ndarray, prm: FleetParams) -> GraphResult:
    """Support, cycle and residual rejection, then the placed maps' frames (see the module docstring)."""
    rejected: dict[tuple[int, int], str] = {}
    kept = {}
    for key, e in edges.items():
        if e.support < prm.min_support:
            rejected[key] = f"support {e.support:g} below fleet.min_support {prm.min_support:g}"
        else:
            kept[key] = e
    by_cycle, triangles = reject_inconsistent_cycles(kept, centroids, prm)
    rejected.update(by_cycle)
    kept = {k: e for k, e in kept.items() if k not in by_cycle}
    info: dict = {"solves": 0, "iterations": 0}
    while True:
        touched = sorted({m for e in kept for m in e})
        reference = touched[0] if touched else 0
        nodes = component(n, kept, reference)
        graph_edges = {k: e for k, e in kept.items() if k[0] in nodes}
        if len(nodes) < 2:
            poses, residuals = {reference: np.eye(4)}, {}
            break
        poses, solve = optimise(graph_edges, reference, nodes, prm)
        info["solves"] += 1
        info["iterations"] += solve["iterations"]
        info.update(initial_error=solve["initial_error"], final_error=solve["final_error"])
        residuals = {k: _placed_error(e.T, np.linalg.inv(poses[k[0]]) @ poses[k[1]], centroids[k[1]])
                     for k, e in graph_edges.items()}
        over = {k: r for k, r in residuals.items()
                if r[0] > prm.residual_translation or r[1] > prm.residual_rotation}
        if not over:
            break
        worst = max(over, key=lambda k: (over[k][0] / max(prm.residual_translation, 1e-12)
                                         + over[k][1] / max(prm.residual_rotation, 1e-12), k))
        d, a = over[worst]
        rejected[worst] = (f"residual: {d:.3g} m, {a:.2f}° from the optimised frames (limits "
                           f"{prm.residual_translation:g} m, {prm.residual_rotation:g}°)")
        del kept[worst]
    for k in kept:
        if k[0] not in poses:
            rejected[k] = f"not connected to the common frame's map {reference}"
    return GraphResult(poses, reference, rejected, residuals, triangles, info)


# ----------------------------------------------------------------------------- folders

def check_runs(runs: list[str | os.PathLike]) -> list[Path]:
    """The run list as paths: at least two, none twice (by resolved path)."""
    if len(runs) < 2:
        raise FleetError(f"a fleet needs at least 2 runs, got {len(runs)}")
    paths = [Path(r) for r in runs]
    seen: dict[Path, int] = {}
    for k, p in enumerate(paths):
        r = p.resolve()
        if r in seen:
            raise FleetError(f"{p}: given twice in the run list (runs {seen[r]} and {k})")
        seen[r] = k
    return paths


def _prepare_folder(out: Path, runs: list[Path], overwrite: bool) -> None:
    """Make FLEET (or check that it is this fleet's), writing runs.json; refuse a folder that is another thing."""
    state = path_state(out)
    if state not in ("missing", "dir"):
        raise FleetError(f"{out}: not a folder (a FLEET folder is written by `vista fleet`)")
    listed = [str(p.resolve()) for p in runs]
    marker = out / RUNS_FILE
    if state == "dir" and any(out.iterdir()):
        if path_state(marker) == "missing":
            raise FleetError(f"{marker}: missing; {out} is not a fleet folder (choose another --out)")
        saved = read_json(marker, MAX_JSON_BYTES, lambda msg: FleetError(f"{marker}: {msg}"))
        if not isinstance(saved, dict) or not isinstance(saved.get("runs"), list):
            raise FleetError(f"{marker}: not a fleet's run list (needs \"runs\": a list of paths)")
        if saved["runs"] != listed:
            if not overwrite:
                raise FleetError(f"{marker}: this fleet was made from other runs (or another order); use "
                                 f"--overwrite to start it again or another --out")
        if overwrite:
            shutil.rmtree(out / PAIRS_DIR, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(marker, json.dumps({"runs": listed}, indent=2) + "\n")


def _pair_done(folder: Path, run_a: Path, run_b: Path, params: VistaParams) -> dict | None:
    """loc.json of a finished pair made from these runs and parameters, else None."""
    if not (folder / "loc.json").is_file():
        return None
    try:
        info = load_localization(folder)
    except LocalizationError:
        return None
    same = (info.get("run_a") == str(run_a.resolve()) and info.get("run_b") == str(run_b.resolve())
            and isinstance(info.get("params"), dict)
            and {k: v for k, v in info["params"].items() if k != "fleet"} == _search_params(params))
    return info if same else None


def load_fleet(path: str | os.PathLike) -> dict:
    """fleet.json of a FLEET folder (or the file), checked for what readers use; a FleetError naming the file."""
    path = Path(path)
    where = path / FLEET_FILE if path.is_dir() else path
    if path_state(where) == "missing":
        raise FleetError(f"{where}: missing; {path} is not a fleet folder (written by `vista fleet`)")
    data = read_json(where, MAX_JSON_BYTES, lambda msg: FleetError(f"{where}: {msg}"))
    if not isinstance(data, dict) or not isinstance(data.get("maps"), list) or not isinstance(data.get("pairs"), list):
        raise FleetError(f"{where}: not a fleet (needs \"maps\" and \"pairs\" lists)")
    n = len(data["maps"])
    for k, m in enumerate(data["maps"]):
        if not isinstance(m, dict) or not isinstance(m.get("run"), str):
            raise FleetError(f"{where}: maps[{k}] needs a \"run\" path")
        T = m.get("T_common_odom")
        if T is not None and json_matrix(T) is None:
            raise FleetError(f"{where}: maps[{k}].T_common_odom must be a 4 x 4 nested list or null")
    for k, p in enumerate(data["pairs"]):
        if not isinstance(p, dict) or not all(isinstance(p.get(x), int) and 0 <= p[x] < n for x in ("i", "j")) \
                or p.get("verdict") not in VERDICTS:
            raise FleetError(f"{where}: pairs[{k}] needs map indices i, j below {n} and a verdict among "
                             f"{', '.join(VERDICTS)}")
    return data


# ----------------------------------------------------------------------------- exports

def export_landmarks(maps: list, poses: dict[int, np.ndarray], colors: np.ndarray, out: Path) -> dict:
    """landmarks.ply and landmarks.glb: every placed map's landmarks in the common frame, coloured by map."""
    import trimesh  # lazy: only for the fleet's mesh export
    pts, cols = [], []
    scene = trimesh.Scene()
    for k, m in enumerate(maps):
        if k not in poses or len(m) == 0:
            continue
        T = poses[k]
        p = m.mu @ T[:3, :3].T + T[:3, 3]
        c = np.tile(np.append(colors[k], 255).astype(np.uint8), (len(p), 1))
        pts.append(p)
        cols.append(c)
        scene.add_geometry(trimesh.PointCloud(p, colors=c), node_name=f"map-{k}", geom_name=f"map-{k}")
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    allc = np.concatenate(cols) if cols else np.zeros((0, 4), np.uint8)
    atomic_write_bytes(out / "landmarks.ply", trimesh.PointCloud(allp, colors=allc if len(allc) else None)
                       .export(file_type="ply"))
    atomic_write_bytes(out / "landmarks.glb", scene.export(file_type="glb"))
    return {"landmarks": int(len(allp)), "ply": "landmarks.ply", "glb": "landmarks.glb"}


# ----------------------------------------------------------------------------- the command

def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[fleet] {msg}", flush=True)


# per pair process: its own client of the fleet's cluster, by scheduler address, opened at its first pair
_PAIR_CLIENTS: dict[str, DaskExecutor] = {}


def _pair_executor(address: str, label: str) -> DaskExecutor:
    """This process's executor on the scheduler at ``address``, named ``label`` as the fleet's cluster is
    (opened once, closed when the process ends)."""
    ex = _PAIR_CLIENTS.get(address)
    if ex is None:
        ex = _PAIR_CLIENTS[address] = connect(address)
        ex.label = label
        atexit.register(ex.close)
    return ex


def _localize_pair(shared: tuple[str, str, list[Path], Path, VistaParams, int], pair: tuple[int, int]
                   ) -> tuple[int, int, dict, float]:
    """In a pair process: map pair ``pair`` localised, its search on the cluster at the shared address."""
    address, label, runs, out, params, workers = shared
    i, j = pair
    t0 = time.perf_counter()
    info = run_localize(runs[i], runs[j], out / PAIRS_DIR / pair_name(i, j), params, overwrite=True, workers=workers,
                        progress=False, cluster=_pair_executor(address, label))
    return i, j, info, time.perf_counter() - t0


def pairs_at_once(executor, requested: int, todo: int) -> int:
    """Map pairs localised at once: 1 without a Dask cluster (the search already uses every thread here);
    on one ``requested`` (0: this machine's cores, at least 2), at most the ``todo`` pairs."""
    if not isinstance(executor, DaskExecutor):
        return 1
    return max(1, min(todo, requested if requested > 0 else max(2, cores())))


def localize_pairs(runs: list[Path], out: Path, params: VistaParams, executor=None, workers: int = 0,
                   quiet: bool = True, progress: bool = False,
                   on_pair: Callable[[int, int, dict, bool, float], None] | None = None,
                   at_once: int = 0) -> tuple[dict[tuple[int, int], dict], int]:
    """Every pair's loc.json (reused when finished, else searched on ``executor`` and localised), in pair
    order, and how many pairs ran at once.

    On a Dask cluster the pairs still to do run ``at_once`` at a time (``pairs_at_once``), each in a
    process of this machine with its own client of the cluster: their searches share the cluster's
    workers, and the work of a pair that does not spread (loading, submaps, saving, localising) runs
    beside the others' searches instead of between them. The answers are those of one pair after
    another: every search is bit for bit the same wherever its batches run.
    """
    found: dict[tuple[int, int], dict] = {}
    pairs = all_map_pairs(len(runs))
    todo = []
    done = 0

    def finished(i: int, j: int, info: dict, reused: bool, dt: float) -> None:
        nonlocal done
        done += 1
        found[(i, j)] = info
        if on_pair is not None:
            on_pair(i, j, info, reused, dt)
        _log(f"pair {done}/{len(pairs)} {i}-{j}: {info['status']} (support {info['support']:.0f})"
             + (" [finished before]" if reused else f" in {dt:.1f} s"), quiet)

    for i, j in pairs:
        t0 = time.perf_counter()
        info = _pair_done(out / PAIRS_DIR / pair_name(i, j), runs[i], runs[j], params)
        if info is None:
            todo.append((i, j))
        else:
            finished(i, j, info, True, time.perf_counter() - t0)
    n_at_once = pairs_at_once(executor, at_once, len(todo))
    if n_at_once > 1:
        shared = (str(executor.client.scheduler.address), executor.label, runs, out, params, workers)
        for i, j, info, dt in imap(_localize_pair, todo, shared, n_at_once, min_jobs=2, chunksize=1,
                                   ordered=False):
            finished(i, j, info, False, dt)
    else:
        for i, j in todo:
            t0 = time.perf_counter()
            info = run_localize(runs[i], runs[j], out / PAIRS_DIR / pair_name(i, j), params, overwrite=True,
                                workers=workers, progress=progress, cluster=executor)
            finished(i, j, info, False, time.perf_counter() - t0)
    return {k: found[k] for k in pairs}, n_at_once


def run_fleet(runs: list[str | os.PathLike], out: str | os.PathLike, params: VistaParams,
              cluster=None, workers: int = 0, overwrite: bool = False, quiet: bool = False,
              progress: bool = False, at_once: int = 0) -> dict:
    """``vista fleet``: localise every pair of runs, place them in one frame; returns fleet.json's content.

    ``cluster``: where the searches' submap pairs run (None: ``workers`` threads here; a spec
    such as "local:2" or "tcp://HOST:PORT", or an open executor). ``at_once``: map pairs localised at
    once on a Dask cluster (0: this machine's cores; see ``localize_pairs``).
    """
    t0 = time.perf_counter()
    paths = check_runs(list(runs))
    out = Path(out)
    loaded = [load_run(p) for p in paths]  # every run checked before any work
    _prepare_folder(out, paths, overwrite)
    timings: dict[str, dict] = {}

    def note(i: int, j: int, info: dict, reused: bool, dt: float) -> None:
        timings[pair_name(i, j)] = {"reused": reused, "seconds": round(dt, 3)}

    t_pairs = time.perf_counter()
    with executor_for(cluster, workers) as ex:
        label = getattr(ex, "label", "local")
        answers, n_at_once = localize_pairs(paths, out, params, ex, workers, quiet, progress, note, at_once)
    t_pairs = time.perf_counter() - t_pairs
    centroids = np.array([r.map.mu.mean(0) if len(r.map) else np.zeros(3) for r in loaded])
    edges = {k: Edge(k[0], k[1], np.asarray(a["T_ab"], float), float(a["support"]))
             for k, a in answers.items() if a["status"] == "localized" and a["T_ab"] is not None}
    t_graph = time.perf_counter()
    res = solve_fleet(len(paths), edges, centroids, params.fleet)
    t_graph = time.perf_counter() - t_graph
    colors = map_colors(len(paths))
    maps = []
    for k, (p, r) in enumerate(zip(paths, loaded)):
        T = res.poses.get(k)
        maps.append({"run": str(p), "run_resolved": str(p.resolve()), "T_common_odom": _nested(T),
                     "placed": T is not None, "color": colors[k].astype(int).tolist(), "landmarks": len(r.map),
                     "centroid_common": None if T is None else [float(x) for x in T[:3, :3] @ centroids[k] + T[:3, 3]]})
    pair_rows = []
    for (i, j), a in answers.items():
        key = (i, j)
        if a["status"] != "localized":
            verdict, reason = "not_localized", f"status {a['status']}"
        elif key in res.rejected:
            verdict, reason = "rejected", res.rejected[key]
        else:
            verdict, reason = "used", None
        r = res.residuals.get(key) if verdict == "used" else None
        pair_rows.append({"i": i, "j": j, "folder": f"{PAIRS_DIR}/{pair_name(i, j)}", "status": a["status"],
                          "verdict": verdict, "used": verdict == "used", "reason": reason,
                          "support": float(a["support"]), "second_support": float(a["second_support"]),
                          "confidence": float(a["confidence"]), "supporting_pairs": len(a["supporting_pairs"]),
                          "T_ab": a["T_ab"], "candidate_T_ab": a.get("candidate_T_ab"), "triangles": res.triangles.get(key),
                          "residual": None if r is None else {"translation_m": r[0], "rotation_deg": r[1]},
                          **timings[pair_name(i, j)]})
    exports = export_landmarks([r.map for r in loaded], res.poses, colors, out)
    computed = [t["seconds"] for t in timings.values() if not t["reused"]]
    data = {"maps": maps, "pairs": pair_rows, "reference": res.reference, "placed": len(res.poses),
            "n_maps": len(paths), "exports": exports, "graph": res.info, "cluster": label,
            "params": {"fleet": params.fleet.to_dict(), "all": to_dict(params)},
            "timings": {"pairs_s": round(t_pairs, 3), "graph_s": round(t_graph, 3), "pairs_at_once": n_at_once,
                        "pairs_computed": len(computed), "pairs_reused": len(timings) - len(computed),
                        "seconds_per_computed_pair": round(float(np.mean(computed)), 3) if computed else None,
                        "total_s": round(time.perf_counter() - t0, 3)}}
    atomic_write_text(out / FLEET_FILE, json.dumps(data, indent=2) + "\n")
    return data


def placement_errors(fleet: dict, T_world_odom: list[np.ndarray], centroids: np.ndarray) -> list[dict | None]:
    """Per map, its placement against the truth: T_common_odom_i against inv(T_world_odom_ref) @
    T_world_odom_i, as translation at the map's landmark centroid (m) and rotation (deg); None if unplaced."""
    ref = fleet["reference"]
    out: list[dict | None] = []
    for k, m in enumerate(fleet["maps"]):
        if m["T_common_odom"] is None:
            out.append(None)
            continue
        T = np.asarray(m["T_common_odom"], float)
        truth = np.linalg.inv(T_world_odom[ref]) @ T_world_odom[k]
        d, a = _placed_error(truth, T, centroids[k])
        out.append({"translation_m": d, "rotation_deg": a})
    return out
