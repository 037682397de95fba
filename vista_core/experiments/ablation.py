"""``ablation``: the prompts (mask, box, point), id-ordered submaps and the size term on highbay-1 nadir/oblique."""

from __future__ import annotations

from vista_core.experiments.model import COVERAGE, HIGHBAY_FRAMES, Condition, Experiment, Flight

EXPERIMENT = Experiment("ablation", (Condition("highbay-1 nadir/oblique",
                                               Flight("highbay-1", frames=HIGHBAY_FRAMES, coverage=COVERAGE),
                                               Flight("highbay-1", "oblique", "loop", frames=HIGHBAY_FRAMES,
                                                      coverage=COVERAGE),
                                               methods=("vista", "vista-box", "vista-point", "id-order",
                                                        "vista-size")),),
                        seeds=3, tables=("ablation", "recall"))
