"""Fast stepping wrapper around one WMRPlant FMU instance.

    with PlantFMU(path, params={"m": 10.0}, x0=1.0, name="robot1") as plant:
        y = plant.step(u_R, u_L, dt)          # numpy array, OUTPUT_NAMES order

The hot path (``step``) calls the typed ``fmi2SetReal / fmi2DoStep /
fmi2GetReal`` of fmpy's loaded library directly with preallocated ctypes
arrays and checks the returned status itself.  Any fmi2Error raises
:class:`PlantFMUError` naming the instance and quoting the FMU's log.

The FMU is unzipped once per (path, mtime, size) and the directory shared by
every instance in the process; the directories are removed at exit.

``compiled_log=True`` gives the FMU the compiled logger of plant_fmus/compiled.py (a numba
cfunc writing into a `LogRing`, no GIL needed) instead of a ctypes callback, so that the
instance can be stepped from nogil code by address (``comp_address``,
``function_addresses``); ``drain_log()`` moves the ring's messages into ``log``. Every other
method works as before (the errors they raise quote the drained messages).
"""
from __future__ import annotations

import atexit
import shutil
import threading
import weakref
from collections import deque
from ctypes import byref, c_double, c_size_t, c_uint, c_void_p, create_string_buffer
from pathlib import Path

import numpy as np

from .reference import INPUT_NAMES, OUTPUT_NAMES

__all__ = ["PlantFMU", "PlantFMUError"]

_FMI2_WARNING = 1
_STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
_INITIAL_STATE = ("x0", "y0", "theta0", "v0", "omega0")


class PlantFMUError(RuntimeError):
    """An FMI call of a WMRPlant instance failed (fmi2Error or worse)."""

    def __init__(self, instance: str, function: str, status: int, messages: list[str]):
        self.instance = instance
        self.function = function
        self.status = status
        self.messages = list(messages)
        detail = "; ".join(self.messages) if self.messages else "no message from the FMU"
        super().__init__(f"{instance}: {function} returned {_STATUS.get(status, status)}: {detail}")


# -- one unzip directory and model description per FMU file --------------------
_lock = threading.Lock()
_extracted: dict[tuple[str, int, int], tuple[str, object]] = {}


def _cleanup() -> None:
    for unzipdir, _ in _extracted.values():
        shutil.rmtree(unzipdir, ignore_errors=True)
    _extracted.clear()


atexit.register(_cleanup)


def _unzipped(path: Path) -> tuple[str, object]:
    from fmpy import extract, read_model_description

    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    with _lock:
        if key not in _extracted:
            unzipdir = extract(str(path))
            _extracted[key] = (unzipdir, read_model_description(unzipdir))
        return _extracted[key]


class _LogSink:
    """Receives the FMU's log messages (kept apart from PlantFMU: no reference cycle)."""

    def __init__(self, size: int):
        self.messages: deque[tuple[int, str, str]] = deque(maxlen=size)
        self.since = 0  # messages since the last checked call

    def __call__(self, env, instance, status, category, message):
        # fmi2.c passes finished text as a format without arguments ('%' doubled)
        text = message.decode("utf-8", "replace").replace("%%", "%") if message else ""
        cat = category.decode("utf-8", "replace") if category else ""
        self.messages.append((int(status), cat, text))
        self.since += 1

    def recent(self) -> list[str]:
        """Messages since the last call of recent(); the errors among them if any."""
        n = min(self.since, len(self.messages))
        self.since = 0
        last = list(self.messages)[len(self.messages) - n:]
        return [m for st, _, m in last if st > _FMI2_WARNING] or [m for _, _, m in last]


def _free(slave, alive: list, *keep_alive) -> None:
    """Finalizer: free the instance (and unload the library) exactly once.

    keep_alive holds the callback struct and logger until the instance is gone."""
    if alive and alive[0]:
        alive[0] = False
        try:
            slave.freeInstance()
        except Exception:  # pragma: no cover - best effort at interpreter exit
            pass


class _Instance:
    """What `PlantFMU` and `plant_fmus.fmu3.PlantFMU3` share: the status check of every FMI call
    (above warning: `PlantFMUError` with the FMU's last messages), the log drained from the
    compiled logger's ring, and the instance pointer for compiled callers. Both FMI versions
    number their statuses alike (OK 0, Warning 1, Discard 2, Error 3, Fatal 4)."""

    name: str
    _c: c_void_p
    _ring: object
    _sink: _LogSink

    def _check(self, function: str, status: int) -> None:
        if status > _FMI2_WARNING:
            raise PlantFMUError(self.name, function, status, self._recent())
        self.drain_log()
        self._sink.since = 0

    def _recent(self) -> list[str]:
        self.drain_log()
        return self._sink.recent()

    def drain_log(self) -> list[tuple[int, str, str]]:
        """compiled_log: the messages logged since the last drain, appended to ``log`` (as the
        Python logger appends them) and returned as (status, category, message); else []."""
        if self._ring is None:
            return []
        new = self._ring.drain()
        self._sink.messages.extend(new)
        self._sink.since += len(new)
        return new

    @property
    def comp_address(self) -> int:
        """The instance pointer (fmi2Component, fmi3Instance), for plant_fmus.compiled.step_plants."""
        return int(self._c)


class PlantFMU(_Instance):
    """One robot plant: instantiated, initialized and ready to step.

    ``params`` overrides parameters by name (``parameter_names``, from the
    model description); the initial state is given by the keywords
    ``x0 ... omega0``.  ``start_time`` is the time of the first communication
    point.  Between steps only ``tunable_parameters`` may change.
    """

    fmi_version = 2

    def __init__(self, path: str | Path | None = None, params: dict[str, float] | None = None, *,
                 x0: float = 0.0, y0: float = 0.0, theta0: float = 0.0, v0: float = 0.0,
                 omega0: float = 0.0, name: str = "WMRPlant", start_time: float = 0.0,
                 logging_on: bool = False, log_size: int = 200, compiled_log: bool = False,
                 log_bytes: int = 1 << 16):
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        if path is None:
            from .build import default_fmu

            path = default_fmu()
        self.path = Path(path).resolve()
        self.name = str(name)
        self._sink = _LogSink(log_size)
        self.log = self._sink.messages  # (status, category, message), newest last

        unzipdir, md = _unzipped(self.path)
        if not md.fmiVersion.startswith("2."):
            raise ValueError(f"{self.path} is an FMI {md.fmiVersion} FMU; PlantFMU runs FMI 2.0 (PlantFMU3: 3.0)")
        self.model_description = md
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self.parameter_names = tuple(v.name for v in md.modelVariables if v.causality == "parameter")
        self.tunable_parameters = frozenset(v.name for v in md.modelVariables
                                            if v.causality == "parameter"
                                            and v.variability == "tunable")

        overrides = dict(params or {})
        unknown = sorted(set(overrides) - set(self.parameter_names))
        if unknown:
            raise KeyError(f"{self.name}: unknown plant parameter(s) {unknown}; "
                           f"known: {', '.join(self.parameter_names)}")
        for key, val in zip(_INITIAL_STATE, (x0, y0, theta0, v0, omega0)):
            if key in overrides:
                raise ValueError(f"{self.name}: give {key} as keyword argument, not in params")
            overrides[key] = val

        # Callbacks with a logger of our own.  (fmpy's addLoggerProxy is not used:
        # it keeps ONE global Python logger for all FMUs in the process.)
        self._ring = None
        cb = fmi2CallbackFunctions()
        if compiled_log:  # a numba cfunc writing into a ring (plant_fmus/compiled.py)
            from .compiled import LogRing

            self._ring = LogRing(log_bytes)
            self._log_cb = fmi2CallbackLoggerTYPE(LogRing.logger_address())
            cb.componentEnvironment = self._ring.env_address
        else:
            self._log_cb = fmi2CallbackLoggerTYPE(self._sink)
        cb.logger = self._log_cb
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._callbacks = cb

        self._slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                                modelIdentifier=md.coSimulation.modelIdentifier,
                                instanceName=self.name)
        dll = self._slave.dll
        self._setReal = dll.fmi2SetReal
        self._getReal = dll.fmi2GetReal
        self._doStep = dll.fmi2DoStep
        try:
            self._slave.instantiate(callbacks=cb, loggingOn=logging_on)
        except Exception:
            msgs = self._recent()
            self._slave.freeLibrary()
            raise PlantFMUError(self.name, "fmi2Instantiate", 3, msgs) from None
        self._c = self._slave.component
        self._alive = [True]
        self._finalizer = weakref.finalize(self, _free, self._slave, self._alive,
                                           self._callbacks, self._log_cb, self._ring)

        # preallocated buffers for the hot path
        self._vr_in = (c_uint * 2)(*(self._vr[n] for n in INPUT_NAMES))
        self._u = (c_double * 2)()
        self._vr_out = (c_uint * len(OUTPUT_NAMES))(*(self._vr[n] for n in OUTPUT_NAMES))
        self._y = (c_double * len(OUTPUT_NAMES))()
        self._y_np = np.ctypeslib.as_array(self._y)
        self._one = (c_double * 1)()
        self._state = c_void_p()

        try:
            self._check("fmi2SetupExperiment",
                        dll.fmi2SetupExperiment(self._c, 0, 0.0, float(start_time), 0, 0.0))
            self._set_many("fmi2SetReal", overrides)
            self._check("fmi2EnterInitializationMode", dll.fmi2EnterInitializationMode(self._c))
            self._check("fmi2ExitInitializationMode", dll.fmi2ExitInitializationMode(self._c))
        except BaseException:
            self.close()
            raise
        self._t = float(start_time)

    # -- for compiled callers -----------------------------------------------------
    @property
    def function_addresses(self) -> tuple[int, int, int]:
        """The addresses of fmi2SetReal, fmi2DoStep, fmi2GetReal of the loaded library."""
        from ctypes import cast

        return tuple(int(cast(f, c_void_p).value) for f in (self._setReal, self._doStep, self._getReal))

    def _set_many(self, function: str, values: dict[str, float]) -> None:
        if not values:
            return
        names = list(values)
        vr = (c_uint * len(names))(*(self._vr[n] for n in names))
        val = (c_double * len(names))(*(float(values[n]) for n in names))
        self._check(function, self._setReal(self._c, vr, len(names), val))

    # -- stepping --------------------------------------------------------------
    def step(self, u_R: float, u_L: float, dt: float) -> np.ndarray:
        """Hold (u_R, u_L) for dt seconds; return the 9 outputs at the new time."""
        u = self._u
        u[0] = u_R
        u[1] = u_L
        st = self._setReal(self._c, self._vr_in, 2, u)
        if st > _FMI2_WARNING:
            self._check("fmi2SetReal(u_R, u_L)", st)
        st = self._doStep(self._c, self._t, dt, 1)
        if st > _FMI2_WARNING:
            self._check(f"fmi2DoStep(t={self._t!r}, dt={dt!r})", st)
        self._t += dt
        st = self._getReal(self._c, self._vr_out, len(OUTPUT_NAMES), self._y)
        if st > _FMI2_WARNING:
            self._check("fmi2GetReal", st)
        return self._y_np.copy()

    def set_inputs(self, u_R: float, u_L: float) -> None:
        """Set the voltages without stepping (the currents respond at once when L_a = 0)."""
        self._u[0] = u_R
        self._u[1] = u_L
        self._check("fmi2SetReal(u_R, u_L)", self._setReal(self._c, self._vr_in, 2, self._u))

    def outputs(self) -> np.ndarray:
        """The 9 outputs now, in OUTPUT_NAMES order."""
        self._check("fmi2GetReal", self._getReal(self._c, self._vr_out, len(OUTPUT_NAMES), self._y))
        return self._y_np.copy()

    def output_dict(self) -> dict[str, float]:
        return dict(zip(OUTPUT_NAMES, self.outputs().tolist()))

    def get(self, name: str) -> float:
        """Any Real variable (parameter, input, output, time) by name."""
        vr = (c_uint * 1)(self._vr[name])
        self._check(f"fmi2GetReal({name})", self._getReal(self._c, vr, 1, self._one))
        return self._one[0]

    def set_parameter(self, name: str, value: float) -> None:
        """Change a tunable parameter between steps (the FMU rejects fixed ones)."""
        if name not in self.parameter_names:
            raise KeyError(f"{self.name}: unknown plant parameter {name!r}")
        self._set_many(f"fmi2SetReal({name})", {name: value})

    @property
    def time(self) -> float:
        return self._t

    # -- FMU state ---------------------------------------------------------------
    def get_state_bytes(self) -> bytes:
        """The serialized FMU state (inputs, parameters, state, time)."""
        dll = self._slave.dll
        self._check("fmi2GetFMUstate", dll.fmi2GetFMUstate(self._c, byref(self._state)))
        size = c_size_t()
        self._check("fmi2SerializedFMUstateSize",
                    dll.fmi2SerializedFMUstateSize(self._c, self._state, byref(size)))
        buf = create_string_buffer(size.value)
        self._check("fmi2SerializeFMUstate",
                    dll.fmi2SerializeFMUstate(self._c, self._state, buf, size.value))
        return buf.raw

    def set_state_bytes(self, state: bytes) -> None:
        """Restore a state from get_state_bytes (of this or any WMRPlant instance)."""
        dll = self._slave.dll
        buf = create_string_buffer(bytes(state), len(state))
        self._check("fmi2DeSerializeFMUstate",
                    dll.fmi2DeSerializeFMUstate(self._c, buf, len(state), byref(self._state)))
        self._check("fmi2SetFMUstate", dll.fmi2SetFMUstate(self._c, self._state))
        self._t = self.get("time")

    # -- life cycle ----------------------------------------------------------------
    def terminate(self) -> None:
        self._check("fmi2Terminate", self._slave.dll.fmi2Terminate(self._c))

    def close(self) -> None:
        """Free the FMU state buffer and the instance (idempotent)."""
        if getattr(self, "_alive", None) and self._alive[0]:
            if self._state:
                self._slave.dll.fmi2FreeFMUstate(self._c, byref(self._state))
            self._finalizer()

    @property
    def closed(self) -> bool:
        return not (getattr(self, "_alive", None) and self._alive[0])

    def __enter__(self) -> "PlantFMU":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"t={self._t:g}"
        return f"PlantFMU({self.name!r}, {self.path.name}, {state})"

