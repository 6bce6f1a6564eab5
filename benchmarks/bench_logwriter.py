"""Frames per second of the candump log: the compiled formatter (+ gzip) against CandumpWriter.

    .venv/bin/python benchmarks/bench_logwriter.py [--frames 100000] [--repeat 3]

Frames like a run's: CAN FD with BRS, 11-bit IDs, 8 to 64 data bytes, 100 us apart.

(a) CandumpWriter.on_message_received + its writes (from ready can.Message objects; the
    conversion to_messages is not counted), .log and .log.gz
(b) bus.compiled.candump.candump_lines alone (text into a buffer)
(c) (b) + gzip.compress at bus.log.GZIP_LEVEL per 4096 frames (the .log.gz members), in the calling thread
(d) LogWriter end to end (submit in blocks of 1000 frames, then stop), .log and .log.gz: the
    caller's time in submit alone is printed too (the thread lagging: the pool grows)
(e) what the step pays when the thread keeps up: submit of 1000 frames into a warm pool

Each figure is the best of --repeat runs; files go to a temporary directory.
"""
from __future__ import annotations

import argparse
import gzip
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.bus.compiled.candump import candump_lines, channel_bytes, line_max  # noqa: E402
from wmr_cosim.bus.compiled.frames import FL_BRS, FL_FD, frames_append, make_frames, to_messages  # noqa: E402
from wmr_cosim.bus.log import GZIP_LEVEL, CandumpWriter  # noqa: E402
from wmr_cosim.bus.logwriter import LogWriter  # noqa: E402


def frames(n: int):
    rng = np.random.default_rng(1)
    F = make_frames(n)
    lens = np.array([8, 12, 16, 20, 24, 32, 48, 64])
    for i in range(n):
        frames_append(F, int(rng.integers(0, 0x7FF)), FL_FD | FL_BRS, int(rng.choice(lens)),
                      rng.integers(0, 256, 64).astype(np.uint8), -1, 0, 1_000_000_000 + 100_000 * i)
    return F


def best(repeat: int, run) -> float:
    b = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        b = min(b, time.perf_counter() - t0)
    return b


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    n = a.frames
    F = frames(n)
    msgs = to_messages(F)
    chan = channel_bytes("vcan0")
    out = np.zeros(4096 * line_max(chan), np.uint8)
    res, submit_s = {}, {}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)

        def candump(level):
            def run():
                w = CandumpWriter(d / ("ref.log" if level is None else "ref.log.gz"), compresslevel=level)
                for m in msgs:
                    w.on_message_received(m)
                w.stop()
            return run

        def formatter(level):
            def run():
                first = np.full(1, np.nan)
                for i in range(0, n, 4096):
                    pos, _ = candump_lines(F, i, min(n, i + 4096), chan, first, out, 0)
                    if level is not None:
                        gzip.compress(memoryview(out)[:pos], compresslevel=level, mtime=0)
            return run

        def writer(suffix):
            def run():
                w = LogWriter(d / f"new{suffix}")
                t0 = time.perf_counter()
                for i in range(0, n, 1000):
                    w.submit(F, i, min(n, i + 1000))
                submit_s[suffix] = min(submit_s.get(suffix, math.inf), time.perf_counter() - t0)
                w.stop()
            return run

        formatter(GZIP_LEVEL)()  # compile / load
        writer(".log")()
        res["a .log"] = best(a.repeat, candump(None))
        res["a .log.gz"] = best(a.repeat, candump(GZIP_LEVEL))
        res["b"] = best(a.repeat, formatter(None))
        res["c"] = best(a.repeat, formatter(GZIP_LEVEL))
        res["d .log"] = best(a.repeat, writer(".log"))
        res["d .log.gz"] = best(a.repeat, writer(".log.gz"))
        assert (d / "new.log.gz").read_bytes() == (d / "ref.log.gz").read_bytes()
        w = LogWriter(d / "steady.log.gz")
        steady = math.inf
        for _ in range(20 * a.repeat):
            t0 = time.perf_counter()
            w.submit(F, 0, 1000)
            steady = min(steady, time.perf_counter() - t0)
            w.flush()
        w.stop()
    print(f"candump log of {n} CAN FD frames, best of {a.repeat}: frames/s (higher is better)")
    print(f"  (a) CandumpWriter .log:                  {n / res['a .log']:12,.0f}")
    print(f"  (a) CandumpWriter .log.gz:               {n / res['a .log.gz']:12,.0f}")
    print(f"  (b) compiled formatter alone:            {n / res['b']:12,.0f}")
    print(f"  (c) compiled formatter + gzip level {GZIP_LEVEL}:   {n / res['c']:12,.0f}")
    print(f"  (d) LogWriter .log end to end:           {n / res['d .log']:12,.0f}"
          f"   (submit alone: {submit_s['.log'] / n * 1e9:.0f} ns a frame)")
    print(f"  (d) LogWriter .log.gz end to end:        {n / res['d .log.gz']:12,.0f}"
          f"   (submit alone: {submit_s['.log.gz'] / n * 1e9:.0f} ns a frame)")
    print(f"  (e) submit, pool warm: {steady * 1e6:.1f} us per 1000 frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
