"""Which implementation serves each pluggable role of the front end, by name.

The one place a backend is registered: ``tracking.segmenter`` / ``tracking.propagator``
name an entry here, as hloc picks its extractors by name from a configuration. An entry is
``"module:Class"``; the class follows the contract in ``vista_core.frontend.backends``
(a ``Segmenter`` or a ``Propagator``) and carries its parameter section as ``Class.Params``.
The built-in backends' sections are declared in ``vista_core.params`` (which imports no
backend); ``register`` adds a backend at run time and gives ``params`` its section. Backend
modules are imported only when a backend is used or registered.
"""

from __future__ import annotations

import importlib
from typing import Any

from vista_core import params

SEGMENTERS: dict[str, str] = {
    "classical": "vista_core.frontend.classical:ClassicalSegmenter",
    "sam": "vista_core.frontend.sam:SamSegmenter",
}
PROPAGATORS: dict[str, str] = {
    "flow": "vista_core.frontend.flow:FlowPropagator",
    "sam2": "vista_core.frontend.sam2:Sam2Propagator",
}


def load(spec: str) -> Any:
    """The object a ``"module:attribute"`` entry names."""
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def register(kind: str, name: str, spec: str) -> None:
    """Add a backend at run time (``kind`` is ``"segmenter"`` or ``"propagator"``), before any
    ``VistaParams`` is built: its class is imported here and its ``Params`` becomes section ``name``."""
    table = {"segmenter": SEGMENTERS, "propagator": PROPAGATORS}.get(kind)
    if table is None:
        raise ValueError(f"unknown backend kind {kind!r} (use segmenter or propagator)")
    if name in SEGMENTERS or name in PROPAGATORS:
        raise ValueError(f"a backend named {name!r} is already registered")
    section = load(spec).Params
    table[name] = spec
    params.register_backend_section(kind, name, section)


def unregister(name: str) -> None:
    """Remove a backend added with ``register`` (and its parameter section)."""
    for table in (SEGMENTERS, PROPAGATORS):
        table.pop(name, None)
    params.unregister_backend_section(name)
