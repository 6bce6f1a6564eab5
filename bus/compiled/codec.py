"""The DBC compiled once into layout tables, and nopython encoders/decoders over them.

`compile_layouts(catalog)` turns the messages of a `bus.catalog.Catalog` (bus/wmr.dbc, or
bus/wmr_secoc.dbc for authenticated runs) into a `Layouts` named tuple of numpy arrays;
`decode`, `encode` and the typed helpers below read nothing else, so the DBC stays the one
source of frame layouts. A message whose layout is one of the shipped DBCs' runs the
straight-line block generated from these tables for it (`bus.compiled.codegen`, in
`bus.compiled.codec_gen`; ``msg[m, M_GEN]``); any other runs the table code below, which is the
generated blocks' reference. Every rule is that of the Catalog's generated Python codecs
(themselves byte-identical to cantools), which remain the reference:

* Message m is the m-th catalog message in ID order. Its signals are numbered in the order
  of the Catalog codec's `args`: the non-step signals in DBC signal order, then `step` last
  (the names per kind are the tuples `*_SIGNALS`; the index constants below name them, e.g.
  `SENS_X = 0 ... SENS_STEP = 9`). Weight segments (WSEG) have the three header fields
  `WSEG_HEADER` as their signals; their payload stays in the frame's bytes.
* Decoding checks, in this order: extended_id, remote_frame, error_frame, unknown_id,
  not_fd, wrong_length, then each signal in start-bit order (the order of the generated
  decoder): a float that is NaN/inf -> non_finite, its physical value outside the DBC range
  -> out_of_range; an integer raw outside `G_RAW_LO..G_RAW_HI` (`bus.catalog._raw_bounds`) ->
  out_of_range. The result is 0 or the reject code, index + 1 in `REJECT_REASONS`
  (`R_MALFORMED` only for caller buffers shorter than the message needs).
  `raw_out[s]` is the raw integer (a uint64 keeps its bits in the int64; a float signal
  gives its IEEE bits), `val_out[s]` the physical value exactly as Catalog.decode computes
  it: `raw * scale + offset` in float64 (linear), the raw integer (identity integers; the
  integer formula for integer scale and offset), the float itself (identity floats).
* Encoding checks every signal's range first (start-bit order, as the generated encoder:
  `F_PHYS_LO <= v <= F_PHYS_HI`, NaN fails; identity integers: `G_RAW_LO <= raw <= G_RAW_HI`,
  the DBC range clipped to the field), then converts: identity integers take `raw_in`
  (no float round trip: the `RAW_SIGNALS` step, hash, MAC, version, state ...; a DBC where one
  of them is scaled, or a value signal is not, is refused), scaled ones take `val_in` and
  round `(v - offset) / scale` half to even (numba's `round` and `np.rint` are LLVM `rint`:
  Python's `round` for every double), floats are converted to float32/float64. A raw value
  that does not fit its field is an error (Python's struct raises) except in messages the
  Catalog packs with shift/mask code, which mask it, as Python does.

Result codes: `decode` -> 0 or `R_*`; `encode` -> 0, 1 + s for the first bad signal s, or
-1 (no such message / a weight message); the typed helpers -> the data length, `ERR_NO_MESSAGE`
(-1) or -2 - s. Nothing raises, nothing allocates; `out` is undefined after an error.
Layouts the Catalog hands to cantools (big-endian signals, unaligned floats) are refused by
`compile_layouts` (NotImplementedError), as are float signals in shift/mask messages (the
Catalog's codec would pack their integer bits).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from ..catalog import KINDS, REJECT_REASONS, SENSOR_FIELDS, Catalog, _raw_bounds
from . import codec_gen as _gen
from . import frames as _frames
from .codec_gen import gen_decode, gen_encode

__all__ = ["Layouts", "compile_layouts", "make_signal_buffers", "decode", "encode", "msg_index",
           "encode_sync", "encode_command", "encode_sensor", "encode_heartbeat", "encode_hello",
           "encode_segment_header", "SIGNALS", "REJECT_REASONS", "ERR_NO_MESSAGE"]

# kinds (index in bus.catalog.KINDS) and reject codes (index + 1 in REJECT_REASONS): literals, so
# that numba's cache (keyed on this file) cannot hold stale values; checked against the tuples below
K_SYNC, K_COMMAND, K_SENSOR, K_WEIGHT, K_HEARTBEAT, K_HELLO = 0, 1, 2, 3, 4, 5
(R_UNKNOWN_ID, R_EXTENDED_ID, R_REMOTE_FRAME, R_ERROR_FRAME, R_NOT_FD, R_WRONG_LENGTH, R_OUT_OF_RANGE,
 R_NON_FINITE, R_MALFORMED) = 1, 2, 3, 4, 5, 6, 7, 8, 9
FL_FD, FL_BRS, FL_EXT, FL_RTR, FL_ERR = 1, 2, 8, 16, 32
if (KINDS != ("sync", "command", "sensor", "weight", "heartbeat", "hello")
        or REJECT_REASONS != ("unknown_id", "extended_id", "remote_frame", "error_frame", "not_fd", "wrong_length",
                              "out_of_range", "non_finite", "malformed")
        or (FL_FD, FL_BRS, FL_EXT, FL_RTR, FL_ERR) != (_frames.FL_FD, _frames.FL_BRS, _frames.FL_EXT,
                                                      _frames.FL_RTR, _frames.FL_ERR)):
    raise ImportError("bus.compiled.codec: its code literals no longer match bus.catalog / bus.compiled.frames")
ERR_NO_MESSAGE = -1

# signal names per kind, in codec-argument order, and their indices
SYNC_SIGNALS = ("step",)
SYNC_STEP = 0
COMMAND_SIGNALS = ("u_R", "u_L", "step")
CMD_UR, CMD_UL, CMD_STEP = 0, 1, 2
SECURED_COMMAND_SIGNALS = ("u_R", "u_L", "mac", "step")  # bus/wmr_secoc.dbc
CMD_MAC, CMD_STEP_SECURED = 2, 3
SENSOR_SIGNALS = SENSOR_FIELDS + ("step",)
SENS_X, SENS_Y, SENS_THETA, SENS_V, SENS_OMEGA, SENS_OMEGA_R, SENS_OMEGA_L, SENS_I_R, SENS_I_L, SENS_STEP = range(10)
HB_SIGNALS = ("state", "rejects", "step")
HB_STATE, HB_REJECTS, HB_STEP = 0, 1, 2
HELLO_SIGNALS = ("version", "n_robots", "dt", "hash")
HELLO_VERSION, HELLO_N_ROBOTS, HELLO_DT, HELLO_HASH = 0, 1, 2, 3
WSEG_HEADER = ("seq", "index", "count")
WSEG_SEQ, WSEG_INDEX, WSEG_COUNT = 0, 1, 2
# the signals the typed helpers take as raw integers (identity integers); every other one is a value
RAW_SIGNALS = frozenset({"step", "mac", "state", "rejects", "version", "n_robots", "hash", "seq", "index", "count"})
SIGNALS = {"sync": (SYNC_SIGNALS,), "command": (COMMAND_SIGNALS, SECURED_COMMAND_SIGNALS), "sensor": (SENSOR_SIGNALS,),
           "weight": (WSEG_HEADER,), "heartbeat": (HB_SIGNALS,), "hello": (HELLO_SIGNALS,)}
if SENSOR_SIGNALS[SENS_I_L] != "i_L" or len(SENSOR_SIGNALS) != SENS_STEP + 1:
    raise ImportError("bus.compiled.codec: SENS_* no longer index bus.catalog.SENSOR_FIELDS")

# conversion codes (Layouts.sig[..., G_CONV])
CV_INT = 0  # integer, identity: the value is the raw integer (raw_in)
CV_LINEAR = 1  # integer, phys = raw * scale + offset in float64
CV_LININT = 2  # integer, integer scale and offset: phys = raw * scale + offset in int64
CV_F32, CV_F64 = 3, 4  # IEEE float, identity
CV_F32_LINEAR, CV_F64_LINEAR = 5, 6  # IEEE float, phys = raw * scale + offset

# columns of Layouts.msg[m, :]
M_FID, M_KIND, M_ROBOT, M_LENGTH, M_NSIG, M_STEP, M_WRAP, M_GEN = range(8)
N_MSG = 8
# columns of Layouts.sig[m, s, :] (int64) and Layouts.sigf[m, s, :] (float64)
G_START, G_BITS, G_SIGNED, G_FLOAT, G_CONV, G_RAW_LO, G_RAW_HI, G_ISCALE, G_IOFFSET, G_ORDER = range(10)
N_SIG = 10
F_SCALE, F_OFFSET, F_PHYS_LO, F_PHYS_HI = range(4)
N_SIGF = 4
# Layouts.scal: the WSEG header layout and the flags byte of the catalog's frames
(W_SEQ_SHIFT, W_SEQ_MASK, W_INDEX_SHIFT, W_INDEX_MASK, W_COUNT_SHIFT, W_COUNT_MASK, W_HEADER_BYTES,
 W_PAYLOAD_BYTES, W_LENGTH, W_MAX_COUNT, TX_FLAGS) = range(11)
N_SCAL = 11

_I64_MIN = -9223372036854775808


class Layouts(NamedTuple):
    """The catalog as arrays (M messages, S = most signals of one message, R robots).

    A few wide arrays with named columns rather than one array per field: every compiled function
    takes the whole tuple, and its size is what numba's compile time grows with.

    * ``msg[m]``: ``M_FID`` the 11-bit ID, ``M_KIND`` the index in KINDS, ``M_ROBOT`` (-1 none),
      ``M_LENGTH`` DBC bytes, ``M_NSIG``, ``M_STEP`` the index of `step` (-1 none), ``M_WRAP`` 1 where
      the Catalog packs with shift/mask code (a field overflow is masked, not an error), ``M_GEN``
      the block of `bus.compiled.codec_gen` generated for its layout (-1: none, the table code).
    * ``sig[m, s]``: ``G_START`` bit, ``G_BITS`` length, ``G_SIGNED``, ``G_FLOAT``, ``G_CONV`` (CV_*),
      ``G_RAW_LO``/``G_RAW_HI`` the raw range the decoder accepts (`bus.catalog._raw_bounds`; uint64
      as its bits; the encoder's range of identity integers), ``G_ISCALE``/``G_IOFFSET`` the integer
      scale and offset of CV_LININT; ``sig[m, t, G_ORDER]`` is the t-th signal in start-bit order.
    * ``sigf[m, s]``: ``F_SCALE``, ``F_OFFSET``, ``F_PHYS_LO``/``F_PHYS_HI`` the encoder's range check
      of scaled and float signals (-inf/inf: none).
    * ``scal``: ``W_*`` the WSEG header (shift, mask of seq/index/count, header and payload bytes,
      frame length, max count), ``TX_FLAGS`` the flags of the catalog's frames (FL_FD, FL_BRS).
    """

    id_msg: np.ndarray  # int16[2048]: 11-bit ID -> message index, -1 unknown
    kind_msg: np.ndarray  # int16[len(KINDS), R + 1]: (kind, robot + 1) -> message, column 0 = no robot, -1 none
    msg: np.ndarray  # int64[M, N_MSG]
    sig: np.ndarray  # int64[M, S, N_SIG]
    sigf: np.ndarray  # float64[M, S, N_SIGF]
    scal: np.ndarray  # int64[N_SCAL]


_CACHE: dict[tuple[str, bool], Layouts] = {}


def compile_layouts(catalog: Catalog) -> Layouts:
    """The layout tables of `catalog` (built once per DBC path and BRS flag; read-only arrays)."""
    key = (str(catalog.path.resolve()), bool(catalog.brs))
    lay = _CACHE.get(key)
    if lay is None:
        lay = _CACHE[key] = _build(catalog)
    return lay


def make_signal_buffers(L: Layouts) -> tuple[np.ndarray, np.ndarray]:
    """(raw int64[S], val float64[S]) for `decode` and `encode`."""
    S = L.sig.shape[1]
    return np.zeros(S, np.int64), np.zeros(S, np.float64)


def _exact_float(x, what: str) -> float:
    f = float(x)
    if f != x:
        raise ValueError(f"{what}: {x!r} is not exactly a float64")
    return f


def _to_i64(x: int) -> int:
    return x - 2**64 if x >= 2**63 else x


def _signal_row(msgname: str, sig, wrap: bool) -> tuple[dict, dict]:
    """(int columns, float columns) of one signal."""
    conv = sig.conversion
    base = getattr(conv, "_conversion", conv)  # NamedSignalConversion (VAL_ choices) wraps the numeric one
    cls = type(base).__name__
    what = f"{msgname}.{sig.name}"
    if sig.byte_order != "little_endian":
        raise NotImplementedError(f"{what}: big-endian signals (the Catalog uses cantools for them)")
    lo = -math.inf if sig.minimum is None else sig.minimum
    hi = math.inf if sig.maximum is None else sig.maximum
    g = {G_START: sig.start, G_BITS: sig.length, G_SIGNED: int(sig.is_signed), G_FLOAT: int(sig.is_float),
         G_ISCALE: 1, G_IOFFSET: 0, G_RAW_LO: 0, G_RAW_HI: 0}
    f = {F_SCALE: 1.0, F_OFFSET: 0.0, F_PHYS_LO: float(lo), F_PHYS_HI: float(hi)}
    if not sig.is_float and cls == "IdentityConversion":  # the encoder checks G_RAW_LO..G_RAW_HI
        for b in (sig.minimum, sig.maximum):  # Python checks min <= v <= max on the integer itself
            if b is not None and not float(b).is_integer():
                raise NotImplementedError(f"{what}: identity integer with a fractional range bound {b!r}")
    else:  # the encoder compares the float64 value with them: they must be exact
        f[F_PHYS_LO], f[F_PHYS_HI] = _exact_float(lo, what), _exact_float(hi, what)
    if sig.is_float:
        if wrap or sig.start % 8 or sig.length not in (32, 64):
            raise NotImplementedError(f"{what}: float signal outside a byte-aligned message")
        ident = type(conv).__name__ == "IdentityConversion"
        g[G_CONV] = (CV_F32 if sig.length == 32 else CV_F64) + (0 if ident else 2)
        f[F_SCALE], f[F_OFFSET] = _exact_float(conv.scale, what), _exact_float(conv.offset, what)
        return g, f
    rlo, rhi = _raw_bounds(sig)
    g[G_RAW_LO], g[G_RAW_HI] = _to_i64(rlo), _to_i64(rhi)
    if cls == "IdentityConversion":
        g[G_CONV] = CV_INT
        return g, f
    if cls == "LinearIntegerConversion":
        g[G_CONV] = CV_LININT
        g[G_ISCALE], g[G_IOFFSET] = int(base.scale), int(base.offset)
        for r in (rlo, rhi):
            if abs(r * base.scale + base.offset) >= 2**63:
                raise NotImplementedError(f"{what}: physical values beyond int64")
    elif cls == "LinearConversion":
        g[G_CONV] = CV_LINEAR
    else:
        raise NotImplementedError(f"{what}: conversion {cls}")
    f[F_SCALE], f[F_OFFSET] = _exact_float(base.scale, what), _exact_float(base.offset, what)
    return g, f


def layout_key(L: Layouts, m: int) -> tuple:
    """What the generated block of message m (`bus.compiled.codegen`) depends on: its packing and
    its signals' rows, floats by their hex digits (not its length, which the callers check and
    pass: a secured message shares the block of the plain one whose signals it has)."""
    msg = L.msg[m]
    n = int(msg[M_NSIG])
    sig = tuple(tuple(int(v) for v in L.sig[m, s]) for s in range(n))
    sigf = tuple(tuple(float(v).hex() for v in L.sigf[m, s]) for s in range(n))
    return (n, int(msg[M_WRAP]), sig, sigf)


def _build(catalog: Catalog) -> Layouts:
    lays = sorted(catalog._by_id.values(), key=lambda x: x.frame_id)
    M = len(lays)
    S = max([3] + [len(x.codec.args) for x in lays if x.codec is not None])
    R = 1 + max([-1] + [x.robot for x in lays if x.robot is not None])
    id_msg = np.full(2048, -1, np.int16)
    kind_msg = np.full((len(KINDS), R + 1), -1, np.int16)
    msg = np.zeros((M, N_MSG), np.int64)
    sig = np.zeros((M, S, N_SIG), np.int64)
    sigf = np.zeros((M, S, N_SIGF), np.float64)
    scal = np.zeros(N_SCAL, np.int64)
    wl = catalog.weight_layout
    if wl is not None:
        if wl.header_bytes > 8:
            raise NotImplementedError("weight segment header longer than 8 bytes")
        scal[:TX_FLAGS] = (*wl.seq, *wl.index, *wl.count, wl.header_bytes, wl.payload_bytes, wl.length, wl.max_count)
    scal[TX_FLAGS] = FL_FD | (FL_BRS if catalog.brs else 0)
    for m, lay in enumerate(lays):
        if not 0 <= lay.frame_id < 2048:
            raise ValueError(f"{lay.name}: frame ID {lay.frame_id:#x} is not an 11-bit ID")
        k = KINDS.index(lay.kind)
        id_msg[lay.frame_id] = m
        kind_msg[k, 0 if lay.robot is None else lay.robot + 1] = m
        if lay.codec is None:
            names, wrap = WSEG_HEADER, False
        else:
            names, fast = tuple(lay.codec.args), lay.codec.fast
            if fast not in ("struct", "bits"):
                raise NotImplementedError(f"{lay.name}: the Catalog codes this message with {fast}")
            wrap = fast == "bits"
        if names not in SIGNALS[lay.kind]:
            raise ValueError(f"{lay.name}: signals {names} are not one of {SIGNALS[lay.kind]}")
        sigs = {s.name: s for s in lay.message.signals}
        msg[m] = (lay.frame_id, k, -1 if lay.robot is None else lay.robot, lay.length, len(names),
                  names.index("step") if "step" in names else -1, int(wrap), -1)
        for s, name in enumerate(names):
            g, f = _signal_row(lay.name, sigs[name], wrap)
            if (g[G_CONV] == CV_INT) != (name in RAW_SIGNALS):
                raise ValueError(f"{lay.name}.{name}: the typed encoders take it as "
                                 + ("a raw integer" if name in RAW_SIGNALS else "a scaled or float value"))
            for col, val in g.items():
                sig[m, s, col] = val
            for col, val in f.items():
                sigf[m, s, col] = val
        sig[m, :len(names), G_ORDER] = sorted(range(len(names)), key=lambda i: sigs[names[i]].start)
    out = Layouts(id_msg, kind_msg, msg, sig, sigf, scal)
    blocks = {k: g for g, k in enumerate(_gen.KEYS)}
    for m in range(M):
        if msg[m, M_KIND] != K_WEIGHT:
            msg[m, M_GEN] = blocks.get(layout_key(out, m), -1)
    for a in out:
        a.setflags(write=False)
    return out


# ---------------------------------------------------------------------- bit casts


@intrinsic
def _f64_bits(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@intrinsic
def _bits_f64(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@intrinsic
def _f32_bits(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.zext(builder.bitcast(args[0], ir.IntType(32)), ir.IntType(64))
    return types.int64(types.float32), codegen


@intrinsic
def _bits_f32(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.bitcast(builder.trunc(args[0], ir.IntType(32)), ir.FloatType())
    return types.float32(types.int64), codegen


# ---------------------------------------------------------------------- internals
# Only scalars cross the per-signal helpers. A compiled call that passes an array, or reads one
# out of the Layouts tuple, costs an atomic incref/decref pair per array, which numba's refcount
# pruning does not remove inside these loops (measured 25-60 ns per signal: more than the
# signal's whole work); so each public function reads the arrays out of L once, and the bit
# loops over `data`/`out` are written where the arrays are.
# No function here allocates, so none needs numba's reference counting: with `_nrt=False` a call
# that is not inlined does not incref and decref each array it is passed or reads out of L (the
# decoder's many early returns defeat numba's refcount pruning: a sensor frame's decode took 80 ns
# with them, 20 ns without, benchmarks/bench_codec.py).
_JIT = dict(cache=True, nogil=True, _nrt=False)
_INLINE = dict(_JIT, inline="always")


@njit(**_INLINE)
def _ule(a, b):
    """a <= b for the uint64 values held in the int64 bits a, b."""
    return (a ^ _I64_MIN) <= (b ^ _I64_MIN)


@njit(**_INLINE)
def _as_float(raw, signed):
    """The integer held in the raw bits as a float64 (uint64 bit patterns >= 2**63 included)."""
    if signed or raw >= 0:
        return np.float64(raw)
    return np.float64(np.uint64(raw))


@njit(**_INLINE)
def _dec_sig(c, nb, signed, raw, rlo, rhi, scale, offset, iscale, ioffset, plo, phi):
    """One signal's decoding from its zero-extended raw bits: (0 or R_*, raw, physical value)."""
    if c >= CV_F32:
        if nb == 32:
            x = np.float64(_bits_f32(raw))
        else:
            x = _bits_f64(raw)
        if not np.isfinite(x):
            return R_NON_FINITE, raw, x
        if c >= CV_F32_LINEAR:
            x = x * scale + offset
        if not (plo <= x <= phi):
            return R_OUT_OF_RANGE, raw, x
        return 0, raw, x
    if signed and nb < 64 and (raw >> (nb - 1)) & 1:
        raw |= -1 << nb
    if signed:
        ok = rlo <= raw <= rhi
    else:
        ok = _ule(rlo, raw) and _ule(raw, rhi)
    if not ok:
        return R_OUT_OF_RANGE, raw, 0.0
    if c == CV_INT:
        return 0, raw, _as_float(raw, signed)
    if c == CV_LINEAR:
        return 0, raw, _as_float(raw, signed) * scale + offset
    return 0, raw, np.float64(raw * iscale + ioffset)


@njit(**_INLINE)
def _enc_ok(c, signed, rlo, rhi, plo, phi, v, r):
    """The encoder's range check: value v (scaled and float signals) or raw r (identity integers)."""
    if c == CV_INT:
        if signed:
            return rlo <= r <= rhi
        return _ule(rlo, r) and _ule(r, rhi)
    return plo <= v <= phi


@njit(**_INLINE)
def _enc_raw(c, nb, signed, wrap, scale, offset, v, r):
    """(fits, raw bits) of a range-checked signal; fits is False where Python's struct raises."""
    if c >= CV_F32:
        x = v
        if c >= CV_F32_LINEAR:
            x = (v - offset) / scale
        if nb == 32:
            y = np.float32(x)
            return not (np.isinf(y) and not np.isinf(x)), _f32_bits(y)  # struct.pack('<f'): OverflowError
        return True, _f64_bits(x)
    if c == CV_INT:
        return True, r  # inside G_RAW_LO..G_RAW_HI, which lie inside the field
    x = np.rint((v - offset) / scale)  # Python's round(): half to even
    if -9.223372036854775808e18 <= x < 9.223372036854775808e18:
        raw = np.int64(x)
        if nb == 64:
            fits = signed or raw >= 0
        elif signed:
            fits = -(1 << (nb - 1)) <= raw < (1 << (nb - 1))
        else:
            fits = 0 <= raw < (1 << nb)
        return fits or wrap, raw  # struct.pack raises struct.error; the shift/mask code masks
    if nb == 64 and not signed and 9.223372036854775808e18 <= x < 1.8446744073709552e19:
        return True, np.int64(x - 9.223372036854775808e18) ^ _I64_MIN  # uint64 above 2**63: its bits
    return False, 0  # beyond 64 bits (NaN never gets here: the range check refused it)


@njit(**_INLINE)
def _msg_index(kind_msg, kind, robot):
    if kind < 0 or kind >= kind_msg.shape[0] or robot < -1 or robot + 1 >= kind_msg.shape[1]:
        return -1
    return kind_msg[kind, robot + 1]


# ---------------------------------------------------------------------- decoder


@njit(**_JIT)
def decode(L, fid, flags, dlen, data, raw_out, val_out):
    """0 (accepted; raw_out/val_out hold the signals) or the reject code R_* of the frame."""
    if flags & FL_EXT:
        return R_EXTENDED_ID
    if flags & FL_RTR:
        return R_REMOTE_FRAME
    if flags & FL_ERR:
        return R_ERROR_FRAME
    if fid < 0 or fid >= 2048:
        return R_UNKNOWN_ID
    m = L.id_msg[fid]
    if m < 0:
        return R_UNKNOWN_ID
    msg = L.msg
    if not (flags & FL_FD):
        return R_NOT_FD
    if dlen != msg[m, M_LENGTH]:
        return R_WRONG_LENGTH
    n = msg[m, M_NSIG]
    if raw_out.shape[0] < n or val_out.shape[0] < n or data.shape[0] < dlen:
        return R_MALFORMED  # the caller's buffers, not the frame
    if msg[m, M_KIND] == K_WEIGHT:  # Catalog.decode_segment_header
        sc = L.scal
        h = 0
        for j in range(sc[W_HEADER_BYTES]):
            h |= np.int64(data[j]) << (8 * j)
        seq = (h >> sc[W_SEQ_SHIFT]) & sc[W_SEQ_MASK]
        index = (h >> sc[W_INDEX_SHIFT]) & sc[W_INDEX_MASK]
        count = (h >> sc[W_COUNT_SHIFT]) & sc[W_COUNT_MASK]
        if not (1 <= count <= sc[W_MAX_COUNT] and index < sc[W_MAX_COUNT]):
            return R_OUT_OF_RANGE
        raw_out[WSEG_SEQ], raw_out[WSEG_INDEX], raw_out[WSEG_COUNT] = seq, index, count
        val_out[WSEG_SEQ], val_out[WSEG_INDEX], val_out[WSEG_COUNT] = seq, index, count
        return 0
    g = msg[m, M_GEN]
    if g >= 0:  # the straight-line block generated for this layout (bus.compiled.codegen)
        return gen_decode(g, data, raw_out, val_out)
    sig = L.sig
    sigf = L.sigf
    for t in range(n):
        s = sig[m, t, G_ORDER]
        nb = sig[m, s, G_BITS]
        raw = 0  # the nb bits from the start bit, little endian
        pos = sig[m, s, G_START]
        shift = 0
        while shift < nb:
            off = pos & 7
            take = min(8 - off, nb - shift)
            raw |= ((np.int64(data[pos >> 3]) >> off) & ((1 << take) - 1)) << shift
            shift += take
            pos += take
        code, raw, x = _dec_sig(sig[m, s, G_CONV], nb, sig[m, s, G_SIGNED] != 0, raw, sig[m, s, G_RAW_LO],
                                sig[m, s, G_RAW_HI], sigf[m, s, F_SCALE], sigf[m, s, F_OFFSET], sig[m, s, G_ISCALE],
                                sig[m, s, G_IOFFSET], sigf[m, s, F_PHYS_LO], sigf[m, s, F_PHYS_HI])
        if code:
            return code
        raw_out[s] = raw
        val_out[s] = x
    return 0


# ---------------------------------------------------------------------- encoders


@njit(**_JIT)
def _encode(L, m, vals, raws, out):
    """Message m from the 10-tuples vals (values) and raws (identity integers, int64): 0 or 1 + the
    first bad signal; the generated block of its layout, or the table code. One signature: the
    typed helpers build their tuples of float64 and int64 alone (a literal 0 among them would make
    another tuple type, and another compilation of every generated block)."""
    g = L.msg[m, M_GEN]
    if g >= 0:  # the straight-line block generated for this layout (bus.compiled.codegen)
        return gen_encode(g, vals, raws, L.msg[m, M_LENGTH], out)
    return _encode_table(L, m, vals, raws, out)


@njit(**_JIT)
def _encode_table(L, m, vals, raws, out):
    """Message m from vals[s] (values) and raws[s] (identity integers), arrays or tuples (missing
    entries: 0): 0 or 1 + the first bad signal. Every range check first, then the packing, as the
    Catalog's generated Python encoder."""
    msg = L.msg
    sig = L.sig
    sigf = L.sigf
    n = msg[m, M_NSIG]
    for t in range(n):
        s = sig[m, t, G_ORDER]
        v = vals[s] if s < len(vals) else 0.0
        r = raws[s] if s < len(raws) else 0
        if not _enc_ok(sig[m, s, G_CONV], sig[m, s, G_SIGNED] != 0, sig[m, s, G_RAW_LO], sig[m, s, G_RAW_HI],
                       sigf[m, s, F_PHYS_LO], sigf[m, s, F_PHYS_HI], v, r):
            return 1 + s
    for j in range(msg[m, M_LENGTH]):
        out[j] = 0
    wrap = msg[m, M_WRAP] != 0
    for t in range(n):
        s = sig[m, t, G_ORDER]
        v = vals[s] if s < len(vals) else 0.0
        r = raws[s] if s < len(raws) else 0
        nb = sig[m, s, G_BITS]
        fits, raw = _enc_raw(sig[m, s, G_CONV], nb, sig[m, s, G_SIGNED] != 0, wrap, sigf[m, s, F_SCALE],
                             sigf[m, s, F_OFFSET], v, r)
        if not fits:
            return 1 + s
        pos = sig[m, s, G_START]  # OR the low nb bits into out, little endian
        done = 0
        while done < nb:
            off = pos & 7
            take = min(8 - off, nb - done)
            j = pos >> 3
            out[j] = out[j] | np.uint8(((raw & ((1 << take) - 1)) << off) & 0xFF)
            raw >>= take
            done += take
            pos += take
    return 0


@njit(**_JIT)
def encode(L, m, val_in, raw_in, out):
    """Message m's data bytes into out[:length]: 0, or 1 + the first bad signal, or -1 (no codec)."""
    if m < 0 or m >= L.msg.shape[0] or L.msg[m, M_KIND] == K_WEIGHT:
        return -1
    if L.msg[m, M_GEN] >= 0:  # (a generated layout has at most 10 signals: bus.compiled.codegen)
        return _encode(L, m, _f10(val_in), _i10(raw_in), out)
    return _encode_table(L, m, val_in, raw_in, out)


@njit(**_INLINE)
def _f10(a):
    n = a.shape[0]
    return (np.float64(a[0]) if n > 0 else 0.0, np.float64(a[1]) if n > 1 else 0.0,
            np.float64(a[2]) if n > 2 else 0.0, np.float64(a[3]) if n > 3 else 0.0,
            np.float64(a[4]) if n > 4 else 0.0, np.float64(a[5]) if n > 5 else 0.0,
            np.float64(a[6]) if n > 6 else 0.0, np.float64(a[7]) if n > 7 else 0.0,
            np.float64(a[8]) if n > 8 else 0.0, np.float64(a[9]) if n > 9 else 0.0)


@njit(**_INLINE)
def _i10(a):
    n = a.shape[0]
    return (np.int64(a[0]) if n > 0 else _Z, np.int64(a[1]) if n > 1 else _Z, np.int64(a[2]) if n > 2 else _Z,
            np.int64(a[3]) if n > 3 else _Z, np.int64(a[4]) if n > 4 else _Z, np.int64(a[5]) if n > 5 else _Z,
            np.int64(a[6]) if n > 6 else _Z, np.int64(a[7]) if n > 7 else _Z, np.int64(a[8]) if n > 8 else _Z,
            np.int64(a[9]) if n > 9 else _Z)


@njit(**_JIT)
def msg_index(L, kind, robot):
    """The message of a kind (K_*) and robot (-1: none), or -1."""
    return _msg_index(L.kind_msg, kind, robot)


_Z10 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_Z = np.int64(0)  # (an int64 zero: a literal 0 in a tuple types as Literal[int](0))


@njit(**_INLINE)
def _typed(L, m, vals, raws, out):
    """The typed helpers' result: the data length, ERR_NO_MESSAGE, or -2 - s."""
    if m < 0:
        return ERR_NO_MESSAGE
    e = _encode(L, m, vals, raws, out)
    return L.msg[m, M_LENGTH] if e == 0 else -1 - e


@njit(**_INLINE)
def encode_sync(L, step, out):
    """SYNC(step): the data length, or ERR_NO_MESSAGE, or -2 - s (signal s out of range)."""
    return _typed(L, _msg_index(L.kind_msg, K_SYNC, -1), _Z10, (np.int64(step), _Z, _Z, _Z, _Z, _Z, _Z, _Z, _Z, _Z), out)


@njit(**_INLINE)
def encode_command(L, robot, step, uR, uL, out):
    """CMD of `robot` (secured layout: the MAC field left zero)."""
    m = _msg_index(L.kind_msg, K_COMMAND, robot)
    if m >= 0 and L.msg[m, M_STEP] == CMD_STEP_SECURED:  # u_R, u_L, mac, step
        return _typed(L, m, (np.float64(uR), np.float64(uL), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                      (_Z, _Z, _Z, np.int64(step), _Z, _Z, _Z, _Z, _Z, _Z), out)
    return _typed(L, m, (np.float64(uR), np.float64(uL), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                  (_Z, _Z, np.int64(step), _Z, _Z, _Z, _Z, _Z, _Z, _Z), out)


@njit(**_INLINE)
def encode_heartbeat(L, robot, step, state, rejects, out):
    """HB of `robot`; `rejects` saturates at 65535 as Catalog.encode_heartbeat."""
    return _typed(L, _msg_index(L.kind_msg, K_HEARTBEAT, robot), _Z10,
                  (np.int64(state), np.int64(min(rejects, 65535)), np.int64(step), _Z, _Z, _Z, _Z, _Z, _Z, _Z), out)


@njit(**_JIT)
def encode_hello(L, robot, version, n_robots, dt, digest, out):
    """HELLO of `robot` (-1: the master); `digest` the 64-bit scenario hash as int64 bits."""
    return _typed(L, _msg_index(L.kind_msg, K_HELLO, robot), (0.0, 0.0, np.float64(dt), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                  (np.int64(version), np.int64(n_robots), _Z, np.int64(digest), _Z, _Z, _Z, _Z, _Z, _Z), out)


@njit(**_INLINE)
def encode_sensor(L, robot, step, y, out):
    """SENS of `robot`: y float64[9] in SENSOR_FIELDS order."""
    return _typed(L, _msg_index(L.kind_msg, K_SENSOR, robot),
                  (np.float64(y[0]), np.float64(y[1]), np.float64(y[2]), np.float64(y[3]), np.float64(y[4]),
                   np.float64(y[5]), np.float64(y[6]), np.float64(y[7]), np.float64(y[8]), 0.0),
                  (_Z, _Z, _Z, _Z, _Z, _Z, _Z, _Z, _Z, np.int64(step)), out)


@njit(**_JIT)
def encode_segment_header(L, seq, index, count, out):
    """The WSEG header into out[:header_bytes] (the payload follows it): the header length, or
    -1 where Catalog.segment_bytes refuses (0 <= index < count <= max_count, 0 <= seq <= mask)."""
    sc = L.scal
    if sc[W_LENGTH] == 0 or not (0 <= index < count <= sc[W_MAX_COUNT]) or not 0 <= seq <= sc[W_SEQ_MASK]:
        return -1
    h = (seq << sc[W_SEQ_SHIFT]) | (index << sc[W_INDEX_SHIFT]) | (count << sc[W_COUNT_SHIFT])
    hb = sc[W_HEADER_BYTES]
    for j in range(hb):
        out[j] = np.uint8((h >> (8 * j)) & 0xFF)
    return hb
