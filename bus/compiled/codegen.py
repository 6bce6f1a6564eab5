"""Straight-line encoders and decoders generated from the layout tables of `bus.compiled.codec`.

`bus.compiled.codec` reads a message's layout out of its tables (`Layouts`) signal by signal:
general, and about 13-20 ns a signal (a sensor frame's ten signals 130-200 ns to decode, 170 ns
to encode). This module writes, from the same tables, one straight-line block per message
layout: the bit positions, masks, scales and ranges become constants, so the sensor frame
decodes in about 25 ns. The rules are the tables' own (`bus.compiled.codec`'s docstring), step
for step: the checks in start-bit order, the same reject and error codes, the same float64
formulas, the outputs written as the table code writes them.

The generated module is `bus/compiled/codec_gen.py`, made from the shipped DBCs (bus/wmr.dbc and
bus/wmr_secoc.dbc) and kept in the repository, so numba caches it like any other source:

    python -m wmr_cosim.bus.compiled.codegen          # write bus/compiled/codec_gen.py
    python -m wmr_cosim.bus.compiled.codegen --check  # exit 1 if it is not what the DBCs give

Each of its blocks carries the key of its layout (`layout_key`: the message's packing and its
signals' table rows, floats by their hex digits). `compile_layouts` gives a message
the block whose key is its own (``msg[m, M_GEN]``), and -1 where there is none: a DBC edited
after the module was written, or any other DBC, runs the table code, never a stale block.
tests/test_compiled_codec.py holds the generated code to the table code and to cantools.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from . import codec as C

__all__ = ["layout_key", "shipped_keys", "generate", "main", "GENERATED"]
layout_key = C.layout_key

GENERATED = Path(__file__).with_name("codec_gen.py")
_I64_MIN = -(2**63)


def _f(x: float) -> str:
    """An exact float literal (repr round-trips a double), inf and NaN as module constants."""
    x = float(x)
    if math.isinf(x):
        return "_INF" if x > 0 else "-_INF"
    if math.isnan(x):
        raise ValueError("NaN in a layout table")
    return repr(x)


def _int_ok(var: str, lo: int, hi: int, signed: bool) -> str:
    """lo <= var <= hi in the signal's order (uint64: the bits with the sign flipped)."""
    if signed or (lo >= 0 and hi >= 0):  # (unsigned within int64: the same order)
        return f"{lo} <= {var} <= {hi}"
    return f"{lo ^ _I64_MIN} <= ({var} ^ _I64_MIN) <= {hi ^ _I64_MIN}"


def shipped_keys() -> list[tuple]:
    """The layouts of the shipped DBCs' messages (weight segments excepted), first seen first."""
    from ..catalog import Catalog

    keys: list[tuple] = []
    for secured in (False, True):
        L = C.compile_layouts(Catalog(secured=secured))
        for m in range(L.msg.shape[0]):
            if L.msg[m, C.M_KIND] == C.K_WEIGHT or L.msg[m, C.M_NSIG] > 10:  # (the encoders take 10-tuples)
                continue
            k = layout_key(L, m)
            if k not in keys:
                keys.append(k)
    return keys


def _pieces(start: int, nb: int):
    """(byte, bit offset, bits taken, shift in the value) of a little-endian field, as the table code walks it."""
    pos, shift = start, 0
    while shift < nb:
        off = pos & 7
        take = min(8 - off, nb - shift)
        yield pos >> 3, off, take, shift
        shift += take
        pos += take


def _decode_block(key: tuple, ind: str) -> list[str]:
    n, wrap, sig, sigf = key
    out = []
    for t in range(n):
        s = sig[t][C.G_ORDER]
        g, f = sig[s], [float.fromhex(x) for x in sigf[s]]
        nb, signed, conv = g[C.G_BITS], bool(g[C.G_SIGNED]), g[C.G_CONV]
        terms = []
        for j, off, take, sh in _pieces(g[C.G_START], nb):
            b = f"np.int64(data[{j}])"
            if off:
                b = f"({b} >> {off})"
            if off + take < 8:
                b = f"({b} & {(1 << take) - 1})"
            terms.append(f"({b} << {sh})" if sh else b)
        out.append(f"{ind}r{s} = {' | '.join(terms)}  # signal {s}: bits {g[C.G_START]}..{g[C.G_START] + nb - 1}")
        if conv >= C.CV_F32:
            out.append(f"{ind}x{s} = np.float64(f32_from_bits(np.int32(r{s})))" if nb == 32 else f"{ind}x{s} = f64_from_bits(r{s})")
            out.append(f"{ind}if not np.isfinite(x{s}):")
            out.append(f"{ind}    return {C.R_NON_FINITE}")
            if conv >= C.CV_F32_LINEAR:
                out.append(f"{ind}x{s} = x{s} * {_f(f[C.F_SCALE])} + {_f(f[C.F_OFFSET])}")
            out.append(f"{ind}if not ({_f(f[C.F_PHYS_LO])} <= x{s} <= {_f(f[C.F_PHYS_HI])}):")
            out.append(f"{ind}    return {C.R_OUT_OF_RANGE}")
        else:
            if signed and nb < 64:
                out.append(f"{ind}r{s} -= (r{s} >> {nb - 1}) << {nb}")
            out.append(f"{ind}if not ({_int_ok(f'r{s}', g[C.G_RAW_LO], g[C.G_RAW_HI], signed)}):")
            out.append(f"{ind}    return {C.R_OUT_OF_RANGE}")
            as_float = f"np.float64(r{s})" if signed or nb < 64 else f"(np.float64(r{s}) if r{s} >= 0 else np.float64(np.uint64(r{s})))"
            if conv == C.CV_INT:
                out.append(f"{ind}x{s} = {as_float}")
            elif conv == C.CV_LINEAR:
                out.append(f"{ind}x{s} = {as_float} * {_f(f[C.F_SCALE])} + {_f(f[C.F_OFFSET])}")
            else:
                out.append(f"{ind}x{s} = np.float64(r{s} * {g[C.G_ISCALE]} + {g[C.G_IOFFSET]})")
        out.append(f"{ind}raw_out[{s}] = r{s}")
        out.append(f"{ind}val_out[{s}] = x{s}")
    out.append(f"{ind}return 0")
    return out


def _encode_block(key: tuple, ind: str) -> list[str]:
    n, wrap, sig, sigf = key
    order = [sig[t][C.G_ORDER] for t in range(n)]
    out = []
    for s in order:  # every range check first
        out.append(f"{ind}v{s} = vals[{s}] if {s} < len(vals) else 0.0")
        out.append(f"{ind}r{s} = raws[{s}] if {s} < len(raws) else 0")
    for s in order:
        g, f = sig[s], [float.fromhex(x) for x in sigf[s]]
        if g[C.G_CONV] == C.CV_INT:
            out.append(f"{ind}if not ({_int_ok(f'r{s}', g[C.G_RAW_LO], g[C.G_RAW_HI], bool(g[C.G_SIGNED]))}):")
        else:
            out.append(f"{ind}if not ({_f(f[C.F_PHYS_LO])} <= v{s} <= {_f(f[C.F_PHYS_HI])}):")
        out.append(f"{ind}    return {1 + s}")
    span = max((sig[s][C.G_START] + sig[s][C.G_BITS] + 7) // 8 for s in order) if order else 0
    out.append(f"{ind}for j in range({span}):  # out[:length] = 0: the signals' bytes (a constant loop),")
    out.append(f"{ind}    out[j] = 0")
    out.append(f"{ind}for j in range({span}, length):  # then the rest (a secured message's MAC)")
    out.append(f"{ind}    out[j] = 0")
    for s in order:
        g, f = sig[s], [float.fromhex(x) for x in sigf[s]]
        nb, signed, conv = g[C.G_BITS], bool(g[C.G_SIGNED]), g[C.G_CONV]
        if conv >= C.CV_F32:
            x = f"(v{s} - {_f(f[C.F_OFFSET])}) / {_f(f[C.F_SCALE])}" if conv >= C.CV_F32_LINEAR else f"v{s}"
            out.append(f"{ind}x{s} = {x}")
            if nb == 32:
                out.append(f"{ind}y{s} = np.float32(x{s})")
                out.append(f"{ind}if np.isinf(y{s}) and not np.isinf(x{s}):  # struct.pack('<f'): OverflowError")
                out.append(f"{ind}    return {1 + s}")
                out.append(f"{ind}raw{s} = np.int64(f32_bits(y{s})) & 0xFFFFFFFF")
            else:
                out.append(f"{ind}raw{s} = f64_bits(x{s})")
        elif conv == C.CV_INT:
            out.append(f"{ind}raw{s} = r{s}")
        else:
            out.append(f"{ind}x{s} = np.rint((v{s} - {_f(f[C.F_OFFSET])}) / {_f(f[C.F_SCALE])})  # half to even")
            out.append(f"{ind}if -9.223372036854775808e18 <= x{s} < 9.223372036854775808e18:")
            out.append(f"{ind}    raw{s} = np.int64(x{s})")
            if not wrap:  # struct.pack raises where the field is too narrow; shift/mask code masks
                if nb == 64:
                    fits = "True" if signed else f"raw{s} >= 0"
                elif signed:
                    fits = f"{-(1 << (nb - 1))} <= raw{s} < {1 << (nb - 1)}"
                else:
                    fits = f"0 <= raw{s} < {1 << nb}"
                if fits != "True":
                    out.append(f"{ind}    if not ({fits}):")
                    out.append(f"{ind}        return {1 + s}")
            if nb == 64 and not signed:
                out.append(f"{ind}elif 9.223372036854775808e18 <= x{s} < 1.8446744073709552e19:")
                out.append(f"{ind}    raw{s} = np.int64(x{s} - 9.223372036854775808e18) ^ _I64_MIN")
            out.append(f"{ind}else:")
            out.append(f"{ind}    return {1 + s}")
        for j, off, take, sh in _pieces(g[C.G_START], nb):
            v = f"(raw{s} >> {sh})" if sh else f"raw{s}"
            v = f"({v} & {(1 << take) - 1})"
            if off:
                v = f"(({v} << {off}) & 0xFF)"
            out.append(f"{ind}out[{j}] = out[{j}] | np.uint8({v})  # signal {s}")
    out.append(f"{ind}return 0")
    return out


def generate(keys: list[tuple]) -> str:
    """The source of the generated module for these layouts (block g is keys[g])."""
    head = [
        '"""Encoders and decoders generated from the shipped DBCs\' layout tables: do not edit.',
        "",
        "Written by `python -m wmr_cosim.bus.compiled.codegen` (bus/compiled/codegen.py) from",
        "bus/wmr.dbc and bus/wmr_secoc.dbc. `bus.compiled.codec` calls block g for the messages whose",
        "layout key is KEYS[g]; every other message runs the table code.",
        '"""',
        "# fmt: off",
        "# ruff: noqa",
        "import math",
        "",
        "import numpy as np",
        "from numba import njit",
        "",
        "from .half import f32_bits, f32_from_bits, f64_bits, f64_from_bits",
        "",
        "_JIT = dict(cache=True, nogil=True, _nrt=False)",
        "_INF = math.inf",
        "_I64_MIN = -9223372036854775808",
        "",
        "KEYS = (",
    ]
    for k in keys:
        head.append(f"    {k!r},")
    head.append(")")
    # one function a layout and a direction, none inlined (numba's inliner copies a callee's scope
    # into each of its blocks: one inlined function of every block took 40 s to compile); none
    # allocates, so none counts references (_nrt=False: a call costs a few ns)
    body = []
    for g, k in enumerate(keys):
        body += ["", "", "@njit(**_JIT)", f"def _dec{g}(data, raw_out, val_out):",
                 f'    """Layout {g}: {k[0]} signals."""']
        body += _decode_block(k, "    ")
        body += ["", "", "@njit(**_JIT)", f"def _enc{g}(vals, raws, length, out):", f'    """Layout {g}: out[:length]."""']
        body += _encode_block(k, "    ")
    # the dispatchers are small: inlined into the table code's entry points, a call less
    dec = ["", "", "@njit(**_JIT, inline=\"always\")", "def gen_decode(g, data, raw_out, val_out):",
           '    """Block g\'s decoder: 0 or the reject code (the caller checked flags, ID and length)."""']
    enc = ["", "", "@njit(**_JIT, inline=\"always\")", "def gen_encode(g, vals, raws, length, out):",
           '    """Block g\'s encoder into out[:length] (the message\'s): 0 or 1 + the first bad signal."""']
    for g in range(len(keys)):
        kw = "if" if g == 0 else "elif"
        dec += [f"    {kw} g == {g}:", f"        return _dec{g}(data, raw_out, val_out)"]
        enc += [f"    {kw} g == {g}:", f"        return _enc{g}(vals, raws, length, out)"]
    dec.append("    return -1")
    enc.append("    return -1")
    return "\n".join(head + body + dec + enc) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wmr_cosim.bus.compiled.codegen", description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if codec_gen.py is not what the DBCs give")
    a = ap.parse_args(argv)
    src = generate(shipped_keys())
    if a.check:
        ok = GENERATED.is_file() and GENERATED.read_text() == src
        print(f"{GENERATED.name}: {'up to date' if ok else 'out of date: run python -m wmr_cosim.bus.compiled.codegen'}")
        return 0 if ok else 1
    GENERATED.write_text(src)
    print(f"wrote {GENERATED} ({len(src.splitlines())} lines, {src.count('def _dec')} layouts)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
