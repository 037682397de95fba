"""``quick``: small versions of every table, for the tests: short flights over the hall's middle, small
submaps, two flight pairs."""

from __future__ import annotations

from vista_core.experiments.model import Condition, Experiment, Flight

EXPERIMENT = Experiment("quick", (
    Condition("highbay-1 nadir/nadir", Flight("highbay-1", frames=40, coverage=0.3),
              Flight("highbay-1", frames=40, coverage=0.3), methods=("vista", "vista-size", "sos-match", "orb"),
              overrides=(("submaps", "max_landmarks", 12),)),
    Condition("highbay-1, maps that do not overlap", Flight("highbay-1", frames=40, coverage=0.3),
              Flight("highbay-1", frames=40, coverage=0.3), methods=("vista",), overlapping=False,
              overrides=(("submaps", "max_landmarks", 12),))),
    seeds=2, tables=("localization", "recall", "ablation", "cost"))
