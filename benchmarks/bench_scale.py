"""Cost per robot-step from 3 to 32 robots, and peak memory per run (issue: scale).

Each configuration runs in its own process (lockstep, `Cosimulation.run()`, bus logs on, no run
directory written), and prints:
  * us per robot-step of the stepping loop alone (wall time of `run()` / (steps x robots));
  * the set-up time (FMUs, controllers, the first 5 steps, which load the compiled kernels);
  * the peak RSS of the process (os.wait4) and the trace's preallocated bytes
    (`Sampler.memory_bytes`) at this duration and at 500 s;
  * the busiest bus's measured load.
The robots are the first N of scenarios/ring-32-local.toml (distinct ellipses, a ring, a local
bus per robot and one shared weight bus); "3 shared" is the paper's cooperative scenario on
its one bus, for comparison.

    .venv/bin/python benchmarks/bench_scale.py [--duration 2] [--sizes 3,8,16,32]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RING = ROOT / "scenarios" / "ring-32-local.toml"

CHILD = r"""
import json, sys, time
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.records.sampler import Sampler
from wmr_cosim.cosim.scenario import load_scenario
sc = load_scenario(sys.argv[1]).replace_run(duration=float(sys.argv[2]))
t0 = time.perf_counter()
with Cosimulation(sc, log_path=sys.argv[3]) as sim:
    sim.run(until_step=5)  # the first steps load the compiled kernels (numba cache): set-up, not stepping
    t1 = time.perf_counter()
    sim.run()
    t2 = time.perf_counter()
    m = sim.sched.stats()["total"]
    per = getattr(sim.sched, "per_bus", None)
    busiest = max(b["load_pct"] for b in per().values()) if per else m.load_pct
print(json.dumps({"setup_s": t1 - t0, "run_s": t2 - t1, "steps": sc.run.n_steps - 5, "robots": sc.n_robots,
                  "trace_bytes": Sampler.memory_bytes(sc),
                  "trace_bytes_500s": Sampler.memory_bytes(sc.replace_run(duration=500.0)),
                  "busiest_load_pct": busiest}))
"""


def ring_scenario(n: int, out: Path) -> Path:
    """The first n robots of the 32-robot ring, closed into an n-ring."""
    text = RING.read_text()
    head, _, robots = text.partition("[[robots]]")
    blocks = ("[[robots]]" + robots).split("\n\n")[:n]
    rows = []
    for i in range(n):
        row = [0] * n
        row[(i - 1) % n] = 1
        row[(i + 1) % n] = 1
        rows.append("  [" + ", ".join(map(str, row)) + "],")
    head = re.sub(r"adjacency = \[.*?\n\]", "adjacency = [\n" + "\n".join(rows) + "\n]", head, flags=re.S)
    f = out / f"ring-{n}.toml"
    f.write_text(head.replace('name = "ring-32-local"', f'name = "ring-{n}-local"') + "\n\n".join(blocks) + "\n")
    return f


def measure(scenario: Path, duration: float, tmp: Path) -> dict:
    with open(tmp / "stderr", "w+") as errf:
        p = subprocess.Popen([sys.executable, "-c", CHILD, str(scenario), str(duration), str(tmp / "bus.log")],
                             stdout=subprocess.PIPE, stderr=errf, text=True)
        out = p.stdout.read()
        _, status, ru = os.wait4(p.pid, 0)  # this child's own peak RSS
        p.returncode = os.waitstatus_to_exitcode(status)
        errf.seek(0)
        err = errf.read().strip()
    if p.returncode:
        raise SystemExit(f"{scenario.name}: {err.splitlines()[-1] if err else p.returncode}")
    d = json.loads(out.strip().splitlines()[-1])
    d["peak_rss_mb"] = ru.ru_maxrss / 1024  # KiB on Linux
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--sizes", default="3,8,16,32")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        cases = [("3 shared", ROOT / "scenarios" / "paper-cooperative.toml")]
        cases += [(f"{n} local", ring_scenario(n, tmp)) for n in sizes]
        if 3 not in sizes:
            cases.insert(1, ("3 local", ring_scenario(3, tmp)))
        print(f"{'robots':>9} {'us/robot-step':>14} {'run s':>7} {'setup s':>8} {'peak RSS MB':>12} "
              f"{'trace MB':>9} {'trace 500 s MB':>15} {'busiest bus %':>14}")
        base = None
        for label, f in cases:
            d = measure(f, args.duration, tmp)
            us = d["run_s"] / (d["steps"] * d["robots"]) * 1e6
            if label == "3 local":
                base = us
            print(f"{label:>9} {us:>14.1f} {d['run_s']:>7.2f} {d['setup_s']:>8.2f} {d['peak_rss_mb']:>12.0f} "
                  f"{d['trace_bytes'] / 1e6:>9.1f} {d['trace_bytes_500s'] / 1e6:>15.0f} {d['busiest_load_pct']:>14.1f}")
            if base and label == f"{max(sizes)} local":
                print(f"\n{max(sizes)} robots / 3 robots, us per robot-step (local buses): {us / base:.2f} "
                      f"(target <= 1.5)")
    print(f"load average during the run: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
