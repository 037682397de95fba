"""Correspondence search (paper §III-B): submaps, CLIPPER, Arun's method, all-to-all search.

``submaps`` cuts a map into windows; ``clipper`` finds the densest consistent set of
associations; ``registration`` turns it into T_AB; ``search`` runs every submap pair
(``rematch`` again, incrementally, for live thresholds).
"""
