"""Cooperative learning in real time against lockstep (issue 11 item 3), printed (not asserted).

Runs the paper's cooperative scenario for DURATION s at DT, once in lockstep and `--runs` times
with `wmr-cosim run --realtime` (controllers in their own processes, on the default transport and
levers: `shm://` with SCHED_FIFO where permitted; see `--rt` in docs/realtime.md), and
prints per run: consensus_spread (final W^, lockstep's definition) and its ratio to lockstep's,
|W_bar - W_bar(lockstep)| / |W_bar(lockstep)| of the knowledge files, pos_rms (last 10 %) per
robot, deadline misses (fraction of the robot-steps), slips, and the load average before and
after (`os.getloadavg`). The acceptance line of the issue: spread within 2x of lockstep's after 60 s.

    .venv/bin/python benchmarks/bench_realtime_learning.py [--duration 60] [--dt 0.005] [--runs 1]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]


def _run(scenario: Path, out: Path, realtime: bool) -> tuple[dict, float]:
    import time

    t = time.perf_counter()
    args = CLI + ["run", str(scenario), "--out", str(out), "--quiet"] + (["--realtime"] if realtime else [])
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode not in (0, 1):
        sys.exit(f"{' '.join(args)}: exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads((out / "metrics.json").read_text()), time.perf_counter() - t


def _w_bar(run: Path) -> np.ndarray | None:
    f = run / "knowledge.npz"
    if not f.exists():
        return None
    with np.load(f, allow_pickle=False) as z:
        return z["W_bar"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--runs", type=int, default=1)
    a = ap.parse_args()
    from wmr_cosim.cosim.commands import _load

    with tempfile.TemporaryDirectory(prefix="bench-rt-learn-") as tmp:
        base = Path(tmp)
        sc = _load(str(SCENARIO), a.duration, False).with_overrides({"run.dt": a.dt})
        scenario = sc.dump_resolved(base / "scenario.toml")
        print(f"paper-cooperative, {a.duration:g} s at dt = {a.dt * 1e3:g} ms; load average {os.getloadavg()}")
        ls, wall = _run(scenario, base / "lockstep", False)
        wb_ls = _w_bar(base / "lockstep")
        print(f"lockstep: spread {ls['consensus_spread']:.4f}, pos_rms "
              + ", ".join(f"{r['pos_rms_m'] * 1e3:.2f}" for r in ls["robots"].values()) + f" mm, wall {wall:.0f} s")
        for i in range(a.runs):
            m, wall = _run(scenario, base / f"rt{i}", True)
            rt = m["realtime"]
            wb = _w_bar(base / f"rt{i}")
            rel = (np.linalg.norm(wb - wb_ls) / np.linalg.norm(wb_ls)) if wb is not None and wb_ls is not None else None
            sp = m["consensus_spread"]
            print(f"realtime {i + 1}: spread {sp if sp is None else format(sp, '.4f')}"
                  + (f" ({sp / ls['consensus_spread']:.2f}x lockstep)" if sp is not None else "")
                  + f", W_bar vs lockstep {rel if rel is None else format(rel, '.3f')}, pos_rms "
                  + ", ".join(f"{r['pos_rms_m'] * 1e3:.2f}" for r in m["robots"].values())
                  + f" mm, misses {100 * rt['deadline_miss_fraction']:.2f} %, slips {rt['slips']} "
                  f"({rt['slipped_s']:.2f} s), wall {wall:.0f} s, failures {m['failures']}")
        print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
