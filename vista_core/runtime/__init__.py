"""Where work runs: worker processes, threads, Dask clusters, progress bars. It knows nothing of the pipeline."""
