"""C functions called by run-time address from nopython code, for the Network FMUs' FMI 3 API.

The plant's three calls have their own typed intrinsics (`plant_fmus.compiled`); a Network FMU
needs nine more (fmi3DoStep with its out arguments, fmi3EnterEventMode, fmi3EnterStepMode,
fmi3UpdateDiscreteStates, fmi3GetClock, fmi3SetClock, fmi3GetBinary, fmi3SetBinary,
fmi3GetIntervalDecimal), whose arguments are pointers, ``size_t`` counts, doubles and booleans.
One rule covers them all (LP64: x86-64 System V, AArch64 AAPCS64):

* ``ccallN(fn, a1, ..., aN)`` calls the function at address ``fn`` with N arguments and returns
  its C ``int`` result (fmi3Status) as int32. An ``int64`` argument is passed as a 64-bit integer:
  a pointer (an address from `addr_of`) or a ``size_t``; a ``float64`` as a double; an ``int32``
  as a 32-bit integer (an ``fmi3Boolean`` argument: 0 or 1, zero-extended as clang's callers
  pass a bool; see ``plant_fmus.compiled.fmi3_do_step``). Pointers and 64-bit integers go in the
  same integer registers in both ABIs, so passing an address as i64 is the same call.
* ``addr_of(a)`` is the address of a C-contiguous array's first element (int64); the array must
  stay alive (the callers keep every buffer in the system's named tuples).
* ``peek_u8(p, i)`` reads the byte at address ``p + i`` (the FMU's Binary values, which
  fmi3GetBinary returns as pointers into the FMU's memory, valid until its next call).

Addresses are arguments, never constants, so numba's on-disk cache stays valid in another process.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["addr_of", "peek_u8", "ccall1", "ccall4", "ccall5", "ccall6", "ccall7", "ccall8"]

_I8 = ir.IntType(8)
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_DBL = ir.DoubleType()


def _arg_types(args):
    """numba types -> (normalized numba types, llvm types), or None for an argument not allowed."""
    nt, lt = [], []
    for a in args:
        if isinstance(a, types.Float):
            nt.append(types.float64)
            lt.append(_DBL)
        elif isinstance(a, types.Integer) and a.bitwidth == 32:
            nt.append(types.int32)
            lt.append(_I32)
        elif isinstance(a, (types.Integer, types.IntegerLiteral, types.Boolean)):
            nt.append(types.int64)
            lt.append(_I64)
        else:
            return None
    return nt, lt


def _ccall(fn, *args):
    if not isinstance(fn, (types.Integer, types.IntegerLiteral)):
        return None
    at = _arg_types(args)
    if at is None:
        return None
    nt, lt = at
    sig = types.int32(types.int64, *nt)

    def codegen(context, builder, signature, values):
        fnty = ir.FunctionType(_I32, lt)
        f = builder.inttoptr(values[0], fnty.as_pointer())
        return builder.call(f, list(values[1:]))

    return sig, codegen


@intrinsic
def ccall1(typingctx, fn, a):
    return _ccall(fn, a)


@intrinsic
def ccall4(typingctx, fn, a, b, c, d):
    return _ccall(fn, a, b, c, d)


@intrinsic
def ccall5(typingctx, fn, a, b, c, d, e):
    return _ccall(fn, a, b, c, d, e)


@intrinsic
def ccall6(typingctx, fn, a, b, c, d, e, f):
    return _ccall(fn, a, b, c, d, e, f)


@intrinsic
def ccall7(typingctx, fn, a, b, c, d, e, f, g):
    return _ccall(fn, a, b, c, d, e, f, g)


@intrinsic
def ccall8(typingctx, fn, a, b, c, d, e, f, g, h):
    return _ccall(fn, a, b, c, d, e, f, g, h)


@intrinsic
def addr_of(typingctx, arr):
    """The address of arr's first element (int64)."""
    if not isinstance(arr, types.Array) or arr.layout != "C":
        return None
    sig = types.int64(arr)

    def codegen(context, builder, signature, args):
        a = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.ptrtoint(a.data, _I64)

    return sig, codegen


@intrinsic
def peek_u8(typingctx, p, i):
    """The byte at address p + i (uint8)."""
    sig = types.uint8(types.int64, types.int64)

    def codegen(context, builder, signature, args):
        ptr = builder.inttoptr(builder.add(args[0], args[1]), _I8.as_pointer())
        return builder.load(ptr)

    return sig, codegen
