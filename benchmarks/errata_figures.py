"""Figures behind docs/errata.md that no test asserts: gain and period sweeps of the closed loop.

The paper's three robots (cooperative law (39), rho = 2, path graph, paper initial states),
each AdaptiveController (numba) driving a Python ReferencePlant with the FMU's numerics
(h_max = 1e-4), no bus. Prints, per configuration: the time of the first barrier crossing
(or "none"), the last-5-s position RMS per robot and RMS of the step-to-step change of u
(largest over robots and wheels), the peak |u| and the peak |f| and
||tau~|| along the run. Not a test: the figures are quoted in docs/errata.md.

    nice -n 10 python benchmarks/errata_figures.py [--duration 30]
    nice -n 10 python benchmarks/errata_figures.py --beta-drift 500     # beta_hat drift (about 3 min)
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from wmr_cosim.controller import AdaptiveController, BarrierViolation, ControllerParams, Ellipse, pose_from_chained
from wmr_cosim.controller.oracle import true_f_from_telemetry
from wmr_cosim.plant_fmus import PlantParams, ReferencePlant

TRAJ = ((0.8, 1.0), (1.0, 0.8), (1.2, 1.0))
X0 = ((math.pi / 2, 0.0, 1.0), (math.pi / 2, 0.0, 1.2), (math.pi / 2, 0.0, 1.4))
A = ((0, 1, 0), (1, 0, 1), (0, 1, 0))


def closed_loop(params: ControllerParams, dt: float, duration: float) -> dict:
    plant_p = PlantParams()
    trajs = [Ellipse(a, b) for a, b in TRAJ]
    ctrls, plants = [], []
    for i in range(3):
        nbrs = {j: float(A[i][j]) for j in range(3) if A[i][j]}
        ctrls.append(AdaptiveController(params, trajs[i], dt, neighbours=nbrs))
        x, y, th = pose_from_chained(*X0[i])
        plants.append(ReferencePlant.create(plant_p, x0=x, y0=y, theta0=th))
    n = int(round(duration / dt))
    err = np.zeros((3, n))
    uu = np.zeros((3, 2, n))
    u_peak = f_peak = tau_peak = 0.0
    crossed = None
    ku1 = plant_p.k_u1
    for k in range(n):
        t = k * dt
        us = []
        try:
            for i in range(3):
                s = plants[i].s
                u = ctrls[i].step(t, (s.x, s.y, s.theta), (s.v, s.omega))
                us.append(u)
                uu[i, :, k] = u
                xd, yd = trajs[i].position(t)
                err[i, k] = math.hypot(s.x - xd, s.y - yd)
                u_peak = max(u_peak, abs(u[0]), abs(u[1]))
                f = true_f_from_telemetry(plant_p, ctrls[i].tel, s.v, s.omega)
                f_peak = max(f_peak, float(np.abs(f).max()))
                x3 = s.x * math.sin(s.theta) - s.y * math.cos(s.theta)
                td = np.array([0.1 * math.sin(t), 0.1 * math.cos(t)]) / ku1
                tau_peak = max(tau_peak, math.hypot(x3 * td[0] + td[1], td[0]))
        except BarrierViolation as exc:
            crossed = (t, f"robot {i + 1}: {exc}")
            break
        for i in range(3):
            for j in ctrls[i].a:
                ctrls[i].set_neighbour(j, ctrls[j].W)
        for i in range(3):
            plants[i].step(us[i][0], us[i][1], dt)
    last = slice(max(0, n - int(round(5.0 / dt))), n)
    du = np.diff(uu[:, :, last], axis=2)  # step-to-step change of the command: a Nyquist-rate oscillation shows here
    beta = np.array([c.beta / c.beta_nom for c in ctrls])  # final beta_hat / nominal, per robot
    return {"crossed": crossed, "beta_ratio": beta, "rms_mm": None if crossed else np.sqrt((err[:, last] ** 2).mean(axis=1)) * 1e3,
            "du_rms": None if crossed else float(np.sqrt((du ** 2).mean(axis=2)).max()),
            "u_peak": u_peak, "f_peak": f_peak, "tau_peak": tau_peak}


def show(label: str, r: dict) -> None:
    if r["crossed"]:
        t, why = r["crossed"]
        res = f"barrier crossed at t = {t:.3f} s ({why})"
    else:
        res = ("no barrier crossed; last-5-s pos RMS " + " / ".join(f"{v:.2f}" for v in r["rms_mm"])
               + f" mm, step-to-step |du| RMS {r['du_rms'] * 1e3:.1f} mV")
    print(f"{label:<34} {res}; peak |u| {r['u_peak']:.1f} V, peak |f| {r['f_peak']:.0f}, "
          f"peak ||tau~|| {r['tau_peak']:.3f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--beta-drift", type=float, default=0.0, metavar="T",
                    help="instead: one cooperative run of T s at the defaults; print beta_hat / nominal at its end")
    args = ap.parse_args()
    if args.beta_drift > 0:
        r = closed_loop(ControllerParams(), 0.002, args.beta_drift)
        show(f"defaults, {args.beta_drift:g} s", r)
        for i, b in enumerate(r["beta_ratio"]):
            print(f"  robot {i + 1}: beta_hat / nominal = {b[0]:.4f}, {b[1]:.4f}")
        return
    T = args.duration
    t0 = time.perf_counter()
    print(f"closed loop, 3 robots, cooperative rho = 2, {T:g} s, Python plant at h_max = 1e-4\n")
    print("adaptation gain gamma_w (dt = 2 ms):")
    for g in (50.0, 100.0, 150.0, 300.0, 1000.0, 2000.0, 4000.0):
        show(f"  gamma_w = {g:g}", closed_loop(ControllerParams(gamma_w=g), 0.002, T))
    print("\ncontrol period and the varrho filter (gamma_w = 300):")
    for dt in (0.001, 0.002, 0.005):
        for tau in (0.0, 0.01):
            show(f"  dt = {dt * 1e3:g} ms, varrho_tau = {tau:g} s", closed_loop(ControllerParams(varrho_tau=tau), dt, T))
    print(f"\nwall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
