"""The robot system of a scenario as an SSP 1.0 package (System Structure and Parameterization).

    export_ssp(sc, out, fmu=None) -> out (a .ssp archive)
    plant_start_values(robot) -> {variable: value} of one robot's plant FMU

The archive holds

* ``SystemStructure.ssd``: one system named after the run, one FMU component per robot
  (``resources/WMRPlant.fmu``, the FMI 2.0 Co-Simulation FMU), the system's connectors (per
  robot ``robotN_u_R``, ``robotN_u_L`` in, ``robotN_x`` ... ``robotN_i_L`` out, with units) and the
  connections from them to the components and back: what a signal-level importer needs to drive
  the plants and read them; the default experiment (0 to the run's duration) and the
  communication step as an annotation; an annotation naming what SSP 1.0 cannot hold (below);
* ``resources/robotN.ssv``: each robot's parameter set (every plant parameter and the initial
  state x0 ... omega0, the values the co-simulation gives its PlantFMU, written so that they read
  back as the same doubles), bound to its component;
* ``resources/WMRPlant.fmu``.

Not in the SSP (SSP 1.0 connects scalar signals): the controllers (they are not FMUs), the CAN FD
bus between plants and controllers (frames, IDs, arbitration, timing, faults), the communication
graph and the weight exchange over the bus. A bus needs FMI-LS-BUS (frames as FMI 3.0 binary
variables with clocks, grouped in terminals) and an SSP with terminals to connect them.
"""
from __future__ import annotations

import math
import shutil
import tempfile
import time
import zipfile
import xml.etree.ElementTree as ET
from dataclasses import asdict
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from wmr_cosim.plant_fmus.reference import INPUT_NAMES, OUTPUT_NAMES

from .scenario import RobotConfig, Scenario

__all__ = ["export_ssp", "plant_start_values", "NOT_IN_SSP"]

NS = {"ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
      "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}
ANNOTATION_NS = "urn:wmr-cosim:ssp:1"
FMU_RESOURCE = "resources/WMRPlant.fmu"
INITIAL_STATE = ("x0", "y0", "theta0", "v0", "omega0")

NOT_IN_SSP = ("SSP 1.0 connects scalar signals only. Not in this SSP: the controllers (not FMUs), the CAN FD bus "
              "between the plants and the controllers (frames, IDs, arbitration, timing, faults), the "
              "communication graph and the weight exchange. The bus needs FMI-LS-BUS (CAN frames as FMI 3.0 "
              "binary variables with clocks, grouped in terminals) and an SSP with terminals; until then drive "
              "robotN_u_R, robotN_u_L and read robotN_x ... robotN_i_L, or run the scenario file with wmr-cosim.")


def plant_start_values(robot: RobotConfig) -> dict[str, float]:
    """The values the co-simulation sets on a robot's FMU: its PlantParams and initial pose."""
    values = {k: float(v) for k, v in asdict(robot.plant).items()}
    values.update(zip(INITIAL_STATE, (float(v) for v in robot.initial_pose())))
    return values


def _units(md_root: ET.Element) -> tuple[dict[str, str], list[ET.Element]]:
    unit_of = {v.get("name"): v.find("Real").get("unit") for v in md_root.findall("./ModelVariables/ScalarVariable")}
    return unit_of, md_root.findall("./UnitDefinitions/Unit")


def _real(value: float) -> str:
    """repr: the shortest text that reads back as the same double."""
    if not math.isfinite(value):
        raise ValueError(f"a parameter value must be finite, got {value!r}")
    return repr(float(value))


def _unit_lines(units: list[ET.Element], used: set[str], indent: str) -> list[str]:
    lines = []
    for u in units:
        if u.get("name") not in used:
            continue
        base = u.find("BaseUnit")
        attrs = " ".join(f"{k}={quoteattr(v)}" for k, v in (base.attrib.items() if base is not None else ()))
        lines.append(f'{indent}<ssc:Unit name={quoteattr(u.get("name"))}><ssc:BaseUnit {attrs}/></ssc:Unit>')
    return lines


def parameter_set(name: str, values: dict[str, float], unit_of: dict[str, str], units: list[ET.Element]) -> str:
    """A .ssv of `values` (exact doubles), with the units it uses."""
    rows = []
    for key, value in values.items():
        unit = unit_of.get(key)
        attr = f" unit={quoteattr(unit)}" if unit else ""
        rows.append(f'    <ssv:Parameter name={quoteattr(key)}><ssv:Real value="{_real(value)}"{attr}/></ssv:Parameter>')
    used = {unit_of[k] for k in values if unit_of.get(k)}
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<ssv:ParameterSet xmlns:ssv="{NS["ssv"]}" xmlns:ssc="{NS["ssc"]}" version="1.0" name={quoteattr(name)}>\n'
            f'  <ssv:Parameters>\n' + "\n".join(rows) + "\n  </ssv:Parameters>\n"
            f'  <ssv:Units>\n' + "\n".join(_unit_lines(units, used, "    ")) + "\n  </ssv:Units>\n</ssv:ParameterSet>\n")


def system_structure(sc: Scenario, md_root: ET.Element, when: str) -> str:
    """SystemStructure.ssd of the scenario's plants (module docstring)."""
    unit_of, units = _units(md_root)
    name = sc.run.name if getattr(sc.run, "name", None) else "wmr-system"

    def connector(cname: str, kind: str, unit: str | None) -> str:
        u = f" unit={quoteattr(unit)}" if unit else ""
        return f'      <ssd:Connector name={quoteattr(cname)} kind="{kind}"><ssc:Real{u}/></ssd:Connector>'

    sys_conn, elements, connections = [], [], []
    for rb in sc.robots:
        r = rb.name
        comp = []
        for var in INPUT_NAMES:
            sys_conn.append(connector(f"{r}_{var}", "input", unit_of[var]))
            comp.append(connector(var, "input", unit_of[var]).replace("      ", "          ", 1))
            connections.append(f'      <ssd:Connection startConnector="{r}_{var}" endElement={quoteattr(r)} '
                               f'endConnector="{var}"/>')
        for var in OUTPUT_NAMES:
            sys_conn.append(connector(f"{r}_{var}", "output", unit_of[var]))
            comp.append(connector(var, "output", unit_of[var]).replace("      ", "          ", 1))
            connections.append(f'      <ssd:Connection startElement={quoteattr(r)} startConnector="{var}" '
                               f'endConnector="{r}_{var}"/>')
        elements.append(
            f'      <ssd:Component name={quoteattr(r)} type="application/x-fmu-sharedlibrary" source="{FMU_RESOURCE}" '
            f'description={quoteattr(f"robot {r}: the WMRPlant FMU with its parameter set")}>\n'
            f'        <ssd:Connectors>\n' + "\n".join(comp) + '\n        </ssd:Connectors>\n'
            f'        <ssd:ParameterBindings>\n'
            f'          <ssd:ParameterBinding source="resources/{r}.ssv"/>\n'
            f'        </ssd:ParameterBindings>\n'
            f'      </ssd:Component>')
    unit_lines = _unit_lines(units, {unit_of[v] for v in (*INPUT_NAMES, *OUTPUT_NAMES)}, "    ")
    desc = (f"{len(sc.robots)} differential-drive robots ({', '.join(rb.name for rb in sc.robots)}), each the "
            f"WMRPlant FMU with its parameters and initial pose; inputs: the motor voltages, outputs: the sensor "
            f"values. Communication step {sc.run.dt:g} s.")
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription xmlns:ssc="{NS['ssc']}" xmlns:ssd="{NS['ssd']}" xmlns:ssv="{NS['ssv']}"
  version="1.0" name={quoteattr(name)} description={quoteattr(desc)}
  generationTool="wmr-cosim export-ssp" generationDateAndTime="{when}">
  <ssd:System name={quoteattr(name)} description={quoteattr(desc)}>
    <ssd:Connectors>
{chr(10).join(sys_conn)}
    </ssd:Connectors>
    <ssd:Elements>
{chr(10).join(elements)}
    </ssd:Elements>
    <ssd:Connections>
{chr(10).join(connections)}
    </ssd:Connections>
    <ssd:Annotations>
      <ssc:Annotation type="org.wmr-cosim.not-in-ssp"><wmr:NotInThisSSP xmlns:wmr="{ANNOTATION_NS}">{escape(NOT_IN_SSP)}</wmr:NotInThisSSP></ssc:Annotation>
    </ssd:Annotations>
  </ssd:System>
  <ssd:Units>
{chr(10).join(unit_lines)}
  </ssd:Units>
  <ssd:DefaultExperiment startTime="0" stopTime="{_real(sc.run.duration)}">
    <ssd:Annotations>
      <ssc:Annotation type="org.wmr-cosim.communication-step"><wmr:CommunicationStep xmlns:wmr="{ANNOTATION_NS}" stepSize="{_real(sc.run.dt)}"/></ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""


def export_ssp(sc: Scenario, out: str | Path, fmu: str | Path | None = None) -> Path:
    """Write the scenario's plants as an SSP to `out` (replaced atomically); return its path.

    `fmu`: the FMI 2.0 WMRPlant FMU to pack (default: the cached build)."""
    from wmr_cosim.plant_fmus.build import default_fmu

    fmu = Path(fmu) if fmu is not None else default_fmu()
    with zipfile.ZipFile(fmu) as zf:
        md_root = ET.fromstring(zf.read("modelDescription.xml"))
    if md_root.get("fmiVersion") != "2.0":
        raise ValueError(f"{fmu}: the SSP packs the FMI 2.0 FMU (SSP 1.0 importers run FMI 2.0), got "
                         f"{md_root.get('fmiVersion')}")
    unit_of, units = _units(md_root)
    epoch = time.gmtime()
    when = time.strftime("%Y-%m-%dT%H:%M:%SZ", epoch)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files = {"SystemStructure.ssd": system_structure(sc, md_root, when).encode()}
    for rb in sc.robots:
        files[f"resources/{rb.name}.ssv"] = parameter_set(rb.name, plant_start_values(rb), unit_of, units).encode()
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        with zipfile.ZipFile(tmp_path, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, data in files.items():
                zf.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data, zipfile.ZIP_DEFLATED)
            info = zipfile.ZipInfo(FMU_RESOURCE, date_time=(1980, 1, 1, 0, 0, 0))
            with open(fmu, "rb") as src, zf.open(info, "w") as dst:
                shutil.copyfileobj(src, dst)
        tmp_path.replace(out)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return out
