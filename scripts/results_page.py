"""Collect `vista experiment` outputs into docs/RESULTS.md's tables and plots.

    python scripts/results_page.py RESULTS_ROOT [--out docs/results_tables.md]

RESULTS_ROOT is the folder the experiments shared (`vista experiment NAME --out RESULTS_ROOT`),
holding results-NAME.md and pr-NAME-*.png. The tables are written to ``--out`` and
the precision-recall plots copied to docs/images/results/; docs/RESULTS.md includes them with
the commentary around them.
"""

from __future__ import annotations

import argparse
import re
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
    for name in ("highbay", "seasons", "ablation", "fleet"):
        md = args.root / f"results-{name}.md"
        if not md.exists():
            parts.append(f"## Experiment `{name}`\n\nNot run yet: `vista experiment {name} --out {args.root}`.\n")
            continue
        text = re.sub(r"^(#+) ", r"#\1 ", md.read_text(encoding="utf-8"), flags=re.M)  # one level down
        parts.append(text)
        for png in sorted(args.root.glob(f"pr-{name}-*.png")):
            shutil.copyfile(png, images / png.name)
            parts.append(f"![{png.stem}](images/results/{png.name})\n")
    from vista_core.data.files import atomic_write_text
    atomic_write_text(args.out, "\n".join(parts))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
