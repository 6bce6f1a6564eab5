"""Codec benchmark: the compiled codecs (bus/compiled/codec.py) from a compiled loop, against the
Catalog's generated Python codecs and cantools, on a sensor and a command frame, in one run.

    .venv/bin/python benchmarks/bench_codec.py [--n 200000] [--repeat 5]

Compiled figures: a nopython loop of n calls, timed around the whole loop (the loop and the
buffer indexing included, no Python call per frame). Python figures: the codec call itself
(`codec.encode(*values)`, `codec.decode(data)`), the full Catalog call (`encode_sensor`, which
also builds the can.Message, and `Catalog.decode`) and cantools' `Message.encode/decode`.
Best of `repeat`, ns per frame, on whatever machine runs it (say its load when you quote it).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.bus.catalog import SENSOR_FIELDS, Catalog  # noqa: E402
from wmr_cosim.bus.compiled import codec as C  # noqa: E402


@njit(cache=True, nogil=True)
def _loop_encode_sensor(L, y, out, n):
    acc = 0
    for k in range(n):
        acc += C.encode_sensor(L, 1, k, y, out)
    return acc


@njit(cache=True, nogil=True)
def _loop_encode_command(L, out, n):
    acc = 0
    for k in range(n):
        acc += C.encode_command(L, 1, k, 10.25, -3.5, out)
    return acc


@njit(cache=True, nogil=True)
def _loop_decode(L, fid, data, raw, val, n):
    acc = 0.0
    last = data.shape[0] - 1  # the step's top byte (both frames): a new frame each call
    for k in range(n):
        data[last] = k & 0x7F
        acc += C.decode(L, fid, 3, data.shape[0], data, raw, val) + val[0]
    return acc


@njit(cache=True, nogil=True)
def _loop_encode_generic(L, m, val, raw, out, n):
    acc = 0
    for k in range(n):
        raw[raw.shape[0] - 1] = k
        acc += C.encode(L, m, val, raw, out)
    return acc


def _best_ns(fn, n: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        fn(n)
        best = min(best, (time.perf_counter_ns() - t0) / n)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000, help="calls per compiled timing (Python: n / 20)")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)
    cat = Catalog()
    L = C.compile_layouts(cat)
    y = np.array([0.812345, -0.43, 1.2345678, 0.93, -0.31, 16.2, 19.1, 2.5, -1.75])
    vals = y.tolist()
    sens, cmd = cat.message("sensor", 1), cat.message("command", 1)
    sens_codec, cmd_codec = cat._by_id[sens.frame_id].codec, cat._by_id[cmd.frame_id].codec
    smsg = cat.encode_sensor(1, 123456, vals)
    cmsg = cat.encode_command(1, 123456, 10.25, -3.5)
    sdata, cdata = bytes(smsg.data), bytes(cmsg.data)
    sd = {**dict(zip(SENSOR_FIELDS, vals)), "step": 123456}
    cd = {"u_R": 10.25, "u_L": -3.5, "step": 123456}
    out = np.zeros(64, np.uint8)
    raw, val = C.make_signal_buffers(L)
    s_np, c_np = np.frombuffer(sdata, np.uint8).copy(), np.frombuffer(cdata, np.uint8).copy()
    ms = int(L.id_msg[sens.frame_id])
    graw, gval = C.make_signal_buffers(L)
    gval[:9] = y
    # compile (or load from the cache) and check the bytes before timing anything
    assert C.encode_sensor(L, 1, 123456, y, out) == 32 and bytes(out[:32]) == sdata
    assert C.encode_command(L, 1, 123456, 10.25, -3.5, out) == 8 and bytes(out[:8]) == cdata
    _loop_encode_sensor(L, y, out, 1)
    _loop_encode_command(L, out, 1)
    _loop_decode(L, sens.frame_id, s_np, raw, val, 1)
    _loop_encode_generic(L, ms, gval, graw, out, 1)
    n, npy = a.n, max(1, a.n // 20)

    def py(fn):
        def run(k):
            for _ in range(k):
                fn()
        return run

    rows = [
        ("sensor encode (32 B, 10 signals)",
         lambda k: _loop_encode_sensor(L, y, out, k), py(lambda: sens_codec.encode(*vals, 123456)),
         py(lambda: cat.encode_sensor(1, 123456, vals)), py(lambda: sens.encode(sd))),
        ("sensor decode",
         lambda k: _loop_decode(L, sens.frame_id, s_np, raw, val, k), py(lambda: sens_codec.decode(sdata)),
         py(lambda: cat.decode(smsg)), py(lambda: sens.decode(sdata))),
        ("command encode (8 B, 3 signals)",
         lambda k: _loop_encode_command(L, out, k), py(lambda: cmd_codec.encode(10.25, -3.5, 123456)),
         py(lambda: cat.encode_command(1, 123456, 10.25, -3.5)), py(lambda: cmd.encode(cd))),
        ("command decode",
         lambda k: _loop_decode(L, cmd.frame_id, c_np, raw, val, k), py(lambda: cmd_codec.decode(cdata)),
         py(lambda: cat.decode(cmsg)), py(lambda: cmd.decode(cdata))),
        ("sensor encode, generic encode()",
         lambda k: _loop_encode_generic(L, ms, gval, graw, out, k), None, None, None),
    ]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"codecs [ns per frame], best of {a.repeat}; compiled loops of {n}, Python of {npy}; load {load:.1f}")
    print(f"{'':34s} {'compiled':>9s} {'py codec':>9s} {'Catalog':>9s} {'cantools':>9s}")
    for name, comp, codec, full, ct in rows:
        cells = [_best_ns(comp, n, a.repeat)] + [_best_ns(f, npy, a.repeat) if f else float("nan")
                                                  for f in (codec, full, ct)]
        print(f"{name:34s} " + " ".join(f"{c:9.0f}" if c == c else f"{'-':>9s}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
