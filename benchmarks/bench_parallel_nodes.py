"""What parallel nodes would give the compiled step: three robots' kernels per step, one after
the other against numba ``prange`` over the robots (a parallel region per step: the nodes must
meet at every step, where the bus model delivers their frames).

The stand-in for a controller kernel is compiled work calibrated to the real kernel's median
step (`bench_controller.run`, robot 2 of the paper scenario, closed loop); what the script
measures is what a per-step fork and join costs against what it saves. Each threading layer
runs in its own process (numba picks one per process). Prints, per layer, the serial and the
parallel time per step and the difference (positive: saved).

Usage: python benchmarks/bench_parallel_nodes.py [--steps 20000] [--threads 2] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r"""
import sys, time
import numpy as np
import numba
from numba import njit, prange

n_work, steps, repeat = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])  # steps 0: calibrate

@njit(nogil=True)
def kernel(x, n):
    s = 0.0
    for i in range(n):
        s += np.sqrt(x[i % x.size] + i)
    return s

@njit(parallel=True)
def parallel(x, n, steps, out):
    for k in range(steps):
        for r in prange(3):
            out[r] += kernel(x, n)

@njit
def serial(x, n, steps, out):
    for k in range(steps):
        for r in range(3):
            out[r] += kernel(x, n)

x = np.random.default_rng(0).random(4096)
if steps == 0:  # the stand-in's iterations per second
    kernel(x, 10)
    t = time.perf_counter()
    for _ in range(200):
        kernel(x, n_work)
    print(n_work * 200 / (time.perf_counter() - t))
    raise SystemExit(0)
out = np.zeros(3)
serial(x, n_work, 10, out)
parallel(x, n_work, 10, out)
rows = []
for _ in range(repeat):
    t = time.perf_counter(); serial(x, n_work, steps, out); s = (time.perf_counter() - t) / steps
    t = time.perf_counter(); parallel(x, n_work, steps, out); p = (time.perf_counter() - t) / steps
    rows.append((s, p))
s = min(r[0] for r in rows); p = min(r[1] for r in rows)
print(numba.threading_layer(), numba.get_num_threads(), s * 1e6, p * 1e6)
"""



def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from bench_controller import run

    run("numba", 50)  # (loads the kernel's cache)
    times, _ = run("numba", 5000)
    kernel_us = statistics.median(times)
    rate = float(subprocess.run([sys.executable, "-c", CHILD, "10000", "0", "1"], capture_output=True, text=True,
                                check=True).stdout)
    n_work = max(1, int(kernel_us * 1e-6 * rate))
    print(f"the real controller step: median {kernel_us:.2f} us (bench_controller, robot 2); the stand-in: "
          f"{n_work} iterations; {args.steps} steps of 3 robots, best of {args.repeat}; load "
          f"{os.getloadavg()[0]:.1f}")
    for layer in ("omp", "tbb", "workqueue"):
        env = {**os.environ, "NUMBA_THREADING_LAYER": layer, "NUMBA_NUM_THREADS": str(args.threads)}
        p = subprocess.run([sys.executable, "-c", CHILD, str(n_work), str(args.steps), str(args.repeat)],
                           capture_output=True, text=True, env=env)
        if p.returncode != 0:
            why = (p.stderr.strip().splitlines() or ["?"])[-1]
            print(f"  {layer:9s} not available here ({why[:100]})")
            continue
        got, threads, s, par = p.stdout.split()
        d = float(s) - float(par)
        print(f"  {got:9s} {threads} threads: serial {float(s):6.2f} us/step, prange over the robots "
              f"{float(par):6.2f} us/step: {abs(d):6.2f} us a step {'saved' if d > 0 else 'lost'}")
    print("  (ideal: two of the three kernels' time on 2 cores, i.e. one kernel's time saved a step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
