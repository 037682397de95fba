"""Which code made a result: digests of a stage's sources, so a changed stage never reuses an old result.

Used by the demo (its shipped search result) and the Dask cluster (its workers must run
the same search as the client).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

# the stage whose output the shipped result stands for; its digest covers every module it imports
SEARCH_ENTRY = "vista_core.matching.search"


def module_closure(entry: str) -> list[Path]:
    """Source files of ``entry`` and of every ``vista_core`` module it imports, transitively.

    Read from the sources' import statements (also those inside functions), so a module
    the search starts to use is covered without anyone listing it.
    """
    import ast
    root = Path(__file__).resolve().parents[2]
    seen: dict[str, Path] = {}
    todo = [entry]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        base = root / Path(*name.split("."))
        path = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
        if not path.is_file():
            continue
        seen[name] = path
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                todo.append(node.module)
                todo.extend(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                todo.extend(a.name for a in node.names)
        todo = [t for t in todo if t.split(".")[0] == "vista_core"]
    return sorted(seen.values())


def search_code_digest() -> str:
    """Digest of the modules a search result depends on: a changed search never reuses an old result."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for path in module_closure(SEARCH_ENTRY):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()
