"""Applications of the pipeline: the named experiments (``vista experiment``) and the demo pair."""
