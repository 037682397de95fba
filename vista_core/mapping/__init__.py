"""Mapping (paper §III-A): per-track triangulation into a landmark map with covariances.

``triangulation`` solves each track with gtsam; ``landmark_map`` is the map file format and
its exports; ``runs`` is the stage itself (a sequence in, a run folder out).
"""
