"""wmr-cosim: FMI co-simulation of cooperating wheeled mobile robots over a CAN FD bus.

One import namespace over the repository's top-level folders (setuptools package-dir
mapping in pyproject.toml):

    wmr_cosim.plant_fmus   <- plant_fmus/   the WMRPlant FMU, its build and a numpy twin
    wmr_cosim.controller   <- controller/   the paper's control laws (pure numerics)
    wmr_cosim.bus          <- bus/          CAN FD catalog, codecs, weight transport, timing
    wmr_cosim.cosim        <- cosim/        assembly, engines, records, orchestration, CLI

and the two leaves every layer may import: `wmr_cosim.errors` (the one user-error root)
and `wmr_cosim.timebase` (integer nanoseconds, the seconds -> steps rule).
"""
__version__ = "0.2.0"

from . import jitcache as _jitcache

_jitcache.configure()  # before any compiled module: numba's cache named after the compiled sources
