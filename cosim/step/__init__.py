"""The compiled lockstep step (docs/compiled-step.md): node, bridge, faults, sampler rows, chunk."""
