"""Build the FMI-LS-BUS FMUs: WMRCanBus (Bus Simulation FMU, N terminals) and WMRCanNode examples.

    build_bus(out_dir, nodes=2) -> out_dir/WMRCanBus.fmu         (terminals Node1..NodeN)
    build_node(out_dir, name, schedule, ...) -> out_dir/<name>.fmu   (terminal CanChannel)
    write_example(out_dir) -> the bus, two nodes and bus+nodes.json for `fmucontainer -fmi 3`
    validate(path) -> problems fmpy finds (empty = valid)

Both are FMI 3.0 Co-Simulation FMUs with event mode, built like the plant FMU
(plant_fmus/build.py): modelDescription.xml, terminalsAndIcons/terminalsAndIcons.xml,
extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml (``isBusSimulationFMU``), sources/ (every C
file of lsbus_fmus/c/ the FMU needs, the generated configuration header and
buildDescription.xml, so that any importer can compile it) and binaries/<platform>/ compiled
here with the C compiler. An FMU is rebuilt only when the sha256 over its inputs (sources,
generated files, compiler, flags) changes; builds take a file lock and replace the .fmu
atomically. Value references: `BUS_VR`, `bus_terminal_vrs`, `NODE_VR` (the same numbers as the C).
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence
from xml.sax.saxutils import escape

from wmr_cosim.plant_fmus.build import (BuildOutputError, _check_out_dir, _compiler, _compiler_id,
                                         _file_sha256, _fmi_headers_dir, _zip_dir)

__all__ = ["DEFAULT_BUILD_DIR", "BUS_IDENTIFIER", "NODE_IDENTIFIER", "BUS_VR", "NODE_VR", "bus_terminal_vrs", "NodeFrame", "MIME_TYPE",
           "build_bus", "build_node", "write_example", "validate", "MAX_NODES"]

BUS_IDENTIFIER = "WMRCanBus"
NODE_IDENTIFIER = "WMRCanNode"
SOURCE_DIR = Path(__file__).resolve().parent / "c"
DEFAULT_BUILD_DIR = Path(__file__).resolve().parent / "_build"  # git-ignored cache (tests, examples)
MIME_TYPE = 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'
LS_VERSION = "1.0.0"
MAX_NODES = 64
BINARY_MAX = 65536  # maxSize of every Rx_Data / Tx_Data (RX_CAP, TX_CAP, BUF in the C)
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-fvisibility=hidden", "-Wall", "-Wextra")
LIBS = ("-lm",)
_RECIPE = "1"

BUS_SOURCES = ("canbus.c", "canbus_vars.c", "fmi3_layer.c")
BUS_HEADERS = ("canbus.h", "fmi3_model.h", "lsbus_can.h")
NODE_SOURCES = ("canode.c", "fmi3_layer.c")
NODE_HEADERS = ("fmi3_model.h", "lsbus_can.h")

# value references of canbus.h / canode.c
BUS_VR = {"time": 0, "NominalBitRate": 1, "DataBitRate": 2, "AcceptConfiguration": 3, "BusErrorProbability": 4,
          "Seed": 5, "ErrorFrame": 6, "BusErrorCode": 7, "FramesDelivered": 20, "BusErrors": 21,
          "ArbitrationLosses": 22, "FormatErrorsSent": 23, "FormatErrorsReceived": 24, "ConfigurationConflicts": 25,
          "FramesDropped": 26, "BusyTime": 27, "Undelivered": 28, "LateEvents": 29, "IgnoredOperations": 30,
          "BusNominalBitRate": 31, "BusDataBitRate": 32}
NODE_VR = {"time": 0, "Rx_Data": 1, "Tx_Data": 2, "Rx_Clock": 3, "Tx_Clock": 4, "RxFrames": 10, "Confirms": 11,
           "ArbitrationLost": 12, "BusErrors": 13, "FormatErrors": 14, "Sent": 15}


def bus_terminal_vrs(k: int) -> dict[str, int]:
    """Value references of terminal Node<k+1> (k = 0 .. nodes-1)."""
    base = 100 + 10 * k
    return {"Rx_Data": base, "Tx_Data": base + 1, "Rx_Clock": base + 2, "Tx_Clock": base + 3,
            "BusNotifications": base + 4}


@dataclass(frozen=True)
class NodeFrame:
    """One scheduled frame of an example node (time in ns of simulated time)."""
    t_ns: int
    id: int
    data: bytes = b""
    fd: bool = True
    brs: bool = True
    esi: bool = False
    ext: bool = False
    rtr: bool = False

    @property
    def flags(self) -> int:  # bus/compiled/frames.py FL_*
        return (1 if self.fd else 0) | (2 if self.fd and self.brs else 0) | (4 if self.fd and self.esi else 0) \
            | (8 if self.ext else 0) | (16 if self.rtr and not self.fd else 0)


# ---- generated files ---------------------------------------------------------------------

_MD_HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="{name}" instantiationToken="{token}"
    description="{description}" generationTool="wmr-cosim" variableNamingConvention="structured">
  <CoSimulation modelIdentifier="{ident}" needsExecutionTool="false" canBeInstantiatedOnlyOncePerProcess="false"
      canGetAndSetFMUState="false" canSerializeFMUState="false" canHandleVariableCommunicationStepSize="true"
      providesIntermediateUpdate="false" canReturnEarlyAfterIntermediateUpdate="false" hasEventMode="true"
      providesEvaluateDiscreteStates="true"/>
  <LogCategories>
    <Category name="logStatusWarning" description="warnings"/>
    <Category name="logStatusError" description="errors"/>
    <Category name="Frames" description="every frame, confirmation, bus error and configuration"/>
  </LogCategories>
  <DefaultExperiment startTime="0" stepSize="0.001"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
"""


def _binary(name: str, vr: int, causality: str, clock: int) -> str:
    start = '><Start value=""/></Binary>' if causality == "input" else '/>'
    initial = "" if causality == "input" else ' initial="calculated"'
    return (f'    <Binary name="{name}" valueReference="{vr}" causality="{causality}" variability="discrete"{initial} '
            f'clocks="{clock}" maxSize="{BINARY_MAX}" mimeType="{escape(MIME_TYPE, {chr(34): "&quot;"})}"{start}\n')


def _bus_model_description(nodes: int, token: str, triggered: bool) -> str:
    vr = BUS_VR
    out = [_MD_HEAD.format(name=BUS_IDENTIFIER, token=token, ident=BUS_IDENTIFIER,
                           description=f"FMI-LS-BUS CAN / CAN FD Bus Simulation for {nodes} Network FMUs "
                                       "(worst-case bit stuffing, BRS, arbitration by ID)")]
    params = [("Int64", "NominalBitRate", "1000000", "bit/s of the arbitration phase (until a node configures it)"),
              ("Int64", "DataBitRate", "5000000", "bit/s of the BRS data phase (until a node configures it)"),
              ("Boolean", "AcceptConfiguration", "true", "the first baud rate a node configures sets the bus's"),
              ("Float64", "BusErrorProbability", "0", "probability of a bus error per transmission attempt"),
              ("Int64", "Seed", "1", "seed of the error injection"),
              ("Int64", "ErrorFrame", "-1", "the frame (0-based, in the order received) whose first attempt fails"),
              ("Int64", "BusErrorCode", "4", "FMI-LS-BUS error code of injected errors (1..6, 4 CRC)")]
    for typ, name, start, desc in params:
        out.append(f'    <{typ} name="{name}" valueReference="{vr[name]}" causality="parameter" variability="fixed" '
                   f'start="{start}" description="{escape(desc)}"/>\n')
    outputs = [("Int64", "FramesDelivered"), ("Int64", "BusErrors"), ("Int64", "ArbitrationLosses"),
               ("Int64", "FormatErrorsSent"), ("Int64", "FormatErrorsReceived"), ("Int64", "ConfigurationConflicts"),
               ("Int64", "FramesDropped"), ("Float64", "BusyTime"), ("Int64", "Undelivered"), ("Int64", "LateEvents"),
               ("Int64", "IgnoredOperations"), ("Int64", "BusNominalBitRate"), ("Int64", "BusDataBitRate")]
    for typ, name in outputs:
        desc = ' description="time the wire was busy [s]"' if name == "BusyTime" else ""
        out.append(f'    <{typ} name="{name}" valueReference="{vr[name]}" causality="output" variability="discrete"'
                   f'{desc}/>\n')
    for k in range(nodes):
        t, n = bus_terminal_vrs(k), f"Node{k + 1}"
        out.append(_binary(f"{n}.Rx_Data", t["Rx_Data"], "input", t["Rx_Clock"]))
        out.append(_binary(f"{n}.Tx_Data", t["Tx_Data"], "output", t["Tx_Clock"]))
        out.append(f'    <Clock name="{n}.Rx_Clock" valueReference="{t["Rx_Clock"]}" causality="input" '
                   'intervalVariability="triggered"/>\n')
        tx = 'causality="output" intervalVariability="triggered"' if triggered else \
            'causality="input" intervalVariability="countdown"'
        out.append(f'    <Clock name="{n}.Tx_Clock" valueReference="{t["Tx_Clock"]}" {tx}/>\n')
        out.append(f'    <Boolean name="{n}.Configuration.BusNotifications" valueReference="{t["BusNotifications"]}" '
                   'causality="output" variability="constant" start="true"/>\n')
    out.append("  </ModelVariables>\n  <ModelStructure>\n")
    for typ, name in outputs:
        out.append(f'    <Output valueReference="{vr[name]}"/>\n')
    for k in range(nodes):
        t = bus_terminal_vrs(k)
        out.append(f'    <Output valueReference="{t["Tx_Data"]}"/>\n')
        out.append(f'    <Output valueReference="{t["BusNotifications"]}"/>\n')
        if triggered:
            out.append(f'    <Output valueReference="{t["Tx_Clock"]}"/>\n')
    for typ, name in outputs:
        out.append(f'    <InitialUnknown valueReference="{vr[name]}"/>\n')
    if triggered:
        out.extend(f'    <InitialUnknown valueReference="{bus_terminal_vrs(k)["Tx_Clock"]}"/>\n' for k in range(nodes))
    out.append("  </ModelStructure>\n</fmiModelDescription>\n")
    return "".join(out)


def _terminal(name: str, prefix: str, notifications: str | None) -> str:
    members = "".join(f'      <TerminalMemberVariable variableKind="signal" variableName="{prefix}.{m}" memberName="{m}"/>\n'
                      for m in ("Rx_Clock", "Rx_Data", "Tx_Clock", "Tx_Data"))
    conf = ""
    if notifications:
        conf = ('      <Terminal terminalKind="org.fmi-ls-bus.network-terminal.configuration" name="Configuration" '
                'matchingRule="bus">\n        <TerminalMemberVariable variableKind="signal" '
                f'variableName="{notifications}" memberName="BusNotifications"/>\n      </Terminal>\n')
    return (f'    <Terminal terminalKind="org.fmi-ls-bus.network-terminal" matchingRule="org.fmi-ls-bus.transceiver" '
            f'name="{name}" description="CAN bus terminal">\n{members}{conf}    </Terminal>\n')


def _terminals(body: str) -> str:
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiTerminalsAndIcons fmiVersion="3.0">\n  <Terminals>\n'
            f'{body}  </Terminals>\n</fmiTerminalsAndIcons>\n')


def _manifest(bus_simulation: bool) -> str:
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiLayeredStandardManifest '
            'xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest" fmi-ls:fmi-ls-name="org.fmi-standard.fmi-ls-bus" '
            f'fmi-ls:fmi-ls-version="{LS_VERSION}" fmi-ls:fmi-ls-description="FMI-LS-BUS: network abstraction (CAN)" '
            f'isBusSimulationFMU="{"true" if bus_simulation else "false"}"/>\n')


def _build_description(ident: str, sources: Sequence[str]) -> str:
    files = "".join(f'      <SourceFile name="{s}"/>\n' for s in sources)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{ident}">\n    <SourceFileSet language="C99">\n{files}'
            '    </SourceFileSet>\n  </BuildConfiguration>\n</fmiBuildDescription>\n')


def _node_model_description(name: str, token: str, countdown: bool) -> str:
    v = NODE_VR
    out = [_MD_HEAD.format(name=name, token=token, ident=NODE_IDENTIFIER,
                           description="FMI-LS-BUS CAN Network FMU sending a fixed schedule (wmr-cosim example)")]
    out.append(_binary("CanChannel.Rx_Data", v["Rx_Data"], "input", v["Rx_Clock"]))
    out.append(_binary("CanChannel.Tx_Data", v["Tx_Data"], "output", v["Tx_Clock"]))
    out.append(f'    <Clock name="CanChannel.Rx_Clock" valueReference="{v["Rx_Clock"]}" causality="input" '
               'intervalVariability="triggered"/>\n')
    tx = 'causality="input" intervalVariability="countdown"' if countdown else \
        'causality="output" intervalVariability="triggered"'
    out.append(f'    <Clock name="CanChannel.Tx_Clock" valueReference="{v["Tx_Clock"]}" {tx}/>\n')
    counters = ("RxFrames", "Confirms", "ArbitrationLost", "BusErrors", "FormatErrors", "Sent")
    for c in counters:
        out.append(f'    <Int64 name="{c}" valueReference="{v[c]}" causality="output" variability="discrete"/>\n')
    out.append("  </ModelVariables>\n  <ModelStructure>\n")
    out.append(f'    <Output valueReference="{v["Tx_Data"]}"/>\n')
    if not countdown:
        out.append(f'    <Output valueReference="{v["Tx_Clock"]}"/>\n')
    out.extend(f'    <Output valueReference="{v[c]}"/>\n' for c in counters)
    if not countdown:
        out.append(f'    <InitialUnknown valueReference="{v["Tx_Clock"]}"/>\n')
    out.extend(f'    <InitialUnknown valueReference="{v[c]}"/>\n' for c in counters)
    out.append("  </ModelStructure>\n</fmiModelDescription>\n")
    return "".join(out)


def _node_config(token: str, schedule: Sequence[NodeFrame], config: Sequence[tuple[int, int]], countdown: bool,
                 reply: tuple[int, int] | None) -> str:
    rows = []
    for f in schedule:
        data = ", ".join(str(b) for b in f.data) or "0"
        rows.append(f"    {{{int(f.t_ns)}LL, 0x{f.id:X}u, {f.flags}, {len(f.data)}, {{{data}}}}},")
    cfg = [f"    {{{int(k)}u, {int(v)}u}}," for k, v in config]
    n, m = len(schedule), len(config)
    return "\n".join([
        "/* generated by lsbus_fmus/build.py */",
        f'#define NODE_TOKEN "{token}"',
        f"#define NODE_TX_COUNTDOWN {1 if countdown else 0}",
        f"#define NODE_REPLY_TO {reply[0] if reply else -1}",
        f"#define NODE_REPLY_ID {reply[1] if reply else -1}",
        f"#define NODE_NSCHED {n}",
        f"static const NodeFrame NODE_SCHEDULE[{max(n, 1)}] = {{", *(rows or ["    {0, 0, 0, 0, {0}},"]), "};",
        f"#define NODE_NCONFIG {m}",
        f"static const uint32_t NODE_CONFIG[{max(m, 1)}][2] = {{", *(cfg or ["    {0u, 0u},"]), "};", ""])


# ---- the build ---------------------------------------------------------------------------

def _platform3() -> tuple[str, str]:
    """FMI 3 platform tuple (binaries/x86_64-linux/) and library suffix."""
    import fmpy

    return fmpy.platform_tuple, fmpy.sharedLibraryExtension


def _digest(cc: str, ident: str, files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    h.update(f"recipe {_RECIPE} {ident}\ncc {_compiler_id(cc)}\nflags {' '.join(CFLAGS + LIBS)}\n".encode())
    h.update(f"platform {'/'.join(_platform3())}\n".encode())
    for name in sorted(files):
        h.update(f"file {name} {len(files[name])}\n".encode())
        h.update(files[name])
    return h.hexdigest()


def _up_to_date(fmu: Path, digest: str) -> bool:
    stamp = fmu.with_name(fmu.name + ".json")
    try:
        info = json.loads(stamp.read_text())
        return info.get("build_sha256") == digest and info.get("fmu_sha256") == _file_sha256(fmu)
    except (OSError, ValueError):
        return False


def _build(out_dir: Path, fmu_name: str, ident: str, make_files, sources: Sequence[str], force: bool) -> Path:
    """make_files(token) -> {path in the FMU: bytes}; the token is derived from the inputs."""
    import fcntl
    import subprocess

    cc = _compiler()
    probe = make_files("")  # the token depends on everything else
    token = f"{{{ident}-" + _digest(cc, ident, probe)[:32] + "}"
    files = make_files(token)
    digest = _digest(cc, ident, files)
    fmu = Path(out_dir).resolve() / f"{fmu_name}.fmu"
    if not force and _up_to_date(fmu, digest):
        return fmu
    _check_out_dir(Path(out_dir))
    fmu.parent.mkdir(parents=True, exist_ok=True)
    with open(fmu.parent / f".{fmu_name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not force and _up_to_date(fmu, digest):
            return fmu
        platform, ext = _platform3()
        with tempfile.TemporaryDirectory(dir=fmu.parent, prefix=".build-") as tmp:
            root = Path(tmp) / "fmu"
            for rel, data in files.items():
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                (root / rel).write_bytes(data)
            bindir = root / "binaries" / platform
            bindir.mkdir(parents=True)
            src = root / "sources"
            cmd = [cc, *CFLAGS, "-I", str(src), "-I", str(_fmi_headers_dir()), *[str(src / s) for s in sources],
                   "-o", str(bindir / f"{ident}{ext}"), *LIBS]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"compiling {ident} failed:\n{' '.join(cmd)}\n{res.stderr}")
            tmp_fmu = Path(tmp) / fmu.name
            _zip_dir(root, tmp_fmu)
            os.replace(tmp_fmu, fmu)
        stamp = fmu.with_name(fmu.name + ".json")
        stamp.with_name(stamp.name + ".tmp").write_text(json.dumps(
            {"build_sha256": digest, "fmu_sha256": _file_sha256(fmu), "token": token, "compiler": _compiler_id(cc),
             "cflags": list(CFLAGS + LIBS), "platform": platform}, indent=2) + "\n")
        os.replace(stamp.with_name(stamp.name + ".tmp"), stamp)
    return fmu


def _sources(names: Iterable[str]) -> dict[str, bytes]:
    return {f"sources/{n}": (SOURCE_DIR / n).read_bytes() for n in names}


def build_bus(out_dir: Path, nodes: int = 2, tx_clock: str = "countdown", force: bool = False,
              fmu_name: str | None = None) -> Path:
    """``out_dir/WMRCanBus.fmu`` with terminals Node1..Node<nodes>.

    ``tx_clock="countdown"``: each terminal's Tx_Clock is an input countdown clock whose interval
    is the time to the next delivery (time-based, what FMI-LS-BUS describes first);
    ``"triggered"``: an output triggered clock, ticking at communication points, with the next
    delivery time announced as nextEventTime of fmi3UpdateDiscreteStates (what
    fmu-manipulation-toolbox's container passes on to the nodes; its countdown handling does not
    set the nodes' Rx_Data). File name: WMRCanBus.fmu, or WMRCanBus-triggered.fmu."""
    if not isinstance(nodes, int) or not 1 <= nodes <= MAX_NODES:
        raise BuildOutputError(f"--can-bus: the bus has 1 .. {MAX_NODES} terminals, not {nodes}")
    if tx_clock not in ("countdown", "triggered"):
        raise BuildOutputError(f"--can-bus-clock: countdown or triggered, not {tx_clock!r}")
    triggered = tx_clock == "triggered"
    fmu_name = fmu_name or (BUS_IDENTIFIER + ("-triggered" if triggered else ""))

    def files(token: str) -> dict[str, bytes]:
        f = _sources(BUS_SOURCES + BUS_HEADERS)
        f["sources/canbus_config.h"] = (f"/* generated by lsbus_fmus/build.py */\n#define CANBUS_NODES {nodes}\n"
                                        f"#define CANBUS_TX_TRIGGERED {1 if triggered else 0}\n"
                                        f'#define CANBUS_TOKEN "{token}"\n').encode()
        f["sources/buildDescription.xml"] = _build_description(BUS_IDENTIFIER, BUS_SOURCES).encode()
        f["modelDescription.xml"] = _bus_model_description(nodes, token, triggered).encode()
        f["terminalsAndIcons/terminalsAndIcons.xml"] = _terminals("".join(
            _terminal(f"Node{k + 1}", f"Node{k + 1}", f"Node{k + 1}.Configuration.BusNotifications")
            for k in range(nodes))).encode()
        f["extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml"] = _manifest(True).encode()
        return f

    return _build(out_dir, fmu_name, BUS_IDENTIFIER, files, BUS_SOURCES, force)


def build_node(out_dir: Path, name: str, schedule: Sequence[NodeFrame], config: Sequence[tuple[int, int]] = (),
               countdown: bool = False, reply: tuple[int, int] | None = None, force: bool = False) -> Path:
    """``out_dir/<name>.fmu``: a WMRCanNode sending `schedule` (sorted by time) after `config`
    ((kind, value) Configuration operations); `countdown`: Tx_Clock is a countdown input clock
    (frames leave at exactly their time), else an output triggered clock (at the first
    communication point at or after it); `reply` = (id_in, id_out): answer frame id_in at once."""
    if not name.isidentifier():
        raise BuildOutputError(f"node name {name!r}: letters, digits and _ only")
    sched = sorted(schedule, key=lambda f: f.t_ns)
    for f in sched:
        if len(f.data) > 64 or f.t_ns < 0:
            raise BuildOutputError(f"node {name}: a frame has {len(f.data)} bytes or a negative time")

    def files(token: str) -> dict[str, bytes]:
        f = _sources(NODE_SOURCES + NODE_HEADERS)
        f["sources/canode_config.h"] = _node_config(token, sched, config, countdown, reply).encode()
        f["sources/buildDescription.xml"] = _build_description(NODE_IDENTIFIER, NODE_SOURCES).encode()
        f["modelDescription.xml"] = _node_model_description(name, token, countdown).encode()
        f["terminalsAndIcons/terminalsAndIcons.xml"] = _terminals(_terminal("CanChannel", "CanChannel", None)).encode()
        f["extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml"] = _manifest(False).encode()
        return f

    return _build(out_dir, name, NODE_IDENTIFIER, files, NODE_SOURCES, force)


def container_json(bus: str, nodes: Sequence[str], name: str = "bus+nodes.fmu", step_size: float = 1e-4) -> dict:
    """An fmucontainer description: node i's CanChannel on the bus's Node<i+1> (nodes first in each link)."""
    return {"name": name, "fmu": [bus, *nodes],
            "link": [[n, "CanChannel", bus, f"Node{i + 1}"] for i, n in enumerate(nodes)],
            "step_size": step_size}


def write_example(out_dir: Path, force: bool = False) -> list[Path]:
    """WMRCanBus-triggered (2 terminals), two example nodes and bus+nodes.json: node1 sends CAN FD frames
    0x100 (8 bytes, BRS) every 1 ms, node2 0x080 (64 bytes, BRS) at the same instants and a
    classic 0x700 every 5 ms; both configure 1 Mbit/s / 5 Mbit/s."""
    out = Path(out_dir)
    cfg = [(1, 1_000_000), (2, 5_000_000)]
    n1 = [NodeFrame(k * 1_000_000, 0x100, bytes([k % 256] * 8)) for k in range(1, 10)]
    n2 = [NodeFrame(k * 1_000_000, 0x080, bytes(range(64))) for k in range(1, 10)] + \
         [NodeFrame(k * 5_000_000, 0x700, b"\x05", fd=False) for k in (1,)]
    paths = [build_bus(out, 2, "triggered", force), build_node(out, "node1", n1, cfg, force=force),
             build_node(out, "node2", n2, cfg, force=force)]
    js = out / "bus+nodes.json"
    js.write_text(json.dumps(container_json(paths[0].name, ["node1.fmu", "node2.fmu"]), indent=2) + "\n")
    return [*paths, js]


def validate(path: Path) -> list[str]:
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(path)))
