"""Data at the edges: the sequence layout, guarded file reads and atomic writes, npz checks, poses, provenance."""
