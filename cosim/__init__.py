"""Co-simulation: scenario, faults, nodes, plant bridge, assembly, the engine and its two clocks,
records, checkpoints, real-time processes, experiments and the CLI (see docs/design.md)."""
