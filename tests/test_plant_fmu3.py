"""The WMRPlant FMI 3.0 Co-Simulation FMU: the same model as the FMI 2.0 one, over its own layer.

Independent expectations: fmpy (its FMI 3.0 schema validation, its reader, ``FMU3Slave`` and
``simulate_fmu``), the FMI 2.0 FMU (bit-identical trajectories: one model.c), the FMI 3.0 rules
for Co-Simulation without event mode, and a numba caller of the addresses ``c_api()`` hands out.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
import zipfile
from ctypes import CFUNCTYPE, byref, c_bool, c_double, c_int, c_size_t, c_uint32, c_void_p

import numpy as np
import pytest

from wmr_cosim.plant_fmus import OUTPUT_NAMES, PlantFMU, PlantFMU3, PlantFMUError, validate
from wmr_cosim.plant_fmus.build import default_fmu3


@pytest.fixture(scope="module")
def fmu3_path():
    return default_fmu3()


def u_sines(t: float) -> tuple[float, float]:
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def run(cls, path, params=None, dts=(1e-3,), n=3000, **kw):
    with cls(path, params, **kw) as plant:
        return np.array([plant.step(*u_sines(plant.time), dts[k % len(dts)]) for k in range(n)])


def test_fmpy_validates_it_and_reads_the_same_variables(fmu_path, fmu3_path):
    from fmpy import read_model_description

    assert validate(fmu3_path) == []
    md2, md3 = read_model_description(str(fmu_path)), read_model_description(str(fmu3_path))
    assert md3.fmiVersion == "3.0" and md3.instantiationToken == md2.guid
    keys = ("name", "valueReference", "causality", "variability", "initial", "description", "unit", "start", "min",
            "max")
    assert [tuple(getattr(v, k) for k in keys) for v in md3.modelVariables] == \
           [tuple(getattr(v, k) for k in keys) for v in md2.modelVariables]
    assert all(v.type == "Float64" for v in md3.modelVariables)
    deps = [(u.variable.name, sorted(d.name for d in (u.dependencies or []))) for u in md3.outputs]
    assert deps == [(u.variable.name, sorted(d.name for d in (u.dependencies or []))) for u in md2.outputs]
    assert [u.variable.name for u in md3.initialUnknowns] == [u.variable.name for u in md2.initialUnknowns]
    cs = md3.coSimulation  # (fmpy names the FMI 3.0 attributes as FMI 2.0's; the XML has the 3.0 names)
    assert cs.modelIdentifier == "WMRPlant" and cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
    with zipfile.ZipFile(fmu3_path) as zf:
        xml_cs = ET.fromstring(zf.read("modelDescription.xml")).find("CoSimulation").attrib
    assert xml_cs["canGetAndSetFMUState"] == xml_cs["canSerializeFMUState"] == "true"
    assert xml_cs["hasEventMode"] == "false"
    assert not cs.hasEventMode and not cs.providesIntermediateUpdate and not cs.mightReturnEarlyFromDoStep
    assert md3.modelExchange is None and md3.scheduledExecution is None
    for attr in ("author", "version", "copyright", "license", "generationDateAndTime"):
        assert getattr(md3, attr), attr


def test_fmpy_simulates_it_bit_identically_to_the_fmi2_fmu(fmu_path, fmu3_path):
    """fmpy's own master (FMU3Slave inside simulate_fmu) on both FMUs, inputs that reverse v and omega."""
    from fmpy import simulate_fmu

    t = np.linspace(0.0, 4.0, 4001)
    signal = np.zeros(len(t), dtype=[("time", float), ("u_R", float), ("u_L", float)])
    signal["time"] = t
    signal["u_R"], signal["u_L"] = np.vectorize(u_sines)(t)
    kw = dict(start_time=0.0, stop_time=4.0, output_interval=1e-3, input=signal, output=list(OUTPUT_NAMES),
              start_values={"L_a": 1e-3, "theta0": 0.4})
    a, b = simulate_fmu(str(fmu_path), **kw), simulate_fmu(str(fmu3_path), **kw)
    assert len(a) == len(b) == 4001
    for name in OUTPUT_NAMES:
        assert np.array_equal(a[name], b[name]), name
    assert np.count_nonzero(np.diff(np.sign(a["v"]))) >= 2  # it went through reversals


@pytest.mark.parametrize("params,kw", [
    ({}, {}),
    ({"L_a": 1e-3, "u_max": 4.0}, dict(dts=(1e-3, 2.5e-3, 7e-4), x0=0.5, theta0=1.0, v0=0.2, omega0=-0.1)),
    ({"h_max": 2.5e-4}, dict(dts=(2e-3,), start_time=3.0)),
])
def test_plantfmu3_is_bit_identical_to_plantfmu(fmu_path, fmu3_path, params, kw):
    a = run(PlantFMU, fmu_path, params, **kw)
    b = run(PlantFMU3, fmu3_path, params, **kw)
    assert np.array_equal(a, b) and np.isfinite(a).all()


def test_state_serialization_continues_bit_identically(fmu3_path):
    with PlantFMU3(fmu3_path, {"L_a": 1e-3}, x0=1.0, name="a") as a:
        for _ in range(700):
            a.step(*u_sines(a.time), 1e-3)
        blob, t_saved = a.get_state_bytes(), a.time
        first = np.array([a.step(*u_sines(a.time), 1e-3) for _ in range(400)])
        a.set_state_bytes(blob)
        assert a.time == t_saved
        again = np.array([a.step(*u_sines(a.time), 1e-3) for _ in range(400)])
    assert np.array_equal(first, again)
    with PlantFMU3(fmu3_path, {"m": 20.0}, name="b") as b:  # takes over the whole state, parameters too
        b.set_state_bytes(blob)
        assert b.get("m") == 9.0 and b.get("L_a") == 1e-3
        assert np.array_equal(np.array([b.step(*u_sines(b.time), 1e-3) for _ in range(400)]), first)
        with pytest.raises(PlantFMUError, match="not a WMRPlant FMI 3.0 FMU state"):
            b.set_state_bytes(b"WRMP" + blob[4:])  # an FMI 2.0 state's magic


def test_tunable_and_fixed_parameters_and_bad_inputs(fmu3_path):
    with PlantFMU3(fmu3_path, name="robot3") as plant:
        plant.step(2.0, 1.0, 1e-3)
        good = plant.outputs()
        with pytest.raises(PlantFMUError, match=r"robot3: fmi3SetFloat64.*input u_R must be finite"):
            plant.step(math.nan, 1.0, 1e-3)
        assert np.array_equal(plant.outputs()[:7], good[:7])
        with pytest.raises(PlantFMUError, match="m has variability fixed"):
            plant.set_parameter("m", 5.0)
        plant.set_parameter("b_v", 0.0)
        assert plant.get("b_v") == 0.0
        with pytest.raises(PlantFMUError, match="communicationStepSize must be finite and > 0"):
            plant.step(1.0, 1.0, -1e-3)
    with pytest.raises(PlantFMUError, match=r"fmi3SetFloat64.*parameter h_max must be > 0"):
        PlantFMU3(fmu3_path, {"h_max": 0.0})


class Raw:
    """fmpy's FMU3Slave with raw status codes and a logger of our own."""

    def __init__(self, path):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback

        self.md = read_model_description(str(path))
        self.dir = extract(str(path))
        self.messages: list[tuple[int, str]] = []
        self.slave = FMU3Slave(guid=self.md.guid, unzipDirectory=self.dir, modelIdentifier="WMRPlant",
                               instanceName="raw")
        self.dll = self.slave.dll
        self.cb = fmi3LogMessageCallback(lambda env, st, cat, msg: self.messages.append((st, msg.decode())))
        self.no_update = fmi3IntermediateUpdateCallback()

    def instantiate(self, token=None, event_mode=False, n_required=0):
        return self.dll.fmi3InstantiateCoSimulation(b"raw", (token or self.md.guid).encode(), b"", False, False,
                                                    event_mode, False, (c_uint32 * 1)(3), n_required, None,
                                                    self.cb, self.no_update)

    def last(self) -> str:
        return self.messages[-1][1] if self.messages else ""


OK, ERROR = 0, 3


def test_event_mode_is_declared_absent_and_refused(fmu3_path):
    """hasEventMode="false": an importer asking for event mode (or intermediate variables) gets no
    instance; fmi3EnterEventMode and its neighbours refuse; a step reports no event, no early return."""
    raw = Raw(fmu3_path)
    d = raw.dll
    assert not raw.instantiate(event_mode=True) and "has no event mode" in raw.last()
    assert not raw.instantiate(n_required=1) and "no intermediate variables" in raw.last()
    assert not raw.instantiate(token="{0}") and "wrong instantiationToken" in raw.last()
    c = raw.instantiate()
    assert c
    try:
        ev, term, early, last = c_bool(True), c_bool(True), c_bool(True), c_double(-1.0)
        assert d.fmi3DoStep(c, 0.0, 1e-3, True, byref(ev), byref(term), byref(early), byref(last)) == ERROR
        assert "illegal call sequence" in raw.last() and "instantiated" in raw.last()
        assert d.fmi3EnterInitializationMode(c, False, 0.0, 2.0, False, 0.0) == OK
        assert d.fmi3ExitInitializationMode(c) == OK  # straight into Step Mode
        assert d.fmi3EnterEventMode(c) == ERROR and 'hasEventMode="false"' in raw.last()
        assert d.fmi3EnterStepMode(c) == ERROR
        assert d.fmi3DoStep(c, 2.0, 0.5, True, byref(ev), byref(term), byref(early), byref(last)) == OK
        assert (ev.value, term.value, early.value, last.value) == (False, False, False, 2.5)
        assert d.fmi3DoStep(c, 2.0, 0.5, True, byref(ev), byref(term), byref(early), byref(last)) == ERROR
        assert "does not match the FMU time 2.5" in raw.last() and last.value == 2.5
        vals = (c_double * 1)()
        assert d.fmi3GetFloat64(c, (c_uint32 * 1)(0), 1, vals, 1) == OK and vals[0] == 2.5
        assert d.fmi3GetFloat64(c, (c_uint32 * 1)(999), 1, vals, 1) == ERROR
        assert d.fmi3GetInt32(c, (c_uint32 * 1)(1), 1, (c_int * 1)(), 1) == ERROR
        assert d.fmi3Terminate(c) == OK
        assert d.fmi3DoStep(c, 2.5, 0.5, True, byref(ev), byref(term), byref(early), byref(last)) == ERROR
        assert d.fmi3Reset(c) == OK
        assert d.fmi3SetFloat64(c, (c_uint32 * 1)(12), 1, (c_double * 1)(3.0), 1) == OK  # m, instantiated again
    finally:
        d.fmi3FreeInstance(c)
        raw.slave.freeLibrary()


def test_c_api_addresses_step_the_instance_from_numba(fmu3_path):
    """The addresses of c_api() called from nopython code step the instance exactly as step() does."""
    from numba import njit

    n, dt = 500, 1e-3
    u = np.array([u_sines(k * dt) for k in range(n)])
    with PlantFMU3(fmu3_path) as ref:
        expected = np.array([ref.step(*u[k], dt) for k in range(n)])
    with PlantFMU3(fmu3_path) as plant:
        api = plant.c_api()
        set_f64 = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p, c_size_t)(api.set_float64)
        get_f64 = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p, c_size_t)(api.get_float64)
        do_step = CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_bool, c_void_p, c_void_p, c_void_p,
                            c_void_p)(api.do_step)

        @njit(nogil=True)
        def loop(inst, vr_in, vr_out, u, dt, y, flags, last):
            t = 0.0
            ui = np.empty(2)
            for k in range(u.shape[0]):
                ui[0], ui[1] = u[k, 0], u[k, 1]
                if set_f64(inst, vr_in.ctypes.data, 2, ui.ctypes.data, 2) > 1:
                    return k, 1
                st = do_step(inst, t, dt, True, flags.ctypes.data, flags[1:].ctypes.data, flags[2:].ctypes.data,
                             last.ctypes.data)
                if st > 1:
                    return k, 2
                t += dt
                if get_f64(inst, vr_out.ctypes.data, 9, y[k].ctypes.data, 9) > 1:
                    return k, 3
            return u.shape[0], 0

        y = np.empty((n, 9))
        flags, last = np.ones(3, dtype=np.bool_), np.zeros(1)
        assert loop(api.instance, api.vr_inputs, api.vr_outputs, u, dt, y, flags, last) == (n, 0)
        assert not flags.any() and last[0] == plant.sync_time() == pytest.approx(n * dt, abs=1e-12)
    assert np.array_equal(y, expected)
