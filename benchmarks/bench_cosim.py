"""Co-simulation speed: the cooperative paper scenario with FMUs and every frame through the bus.

Prints, in one run:
  * the lockstep co-simulation (3 WMRPlant FMUs, 3 controller nodes, python-can virtual bus,
    modelled CAN FD arbitration, candump log, trace recording): wall time and real-time factor;
  * the direct loop (same controllers called directly, Python plant reference, no FMU, no bus)
    twice: with the plant's own solver step (h_max of the scenario: the same numerics as the
    FMU) and with one RK4 step per control period (the cheapest plant: close to pure
    controller cost);
  * the overhead ratios co-simulation / direct loop.
Targets (issue 5): real-time factor >= 10, overhead ratio <= 2.

Usage: python benchmarks/bench_cosim.py [--duration 60] [--no-log]
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from wmr_cosim.cosim.direct import direct_closed_loop
from wmr_cosim.cosim.engine import Cosimulation
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper-cooperative.toml"


def run_cosim(sc, log: bool) -> float:
    with tempfile.TemporaryDirectory() as d:
        with Cosimulation(sc, log_path=Path(d) / "bus.log" if log else None) as sim:
            sim.run(until_step=1)  # JIT cache load, FMU warm-up
            t0 = time.perf_counter()
            sim.run()
            return time.perf_counter() - t0


def run_direct(sc, h_max: float) -> float:
    rb = sc.robots
    plant = dataclasses.replace(rb[0].plant, h_max=h_max)
    args = (sc.controller, [r.make_trajectory() for r in rb], [r.x0 for r in rb], sc.graph, sc.run.dt)
    exchange = max(1, int(round(sc.bus.weight_period / sc.run.dt)))
    direct_closed_loop(*args, 2 * sc.run.dt, plant=plant)  # warm-up
    t0 = time.perf_counter()
    direct_closed_loop(*args, sc.run.duration, plant=plant, exchange_every=exchange)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--no-log", action="store_true", help="do not write the candump log")
    args = ap.parse_args()
    sc = fit_window(load_scenario(SCENARIO).replace_run(duration=args.duration))
    T = sc.run.duration
    steps = sc.run.n_steps
    w_cos = run_cosim(sc, log=not args.no_log)
    w_same = run_direct(sc, sc.robots[0].plant.h_max)
    w_cheap = run_direct(sc, sc.run.dt)
    print(f"scenario {sc.run.name}: {T:g} s simulated, {steps} steps of {sc.run.dt * 1e3:g} ms, "
          f"{sc.n_robots} robots, bus {sc.bus.nominal_bitrate / 1e6:g}M/{sc.bus.data_bitrate / 1e6:g}M, "
          f"weights {sc.bus.weight_encoding} every {sc.bus.weight_period:g} s")
    print(f"co-simulation (FMUs + bus{' + candump log' if not args.no_log else ''}): wall {w_cos:7.2f} s, "
          f"rtf {T / w_cos:6.2f}, {w_cos / steps * 1e6:6.1f} us/step")
    print(f"direct loop, plant h_max = {sc.robots[0].plant.h_max:g} s (same numerics): wall {w_same:7.2f} s, "
          f"rtf {T / w_same:6.2f}, {w_same / steps * 1e6:6.1f} us/step")
    print(f"direct loop, plant h_max = dt (cheapest plant):        wall {w_cheap:7.2f} s, "
          f"rtf {T / w_cheap:6.2f}, {w_cheap / steps * 1e6:6.1f} us/step")
    print(f"overhead ratio co-sim / direct(same numerics) = {w_cos / w_same:5.2f}; "
          f"co-sim / direct(cheapest plant) = {w_cos / w_cheap:5.2f}   (target <= 2)")
    print(f"real-time factor target >= 10: {'MET' if T / w_cos >= 10 else 'MISSED'} ({T / w_cos:.1f})")


if __name__ == "__main__":
    main()
