"""The WMRPlant FMI 2.0 Co-Simulation FMU (C sources), its build, and a Python reference model."""
from .reference import INPUT_NAMES, OUTPUT_NAMES, PlantParams, PlantState, ReferencePlant

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "PlantParams", "PlantState", "ReferencePlant"]
