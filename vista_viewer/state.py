"""The inspector's state and its background worker, without viser: what is shown, and how it is kept current.

``InspectorData`` holds what is loaded once (runs, sequences, tracks, the saved match,
ground truth). A ``Recomputer`` owns the one worker thread: for each threshold change it
re-matches the selected pair first, then runs the whole search through
``vista_core.matching.rematch``, publishing a ``Snapshot`` for the selected pair, then at
least once a second while the search runs (marked partial, with progress and the time
left), and once when it is complete. A newer request cancels the running one at once,
even in the middle of a long pair. The text the panels show is made by the pure
functions at the end, so it can be tested without a browser.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from vista_core.evaluation import protocol as evaluation
from vista_core.data.sequence import DatasetError, Sequence
from vista_core.errors import VistaError
from vista_core.localization.answer import Localization, localization_error, localize, succeeded
from vista_core.mapping.runs import Run, load_run
from vista_core.matching.match_files import check_against_maps, load_match
from vista_core.matching.pairs import MIN_TRANSFORM_SIZE, PairResult
from vista_core.matching.rematch import Cancelled, Progress, Rematcher
from vista_core.matching.search import Executor
from vista_core.matching.search import SearchResult
from vista_core.matching.submaps import certain, sigma_limit
from vista_core.params import VistaParams, from_dict

log = logging.getLogger("vista.viewer")

NO_PAIR = "(none)"
MAX_PAIR_OPTIONS = 40


# ----------------------------------------------------------------------------- loaded once

@dataclass
class MapData:
    """One run and what the inspector derives from it once."""

    key: str                       # "a" or "b"
    run: Run
    sequence: Sequence | None
    problem: str | None            # why the sequence (frames, poses) is unavailable
    tracks: object | None
    track_rows: dict = field(default_factory=dict)      # track id -> row in tracks
    landmark_of: dict = field(default_factory=dict)     # track id -> landmark index

    @property
    def name(self) -> str:
        return self.run.root.name

    @property
    def mu(self) -> np.ndarray:
        return self.run.map.mu


def open_map(key: str, root: Path) -> MapData:
    run = load_run(root)
    seq, problem = None, None
    try:
        seq = run.sequence()
    except (DatasetError, OSError, KeyError) as exc:
        problem = f"sequence unavailable: {exc}"
    try:
        tracks = run.tracks()
        rows = {int(t): k for k, t in enumerate(tracks.track_id)}
    except (VistaError, OSError) as exc:
        tracks, rows = None, {}
        problem = (problem + "; " if problem else "") + f"tracks unavailable: {exc}"
    landmark_of = {int(t): k for k, t in enumerate(run.map.track)}
    return MapData(key, run, seq, problem, tracks, rows, landmark_of)


@dataclass
class InspectorData:
    """Runs, their sequences and tracks, the saved match and ground truth: loaded once per inspector."""

    maps: list[MapData]
    match: SearchResult | None
    params: VistaParams            # the parameters the inspector starts with
    match_params: VistaParams | None  # those the saved match was made with
    t_true: np.ndarray | None      # true T_AB (B's odometry frame into A's), when both have ground truth
    gt_problem: str | None         # why precision and recall cannot be computed
    unit: float                    # drawing scale: 1 for the ~10 m highbay, 16 for the 160 m forest

    @property
    def pair(self) -> bool:
        return len(self.maps) == 2


def load_data(run_a: str | Path, run_b: str | Path | None = None, match: str | Path | None = None,
              params: VistaParams | None = None) -> InspectorData:
    """Everything the inspector shows that does not depend on the thresholds."""
    maps = [open_map("a", Path(run_a))]
    if run_b is not None:
        maps.append(open_map("b", Path(run_b)))
    saved = load_match(match) if match is not None else None
    if saved is not None and len(maps) == 2:
        check_against_maps(saved, len(maps[0].run.map), len(maps[1].run.map))
    match_params = from_dict(saved.info["params"]) if saved is not None and saved.info.get("params") else None
    if params is None:
        stored = maps[0].run.info.get("params")
        params = match_params or (from_dict(stored) if stored else VistaParams())
    gt_problem = groundtruth_problem(maps)
    t_true = None if gt_problem else evaluation.true_transform(maps[0].sequence, maps[1].sequence)
    mu = maps[0].mu
    unit = max(float(np.ptp(mu[:, :2], axis=0).max()) / 10.0, 0.1) if len(mu) >= 2 else 1.0
    return InspectorData(maps, saved, params, match_params, t_true, gt_problem, unit)


def groundtruth_problem(maps: list[MapData]) -> str | None:
    if len(maps) < 2:
        return "one map only"
    for m in maps:
        if m.sequence is None:
            return f"map {m.key.upper()} ({m.name}): {m.problem}"
        if m.sequence.groundtruth is None:
            return f"map {m.key.upper()} ({m.name}): no ground truth ({m.sequence.root / 'groundtruth.json'} missing)"
    return None


# ----------------------------------------------------------------------------- what is shown

@dataclass(frozen=True)
class Snapshot:
    """The inspector's figures at one moment; ``partial`` while the search behind them runs."""

    params: VistaParams
    generation: int
    result: SearchResult | None = None
    labels: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None   # (IoU, relevant, correct) per pair
    summary: dict | None = None
    progress: Progress | None = None
    partial: bool = False
    status: str = ""
    problem: str | None = None          # a bad state the panel reports (no submaps, failure)
    selected: tuple[int, int, PairResult] | None = None  # the selected pair, freshly re-matched
    timing: dict = field(default_factory=dict)
    localization: Localization | None = None  # the map-level answer from the pairs so far

    @property
    def hypotheses(self) -> int | None:
        return None if self.summary is None else int(self.summary["hypotheses"])


def summarize(data: InspectorData, result: SearchResult, labels, params: VistaParams) -> dict:
    """The results panel's figures: counts at the current S_max, and with ground truth the PR curve."""
    p = result.pairs
    if labels is None:
        return {"hypotheses": int(p.hypotheses(params.search.min_correspondences).sum())}
    _, relevant, correct = labels
    return evaluation.summarize(p, correct, relevant, params.search.min_correspondences)


class Recomputer:
    """The one background worker behind an inspector: snapshots for every threshold change."""

    def __init__(self, data: InspectorData, workers: "int | Executor" = 0,
                 on_snapshot: Callable[[Snapshot], None] | None = None, partial_every_s: float = 1.0):
        """``workers``: threads for re-matching (0: all cores), or an open executor (``vista view --cluster``:
        ``vista_core.runtime.cluster``; its opener closes it) on which the whole re-match runs, as
        ``vista match`` would; the selected pair is always matched here, at once."""
        self.data = data
        self.partial_every_s = partial_every_s
        self._listeners: list[Callable[[Snapshot], None]] = [on_snapshot] if on_snapshot else []
        self.rematcher = None
        if data.pair:
            a, b = data.maps
            executor = None if isinstance(workers, int) else workers
            # the object sizes as ``vista match`` passes them, so that a re-match is its search bit for bit
            self.rematcher = Rematcher.for_runs(a.run, b.run, workers if executor is None else 0, executor)
            if data.match is not None and data.match_params is not None:
                self.rematcher.seed(data.match, data.match_params)
        self.latest = Snapshot(data.params, 0, status="starting")
        self._cv = threading.Condition()
        self._generation = 0
        self._pending: tuple[VistaParams, tuple[int, int] | None] | None = None
        self._busy = False
        self._closing = False
        self._labels_cache: dict = {}
        self._worker = threading.Thread(target=self._work, name="vista-recompute", daemon=True)
        self._worker.start()
        self.request(data.params)

    def subscribe(self, listener: Callable[[Snapshot], None]) -> None:
        self._listeners.append(listener)

    def unsubscribe(self, listener: Callable[[Snapshot], None]) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _publish(self, snap: Snapshot) -> None:
        self.latest = snap
        for listener in list(self._listeners):
            try:
                listener(snap)
            except Exception:  # one broken view must not stop the worker or the other views
                log.error("a view failed to show a snapshot: %s", traceback.format_exc())

    # ------------------------------------------------------------------ requests
    def request(self, params: VistaParams, selected: tuple[int, int] | None = None) -> None:
        """Recompute for ``params`` (the ``selected`` pair first); cancels any stale recomputation."""
        with self._cv:
            self._generation += 1
            self._pending = (params, selected)
            self._cv.notify_all()
        if self.rematcher is not None:
            self.rematcher.cancel()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no recomputation is pending or running."""
        end = time.monotonic() + timeout
        with self._cv:
            while self._busy or self._pending is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self) -> None:
        with self._cv:
            self._closing = True
            self._generation += 1
            self._cv.notify_all()
        if self.rematcher is not None:
            self.rematcher.cancel()
        self._worker.join(timeout=10)

    def _stale(self, gen: int) -> bool:
        return gen != self._generation or self._closing

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                (params, selected), gen = self._pending, self._generation
                self._pending = None
                self._busy = True
            try:
                self._recompute(params, selected, gen)
            except Cancelled:
                pass
            except Exception as exc:  # the server must survive whatever a threshold does
                log.error("recomputation failed: %s", traceback.format_exc())
                self._publish(replace(self.latest, generation=gen, params=params, partial=False, progress=None,
                                      problem=f"recomputation failed: {exc}", status="failed"))
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _labels(self, result: SearchResult, params: VistaParams):
        """(IoU, relevant, correct) per pair; relevance is cached per submap and evaluation section (it needs no
        CLIPPER result), correctness is a vectorised check of every pair's T_AB."""
        if self.data.gt_problem is not None:
            return None
        a, b = self.data.maps
        key = (params.submaps, params.evaluation)
        hit = self._labels_cache.get(key)
        if hit is None:
            hit = evaluation.pair_relevance(result, a.mu, b.mu, a.sequence, b.sequence, params.evaluation)
            self._labels_cache = {key: hit}
        return hit[0], hit[1], evaluation.pair_correct(result.pairs, self.data.t_true, params.evaluation)

    def _localize(self, result: SearchResult, params: VistaParams) -> Localization:
        a, b = self.data.maps
        return localize(result, a.mu, b.mu, a.run.map.cov, b.run.map.cov, params)

    def _recompute(self, params: VistaParams, selected: tuple[int, int] | None, gen: int) -> None:
        t0 = time.perf_counter()
        if self.rematcher is None:
            self._publish(Snapshot(params, gen, status="one map: submap windows only"))
            return
        try:
            sa, sb = self.rematcher.submaps(params)
        except VistaError as exc:
            self._publish(Snapshot(params, gen, problem=str(exc), status="cannot build the submaps"))
            return
        if len(sa) == 0 or len(sb) == 0:
            which = "A" if len(sa) == 0 else "B"
            self._publish(Snapshot(params, gen, status="no submaps",
                                   problem=f"map {which} has no submap with at least {params.submaps.min_landmarks} "
                                           f"landmarks at w = {params.submaps.window_size:g} m: nothing to match"))
            return
        timing: dict = {}
        previous = self.latest
        first = None
        if selected is not None and selected[0] < len(sa) and selected[1] < len(sb):
            t1 = time.perf_counter()
            try:
                pr = self.rematcher.match_pair(params, *selected)
            except VistaError as exc:
                pr = None
                self._publish(replace(previous, generation=gen, params=params, partial=True,
                                      problem=str(exc), status="the selected pair cannot be matched"))
            timing["selected_pair_s"] = time.perf_counter() - t1
            if self._stale(gen):
                raise Cancelled()
            if pr is not None:
                first = (selected[0], selected[1], pr)
                self._publish(replace(previous, generation=gen, params=params, partial=True, selected=first,
                                      progress=None, problem=None, timing=dict(timing),
                                      status="selected pair re-matched; whole search starting"))

        def partial(res: SearchResult, prog: Progress) -> None:
            if self._stale(gen):
                return
            labels = self._labels(res, params)
            self._publish(Snapshot(params, gen, res, labels, summarize(self.data, res, labels, params), prog, True,
                                   "matching submap pairs", None, first, dict(timing), self._localize(res, params)))

        t1 = time.perf_counter()
        try:
            result = self.rematcher.search(params, should_stop=lambda: self._stale(gen), on_partial=partial,
                                           partial_every_s=self.partial_every_s)
        except VistaError as exc:
            self._publish(Snapshot(params, gen, status="cannot match", problem=str(exc)))
            return
        timing["search_s"] = time.perf_counter() - t1
        if self._stale(gen):
            raise Cancelled()
        t1 = time.perf_counter()
        labels = self._labels(result, params)
        loc = self._localize(result, params)
        timing["evaluation_s"] = time.perf_counter() - t1
        timing["total_s"] = time.perf_counter() - t0
        self._publish(Snapshot(params, gen, result, labels, summarize(self.data, result, labels, params), None, False,
                               f"up to date ({timing['total_s']:.2f} s)", None, None, timing, loc))

    def close(self) -> None:
        self.stop()


# ----------------------------------------------------------------------------- what the panels say

def pair_label(snap: Snapshot, k: int) -> str:
    """A pair's dropdown label: its submaps, |S| and, with ground truth, ✓ (correct T_AB) or ✗."""
    p = snap.result.pairs
    mark = "" if snap.labels is None else (" ✓" if snap.labels[2][k] else " ✗")
    return f"A{p.sub_a[k]} × B{p.sub_b[k]} · |S| {p.size[k]}{mark}"


def parse_pair_label(label: str) -> tuple[int, int] | None:
    """(i, j) of a pair label (or None for no pair)."""
    if not label or label == NO_PAIR:
        return None
    head = label.split(" · ")[0]
    a, _, b = head.partition(" × ")
    try:
        return int(a[1:]), int(b[1:])
    except ValueError:
        return None


def pair_options(snap: Snapshot, limit: int = MAX_PAIR_OPTIONS) -> tuple[str, ...]:
    """The strongest pairs (largest |S|, then score; not pruned), labelled by their latest result."""
    if snap.result is None:
        return ()
    return tuple(pair_label(snap, int(k)) for k in snap.result.pairs.ranked(limit))


def status_text(snap: Snapshot) -> str:
    """One line on how current the figures are."""
    if snap.problem:
        return f"⚠ {snap.problem}"
    if snap.partial:
        prog = snap.progress
        if prog is None:
            return f"**re-matching** · {snap.status}"
        left = "estimating the time left" if prog.remaining_s is None else f"about {_duration(prog.remaining_s)} left"
        cached = f", {prog.cached:,} from the cache" if prog.cached else ""
        return (f"**re-matching: {prog.done:,} of {prog.total:,} submap pairs ({_percent(prog)}{cached}), {left}** · "
                f"every figure below is partial, from the pairs done so far")
    total = snap.timing.get("total_s")
    if snap.result is not None and total is not None:
        return f"up to date: every figure is for the thresholds shown (the last change took {total:.2f} s to recompute)"
    return snap.status


def panel_label(snap: Snapshot) -> str:
    """The panel's title, which stays in view however far the panel is scrolled: the re-match's progress."""
    prog = snap.progress
    if not snap.partial or prog is None:
        return "VISTA inspector" if not snap.partial else "VISTA · re-matching"
    left = "" if prog.remaining_s is None else f" · about {_duration(prog.remaining_s)} left"
    return f"VISTA · re-matching {_percent(prog)}{left}"


def _percent(prog: Progress) -> str:
    return f"{100.0 * prog.done / max(prog.total, 1):.0f} %"


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min"


def results_text(data: InspectorData, snap: Snapshot) -> str:
    """The results panel: hypotheses, precision, recall and recall at precision, the time per pair."""
    if snap.result is None:
        return "no submaps, no hypotheses" if snap.problem else "computing…"
    params, info, s = snap.params, snap.result.info, snap.summary
    mark = "partial: " if snap.partial else ""
    lines = [f"**{mark}hypotheses: {s['hypotheses']}** (|S| > S_max = {params.search.min_correspondences}, "
             f"θ_RP = {params.search.max_roll_pitch:g}°) of {info['n_pairs']:,} submap pairs "
             f"({info['submaps_a']} × {info['submaps_b']})"]
    if snap.labels is None:
        lines.append(f"precision and recall unavailable: {data.gt_problem}")
    else:
        prec = "–" if s["precision"] is None else f"{s['precision']:.3f}"
        rec = "–" if s["recall"] is None else f"{s['recall']:.3f}"
        r = s["recall_at_precision"]
        lines.append(f"correct transforms: {s['correct_hypotheses']} of the hypotheses · precision {prec}")
        lines.append(f"relevant pairs: {s['n_relevant']} · recall {rec}")
        lines.append(f"recall at 100 / 90 / 80 % precision: {r['100']:.3f} / {r['90']:.3f} / {r['80']:.3f}")
    t = info.get("time_per_pair_ms", {"mean": 0.0, "std": 0.0})
    lines.append(f"time per pair {t['mean']:.1f} ± {t['std']:.1f} ms ({info.get('pairs_from_cache', 0):,} cached)")
    return "\n\n".join(lines)


PR_KEY = ("orange line: precision and recall at each S_max (|S| > S_max makes a hypothesis) · "
          "magenta dot: the current S_max")

PR_DEFINITIONS = ("precision: correct transforms among the hypotheses · recall: relevant pairs (hull IoU > θ_o) "
                  "with a correct transform, among all relevant pairs; a correct hypothesis need not be a relevant pair")

LEGEND = ("**Colours** · orange: map A · blue: map B · grey: left out by Ω · magenta: selected · "
          "teal (on request, Correspondences › Localisation's pairs): windows of the pairs behind the answer · "
          "green / red: a correct / wrong association (within 0.3 m under the true T_AB) · yellow: not judged yet")


def localization_text(data: InspectorData, snap: Snapshot) -> str:
    """The map-level answer in a line or two: status, confidence, support, T_AB, and its error against the truth."""
    loc = snap.localization
    if loc is None:
        return "**answer**: none yet (the search is running)" if snap.partial else ""
    names = {"localized": "localised", "ambiguous": "ambiguous", "not_localized": "not localised"}
    support = (f"support {loc.support:.0f} associations from {len(loc.supporting_pairs)} submap pairs, the next "
               f"answer {loc.second_support:.0f}")
    if snap.partial:
        prog = snap.progress
        done = "" if prog is None else f" ({prog.done:,} of {prog.total:,} pairs done)"
        if loc.status == "not_localized":
            head = f"**answer: not decided yet**, the search is running{done}; so far {support}"
        else:
            head = (f"**answer so far: {names[loc.status]}**, may change, the search is running{done}: "
                    f"confidence {loc.confidence:.2f}, {support}")
    else:
        head = f"**answer: {names[loc.status]}** · confidence {loc.confidence:.2f} (0 to 1) · {support}"
    # the answer's T_AB; an ambiguous one's strongest candidate, named so that it cannot pass for an answer
    shown, name = (loc.T_ab, "T_AB") if loc.T_ab is not None else (loc.candidate_T_ab, "strongest candidate (no answer)")
    if shown is None or loc.status == "not_localized":
        return head
    from vista_core.data.geometry import roll_pitch_yaw
    r, p_, y = np.degrees(roll_pitch_yaw(shown[:3, :3]))
    t = shown[:3, 3]
    lines = [head, f"{name}: yaw {y:.1f}°, roll {r:.1f}°, pitch {p_:.1f}°, t = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) m"]
    if data.t_true is not None:
        err = localization_error(shown, data.t_true, data.maps[1].mu)
        ok = "within" if succeeded(err, snap.params.evaluation) else "outside"
        lines.append(f"error against the truth: {err['translation_m']:.3f} m, yaw {err['yaw_deg']:.2f}° "
                     f"({ok} the success limits)")
    return "\n\n".join(lines)


def pr_plot_data(snap: Snapshot) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(recall, precision, current-S_max marker) for the plot, from the same points as ``vista evaluate --plot``.

    uPlot needs x in increasing order: the points are given by decreasing S_max (recall never
    falls as S_max does), which is the same polyline. The marker is NaN except at the current S_max.
    """
    if snap.summary is None or "pr_curve" not in snap.summary:
        return None
    rec, prec, s_max = evaluation.pr_points(snap.summary["pr_curve"])
    if len(rec) == 0:
        return None
    order = np.arange(len(rec))[::-1]
    rec, prec, s_max = rec[order], prec[order], s_max[order]
    marker = np.where(s_max == snap.params.search.min_correspondences, prec, np.nan)
    return rec, prec, marker


def pair_details(data: InspectorData, snap: Snapshot, pair: tuple[int, int]) -> str:
    """The selected pair in lines: sizes, T_AB, error against the truth, verdict."""
    if snap.selected is not None and snap.selected[:2] == pair and (snap.partial or snap.result is None):
        pr = snap.selected[2]
        return (f"**A{pair[0]} × B{pair[1]}**\n\n|S| = {pr.size} (re-matched in {1000 * pr.seconds:.0f} ms; "
                f"the whole search is running)")
    if snap.result is None:
        return "no search result yet"
    p = snap.result.pairs
    k = p.index(*pair)
    if k is None:
        return f"pair A{pair[0]} × B{pair[1]} no longer exists"
    if p.filtered[k]:
        return f"**A{pair[0]} × B{pair[1]}**\n\nnot matched: left out by the prefilter (search.prefilter_top_k)"
    sa, sb = snap.result.submaps_a, snap.result.submaps_b
    lines = [f"**A{pair[0]} × B{pair[1]}**",
             f"sizes: {len(sa.members[pair[0]])} × {len(sb.members[pair[1]])} landmarks · |S| = {p.size[k]} · "
             f"score {p.score[k]:.2f}" + (" · bounded (|S| < 3 proven, not solved)" if p.bounded[k] else "")]
    if p.size[k] >= MIN_TRANSFORM_SIZE:
        rpy, t = p.rpy_deg[k], p.T_ab[k][:3, 3]
        lines.append(f"T_AB: roll {rpy[0]:.1f}°, pitch {rpy[1]:.1f}°, yaw {rpy[2]:.1f}°, "
                     f"t = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) m" + (" · pruned (θ_RP)" if p.pruned[k] else ""))
    if data.t_true is not None and p.size[k] > 0:
        la, lb = p.associations(k)
        err = evaluation.association_errors(data.maps[0].mu, data.maps[1].mu, la, lb, data.t_true)
        good = int((err < snap.params.evaluation.max_association_error).sum())
        lines.append(f"associations: {good} of {len(err)} correct (within "
                     f"{snap.params.evaluation.max_association_error:g} m under the true T_AB)")
        if p.size[k] >= MIN_TRANSFORM_SIZE:
            rot, trans = evaluation.transform_error(p.T_ab[k], data.t_true)
            lines.append(f"error against the truth: {trans:.2f} m, yaw {rot[2]:.1f}°, roll {rot[0]:.1f}°, "
                         f"pitch {rot[1]:.1f}°")
            if snap.labels is not None:
                lines.append(verdict_text(snap, k))
    if snap.partial:
        lines.append("*(partial: the whole search is still running)*")
    return "\n\n".join(lines)


def verdict_text(snap: Snapshot, k: int) -> str:
    """Pair k's verdict against the truth, in words that need no knowledge of the evaluation protocol."""
    iou, relevant, correct = (x[k] for x in snap.labels)
    ev = snap.params.evaluation
    verdict = ("**correct**: its T_AB is within the success limits of the true one" if correct else
               "**wrong**: its T_AB is outside the success limits of the true one")
    if relevant:
        overlap = (f"its windows overlap (footprint IoU {iou:.2f} > θ_o = {ev.overlap_threshold:g}), so this is a "
                   f"pair that should be found: it counts for recall")
    else:
        overlap = (f"its windows overlap little (footprint IoU {iou:.2f} ≤ θ_o = {ev.overlap_threshold:g}), so the "
                   f"evaluation does not expect this pair to be found: it counts for precision only, not for recall")
    return f"verdict: {verdict}; {overlap}"


def map_text(data: InspectorData, params: VistaParams) -> str:
    rows = []
    for m in data.maps:
        info = m.run.info
        kind = "oblique" if m.run.camera_tilt_deg > params.submaps.oblique_tilt else "nadir"
        tracker = info.get("tracker", "?")
        backends = f" ({info['segmenter']} + {info['propagator']})" if "segmenter" in info else ""
        uncertain = int((~certain(m.run.map.sigma_max, len(m.run.map), params.submaps)).sum())
        gated = (f", {uncertain} with σ_max above {sigma_limit(params.submaps):g} m kept out of the submaps (grey)"
                 if uncertain else "")
        rows.append(f"- **{m.key.upper()}** {m.name}: {len(m.run.map)} landmarks{gated}, {info.get('tracks', '?')} "
                    f"tracks, tracker {tracker}{backends}, {kind}" + (f" · {m.problem}" if m.problem else ""))
    return "\n".join(rows)


def track_text(m: MapData, frame: int, n_masks: int, has_labels: bool, track: int | None) -> str:
    extra = "" if has_labels else " (this run kept no label images)"
    text = f"frame {frame}: {n_masks} tracked masks{extra}"
    if track is None:
        return text
    if m.tracks is None or track not in m.track_rows:
        return text + f"\n\ntrack {track}: not in tracks.npz"
    frames, _ = m.tracks.detections(m.track_rows[track])
    lm = m.landmark_of.get(track)
    where = "no landmark (not triangulated or dropped)" if lm is None else \
        "landmark at ({:.2f}, {:.2f}, {:.2f}) m, σ = {:.3f} m".format(
            *m.mu[lm], float(np.sqrt(np.trace(m.run.map.cov[lm]) / 3)))
    return text + f"\n\ntrack **{track}**: {len(frames)} detections, frames {frames.min()}–{frames.max()}; {where}"
