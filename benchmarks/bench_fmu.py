"""Microseconds per WMRPlant doStep at a 1 ms communication step (h_max = 1e-4 unless --h-max:
10 RK4 substeps inside the FMU; the FMU's default is 1e-3), one step = set 2 inputs, doStep, get 9 outputs.

    .venv/bin/python benchmarks/bench_fmu.py [--steps 5000] [--repeat 7] [--h-max 1e-4]

(a) fmpy's FMU2Slave wrapper methods (setReal / doStep / getReal with Python lists)
(b) PlantFMU.step: the typed fmi2SetReal / fmi2DoStep / fmi2GetReal of the loaded
    library with preallocated ctypes arrays, status checked, numpy copy returned
(c) for scale: the bare typed fmi2DoStep call alone (the C physics + one ctypes call)

Each figure is the best of --repeat runs of --steps steps.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.plant_fmus import OUTPUT_NAMES, PlantFMU, default_fmu  # noqa: E402


def best_of(repeat: int, steps: int, run) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        run(steps)
        best = min(best, time.perf_counter() - t0)
    return best / steps * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000, help="steps per timed run")
    ap.add_argument("--repeat", type=int, default=7, help="timed runs; the best is reported")
    ap.add_argument("--h-max", type=float, default=1e-4, help="the FMU's solver step h_max [s]")
    args = ap.parse_args(argv)
    dt = 1e-3
    fmu_path = default_fmu()

    with PlantFMU(fmu_path, params={"h_max": args.h_max}, name="bench") as plant:
        slave = plant._slave  # the same instance through fmpy's wrapper methods
        vr_in = [plant._vr["u_R"], plant._vr["u_L"]]
        vr_out = [plant._vr[n] for n in OUTPUT_NAMES]

        def wrapper(n):
            t = plant._t
            for k in range(n):
                slave.setReal(vr_in, [3.0, 2.0])
                slave.doStep(t, dt)
                t += dt
                slave.getReal(vr_out)
            plant._t = t

        def fast(n):
            step = plant.step
            for k in range(n):
                step(3.0, 2.0, dt)

        def bare(n):
            do_step, c, t = plant._doStep, plant._c, plant._t
            for k in range(n):
                do_step(c, t, dt, 1)
                t += dt
            plant._t = t

        fast(200)  # warm up
        a = best_of(args.repeat, args.steps, wrapper)
        b = best_of(args.repeat, args.steps, fast)
        c = best_of(args.repeat, args.steps, bare)
        assert all(math.isfinite(y) for y in plant.outputs())

    print(f"WMRPlant doStep, dt = 1 ms, h_max = {args.h_max:g} ({max(1, math.ceil(dt / args.h_max - 1e-9))} substeps); "
          f"best of {args.repeat} runs "
          f"x {args.steps} steps")
    print(f"  (a) fmpy FMU2Slave wrapper (setReal, doStep, getReal): {a:7.2f} us/step")
    print(f"  (b) PlantFMU.step fast path (typed ctypes calls):      {b:7.2f} us/step")
    print(f"  (c) bare typed fmi2DoStep only:                        {c:7.2f} us/step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
