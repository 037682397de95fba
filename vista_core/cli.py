"""The ``vista`` command line: one sub-command per pipeline stage.

Each command imports its stage (and ``params``, whose dataclasses take longer to build than the
rest of this module to import) inside its function, on purpose: the stages bring numpy, OpenCV,
SciPy and gtsam, so ``import vista_core.cli`` stays light, ``vista --help`` and a command's first
line come at once, and a command loads only its own stage. The parser's choices (scenes,
seasons, trackers, experiments) are read when it is built, for the same reason.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from vista_core.errors import VistaError


def add_params_args(p: argparse.ArgumentParser) -> None:
    """``--preset`` and ``--params``, read by ``load_params``: for every command that takes parameters,
    also those of other packages' CLIs (the viewer's ``view`` and ``demo``)."""
    p.add_argument("--preset", default=None, help="parameter preset: exp0, exp1 (default), forest; by scale: "
                                                       "desk, room (the default), field")
    p.add_argument("--params", type=Path, default=None, help="YAML or TOML parameter file (over the preset)")


def _add_stage_args(p: argparse.ArgumentParser) -> None:
    """Options shared by the stages that write a folder: parameters, pool size, overwrite, quiet."""
    add_params_args(p)
    p.add_argument("--workers", type=int, default=0, help="processes (0 = all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true")


def _count_arg(text: str) -> int:
    """A whole number 0..4096 (argparse type)."""
    if not text.strip().isdigit() or int(text) > 4096:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number in 0..4096")
    return int(text)


def _add_allow_self(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-self", action="store_true",
                   help="accept RUN_A and RUN_B holding one map (the same folder, a copy, or the same sequence and "
                        "parameters); refused otherwise")


def load_params(args: argparse.Namespace):
    """The parameters ``add_params_args``' options name: the preset (default exp1), then the file over it."""
    from vista_core import params as P
    base = P.preset(args.preset) if getattr(args, "preset", None) else P.VistaParams()
    if getattr(args, "params", None):
        return P.load(args.params, base)
    return base


def _announce(args: argparse.Namespace, text: str) -> None:
    """The command's first line, at once (before the heavy imports), unless --quiet."""
    if not getattr(args, "quiet", False):
        print(f"[{args.command}] {text}", flush=True)


def cmd_simulate(args: argparse.Namespace) -> int:
    _announce(args, f"{args.scene}, {args.camera} camera -> {args.out}")
    from vista_core.simulation.simulate import SimulationConfig, simulate
    cfg = SimulationConfig(scene=args.scene, camera=args.camera, season=args.season, trajectory=args.trajectory,
                           frames=args.frames, seed=args.seed, world_seed=args.world_seed, width=args.width,
                           height=args.height, fx=args.fx if args.fx else args.width * 500 / 640,
                           fy=args.fy if args.fy else (args.fx if args.fx else args.width * 500 / 640),
                           tilt=args.tilt, altitude=args.altitude, drift=args.drift, noise=args.noise,
                           image_format=args.image_format, workers=args.workers, odom_frame=args.odom_frame, coverage=args.coverage,
                           distortion=tuple(args.distortion) if args.distortion else ())
    res = simulate(cfg, args.out, overwrite=args.overwrite, progress=not args.quiet)
    c = res.config
    print(f"wrote {res.path}: {res.frames} frames {c.width}x{c.height}, scene {c.scene}, camera {c.camera} "
          f"(tilt {c.tilt:.0f} deg, altitude {c.altitude:.1f} m), season {c.season}, trajectory {c.trajectory}, "
          f"path {res.path_length_m:.1f} m, {res.objects} ground-truth objects; "
          f"{res.seconds:.1f} s ({res.render_fps:.1f} frames/s rendering)")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    # no first line here: check is quick and scripts read its stdout ("ok" or nothing)
    from vista_core.data.sequence import check_sequence, load_sequence, summary
    seq = load_sequence(args.sequence)
    if not args.quick:
        check_sequence(seq, progress=not args.quiet)
    print(summary(seq))
    print("ok")
    return 0


def cmd_params(args: argparse.Namespace) -> int:
    from vista_core import params as P
    prm = load_params(args)
    if args.save:
        P.save(prm, args.save)
        print(f"wrote {args.save}")
    elif args.format == "table":
        print(P.describe(prm))
    elif args.format == "markdown":
        print(P.describe_markdown(prm))
    else:
        print(P.dumps(prm, args.format), end="")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    _announce(args, f"{args.sequence} -> {args.out} ({args.tracker} tracker)")
    from vista_core.mapping.runs import run_map
    info = run_map(args.sequence, args.out, load_params(args), args.tracker, args.overwrite, args.workers,
                   progress=not args.quiet, allow_empty=args.allow_empty)
    if info["status"] == "empty":
        print(f"vista map: warning: {args.out} has no landmarks (run.json status empty): no track could be "
              f"triangulated ({info['empty_reason']})", file=sys.stderr)
    reasons = ", ".join(f"{k} {v}" for k, v in info["discarded"].items() if v and k != "ok") or "none"
    per_landmark = f" ({info['map_bytes_per_landmark']:.1f} per landmark)" if info["landmarks"] else ""
    per_track = f"{info['triangulation_ms_per_track']:.2f} ms per track; " if info["tracks"] else ""
    print(f"wrote {args.out}: {info['landmarks']} landmarks from {info['tracks']} tracks "
          f"(discarded: {reasons}); map {info['map_bytes']} bytes{per_landmark}; {per_track}{info['total_s']:.1f} s")
    tri = info.get("triangulation")
    if tri:
        par, sig = tri["kept_parallax_deg"], tri["kept_pixel_sigma"]
        print(f"kept {tri['kept']} of {tri['tracks']} tracks ({100 * tri['kept_share']:.1f} %); noise "
              f"{tri['noise_model']}: sequence σ {tri['sequence_pixel_sigma']:.2f} px"
              + (f", kept tracks' σ median {sig['median']:.2f} px" if sig else "")
              + (f"; parallax of kept tracks median {par['median']:.1f}° (p10 {par['p10']:.1f}°)" if par else ""))
        timing = tri.get("image_timing") or {}
        if timing.get("mode") == "estimate":
            print(f"image timing (estimated from the tracks' residuals): offset {1000 * timing['offset_s']:.1f} "
                  f"± {1000 * timing['offset_sigma_s']:.1f} ms, rolling-shutter readout {1000 * timing['readout_s']:.1f} "
                  f"± {1000 * timing['readout_sigma_s']:.1f} ms")
        elif timing.get("readout_s"):
            print(f"rolling-shutter readout {1000 * timing['readout_s']:.1f} ms (camera.json)")
        mount = tri.get("camera_mount") or {}
        if mount.get("mode") == "estimate":
            u = mount["uncertainty"]
            print("camera mount against the poses (estimated from the tracks' residuals), carried as: translation "
                  + " ".join(f"{1000 * v:.1f}" for v in u[:3]) + " mm, rotation "
                  + " ".join(f"{math.degrees(v):.2f}" for v in u[3:]) + "° (camera x y z)")
    return 0


def _refuse_self(args: argparse.Namespace) -> None:
    """A map against itself, unless ``--allow-self``: a RunError (exit 2) before any search starts."""
    if args.allow_self:
        return
    from vista_core.mapping.runs import RunError, load_run, same_map
    why = same_map(load_run(args.run_a), load_run(args.run_b))
    if why is not None:
        raise RunError(f"{args.run_a} and {args.run_b} are {why}: a map against itself matches everywhere "
                       f"(--allow-self if that is meant)")


def cmd_match(args: argparse.Namespace) -> int:
    _refuse_self(args)
    _announce(args, f"{args.run_a} x {args.run_b} -> {args.out}")
    from vista_core.runtime.cluster import executor_for
    from vista_core.mapping.runs import load_run
    from vista_core.matching.match_files import run_match
    params = load_params(args)
    if args.cluster.kind != "local":  # a bad run is named before any cluster is reached
        load_run(args.run_a), load_run(args.run_b)
    with executor_for(args.cluster, args.workers) as executor:
        info = run_match(args.run_a, args.run_b, args.out, params, args.overwrite, args.workers,
                         progress=not args.quiet, cluster=executor)
    t = info["time_per_pair_ms"]
    print(f"wrote {args.out}: {info['n_pairs']} submap pairs ({info['submaps_a']} x {info['submaps_b']}), "
          f"{info['hypotheses_at_default_s_max']} hypotheses at the default S_max; "
          f"{t['mean']:.1f} ± {t['std']:.1f} ms per pair; {info['wall_s']:.1f} s")
    return 0


def cmd_localize_online(args: argparse.Namespace) -> int:
    _announce(args, f"{args.online} streamed against {args.run_a} -> {args.out}")
    from vista_core.localization.replay import parse_speed, run_online
    speed = parse_speed(args.speed)
    info = run_online(args.run_a, args.online, args.out, load_params(args), speed, args.overwrite, args.workers,
                      args.cluster, say=None if args.quiet else (lambda line: print(line, flush=True)))
    o = info["online"]
    first = "never localized" if o["first_localized_frame"] is None else \
        f"first localized at frame {o['first_localized_frame']} ({o['first_localized_s']:.1f} s into the flight)"
    print(f"wrote {args.out / 'loc.json'}: {info['status']} (confidence {info['confidence']:.2f}); {first}; "
          f"{o['updates']} updates; {o['flight_s']:.1f} s of flight in {o['wall_s']:.1f} s "
          f"(real-time factor {o['real_time_factor']})")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    if args.online is not None:
        if args.run_b is not None or args.match is not None:
            raise VistaError("vista localize --online takes one run (the reference) and no --match")
        return cmd_localize_online(args)
    if args.run_b is None:
        raise VistaError("vista localize needs RUN_A and RUN_B (or RUN_A --online SEQUENCE)")
    _refuse_self(args)
    _announce(args, f"{args.run_b} in {args.run_a} -> {args.out}")
    from vista_core.localization.answer import run_localize
    if args.match is not None and args.cluster.kind != "local":
        print("vista localize: --cluster has no effect with --match (nothing is searched)", file=sys.stderr)
    info = run_localize(args.run_a, args.run_b, args.out, load_params(args), args.match, args.overwrite, args.workers,
                        progress=not args.quiet, cluster=args.cluster)
    where = ""
    if info["T_ab"] is not None:
        T = info["T_ab"]
        r, pch, y = info["roll_pitch_yaw_deg"]
        where = f"; T_AB: yaw {y:.1f}°, roll {r:.1f}°, pitch {pch:.1f}°, t = ({T[0][3]:.2f}, {T[1][3]:.2f}, {T[2][3]:.2f}) m"
    print(f"wrote {args.out / 'loc.json'}: {info['status']} (confidence {info['confidence']:.2f}, support "
          f"{info['support']:.0f} from {len(info['supporting_pairs'])} submap pairs, the next answer "
          f"{info['second_support']:.0f}){where}")
    return 0


def cmd_fleet(args: argparse.Namespace) -> int:
    from vista_core.localization.fleet import run_fleet
    data = run_fleet(args.runs, args.out, load_params(args), args.cluster, args.workers, args.overwrite, args.quiet,
                     progress=not args.quiet, at_once=args.pairs_at_once)
    used = sum(p["used"] for p in data["pairs"])
    rejected = sum(p["verdict"] == "rejected" for p in data["pairs"])
    t = data["timings"]
    print(f"wrote {args.out / 'fleet.json'}: {data['placed']} of {data['n_maps']} maps placed in map "
          f"{data['reference']}'s frame; {len(data['pairs'])} pairs: {used} used, {rejected} rejected, "
          f"{len(data['pairs']) - used - rejected} not localised; {t['pairs_computed']} pairs searched, "
          f"{t['pairs_reused']} reused ({t['pairs_at_once']} at once); {t['total_s']:.1f} s")
    return 0


def _method_list(text: str) -> tuple[str, ...]:
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    if not methods:
        raise argparse.ArgumentTypeError("give at least one method")
    return methods


def cmd_experiment(args: argparse.Namespace) -> int:
    _announce(args, f"{args.name} -> {args.out}")
    from vista_core.experiments.runner import run_experiment
    run_experiment(args.name, args.out, args.workers, args.quiet, seeds=args.seeds, cluster=args.cluster,
                   methods=args.methods)
    print(f"wrote {args.out / f'results-{args.name}.md'} and {args.out / f'results-{args.name}.json'}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    print(f"[evaluate] {args.match}", flush=True)
    from vista_core.evaluation.protocol import run_evaluate
    params = load_params(args) if (args.preset or args.params) else None
    res = run_evaluate(args.match, args.json, args.plot, params)
    for k, acc in (res.get("landmark_accuracy") or {}).items():
        print(f"map {k.upper()}: {landmark_line(acc)}")
    if "recall_at_precision" not in res:
        print("no groundtruth.json: no precision/recall" + (f"; wrote {args.json}" if args.json else ""))
        return 0
    r = res["recall_at_precision"]
    print(f"pairs {res['n_pairs']}, relevant {res['n_relevant']}, correct transforms {res['n_correct']}")
    print(f"recall at precision 100/90/80 %: {r['100']:.3f} / {r['90']:.3f} / {r['80']:.3f}")
    t = res["time_per_pair_ms"]
    print(f"time per pair {t['mean']:.1f} ± {t['std']:.1f} ms; map bytes A {res['map_bytes']['a']}, B {res['map_bytes']['b']}")
    protos = res.get("protocols", {})
    if protos:
        print("relevant pairs and R@100/90/80 by protocol: " + "; ".join(
            f"{name} {v['n_relevant']}: {v['recall_at_precision']['100']:.2f}/{v['recall_at_precision']['90']:.2f}/"
            f"{v['recall_at_precision']['80']:.2f}" for name, v in protos.items()))
    loc = res.get("localization")
    if loc:
        err = loc["error"]
        tail = "" if err is None else (f": error {err['translation_m']:.3f} m, yaw {err['yaw_deg']:.2f}°, roll "
                                       f"{err['roll_deg']:.2f}°, pitch {err['pitch_deg']:.2f}° -> "
                                       f"{'success' if loc['success'] else 'failure'}")
        print(f"localisation {loc['status']} (confidence {loc['confidence']:.2f}){tail}")
    for k in ("a", "b"):
        m = res["map_accuracy"][k]
        if m["rmse_xy_m"] is not None:
            print(f"map {k.upper()}: rmse_xy {m['rmse_xy_m']:.3f} m, rmse {m['rmse_m']:.3f} m, "
                  f"objects within 0.2 m (xy) {m['objects_within_0.2m_xy']:.3f}")
    if args.json:
        print(f"wrote {args.json}")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def landmark_line(acc: dict) -> str:
    """One line of landmark accuracy (``vista_core.evaluation.landmarks``)."""
    if not acc.get("landmarks"):
        return f"no landmark has a {acc.get('truth', 'depth')} truth"
    d, c = acc["depth_error"], acc["calibration"]
    return (f"{acc['landmarks']} of {acc['landmarks_in_map']} landmarks against {acc['truth']}: depth error median "
            f"{100 * d['median']:.1f} %, p90 {100 * d['p90']:.1f} %, within 10 % {100 * d['within_10_percent']:.1f} %; "
            f"within 1σ/2σ along the ray {100 * c['within_1_sigma']:.1f} / {100 * c['within_2_sigma']:.1f} % "
            f"(calibrated: 68.3 / 95.4 %), NEES median {c['nees_median']} (calibrated: 2.37)")


def cmd_track_quality(args: argparse.Namespace) -> int:
    import json
    import cv2
    from vista_core.data.files import atomic_write_text
    from vista_core.mapping.runs import RunError, load_run
    from vista_core.frontend.quality import track_quality
    from vista_core.evaluation.landmarks import has_depth, landmark_accuracy
    run = load_run(args.run)
    seq = run.sequence()
    if seq.mask_paths is None and has_depth(seq):
        # real imagery: no object masks, but depth to measure the landmarks against
        acc = landmark_accuracy(run, seq)
        print(landmark_line(acc))
        if args.json:
            atomic_write_text(args.json, json.dumps({"landmark_accuracy": acc}, indent=2) + "\n")
        return 0
    masks = run.root / "masks"
    if not masks.is_dir():
        raise RunError(f"{masks}: missing (only the auto-segmentation tracker writes its masks)")
    if seq.mask_paths is None:
        raise RunError(f"{seq.root / 'masks'}: the sequence has no ground-truth masks (nor depth images) to compare with")
    prm = load_params(args)

    def pairs():
        for i in range(len(seq)):
            m = cv2.imread(str(masks / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            if m is None:
                raise RunError(f"{masks / f'{i:06d}.png'}: missing or unreadable")
            yield m, seq.mask(i)

    q = track_quality(pairs(), prm.mapping.min_detections)
    print(", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in q.items()))
    if has_depth(seq):
        q["landmark_accuracy"] = landmark_accuracy(run, seq)
        print(landmark_line(q["landmark_accuracy"]))
    if args.json:
        atomic_write_text(args.json, json.dumps(q, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from vista_core.runtime.cluster import add_cluster_argument
    from vista_core.mapping.runs import TRACKERS
    from vista_core.simulation.appearance import SEASONS
    from vista_core.simulation.layout import SCENES
    from vista_core.simulation.trajectories import TRAJECTORIES

    parser = argparse.ArgumentParser(prog="vista", description="VISTA: object-based global localisation between two camera maps")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="render a simulated camera sequence with ground truth")
    p.add_argument("--scene", required=True, choices=SCENES)
    p.add_argument("--camera", default="nadir", choices=("nadir", "oblique"))
    p.add_argument("--season", default=None, help=f"forest only: {', '.join(SEASONS)} (default summer-1)")
    p.add_argument("--trajectory", default=None, choices=TRAJECTORIES,
                   help="default: lawnmower for nadir, loop for oblique")
    p.add_argument("--frames", type=int, default=None, help="default: 300 indoors, 400 in the forest")
    p.add_argument("--seed", type=int, default=0, help="odometry frame, drift and sensor noise")
    p.add_argument("--world-seed", type=int, default=0, help="object layout (shared by all sequences of a scene)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fx", type=float, default=None, help="focal length in px (default 500 at 640 wide)")
    p.add_argument("--fy", type=float, default=None)
    p.add_argument("--distortion", type=float, nargs="+", default=None, metavar="K", help="k1 k2 p1 p2 [k3]")
    p.add_argument("--tilt", type=float, default=None, help="deg off nadir (oblique default 45)")
    p.add_argument("--altitude", type=float, default=None, help="m above the ground")
    p.add_argument("--drift", type=float, default=1.0, help="odometry drift scale; 0 = none")
    p.add_argument("--coverage", type=float, default=1.0,
                   help="share of the object area's width and length the flight covers, centred (default 1)")
    p.add_argument("--odom-frame", default="random", choices=("random", "takeoff"),
                   help="random: each flight's odometry frame has its own yaw and offset (default); takeoff: "
                        "flights start from one pad, frames a few degrees apart")
    p.add_argument("--noise", type=float, default=2.5, help="sensor noise std, grey levels")
    p.add_argument("--image-format", default="jpg", choices=("jpg", "png"))
    p.add_argument("--workers", type=int, default=0, help="render processes (0 = all cores)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("check", help="load and validate a sequence, print a summary")
    p.add_argument("sequence", type=Path)
    p.add_argument("--quick", action="store_true", help="check headers only, do not decode every image")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("params", help="print, check or save the parameters")
    add_params_args(p)
    p.add_argument("--format", default="table", choices=("table", "markdown", "yaml", "toml"))
    p.add_argument("--save", type=Path, default=None, help="write to a .yaml/.yml/.toml file")
    p.set_defaults(func=cmd_params)

    p = sub.add_parser("map", help="track objects and triangulate them into a landmark map")
    p.add_argument("sequence", type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--tracker", default="auto", choices=TRACKERS,
                   help="auto: the auto-segmentation tracker with the backends the parameters name (default); "
                        "groundtruth: tracks from the sequence's masks/")
    p.add_argument("--allow-empty", action="store_true",
                   help="write the run even if no track triangulates (run.json status empty, a warning, exit 0); "
                        "without it such a map is an error (exit 2, nothing written)")
    _add_stage_args(p)
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("match", help="all-to-all submap correspondence search between two runs")
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--out", required=True, type=Path)
    _add_stage_args(p)
    _add_allow_self(p)
    add_cluster_argument(p)
    p.set_defaults(func=cmd_match)

    p = sub.add_parser("evaluate", help="precision/recall and map accuracy of a match against ground truth")
    p.add_argument("match", type=Path)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plot", type=Path, default=None, help="precision-recall curve, PNG")
    add_params_args(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("localize", help="where map B sits in map A: the submap pairs' transforms clustered and refined")
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path, nargs="?", default=None, help="map B's run (not with --online)")
    p.add_argument("--online", type=Path, default=None, metavar="SEQUENCE",
                   help="stream SEQUENCE's frames at their timestamps, map B growing, and write LOC/events.jsonl "
                        "as the answer changes (loc.json, run/ and match/ at the end)")
    p.add_argument("--speed", default="max", help="--online: replay speed over real time (1: the timestamps' "
                                                   "pace), or max (default: as fast as it can)")
    p.add_argument("--match", type=Path, default=None, help="a `vista match` folder of RUN_A x RUN_B (else it is searched)")
    p.add_argument("--out", required=True, type=Path, help="folder for loc.json (and match/ when searched)")
    _add_stage_args(p)
    _add_allow_self(p)
    add_cluster_argument(p)
    p.set_defaults(func=cmd_localize)

    p = sub.add_parser("fleet", help="localise every pair of maps and put them all in one frame (pose graph)")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="two or more `vista map` folders")
    p.add_argument("--out", required=True, type=Path,
                   help="fleet folder: fleet.json, pairs/I-J/, landmarks.ply/.glb (an existing one resumes)")
    add_params_args(p)
    p.add_argument("--workers", type=int, default=0, help="threads per search here (0 = all cores)")
    p.add_argument("--overwrite", action="store_true", help="search every pair again (also for another run list)")
    p.add_argument("--quiet", action="store_true")
    add_cluster_argument(p)
    p.add_argument("--pairs-at-once", type=_count_arg, default=0, metavar="N",
                   help="with a Dask --cluster: map pairs localised at once, each in a process here with its own "
                        "client of the cluster (0 = this machine's cores, at least 2; 1 = one after another); "
                        "the answers are the same")
    p.set_defaults(func=cmd_fleet)

    from vista_core.experiments.registry import EXPERIMENTS
    p = sub.add_parser("experiment", help="run a named experiment end to end (resumable): tables, curves, JSON")
    p.add_argument("name", choices=tuple(EXPERIMENTS))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=0, help="processes (0 = all cores)")
    p.add_argument("--seeds", type=int, default=None, help="flight pairs per condition (default: the experiment's, 10)")
    p.add_argument("--methods", type=_method_list, default=None, metavar="M,M,...",
                   help="run only these methods, e.g. vista-topk,sos-match (default: every condition's own); "
                        "a later run with more reuses what is done")
    p.add_argument("--quiet", action="store_true")
    add_cluster_argument(p)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("track-quality", help="purity, id switches, fragmentation, coverage of a run's tracks")
    p.add_argument("run", type=Path)
    p.add_argument("--json", type=Path, default=None)
    add_params_args(p)
    p.set_defaults(func=cmd_track_quality)

    from vista_core.data.importers import add_import_parser
    add_import_parser(sub)

    # commands of other packages (the viewer's `view` and `demo`): the core does not import them
    from importlib.metadata import entry_points
    for ep in sorted(entry_points(group="vista.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def _one_line(exc: object) -> str:
    text = " ".join(str(exc).split())
    text = text if len(text) <= 2000 else text[:2000] + " ..."
    # a file name that is not valid UTF-8 must not make the report itself fail
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (VistaError, FileExistsError) as exc:
        print(f"vista {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # the disk or the system refused (permissions, full disk): not a bug of ours
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"vista {args.command}: error: {_one_line(where + str(exc.strerror or exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vista {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
