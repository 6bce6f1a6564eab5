"""Real-time (HIL) mode figures, per lever configuration, at 2 ms and 1 ms (printed, not asserted);
and two-terminal mode over the python-can-remote relay (``--relay-two-terminal N``).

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
    .venv/bin/python benchmarks/bench_realtime.py --relay-two-terminal 5 --dt 0.005 0.01 --duration 20 [--kill 2]

``--relay-two-terminal N``: N runs per step size as a user starts them by hand: ``python -m
can_remote`` (the relay), ``wmr-cosim plant --bus remote://...`` and one ``wmr-cosim controller``
per robot, all processes at normal priority; robot ``--kill``'s controller SIGKILLed half-way
through the steps (``--kill 0``: none). Per run: the exit code, each robot's held fraction (and
per second), pos_rms over the last 10 % against lockstep, the command round trip p50, slips.
These figures set `cosim.hil.common.RELAY_MIN_DT` and `RELAY_HELD_LIMIT`.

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
    from wmr_cosim.cosim.commands import _load as cli_load

    over = {"run.dt": dt, "run.record_period": max(dt, 0.01)}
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
    from wmr_cosim.cosim.step.lockstep import Cosimulation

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


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _held_by_second(out: Path, duration: float, dt: float) -> list[list[float]] | None:
    """Per robot, the percentage of each second's steps on a held command, from the recording's
    /extra/realtime_deadline_misses series (each robot's misses so far, one value per robot)."""
    try:
        from rerun.chunk import RrdReader

        store = RrdReader(str(out / "trace.rrd")).stream().filter(
            content="/extra/realtime_deadline_misses/**", components="Scalars:scalars").collect()
        ts, vals = [], []
        for ch in store.stream().to_chunks():
            rb = ch.to_record_batch()
            cols = {n: rb.column(i) for i, n in enumerate(rb.schema.names)}
            tcol = next(c for n, c in cols.items() if "sim_time" in n)
            vcol = next(c for n, c in cols.items() if n.endswith("scalars") or "Scalars" in n)
            ts.extend(t.total_seconds() if hasattr(t, "total_seconds") else int(getattr(t, "value", t)) * 1e-9
                      for t in tcol.to_pylist())
            vals.extend(list(x) if isinstance(x, list) else [x] for x in vcol.to_pylist())
    except Exception:  # noqa: BLE001 - figures only
        return None
    if not ts:
        return None
    order = np.argsort(ts, kind="stable")
    t = np.asarray(ts)[order]
    v = np.asarray([vals[i] for i in order], dtype=float)
    per_s = round(1.0 / dt)
    grid = np.arange(int(duration) + 1, dtype=float)
    return [[round(100 * float(x) / per_s, 1) for x in np.diff(np.interp(grid, t, v[:, r]))] for r in range(v.shape[1])]


def bench_relay_two_terminal(duration: float, dt: float, base: Path, lock: np.ndarray, kill: int | None,
                             rep: int) -> dict | None:
    """Two-terminal mode over python-can-remote, as a user runs it: the relay (`python -m can_remote`),
    `wmr-cosim plant --bus remote://...` and one `wmr-cosim controller` per robot, each its own process
    at normal priority; robot `kill`'s controller (1-based) SIGKILLed half-way through the steps.
    Held fraction per robot, pos_rms of the last 10 % per robot against lockstep, the exit code."""
    import signal

    from wmr_cosim.cosim.records.trace import Trace

    tag = f"relay2t-{dt * 1e3:g}ms-{rep}"
    port = _free_port()
    url = f"remote://127.0.0.1:{port}"
    scenario = _load(duration, dt).dump_resolved(base / f"{tag}.toml")
    env = {**os.environ, "WMR_RT": "transport=relay"}
    relay = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"wmr-{uuid.uuid4().hex[:8]}",
                              "--fd", "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    procs = []
    try:
        import socket

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        out = base / tag
        plant = subprocess.Popen(CLI + ["plant", "--scenario", str(scenario), "--bus", url, "--wait", "120",
                                        "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=env, cwd=base)
        ctrls = [subprocess.Popen(CLI + ["controller", "--scenario", str(scenario), "--robot", str(r + 1), "--bus", url,
                                         "--idle-timeout", "20"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=env, cwd=base) for r in range(3)]
        procs = [plant, *ctrls]
        if kill is not None:  # half-way through the steps: the plant side's progress line says they began
            t_start = None
            while t_start is None and plant.poll() is None:
                line = plant.stderr.readline()
                if "present after" in line:
                    t_start = time.monotonic()
            time.sleep(max(0.0, duration / 2))
            ctrls[kill - 1].send_signal(signal.SIGKILL)
        _, err = plant.communicate(timeout=duration * 4 + 300)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        relay.kill()
        relay.wait()
    if not (out / "metrics.json").is_file():
        print(f"{tag:22s} exit {plant.returncode}: {err.strip()[-300:]}", flush=True)
        return None
    m = json.loads((out / "metrics.json").read_text())
    rt = m["realtime"]
    tr = Trace.load_npz(out / "trace.npz")
    e = last_tenth_rms(tr.t, tr.x, tr.y, tr.xd, tr.yd, duration)
    held = [100 * v for v in rt["deadline_miss_fraction_by_robot"].values()]
    lat = [x["p50"] for x in rt["command_latency_us"].values()]
    row = {"config": "relay-two-terminal", "dt_ms": dt * 1e3, "rep": rep, "killed": kill, "exit": plant.returncode,
           "held_pct": [round(h, 2) for h in held], "pos_rms_mm": [round(float(v) * 1e3, 2) for v in e],
           "lock_mm": [round(float(v) * 1e3, 2) for v in lock], "rtt_p50_us": lat, "failures": m.get("failures"),
           "slips": rt["slips"], "jitter_p99_us": rt["jitter_us"]["p99"]}
    alive = [r for r in range(3) if kill is None or r != kill - 1]
    row["held_by_second_pct"] = _held_by_second(out, duration, dt)
    print(f"{tag:22s} exit {plant.returncode}  held % {row['held_pct']}  pos_rms mm {row['pos_rms_mm']} "
          f"(lockstep {row['lock_mm']})  worst alive held {max(held[r] for r in alive):.1f} %, "
          f"pos ratio {max(float(e[r] / lock[r]) for r in alive):.2f}  rtt p50 {[round(x or 0) for x in lat]} us  "
          f"slips {rt['slips']}", flush=True)
    if row["held_by_second_pct"]:
        for r, hs in enumerate(row["held_by_second_pct"]):
            print(f"{'':22s}   robot{r + 1} held % per second: {hs}", flush=True)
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
    ap.add_argument("--relay-two-terminal", type=int, default=0, metavar="N",
                    help="instead: N runs of two-terminal mode over python-can-remote (relay, plant, 3 controllers "
                         "as processes) per --dt, robot --kill's controller SIGKILLed half-way (0: none)")
    ap.add_argument("--kill", type=int, default=2, help="with --relay-two-terminal: the robot whose controller dies")
    ap.add_argument("--workdir", default=None, help="where the runs' directories go (default: the temporary directory)")
    args = ap.parse_args()
    print(f"uptime: {os.popen('uptime').read().strip()}; nice {os.nice(0)}; {os.cpu_count()} CPUs", flush=True)
    rows = []
    if args.relay_two_terminal:
        for dt in args.dt:
            lock = lockstep(args.duration, dt)
            print(f"lockstep {args.duration:g} s at dt {dt * 1e3:g} ms: pos_rms last 10 % {np.round(lock * 1e3, 2)} mm",
                  flush=True)
            with tempfile.TemporaryDirectory(dir=args.workdir) as d:
                for rep in range(args.relay_two_terminal):
                    row = bench_relay_two_terminal(args.duration, dt, Path(d), lock, args.kill or None, rep)
                    if row is not None:
                        rows.append(row)
        print(f"uptime: {os.popen('uptime').read().strip()}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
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
