"""A small FMI-LS-BUS importer over fmpy's low-level FMU3Slave API (no container needed).

`LsBusSystem` connects the Bus Terminals of FMI 3 Co-Simulation FMUs (Network FMUs to a Bus
Simulation FMU, or two Network FMUs directly) and runs them event-driven; `BusHarness` drives a
Bus Simulation FMU alone, the test playing the Network FMUs by writing their operations into its
Rx_Data. Both follow FMI 3.0 CS with event mode and the "Variables" rules of FMI-LS-BUS:

* Time is integer nanoseconds. The next communication point is the earliest of the step grid
  (``step_ns``), every countdown Tx clock's next tick (``fmi3GetIntervalFraction``, exact) and every
  ``nextEventTime`` from ``fmi3UpdateDiscreteStates``.
* At every communication point all FMUs enter Event Mode, the countdown clocks due then are set
  active, and then, round after round until nothing moves: every terminal whose Tx clock is active
  (a countdown clock that ticked, or an output clock that reads active) has its Tx_Data read and
  set into the connected Rx_Data with the Rx clock active; every FMU's fmi3UpdateDiscreteStates
  runs (discreteStatesNeedUpdate asks for another round). Then all FMUs enter Step Mode.
* Terminals come from terminalsAndIcons/terminalsAndIcons.xml (terminalKind
  ``org.fmi-ls-bus.network-terminal``, members Rx_Data, Rx_Clock, Tx_Data, Tx_Clock); a terminal
  that lacks a member, or whose variables are not Binary / Clock, is a one-line `LsBusError`.

Log messages are collected as (FMU name, status, category, text), every value passed as
`LsBusSystem.passed`; `records` parses the
``key=value`` lines of the WMRCanBus / WMRCanNode "Frames" log.
"""
from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from wmr_cosim.errors import UserError

__all__ = ["LsBusError", "Terminal", "terminals_of", "LsBusSystem", "BusHarness", "records"]

_NOT_YET_KNOWN, _UNCHANGED, _CHANGED = 0, 1, 2
MAX_ROUNDS = 100


class LsBusError(UserError):
    """A terminal or FMU that does not fit the LS-BUS network abstraction (one line)."""


@dataclass(frozen=True)
class Terminal:
    name: str
    rx_data: int
    rx_clock: int
    tx_data: int
    tx_clock: int
    tx_kind: str  # "countdown" (input, time-based), "triggered" (output) or another intervalVariability


def terminals_of(unzipdir: Path, md) -> dict[str, Terminal]:
    """The Bus Terminals of an extracted FMU, by terminal name."""
    path = Path(unzipdir) / "terminalsAndIcons" / "terminalsAndIcons.xml"
    if not path.is_file():
        raise LsBusError(f"{md.modelName}: no terminalsAndIcons/terminalsAndIcons.xml (no Bus Terminal)")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise LsBusError(f"{md.modelName}: terminalsAndIcons.xml does not parse: {exc}") from None
    by_name = {v.name: v for v in md.modelVariables}
    out = {}
    for term in root.iter("Terminal"):
        if term.get("terminalKind") != "org.fmi-ls-bus.network-terminal":
            continue
        name = term.get("name", "?")
        members = {m.get("memberName"): m.get("variableName") for m in term.findall("TerminalMemberVariable")}
        missing = [m for m in ("Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock") if m not in members]
        if missing:
            raise LsBusError(f"{md.modelName}: Bus Terminal {name} has no {', '.join(missing)}")
        v = {}
        for m, typ in (("Rx_Data", "Binary"), ("Tx_Data", "Binary"), ("Rx_Clock", "Clock"), ("Tx_Clock", "Clock")):
            var = by_name.get(members[m])
            if var is None or var.type != typ:
                raise LsBusError(f"{md.modelName}: Bus Terminal {name}: {m} is {members[m]!r}, "
                                 f"which is not a {typ} variable of the FMU")
            v[m] = var
        tx = v["Tx_Clock"]
        kind = "triggered" if tx.causality == "output" else (tx.intervalVariability or "?")
        out[name] = Terminal(name, v["Rx_Data"].valueReference, v["Rx_Clock"].valueReference,
                             v["Tx_Data"].valueReference, tx.valueReference, kind)
    return out


class _Fmu:
    def __init__(self, name: str, path: Path, log: list, params: dict | None, logging_on: bool):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave

        self.name = name
        self.md = read_model_description(str(path))
        if self.md.coSimulation is None or self.md.fmiVersion != "3.0":
            raise LsBusError(f"{name}: not an FMI 3.0 Co-Simulation FMU")
        self.unzipdir = Path(extract(str(path)))
        self.terminals = terminals_of(self.unzipdir, self.md)
        self.fmu = FMU3Slave(guid=self.md.instantiationToken, unzipDirectory=str(self.unzipdir),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name)

        def _log(env, status, category, message, _n=name):
            log.append((_n, int(status), category.decode() if category else "", message.decode()))

        self.fmu.instantiate(loggingOn=logging_on, eventModeUsed=True, logMessage=_log)
        self.vars = {v.name: v for v in self.md.modelVariables}
        for key, value in (params or {}).items():
            self.set(key, value)

    def set(self, name: str, value) -> None:
        v = self.vars[name]
        setter = {"Int64": self.fmu.setInt64, "UInt64": self.fmu.setUInt64, "Float64": self.fmu.setFloat64,
                  "Boolean": self.fmu.setBoolean}[v.type]
        setter([v.valueReference], [value])

    def get(self, name: str):
        v = self.vars[name]
        getter = {"Int64": self.fmu.getInt64, "UInt64": self.fmu.getUInt64, "Float64": self.fmu.getFloat64,
                  "Boolean": self.fmu.getBoolean}[v.type]
        return getter([v.valueReference])[0]

    def interval_ns(self, vr: int):
        """(qualifier, ns) of a countdown clock."""
        from fmpy.fmi3 import fmi3IntervalQualifier, fmi3UInt64, fmi3ValueReference

        vrs, c, r, q = (fmi3ValueReference * 1)(vr), (fmi3UInt64 * 1)(), (fmi3UInt64 * 1)(), (fmi3IntervalQualifier * 1)()
        self.fmu.fmi3GetIntervalFraction(self.fmu.component, vrs, 1, c, r, q)
        ns = (int(c[0]) * 10**9 + int(r[0]) // 2) // int(r[0]) if int(r[0]) else 0
        return int(q[0]), ns

    def free(self) -> None:
        try:
            self.fmu.terminate()
        except Exception:  # noqa: BLE001 - an FMU already in an error state: free it anyway
            pass
        self.fmu.freeInstance()
        shutil.rmtree(self.unzipdir, ignore_errors=True)  # fmpy's extraction


class _Clocked:
    """Countdown clock bookkeeping shared by the two drivers."""

    def __init__(self):
        self.next: dict[tuple[int, int], int] = {}  # (fmu index, clock vr) -> next tick (ns)

    def update(self, fmus: Sequence[_Fmu], now: int, countdowns: Iterable[tuple[int, int]]) -> None:
        for fi, vr in countdowns:
            q, ns = fmus[fi].interval_ns(vr)
            if q == _CHANGED:
                self.next[(fi, vr)] = now + ns
            elif q == _NOT_YET_KNOWN or (q == _UNCHANGED and self.next.get((fi, vr), now) <= now):
                self.next.pop((fi, vr), None)

    def due(self, t: int) -> list[tuple[int, int]]:
        return [k for k, v in self.next.items() if v == t]


class LsBusSystem:
    """FMUs [(name, path)], links [(fmu a, terminal a, fmu b, terminal b)] (Tx of each side to the
    Rx of the other), a step grid in ns; ``reverse`` passes the links in the opposite order (the
    results must not depend on it); ``params`` {fmu name: {variable: value}} before initialization."""

    def __init__(self, fmus: Sequence[tuple[str, Path]], links: Sequence[tuple[str, str, str, str]], step_ns: int,
                 params: dict | None = None, reverse: bool = False, logging_on: bool = True):
        self.log: list[tuple[str, int, str, str]] = []
        self.fmus = [_Fmu(n, Path(p), self.log, (params or {}).get(n), logging_on) for n, p in fmus]
        index = {f.name: i for i, f in enumerate(self.fmus)}
        self.pipes = []  # (src fmu, src terminal, dst fmu, dst terminal)
        for a, ta, b, tb in links:
            for x, tx, y, ty in ((a, ta, b, tb), (b, tb, a, ta)):
                if x not in index or tx not in self.fmus[index[x]].terminals:
                    raise LsBusError(f"link {a}.{ta} - {b}.{tb}: {x} has no Bus Terminal {tx}")
                self.pipes.append((index[x], self.fmus[index[x]].terminals[tx], index[y],
                                   self.fmus[index[y]].terminals[ty]))
        if reverse:
            self.pipes.reverse()
        self.step_ns = int(step_ns)
        self.clocks = _Clocked()
        self.countdowns = [(i, t.tx_clock) for i, f in enumerate(self.fmus) for t in f.terminals.values()
                           if t.tx_kind == "countdown"]
        self.now = 0
        self.next_event: int | None = None
        # every value passed: (t_ns, source FMU, source terminal, destination FMU, destination terminal, bytes)
        self.passed: list[tuple[int, str, str, str, str, bytes]] = []

    def _event(self, due: list[tuple[int, int]]) -> None:
        fmus = self.fmus
        for fi, vr in due:
            fmus[fi].fmu.setClock([vr], [True])
        ticked = set(due)
        passed: set[int] = set()
        self.next_event = None
        for _ in range(MAX_ROUNDS):
            moved = False
            for p, (si, st, di, dt) in enumerate(self.pipes):
                if st.tx_kind == "countdown":
                    active = (si, st.tx_clock) in ticked and p not in passed
                else:
                    active = bool(fmus[si].fmu.getClock([st.tx_clock])[0])
                if not active:
                    continue
                passed.add(p)
                data = fmus[si].fmu.getBinary([st.tx_data])[0] or b""
                fmus[di].fmu.setClock([dt.rx_clock], [True])
                fmus[di].fmu.setBinary([dt.rx_data], [data])
                self.passed.append((self.now, fmus[si].name, st.name, fmus[di].name, dt.name, data))
                moved = True
            more = False
            for f in fmus:
                need, term, _, _, defined, t_next = f.fmu.updateDiscreteStates()
                if term:
                    raise LsBusError(f"{f.name} asked to terminate the simulation at {self.now} ns")
                more |= bool(need)
                if defined:
                    t = int(round(t_next * 1e9))
                    if t > self.now and (self.next_event is None or t < self.next_event):
                        self.next_event = t
            if not (more or moved):
                break
        else:
            raise LsBusError(f"the event iteration at {self.now} ns did not end after {MAX_ROUNDS} rounds")
        self.clocks.update(fmus, self.now, self.countdowns)
        for f in fmus:
            f.fmu.enterStepMode()

    def run(self, stop_ns: int) -> None:
        for f in self.fmus:
            f.fmu.enterInitializationMode(startTime=0.0)
        for f in self.fmus:
            f.fmu.exitInitializationMode()  # now in Event Mode
        self._event([])
        while self.now < stop_ns:
            cands = [(self.now // self.step_ns + 1) * self.step_ns, stop_ns, *self.clocks.next.values()]
            if self.next_event is not None:
                cands.append(self.next_event)
            nxt = min(c for c in cands if c > self.now)
            for f in self.fmus:
                f.fmu.doStep(self.now * 1e-9, (nxt - self.now) * 1e-9)
            self.now = nxt
            for f in self.fmus:
                f.fmu.enterEventMode()
            self._event(self.clocks.due(nxt))

    def get(self, fmu: str, var: str):
        return next(f for f in self.fmus if f.name == fmu).get(var)

    def close(self) -> None:
        for f in self.fmus:
            f.free()


class BusHarness:
    """A Bus Simulation FMU alone; the caller's inputs [(t_ns, terminal index, bytes)] are the
    Network FMUs' Tx_Data. `run` returns every non-empty Tx_Data of the bus as (t_ns, terminal
    index, bytes). ``rx_first``: at an instant with both, set the inputs before reading the
    outputs (else after)."""

    def __init__(self, path: Path, params: dict | None = None, rx_first: bool = False):
        self.log: list[tuple[str, int, str, str]] = []
        self.bus = _Fmu("bus", Path(path), self.log, params, True)
        self.terms = [self.bus.terminals[k] for k in sorted(self.bus.terminals, key=lambda n: int(n[4:]))]
        self.rx_first = rx_first
        self.clocks = _Clocked()
        self.countdowns = [(0, t.tx_clock) for t in self.terms if t.tx_kind == "countdown"]

    def _read(self, now: int, due, out: list) -> None:
        f = self.bus.fmu
        for k, t in enumerate(self.terms):
            if t.tx_kind == "countdown":
                if (0, t.tx_clock) not in due:
                    continue
                due.discard((0, t.tx_clock))
            elif not f.getClock([t.tx_clock])[0]:
                continue
            data = f.getBinary([t.tx_data])[0] or b""
            if data:
                out.append((now, k, data))

    def run(self, inputs: Iterable[tuple[int, int, bytes]], stop_ns: int) -> list[tuple[int, int, bytes]]:
        f, out = self.bus.fmu, []
        pending = sorted(inputs, key=lambda x: x[0])
        f.enterInitializationMode(startTime=0.0)
        f.exitInitializationMode()
        now, nxt_event, first = 0, None, True
        while True:
            if not first:
                f.enterEventMode()
            first = False
            due = set(self.clocks.due(now))
            for fi, vr in due:
                f.setClock([vr], [True])
            here = [x for x in pending if x[0] == now]
            pending = [x for x in pending if x[0] != now]
            if not self.rx_first:
                self._read(now, due, out)
            for _, k, data in here:
                f.setClock([self.terms[k].rx_clock], [True])
                f.setBinary([self.terms[k].rx_data], [data])
            if self.rx_first:
                self._read(now, due, out)
            nxt_event = None
            for _ in range(MAX_ROUNDS):
                need, _, _, _, defined, t_next = f.updateDiscreteStates()
                if defined:
                    nxt_event = int(round(t_next * 1e9))
                self._read(now, due, out)  # output clocks that became active in this round
                if not need:
                    break
            self.clocks.update([self.bus], now, self.countdowns)
            f.enterStepMode()
            cands = [x[0] for x in pending[:1]] + list(self.clocks.next.values())
            if nxt_event is not None and nxt_event > now:
                cands.append(nxt_event)
            cands = [c for c in cands if now < c <= stop_ns]
            if not cands:
                return out
            nxt = min(cands)
            f.doStep(now * 1e-9, (nxt - now) * 1e-9)
            now = nxt

    def get(self, var: str):
        return self.bus.get(var)

    def close(self) -> None:
        self.bus.free()


def records(log: Iterable[tuple[str, int, str, str]], fmu: str | None = None, kind: str | None = None) -> list[dict]:
    """The ``word key=value ...`` lines of the Frames log as dicts (numbers as int; 'what' = word)."""
    out = []
    for name, _, category, text in log:
        if category != "Frames" or (fmu is not None and name != fmu):
            continue
        head, *pairs = text.split(" ")
        if not pairs or "=" not in pairs[0] or (kind is not None and head != kind):
            continue
        rec = {"fmu": name, "what": head}
        for p in pairs:
            k, _, v = p.partition("=")
            try:
                rec[k] = v if k == "data" else int(v, 0)
            except ValueError:
                rec[k] = v
        out.append(rec)
    return out
