"""The monolithic baseline of `benchmarks/bench_cosim.py` closes the same loop in its three forms.

The benchmark's ratios compare the co-simulation with `benchmarks/monolithic.py`; they mean
something only if its forms integrate the same plant: the numba port of the FMU's step
(`plant_fmus/c/model.c`: RK4 substeps cut at the located stick-slip friction events; whole loop
or per step) against the co-simulation's own FMU stepped through ctypes (the C implementation it
was ported from). Both give the same doubles, so they are compared bit for bit where the loop
allows it and to rounding (1e-12 m) where it must.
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
    np.testing.assert_allclose(u_f, u_n, rtol=0, atol=1e-10)  # measured: 0 m, 0 V (the same doubles) over 2 s


def test_plant_step_is_the_fmus_step_through_stick_slip(monolithic):
    # the paper's loop locates only a few friction events (the start from rest); here voltages
    # around the stick band make the speeds stick, break away and reverse many times, and the
    # hand-written step must give the C FMU's doubles through all of them (same segments, same
    # Illinois location, same order of operations)
    from dataclasses import asdict

    from wmr_cosim.plant_fmus import OUTPUT_NAMES
    from wmr_cosim.plant_fmus.fmu import PlantFMU
    from wmr_cosim.plant_fmus.reference import PlantParams

    p = PlantParams()
    dt = 2e-3
    n = max(1, int(np.ceil(dt / p.h_max - 1e-9)))
    rng = np.random.default_rng(7)
    N = 3000
    # voltages held 50 ms each, their sum and difference across the stick bands of v and omega
    # (|u_R + u_L| < 0.2 V, |u_R - u_L| < 1 V at rest)
    lev = np.repeat(rng.uniform(-1, 1, (N // 25, 2)) * (0.6, 3.0), 25, axis=0)
    u = np.stack([(lev[:, 0] + lev[:, 1]) / 2, (lev[:, 0] - lev[:, 1]) / 2], axis=1)
    pp = monolithic.plant_vector(p)
    S = np.zeros(6)
    ix = [OUTPUT_NAMES.index(k) for k in ("x", "y", "theta", "v", "omega")]
    mine = np.zeros((N, 5))
    fmu = PlantFMU(params=asdict(p))
    try:
        theirs = np.array([fmu.step(u[k, 0], u[k, 1], dt)[ix] for k in range(N)])
    finally:
        fmu.close()
    for k in range(N):
        monolithic.plant_step(pp, S, u[k, 0], u[k, 1], dt, n)
        mine[k] = S[1:]
    # the friction events happened: steps ending stuck, and changes of sign of v and omega
    for j in (3, 4):
        assert (mine[:, j] == 0.0).sum() > 100
        assert (np.diff(np.sign(mine[:, j])) != 0).sum() > 40
    np.testing.assert_array_equal(mine, theirs)
