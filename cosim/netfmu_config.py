"""`[[network_fmus]]`: FMI-LS-BUS Network FMUs on the robots' bus (docs/lsbus.md, scenarios/README.md).

    [[network_fmus]]
    fmu = "build/c_node/wmr_node.fmu"   # relative to the scenario file's directory
    terminal = "CanChannel"             # optional: needed only if the FMU has several CAN terminals
    replaces = 2                        # optional: robots[2]'s controller node is left out; the
                                        # plant bridge takes that robot's commands from the FMU
    name = "c_node"                     # optional: the name in messages (default: the file's stem)
    parameters = { u_R = 8.0, u_L = 4.0 }  # optional: start values of the FMU's parameters

Validated when the scenario is read, each with a one-line error naming the field: the file
exists and is a zip with modelDescription.xml of FMI 3 Co-Simulation with ``hasEventMode``; its
terminalsAndIcons/terminalsAndIcons.xml has a CAN Bus Terminal (``terminalKind =
org.fmi-ls-bus.network-terminal`` whose members include Rx_Data, Rx_Clock, Tx_Data, Tx_Clock
and whose Binary variables carry no MIME type or the LS-BUS CAN one); ``terminal`` names one of
them, or there is exactly one. ``replaces`` is a robot index (0-based, as ``robots[i]``) or a
robot's name, each robot replaced at most once. The bus must be one wire (``bus.topology =
"shared"``). A Configuration operation whose baud rate disagrees with [bus] is an error at run
time (the FMU sends it when it runs). ``parameters`` names variables of causality parameter (or
input) of the model description; a value's TOML type must fit the variable (Float32/64: a number;
Int*/UInt*: an integer; Boolean: true/false; String: a string).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

__all__ = ["NetworkFmuConfig", "parse_network_fmus", "can_terminals", "CAN_MIME"]

CAN_MIME = "application/org.fmi-standard.fmi-ls-bus.can"
MEMBERS = ("Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock")
FIELDS = ("fmu", "terminal", "replaces", "name", "parameters")
_INT_TYPES = ("Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")


@dataclass(frozen=True)
class NetworkFmuConfig:
    fmu: str  # absolute path of the .fmu
    terminal: str  # the CAN Bus Terminal used
    replaces: int = -1  # robot index whose controller node it replaces (-1: none)
    name: str = ""
    parameters: tuple = ()  # ((name, value), ...) in the scenario's order


def _read(zf: zipfile.ZipFile, member: str) -> bytes | None:
    try:
        return zf.read(member)
    except KeyError:
        return None


def can_terminals(path: str | Path) -> tuple[ET.Element, list[str], str]:
    """(modelDescription root, names of the CAN Bus Terminals, problem text or "") of an FMU file."""
    with zipfile.ZipFile(path) as zf:
        md = _read(zf, "modelDescription.xml")
        if md is None:
            return None, [], "has no modelDescription.xml"
        root = ET.fromstring(md)
        if not str(root.get("fmiVersion", "")).startswith("3."):
            return root, [], f"is an FMI {root.get('fmiVersion', '?')} FMU; a Network FMU is FMI 3.0 Co-Simulation"
        cs = root.find("CoSimulation")
        if cs is None:
            return root, [], "is not a Co-Simulation FMU (no <CoSimulation>)"
        if cs.get("hasEventMode") != "true":
            return root, [], "declares no event mode (CoSimulation hasEventMode is not true); LS-BUS needs it"
        ti = _read(zf, "terminalsAndIcons/terminalsAndIcons.xml")
    if ti is None:
        return root, [], "has no terminalsAndIcons/terminalsAndIcons.xml (no CAN Bus Terminal)"
    types = {}
    mv = root.find("ModelVariables")
    for v in (list(mv) if mv is not None else []):
        types[v.get("name")] = (v.tag, v.get("mimeType"))
    names = []
    for term in ET.fromstring(ti).iter("Terminal"):
        if term.get("terminalKind") != "org.fmi-ls-bus.network-terminal":
            continue
        members = {m.get("memberName"): m.get("variableName") for m in term.findall("TerminalMemberVariable")}
        if any(m not in members for m in MEMBERS):
            continue
        kinds = [types.get(members[m], (None, None)) for m in MEMBERS]
        if [k[0] for k in kinds] != ["Binary", "Clock", "Binary", "Clock"]:
            continue
        mimes = [kinds[0][1], kinds[2][1]]
        if any(m is not None and not m.startswith(CAN_MIME) for m in mimes):
            continue  # another bus (LIN, FlexRay, Ethernet)
        names.append(term.get("name", ""))
    return root, names, ""


def parse_network_fmus(raw: Any, base_dir: Path, robot_names: list[str], topology: str,
                       error: Callable[[str, str], Exception], realtime: bool = False) -> tuple[NetworkFmuConfig, ...]:
    """The `[[network_fmus]]` list, checked (module docstring); `error(field, text)` builds the
    scenario's one-line error."""
    if raw is None:
        return ()
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        raise error("network_fmus", "expected a list of tables ([[network_fmus]])")
    out = []
    replaced: dict[int, int] = {}
    for i, t in enumerate(raw):
        p = f"network_fmus[{i}]"
        if not isinstance(t, dict):
            raise error(p, "expected a table")
        for k in t:
            if k not in FIELDS:
                raise error(f"{p}.{k}", f"unknown field (known: {', '.join(FIELDS)})")
        fmu = t.get("fmu")
        if not isinstance(fmu, str) or not fmu:
            raise error(f"{p}.fmu", "the path of the Network FMU (a string) is required")
        path = (base_dir / fmu).resolve() if not Path(fmu).is_absolute() else Path(fmu)
        if not path.is_file():
            raise error(f"{p}.fmu", f"file not found: {path}")
        try:
            root, names, problem = can_terminals(path)
        except (zipfile.BadZipFile, OSError, ET.ParseError) as exc:
            raise error(f"{p}.fmu", f"{path.name} is not a readable FMU ({exc})") from None
        if problem:
            raise error(f"{p}.fmu", f"{path.name} {problem}")
        term = t.get("terminal", "")
        if not isinstance(term, str):
            raise error(f"{p}.terminal", "expected a string (a terminal name)")
        if not names:
            raise error(f"{p}.fmu", f"{path.name}: terminalsAndIcons.xml has no CAN Bus Terminal "
                                    "(org.fmi-ls-bus.network-terminal with Rx_Data, Rx_Clock, Tx_Data, Tx_Clock)")
        if term:
            if term not in names:
                raise error(f"{p}.terminal", f"{path.name} has no CAN Bus Terminal {term!r} (it has: {', '.join(names)})")
        elif len(names) > 1:
            raise error(f"{p}.terminal", f"{path.name} has several CAN Bus Terminals ({', '.join(names)}): name one")
        else:
            term = names[0]
        rep = t.get("replaces", -1)
        if isinstance(rep, str):
            if rep not in robot_names:
                raise error(f"{p}.replaces", f"no robot named {rep!r}")
            rep = robot_names.index(rep)
        elif isinstance(rep, bool) or not isinstance(rep, int):
            raise error(f"{p}.replaces", "expected a robot index (0-based) or a robot's name")
        elif rep != -1 and not 0 <= rep < len(robot_names):
            raise error(f"{p}.replaces", f"robot index {rep} out of range (0..{len(robot_names) - 1})")
        if rep >= 0:
            if rep in replaced:
                raise error(f"{p}.replaces", f"robots[{rep}] is already replaced by network_fmus[{replaced[rep]}]")
            replaced[rep] = i
        name = t.get("name", "")
        if not isinstance(name, str):
            raise error(f"{p}.name", "expected a string")
        params = _parameters(t.get("parameters", {}), root, f"{p}.parameters", path.name, error)
        out.append(NetworkFmuConfig(str(path), term, int(rep), name or path.stem, params))
    if out and realtime:
        raise error("network_fmus", "Network FMUs run in lockstep only (run.realtime = false)")
    if out and topology != "shared":
        raise error("network_fmus", f"Network FMUs join one bus: bus.topology must be \"shared\", not {topology!r}")
    if out and len(robot_names) + len(out) > 62:
        raise error("network_fmus", f"{len(robot_names)} robots and {len(out)} Network FMUs: at most 62 together")
    return tuple(out)


def _parameters(raw: Any, root: ET.Element, p: str, fname: str, error) -> tuple:
    if not isinstance(raw, dict):
        raise error(p, "expected a table of parameter values ({ name = value, ... })")
    mv = root.find("ModelVariables")
    by_name = {v.get("name"): v for v in (list(mv) if mv is not None else [])}
    out = []
    for k, val in raw.items():
        v = by_name.get(k)
        if v is None or v.get("causality") not in ("parameter", "input") or v.tag in ("Binary", "Clock"):
            raise error(f"{p}.{k}", f"{fname} has no parameter {k!r}")
        typ = v.tag
        if typ in ("Float32", "Float64"):
            ok = isinstance(val, (int, float)) and not isinstance(val, bool)
        elif typ in _INT_TYPES:
            ok = isinstance(val, int) and not isinstance(val, bool) and (val >= 0 or not typ.startswith("U"))
        elif typ == "Boolean":
            ok = isinstance(val, bool)
        else:
            ok = isinstance(val, str)
        if not ok:
            raise error(f"{p}.{k}", f"{k} is a {typ} parameter of {fname}; got {val!r}")
        out.append((k, float(val) if typ.startswith("Float") else val))
    return tuple(out)
