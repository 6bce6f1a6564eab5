"""Accuracy of the plant's RK4 substep h_max against DOP853 (the choice of the FMU's default h_max).

The WMRPlant equations (the paper's plant, L_a = 0; Coulomb friction off so that the adaptive
reference solver is exact to its tolerance) driven by held voltages of two frequencies for
10 s at the co-simulation's dt = 2 ms, integrated by the Python twin of the FMU's scheme
(`plant_fmus.reference.ReferencePlant`, the same RK4 substeps as `c/model.c`) with
h_max = 1e-4 ... 2e-3, against scipy's DOP853 at rtol = atol = 1e-12. Prints the largest
position error [m] and the largest relative error of (x, y, theta, v, omega) over the run,
and the relative cost (substeps per step).

With --reversals: Coulomb friction on (the default plant), inputs that reverse v and omega
several times, 1 ms steps, against DOP853 with events at v = 0, omega = 0 and the breakaway
thresholds (tests/stick_slip_reference.py); prints the largest error of each state over the run,
normalised by its range. (Measured at h_max = 1e-3 / 2.5e-4 / 1e-4 over 5 s: 9.6e-10 / 3.7e-12 /
3.4e-13 with the reversals located inside the substep; 1.2e-3 / 3.0e-4 / 1.1e-4 with sign(v)
switching inside it, the FMU before that change.)

Usage: python benchmarks/plant_accuracy.py [--duration 10] [--reversals]
"""
from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np
from scipy.integrate import solve_ivp

from wmr_cosim.plant_fmus import PlantParams, ReferencePlant


def u_of_t(t: float) -> tuple[float, float]:
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def dop853(p: PlantParams, dt: float, n: int) -> np.ndarray:
    emf, tq = p.k_b * p.n_g, p.n_g * p.k_tau

    def rhs(t, s, uR, uL):
        x, y, th, v, w = s
        iR = (uR - emf * (v + p.R * w) / p.r) / p.r_a
        iL = (uL - emf * (v - p.R * w) / p.r) / p.r_a
        return [v * math.cos(th), v * math.sin(th), w, (tq * (iR + iL) / p.r - p.b_v * v - p.d_v * math.sin(t)) / p.m,
                (p.R * tq * (iR - iL) / p.r - p.b_w * w - p.d_w * math.cos(t)) / p.J]

    s = np.zeros(5)
    out = np.empty((n, 5))
    for k in range(n):
        sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), s, method="DOP853", rtol=1e-12, atol=1e-12, args=u_of_t(k * dt))
        s = sol.y[:, -1]
        out[k] = s
    return out


def reversals(duration: float) -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from stick_slip_reference import run_stick_slip

    dt = 1e-3
    n = int(round(duration / dt))
    p0 = PlantParams()
    ref, events = run_stick_slip(p0, u_of_t, dt, n)
    scale = np.max(np.abs(ref), axis=0)
    print(f"plant (Coulomb friction) vs DOP853 with events (rtol 1e-12), {duration:g} s at dt = 1 ms, "
          f"{events} reversals / stick or breakaway events")
    print("  h_max [s]  normalised error  x         y         theta     v         omega")
    for h in (1e-4, 2.5e-4, 5e-4, 1e-3):
        pl = ReferencePlant.create(replace(p0, h_max=h))
        got = np.empty((n, 5))
        for k in range(n):
            pl.step(*u_of_t(k * dt), dt)
            s = pl.s
            got[k] = (s.x, s.y, s.theta, s.v, s.omega)
        err = np.max(np.abs(got - ref), axis=0) / scale
        print(f"  {h:9.1e}  {err.max():16.2e}  " + "  ".join(f"{e:.2e}" for e in err))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--reversals", action="store_true", help="Coulomb friction on, against DOP853 with events")
    args = ap.parse_args()
    if args.reversals:
        reversals(args.duration)
        return
    dt = 0.002
    n = int(round(args.duration / dt))
    p0 = replace(PlantParams(), f_v=0.0, f_w=0.0)
    ref = dop853(p0, dt, n)
    scale = np.max(np.abs(ref), axis=0)
    print(f"plant vs DOP853 (rtol 1e-12), {args.duration:g} s at dt = {dt * 1e3:g} ms, two-frequency voltages")
    print("  h_max [s]  substeps/step  max position error [m]  max relative error (per state, of its range)")
    for h in (1e-4, 2e-4, 5e-4, 1e-3, 2e-3):
        pl = ReferencePlant.create(replace(p0, h_max=h))
        got = np.empty((n, 5))
        for k in range(n):
            pl.step(*u_of_t(k * dt), dt)
            s = pl.s
            got[k] = (s.x, s.y, s.theta, s.v, s.omega)
        pos = float(np.max(np.hypot(got[:, 0] - ref[:, 0], got[:, 1] - ref[:, 1])))
        rel = float(np.max(np.abs(got - ref) / scale))
        print(f"  {h:9.0e}  {max(1, math.ceil(dt / h - 1e-9)):13d}  {pos:22.2e}  {rel:.2e}")


if __name__ == "__main__":
    main()
