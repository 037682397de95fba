"""Correspondence search (paper §III-B): submaps, CLIPPER, Arun's method, all-to-all search.

``submaps`` cuts a map into windows; ``engine`` (with ``clipper_jit``, and ``clipper``'s
settings and dsd rounding) finds the densest consistent set of associations per submap pair,
the product's one implementation; ``registration`` turns it into T_AB; ``search`` runs every
submap pair, on threads or a cluster (``rematch`` again, incrementally, for live thresholds,
through the same ``search.PairRunner``). ``clipper_reference`` is the NumPy reference the
compiled path is tested and benchmarked against; the product never runs it.
"""
