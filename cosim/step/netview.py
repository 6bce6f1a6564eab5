"""The Network FMUs of a scenario ([[network_fmus]]), opened for the compiled step: fmpy reads the
model description and loads the library; the instance is made with
``fmi3InstantiateCoSimulation(eventModeUsed = true, earlyReturnAllowed = false)`` and the compiled
logger (`plant_fmus.compiled.LogRing`, so the FMU may log from inside a nogil chunk), initialized
at t = 0 and left in Event Mode; from then on the compiled step calls it by address
(`cosim.step.netfmu`).

`NetworkFmuSet(sc)`: ``NF`` (the arrays of `netfmu.NetFmus`), ``replaced_mask`` (the robots whose
controller node a Network FMU replaces), ``error(code)`` (the one-line `NetworkFmuError` of a
stop), ``report()`` (what metrics.json shows), ``close()``.
"""
from __future__ import annotations

import shutil
from ctypes import c_uint32, c_void_p
from pathlib import Path

import numpy as np

from wmr_cosim.errors import UserError
from wmr_cosim.plant_fmus.compiled import LogRing, c_address

from . import netfmu as nf

__all__ = ["NetworkFmuSet", "NetworkFmuError"]


class NetworkFmuError(UserError):
    """A Network FMU that failed, asked to terminate, or disagrees with the bus (one line, exit 2)."""


class _Opened:
    """One Network FMU instance (module docstring)."""

    def __init__(self, j: int, cfg, prefix: str, logging_on: bool = False):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback
        from wmr_cosim.lsbus_fmus.master import LsBusError, terminals_of

        self.name = cfg.name
        self.label = f"{prefix}[{j}] ({cfg.name})"
        self.md = md = read_model_description(cfg.fmu)
        self.unzipdir = Path(extract(cfg.fmu))
        self.inst = None
        try:
            try:
                self.term = terminals_of(self.unzipdir, md)[cfg.terminal]
            except (LsBusError, KeyError) as exc:
                raise NetworkFmuError(f"{self.label}: {exc}") from None
            if self.term.tx_kind not in ("countdown", "triggered"):
                raise NetworkFmuError(f"{self.label}: terminal {cfg.terminal}: a Tx_Clock of interval variability "
                                      f"{self.term.tx_kind!r} is not supported (countdown or triggered output clocks)")
            self.ring = LogRing(1 << 16, fmi=3)
            self.log: list[tuple[int, str, str]] = []  # (status, category, text); the last 200 unless logging_on
            self.keep_log = bool(logging_on)
            self.slave = FMU3Slave(guid=md.instantiationToken, unzipDirectory=str(self.unzipdir),
                                   modelIdentifier=md.coSimulation.modelIdentifier, instanceName=cfg.name)
            dll = self.slave.dll
            self._log_cb = fmi3LogMessageCallback(LogRing.logger_address(3))
            self._no_update = fmi3IntermediateUpdateCallback()
            self._env = c_void_p(self.ring.env_address)
            resources = (self.unzipdir / "resources").as_posix() + "/"
            c = dll.fmi3InstantiateCoSimulation(cfg.name.encode(), md.instantiationToken.encode(), resources.encode(),
                                                False, bool(logging_on), True, False, (c_uint32 * 0)(), 0, self._env,
                                                self._log_cb, self._no_update)
            if not c:
                raise NetworkFmuError(f"{self.label}: fmi3InstantiateCoSimulation failed{self._last()}")
            self.inst = c
            self.slave.component = c
            self.vars = {v.name: v for v in md.modelVariables}
            for k, val in cfg.parameters:
                self.set(k, val)
            for call, status in (("fmi3EnterInitializationMode", dll.fmi3EnterInitializationMode(c, False, 0.0, 0.0,
                                                                                                   False, 0.0)),
                                 ("fmi3ExitInitializationMode", dll.fmi3ExitInitializationMode(c))):
                if status > 1:
                    raise NetworkFmuError(f"{self.label}: {call} returned {status}{self._last()}")
            self.fn = [c_address(getattr(dll, f)) for f in nf.FUNCTIONS] + [int(c)]
        except BaseException:
            self.close()
            raise

    def set(self, name: str, value) -> None:
        v = self.vars[name]
        setter = getattr(self.slave, "set" + v.type)
        setter([v.valueReference], [value.encode() if isinstance(value, str) else value])

    def get(self, name: str):
        """A variable's value (between chunks): fmpy's getter of its type."""
        v = self.vars[name]
        return getattr(self.slave, "get" + v.type)([v.valueReference])[0]

    def drain(self) -> None:
        self.log.extend(self.ring.drain())
        if not self.keep_log:
            del self.log[:-200]

    def _last(self) -> str:
        self.drain()
        bad = [t for st, _, t in self.log if st > 1] or [t for _, _, t in self.log[-3:]]
        return (": " + " | ".join(bad[-3:])) if bad else ""

    def close(self) -> None:
        if self.inst is not None:
            dll = self.slave.dll
            try:
                dll.fmi3Terminate(self.inst)
            except Exception:  # noqa: BLE001 - an FMU in an error state: free it anyway
                pass
            dll.fmi3FreeInstance(self.inst)
            self.inst = None
            try:
                self.slave.freeLibrary()
            except Exception:  # noqa: BLE001
                pass
        shutil.rmtree(self.unzipdir, ignore_errors=True)


class NetworkFmuSet:
    """The Network FMUs of a scenario, opened (module docstring)."""

    def __init__(self, sc, logging_on: bool = False):
        b = sc.bus
        cfgs = list(sc.network_fmus)
        self.cfgs = cfgs
        self.NF = nf.make_netfmus(len(cfgs), b.nominal_bitrate, b.data_bitrate)
        self.fmus: list[_Opened] = []
        self.replaced_mask = 0
        try:
            for j, c in enumerate(cfgs):
                o = _Opened(j, c, "network_fmus", logging_on)
                self.fmus.append(o)
                self.NF.fn[j] = np.array(o.fn, np.int64)
                t = o.term
                self.NF.vr[j] = np.array([t.rx_data, t.rx_clock, t.tx_data, t.tx_clock], np.uint32)
                self.NF.iv[j, nf.I_COUNTDOWN] = 1 if t.tx_kind == "countdown" else 0
                if c.replaces >= 0:
                    self.replaced_mask |= 1 << c.replaces
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return len(self.fmus)

    def get(self, j: int, name: str):
        return self.fmus[j].get(name)

    def drain(self) -> None:
        for o in self.fmus:
            o.drain()

    def error(self, code: int, sc) -> NetworkFmuError:
        """The error of a stop whose code is 8 * j + NF_* (`netfmu.nf_step_start` and friends)."""
        j, what = divmod(int(code), 8)
        o = self.fmus[j]
        iv = self.NF.iv[j]
        if what == nf.NF_CALL:
            return NetworkFmuError(f"{o.label}: {nf.CALL_NAMES[int(iv[nf.I_CALL])]} returned {int(iv[nf.I_STATUS])} "
                                   f"at t = {int(iv[nf.I_TF]) * 1e-9:.6f} s{o._last()}")
        if what == nf.NF_CONFIG:
            kind, val = int(iv[nf.I_CONF_KIND]), int(iv[nf.I_CONF_VALUE])
            field, want = ("nominal_bitrate", sc.bus.nominal_bitrate) if kind == 1 else ("data_bitrate",
                                                                                        sc.bus.data_bitrate)
            what_rate = "CAN (arbitration)" if kind == 1 else "CAN FD data"
            return NetworkFmuError(f"{o.label}: its Configuration sets the {what_rate} baud rate to {val} bit/s, "
                                   f"but bus.{field} is {want} bit/s")
        if what == nf.NF_TERMINATE:
            return NetworkFmuError(f"{o.label}: asked to terminate the simulation at t = "
                                   f"{int(iv[nf.I_TF]) * 1e-9:.6f} s{o._last()}")
        if what == nf.NF_ROUNDS:
            return NetworkFmuError(f"{o.label}: its event iteration at t = {int(iv[nf.I_TF]) * 1e-9:.6f} s did not "
                                   f"end after {nf.MAX_ROUNDS} rounds")
        return NetworkFmuError(f"{o.label}: the bus model's timer table is full")

    def report(self) -> list[dict]:
        out = []
        for j, (o, c) in enumerate(zip(self.fmus, self.cfgs)):
            iv = self.NF.iv[j]
            d = {"name": c.name, "fmu": Path(c.fmu).name, "terminal": c.terminal, "origin": int(iv[nf.I_ORIGIN]),
                 "tx_clock": o.term.tx_kind, "replaces": c.replaces}
            d.update({k: int(iv[nf.I_SENT + i]) for i, k in enumerate(nf.COUNTERS)})
            out.append(d)
        return out

    def close(self) -> None:
        for o in self.fmus:
            o.close()
        self.fmus = []
