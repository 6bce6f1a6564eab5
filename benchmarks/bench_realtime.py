"""Real-time (HIL) mode figures, per lever configuration, at 2 ms and 1 ms (printed, not asserted).

For each configuration of `wmr-cosim run --realtime --rt KEY=VALUE ...` (cosim/hil/rtsetup.py)
and each step size, one run of the paper scenario (3 robots, controllers in their own OS
processes) as a subprocess, and one lockstep run of the same scenario per step size:

  * held: the fraction of robot-steps on a held command (deadline misses / steps), the
    largest over the robots (the issue's target: <= 1 % per robot);
  * jitter p99 (and max) of the step start against its schedule [us] (target <= 500 us);
  * rtt: the command round trip SYNC sent -> own command received, p50/p99 over the robots [us];
  * slips (steps that started more than dt/2 late and re-anchored the schedule), overruns;
  * pos ratio: pos_rms over the last 10 % of the run, real time / lockstep, the largest over
    the robots (target <= 2).

    .venv/bin/python benchmarks/bench_realtime.py [--duration 60] [--dt 0.002 0.001]
        [--configs default relay-main ...] [--skip-pacing]

Run it at normal priority (not under `nice`: the levers include the scheduling class) and
say what else ran (`uptime`); on these 2 shared cores other jobs are the "loaded" case.
The pacing line (PlantLoop alone on a virtual bus, nobody answering) shows what the wall
clock alone holds.
"""
from __future__ import annotations

import argparse
import json
import os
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

# name -> --rt options (the default of `run --realtime` is `default`); each differs from its neighbour in one lever
CONFIGS = {
    "relay-bare": ["transport=relay", "sched=other", "mlock=off", "gc=auto", "spin_us=0", "nodelay=off"],
    "relay-main": ["transport=relay", "sched=other", "mlock=off"],  # main's levers: quiet GC, 0.3 ms spin, NODELAY
    "relay-fifo": ["transport=relay", "sched=fifo"],  # + SCHED_FIFO, mlockall
    "shm-other": ["sched=other", "mlock=off"],  # the shared-memory bus at normal priority
    "default": [],  # shm + SCHED_FIFO + mlockall + quiet GC + 0.3 ms spin tail
    "pin-split": ["pin=split"],
    "gc-auto": ["gc=auto"],
    "spin-0": ["spin_us=0"],
    "spin-100": ["spin_us=100"],
    "busspin-0": ["bus_spin_us=0"],
}


def _load(duration: float, dt: float):
    from wmr_cosim.cosim.cli import _load as cli_load

    over = {"run.dt": dt}
    if dt < 0.002:  # the paper's traffic at 1 ms is 68.5 % worst-case load, over the 50 % design limit
        over["bus.allow_overload"] = True
    return cli_load(str(SCENARIO), duration, False).with_overrides(over)


def last_tenth_rms(t, x, y, xd, yd, t_end: float) -> np.ndarray:
    """pos_rms per robot over the last 10 % of the run [m]."""
    sel = t >= 0.9 * t_end - 1e-9
    return np.sqrt(((x[:, sel] - xd[:, sel]) ** 2 + (y[:, sel] - yd[:, sel]) ** 2).mean(axis=1))


def bench_pacing(duration: float, dt: float) -> None:
    from wmr_cosim.bus.url import open_bus
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _load(duration, dt).with_overrides({"run.realtime": True})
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
    print(f"pacing alone (normal priority), {duration:g} s at dt {dt * 1e3:g} ms: wall {wall / duration:.3f} x, "
          f"slipped {rt['slipped_s']:.3f} s; jitter [us] p50 {j['p50']:.1f} p99 {j['p99']:.1f} max {j['max']:.1f}")


def lockstep(duration: float, dt: float) -> np.ndarray:
    from wmr_cosim.cosim.engine import Cosimulation

    with Cosimulation(_load(duration, dt)) as sim:
        sim.run()
        tr = sim.trace.truncated()
    return last_tenth_rms(tr.t, tr.x, tr.y, tr.xd, tr.yd, duration)


def bench_run(name: str, opts: list[str], duration: float, dt: float, base: Path, lock: np.ndarray) -> dict | None:
    from wmr_cosim.cosim.records.trace import Trace

    tag = f"{name}-{dt * 1e3:g}ms"
    out = base / tag
    scenario = _load(duration, dt).dump_resolved(base / f"{tag}.toml")
    cmd = CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--quiet"]
    for o in opts:
        cmd += ["--rt", o]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration * 3 + 300, cwd=base)
    if proc.returncode not in (0, 1) or not (out / "metrics.json").is_file():  # 1: the run's checks failed
        print(f"{tag:18s} exit {proc.returncode}: {proc.stderr.strip()[-300:]}", flush=True)
        return None
    m = json.loads((out / "metrics.json").read_text())
    rt = m["realtime"]
    tr = Trace.load_npz(out / "trace.npz")
    err = last_tenth_rms(tr.t, tr.x, tr.y, tr.xd, tr.yd, duration)
    held = max(rt["deadline_miss_fraction_by_robot"].values())
    lat = rt["command_latency_us"].values()

    def worst(key: str) -> float:  # a robot that never got a command in time has no latency (None)
        v = [x[key] for x in lat]
        return float("nan") if any(x is None for x in v) else max(v)

    row = {"config": name, "dt_ms": dt * 1e3, "held_max_pct": 100 * held,
           "jitter_p99_us": rt["jitter_us"]["p99"], "jitter_max_us": rt["jitter_us"]["max"],
           "rtt_p50_us": worst("p50"), "rtt_p99_us": worst("p99"), "duration_s": duration,
           "failures": m.get("failures"),
           "slips": rt["slips"], "overruns": rt["overruns"], "pos_ratio": float(np.max(err / lock)),
           "pos_rms_mm": [round(float(e) * 1e3, 2) for e in err], "lock_mm": [round(float(e) * 1e3, 2) for e in lock],
           "frames_lost": rt.get("transport", {}).get("frames_lost")}
    tag = f"{tag} {duration:g}s"
    print(f"{tag:22s} held max {row['held_max_pct']:6.2f} %  jitter p99 {row['jitter_p99_us']:7.0f} us "
          f"(max {row['jitter_max_us']:6.0f})  rtt p50/p99 {row['rtt_p50_us']:5.0f}/{row['rtt_p99_us']:5.0f} us  "
          f"slips {row['slips']:4d}  overruns {row['overruns']:4d}  pos ratio {row['pos_ratio']:.2f} "
          f"(rt {row['pos_rms_mm']} mm, lockstep {row['lock_mm']} mm)", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="the default configuration's run [s]")
    ap.add_argument("--lever-duration", type=float, default=None,
                    help="the other configurations' runs [s] (default: --duration)")
    ap.add_argument("--dt", type=float, nargs="+", default=[0.002, 0.001])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--pacing-duration", type=float, default=2.0)
    ap.add_argument("--skip-pacing", action="store_true")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args()
    print(f"uptime: {os.popen('uptime').read().strip()}; nice {os.nice(0)}; {os.cpu_count()} CPUs", flush=True)
    rows = []
    for dt in args.dt:
        if not args.skip_pacing:
            bench_pacing(args.pacing_duration, dt)
        t = time.perf_counter()
        lock = lockstep(args.duration, dt)
        print(f"lockstep {args.duration:g} s at dt {dt * 1e3:g} ms: pos_rms last 10 % {np.round(lock * 1e3, 2)} mm "
              f"({time.perf_counter() - t:.0f} s)", flush=True)
        locks = {}
        with tempfile.TemporaryDirectory() as d:
            for name in args.configs:
                dur = args.duration if name == "default" or args.lever_duration is None else args.lever_duration
                lk = lock if dur == args.duration else locks.setdefault(dur, lockstep(dur, dt))
                row = bench_run(name, CONFIGS[name], dur, dt, Path(d), lk)
                if row is not None:
                    rows.append(row)
    print(f"uptime: {os.popen('uptime').read().strip()}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
