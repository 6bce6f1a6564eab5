"""Fast stepping wrapper around one WMRPlant FMI 3.0 instance: the interface of ``PlantFMU``.

    with PlantFMU3(path, params={"m": 10.0}, x0=1.0, name="robot1") as plant:
        y = plant.step(u_R, u_L, dt)          # numpy array, OUTPUT_NAMES order

Same constructor, methods and errors as :class:`plant_fmus.fmu.PlantFMU` (step, set_inputs,
outputs, output_dict, get, set_parameter, time, get_state_bytes / set_state_bytes, terminate,
close), over ``fmi3SetFloat64 / fmi3DoStep / fmi3GetFloat64`` of fmpy's loaded library. Both FMUs
run the same model.c, so the outputs are the same doubles.

For compiled callers, :meth:`PlantFMU3.c_api` gives the addresses of the three functions and the
instance pointer (ints), with the value-reference and value buffers the wrapper itself uses:

    fmi3Status fmi3SetFloat64(void *instance, const uint32_t vr[], size_t nvr,
                              const double values[], size_t nValues);
    fmi3Status fmi3DoStep(void *instance, double currentCommunicationPoint, double stepSize,
                          bool noSetFMUStatePriorToCurrentPoint, bool *eventHandlingNeeded,
                          bool *terminateSimulation, bool *earlyReturn, double *lastSuccessfulTime);
    fmi3Status fmi3GetFloat64(void *instance, const uint32_t vr[], size_t nvr,
                              double values[], size_t nValues);

(fmi3Status is a C int: 0 OK, 1 Warning, 3 Error; bool is one byte). A caller that steps the
instance itself keeps the communication point: the FMU refuses a step whose
currentCommunicationPoint is not its time, and ``PlantFMU3.time`` is only the wrapper's record
(``sync_time()`` reads it back from the FMU). The logger is a Python callback unless
``logger_address`` names a C function ``void log(void *env, int status, const char *category,
const char *message)`` (e.g. a numba ``@cfunc``), with ``instance_environment`` as its first
argument: the FMU calls it only for errors (and, with logging_on, for its events), so a compiled
caller that runs without the GIL must pass one.

``compiled_log=True`` passes the compiled logger of plant_fmus/compiled.py (``fmu3_logger``, a
numba cfunc writing into a `LogRing`) with the ring as the instance environment, as
``PlantFMU(..., compiled_log=True)`` does for FMI 2.0: the instance can then be stepped by
``plant_fmus.compiled.step_plants`` (``comp_address``, ``function_addresses``, ``fmi_version``),
``drain_log()`` moves the ring's messages into ``log``, and the errors of every method quote
the drained messages.
"""
from __future__ import annotations

import weakref
from ctypes import byref, c_bool, c_double, c_size_t, c_uint8, c_uint32, c_void_p, cast
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .fmu import _INITIAL_STATE, PlantFMUError, _free, _Instance, _LogSink, _unzipped
from .reference import INPUT_NAMES, OUTPUT_NAMES

__all__ = ["PlantFMU3", "FMI3CApi"]

_WARNING = 1


class FMI3CApi(NamedTuple):
    """Addresses (ints) for calling the instance from compiled code (module docstring)."""

    instance: int
    set_float64: int
    do_step: int
    get_float64: int
    vr_inputs: np.ndarray    # uint32[2]: u_R, u_L
    vr_outputs: np.ndarray   # uint32[9]: OUTPUT_NAMES


class _LogSink3(_LogSink):
    """fmi3LogMessageCallback(env, status, category, message): the message is plain text."""

    def __call__(self, env, status, category, message):  # noqa: D401 - a callback
        text = message.decode("utf-8", "replace") if message else ""
        cat = category.decode("utf-8", "replace") if category else ""
        self.messages.append((int(status), cat, text))
        self.since += 1


class PlantFMU3(_Instance):
    """One robot plant (FMI 3.0): instantiated, initialized, in Step Mode and ready to step.

    ``params`` overrides parameters by name; the initial state is given by ``x0 ... omega0``;
    ``start_time`` is the first communication point. Between steps only ``tunable_parameters``
    may change. ``path`` defaults to the cached FMI 3.0 build (``default_fmu3``)."""

    fmi_version = 3

    def __init__(self, path: str | Path | None = None, params: dict[str, float] | None = None, *,
                 x0: float = 0.0, y0: float = 0.0, theta0: float = 0.0, v0: float = 0.0,
                 omega0: float = 0.0, name: str = "WMRPlant", start_time: float = 0.0,
                 logging_on: bool = False, log_size: int = 200, logger_address: int | None = None,
                 instance_environment: int | None = None, compiled_log: bool = False, log_bytes: int = 1 << 16):
        from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback

        if path is None:
            from .build import default_fmu3

            path = default_fmu3()
        self.path = Path(path).resolve()
        self.name = str(name)
        self._sink = _LogSink3(log_size)
        self.log = self._sink.messages  # (status, category, message), newest last (Python logger only)

        unzipdir, md = _unzipped(self.path)
        if not md.fmiVersion.startswith("3."):
            raise ValueError(f"{self.path} is an FMI {md.fmiVersion} FMU; PlantFMU3 runs FMI 3.0 (PlantFMU: 2.0)")
        self.model_description = md
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self.parameter_names = tuple(v.name for v in md.modelVariables if v.causality == "parameter")
        self.tunable_parameters = frozenset(v.name for v in md.modelVariables
                                            if v.causality == "parameter" and v.variability == "tunable")
        overrides = dict(params or {})
        unknown = sorted(set(overrides) - set(self.parameter_names))
        if unknown:
            raise KeyError(f"{self.name}: unknown plant parameter(s) {unknown}; "
                           f"known: {', '.join(self.parameter_names)}")
        for key, val in zip(_INITIAL_STATE, (x0, y0, theta0, v0, omega0)):
            if key in overrides:
                raise ValueError(f"{self.name}: give {key} as keyword argument, not in params")
            overrides[key] = val

        self._ring = None
        if compiled_log:  # a numba cfunc writing into a ring (plant_fmus/compiled.py)
            if logger_address is not None or instance_environment is not None:
                raise ValueError("compiled_log brings its own logger and instance environment")
            from .compiled import LogRing

            self._ring = LogRing(log_bytes, fmi=3)
            logger_address = LogRing.logger_address(3)
            instance_environment = self._ring.env_address

        self._slave = FMU3Slave(guid=md.guid, unzipDirectory=unzipdir,
                                modelIdentifier=md.coSimulation.modelIdentifier, instanceName=self.name)
        dll = self._slave.dll
        self._log_cb = fmi3LogMessageCallback(self._sink if logger_address is None else logger_address)
        self._no_update = fmi3IntermediateUpdateCallback()
        self._env = c_void_p(instance_environment)
        self._setF64 = dll.fmi3SetFloat64
        self._getF64 = dll.fmi3GetFloat64
        self._doStep = dll.fmi3DoStep
        resources = (Path(unzipdir) / "resources").as_posix() + "/"
        self._c = dll.fmi3InstantiateCoSimulation(
            self.name.encode(), md.guid.encode(), resources.encode(), False, bool(logging_on), False, False,
            (c_uint32 * 0)(), 0, self._env, self._log_cb, self._no_update)
        if not self._c:
            msgs = self._recent()
            self._slave.freeLibrary()
            raise PlantFMUError(self.name, "fmi3InstantiateCoSimulation", 3, msgs)
        self._slave.component = self._c
        self._alive = [True]
        self._finalizer = weakref.finalize(self, _free, self._slave, self._alive, self._log_cb, self._no_update,
                                           self._ring)

        # preallocated buffers for the hot path (also handed out by c_api())
        self._vr_in_np = np.array([self._vr[n] for n in INPUT_NAMES], dtype=np.uint32)
        self._vr_out_np = np.array([self._vr[n] for n in OUTPUT_NAMES], dtype=np.uint32)
        self._vr_in = np.ctypeslib.as_ctypes(self._vr_in_np)
        self._vr_out = np.ctypeslib.as_ctypes(self._vr_out_np)
        self._u = (c_double * 2)()
        self._y = (c_double * len(OUTPUT_NAMES))()
        self._y_np = np.ctypeslib.as_array(self._y)
        self._one = (c_double * 1)()
        self._flags = (c_bool(), c_bool(), c_bool())  # eventHandlingNeeded, terminateSimulation, earlyReturn
        self._last = c_double()
        self._state = c_void_p()
        self._t = float(start_time)
        try:
            self._set_many("fmi3SetFloat64", overrides)
            self._check("fmi3EnterInitializationMode",
                        dll.fmi3EnterInitializationMode(self._c, False, 0.0, float(start_time), False, 0.0))
            self._check("fmi3ExitInitializationMode", dll.fmi3ExitInitializationMode(self._c))
        except BaseException:
            self.close()
            raise

    # -- for compiled callers -----------------------------------------------------
    @property
    def function_addresses(self) -> tuple[int, int, int]:
        """The addresses of fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64 of the loaded library."""
        return tuple(int(cast(f, c_void_p).value) for f in (self._setF64, self._doStep, self._getF64))

    def _set_many(self, function: str, values: dict[str, float]) -> None:
        if not values:
            return
        names = list(values)
        vr = (c_uint32 * len(names))(*(self._vr[n] for n in names))
        val = (c_double * len(names))(*(float(values[n]) for n in names))
        self._check(function, self._setF64(self._c, vr, len(names), val, len(names)))

    # -- stepping --------------------------------------------------------------
    def step(self, u_R: float, u_L: float, dt: float) -> np.ndarray:
        """Hold (u_R, u_L) for dt seconds; return the 9 outputs at the new time."""
        u = self._u
        u[0] = u_R
        u[1] = u_L
        st = self._setF64(self._c, self._vr_in, 2, u, 2)
        if st > _WARNING:
            self._check("fmi3SetFloat64(u_R, u_L)", st)
        f = self._flags
        st = self._doStep(self._c, self._t, dt, True, byref(f[0]), byref(f[1]), byref(f[2]), byref(self._last))
        if st > _WARNING:
            self._check(f"fmi3DoStep(t={self._t!r}, dt={dt!r})", st)
        self._t += dt
        st = self._getF64(self._c, self._vr_out, len(OUTPUT_NAMES), self._y, len(OUTPUT_NAMES))
        if st > _WARNING:
            self._check("fmi3GetFloat64", st)
        return self._y_np.copy()

    def set_inputs(self, u_R: float, u_L: float) -> None:
        """Set the voltages without stepping (the currents respond at once when L_a = 0)."""
        self._u[0] = u_R
        self._u[1] = u_L
        self._check("fmi3SetFloat64(u_R, u_L)", self._setF64(self._c, self._vr_in, 2, self._u, 2))

    def outputs(self) -> np.ndarray:
        """The 9 outputs now, in OUTPUT_NAMES order."""
        n = len(OUTPUT_NAMES)
        self._check("fmi3GetFloat64", self._getF64(self._c, self._vr_out, n, self._y, n))
        return self._y_np.copy()

    def output_dict(self) -> dict[str, float]:
        return dict(zip(OUTPUT_NAMES, self.outputs().tolist()))

    def get(self, name: str) -> float:
        """Any Float64 variable (parameter, input, output, time) by name."""
        vr = (c_uint32 * 1)(self._vr[name])
        self._check(f"fmi3GetFloat64({name})", self._getF64(self._c, vr, 1, self._one, 1))
        return self._one[0]

    def set_parameter(self, name: str, value: float) -> None:
        """Change a tunable parameter between steps (the FMU rejects fixed ones)."""
        if name not in self.parameter_names:
            raise KeyError(f"{self.name}: unknown plant parameter {name!r}")
        self._set_many(f"fmi3SetFloat64({name})", {name: value})

    @property
    def time(self) -> float:
        return self._t

    def sync_time(self) -> float:
        """Take the FMU's own time (after a compiled caller stepped it) as the wrapper's."""
        self._t = self.get("time")
        return self._t

    # -- compiled callers --------------------------------------------------------
    def c_api(self) -> FMI3CApi:
        """The instance pointer and the addresses of fmi3SetFloat64 / fmi3DoStep / fmi3GetFloat64."""
        def addr(f) -> int:
            return cast(f, c_void_p).value

        return FMI3CApi(int(self._c), addr(self._setF64), addr(self._doStep), addr(self._getF64),
                        self._vr_in_np, self._vr_out_np)

    # -- FMU state ---------------------------------------------------------------
    def get_state_bytes(self) -> bytes:
        """The serialized FMU state (inputs, parameters, state, time)."""
        dll = self._slave.dll
        self._check("fmi3GetFMUState", dll.fmi3GetFMUState(self._c, byref(self._state)))
        size = c_size_t()
        self._check("fmi3SerializedFMUStateSize", dll.fmi3SerializedFMUStateSize(self._c, self._state, byref(size)))
        buf = (c_uint8 * size.value)()
        self._check("fmi3SerializeFMUState", dll.fmi3SerializeFMUState(self._c, self._state, buf, size.value))
        return bytes(buf)

    def set_state_bytes(self, state: bytes) -> None:
        """Restore a state from get_state_bytes (of this or any WMRPlant FMI 3.0 instance)."""
        dll = self._slave.dll
        buf = (c_uint8 * len(state)).from_buffer_copy(bytes(state))
        self._check("fmi3DeserializeFMUState", dll.fmi3DeserializeFMUState(self._c, buf, len(state), byref(self._state)))
        self._check("fmi3SetFMUState", dll.fmi3SetFMUState(self._c, self._state))
        self.sync_time()

    # -- life cycle ----------------------------------------------------------------
    def terminate(self) -> None:
        self._check("fmi3Terminate", self._slave.dll.fmi3Terminate(self._c))

    def close(self) -> None:
        """Free the FMU state buffer and the instance (idempotent)."""
        if getattr(self, "_alive", None) and self._alive[0]:
            if self._state:
                self._slave.dll.fmi3FreeFMUState(self._c, byref(self._state))
            self._finalizer()

    @property
    def closed(self) -> bool:
        return not (getattr(self, "_alive", None) and self._alive[0])

    def __enter__(self) -> "PlantFMU3":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"t={self._t:g}"
        return f"PlantFMU3({self.name!r}, {self.path.name}, {state})"
