"""The robots' plant FMUs of a scenario, in its FMI version (``[plant] fmi = 2 | 3``): the
lockstep system (`cosim.step.system`) and the real-time plant side (`cosim.assembly`) open them
here."""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from ..parts import plant_of
from ..scenario import Scenario

__all__ = ["plant_fmu_path", "open_plants"]


def plant_fmu_path(sc: Scenario, fmu_path: str | Path | None = None) -> Path:
    """`fmu_path` (an FMU of the scenario's plant.fmi), or the cached build of that version."""
    if fmu_path is not None:
        return Path(fmu_path)
    from wmr_cosim.plant_fmus.build import default_fmu, default_fmu3

    return default_fmu3() if plant_of(sc).fmi == 3 else default_fmu()


def open_plants(sc: Scenario, fmu_path: str | Path | None = None, **kw) -> list:
    """One instance per robot, at its parameters and initial pose, of the scenario's plant FMU:
    `PlantFMU` (plant.fmi = 2) or `PlantFMU3` (3), both with the same methods; `kw` goes to the
    constructor (``compiled_log=True`` for stepping them from compiled code). On an error the
    instances opened so far are closed."""
    if plant_of(sc).fmi == 3:
        from wmr_cosim.plant_fmus.fmu3 import PlantFMU3 as cls
    else:
        from wmr_cosim.plant_fmus.fmu import PlantFMU as cls
    path = plant_fmu_path(sc, fmu_path)
    plants = []
    try:
        for rb in sc.robots:
            x, y, th, v, w = rb.initial_pose()
            plants.append(cls(path, params=asdict(rb.plant), x0=x, y0=y, theta0=th, v0=v, omega0=w, name=rb.name,
                              **kw))
    except BaseException:
        for p in plants:
            p.close()
        raise
    return plants
