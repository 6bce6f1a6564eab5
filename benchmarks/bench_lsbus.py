"""FMI-LS-BUS benchmark: the compiled codec per operation, the Python codec, and WMRCanBus per frame.

    .venv/bin/python benchmarks/bench_lsbus.py

Figures are best-of-5 wall-clock on whatever machine runs it (printed, never asserted):
compiled decode of one Tx_Data value (10 CAN FD Transmit of 8..64 bytes, a Configuration, a
Status) into Frames + rows, compiled encode of the 10 frames, the same with bus/lsbus.py, and
WMRCanBus driven by lsbus_fmus.master.BusHarness (fmpy calls from Python: the importer's cost,
not the bus's).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.bus import lsbus as L  # noqa: E402
from wmr_cosim.bus.compiled import lsbus as C  # noqa: E402
from wmr_cosim.bus.compiled.frames import make_frames  # noqa: E402


@njit(cache=True, nogil=True)
def _decode_loop(buf, n, F, R, reps):
    s = 0
    for _ in range(reps):
        F.n[0] = 0
        R.n[0] = 0
        s += C.lsbus_decode(buf, 0, n, F, R, 0, 0, 0)
    return s


@njit(cache=True, nogil=True)
def _encode_loop(F, out, reps):
    s = 0
    for _ in range(reps):
        pos = 0
        for i in range(F.n[0]):
            pos = C.lsbus_put_frame(out, pos, F, i)
        s += pos
    return s


def best(fn, repeat=5):
    b = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        b = min(b, time.perf_counter() - t)
    return b


def main() -> None:
    ops = [L.CanFdTransmit(0x100 + i, False, True, False, bytes([i]) * L.FD_LENGTHS[8 + i % 8]) for i in range(10)]
    ops += [L.Configuration(1, 1_000_000), L.Status(1)]
    raw = L.encode(ops)
    buf = np.frombuffer(raw, np.uint8).copy()
    F, R, out = make_frames(16), C.make_op_rows(16), np.zeros(2048, np.uint8)
    _decode_loop(buf, len(buf), F, R, 1)
    _encode_loop(F, out, 1)
    reps = 200_000
    t = best(lambda: _decode_loop(buf, len(buf), F, R, reps))
    print(f"compiled decode: {t / reps * 1e9:8.0f} ns per value of {len(ops)} operations ({len(raw)} bytes), "
          f"{t / reps / len(ops) * 1e9:.0f} ns per operation")
    t = best(lambda: _encode_loop(F, out, reps))
    print(f"compiled encode: {t / reps * 1e9:8.0f} ns for 10 frames, {t / reps / 10 * 1e9:.0f} ns per frame")
    t = best(lambda: [L.decode(raw) for _ in range(2000)])
    print(f"Python decode:   {t / 2000 * 1e6:8.1f} us per value")
    t = best(lambda: [L.encode(ops) for _ in range(2000)])
    print(f"Python encode:   {t / 2000 * 1e6:8.1f} us per value")

    from wmr_cosim.lsbus_fmus.build import build_bus
    from wmr_cosim.lsbus_fmus.master import BusHarness

    with tempfile.TemporaryDirectory() as d:
        path = build_bus(Path(d), 4, "countdown")
        inputs = [(k * 100_000, k % 4, L.encode_op(L.CanFdTransmit(0x100 + k % 50, data=bytes(8)))) for k in range(2000)]

        def run():
            h = BusHarness(path)
            h.run(inputs, 10**9)
            h.close()

        t = best(run, 3)
        print(f"WMRCanBus via BusHarness (fmpy from Python): {t / len(inputs) * 1e6:.0f} us per frame "
              f"({len(inputs)} frames, 4 terminals, instantiation included)")


if __name__ == "__main__":
    main()
