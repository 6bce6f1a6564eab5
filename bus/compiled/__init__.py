"""Compiled (numba, nopython) parts of the bus: frame buffers, codecs, weights, the bus model.

Conventions: docs/compiled-step.md. Nothing here imports the rest of the project except
`wmr_cosim.bus` itself and the leaves.
"""
