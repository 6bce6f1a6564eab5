"""The WMRPlant FMUs under masters and checkers that are not ours.

- libcosim (OSP's C++ co-simulation master, through the ``libcosimpy`` package): the steady state
  it reaches against the closed form, and its trajectory against fmpy's (libcosimpy 0.0.6's FMI
  Library logs "Start attribute is required" for the variable ``time``: its bug, fmi-library#21;
  FMI 2.0 section 2.2.7 forbids a start value on the independent variable);
- fmu-manipulation-toolbox's checker (``fmutool -check``: the FMI XSD schemas and the rules they
  cannot express), on the FMI 2.0 and the FMI 3.0 FMU.

Both packages come with the test extras (pyproject.toml).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.plant_fmus import PlantParams
from wmr_cosim.plant_fmus.build import default_fmu3


def steady_state(p: PlantParams, uR: float, uL: float) -> tuple[float, float]:
    """v, omega where the motors' force and moment balance viscous and Coulomb friction (no
    disturbance): n_g k_tau (u_R + u_L)/(r_a r) - f_v = (b_v + 2 n_g^2 k_tau k_b/(r_a r^2)) v, and
    R n_g k_tau (u_R - u_L)/(r_a r) - f_w = (b_w + 2 R^2 n_g^2 k_tau k_b/(r_a r^2)) omega."""
    c, emf = p.n_g * p.k_tau / p.r_a, 2 * p.n_g ** 2 * p.k_tau * p.k_b / (p.r_a * p.r ** 2)
    v = (c * (uR + uL) / p.r - p.f_v) / (p.b_v + emf)
    w = (p.R * c * (uR - uL) / p.r - p.f_w) / (p.b_w + p.R ** 2 * emf)
    return v, w


def test_libcosim_reaches_the_steady_state_and_follows_fmpys_trajectory(fmu_path):
    pytest.importorskip("libcosimpy", reason="libcosimpy (OSP libcosim) is in the test extras")
    from fmpy import simulate_fmu
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    uR, uL, T, dt = 8.0, 4.0, 5.0, 1e-3
    start = {"u_R": uR, "u_L": uL, "d_v": 0.0, "d_w": 0.0}
    ex = CosimExecution.from_step_size(step_size=int(dt * 1e9))
    slave = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmu_path), instance_name="robot1"))
    vr = {v.name.decode(): v.reference for v in ex.slave_variables(slave)}
    for name, value in start.items():
        ex.real_initial_value(slave_index=slave, variable_reference=vr[name], value=value)
    series, last = CosimObserver.create_time_series(), CosimObserver.create_last_value()
    ex.add_observer(observer=series)
    ex.add_observer(observer=last)
    for name in ("v", "omega", "x"):
        series.start_time_series(slave, vr[name], CosimVariableType.REAL)
    assert ex.simulate_until(target_time=int(T * 1e9))
    n = round(T / dt)

    v, w = last.last_real_values(slave_index=slave, variable_references=[vr["v"], vr["omega"]])
    v_ss, w_ss = steady_state(PlantParams(), uR, uL)
    assert v == pytest.approx(v_ss, rel=1e-9) and w == pytest.approx(w_ss, rel=1e-9)  # measured: 1.2967033, 0.3325942

    ref = simulate_fmu(str(fmu_path), start_time=0.0, stop_time=T, output_interval=dt, start_values=start,
                       output=["v", "omega", "x"])
    for name in ("v", "omega", "x"):
        times, steps, values = series.time_series_real_samples(slave, vr[name], from_step=1, sample_count=n)
        assert len(values) == n and steps[0] == 1 and times[-1] == int(T * 1e9)
        # fmpy's steps are differences of its time grid (k + 1) dt - t, libcosim's whole nanoseconds:
        # they differ in the last bit, and so do the substeps (measured: 2.2e-16 m/s at most)
        got, expected = np.array(values), ref[name][1:n + 1]
        assert np.abs(got - expected).max() <= 1e-13 * np.abs(expected).max(), name
    assert ref["x"][-1] > 1.0  # it moved (3.96 m)


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_fmu_manipulation_toolbox_checker_passes(fmu_path, version):
    pytest.importorskip("fmu_manipulation_toolbox", reason="fmu-manipulation-toolbox is in the test extras")
    path = fmu_path if version == "2.0" else default_fmu3()
    fmutool = Path(sys.executable).with_name("fmutool")
    cmd = [str(fmutool)] if fmutool.is_file() else [sys.executable, "-m", "fmu_manipulation_toolbox"]
    res = subprocess.run([*cmd, "-input", str(path), "-check"], capture_output=True, text=True, timeout=120)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert f"This FMU seems to be compliant with FMI-{version}." in out
    assert f"No semantic error against the FMI-{version[0]} standard." in out
    assert "ERROR" not in out
