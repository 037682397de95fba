"""The map-level answer (is map B in map A, and where) and fleets of maps placed in one frame."""
