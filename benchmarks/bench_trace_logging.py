"""What the trace-review records cost: the bus series in the step loop, and the recording.

Runs the cooperative paper scenario (lockstep, the scenario's bus log on) and prints,
alternating runs with and without the bus series (best of N each, noise on this machine
about +-10 %):
  * the step loop's wall time (and process CPU time) of the compiled co-simulation
    (`cosim.step.lockstep`) with the bus series (the bus model's observation row per delivery,
    each record window's latency/arbitration percentiles, bus load, backlog and weight-exchange
    rows) and without them (the sampler's bus switch off before the run: no windows, no
    exchange rows, and the observation rows stop once their buffer is full, dropped and
    counted), and the difference as a share. The compiled step keeps its other records (the
    bridge's deadline episodes, the nodes' weight logs and events) in both: they are rows of
    its arrays, written where they happen, with no hook to detach;
  * the time to build the bus series and event logs after the run (`Sampler.fault_series`:
    weight-exchange rows, deadline episodes);
  * the time to write trace.rrd with and without the bus series, logs and /about documents,
    and the sizes of both recordings and of the bus log;
  * everything the recording costs (step-loop difference + building + write_rrd with
    everything) as a share of the run's wall time: the logging budget is 10 %.

Usage: python benchmarks/bench_trace_logging.py [--duration 20] [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from wmr_cosim.cosim.records.recorder import write_rrd
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.step.sampler import S_BUS

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper-cooperative.toml"


def one_run(sc, bus_series: bool, d: Path):
    log = d / (sc.bus.log or "bus.log")
    with Cosimulation(sc, log_path=log) as sim:
        s = sim.system
        if not bus_series:
            s.SR.iv[S_BUS] = 0  # the compiled sampler's bus series off (the chunk reads this array)
        sim.run(until_step=1)  # JIT cache load, FMU warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        sim.run()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        t0 = time.perf_counter()
        extras = s.sampler.fault_series()
        build = time.perf_counter() - t0
        trace = s.sampler.trace.truncated()
        events = sim.all_events()
    return (wall, cpu), build, trace, extras, events, log.stat().st_size


def time_rrd(trace, path: Path, **kw) -> float:
    t0 = time.perf_counter()
    write_rrd(trace, path, **kw)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sc = fit_window(load_scenario(SCENARIO).replace_run(duration=args.duration))
    toml = sc.to_toml()
    with_bus, without, builds = [], [], []
    rrd_plain, rrd_all = [], []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for _ in range(args.repeat):
            w0, _, trace, _, events, _ = one_run(sc, False, d)
            without.append(w0)
            w1, b1, trace, extras, events, log_size = one_run(sc, True, d)
            with_bus.append(w1)
            builds.append(b1)
            rrd_plain.append(time_rrd(trace, d / "plain.rrd", events=events or None))
            rrd_all.append(time_rrd(trace, d / "all.rrd", extra_scalars=extras, events=events or None,
                                    scenario_toml=toml, metrics={"placeholder": 1}))
        size_plain, size_all = (d / "plain.rrd").stat().st_size, (d / "all.rrd").stat().st_size
    (w0, c0), (w1, c1), b1 = min(without), min(with_bus), min(builds)
    r0, r1 = min(rrd_plain), min(rrd_all)
    run_wall = w1 + b1 + r1
    rows = {k: len(v.texts) for k, v in extras.items() if hasattr(v, "texts")}
    print(f"cooperative scenario, {args.duration:g} s simulated, best of {args.repeat}")
    print(f"step loop without bus series {w0:.2f} s, with {w1:.2f} s: {100 * (w1 - w0) / w0:+.1f} % "
          f"(process CPU time {c0:.2f} s, {c1:.2f} s: {100 * (c1 - c0) / c0:+.1f} %; less disturbed by other load)")
    print(f"building the bus series and event logs {b1:.3f} s (rows: {rows})")
    print(f"write_rrd without bus series/logs/about {r0:.2f} s ({size_plain / 1e6:.1f} MB), "
          f"with {r1:.2f} s ({size_all / 1e6:.1f} MB); bus log {sc.bus.log or 'bus.log'} {log_size / 1e6:.1f} MB")
    print(f"recording cost, share of run wall time (step loop + building + write_rrd = {run_wall:.2f} s): "
          f"bus series in the loop {100 * max(0.0, w1 - w0) / run_wall:.1f} %, "
          f"building {100 * b1 / run_wall:.1f} %, write_rrd {100 * r1 / run_wall:.1f} %, "
          f"total {100 * (max(0.0, w1 - w0) + b1 + r1) / run_wall:.1f} % (budget 10 %)")


if __name__ == "__main__":
    main()
