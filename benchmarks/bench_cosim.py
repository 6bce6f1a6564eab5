"""Co-simulation speed against the monolithic loop of the same closed loop (issue 16).

Prints, in one run (each figure the best of --repeat runs, the runs interleaved so that the
load of a shared machine hits all of them alike):
  * the monolithic loop (`benchmarks/monolithic.py`: the same 3 robots, controller kernels,
    2 ms control step and plant equations, RK4 with the FMU's substep; no bus, no log), as one
    numba function ("njit", the cost floor) and as a Python loop over compiled kernels
    ("python", what a hand-written script does), and that Python loop with the FMUs as plants
    ("fmu": the floor of any Python master stepping these FMUs, the bus costing nothing);
  * the lockstep co-simulation (3 WMRPlant FMUs, 3 controller nodes, modelled CAN FD
    arbitration and latency, every frame delivered and written to the candump log, the trace)
    with the direct transport (the default) and with the python-can transport (the reference
    path through python-can's virtual bus);
  * the ratios co-simulation / monolithic (target of issue 16: <= 1.0), and "fmu" / "njit" and
    "fmu" / "python": what stepping the FMUs through fmpy alone costs against those targets.
With --process, also whole processes as a user runs them (start-up and run files included):
`wmr-cosim run SCENARIO --duration D` against `python benchmarks/monolithic.py --duration D`.

Usage: python benchmarks/bench_cosim.py [--duration 60] [--repeat 1] [--h-max S] [--log bus.log.gz]
       [--process] [--no-python-can]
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
import monolithic  # noqa: E402

from wmr_cosim.cosim.engine import Cosimulation  # noqa: E402
from wmr_cosim.cosim.run import fit_window  # noqa: E402
from wmr_cosim.cosim.scenario import load_scenario  # noqa: E402

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper-cooperative.toml"


def run_cosim(sc, transport: str, log: str | None) -> float:
    with tempfile.TemporaryDirectory() as d:
        with Cosimulation(sc, log_path=Path(d) / log if log else None, transport=transport) as sim:
            sim.run(until_step=1)  # JIT cache load, FMU warm-up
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
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--h-max", type=float, default=None, help="plant solver step for all runs (default: the scenario's)")
    ap.add_argument("--log", default="bus.log", help="log file name (format by suffix; '' = no log)")
    ap.add_argument("--process", action="store_true", help="also time whole processes (wmr-cosim run vs monolithic.py)")
    ap.add_argument("--no-python-can", action="store_true", help="skip the python-can transport")
    args = ap.parse_args()
    sc = with_h_max(fit_window(load_scenario(SCENARIO).replace_run(duration=args.duration)), args.h_max)
    T, n = sc.run.duration, sc.run.n_steps
    h = sc.robots[0].plant.h_max
    names = ["monolithic njit", "monolithic python", "monolithic fmu", "cosim direct"] + ([] if args.no_python_can else ["cosim python-can"])
    best = {k: float("inf") for k in names}
    for _ in range(args.repeat):
        best["monolithic njit"] = min(best["monolithic njit"], monolithic.run(sc, "njit")[0])
        best["monolithic python"] = min(best["monolithic python"], monolithic.run(sc, "python")[0])
        best["monolithic fmu"] = min(best["monolithic fmu"], monolithic.run(sc, "fmu")[0])
        best["cosim direct"] = min(best["cosim direct"], run_cosim(sc, "direct", args.log or None))
        if not args.no_python_can:
            best["cosim python-can"] = min(best["cosim python-can"], run_cosim(sc, "python-can", args.log or None))
    print(f"scenario {sc.run.name}: {T:g} s simulated, {n} steps of {sc.run.dt * 1e3:g} ms, {sc.n_robots} robots, "
          f"plant RK4 h_max {h:g} s ({max(1, round(sc.run.dt / h))} substeps), log {args.log or 'none'}, "
          f"best of {args.repeat}; load {os.getloadavg()[0]:.1f}")
    for k in names:
        print(f"  {k:18s} wall {best[k]:7.3f} s  {best[k] / n * 1e6:7.1f} us/step  rtf {T / best[k]:7.1f}")
    for m in names[:2]:
        print(f"  monolithic fmu / {m}: {best['monolithic fmu'] / best[m]:5.2f}   (no transport can take a "
              f"co-simulation of these FMUs below this)")
    for c in names[3:]:
        for m in names[:2]:
            print(f"  {c} / {m}: {best[c] / best[m]:5.2f}   (target <= 1.0)")
    if not args.no_python_can:
        print(f"  cosim python-can / cosim direct: {best['cosim python-can'] / best['cosim direct']:5.2f}")
    if args.process:
        with tempfile.TemporaryDirectory() as d:
            exe = str(Path(sys.executable).with_name("wmr-cosim"))
            cos = min(process_time([exe, "run", str(SCENARIO), "--out", f"{d}/run", "--duration", str(T), "--quiet"])
                      for _ in range(args.repeat))
            mono = min(process_time([sys.executable, str(Path(__file__).with_name("monolithic.py")),
                                     "--duration", str(T), "--loop", "python"]) for _ in range(args.repeat))
            print(f"  whole process: wmr-cosim run {cos:6.2f} s, monolithic.py (python loop) {mono:6.2f} s, "
                  f"ratio {cos / mono:5.2f}")


if __name__ == "__main__":
    main()
