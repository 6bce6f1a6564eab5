"""The WMRPlant FMU: packaging, numerics against independent expectations,
FMU state, several instances, and every kind of bad input.

The FMU is built by plant_fmus.default_fmu() (fixture ``fmu_path``).
"""
from __future__ import annotations

import math
import re
import shutil
import struct
import zipfile
from ctypes import byref, c_double, c_int, c_uint
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wmr_cosim.plant_fmus import (OUTPUT_NAMES, PlantFMU, PlantFMUError, PlantParams, ReferencePlant,
                        build_fmu, validate)
from wmr_cosim.plant_fmus import build as build_mod

PKG = Path(build_mod.__file__).resolve().parent
INITIAL_STATE = ("x0", "y0", "theta0", "v0", "omega0")
IDX = {n: i for i, n in enumerate(OUTPUT_NAMES)}


def u_sines(t: float) -> tuple[float, float]:
    """Voltages of different frequencies: v and omega change sign several times in 5 s."""
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def run_fmu(fmu_path, params=None, u_of_t=u_sines, dts=(1e-3,), n=5000, **kw) -> np.ndarray:
    with PlantFMU(fmu_path, params, **kw) as plant:
        return np.array([plant.step(*u_of_t(plant.time), dts[k % len(dts)]) for k in range(n)])


def run_reference(params=None, u_of_t=u_sines, dts=(1e-3,), n=5000, start_time=0.0, **init):
    plant = ReferencePlant.create(PlantParams(**(params or {})), **init)
    plant.s.t = start_time
    rows = []
    for k in range(n):
        plant.step(*u_of_t(plant.s.t), dts[k % len(dts)])
        rows.append([plant.outputs()[name] for name in OUTPUT_NAMES])
    return np.array(rows)


# =============================================================================
# packaging, model description, build
# =============================================================================
def test_fmu_is_a_source_code_fmu_with_a_binary(fmu_path):
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
        xml = zf.read("modelDescription.xml").decode()
    assert {"modelDescription.xml", "sources/model.c", "sources/fmi2.c", "sources/config.h",
            "sources/model.h", "binaries/linux64/WMRPlant.so"} <= names
    listed = re.findall(r'<File name="([^"]+)"', xml)
    assert sorted(listed) == ["fmi2.c", "model.c"]
    assert all(f"sources/{f}" in names for f in listed)
    # the shipped description is the source one with the build's generationDateAndTime
    stamped = re.findall(r'\n\s*generationDateAndTime="(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ)"', xml)
    assert len(stamped) == 1
    assert re.sub(r'\n\s*generationDateAndTime="[^"]*"', "", xml) == (PKG / "modelDescription.xml").read_text()


def test_fmpy_validation_reports_no_problem(fmu_path):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []
    assert validate(fmu_path) == []


def test_model_description_matches_reference_and_c_header(fmu_path):
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    by_name = {v.name: v for v in md.modelVariables}
    cs = md.coSimulation
    assert cs.modelIdentifier == "WMRPlant"
    assert cs.canHandleVariableCommunicationStepSize and cs.canGetAndSetFMUstate
    assert cs.canSerializeFMUstate and not cs.canBeInstantiatedOnlyOncePerProcess

    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["u_R", "u_L"]
    assert tuple(v.name for v in md.modelVariables if v.causality == "output") == OUTPUT_NAMES
    params = [v.name for v in md.modelVariables if v.causality == "parameter"]
    assert params == PlantParams.names() + list(INITIAL_STATE)
    defaults = PlantParams()
    for name in PlantParams.names():  # exact: same doubles as the reference defaults
        assert float(by_name[name].start) == getattr(defaults, name), name
    for name in INITIAL_STATE:
        assert float(by_name[name].start) == 0.0
    tunable = {v.name for v in md.modelVariables if v.variability == "tunable"}
    assert tunable == {"b_v", "b_w", "f_v", "f_w", "d_v", "d_w", "u_max"}

    # value references: the C enum in config.h and the XML agree
    header = (PKG / "c" / "config.h").read_text()
    enum = {m[0]: int(m[1]) for m in re.findall(r"\bvr_(\w+)\s*=\s*(\d+)", header)}
    assert enum == {v.name: v.valueReference for v in md.modelVariables}


def test_fmu_reports_its_default_parameters(fmu_path):
    with PlantFMU(fmu_path) as plant:
        for name in PlantParams.names():
            assert plant.get(name) == getattr(PlantParams(), name), name
        assert plant.get("time") == 0.0


def test_output_dependencies_match_model_structure(fmu_path):
    """Outputs: only i_R (on u_R) and i_L (on u_L) feed through, and only with L_a = 0."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    declared = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.outputs}
    assert declared == {**{n: [] for n in OUTPUT_NAMES}, "i_R": ["u_R"], "i_L": ["u_L"]}
    for La in (0.0, 1e-3):
        with PlantFMU(fmu_path, {"L_a": La}, v0=0.3, omega0=0.1) as plant:
            plant.step(2.0, 1.0, 0.01)
            before = plant.outputs()
            plant.set_inputs(5.0, 1.0)  # change u_R only
            after_r = plant.outputs()
            plant.set_inputs(5.0, -3.0)  # then u_L only
            after_l = plant.outputs()
        changed_r = {n for n in OUTPUT_NAMES if after_r[IDX[n]] != before[IDX[n]]}
        changed_l = {n for n in OUTPUT_NAMES if after_l[IDX[n]] != after_r[IDX[n]]}
        assert changed_r == ({"i_R"} if La == 0 else set())
        assert changed_l == ({"i_L"} if La == 0 else set())


def _own_sources(tmp_path, monkeypatch) -> Path:
    """A copy of the FMU's sources that the build reads instead of the package's (to change them)."""
    src = tmp_path / "src"
    shutil.copytree(PKG / "c", src / "c")
    shutil.copy2(PKG / "modelDescription.xml", src / "modelDescription.xml")
    monkeypatch.setattr(build_mod, "SOURCE_DIR", src / "c")
    monkeypatch.setattr(build_mod, "MODEL_DESCRIPTION", src / "modelDescription.xml")
    return src


def test_build_is_cached_and_rebuilt_on_change(tmp_path, monkeypatch):
    src = _own_sources(tmp_path, monkeypatch)
    out = tmp_path / "out"

    fmu = build_fmu(out)
    assert fmu == out / "WMRPlant.fmu" and validate(fmu) == []
    stamp = out / "WMRPlant.fmu.json"
    first = (fmu.stat().st_mtime_ns, stamp.read_text())
    assert build_fmu(out) == fmu and (fmu.stat().st_mtime_ns, stamp.read_text()) == first

    build_fmu(out, force=True)  # forced: rebuilt (new stamp), same bytes (deterministic zip)
    assert stamp.read_text() != first[1] or fmu.stat().st_mtime_ns != first[0]

    old_hash = build_mod.build_hash()
    with open(src / "c" / "model.c", "a") as f:
        f.write("\n/* a change */\n")
    mtime = fmu.stat().st_mtime_ns
    build_fmu(out)
    assert fmu.stat().st_mtime_ns != mtime
    with zipfile.ZipFile(fmu) as zf:
        assert b"/* a change */" in zf.read("sources/model.c")
    assert '"build_sha256": "%s"' % old_hash not in stamp.read_text()

    fmu.write_bytes(b"corrupt")  # the .fmu no longer matches its recorded hash
    assert zipfile.is_zipfile(build_fmu(out))


def test_an_up_to_date_fmu_is_used_by_a_user_who_cannot_write_its_directory(tmp_path, monkeypatch):
    """An installation built by its owner serves other users: an up-to-date FMU in a directory
    this user cannot write is returned as it is (`os.access` says "not writable" here, as it
    does for `nobody`); a build that is needed there is one line naming the FMU cache and what
    to do, not the user's --out."""
    src = _own_sources(tmp_path, monkeypatch)
    out = tmp_path / "out"
    fmu = build_fmu(out)
    before = fmu.read_bytes()
    real_access = build_mod.os.access
    monkeypatch.setattr(build_mod.os, "access", lambda p, mode: False if Path(p) == out else real_access(p, mode))
    assert build_fmu(out) == fmu and fmu.read_bytes() == before
    with pytest.raises(build_mod.BuildOutputError, match="cannot write in"):
        build_fmu(out, force=True)
    monkeypatch.setattr(build_mod, "DEFAULT_BUILD_DIR", out)
    with open(src / "c" / "model.c", "a") as f:
        f.write("\n/* a change: a build is needed */\n")
    with pytest.raises(build_mod.BuildOutputError) as ei:
        build_mod.default_fmu()
    msg = str(ei.value)
    assert msg.startswith(f"the plant FMU in {out} needs building") and "wmr-cosim build-fmu" in msg
    assert "--out" not in msg and "\n" not in msg and fmu.read_bytes() == before


def test_cli_build_fmu(tmp_path, capsys):
    """It builds both FMUs and says what it built: FMI version, model version, each platform."""
    from wmr_cosim.cosim.cli import main

    assert main(["build-fmu", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{tmp_path / 'WMRPlant.fmu'}  (valid FMI 2.0 co-simulation, WMRPlant 1.1, binaries: linux64 (")
    assert lines[1].startswith(f"{tmp_path / 'WMRPlant-fmi3.fmu'}  (valid FMI 3.0 co-simulation, WMRPlant 1.1")
    assert "glibc >= 2.17" in lines[0] and re.fullmatch(r"built in \d+\.\d s", lines[2])
    assert (tmp_path / "WMRPlant.fmu").is_file() and (tmp_path / "WMRPlant-fmi3.fmu").is_file()
    assert main(["build-fmu", "--out", str(tmp_path), "--platforms", "linux64,beos"]) == 2  # one line, nothing built
    assert "cannot build 'beos' here" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed (fmpy compile builds with CMake)")
def test_sources_compile_with_fmpys_own_builder(fmu_path, tmp_path):
    """A real source-code FMU: fmpy's CMake builder (`fmpy compile`) compiles sources/ from
    <SourceFiles>; the rebuilt binary steps bit for bit as the shipped one (through reversals:
    u_sines reverses v and omega in 5 s)."""
    from fmpy import extract
    from fmpy.build import build_platform_binary

    unzipped = tmp_path / "unzipped"
    extract(str(fmu_path), str(unzipped))
    shutil.rmtree(unzipped / "binaries")
    build_platform_binary(str(unzipped.resolve()))
    assert (unzipped / "binaries" / "linux64" / "WMRPlant.so").is_file()
    rebuilt = Path(shutil.make_archive(str(tmp_path / "rebuilt"), "zip", unzipped))
    rebuilt = rebuilt.rename(rebuilt.with_suffix(".fmu"))
    a = run_fmu(fmu_path, {"L_a": 1e-3}, n=5000)
    b = run_fmu(rebuilt, {"L_a": 1e-3}, n=5000)
    assert np.array_equal(a, b) and np.count_nonzero(np.diff(np.sign(a[:, IDX["v"]]))) >= 2


# =============================================================================
# numerics
# =============================================================================
def test_fmpy_simulate_fmu_matches_reference(fmu_path):
    from fmpy import simulate_fmu

    T, dt = 5.0, 1e-3
    t = np.linspace(0.0, T, round(T / dt) + 1)
    signal = np.zeros(len(t), dtype=[("time", float), ("u_R", float), ("u_L", float)])
    signal["time"] = t
    signal["u_R"], signal["u_L"] = np.vectorize(u_sines)(t)
    res = simulate_fmu(str(fmu_path), start_time=0.0, stop_time=T, output_interval=dt,
                       input=signal, output=list(OUTPUT_NAMES), start_values={"L_a": 1e-3})
    assert len(res) == len(t)

    # the reference sees what the FMU saw: inputs interpolated at fmpy's communication points
    ref = ReferencePlant.create(L_a=1e-3)
    rows = [[ref.outputs()[n] for n in OUTPUT_NAMES]]
    for k in range(len(res) - 1):
        tk = res["time"][k]
        ref.s.t = tk
        ref.step(np.interp(tk, t, signal["u_R"]), np.interp(tk, t, signal["u_L"]),
                 res["time"][k + 1] - tk)
        rows.append([ref.outputs()[n] for n in OUTPUT_NAMES])
    expected = np.array(rows)
    got = np.column_stack([res[n] for n in OUTPUT_NAMES])
    scale = np.abs(expected).max(axis=0)
    assert np.all(np.abs(got - expected).max(axis=0) <= 1e-12 * scale)


CASES = {
    "paper defaults, 1 ms": dict(),
    "L_a=1e-3, supply limit 4 V, variable steps, moving start":
        dict(params={"L_a": 1e-3, "u_max": 4.0}, dts=(1e-3, 2.5e-3, 7e-4),
             init=dict(x0=0.5, y0=-0.2, theta0=1.0, v0=0.2, omega0=-0.1)),
    "h_max=2.5e-4, start at t=3 s, 2 ms steps": dict(params={"h_max": 2.5e-4}, dts=(2e-3,),
                                                     start_time=3.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fmu_matches_reference_to_round_off(fmu_path, case):
    """Same equations, same scheme, same operation order: the C code reproduces
    the Python reference to round-off (in practice bit for bit, 0.0)."""
    c = CASES[case]
    params, dts, init = c.get("params", {}), c.get("dts", (1e-3,)), c.get("init", {})
    start = c.get("start_time", 0.0)
    n = round(6.0 / np.mean(dts))
    got = run_fmu(fmu_path, params, dts=dts, n=n, start_time=start, **init)
    expected = run_reference(params, dts=dts, n=n, start_time=start, **init)
    for name in ("v", "omega"):  # the profile exercises sign(v), sign(omega)
        assert np.count_nonzero(np.diff(np.sign(expected[:, IDX[name]]))) >= 2
    scale = np.abs(expected).max(axis=0)
    err = np.abs(got - expected).max(axis=0)
    assert np.all(err <= 1e-12 * scale), dict(zip(OUTPUT_NAMES, err))


def fine_solution(p: PlantParams, u_of_t, dt: float, n: int) -> np.ndarray:
    """DOP853 (rtol = atol = 1e-12) of the L_a = 0 model without Coulomb friction,
    written afresh, inputs held over each step; states (x, y, theta, v, omega) from rest."""
    g, c = p.k_b * p.n_g, p.n_g * p.k_tau

    def rhs(t, s, uR, uL):
        x, y, th, v, w = s
        iR = (uR - g * (v + p.R * w) / p.r) / p.r_a
        iL = (uL - g * (v - p.R * w) / p.r) / p.r_a
        return [v * math.cos(th), v * math.sin(th), w,
                (c * (iR + iL) / p.r - p.b_v * v - p.d_v * math.sin(t)) / p.m,
                (p.R * c * (iR - iL) / p.r - p.b_w * w - p.d_w * math.cos(t)) / p.J]

    s, out = np.zeros(5), []
    for k in range(n):
        sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), s, method="DOP853", rtol=1e-12,
                        atol=1e-12, args=u_of_t(k * dt))
        s = sol.y[:, -1]
        out.append(s)
    return np.array(out)


def test_fmu_matches_fine_solution_to_integration_accuracy(fmu_path):
    """RK4 at h_max = 1e-4 vs DOP853 at 1e-12: the scheme's global error is ~C h^4
    (~1e-13 here, C measured in test_plant_reference's order test); 1e-10 of the
    signal scale allows for the solver's own error and catches any wrong term. At the
    default h_max = 1e-3 the error is ~1e-9 of the scale (5e-9 allowed)."""
    params = {"f_v": 0.0, "f_w": 0.0}
    dt, n = 8e-3, 625
    fine = fine_solution(PlantParams(**params), u_sines, dt, n)
    got = run_fmu(fmu_path, {**params, "h_max": 1e-4}, dts=(dt,), n=n)[:, :5]
    scale = np.abs(fine).max(axis=0)
    assert np.all(np.abs(got - fine).max(axis=0) <= 1e-10 * scale)
    default = run_fmu(fmu_path, params, dts=(dt,), n=n)[:, :5]  # the FMU's own default h_max
    assert np.all(np.abs(default - fine).max(axis=0) <= 5e-9 * scale)
    # and the coarse-step FMU is visibly worse, at the 4th-order rate
    e1 = np.abs(run_fmu(fmu_path, {**params, "h_max": 2e-3}, dts=(dt,), n=n)[:, :5] - fine).max()
    e2 = np.abs(run_fmu(fmu_path, {**params, "h_max": 1e-3}, dts=(dt,), n=n)[:, :5] - fine).max()
    assert 3.7 < math.log2(e1 / e2) < 4.3


NO_LOSSES = {"b_v": 0.0, "b_w": 0.0, "f_v": 0.0, "f_w": 0.0, "d_v": 0.0, "d_w": 0.0}


def settle(fmu_path, params, uR, uL, T, dt=0.01):
    with PlantFMU(fmu_path, {**params, "h_max": 1e-3}) as plant:
        for _ in range(round(T / dt)):
            y = plant.step(uR, uL, dt)
    return dict(zip(OUTPUT_NAMES, y))


def test_steady_state_without_friction_or_disturbance(fmu_path):
    p = PlantParams()
    out = settle(fmu_path, NO_LOSSES, 6.0, 4.0, T=20.0)
    assert out["omega_R"] == pytest.approx(6.0 / (p.k_b * p.n_g), rel=1e-10)
    assert out["omega_L"] == pytest.approx(4.0 / (p.k_b * p.n_g), rel=1e-10)
    assert abs(out["i_R"]) < 1e-9 and abs(out["i_L"]) < 1e-9
    assert out["v"] == pytest.approx(p.r * (out["omega_R"] + out["omega_L"]) / 2, rel=1e-12)


def test_steady_state_with_viscous_friction(fmu_path):
    params = {"f_v": 0.0, "f_w": 0.0, "d_v": 0.0, "d_w": 0.0}
    p = PlantParams(**params)
    uR, uL = 6.0, -2.0
    out = settle(fmu_path, params, uR, uL, T=5.0)
    # by hand: c = n_g k_tau / r_a, g = k_b n_g; force and moment balances
    c, g = p.n_g * p.k_tau / p.r_a, p.k_b * p.n_g
    v = c * (uR + uL) / p.r / (p.b_v + 2 * c * g / p.r ** 2)
    w = p.R * c * (uR - uL) / p.r / (p.b_w + 2 * c * g * p.R ** 2 / p.r ** 2)
    assert out["v"] == pytest.approx(v, rel=1e-10)
    assert out["omega"] == pytest.approx(w, rel=1e-10)
    assert out["i_R"] == pytest.approx((uR - g * (v + p.R * w) / p.r) / p.r_a, rel=1e-9)
    assert out["i_L"] == pytest.approx((uL - g * (v - p.R * w) / p.r) / p.r_a, rel=1e-9)


def energy_terms(fmu_path, params, T=3.0, dt=1e-4) -> dict[str, float]:
    """Integrate the power terms (trapezoid per step, inputs held) over a run."""
    p = PlantParams(**params)
    with PlantFMU(fmu_path, params) as plant:
        t0 = np.arange(round(T / dt)) * dt
        u = np.array([u_sines(t) for t in t0])
        start, end = np.empty((len(t0), 9)), np.empty((len(t0), 9))
        for k in range(len(t0)):
            plant.set_inputs(*u[k])        # currents at the step start see the new voltage
            start[k] = plant.outputs()
            end[k] = plant.step(*u[k], dt)

    def power(y, t):
        v, w, wR, wL, iR, iL = (y[:, IDX[n]] for n in ("v", "omega", "omega_R", "omega_L", "i_R", "i_L"))
        return dict(
            electric=u[:, 0] * iR + u[:, 1] * iL,
            copper=p.r_a * (iR ** 2 + iL ** 2),
            back_emf=p.k_b * p.n_g * (iR * wR + iL * wL),
            shaft=p.n_g * p.k_tau * (iR * wR + iL * wL),
            friction=p.b_v * v ** 2 + p.f_v * np.abs(v) + p.b_w * w ** 2 + p.f_w * np.abs(w),
            disturbance=p.d_v * np.sin(t) * v + p.d_w * np.cos(t) * w)

    pa, pb = power(start, t0), power(end, t0 + dt)
    E = {k: float(np.sum(pa[k] + pb[k]) * dt / 2) for k in pa}
    E["electric_abs"] = float(np.sum(np.abs(pa["electric"]) + np.abs(pb["electric"])) * dt / 2)

    def stored(y):
        return (0.5 * p.m * y[IDX["v"]] ** 2 + 0.5 * p.J * y[IDX["omega"]] ** 2,
                0.5 * p.L_a * (y[IDX["i_R"]] ** 2 + y[IDX["i_L"]] ** 2))

    (k0, m0), (k1, m1) = stored(start[0]), stored(end[-1])
    E["d_kinetic"], E["d_magnetic"] = k1 - k0, m1 - m0
    return E


@pytest.mark.parametrize("params,tol", [
    pytest.param({"k_b": 0.2639, "f_v": 0.0, "f_w": 0.0}, 1e-6, id="viscous"),  # trapezoid O(dt^2): ~1e-7
    # reversals and sticking located inside the substeps: the trapezoid's O(dt^2) again, ~6e-9
    # (1.6e-5 when sign(v) switched inside a substep)
    pytest.param({"k_b": 0.2639}, 1e-7, id="coulomb"),
    pytest.param({"k_b": 0.2639, "L_a": 1e-3}, 1e-5, id="coulomb+L_a"),  # + first-order current update: ~7e-7
])
def test_energy_balance(fmu_path, params, tol):
    """u i = r_a i^2 + friction + disturbance + d/dt(KE + L_a i^2/2), integrated over a
    run.  This balance needs an SI-consistent motor, k_b = k_tau [V s/rad = N m/A]."""
    E = energy_terms(fmu_path, params)
    residual = (E["electric"] - E["copper"] - E["friction"] - E["disturbance"]
                - E["d_kinetic"] - E["d_magnetic"])
    assert abs(residual) <= tol * E["electric_abs"], (residual / E["electric_abs"], E)


def test_energy_balance_with_the_papers_motor_constants(fmu_path):
    """With the paper's k_b = 0.019 != k_tau = 0.2639 the motor is not energy-consistent:
    the electrical side balances with the back-EMF power k_b n_g i omega_w, the
    mechanical side with the shaft power k_tau n_g i omega_w, k_tau/k_b = 13.9 times more."""
    E = energy_terms(fmu_path, {})
    electric = E["electric"] - E["copper"] - E["back_emf"]
    mechanical = E["shaft"] - E["friction"] - E["disturbance"] - E["d_kinetic"]
    assert abs(electric) <= 1e-12 * E["electric_abs"]  # L_a = 0: algebraic, exact per sample
    assert abs(mechanical) <= 1e-6 * E["shaft"]  # measured 2.6e-8
    assert E["shaft"] / E["back_emf"] == pytest.approx(0.2639 / 0.019, rel=1e-9)


def test_inductance_to_zero_converges(fmu_path):
    """Max difference to the L_a = 0 run (same 1 ms steps, default h_max): it falls like L_a,
    with Coulomb friction too (its reversals and sticking are located inside the substeps; with
    sign(v) switching inside them the difference stopped at a floor of one substep's Coulomb
    deceleration, h_max f_v / m = 1.3e-3). Measured 5.4e-6 (5.3e-6 with Coulomb) at 1e-6 H."""
    for coulomb in (False, True):
        params = {} if coulomb else {"f_v": 0.0, "f_w": 0.0}
        base = run_fmu(fmu_path, {**params, "L_a": 0.0}, n=3000)
        errs = np.array([np.abs(run_fmu(fmu_path, {**params, "L_a": La}, n=3000) - base)[:, :5].max()
                         for La in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)])
        assert np.all(np.diff(errs) < 0), errs
        ratios = errs[1:] / errs[:-1]
        assert np.all(ratios[2:] < 0.12), errs   # proportional to L_a once tau_e << h_max
        assert errs[-1] < 1e-5, errs


@pytest.mark.parametrize("h_max", [1e-4, 1e-2])
def test_tiny_inductance_is_stable_at_10ms_steps(fmu_path, h_max):
    """L_a = 1e-6 H (tau_e = 0.6 us) at 10 ms communication steps, even with one
    10 ms substep: stable, finite, and close to the L_a = 0 model."""
    kw = dict(dts=(1e-2,), n=1000)
    stiff = run_fmu(fmu_path, {"L_a": 1e-6, "h_max": h_max}, **kw)
    algebraic = run_fmu(fmu_path, {"L_a": 0.0, "h_max": h_max}, **kw)
    assert np.isfinite(stiff).all()
    scale = np.abs(algebraic).max(axis=0)
    assert np.all(np.abs(stiff - algebraic).max(axis=0) <= 1e-3 * scale)


# =============================================================================
# FMU state, several instances
# =============================================================================
def test_serialized_state_continues_bit_identically(fmu_path):
    with PlantFMU(fmu_path, {"L_a": 1e-3}, x0=1.0, name="a") as a:
        for k in range(700):
            a.step(*u_sines(a.time), 1e-3)
        blob = a.get_state_bytes()
        t_saved = a.time
        first = np.array([a.step(*u_sines(a.time), 1e-3) for _ in range(500)])
        a.set_state_bytes(blob)
        assert a.time == t_saved
        again = np.array([a.step(*u_sines(a.time), 1e-3) for _ in range(500)])
    assert np.array_equal(first, again)
    # a fresh instance with other parameters takes over the whole state (parameters too)
    with PlantFMU(fmu_path, {"m": 20.0}, name="b") as b:
        b.set_state_bytes(blob)
        assert b.time == t_saved and b.get("m") == 9.0 and b.get("L_a") == 1e-3
        other = np.array([b.step(*u_sines(b.time), 1e-3) for _ in range(500)])
    assert np.array_equal(first, other)


def test_fmu_state_get_set_without_serializing(fmu_path):
    with PlantFMU(fmu_path, name="s") as plant:
        slave = plant._slave
        for _ in range(100):
            plant.step(3.0, 1.0, 1e-3)
        state = slave.getFMUState()
        first = [plant.step(2.0, -1.0, 1e-3) for _ in range(50)]
        slave.setFMUState(state)
        plant._t = plant.get("time")
        again = [plant.step(2.0, -1.0, 1e-3) for _ in range(50)]
        slave.freeFMUState(state)
    assert np.array_equal(first, again)


def test_interleaved_instances_are_independent(fmu_path):
    setups = [dict(params={"m": 12.0, "L_a": 1e-3}, x0=1.0),
              dict(params={"f_v": 0.0, "u_max": 3.0}, theta0=0.5),
              dict(params={"h_max": 5e-4}, v0=0.4)]
    alone = [run_fmu(fmu_path, s["params"], n=800, **{k: v for k, v in s.items() if k != "params"})
             for s in setups]
    plants = [PlantFMU(fmu_path, s["params"], name=f"robot{i}",
                       **{k: v for k, v in s.items() if k != "params"}) for i, s in enumerate(setups)]
    try:
        together = [[], [], []]
        for _ in range(800):
            for i, p in enumerate(plants):
                together[i].append(p.step(*u_sines(p.time), 1e-3))
    finally:
        for p in plants:
            p.close()
    for i in range(3):
        assert np.array_equal(alone[i], np.array(together[i]))
    assert not np.array_equal(alone[0], alone[1])


# =============================================================================
# bad input
# =============================================================================
@pytest.mark.parametrize("name,value", [("u_R", math.nan), ("u_L", math.inf), ("u_R", -math.inf)])
def test_nonfinite_input_is_rejected_and_changes_nothing(fmu_path, name, value):
    with PlantFMU(fmu_path, name="robot7") as plant, PlantFMU(fmu_path, name="twin") as twin:
        for _ in range(200):
            plant.step(3.0, 2.0, 1e-3)
            twin.step(3.0, 2.0, 1e-3)
        good = plant.outputs()
        u = {"u_R": 1.0, "u_L": 1.0, name: value}
        with pytest.raises(PlantFMUError, match=rf"robot7.*input {name} must be finite") as exc:
            plant.step(u["u_R"], u["u_L"], 1e-3)
        assert exc.value.status == 3 and exc.value.instance == "robot7"
        assert any(name in m and "finite" in m for _, _, m in plant.log)
        assert np.array_equal(plant.outputs(), good) and np.isfinite(good).all()
        assert plant.get(name) in (3.0, 2.0)  # nothing was set
        # the instance goes on exactly as if the bad call had never happened
        for _ in range(100):
            assert np.array_equal(plant.step(1.0, 1.0, 1e-3), twin.step(1.0, 1.0, 1e-3))


BAD_PARAMETERS = [("m", 0.0), ("m", -9.0), ("J", 0.0), ("R", -0.2), ("r", 0.0), ("r_a", -1.6),
                  ("n_g", 0.0), ("k_tau", 0.0), ("L_a", -1e-3), ("h_max", 0.0), ("h_max", -1e-4),
                  ("k_b", -0.1), ("b_v", -1.0), ("u_max", -1.0), ("m", math.nan),
                  ("d_w", math.inf), ("x0", math.nan)]


@pytest.mark.parametrize("name,value", BAD_PARAMETERS)
def test_unphysical_parameter_rejected_before_initialization(fmu_path, name, value):
    params = {} if name in INITIAL_STATE else {name: value}
    init = {name: value} if name in INITIAL_STATE else {}
    with pytest.raises(PlantFMUError, match=rf"fmi2SetReal.*parameter {name} must be"):
        PlantFMU(fmu_path, params, **init)


class RawInstance:
    """fmpy's FMU2Slave with raw status codes and our own logger, for state-machine tests."""

    def __init__(self, fmu_path, guid: str | None = None, fmu_type: int = 1, name: str = "raw"):
        from fmpy import calloc, free, read_model_description
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        from wmr_cosim.plant_fmus.fmu import _unzipped

        unzipdir, md = _unzipped(Path(fmu_path))
        self.md = md
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self._logger = fmi2CallbackLoggerTYPE(
            lambda env, inst, st, cat, msg: self.messages.append((st, msg.decode().replace("%%", "%"))))
        self.cb = fmi2CallbackFunctions()
        self.cb.logger = self._logger
        self.cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier="WMRPlant",
                               instanceName=name)
        self.dll = self.slave.dll
        self.c = self.dll.fmi2Instantiate(name.encode(), fmu_type, (guid or md.guid).encode(),
                                          b"file:///", byref(self.cb), 0, 0)

    def set(self, **values) -> int:
        vr = (c_uint * len(values))(*(self.vr[n] for n in values))
        val = (c_double * len(values))(*values.values())
        return self.dll.fmi2SetReal(self.c, vr, len(values), val)

    def get(self, *names):
        vr = (c_uint * len(names))(*(self.vr[n] for n in names))
        val = (c_double * len(names))()
        return self.dll.fmi2GetReal(self.c, vr, len(names), val), list(val)

    def last(self) -> str:
        return self.messages[-1][1] if self.messages else ""

    def close(self):
        if self.c:
            self.dll.fmi2FreeInstance(self.c)
            self.c = None


@pytest.fixture
def raw(fmu_path):
    inst = RawInstance(fmu_path)
    yield inst
    inst.close()


OK, ERROR = 0, 3


def test_parameter_checks_in_each_state(raw):
    d = raw.dll
    # instantiated
    assert raw.set(m=-1.0) == ERROR and "parameter m must be > 0" in raw.last()
    assert d.fmi2SetupExperiment(raw.c, 0, 0.0, 0.0, 0, 0.0) == OK
    # initialization mode: still rejected at fmi2SetReal, atomically (n_g not set either)
    assert d.fmi2EnterInitializationMode(raw.c) == OK
    assert raw.set(n_g=20.0, k_tau=0.0) == ERROR and "parameter k_tau must be > 0" in raw.last()
    assert raw.get("n_g", "k_tau") == (OK, [10.0, 0.2639])
    assert raw.set(m=12.0, x0=2.0) == OK
    assert raw.get("m", "x") == (OK, [12.0, 2.0])  # initial state follows x0 in init mode
    assert d.fmi2ExitInitializationMode(raw.c) == OK
    # step mode: tunable ones checked, fixed ones refused
    assert raw.set(b_v=-3.0) == ERROR and "parameter b_v must be >= 0" in raw.last()
    assert raw.set(m=10.0) == ERROR and "m has variability fixed" in raw.last()
    assert raw.set(h_max=1e-3) == ERROR and "h_max has variability fixed" in raw.last()
    assert raw.set(f_v=0.0, u_max=5.0) == OK
    assert raw.get("f_v", "u_max", "m") == (OK, [0.0, 5.0, 12.0])
    assert d.fmi2DoStep(raw.c, 0.0, 1e-3, 1) == OK


def test_tunable_parameter_change_takes_effect(fmu_path):
    with PlantFMU(fmu_path) as a, PlantFMU(fmu_path) as b:
        for _ in range(300):
            a.step(4.0, 4.0, 1e-3)
            b.step(4.0, 4.0, 1e-3)
        a.set_parameter("b_v", 0.0)
        with pytest.raises(PlantFMUError, match="variability fixed"):
            a.set_parameter("m", 5.0)
        with pytest.raises(KeyError):
            a.set_parameter("mass", 5.0)
        for _ in range(300):
            ya, yb = a.step(4.0, 4.0, 1e-3), b.step(4.0, 4.0, 1e-3)
        assert ya[IDX["v"]] > yb[IDX["v"]] + 0.01  # less friction, faster


def test_illegal_call_sequences_are_refused(raw):
    d = raw.dll
    assert d.fmi2DoStep(raw.c, 0.0, 1e-3, 1) == ERROR
    assert "fmi2DoStep: illegal call sequence" in raw.last() and "instantiated" in raw.last()
    assert raw.get("x")[0] == ERROR and "fmi2GetReal: illegal call sequence" in raw.last()
    assert d.fmi2ExitInitializationMode(raw.c) == ERROR
    assert d.fmi2Terminate(raw.c) == ERROR
    assert d.fmi2EnterInitializationMode(raw.c) == OK
    assert d.fmi2SetupExperiment(raw.c, 0, 0.0, 0.0, 0, 0.0) == ERROR
    assert d.fmi2ExitInitializationMode(raw.c) == OK
    assert raw.set(x=1.0) == ERROR and "x (vr 3) cannot be set" in raw.last()
    assert raw.set(time=1.0) == ERROR
    assert d.fmi2GetReal(raw.c, (c_uint * 1)(999), 1, (c_double * 1)()) == ERROR
    assert "unknown value reference 999" in raw.last()
    assert d.fmi2GetInteger(raw.c, (c_uint * 1)(1), 1, (c_int * 1)()) == ERROR
    assert d.fmi2SetRealInputDerivatives(raw.c, (c_uint * 1)(1), 1, (c_int * 1)(1),
                                         (c_double * 1)(1.0)) == ERROR
    assert d.fmi2DoStep(raw.c, 0.0, 1e-3, 1) == OK  # refused calls left it usable
    assert d.fmi2Terminate(raw.c) == OK
    assert d.fmi2DoStep(raw.c, 1e-3, 1e-3, 1) == ERROR and "terminated" in raw.last()
    assert raw.get("x")[0] == OK  # outputs stay readable after terminate
    assert d.fmi2Reset(raw.c) == OK and raw.set(m=3.0) == OK  # back to instantiated


def test_null_pointers_do_not_crash(raw):
    d = raw.dll
    assert d.fmi2SetReal(raw.c, None, 1, None) == ERROR and "must not be NULL" in raw.last()
    assert d.fmi2SetupExperiment(raw.c, 0, 0.0, 0.0, 0, 0.0) == OK
    assert d.fmi2EnterInitializationMode(raw.c) == OK
    assert d.fmi2GetReal(raw.c, (c_uint * 1)(3), 1, None) == ERROR
    assert d.fmi2GetFMUstate(raw.c, None) == ERROR
    assert d.fmi2SetFMUstate(raw.c, None) == ERROR
    assert d.fmi2DoStep(None, 0.0, 1e-3, 1) == ERROR


def test_unavailable_status_is_a_discard_not_an_error(raw):
    """fmi2GetStatus of a kind that is not available: fmi2Discard, logged (only with logging on)
    at that level in logStatusDiscard, never as an error."""
    d = raw.dll
    for f in (d.fmi2SetupExperiment(raw.c, 0, 0.0, 0.0, 0, 0.0), d.fmi2EnterInitializationMode(raw.c),
              d.fmi2ExitInitializationMode(raw.c)):
        assert f == OK
    value = c_int(-1)
    assert d.fmi2GetStatus(raw.c, 0, byref(value)) == 2 and raw.messages == []  # fmi2DoStepStatus
    assert d.fmi2SetDebugLogging(raw.c, 1, 0, None) == OK
    assert d.fmi2GetStatus(raw.c, 0, byref(value)) == 2
    assert [st for st, _ in raw.messages] == [2] and "not available" in raw.last()


def test_wrong_guid_or_model_exchange_is_refused(fmu_path):
    wrong = RawInstance(fmu_path, guid="{00000000-0000-0000-0000-000000000000}")
    assert wrong.c is None and "wrong GUID" in wrong.last()
    me = RawInstance(fmu_path, fmu_type=0)
    assert me.c is None and "Co-Simulation only" in me.last()


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan, math.inf])
def test_bad_step_size_is_refused(fmu_path, dt):
    with PlantFMU(fmu_path, name="r") as plant:
        plant.step(1.0, 1.0, 1e-3)
        good = plant.outputs()
        with pytest.raises(PlantFMUError, match="communicationStepSize must be finite and > 0"):
            plant.step(1.0, 1.0, dt)
        assert plant.time == 1e-3 and plant.get("time") == 1e-3
        assert np.array_equal(plant.outputs(), good)


def test_communication_point_must_match_fmu_time(raw):
    d = raw.dll
    for f in (d.fmi2SetupExperiment(raw.c, 0, 0.0, 2.0, 0, 0.0), d.fmi2EnterInitializationMode(raw.c),
              d.fmi2ExitInitializationMode(raw.c), d.fmi2DoStep(raw.c, 2.0, 0.5, 1)):
        assert f == OK
    assert d.fmi2DoStep(raw.c, 2.0, 0.5, 1) == ERROR and "does not match the FMU time 2.5" in raw.last()
    assert d.fmi2DoStep(raw.c, 2.5, 0.5, 1) == OK
    status = c_double()
    assert d.fmi2GetRealStatus(raw.c, 2, byref(status)) == OK and status.value == 3.0
    assert d.fmi2DoStep(raw.c, 3.0, 1e20, 1) == ERROR and "substeps" in raw.last()


def test_step_that_would_go_nonfinite_is_rolled_back_into_error_state(fmu_path):
    with PlantFMU(fmu_path, name="robot9") as plant:
        for _ in range(100):
            plant.step(3.0, 3.0, 1e-3)
        blob = plant.get_state_bytes()
        good = plant.outputs()
        with pytest.raises(PlantFMUError, match=r"robot9: fmi2DoStep.*non-finite.*step rejected"):
            plant.step(1e307, 1e307, 1e-3)  # finite inputs, but the wheel force overflows
        after = plant.outputs()  # still readable, still finite, state as before the step
        assert np.isfinite(after).all()
        assert np.array_equal(after[:7], good[:7])  # (the currents follow the new voltage)
        with pytest.raises(PlantFMUError, match="illegal call sequence: not allowed in state error"):
            plant.step(1.0, 1.0, 1e-3)
        plant.set_state_bytes(blob)  # restoring a state leaves the error state
        assert np.isfinite(plant.step(1.0, 1.0, 1e-3)).all()


def test_corrupt_fmu_state_is_rejected(fmu_path):
    with PlantFMU(fmu_path, {"m": 9.125}, name="r") as plant:
        plant.step(1.0, 1.0, 1e-3)
        blob = plant.get_state_bytes()
        before = plant.outputs()
        m_at = blob.index(struct.pack("<d", 9.125))
        tampered = blob[:m_at] + struct.pack("<d", -1.0) + blob[m_at + 8:]
        with pytest.raises(PlantFMUError, match="invalid FMU state: parameter m must be > 0"):
            plant.set_state_bytes(tampered)
        nan_state = blob[:-8] + struct.pack("<d", math.nan)  # last double: i_L
        with pytest.raises(PlantFMUError, match="not finite"):
            plant.set_state_bytes(nan_state)
        with pytest.raises(PlantFMUError, match="a WMRPlant FMU state has"):
            plant.set_state_bytes(blob[:-1])
        with pytest.raises(PlantFMUError, match="not a WMRPlant FMU state"):
            plant.set_state_bytes(b"XXXX" + blob[4:])
        assert np.array_equal(plant.outputs(), before)
        assert np.isfinite(plant.step(1.0, 1.0, 1e-3)).all()


def test_unknown_parameter_names_are_refused_in_python(fmu_path):
    with pytest.raises(KeyError, match="mass"):
        PlantFMU(fmu_path, {"mass": 9.0})
    with pytest.raises(ValueError, match="x0"):
        PlantFMU(fmu_path, {"x0": 1.0})
