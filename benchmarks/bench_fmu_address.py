"""Nanoseconds per robot-step: the WMRPlant call triple (fmi2SetReal, fmi2DoStep, fmi2GetReal)
by address from compiled code (plant_fmus/compiled.py) against PlantFMU.step, in one run.

    .venv/bin/python benchmarks/bench_fmu_address.py [--robots 3] [--steps 2000] [--repeat 5] [--dt 2e-3]

(a) PlantFMU.step for each robot (typed ctypes calls, status checks, numpy copy)
(b) step_plants called from Python once per step (numba dispatch included)
(c) step_plants called from a compiled loop (the lockstep chunk's case): intrinsic casts of
    int64 addresses (the module's way)
(d) the same loop with the functions passed as ctypes function pointers
    (numba ExternalFunctionPointer arguments; also cacheable, but not storable in int64 arrays)
(e) for scale: fmi2DoStep alone by address from a compiled loop (the C physics)

Each figure is the best of --repeat rounds (the methods interleaved); the FMU's default h_max, so the physics is small
and the call overhead shows.
"""
from __future__ import annotations

import argparse
import ctypes
import math
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.plant_fmus import PlantFMU, default_fmu  # noqa: E402
from wmr_cosim.plant_fmus import compiled as C  # noqa: E402


@njit(cache=True, nogil=True)
def loop_intrinsic(n, fn, comps, u, y, t, dt, vr_in, vr_out, status):
    for k in range(n):
        code = C.step_plants(fn, comps, u, y, t, dt, vr_in, vr_out, status)
        if code >= 0:
            return code
    return -1


@njit(cache=True, nogil=True)
def loop_efp(n, setr, dostep, getr, comps, u, y, t, dt, vr_in, vr_out, status):
    for k in range(n):
        for r in range(comps.shape[0]):
            c = comps[r]
            st = setr(c, vr_in.ctypes.data, 2, u.ctypes.data + 16 * r)
            if st > 1:
                return r
            st = dostep(c, t[r], dt, 1)
            if st > 1:
                return r
            t[r] += dt
            st = getr(c, vr_out.ctypes.data, 9, y.ctypes.data + 72 * r)
            if st > 1:
                return r
    return -1


@njit(cache=True, nogil=True)
def loop_dostep(n, fn, comps, t, dt):
    for k in range(n):
        for r in range(comps.shape[0]):
            if C.fmi2_do_step(fn[1], comps[r], t[r], dt, np.int32(1)) > 1:
                return r
            t[r] += dt
    return -1


def best_ns(repeat: int, work: int, run) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        run()
        best = min(best, time.perf_counter_ns() - t0)
    return best / work


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dt", type=float, default=2e-3)
    a = ap.parse_args(argv)
    R, n, dt = a.robots, a.steps, a.dt
    plants = [PlantFMU(default_fmu(), name=f"b{r}", compiled_log=True) for r in range(R)]
    try:
        fn, comps = C.function_addresses(plants), C.comp_addresses(plants)
        vr_in, vr_out = C.value_references(plants)
        t = C.plant_times(plants)
        u = np.tile([3.0, 2.0], (R, 1))
        y = np.zeros((R, 9))
        status = np.zeros(R, np.int32)
        S = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
        D = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
        setr, dostep, getr = S(int(fn[0])), D(int(fn[1])), S(int(fn[2]))

        def plantfmu():
            for _ in range(n):
                for p in plants:
                    p.step(3.0, 2.0, dt)

        def dispatch():
            C.store_times(plants, t)  # (keep the PlantFMU times in line between the methods)
            for _ in range(n):
                C.step_plants(fn, comps, u, y, t, dt, vr_in, vr_out, status)

        def sync_in():
            t[:] = C.plant_times(plants)

        def compiled():
            sync_in()
            assert loop_intrinsic(n, fn, comps, u, y, t, dt, vr_in, vr_out, status) == -1
            C.store_times(plants, t)

        def efp():
            sync_in()
            assert loop_efp(n, setr, dostep, getr, comps, u, y, t, dt, vr_in, vr_out, status) == -1
            C.store_times(plants, t)

        def bare():
            sync_in()
            assert loop_dostep(n, fn, comps, t, dt) == -1
            C.store_times(plants, t)

        for f in (plantfmu, compiled, efp, bare):  # compile / load and warm up
            f()
        sync_in()
        dispatch()
        C.store_times(plants, t)
        work = n * R
        res = dict.fromkeys("abcde", math.inf)
        for _ in range(a.repeat):  # interleaved, so that a busy moment of the machine hits every method
            for name, f in (("a", plantfmu), ("c", compiled), ("d", efp), ("e", bare)):
                res[name] = min(res[name], best_ns(1, work, f))
            sync_in()
            res["b"] = min(res["b"], best_ns(1, work, dispatch))
            C.store_times(plants, t)
        assert all(math.isfinite(v) for v in y.ravel())
    finally:
        for p in plants:
            p.close()
    print(f"WMRPlant, {R} robots x {n} steps of dt = {dt:g} s (default h_max), best of {a.repeat}: ns per robot-step")
    print(f"  (a) PlantFMU.step (typed ctypes):                      {res['a']:8.0f}")
    print(f"  (b) step_plants, one Python call per step:             {res['b']:8.0f}")
    print(f"  (c) step_plants in a compiled loop (int64 addresses):  {res['c']:8.0f}")
    print(f"  (d) the same, ctypes pointers (ExternalFunctionPointer): {res['d']:8.0f}")
    print(f"  (e) fmi2DoStep alone by address, compiled loop:        {res['e']:8.0f}")
    print(f"  overhead over the physics: (a) {res['a'] - res['e']:.0f} ns, (c) {res['c'] - res['e']:.0f} ns, "
          f"(d) {res['d'] - res['e']:.0f} ns")
    return 0


if __name__ == "__main__":
    sys.exit(main())
