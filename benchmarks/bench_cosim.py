"""Co-simulation speed against the monolithic loop of the same closed loop (issue 16).

Prints, in one run (each figure the best of --repeat runs, the runs interleaved so that the
load of a shared machine hits all of them alike), for 20 s of paper-cooperative by default:
  * the compiled lockstep co-simulation (`cosim.step.lockstep.Cosimulation`: 3 WMRPlant FMUs
    stepped by address, 3 controller nodes, modelled CAN FD arbitration and latency, every frame
    delivered and written to the log, the trace), in us per step;
  * the monolithic loop (`benchmarks/monolithic.py`: the same 3 robots, controller kernels,
    2 ms control step and plant, integrated as the FMU integrates it, stick-slip friction
    included; no bus, no log) as one numba function ("njit", the cost floor), as a Python loop
    over compiled kernels ("python", what a hand-written script does), and that Python loop with
    the FMUs as plants ("fmu": the floor of any Python master stepping these FMUs through
    ctypes, the bus costing nothing);
  * the compiled step with parallel nodes (`cosim.step.parallel`: a second thread runs the
    controller steps while the step goes on; it holds a second core);
  * the ratios compiled / monolithic (target of issue 16: <= 1.0) and fmu / njit, fmu / python.
With --oracle direct (and/or --oracle python-can), also the Python lockstep engine the compiled
step replaced (`tests/oracles/engine.py`, kept for the tests) with that transport, and its ratio
to the compiled step. With --process, also whole processes as a user runs them (start-up and run
files included): `wmr-cosim run SCENARIO --duration D` against `python benchmarks/monolithic.py
--duration D --loop python`.

Usage: python benchmarks/bench_cosim.py [--duration 20] [--repeat 1] [--h-max S] [--log bus.log.gz]
       [--oracle direct|python-can ...] [--process]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import monolithic  # noqa: E402  (imported by name: numba's cache records the module)

from wmr_cosim.cosim.run import fit_window  # noqa: E402
from wmr_cosim.cosim.scenario import load_scenario  # noqa: E402
from wmr_cosim.cosim.step.lockstep import Cosimulation  # noqa: E402

SCENARIO = HERE.parent / "scenarios" / "paper-cooperative.toml"


def run_compiled(sc, log: str | None, parallel_nodes: bool = False) -> float:
    """Wall s of the compiled co-simulation's steps after the first (JIT cache, FMU warm-up)."""
    with tempfile.TemporaryDirectory() as d:
        with Cosimulation(sc, log_path=Path(d) / log if log else None, parallel_nodes=parallel_nodes) as sim:
            sim.run(until_step=1)
            t0 = time.perf_counter()
            sim.run()
            return time.perf_counter() - t0


def run_oracle(sc, transport: str, log: str | None) -> float:
    """The same for the Python engine of tests/oracles (the engine the compiled step replaced)."""
    if str(HERE.parent / "tests") not in sys.path:
        sys.path.insert(0, str(HERE.parent / "tests"))
    from oracles.engine import Cosimulation as Oracle

    with tempfile.TemporaryDirectory() as d:
        with Oracle(sc, log_path=Path(d) / log if log else None, transport=transport) as sim:
            sim.run(until_step=1)
            t0 = time.perf_counter()
            sim.run()
            return time.perf_counter() - t0


def with_h_max(sc, h_max: float | None):
    if h_max is None:
        return sc
    robots = tuple(replace(rb, plant=replace(rb.plant, h_max=h_max)) for rb in sc.robots)
    return replace(sc, robots=robots)


def process_time(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--h-max", type=float, default=None, help="plant solver step for all runs (default: the scenario's)")
    ap.add_argument("--log", default="bus.log", help="log file name (format by suffix; '' = no log)")
    ap.add_argument("--oracle", action="append", choices=("direct", "python-can"), default=[],
                    help="also time the Python engine of tests/oracles with this transport (repeatable)")
    ap.add_argument("--process", action="store_true", help="also time whole processes (wmr-cosim run vs monolithic.py)")
    args = ap.parse_args()
    sc = with_h_max(fit_window(load_scenario(SCENARIO).replace_run(duration=args.duration)), args.h_max)
    T, n = sc.run.duration, sc.run.n_steps
    h = sc.robots[0].plant.h_max
    log = args.log or None
    runs = {"compiled step": lambda: run_compiled(sc, log),
            "parallel nodes": lambda: run_compiled(sc, log, True),
            "monolithic njit": lambda: monolithic.run(sc, "njit")[0],
            "monolithic python": lambda: monolithic.run(sc, "python")[0],
            "monolithic fmu": lambda: monolithic.run(sc, "fmu")[0]}
    for tr in args.oracle:
        runs[f"oracle {tr}"] = lambda tr=tr: run_oracle(sc, tr, log)
    best = {k: float("inf") for k in runs}
    for _ in range(args.repeat):
        for k, fn in runs.items():
            best[k] = min(best[k], fn())
    us = {k: best[k] / n * 1e6 for k in best}
    print(f"scenario {sc.run.name}: {T:g} s simulated, {n} steps of {sc.run.dt * 1e3:g} ms, {sc.n_robots} robots, "
          f"plant RK4 h_max {h:g} s ({max(1, round(sc.run.dt / h))} substeps), log {args.log or 'none'}, "
          f"best of {args.repeat}; load {os.getloadavg()[0]:.1f}")
    for k in runs:
        print(f"  {k:18s} wall {best[k]:7.3f} s  {us[k]:7.1f} us/step  rtf {T / best[k]:7.1f}")
    for m in ("monolithic njit", "monolithic python"):
        print(f"  compiled step / {m}: {best['compiled step'] / best[m]:5.2f}   (target <= 1.0)")
    print(f"  parallel nodes / monolithic njit: {best['parallel nodes'] / best['monolithic njit']:5.2f}   (the step "
          "with a second thread for the controller steps: it holds a second core)")
    for m in ("monolithic njit", "monolithic python"):
        print(f"  monolithic fmu / {m}: {best['monolithic fmu'] / best[m]:5.2f}   (a Python master stepping "
              "these FMUs through ctypes, the bus costing nothing)")
    for tr in args.oracle:
        print(f"  oracle {tr} / compiled step: {best[f'oracle {tr}'] / best['compiled step']:5.2f}")
    if args.process:
        with tempfile.TemporaryDirectory() as d:
            exe = str(Path(sys.executable).with_name("wmr-cosim"))
            cos = min(process_time([exe, "run", str(SCENARIO), "--out", f"{d}/run", "--duration", str(T), "--quiet"])
                      for _ in range(args.repeat))
            mono = min(process_time([sys.executable, str(HERE / "monolithic.py"),
                                     "--duration", str(T), "--loop", "python"]) for _ in range(args.repeat))
            print(f"  whole process: wmr-cosim run {cos:6.2f} s, monolithic.py (python loop) {mono:6.2f} s, "
                  f"ratio {cos / mono:5.2f}")


if __name__ == "__main__":
    main()
