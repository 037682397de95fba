"""The viewer's ``vista`` sub-commands (``view``, ``demo``), registered through the ``vista.commands`` entry points."""

from __future__ import annotations

import argparse
from pathlib import Path


def _server_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--workers", type=int, default=0, help="threads for re-matching (0 = all cores)")
    p.add_argument("--verbose", action="store_true", help="show viser's own banner and logs")
    p.add_argument("--remote-control", action="store_true",
                   help="with --host beyond loopback: let viewers on other machines move the shared thresholds "
                        "(each move re-runs the search for all); without it they are read-only")


def _announce_exposure(args: argparse.Namespace, controls: bool = True) -> None:
    """One line when the server is reachable from other machines (``controls`` False: a view without thresholds)."""
    from vista_viewer.access import exposure_note
    note = exposure_note(args.host, args.port, args.remote_control if controls else None)
    if note is not None:
        print(note, flush=True)


def cmd_view_online(args: argparse.Namespace) -> int:
    """``vista view REF_RUN --online SEQUENCE``: the online localisation, live."""
    from vista_core.errors import VistaError
    if args.run_b is not None or args.match is not None:
        raise VistaError("vista view --online takes one run (the reference), no RUN_B or --match")
    from vista_core.cli import load_params
    from vista_core.localization.replay import parse_speed
    from vista_core.runtime.cluster import executor_for
    if args.export is not None:
        return export_streamed(args)
    print(f"[view] streaming {args.online} against {args.run_a}", flush=True)
    from vista_viewer.live import serve_live
    speed = parse_speed(args.speed or "1")
    _announce_exposure(args, controls=False)
    with executor_for(args.cluster if args.cluster.kind != "local" else None, args.workers) as executor:
        serve_live(args.run_a, args.online, load_params(args), args.host, args.port, speed,
                   args.workers, executor, verbose=args.verbose)
    return 0


def export_streamed(args: argparse.Namespace) -> int:
    """``vista view REF_RUN --online SEQUENCE --export DIR``: stream SEQUENCE (as fast as it goes, unless
    --speed says otherwise) into a LOC folder beside DIR, export its recording, remove the folder."""
    import shutil
    import os
    import tempfile
    from vista_core.cli import load_params
    from vista_core.localization.replay import parse_speed, run_online
    if args.export.exists() and not args.overwrite:  # refused before the stream, not after
        raise FileExistsError(f"{args.export} already exists (use --overwrite to replace it)")
    args.export.parent.mkdir(parents=True, exist_ok=True)
    speed = parse_speed(args.speed or "max")
    print(f"[view] streaming {args.online} against {args.run_a} for the recording", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{args.export.name}.{os.getpid()}.", suffix=".tmp", dir=args.export.parent))
    try:
        run_online(args.run_a, args.online, tmp / "loc", load_params(args), speed, overwrite=True,
                   workers=args.workers, cluster=args.cluster if args.cluster.kind != "local" else None,
                   say=lambda line: print(f"[view] {line}", flush=True))
        return export_online_run(tmp / "loc", args)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _say_how_to_open(done, folder: Path) -> None:
    """How to open an export written to ``folder``: its index.html when self-contained, or a static server."""
    opened = f"open {folder / 'index.html'} in a browser, or " if done.embedded else ""
    print(f"[view] {opened}serve it: {done.serve_command()}  then open {done.url()}", flush=True)


def export_online_run(loc: Path, args: argparse.Namespace) -> int:
    """``vista view LOC --export DIR``: the recording of a finished online run."""
    from vista_viewer.online_export import export_online
    done = export_online(loc, args.export, overwrite=args.overwrite)
    print(f"[view] exported the online run {loc}, a {done.duration_s:.0f} s recording "
          f"({done.recording_bytes / 1e6:.1f} MB) to {args.export}", flush=True)
    _say_how_to_open(done, args.export)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    if args.online is not None:
        return cmd_view_online(args)
    from vista_viewer.online_export import is_online_run
    if args.run_b is None and args.match is None and is_online_run(args.run_a):  # a LOC folder
        from vista_core.errors import VistaError
        if args.export is None:
            raise VistaError(f"{args.run_a}: an online run is shown as a recording: add --export DIR (or view "
                             f"its map with vista view REF_RUN {args.run_a / 'run'} --match {args.run_a / 'match'})")
        return export_online_run(args.run_a, args)
    if args.run_b is None and args.match is None and (args.run_a / "fleet.json").is_file():  # a FLEET folder
        from vista_viewer.fleet_view import serve_fleet
        _announce_exposure(args, controls=False)
        return serve_fleet(args.run_a, args.host, args.port, verbose=args.verbose) or 0
    print(f"[view] loading {' and '.join(str(r) for r in (args.run_a, args.run_b) if r)}"
          + (f" with the match {args.match}" if args.match else ""), flush=True)
    from vista_core.cli import load_params
    params = load_params(args) if (args.preset or args.params) else None
    if args.export is not None:
        return export(args, params)
    from vista_core.runtime.cluster import executor_for
    from vista_viewer.app import serve
    _announce_exposure(args)
    # --cluster: the inspector's re-match runs there (the selected pair stays here); local: threads here
    with executor_for(args.cluster if args.cluster.kind != "local" else None, args.workers) as executor:
        serve(args.run_a, args.run_b, args.match, params, args.host, args.port,
              args.workers if executor is None else executor, verbose=args.verbose,
              remote_control=args.remote_control)
    return 0


def export(args: argparse.Namespace, params) -> int:
    """``vista view ... --export DIR``: write the static demo, print how to serve it, exit."""
    from vista_viewer import state as ST
    from vista_viewer.export import export_demo
    if args.export.exists() and not args.overwrite:  # refused before minutes of loading, not after
        raise FileExistsError(f"{args.export} already exists (use --overwrite to replace it)")
    data = ST.load_data(args.run_a, args.run_b, args.match, params)
    done = export_demo(data, args.export, overwrite=args.overwrite, workers=args.workers)
    shown = f"pair A{done.pair[0]} × B{done.pair[1]}" if done.pair else "no pair"
    print(f"[view] exported {shown}, a {done.duration_s:.0f} s loop ({done.recording_bytes / 1e6:.1f} MB) to "
          f"{args.export}", flush=True)
    _say_how_to_open(done, args.export)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    print(f"[demo] preparing the default pair (highbay-1, nadir and oblique) under {args.data}/", flush=True)
    from vista_core.experiments import demo
    from vista_core.cli import load_params
    paths = demo.prepare(args.data, load_params(args), fresh=args.fresh, workers=args.workers)
    if args.no_view:
        return 0
    from vista_viewer.app import serve
    _announce_exposure(args)
    serve(paths.run("nadir"), paths.run("oblique"), paths.match, None, args.host, args.port, args.workers,
          verbose=args.verbose, remote_control=args.remote_control)
    return 0


def register_view(sub) -> None:
    from vista_core.cli import add_params_args as _add_params_args
    from vista_core.runtime.cluster import add_cluster_argument
    p = sub.add_parser("view", help="inspect runs and their match in the browser")
    p.add_argument("run_a", type=Path, metavar="RUN_A",
                   help="a run; or a FLEET folder; or, with --export, an online run's LOC folder (vista localize "
                        "--online) played as a recording")
    p.add_argument("run_b", type=Path, nargs="?", default=None, metavar="RUN_B")
    p.add_argument("--match", type=Path, default=None, help="a `vista match` folder of RUN_A x RUN_B")
    p.add_argument("--export", type=Path, default=None, metavar="DIR",
                   help="write a self-contained demo (viser's client and a recording of the scene) to DIR, servable "
                        "by any static file server, and exit")
    p.add_argument("--overwrite", action="store_true", help="with --export: replace DIR if it exists")
    p.add_argument("--online", type=Path, default=None, metavar="SEQUENCE",
                   help="stream SEQUENCE against RUN_A and show the online localisation as it happens")
    p.add_argument("--speed", default=None, help="--online: replay speed over real time (default 1; with --export: "
                                                 "max), or max")
    _add_params_args(p)
    _server_args(p)
    add_cluster_argument(p)
    p.set_defaults(func=cmd_view)


def register_demo(sub) -> None:
    from vista_core.cli import add_params_args as _add_params_args
    p = sub.add_parser("demo", help="the default pair in the inspector: the shipped runs and match (assets/demo) on "
                                    "sequences rendered here; --fresh builds them all here")
    p.add_argument("--data", type=Path, default=Path("data"), help="where the demo's sequences and results are cached")
    p.add_argument("--fresh", action="store_true",
                   help="make everything again from the simulator (track, map and search here, minutes), even when "
                        "cached, instead of serving the shipped runs and match")
    p.add_argument("--no-view", action="store_true", help="prepare everything, do not start the inspector")
    _add_params_args(p)
    _server_args(p)
    p.set_defaults(func=cmd_demo)
