"""``highbay``: the indoor hall, nadir against nadir and against oblique flights (the paper's Experiment 1),
with odometry frames from take-off, the window grid on that frame, and maps that do not overlap."""

from __future__ import annotations

from dataclasses import replace

from vista_core.experiments.model import COVERAGE, HIGHBAY_FRAMES, Condition, Experiment, Flight

# The paper's published figures (recall at 100/90/80 % precision, %) for reference, never measured here.
PAPER = {
    "highbay-1 nadir/oblique": {"SOS-Match": (None, 0.4, 0.8), "ORB + RANSAC": (None, 0.2, 4.0),
                                "AnyLoc": (0.03, 1.0, 5.0), "SuperPoint + SuperGlue": (0.1, 11.0, 18.0),
                                "LoFTR": (0.3, 3.0, 4.0), "VISTA": (33.3, 33.3, 40.1)},
    "highbay-1 nadir/nadir": {"VISTA": (83.5, 88.6, 88.6)},
}


def conditions(frames: int = HIGHBAY_FRAMES) -> tuple[Condition, ...]:
    nadir = Flight("highbay-1", "nadir", "lawnmower", frames=frames, coverage=COVERAGE)
    oblique = Flight("highbay-1", "oblique", "loop", frames=frames, coverage=COVERAGE)
    take = lambda f: replace(f, odom_frame="takeoff")  # noqa: E731
    methods = ("vista", "vista-topk", "vista-prefilter", "sos-match", "orb")
    return (Condition("highbay-1 nadir/nadir", nadir, nadir, methods=methods),
            Condition("highbay-1 nadir/oblique", nadir, oblique, methods=methods),
            Condition("highbay-1 nadir/oblique, takeoff frames", take(nadir), take(oblique), methods=methods),
            # the same flights with the window grid on the (shared) odometry frame: windows coincide
            Condition("highbay-1 nadir/oblique, takeoff frames, grid on the frame", take(nadir), take(oblique),
                      methods=("vista", "vista-topk"), overrides=(("submaps", "grid_origin", "frame"),)),
            Condition("highbay-1, maps that do not overlap", nadir, nadir,
                      methods=("vista", "vista-topk", "vista-prefilter", "sos-match"), overlapping=False))


EXPERIMENT = Experiment("highbay", conditions())
