"""Time `cosim.records.recorder.write_rrd` on a synthetic 3-robot trace (default 50 000 samples).

    .venv/bin/python benchmarks/bench_recorder.py [--samples 50000] [--robots 3] [--repeat 3]

Prints the best wall time of `write_rrd` and the file size. Target: well under 2 s
for 3 robots x 50 000 samples (about 3.5 M scalars plus the map).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmr_cosim.cosim.records.recorder import write_rrd  # noqa: E402
from wmr_cosim.cosim.records.trace import Trace  # noqa: E402


def synthetic_trace(n_robots: int, n_samples: int, n_weights: int = 2160, n_snap: int = 500,
                    seed: int = 0) -> Trace:
    rng = np.random.default_rng(seed)
    tr = Trace.allocate([f"robot{k + 1}" for k in range(n_robots)], n_samples, n_weights, n_snap)
    t = np.arange(n_samples) * 0.01
    tr.t[:] = t
    for r in range(n_robots):
        a = 0.8 + 0.2 * r
        tr.xd[r], tr.yd[r] = a * np.cos(t), np.sin(t)
        e = 0.2 * np.exp(-t / 5.0)
        tr.x[r], tr.y[r] = (a + e) * np.cos(t), (1 + e) * np.sin(t)
        tr.theta[r] = t + np.pi / 2
        tr.z[r] = rng.standard_normal((n_samples, 4)) * 0.01 + e[:, None]
        tr.z_ratio[r] = np.abs(tr.z[r]) / tr.l_e
        tr.f[r] = np.stack([200 + 20 * np.sin(t), 250 + 10 * np.cos(t)], axis=1)
        tr.fhat[r] = tr.f[r] * (1 - np.exp(-t / 20.0))[:, None]
        tr.w_norm[r] = np.stack([np.log1p(t), 0.5 * np.log1p(t)], axis=1)
        tr.u[r] = rng.standard_normal((n_samples, 2)) + 10
        tr.i[r] = rng.standard_normal((n_samples, 2)) + 1
        tr.beta[r] = np.array([20.0, 4.0])
    tr.bus_load[:] = 30 + rng.standard_normal(n_samples)
    tr.n = n_samples
    ts = np.linspace(0, t[-1], n_snap)
    for k in range(n_snap):
        tr.add_snapshot(ts[k], rng.standard_normal((n_robots, n_weights, 2)).astype(np.float32) * (k + 1))
    return tr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=50_000)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--weights", type=int, default=2160, help="neurons per robot in the weight snapshots")
    ap.add_argument("--snapshots", type=int, default=500)
    ap.add_argument("--test-size", action="store_true",
                    help="the trace of tests/test_recorder.py (64 neurons, 50 snapshots)")
    args = ap.parse_args()
    if args.test_size:
        args.weights, args.snapshots = 64, 50
    tr = synthetic_trace(args.robots, args.samples, n_weights=args.weights, n_snap=args.snapshots)
    times = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.repeat):
            path = Path(d) / f"bench{k}.rrd"
            t0 = time.perf_counter()
            write_rrd(tr, path, recording_id=f"bench{k}")
            times.append(time.perf_counter() - t0)
            size = path.stat().st_size
    print(f"write_rrd: {args.robots} robots x {args.samples} samples, {args.snapshots} snapshots of "
          f"{args.weights} x 2 weights: best {min(times):.3f} s "
          f"(all: {', '.join(f'{x:.3f}' for x in times)}), file {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
