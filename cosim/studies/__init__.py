"""Studies over many runs: the paper's experiments and report, sweeps, studies, the executor (Dask)."""
