"""The compiled bus model (bus/compiled/sched.py) against the Python scheduler on a paper-like load.

The Python models are the ones the compiled model replaced, kept as the tests' oracles
(`tests/oracles/timing.py` BusScheduler, `tests/oracles/network.py` BusNetwork).

    .venv/bin/python benchmarks/bench_sched.py [--steps N]

Per 2 ms step: SYNC and 3 sensor frames from the plant side at the step start, each robot's
command answering its sensor frame at the delivery time; every 0.1 s each robot queues 16
weight frames. One bus at 1 Mbit/s / 5 Mbit/s (BusScheduler rules), then the same load on a
network of a shared bus and 3 local buses (BusNetwork rules; SYNC on each local bus). Both
models record one observation per delivery (the Python: a list's append, as BusSeries does).
Prints ns per delivered frame, best of 3, after a warm-up run (numba compile) on whatever
machine runs it; the two models' delivery counts must agree.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

# the Python scheduler and network the compiled bus model replaced live on as the tests' oracles
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from oracles.network import BusNetwork  # noqa: E402
from oracles.timing import BusScheduler  # noqa: E402

from wmr_cosim.bus.catalog import Catalog  # noqa: E402
from wmr_cosim.bus.compiled import sched as cs  # noqa: E402
from wmr_cosim.bus.compiled import sched_host  # noqa: E402

STEP = 2_000_000
R = 3
SYNC, SENS, CMD, WSEG = 0x010, 0x080, 0x020, 0x400
WEIGHT_EVERY, WEIGHT_FRAMES = 50, 16
CHUNK = 500


def route(fid: int):
    """Shared bus 0, robot r's SYNC/sensor/command on local bus 1 + r."""
    if fid == SYNC:
        return None
    for base in (SENS, CMD):
        if base <= fid < base + R:
            return 1 + fid - base
    return 0


@njit(nogil=True)  # not cached: numba's cache of a caller keeps the callees' code of its compile time
def run_compiled(S, k0, n_steps, out, buf):
    """n_steps of the load; the number of deliveries (-1: the pool ran full)."""
    n = 0
    step = S.cfg[cs.CF_STEP]
    for k in range(k0, k0 + n_steps):
        t0 = k * step
        if cs.sched_enqueue(S, SYNC, 0, 4, buf, -1, t0) < 0:
            return -1
        for r in range(R):
            cs.sched_enqueue(S, SENS + r, 0, 32, buf, -1, t0)
        if k % WEIGHT_EVERY == 0:
            for r in range(R):
                for i in range(WEIGHT_FRAMES):
                    cs.sched_enqueue(S, WSEG + r, 0, 64, buf, -2, t0)
        cs.sched_begin_step(S)
        while True:
            ev = cs.sched_next(S, out)
            if ev == cs.EV_END:
                break
            if ev == cs.EV_DELIVERY:
                x = out[0]
                fid = S.pool[x, cs.P_FID]
                if SENS <= fid < SENS + R:
                    if cs.sched_enqueue(S, CMD + fid - SENS, 0, 8, buf, fid - SENS, out[3]) < 0:
                        return -1
                cs.sched_release(S, x)
                n += 1
        cs.sched_end_step(S)
    return n


def bench_compiled(kinds, names, network: bool, steps: int) -> tuple[float, int]:
    kt, kind_names = kinds
    W = 1 + R if network else 1
    obs = cs.max_deliveries_per_step(STEP, 1_000_000, 5_000_000, True, True, W) * CHUNK
    S = cs.make_sched(W, STEP, 1_000_000, 5_000_000, True, True, kt, len(kind_names),
                      cs.route_table(route) if network else None, list(range(1, W)) if network else [0],
                      4096, 256, obs, network=network)
    out = np.zeros(4, np.int64)
    buf = np.zeros(64, np.uint8)
    t = time.perf_counter()
    n = 0
    for k0 in range(0, steps, CHUNK):
        got = run_compiled(S, k0, min(CHUNK, steps - k0), out, buf)
        assert got >= 0, "pool full"
        n += got
        rows = sched_host.obs_rows(S)  # the drain between chunks
        assert rows["lost"] == 0
    return time.perf_counter() - t, n


def bench_python(kind_map, network: bool, steps: int) -> tuple[float, int]:
    def mk():
        return BusScheduler(STEP, 1_000_000, 5_000_000, kinds=kind_map)
    if network:
        m = BusNetwork([mk() for _ in range(1 + R)], ["shared"] + [f"local-{r}" for r in range(R)], route,
                       list(range(1, 1 + R)))
    else:
        m = mk()
    seen: list = []
    m.observer = seen.append
    count = [0]

    def on(d, wire=0):
        count[0] += 1
        fid = d.arbitration_id
        if SENS <= fid < SENS + R:
            m.enqueue(CMD + fid - SENS, 8, d.t_done, (fid - SENS, "cmd"))

    t = time.perf_counter()
    for k in range(steps):
        t0 = k * STEP
        m.enqueue(SYNC, 4, t0, (-1, "sync"))
        for r in range(R):
            m.enqueue(SENS + r, 32, t0, (-1, "sensor"))
        if k % WEIGHT_EVERY == 0:
            for r in range(R):
                for _ in range(WEIGHT_FRAMES):
                    m.enqueue(WSEG + r, 64, t0, (-2, "weight"))
        m.advance(on)
        if k % CHUNK == CHUNK - 1:
            seen.clear()
    return time.perf_counter() - t, count[0]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    a = ap.parse_args(argv)
    kind_map = Catalog().kind_map()
    kinds = cs.kind_table(kind_map)
    print(f"{a.steps} steps of 2 ms, SYNC + {R} sensor + {R} command frames a step, "
          f"{WEIGHT_FRAMES} weight frames per robot every {WEIGHT_EVERY} steps")
    print("model                       frames   Python ns/frame   compiled ns/frame   ratio")
    for network in (False, True):
        bench_compiled(kinds, None, network, CHUNK)  # warm-up: compile (or load the cache)
        tc, nc = min(bench_compiled(kinds, None, network, a.steps) for _ in range(3))
        tp, npy = min(bench_python(kind_map, network, a.steps) for _ in range(3))
        assert nc == npy, (nc, npy)
        label = "network (1 shared + 3 local)" if network else "one bus (BusScheduler)"
        print(f"{label:28s}{nc:7d}   {tp / npy * 1e9:15.0f}   {tc / nc * 1e9:17.0f}   {tp / tc:5.1f}x")


if __name__ == "__main__":
    main()
