"""Applications of the pipeline: the named experiments (``vista experiment``) and the demo pair.

``model`` says what an experiment is (flights, conditions, fleets, methods); one module per
experiment (``highbay``, ``seasons``, ``ablation``, ``cost``, ``quick``, ``fleet``) declares it,
``registry`` names them all; ``steps`` are the resumable steps (simulate, map, search, evaluate,
ORB) and their Dask tasks, ``pooling`` the figures over flight pairs, ``tables`` the Markdown
and plots, ``runner`` runs an experiment (``run_experiment``); ``demo`` is ``vista demo``'s pair.
"""
