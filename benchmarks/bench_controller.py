"""Controller step cost: one robot, 2160 neurons x 2 outputs, two neighbours (paper's robot 2).

Prints the median and best microseconds per step for the numba kernel and the pure-numpy path,
measured in one run, and the cost of folding in one neighbour array (done only when one arrives).
Usage: python benchmarks/bench_controller.py [--steps N]
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from wmr_cosim.controller.adaptive import AdaptiveController
from wmr_cosim.controller.kinematics import pose_from_chained
from wmr_cosim.controller.params import ControllerParams
from wmr_cosim.controller.trajectory import Ellipse
from wmr_cosim.plant_fmus import ReferencePlant


def run(backend: str, steps: int, dt: float = 0.002, exchange_every: int = 50) -> tuple[list[float], float]:
    """Three robots in closed loop with the reference plant; robot 2 (two neighbours) is timed."""
    p = ControllerParams()
    trajs = [Ellipse(0.8, 1.0), Ellipse(1.0, 0.8), Ellipse(1.2, 1.0)]
    x3s = [1.0, 1.2, 1.4]
    nbrs = [{1: 1.0}, {0: 1.0, 2: 1.0}, {1: 1.0}]
    ctrls = [AdaptiveController(p, trajs[i], dt, neighbours=nbrs[i], backend=backend) for i in range(3)]
    plants = []
    for i in range(3):
        x, y, th = pose_from_chained(math.pi / 2, 0.0, x3s[i])
        plants.append(ReferencePlant.create(x0=x, y0=y, theta0=th, h_max=dt))
    times = []
    clock = time.perf_counter_ns
    for k in range(steps):
        t = k * dt
        for i in range(3):
            o = plants[i].outputs()
            pose, vel = (o["x"], o["y"], o["theta"]), (o["v"], o["omega"])
            if i == 1:
                t0 = clock()
                u = ctrls[i].step(t, pose, vel)
                times.append((clock() - t0) / 1000.0)
            else:
                u = ctrls[i].step(t, pose, vel)
            plants[i].step(u[0], u[1], dt)
        if k % exchange_every == 0:
            for i in range(3):
                for j in nbrs[i]:
                    ctrls[i].set_neighbour(j, ctrls[j].W)
    t0 = clock()
    for _ in range(200):
        ctrls[1].set_neighbour(0, ctrls[0].W)
    nb = (clock() - t0) / 1000.0 / 200
    return times, nb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    run("numba", 50)  # compile / load cache
    res = {}
    for backend, steps in (("numba", args.steps), ("numpy", max(2000, args.steps // 5))):
        times, nb = run(backend, steps)
        res[backend] = statistics.median(times)
        print(f"{backend:6s}: {steps} closed-loop steps, median {statistics.median(times):7.2f} us, "
              f"best {min(times):7.2f} us, p99 {np.percentile(times, 99):7.2f} us per step; "
              f"set_neighbour {nb:6.2f} us per arriving array")
    print(f"numpy / numba median ratio: {res['numpy'] / res['numba']:.1f}x; target <= 10 us median (numba): "
          f"{'MET' if res['numba'] <= 10 else 'MISSED'}")


if __name__ == "__main__":
    main()
