"""Records of a run: trace, sampling, metrics, Rerun recording, plots, run directory."""
