"""Shared pytest fixtures."""
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The WMRPlant FMU, built (only if its sources changed) by plant_fmus.default_fmu()."""
    from wmr_cosim.plant_fmus import default_fmu

    return default_fmu()
