"""The WMRPlant FMI 2.0 Co-Simulation FMU (C sources), its build, and a Python reference model.

``build_fmu``, ``validate``, ``default_fmu`` (plant_fmus.build) and ``PlantFMU``,
``PlantFMUError`` (plant_fmus.fmu) are imported lazily, so that using the
reference model does not load fmpy.
"""
from .reference import INPUT_NAMES, OUTPUT_NAMES, PlantParams, PlantState, ReferencePlant

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "PlantParams", "PlantState", "ReferencePlant",
           "build_fmu", "validate", "default_fmu", "PlantFMU", "PlantFMUError"]

_LAZY = {"build_fmu": "build", "validate": "build", "default_fmu": "build",
         "PlantFMU": "fmu", "PlantFMUError": "fmu"}


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
