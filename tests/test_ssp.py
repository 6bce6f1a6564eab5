"""`wmr-cosim export-ssp`: the scenario's plants as an SSP 1.0 package.

Independent expectations: the SSP 1.0 XSDs (fmpy's copies, lxml), fmpy's SSP reader and
``fmpy.ssp.simulation.simulate_ssp``, the parameters the co-simulation's own FMU instances report
(``PlantFMU.get``), and a lockstep co-simulation's trace (the voltages each plant was given at
every step, and its pose after it).
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
from lxml import etree

from wmr_cosim.cosim.assembly import assemble_plant
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.run import run_scenario
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.ssp import NOT_IN_SSP, export_ssp
from wmr_cosim.plant_fmus import OUTPUT_NAMES

ROOT = Path(__file__).resolve().parents[1]
NS = {"ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
      "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}


@pytest.fixture(scope="module")
def scenario():
    """The paper's cooperative run, cut short, recorded at every step, with robots that differ."""
    sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml")
    return sc.with_overrides({"run.duration": 0.3, "run.record_period": sc.run.dt,
                              "robots[1].plant.m": 12.5, "robots[2].plant.L_a": 1e-3, "robots[2].plant.u_max": 12.0})


@pytest.fixture(scope="module")
def ssp(scenario, tmp_path_factory, fmu_path):
    return export_ssp(scenario, tmp_path_factory.mktemp("ssp") / "system.ssp", fmu=fmu_path)


def _schema(name: str) -> etree.XMLSchema:
    import fmpy.ssp.ssd

    return etree.XMLSchema(file=os.path.join(os.path.dirname(fmpy.ssp.ssd.__file__), "schema", name))


def test_the_ssp_validates_against_the_ssp_1_0_schemas(ssp, scenario):
    from fmpy.ssp.ssd import read_ssd

    with zipfile.ZipFile(ssp) as zf:
        names = set(zf.namelist())
        ssd = etree.fromstring(zf.read("SystemStructure.ssd"))
        ssvs = {n: etree.fromstring(zf.read(n)) for n in names if n.endswith(".ssv")}
        with zf.open("resources/WMRPlant.fmu") as f:
            assert zipfile.is_zipfile(f)
    schema = _schema("SystemStructureDescription.xsd")
    assert schema.validate(ssd), schema.error_log
    values_schema = _schema("SystemStructureParameterValues.xsd")
    assert sorted(ssvs) == [f"resources/{rb.name}.ssv" for rb in scenario.robots]
    for name, doc in ssvs.items():
        assert values_schema.validate(doc), (name, values_schema.error_log)
    read_ssd(str(ssp), validate=True)  # fmpy's reader, with its own validation


def test_it_holds_the_plants_their_parameters_and_the_connections(ssp, scenario, fmu_path):
    """Every parameter value in the SSP is the double the co-simulation's FMU instance reports."""
    with zipfile.ZipFile(ssp) as zf:
        ssd = etree.fromstring(zf.read("SystemStructure.ssd"))
        ssvs = {n: etree.fromstring(zf.read(n)) for n in zf.namelist() if n.endswith(".ssv")}
    comps = ssd.findall("ssd:System/ssd:Elements/ssd:Component", NS)
    assert [c.get("name") for c in comps] == [rb.name for rb in scenario.robots]
    assert {c.get("source") for c in comps} == {"resources/WMRPlant.fmu"}
    system = assemble_plant(scenario, fmu_path=fmu_path)
    try:
        for comp, plant in zip(comps, system.plants):
            (binding,) = comp.findall("ssd:ParameterBindings/ssd:ParameterBinding", NS)
            values = {p.get("name"): float(p.find("ssv:Real", NS).get("value"))
                      for p in ssvs[binding.get("source")].findall("ssv:Parameters/ssv:Parameter", NS)}
            assert set(values) == set(plant.parameter_names)
            for name, value in values.items():
                assert value == plant.get(name), (comp.get("name"), name)
    finally:
        system.close()
    conns = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
             for c in ssd.findall("ssd:System/ssd:Connections/ssd:Connection", NS)}
    expected = set()
    for r in [rb.name for rb in scenario.robots]:
        expected |= {(None, f"{r}_{u}", r, u) for u in ("u_R", "u_L")}
        expected |= {(r, y, None, f"{r}_{y}") for y in OUTPUT_NAMES}
    assert conns == expected
    de = ssd.find("ssd:DefaultExperiment", NS)
    assert float(de.get("startTime")) == 0.0 and float(de.get("stopTime")) == scenario.run.duration
    note = ssd.find("ssd:System/ssd:Annotations/ssc:Annotation", NS)
    assert "CAN FD bus" in "".join(note.itertext()) and "FMI-LS-BUS" in "".join(note.itertext())


def test_fmpy_simulate_ssp_reproduces_the_cosimulations_plant_side(ssp, scenario, fmu_path, tmp_path):
    """A lockstep co-simulation records the voltages each plant got at every step and its pose;
    fmpy's SSP master, given those voltages, computes the same poses, bit for bit.

    fmpy's simulate_ssp (its own master algorithm) hands a system input to a component one step
    later (it copies the connections after the step): the voltages are given one step ahead,
    and the run starts one step early at 0 V, where the robots, at rest, do not move (static
    friction; the test checks it)."""
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import Parameter, ParameterSet, read_ssd

    run_scenario(scenario, tmp_path / "run", fmu_path=fmu_path)
    trace = np.load(tmp_path / "run" / "trace.npz")
    dt, n = scenario.run.dt, scenario.run.n_steps
    u = trace["u"]  # (robots, steps, 2): the voltages of step k
    assert u.shape[1] == n and np.abs(u).max() > 1.0
    assert all(rb.initial_pose()[3:] == (0.0, 0.0) for rb in scenario.robots)

    # fmpy applies no ParameterBinding itself: one parameter set with the hierarchical names
    params = ParameterSet(name="bindings", parameters=[
        Parameter(name=f"{c.name}.{p.name}", type=p.type, value=p.value, unit=p.unit)
        for c in read_ssd(str(ssp)).system.elements for b in c.parameterBindings
        for ps in b.parameterValues for p in ps.parameters])

    def voltage(r: int, j: int):
        return lambda t: float(u[r, min(n - 1, round(t / dt) + 1), j])

    inputs = {f"{rb.name}_{name}": voltage(r, j)
              for r, rb in enumerate(scenario.robots) for j, name in enumerate(("u_R", "u_L"))}
    res = simulate_ssp(str(ssp), start_time=-dt, stop_time=(n - 1) * dt, step_size=dt, parameter_set=params,
                       input=inputs)
    assert len(res) >= n
    for r, rb in enumerate(scenario.robots):
        for name in ("x", "y", "theta"):
            got = res[f"{rb.name}_{name}"][:n]  # row k: after the step that ends at t_k
            assert np.array_equal(got, trace[name][r, :n]), (rb.name, name)
        assert np.array_equal(res[f"{rb.name}_i_R"][1:n], trace["i"][r, 1:n, 0])
    assert np.abs(trace["x"][:, -1] - trace["x"][:, 0]).max() > 1e-4  # the robots moved


def test_cli_export_ssp(tmp_path, capsys):
    out = tmp_path / "sub" / "system.ssp"
    assert main(["export-ssp", str(ROOT / "scenarios" / "paper-cooperative.toml"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert str(out) in text and "3 WMRPlant FMI 2.0 components" in text and NOT_IN_SSP in text
    with zipfile.ZipFile(out) as zf:
        assert {"SystemStructure.ssd", "resources/WMRPlant.fmu", "resources/robot1.ssv"} <= set(zf.namelist())
    assert not [p for p in out.parent.iterdir() if p.name != "system.ssp"]  # nothing left beside it
