"""What parallel nodes would give the compiled step: three robots' kernels per step, one after
the other, against two ways of running them on two threads that meet at every step (where the
bus model delivers the nodes' frames):

  * numba ``prange`` over the robots: a parallel region, fork and join, per step (each threading
    layer in its own process: numba picks one per process);
  * two threads that stay in a compiled loop and meet at a spin barrier (an atomic counter):
    robots 1 and 2 on one thread, robot 3 on the other, the best case of a persistent design.
    The second thread spins on its core between steps: it takes the whole core.

The stand-in for a controller kernel is compiled work calibrated to the real kernel's median
step (`bench_controller.run`, robot 2 of the paper scenario, closed loop); what the script
measures is what meeting at every step costs against what running side by side saves. Prints,
per variant, the serial and the parallel time per step and the difference.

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
import sys, threading, time
import numpy as np
import numba
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

mode, n_work, steps, repeat = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])

@njit(nogil=True)
def kernel(x, n):
    s = 0.0
    for i in range(n):
        s += np.sqrt(x[i % x.size] + i)
    return s

@njit
def serial(x, n, steps, out):
    for k in range(steps):
        for r in range(3):
            out[r, 0] += kernel(x, n)

x = np.random.default_rng(0).random(4096)
out = np.zeros((3, 8))  # a cache line per robot
if mode == "calibrate":  # the stand-in's iterations per second
    kernel(x, 10)
    t = time.perf_counter()
    for _ in range(200):
        kernel(x, n_work)
    print(n_work * 200 / (time.perf_counter() - t))
    raise SystemExit(0)

if mode == "prange":
    @njit(parallel=True)
    def parallel(x, n, steps, out):
        for k in range(steps):
            for r in prange(3):
                out[r, 0] += kernel(x, n)

    def run_parallel(steps):
        parallel(x, n_work, steps, out)
    label = numba.threading_layer.__name__  # (replaced after the first call)
else:
    def _ptr(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])

    @intrinsic
    def atomic_add(typingctx, arr, idx, val):
        def cg(context, builder, sig, args):
            return builder.atomic_rmw("add", _ptr(context, builder, sig, args), args[2], "seq_cst")
        return types.int64(arr, idx, val), cg

    @intrinsic
    def atomic_load(typingctx, arr, idx):
        def cg(context, builder, sig, args):
            return builder.load_atomic(_ptr(context, builder, sig, args), "seq_cst", 8)
        return types.int64(arr, idx), cg

    @njit(nogil=True)
    def worker(x, n, steps, out, c, which, base):
        for k in range(steps):
            if which == 0:
                out[0, 0] += kernel(x, n)
                out[1, 0] += kernel(x, n)
            else:
                out[2, 0] += kernel(x, n)
            atomic_add(c, 0, 1)
            target = base + 2 * (k + 1)
            while atomic_load(c, 0) < target:
                pass

    c = np.zeros(8, np.int64)

    def run_parallel(steps):
        base = int(c[0])  # (both threads count from here: read before either starts)
        th = threading.Thread(target=worker, args=(x, n_work, steps, out, c, 1, base))
        th.start()
        worker(x, n_work, steps, out, c, 0, base)
        th.join()
    label = "barrier"

serial(x, n_work, 10, out)
run_parallel(10)
if mode == "prange":
    label = numba.threading_layer()
rows = []
for _ in range(repeat):
    t = time.perf_counter(); serial(x, n_work, steps, out); s = (time.perf_counter() - t) / steps
    t = time.perf_counter(); run_parallel(steps); p = (time.perf_counter() - t) / steps
    rows.append((s, p))
s = min(r[0] for r in rows); p = min(r[1] for r in rows)
print(label, numba.get_num_threads() if mode == "prange" else 2, s * 1e6, p * 1e6)
"""


def _child(args: list[str], env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, env=env)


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
    cal = _child(["calibrate", "10000", "0", "1"])
    if cal.returncode != 0:
        print(cal.stderr, file=sys.stderr)
        return 1
    n_work = max(1, int(kernel_us * 1e-6 * float(cal.stdout)))
    print(f"the real controller step: median {kernel_us:.2f} us (bench_controller, robot 2); the stand-in: "
          f"{n_work} iterations; {args.steps} steps of 3 robots, best of {args.repeat}; load "
          f"{os.getloadavg()[0]:.1f}")
    rest = [str(n_work), str(args.steps), str(args.repeat)]
    variants = [(f"prange, {layer} layer", ["prange", *rest],
                 {**os.environ, "NUMBA_THREADING_LAYER": layer, "NUMBA_NUM_THREADS": str(args.threads)})
                for layer in ("omp", "tbb", "workqueue")]
    variants.append(("two threads, spin barrier", ["barrier", *rest], None))
    for name, argv, env in variants:
        p = _child(argv, env)
        if p.returncode != 0:
            why = (p.stderr.strip().splitlines() or ["?"])[-1]
            print(f"  {name:26s} not available here ({why[:100]})")
            continue
        _, threads, s, par = p.stdout.split()
        d = float(s) - float(par)
        print(f"  {name:26s} {threads} threads: serial {float(s):6.2f} us/step, parallel {float(par):6.2f} us/step: "
              f"{abs(d):6.2f} us a step {'saved' if d > 0 else 'lost'}")
    print("  (the ideal on 2 cores: one of the three kernels' time saved a step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
