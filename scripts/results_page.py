"""Collect `vista experiment` outputs into docs/RESULTS.md's tables and plots.

    python scripts/results_page.py RESULTS_ROOT [--out docs/results_tables.md]

RESULTS_ROOT holds one folder per experiment (highbay/, seasons/, ablation/, ...), each made
by `vista experiment NAME --out RESULTS_ROOT/NAME`. The tables are written to ``--out`` and
the precision-recall plots copied to docs/images/results/; docs/RESULTS.md includes them with
the commentary around them.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results_tables.md")
    args = ap.parse_args()
    images = ROOT / "docs" / "images" / "results"
    images.mkdir(parents=True, exist_ok=True)
    parts = []
    for name in ("highbay", "seasons", "cost", "ablation"):
        folder = args.root / name
        md = folder / "results.md"
        if not md.exists():
            continue
        text = md.read_text(encoding="utf-8").replace("# Experiment", "## Experiment", 1)
        text = text.replace("\n## ", "\n### ").replace("\n### Experiment", "\n## Experiment")
        parts.append(text)
        for png in sorted(folder.glob("pr-*.png")):
            target = images / f"{name}-{png.name}"
            shutil.copyfile(png, target)
            parts.append(f"![{png.stem}](images/results/{target.name})\n")
    from vista_core.io_utils import atomic_write_text
    atomic_write_text(args.out, "\n".join(parts))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
