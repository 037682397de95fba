"""``cost``: the highbay conditions' map sizes and search times alone, beside the paper's."""

from __future__ import annotations

from dataclasses import replace

from vista_core.experiments import highbay

# map size (MB), runtime per comparison (s), std (s): the paper's figures on real data, never measured here
PAPER_COST = {"SOS-Match": (0.62, 5.24, 1.37), "ORB + RANSAC": (101.4, 4663.3, 15.3), "AnyLoc": (708.6, 0.12, 0.003),
              "SuperPoint + SuperGlue": (1811.0, 67.22, 0.72), "LoFTR": (1102.3, 245.58, 0.08),
              "VISTA": (0.59, 1.08, 0.67)}

EXPERIMENT = replace(highbay.EXPERIMENT, name="cost", tables=("cost",))
