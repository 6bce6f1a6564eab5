"""Real-time (HIL) mode figures that depend on the machine's load, printed (not asserted):

  * pacing without controllers (PlantLoop on a virtual bus, nobody answers): wall time of the
    loop against the simulated duration, slip, step-start jitter p50/p90/p99/max;
  * `wmr-cosim run --realtime` (controllers in their own processes over python-can-remote, the
    paper scenario at dt = 5 ms, as tests/test_realtime.py runs it): deadline misses per robot
    (count and fraction of the steps), command latency p50/p99, slip, jitter, and the tracking
    error of the last second against the reference, real time vs a lockstep run of the same
    scenario.

    .venv/bin/python benchmarks/bench_realtime.py [--runs 3] [--duration 3] [--dt 0.005] [--skip-pacing]

These are the figures the tests used to assert (jitter p50 < 100 us, misses < 10 % of the steps,
latency p50 < one step, slip < 40 % of the run, pacing wall <= 1.5 x the duration, real time
within 6 mm of lockstep); the tests now keep only bounds a loaded 2-core machine holds every time.
To see the loaded figures, run it with the other core busy (`python -c 'while True: pass' &`).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]


def _load(duration: float, realtime: bool, dt: float | None = None):
    from wmr_cosim.cosim.cli import _load as cli_load

    sc = cli_load(str(SCENARIO), duration, realtime)
    return sc.with_overrides({"run.dt": dt}) if dt else sc


def _last_second_rms(t, x, y, xd, yd, t_end: float) -> np.ndarray:
    sel = t >= t_end - 1.0 - 1e-9
    return np.sqrt(((x[:, sel] - xd[:, sel]) ** 2 + (y[:, sel] - yd[:, sel]) ** 2).mean(axis=1))


def bench_pacing(duration: float) -> None:
    from wmr_cosim.bus.url import open_bus
    from wmr_cosim.cosim.realtime import PlantLoop

    sc = _load(duration, True)
    url = f"virtual://bench-pace-{uuid.uuid4().hex[:8]}"
    bus = open_bus(url)
    loop = PlantLoop(sc, bus, bus_url=url)
    try:
        t0 = time.perf_counter()
        loop.run()
        wall = time.perf_counter() - t0
        rt = loop.metrics()["realtime"]
    finally:
        loop.close()
        bus.shutdown()
    j = rt["jitter_us"]
    print(f"pacing, no controllers, {duration:g} s at dt {sc.run.dt * 1e3:g} ms: wall {wall:.3f} s "
          f"({wall / duration:.3f} x), slipped {rt['slipped_s']:.3f} s; jitter [us] p50 {j['p50']:.1f} "
          f"p90 {j['p90']:.1f} p99 {j['p99']:.1f} max {j['max']:.1f}")


def bench_run(duration: float, dt: float, base: Path, k: int, lock_err: np.ndarray) -> None:
    from wmr_cosim.cosim.records.trace import Trace

    out = base / f"run{k}"
    scenario = _load(duration, False, dt).dump_resolved(base / f"scenario{k}.toml")
    t0 = time.perf_counter()
    proc = subprocess.run(CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=300, cwd=base)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        print(f"run {k}: exit {proc.returncode}: {proc.stderr.strip()[-400:]}")
        return
    m = json.loads((out / "metrics.json").read_text())
    rt = m["realtime"]
    steps = rt["steps"]
    tr = Trace.load_npz(out / "trace.npz")
    err = _last_second_rms(tr.t, tr.x, tr.y, tr.xd, tr.yd, duration)
    miss = ", ".join(f"{n} {v} ({100 * v / steps:.1f} %)" for n, v in rt["deadline_misses_by_robot"].items())
    lat = ", ".join(f"{n} {v['p50']:.0f}/{v['p99']:.0f}" for n, v in rt["command_latency_us"].items())
    j = rt["jitter_us"]
    print(f"run {k}: wall {wall:.1f} s (process), loop {rt['loop_wall_s']:.3f} s, slipped {rt['slipped_s']:.3f} s "
          f"({100 * rt['slipped_s'] / duration:.0f} % of the run), rtf {rt['rtf']:.2f}")
    print(f"  deadline misses: {miss}")
    print(f"  command latency p50/p99 [us]: {lat} (one step = {dt * 1e6:.0f} us)")
    print(f"  jitter [us] p50 {j['p50']:.1f} p90 {j['p90']:.1f} p99 {j['p99']:.1f} max {j['max']:.1f}")
    print(f"  last-second tracking error [mm]: real time {np.round(err * 1e3, 2)}, lockstep "
          f"{np.round(lock_err * 1e3, 2)}, |difference| {np.round(np.abs(err - lock_err) * 1e3, 2)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--pacing-duration", type=float, default=1.5)
    ap.add_argument("--skip-pacing", action="store_true")
    args = ap.parse_args()
    if not args.skip_pacing:
        bench_pacing(args.pacing_duration)
    if args.runs <= 0:
        return 0
    from wmr_cosim.cosim.engine import Cosimulation

    with Cosimulation(_load(args.duration, False, args.dt)) as sim:
        sim.run()
        lock = sim.trace.truncated()
    lock_err = _last_second_rms(lock.t, lock.x, lock.y, lock.xd, lock.yd, args.duration)
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.runs):
            bench_run(args.duration, args.dt, Path(d), k, lock_err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
