"""Reference evaluation: the numba kernel's own (fast._curve_ref) against Python's Trajectory.chained.

Prints, in one run, for the four trajectories of studies/diverse-trajectories:
  * the cost of one reference evaluation: Trajectory.chained (Python, what the kernel was handed
    for every trajectory but the unplaced ellipse) and fast.reference (numba, what the kernel now
    evaluates itself), and their ratio;
  * the lockstep co-simulation of the study's cooperative scenario (4 robots, FMUs, bus) with the
    reference in the kernel and with the Python reference, interleaved (`--repeat` pairs), wall
    time and the ratio.

Usage: python benchmarks/bench_reference.py [--duration 10] [--repeat 2]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from wmr_cosim.controller import fast
from wmr_cosim.cosim.engine import Cosimulation
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "studies" / "diverse-trajectories" / "cooperative.toml"


def per_call(n: int = 20000) -> None:
    sc = load_scenario(SCENARIO)
    out = np.empty(12)
    for rb in sc.robots:
        tr = rb.make_trajectory()
        v = fast.trajectory_vector(tr)
        fast.reference(v, 0.0, out)  # compile / load the cache
        t = np.arange(n) * 0.002
        t0 = time.perf_counter()
        for x in t:
            tr.chained(float(x))
        t1 = time.perf_counter()
        for x in t:
            fast.reference(v, float(x), out)
        t2 = time.perf_counter()
        py, nb = (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6
        print(f"  {rb.name:11s} Python {py:6.1f} us   numba {nb:5.2f} us (one call from Python)   ratio {py / nb:5.1f}")


def run(sc, in_kernel: bool) -> float:
    orig = fast.trajectory_vector
    if not in_kernel:
        fast.trajectory_vector = lambda tr: np.zeros(fast.T_SIZE)
    try:
        with tempfile.TemporaryDirectory() as d:
            with Cosimulation(sc, log_path=Path(d) / "bus.log") as sim:
                sim.run(until_step=1)
                t0 = time.perf_counter()
                sim.run()
                return time.perf_counter() - t0
    finally:
        fast.trajectory_vector = orig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print("one reference evaluation:")
    per_call()
    sc = fit_window(load_scenario(SCENARIO).replace_run(duration=a.duration))
    walls = {True: [], False: []}
    for _ in range(a.repeat):
        for k in (True, False):
            walls[k].append(run(sc, k))
    new, old = min(walls[True]), min(walls[False])
    print(f"co-simulation, {sc.n_robots} robots, {a.duration:g} s (best of {a.repeat}): reference in the kernel "
          f"{new:.2f} s (RTF {a.duration / new:.2f}), Python reference {old:.2f} s (RTF {a.duration / old:.2f}), "
          f"ratio {old / new:.2f}")
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
