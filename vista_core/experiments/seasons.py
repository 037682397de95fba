"""``seasons``: the simulated forest flown in different seasons (the paper's Experiment 2), and maps that do not overlap."""

from __future__ import annotations

from vista_core.experiments.model import COVERAGE, FOREST_FRAMES, Condition, Experiment, Flight

SEASON_PAIRS = (("summer-1", "summer-2"), ("winter-1", "winter-2"), ("early-spring", "late-spring"),
                ("late-spring", "summer-2"))

# The paper's published figures (recall at 100/90/80 % precision, %) for reference, never measured here.
PAPER = {
    "summer-1 vs summer-2": {"SOS-Match": (25.6, 62.9, 62.9), "ORB + RANSAC": (46.9, 55.9, 57.3),
                             "AnyLoc": (0.0, 2.9, 11.7), "SuperPoint + SuperGlue": (52.8, 60.3, 61.3),
                             "LoFTR": (3.2, 4.1, 4.5), "VISTA": (68.6, 75.8, 77.2)},
    "winter-1 vs winter-2": {"SOS-Match": (12.4, 45.4, 46.5), "ORB + RANSAC": (9.9, 15.5, 16.5),
                             "AnyLoc": (0.0, 0.03, 0.06), "SuperPoint + SuperGlue": (62.6, 66.9, 67.5),
                             "LoFTR": (3.2, 4.1, 4.5), "VISTA": (67.9, 75.2, 77.0)},
    "early-spring vs late-spring": {"SOS-Match": (17.5, 31.0, 33.9), "ORB + RANSAC": (11.1, 24.5, 26.6),
                                    "AnyLoc": (0.0, 1.7, 3.8), "SuperPoint + SuperGlue": (22.4, 28.0, 29.1),
                                    "LoFTR": (3.2, 4.1, 4.5), "VISTA": (58.8, 76.5, 76.5)},
    "late-spring vs summer-2": {"SOS-Match": (12.7, 20.9, 23.5), "ORB + RANSAC": (1.2, 2.4, 2.8),
                                "AnyLoc": (0.0, 0.9, 1.8), "SuperPoint + SuperGlue": (17.8, 28.5, 30.5),
                                "LoFTR": (3.2, 4.1, 4.5), "VISTA": (60.0, 71.0, 73.3)},
}


def season(a: str, b: str, frames: int = FOREST_FRAMES) -> Condition:
    """Forest season ``a`` against season ``b``, every method."""
    return Condition(f"{a} vs {b}", Flight("forest", "nadir", "lawnmower", a, frames=frames, coverage=COVERAGE),
                     Flight("forest", "nadir", "lawnmower", b, frames=frames, coverage=COVERAGE), "forest",
                     ("vista", "vista-topk", "vista-size", "vista-prefilter", "id-order", "sos-match", "orb"))


EXPERIMENT = Experiment("seasons", tuple(season(a, b) for a, b in SEASON_PAIRS)
                        + (Condition("forest, maps that do not overlap",
                                     Flight("forest", "nadir", "lawnmower", "summer-1", frames=FOREST_FRAMES,
                                            coverage=COVERAGE),
                                     Flight("forest", "nadir", "lawnmower", "summer-2", frames=FOREST_FRAMES,
                                            coverage=COVERAGE),
                                     "forest", ("vista", "vista-topk", "vista-prefilter", "sos-match"),
                                     overlapping=False),))
