"""The WMRPlant FMI 2.0 Co-Simulation FMU (C sources), its build, and a Python reference model.

``build_fmu``, ``build_all``, ``validate``, ``default_fmu``, ``default_fmu3`` (plant_fmus.build),
``PlantFMU``, ``PlantFMUError`` (plant_fmus.fmu, FMI 2.0) and ``PlantFMU3`` (plant_fmus.fmu3,
FMI 3.0) are imported lazily, so that using the reference model does not load fmpy.
"""
from .reference import INPUT_NAMES, OUTPUT_NAMES, PlantParams, PlantState, ReferencePlant

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "PlantParams", "PlantState", "ReferencePlant",
           "build_fmu", "build_all", "validate", "default_fmu", "default_fmu3", "PlantFMU", "PlantFMUError",
           "PlantFMU3"]

_LAZY = {"build_fmu": "build", "build_all": "build", "validate": "build", "default_fmu": "build",
         "default_fmu3": "build", "PlantFMU": "fmu", "PlantFMUError": "fmu", "PlantFMU3": "fmu3"}


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
