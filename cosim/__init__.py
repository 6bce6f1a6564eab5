"""Co-simulation master, controller nodes, scenarios, observers, experiments and CLI."""
