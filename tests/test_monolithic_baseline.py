"""The monolithic baseline of `benchmarks/bench_cosim.py` closes the same loop in its three forms.

The benchmark's ratios compare the co-simulation with `benchmarks/monolithic.py`; they mean
something only if its forms integrate the same plant: the hand-written RK4 of the plant
equations (numba, whole loop or per step) against the co-simulation's own FMU stepped through
fmpy (an independent implementation of the same equations, in C).
"""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def monolithic():
    # imported by name, as bench_cosim.py does: numba's on-disk cache records the module it
    # compiled in, and a module loaded from a spec outside sys.modules poisons that cache
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return importlib.import_module("monolithic")
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


@pytest.fixture(scope="module")
def runs(monolithic):
    sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").replace_run(duration=2.0)
    return {loop: monolithic.run(sc, loop) for loop in ("njit", "python", "fmu")}, sc


def test_forms_close_the_same_loop(runs):
    out, sc = runs
    _, pose_n, u_n = out["njit"]
    _, pose_p, u_p = out["python"]
    _, pose_f, u_f = out["fmu"]
    assert pose_n.shape == (sc.n_robots, sc.run.n_steps, 3)
    # the robots moved and the voltages are not trivial: the comparison below means something
    assert np.ptp(pose_n[:, :, :2], axis=1).min() > 0.05
    assert np.abs(u_n).max() > 1.0
    # the same kernels and the same RK4 step in two loops: the same floats
    np.testing.assert_array_equal(pose_p, pose_n)
    np.testing.assert_array_equal(u_p, u_n)
    # the C FMU integrates the same equations with the same substep: equal to rounding
    np.testing.assert_allclose(pose_f, pose_n, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u_f, u_n, rtol=0, atol=1e-10)  # measured: 4e-16 m, 8e-14 V over 2 s
