"""Real time (HIL): the plant and controller processes, the all-in-one run, the real-time levers, the start-up handshake."""
