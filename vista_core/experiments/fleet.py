"""``fleet`` and ``fleet-quick``: many flights over one world, put in one frame by ``vista fleet``."""

from __future__ import annotations

from vista_core.experiments.model import COVERAGE, FOREST_FRAMES, HIGHBAY_FRAMES, Experiment, FleetCase, Flight


def cases(frames_h: int = HIGHBAY_FRAMES, frames_f: int = FOREST_FRAMES) -> tuple[FleetCase, ...]:
    """highbay-1 seen by 3 nadir and 3 oblique flights; the forest in 6 seasons (summer, winter, spring)."""
    h = lambda cam, traj, seed: Flight("highbay-1", cam, traj, seed=seed, frames=frames_h, coverage=COVERAGE)  # noqa: E731
    highbay = FleetCase("highbay-1, 3 nadir + 3 oblique",
                        (h("nadir", "lawnmower", 0), h("nadir", "lawnmower-cross", 1), h("nadir", "lawnmower", 2),
                         h("oblique", "loop", 3), h("oblique", "random", 4), h("oblique", "loop", 5)))
    forest = FleetCase("forest, 6 maps over 3 seasons",
                       tuple(Flight("forest", "nadir", "lawnmower", season, seed=k, frames=frames_f, coverage=COVERAGE)
                             for k, season in enumerate(("summer-1", "summer-2", "winter-1", "winter-2",
                                                         "early-spring", "late-spring"))), "forest")
    return highbay, forest


EXPERIMENT = Experiment("fleet", (), seeds=1, tables=("fleet",), fleets=cases(),
                        note="Each world's flights are mapped and put in one frame by `vista fleet`.")

# for the tests: three short groundtruth-tracked highbay flights over the hall's middle, small submaps
QUICK = Experiment("fleet-quick", (), seeds=1, tables=("fleet",), fleets=(
    FleetCase("highbay-1, 2 nadir + 1 oblique",
              (Flight("highbay-1", "nadir", "lawnmower", seed=0, frames=40, coverage=0.4),
               Flight("highbay-1", "nadir", "lawnmower-cross", seed=1, frames=40, coverage=0.4),
               Flight("highbay-1", "oblique", "loop", seed=2, frames=40, coverage=0.4)),
              overrides=(("submaps", "max_landmarks", 12),), tracker="groundtruth"),))
