"""Write constraints.txt: the exact versions of VISTA's dependencies (with the test extra), as
installed in the running environment, for `pip install -c constraints.txt -e '.[test]'`.

Run it with the environment's python from the repository root, after the tests passed there:
    .venv/bin/python scripts/constraints.py
Only VISTA's dependency closure is written, not whatever else the environment holds.
"""

from __future__ import annotations

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def closure(requirements: list[str]) -> dict[str, str]:
    """Installed name -> version for ``requirements`` and everything they require, extras followed."""
    todo = [Requirement(r) for r in requirements]
    seen: set[tuple[str, tuple[str, ...]]] = set()
    found: dict[str, str] = {}
    while todo:
        req = todo.pop()
        key = (canonicalize_name(req.name), tuple(sorted(req.extras)))
        if key in seen:
            continue
        seen.add(key)
        dist = metadata.distribution(req.name)
        found[dist.metadata["Name"]] = dist.version
        for text in dist.requires or []:
            sub = Requirement(text)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in (req.extras or {""})):
                todo.append(sub)
    return found


def main() -> int:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    pins = closure(project["dependencies"] + project["optional-dependencies"]["test"])
    lines = [f"# The versions VISTA was tested with (Python {sys.version.split()[0]}); made by scripts/constraints.py.",
             "# Exact reproduction: pip install -c constraints.txt -e '.[test]'"]
    lines += [f"{name}=={version}" for name, version in sorted(pins.items(), key=lambda kv: kv[0].lower())]
    (ROOT / "constraints.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {ROOT / 'constraints.txt'}: {len(pins)} packages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
