"""VISTA: monocular, object-based global localisation between two camera maps.

One module or subpackage per pipeline stage: ``dataset`` (the sequence layout),
``simulation`` (the synthetic world), ``params`` (every threshold), ``cli`` (the
``vista`` command).
"""

__version__ = "0.1.0"
