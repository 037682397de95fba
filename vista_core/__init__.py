"""VISTA: monocular, object-based global localisation between two camera maps.

The pipeline, one subpackage per stage: ``frontend`` (segmentation and tracking),
``mapping`` (triangulated landmarks, run folders), ``matching`` (submaps, CLIPPER search),
``localization`` (the map-level answer, fleets) and ``evaluation``. Their supports: ``data``
(the sequence layout and file I/O), ``runtime`` (threads, processes, Dask), ``simulation``
(the synthetic world) and ``baselines``. ``experiments`` holds the applications; ``params``
every threshold, ``errors`` the error types, ``cli`` the ``vista`` command.
"""

__version__ = "0.1.0"
