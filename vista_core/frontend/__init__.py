"""The front end (paper §III-A): auto-segmentation object tracking.

``tracker`` runs the paper's procedure over a sequence with a segmenter and a propagator
chosen by name (``backends`` lists them and their contract); ``tracks`` is the track file
format and the ground-truth tracker; ``quality`` scores tracks against ground-truth masks.
"""
