"""Reference evaluation: the numba kernel's own (fast._curve_ref) against Python's Trajectory.chained.

Prints, in one run, for the four trajectories of studies/diverse-trajectories:
  * the cost of one reference evaluation: Trajectory.chained (Python, what the kernel was handed
    for every trajectory but the unplaced ellipse) and fast.reference (numba, what the kernel now
    evaluates itself), and their ratio;
  * the lockstep co-simulation of the study's cooperative scenario (4 robots, FMUs, bus), runs
    interleaved (best of `--repeat` each), wall time and ratios: the compiled step
    (`cosim.step.lockstep`, which evaluates the reference in the kernel only: its node refuses a
    trajectory the kernel cannot evaluate), and the Python engine it replaced
    (`tests/oracles/engine.py`, loaded from the tests) with the reference in the kernel and with
    the Python reference (the kernel handed `Trajectory.chained`'s values every step).

Usage: python benchmarks/bench_reference.py [--duration 10] [--repeat 2] [--no-oracle]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from wmr_cosim.controller import fast
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "studies" / "diverse-trajectories" / "cooperative.toml"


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


def oracle_engine():
    """The Python lockstep engine the compiled step replaced (tests/oracles/engine.py)."""
    if str(ROOT / "tests") not in sys.path:
        sys.path.insert(0, str(ROOT / "tests"))
    from oracles.engine import Cosimulation as Oracle

    return Oracle


def run(sc, engine, in_kernel: bool) -> float:
    """Wall s of the steps after the first (JIT cache, FMU warm-up) of `engine` on `sc`;
    `in_kernel=False`: the kernel handed the Python reference (the oracle engine only)."""
    orig = fast.trajectory_vector
    if not in_kernel:
        fast.trajectory_vector = lambda tr: np.zeros(fast.T_SIZE)
    try:
        with tempfile.TemporaryDirectory() as d:
            with engine(sc, log_path=Path(d) / "bus.log") as sim:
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
    ap.add_argument("--no-oracle", action="store_true", help="only the compiled step (not the Python engine)")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print("one reference evaluation:")
    per_call()
    sc = fit_window(load_scenario(SCENARIO).replace_run(duration=a.duration))
    runs = {"compiled step": (Cosimulation, True)}
    if not a.no_oracle:
        Oracle = oracle_engine()
        runs["oracle, reference in the kernel"] = (Oracle, True)
        runs["oracle, Python reference"] = (Oracle, False)
    walls = {k: [] for k in runs}
    for _ in range(a.repeat):
        for k, (engine, in_kernel) in runs.items():
            walls[k].append(run(sc, engine, in_kernel))
    best = {k: min(v) for k, v in walls.items()}
    print(f"co-simulation, {sc.n_robots} robots, {a.duration:g} s, {sc.run.n_steps} steps (best of {a.repeat}):")
    for k, w in best.items():
        print(f"  {k:32s} {w:6.2f} s  {w / sc.run.n_steps * 1e6:7.1f} us/step  RTF {a.duration / w:6.2f}")
    if not a.no_oracle:
        new, old = best["oracle, reference in the kernel"], best["oracle, Python reference"]
        print(f"  oracle: Python reference / reference in the kernel {old / new:.2f}")
        print(f"  oracle, reference in the kernel / compiled step {new / best['compiled step']:.2f}")
        print(f"  oracle, Python reference / compiled step {old / best['compiled step']:.2f}")
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
