"""The project's error types: every refusal of bad input is a ``VistaError``.

Each stage has its own subclass (``DatasetError``, ``ParameterError``, ``MapFormatError``, ...),
defined beside the code that raises it. Their messages start with the file at fault (and,
for text, the line). The command line reports any ``VistaError`` in one line and exits 2;
anything else escaping a loader is a bug.
"""

from __future__ import annotations


class VistaError(ValueError):
    """Bad input or a request that cannot run; ``str()`` says which file and why."""
