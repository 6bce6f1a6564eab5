"""`wmr-cosim paper` with 1 and with N workers: wall times and whether the metrics agree.

    python benchmarks/bench_paper_workers.py [--duration S] [--workers N] [--out DIR]

Runs the paper's ten experiments twice (fresh each time, N = 2 by default) and prints both
wall times, their ratio, and the first metric that differs (there should be none but wall_s
and rtf; the static runs' scenario hashes differ because they name their knowledge file).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from wmr_cosim.cosim.studies.experiments import run_paper
from wmr_cosim.cosim.studies.sweep import flatten


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    base = Path(a.out or tempfile.mkdtemp(prefix="bench-paper-"))
    res, wall = {}, {}
    for n in (1, a.workers):
        t0 = time.perf_counter()
        res[n] = run_paper(base / f"workers-{n}", a.duration, progress=False, log=lambda *x: None, fresh=True,
                           workers=n)
        wall[n] = time.perf_counter() - t0
        print(f"workers {n}: {wall[n]:.1f} s wall for 10 runs of {a.duration:g} s", flush=True)
    print(f"ratio: {wall[a.workers] / wall[1]:.2f} (workers {a.workers} / workers 1)")
    diffs = []
    for name, m1 in res[1]["experiments"].items():
        f1, f2 = flatten(m1), flatten(res[a.workers]["experiments"][name])
        for k in set(f1) | set(f2):
            if k in ("wall_s", "rtf", "scenario_sha256"):
                continue
            if f1.get(k) != f2.get(k):
                diffs.append(f"{name}.{k}: {f1.get(k)!r} != {f2.get(k)!r}")
    print("metrics identical (but wall_s, rtf)" if not diffs else f"{len(diffs)} differences, e.g. {diffs[:3]}")
    print(f"verdicts identical: {res[1]['verdicts'] == res[a.workers]['verdicts']}")


if __name__ == "__main__":
    main()
