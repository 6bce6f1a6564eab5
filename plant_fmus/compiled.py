"""WMRPlant FMUs (FMI 2.0 or 3.0) stepped from compiled (numba nopython, nogil) code, and the FMU
logger as a cfunc.

Calls by address
----------------
``fmi2SetReal``, ``fmi2DoStep`` and ``fmi2GetReal`` (FMI 2.0), or ``fmi3SetFloat64``,
``fmi3DoStep`` and ``fmi3GetFloat64`` (FMI 3.0), are called through numba intrinsics that turn a
run-time ``int64`` into a function pointer of the C signature (LLVM ``inttoptr``). The addresses
and the instance pointers are arguments, never constants of the compiled code, so numba's on-disk
cache (``cache=True``) stays valid in another process where the library is loaded elsewhere.

    fn = function_addresses(plants)           # int64[4]: SetReal, DoStep, GetReal, FMI version (2)
                                              #        or SetFloat64, DoStep, GetFloat64, 3
    comps = comp_addresses(plants)            # int64[R]: the fmi2Component / fmi3Instance of each robot
    vr_in, vr_out = value_references(plants)  # uint32[2] (u_R, u_L), uint32[9] (OUTPUT_NAMES)
    t = plant_times(plants)                   # float64[R]: each robot's communication point
    code = step_plants(fn, comps, u, y, t, dt, vr_in, vr_out, status)
    store_times(plants, t)                    # the PlantFMU / PlantFMU3 objects take the times back

`step_plants` does for each robot r exactly what ``PlantFMU.step`` (``PlantFMU3.step``) does:
set ``u[r, 0:2]``, doStep at its own ``t[r]`` with ``dt`` (noSetFMUStatePriorToCurrentPoint =
true), ``t[r] += dt``, get the 9 outputs into ``y[r]``. ``status[r]`` is the worst status robot
r's calls returned (0 OK, 1 Warning), -1 for robots not reached. At the first call that returns
more than Warning it stops and returns ``4 * r + call`` (`CALL_SET_REAL`, `CALL_DO_STEP`,
`CALL_GET_REAL`; `failure` splits it and names the function of the FMI version) with
``status[r]`` that status; ``t[r]`` is advanced only after a successful doStep, as in
``PlantFMU.step``. -1: every robot stepped. Nothing is raised.

The FMI version is ``fn[F_VERSION]``, read once per call of `step_plants`; the only code that
differs is the call layer (`_set_inputs`, `_do_step`, `_get_outputs`): the FMI 3.0 functions
take ``nValues`` (= nvr, every variable a scalar) after the values, and fmi3DoStep's four out
arguments (eventHandlingNeeded, terminateSimulation, earlyReturn, lastSuccessfulTime) point at
stack slots of the caller and are not read, as ``PlantFMU3.step`` does not read them (the FMU
has no event mode, never returns early and never asks to terminate). Both versions' status codes
are the same integers (OK 0, Warning 1, Discard 2, Error 3, Fatal 4).

The logger
----------
`LogRing`: an ``int64`` header and a ``uint8`` ring. `fmu_logger` (a ``@cfunc``; no GIL, no
allocation, so the FMU may log from inside a nogil loop) is handed to the FMU in
``fmi2CallbackFunctions.logger`` with ``componentEnvironment`` = the header's address. It appends
one record per message: ``u16 message length, u8 status, u8 category length, category,
message`` (the text as fmi2.c passes it: finished, '%' doubled, no varargs; at most
`MAX_MESSAGE` bytes kept). When the ring is full the oldest records are dropped (and counted),
as ``_LogSink``'s deque drops its oldest. ``LogRing.drain()`` (Python, between chunks) returns
``(status, category, text)`` with ``'%%'`` -> ``'%'``: the tuples ``_LogSink`` makes of the same
calls. ``PlantFMU(..., compiled_log=True)`` instantiates with this logger (plant_fmus/fmu.py).

`fmu3_logger` is the same record writer behind the FMI 3.0 signature
(``fmi3LogMessageCallback(instanceEnvironment, status, category, message)``: no instance name,
the text plain, nothing doubled); ``LogRing(..., fmi=3)`` drains it without undoing '%%', as
``_LogSink3`` takes the text. ``PlantFMU3(..., compiled_log=True)`` instantiates with it.
"""
from __future__ import annotations

from ctypes import c_void_p, cast
from typing import Sequence

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["step_plants", "failure", "CALL_SET_REAL", "CALL_DO_STEP", "CALL_GET_REAL", "CALL_NAMES",
           "CALL_NAMES3", "F_VERSION", "fmi2_set_real", "fmi2_do_step", "fmi2_get_real", "fmi3_set_float64",
           "fmi3_do_step", "fmi3_get_float64", "function_addresses", "comp_addresses", "value_references",
           "plant_times", "store_times", "LogRing", "fmu_logger", "fmu3_logger", "LOGGER_SIGNATURE",
           "LOGGER3_SIGNATURE", "H_HEAD", "H_TAIL", "H_COUNT", "H_DROPPED", "H_BUF", "H_CAP", "MAX_MESSAGE"]

FMI2_WARNING = 1  # (fmi3Warning is 1 too)
CALL_SET_REAL, CALL_DO_STEP, CALL_GET_REAL = 0, 1, 2
CALL_NAMES = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal")
CALL_NAMES3 = ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64")
F_VERSION = 3  # fn[F_VERSION]: the FMI version of the addresses fn[0:3]

_I8P = ir.IntType(8).as_pointer()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_DBL = ir.DoubleType()


def _data_at(context, builder, arrty, arr, offset):
    """Pointer to element `offset` (an i64) of a numba array value."""
    a = context.make_array(arrty)(context, builder, arr)
    return builder.gep(a.data, [offset])


def _arrays_ok(vr, value) -> bool:
    """Typing: C-contiguous uint32 value references and float64 values (else no signature)."""
    return (isinstance(vr, types.Array) and isinstance(value, types.Array) and vr.dtype == types.uint32
            and value.dtype == types.float64 and vr.layout == "C" and value.layout == "C")


# -- fmi2 calls by run-time address (signatures of fmi2FunctionTypes.h, LP64) -----------------
@intrinsic
def fmi2_set_real(typingctx, fn, comp, vr, nvr, value, offset):
    """fmi2SetReal(comp, &vr[0], nvr, &value.flat[offset]) at address fn -> int32 status."""
    if not _arrays_ok(vr, value):
        return None
    sig = types.int32(types.int64, types.int64, vr, types.int64, value, types.int64)

    def codegen(context, builder, signature, args):
        fn_, comp_, vr_, nvr_, val_, off_ = args
        fnty = ir.FunctionType(_I32, [_I8P, _I32.as_pointer(), _I64, _DBL.as_pointer()])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        vrp = builder.bitcast(_data_at(context, builder, signature.args[2], vr_, ir.Constant(_I64, 0)),
                              _I32.as_pointer())
        valp = _data_at(context, builder, signature.args[4], val_, off_)
        return builder.call(f, [builder.inttoptr(comp_, _I8P), vrp, nvr_, valp])

    return sig, codegen


@intrinsic
def fmi2_get_real(typingctx, fn, comp, vr, nvr, value, offset):
    """fmi2GetReal(comp, &vr[0], nvr, &value.flat[offset]) at address fn -> int32 status."""
    if not _arrays_ok(vr, value):
        return None
    sig = types.int32(types.int64, types.int64, vr, types.int64, value, types.int64)

    def codegen(context, builder, signature, args):
        fn_, comp_, vr_, nvr_, val_, off_ = args
        fnty = ir.FunctionType(_I32, [_I8P, _I32.as_pointer(), _I64, _DBL.as_pointer()])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        vrp = builder.bitcast(_data_at(context, builder, signature.args[2], vr_, ir.Constant(_I64, 0)),
                              _I32.as_pointer())
        valp = _data_at(context, builder, signature.args[4], val_, off_)
        return builder.call(f, [builder.inttoptr(comp_, _I8P), vrp, nvr_, valp])

    return sig, codegen


@intrinsic
def fmi2_do_step(typingctx, fn, comp, t, dt, no_set_prior):
    """fmi2DoStep(comp, t, dt, no_set_prior) at address fn -> int32 status."""
    sig = types.int32(types.int64, types.int64, types.float64, types.float64, types.int32)

    def codegen(context, builder, signature, args):
        fn_, comp_, t_, dt_, flag_ = args
        fnty = ir.FunctionType(_I32, [_I8P, _DBL, _DBL, _I32])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(comp_, _I8P), t_, dt_, flag_])

    return sig, codegen


# -- fmi3 calls by run-time address (signatures of fmi3FunctionTypes.h, LP64) -----------------
def _fmi3_values_call(context, builder, signature, args):
    """fmi3SetFloat64 / fmi3GetFloat64(instance, &vr[0], nvr, &value.flat[offset], nValues = nvr)."""
    fn_, comp_, vr_, nvr_, val_, off_ = args
    fnty = ir.FunctionType(_I32, [_I8P, _I32.as_pointer(), _I64, _DBL.as_pointer(), _I64])
    f = builder.inttoptr(fn_, fnty.as_pointer())
    vrp = builder.bitcast(_data_at(context, builder, signature.args[2], vr_, ir.Constant(_I64, 0)),
                          _I32.as_pointer())
    valp = _data_at(context, builder, signature.args[4], val_, off_)
    return builder.call(f, [builder.inttoptr(comp_, _I8P), vrp, nvr_, valp, nvr_])


@intrinsic
def fmi3_set_float64(typingctx, fn, comp, vr, nvr, value, offset):
    """fmi3SetFloat64(instance, &vr[0], nvr, &value.flat[offset], nvr) at address fn -> int32 status."""
    if not _arrays_ok(vr, value):
        return None
    return types.int32(types.int64, types.int64, vr, types.int64, value, types.int64), _fmi3_values_call


@intrinsic
def fmi3_get_float64(typingctx, fn, comp, vr, nvr, value, offset):
    """fmi3GetFloat64(instance, &vr[0], nvr, &value.flat[offset], nvr) at address fn -> int32 status."""
    if not _arrays_ok(vr, value):
        return None
    return types.int32(types.int64, types.int64, vr, types.int64, value, types.int64), _fmi3_values_call


@intrinsic
def fmi3_do_step(typingctx, fn, comp, t, dt, no_set_prior):
    """fmi3DoStep(instance, t, dt, no_set_prior != 0, &eventHandlingNeeded, &terminateSimulation,
    &earlyReturn, &lastSuccessfulTime) at address fn -> int32 status. The out arguments are stack
    slots of the calling function (allocated once, in its entry block), not read.

    The C ``bool`` argument is passed as a 32-bit 0 or 1: what a caller that zero-extends a bool
    to its register passes (the x86-64 and AArch64 rule clang relies on; gcc reads the low byte)."""
    sig = types.int32(types.int64, types.int64, types.float64, types.float64, types.int32)

    def codegen(context, builder, signature, args):
        fn_, comp_, t_, dt_, flag_ = args
        i8 = ir.IntType(8)
        fnty = ir.FunctionType(_I32, [_I8P, _DBL, _DBL, _I32, _I8P, _I8P, _I8P, _DBL.as_pointer()])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        flags = cgutils.alloca_once(builder, i8, size=3)
        last = cgutils.alloca_once(builder, _DBL)
        b = builder.zext(builder.icmp_unsigned("!=", flag_, ir.Constant(_I32, 0)), _I32)
        return builder.call(f, [builder.inttoptr(comp_, _I8P), t_, dt_, b, flags,
                                builder.gep(flags, [ir.Constant(_I32, 1)]), builder.gep(flags, [ir.Constant(_I32, 2)]),
                                last])

    return sig, codegen


# -- the call layer: the one place where the FMI versions differ ----------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def _set_inputs(v3, fn, c, vr, n, u, off):
    if v3:
        return fmi3_set_float64(fn, c, vr, n, u, off)
    return fmi2_set_real(fn, c, vr, n, u, off)


@njit(cache=True, nogil=True, _nrt=False)
def _do_step(v3, fn, c, t, dt):
    if v3:
        return fmi3_do_step(fn, c, t, dt, np.int32(1))
    return fmi2_do_step(fn, c, t, dt, np.int32(1))


@njit(cache=True, nogil=True, _nrt=False)
def _get_outputs(v3, fn, c, vr, n, y, off):
    if v3:
        return fmi3_get_float64(fn, c, vr, n, y, off)
    return fmi2_get_real(fn, c, vr, n, y, off)


@njit(cache=True, nogil=True, _nrt=False)
def step_plants(fn, comps, u, y, t, dt, vr_in, vr_out, status):
    """Step every robot as PlantFMU.step / PlantFMU3.step does; -1, or 4 * r + call of the first
    failing call.

    fn int64[4] (SetReal or SetFloat64, DoStep, GetReal or GetFloat64, FMI version 2 or 3),
    comps int64[R], u float64[R, 2] (u_R, u_L; C-contiguous), y float64[R, 9] (out),
    t float64[R] (in/out), vr_in uint32[2], vr_out uint32[9], status int32[R] (out)."""
    n_in = vr_in.shape[0]
    n_out = vr_out.shape[0]
    R = comps.shape[0]
    v3 = fn.shape[0] > F_VERSION and fn[F_VERSION] == 3
    for r in range(R):
        status[r] = -1
    for r in range(R):
        c = comps[r]
        st = _set_inputs(v3, fn[0], c, vr_in, n_in, u, r * u.shape[1])
        worst = st
        if st > FMI2_WARNING:
            status[r] = st
            return 4 * r + CALL_SET_REAL
        st = _do_step(v3, fn[1], c, t[r], dt)
        if st > worst:
            worst = st
        if st > FMI2_WARNING:
            status[r] = st
            return 4 * r + CALL_DO_STEP
        t[r] += dt
        st = _get_outputs(v3, fn[2], c, vr_out, n_out, y, r * y.shape[1])
        if st > worst:
            worst = st
        if st > FMI2_WARNING:
            status[r] = st
            return 4 * r + CALL_GET_REAL
        status[r] = worst
    return -1


def failure(code: int, fmi: int = 2) -> tuple[int, str] | None:
    """(robot, function name of FMI version `fmi`) of a `step_plants` result, None for -1."""
    if code < 0:
        return None
    return code // 4, (CALL_NAMES3 if fmi == 3 else CALL_NAMES)[code % 4]


# -- the Python edges: addresses, value references, times -----------------------------------
def function_addresses(plants: Sequence) -> np.ndarray:
    """int64[4]: the three functions `plants` share (one loaded library: fmi2SetReal, fmi2DoStep,
    fmi2GetReal of `PlantFMU`s, or fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64 of `PlantFMU3`s)
    and their FMI version (``fn[F_VERSION]``: 2 or 3)."""
    addrs = {(*p.function_addresses, int(getattr(p, "fmi_version", 2))) for p in plants}
    if len(addrs) != 1:
        raise ValueError("the plants do not share one loaded FMU library; step them in groups")
    return np.array(addrs.pop(), np.int64)


def comp_addresses(plants: Sequence) -> np.ndarray:
    return np.array([p.comp_address for p in plants], np.int64)


def value_references(plants: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """uint32[2] of (u_R, u_L) and uint32[9] of OUTPUT_NAMES (equal for every WMRPlant)."""
    p = plants[0]
    return (np.ctypeslib.as_array(p._vr_in).astype(np.uint32), np.ctypeslib.as_array(p._vr_out).astype(np.uint32))


def plant_times(plants: Sequence) -> np.ndarray:
    return np.array([p.time for p in plants], np.float64)


def store_times(plants: Sequence, t: np.ndarray) -> None:
    """Give each PlantFMU the communication point compiled stepping advanced it to."""
    for p, tr in zip(plants, t):
        p._t = float(tr)


# -- the logger --------------------------------------------------------------------------------
H_HEAD, H_TAIL, H_COUNT, H_DROPPED, H_BUF, H_CAP = range(6)
H_SIZE = 8
MAX_MESSAGE = 1024  # fmi2.c: at most 2 * MSG_LEN - 1 bytes of escaped text
_MAX_CATEGORY = 255
_REC = 4  # record header bytes

LOGGER_SIGNATURE = types.void(types.voidptr, types.voidptr, types.int32, types.voidptr, types.voidptr)
LOGGER3_SIGNATURE = types.void(types.voidptr, types.int32, types.voidptr, types.voidptr)


@intrinsic
def _ptr_int(typingctx, p):
    """A pointer's address as int64."""
    def codegen(context, builder, signature, args):
        return builder.ptrtoint(args[0], _I64)

    return types.int64(p), codegen


@intrinsic
def _voidptr(typingctx, a):
    """An int64 address as void*."""
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], _I8P)

    return types.voidptr(types.int64), codegen


@intrinsic
def _peek(typingctx, a):
    """The byte at int64 address a."""
    def codegen(context, builder, signature, args):
        return builder.load(builder.inttoptr(args[0], _I8P))

    return types.uint8(types.int64), codegen


@njit(cache=True, nogil=True)
def _cstrlen(addr, limit):
    n = 0
    if addr == 0:
        return 0
    while n < limit and _peek(addr + n) != 0:
        n += 1
    return n


@njit(cache=True, nogil=True)
def _ring_put(ring, cap, pos, b):
    ring[pos % cap] = b


@njit(cache=True, nogil=True)
def log_record(header, ring, status, cat_addr, msg_addr):
    """Append one message record (see the module docstring); drops the oldest records for room."""
    cap = ring.shape[0]
    nc = _cstrlen(cat_addr, _MAX_CATEGORY)
    nm = _cstrlen(msg_addr, MAX_MESSAGE)
    if _REC + nc + nm > cap:  # a ring smaller than one message: keep what fits
        nm = max(0, cap - _REC - nc)
        if _REC + nc > cap:
            nc = 0
            nm = max(0, cap - _REC)
    size = _REC + nc + nm
    head = header[H_HEAD]
    tail = header[H_TAIL]
    while head + size - tail > cap:  # drop the oldest
        ln = np.int64(ring[tail % cap]) | (np.int64(ring[(tail + 1) % cap]) << 8)
        lc = np.int64(ring[(tail + 3) % cap])
        tail += _REC + lc + ln
        header[H_DROPPED] += 1
    st = min(max(status, 0), 255)
    _ring_put(ring, cap, head, np.uint8(nm & 0xFF))
    _ring_put(ring, cap, head + 1, np.uint8(nm >> 8))
    _ring_put(ring, cap, head + 2, np.uint8(st))
    _ring_put(ring, cap, head + 3, np.uint8(nc))
    p = head + _REC
    for i in range(nc):
        _ring_put(ring, cap, p + i, _peek(cat_addr + i))
    p += nc
    for i in range(nm):
        _ring_put(ring, cap, p + i, _peek(msg_addr + i))
    header[H_TAIL] = tail
    header[H_HEAD] = head + size
    header[H_COUNT] += 1


@cfunc(LOGGER_SIGNATURE, cache=True, nopython=True)
def fmu_logger(env, instance_name, status, category, message):
    """fmi2CallbackLogger: one record into the LogRing whose header `env` points at."""
    if _ptr_int(env) == 0:
        return
    header = carray(env, (H_SIZE,), np.int64)
    ring = carray(_voidptr(header[H_BUF]), (header[H_CAP],), np.uint8)
    log_record(header, ring, status, _ptr_int(category), _ptr_int(message))


@cfunc(LOGGER3_SIGNATURE, cache=True, nopython=True)
def fmu3_logger(env, status, category, message):
    """fmi3LogMessageCallback: one record into the LogRing whose header `env` points at."""
    if _ptr_int(env) == 0:
        return
    header = carray(env, (H_SIZE,), np.int64)
    ring = carray(_voidptr(header[H_BUF]), (header[H_CAP],), np.uint8)
    log_record(header, ring, status, _ptr_int(category), _ptr_int(message))


class LogRing:
    """The message buffer of one FMU instance (header int64[8], ring uint8[capacity]); `fmi`: the
    version of the FMU that logs into it (2: its texts have '%' doubled, 3: plain)."""

    def __init__(self, capacity: int = 1 << 16, fmi: int = 2):
        self.unescape = fmi != 3
        self.ring = np.zeros(max(64, int(capacity)), np.uint8)
        self.header = np.zeros(H_SIZE, np.int64)
        self.header[H_BUF] = self.ring.ctypes.data
        self.header[H_CAP] = self.ring.shape[0]

    @property
    def env_address(self) -> int:
        """The componentEnvironment to give the FMU (the header's address)."""
        return int(self.header.ctypes.data)

    @staticmethod
    def logger_address(fmi: int = 2) -> int:
        """The address of the logger cfunc for an FMU of version `fmi` (`fmu_logger`, `fmu3_logger`)."""
        return int((fmu3_logger if fmi == 3 else fmu_logger).address)

    @property
    def dropped(self) -> int:
        return int(self.header[H_DROPPED])

    @property
    def count(self) -> int:
        """Messages logged since creation (drained, pending and dropped)."""
        return int(self.header[H_COUNT])

    def drain(self) -> list[tuple[int, str, str]]:
        """The pending messages as ``(status, category, text)``, oldest first; the ring is emptied."""
        h, ring, cap = self.header, self.ring, self.ring.shape[0]
        pos, head = int(h[H_TAIL]), int(h[H_HEAD])
        if pos == head:
            return []
        start = pos % cap
        raw = np.concatenate((ring[start:], ring[:start]))[: head - pos].tobytes()
        out, i = [], 0
        while i < len(raw):
            nm = raw[i] | (raw[i + 1] << 8)
            st, nc = raw[i + 2], raw[i + 3]
            cat = raw[i + 4:i + 4 + nc].decode("utf-8", "replace")
            msg = raw[i + 4 + nc:i + 4 + nc + nm].decode("utf-8", "replace")
            if self.unescape:
                msg = msg.replace("%%", "%")
            out.append((int(st), cat, msg))
            i += _REC + nc + nm
        h[H_TAIL] = head
        return out


def c_address(fn) -> int:
    """The address of a ctypes function of a loaded library."""
    return int(cast(fn, c_void_p).value)
