"""Every named experiment (``vista experiment NAME``), one module each, and the paper's figures they are shown beside.

Light on purpose: the CLI reads the names to build its parser."""

from __future__ import annotations

from vista_core.experiments import ablation, cost, fleet, highbay, online, quick, seasons
from vista_core.experiments.model import Experiment, ExperimentError

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    highbay.EXPERIMENT, seasons.EXPERIMENT, ablation.EXPERIMENT, quick.EXPERIMENT, fleet.EXPERIMENT, fleet.QUICK,
    cost.EXPERIMENT, online.EXPERIMENT, online.QUICK)}
EXPERIMENTS["all"] = Experiment("all", highbay.EXPERIMENT.conditions + seasons.EXPERIMENT.conditions)

# the paper's recall figures by condition name, and its cost figures by method
PAPER = {**highbay.PAPER, **seasons.PAPER}
PAPER_COST = cost.PAPER_COST


def experiment(name: str) -> Experiment:
    """The experiment called ``name``; an ExperimentError listing the known ones otherwise."""
    if name not in EXPERIMENTS:
        raise ExperimentError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    return EXPERIMENTS[name]
