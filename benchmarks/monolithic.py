"""The monolithic baseline of `bench_cosim.py`: the same closed loop as one hand-written numba loop.

Same closed loop as `wmr-cosim run scenarios/paper-cooperative.toml`: the scenario's robots
(3), controllers (the project's numba step kernel, `controller.fast.step_kernel`, 2160 x 2
neurons, the same gains, trajectories and initial states), the same control step dt (2 ms),
the plant with the same equations as the FMU (`plant_fmus/c/model.c`, L_a = 0) integrated by
classical RK4 with the FMU's substep (ceil(dt / h_max) equal substeps, h_max of the scenario),
and NN-weight consensus with held neighbour weights refreshed every `bus.weight_period` (all
robots at once, exact float64 weights: no bus, no frames, no log, no trace beyond the pose and
the voltages).

Two forms, both kept here so the co-simulation is measured against them in one run:

* ``loop="python"``: a Python loop over steps and robots calling the compiled controller
  kernel and a compiled RK4 plant step per robot (what a hand-written script does);
* ``loop="njit"``: the whole loop in one numba function (the cost floor: physics and
  controllers only, no interpreter in the step);
* ``loop="fmu"``: the Python loop with the plants as the co-simulation's FMUs (`PlantFMU`,
  fmi2SetReal / fmi2DoStep / fmi2GetReal through ctypes) instead of the compiled RK4 step:
  the floor of any Python master stepping these FMUs, with a bus that costs nothing.

Usage: python benchmarks/monolithic.py [--duration 60] [--loop python|njit|fmu]   (prints wall time)
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from numba import njit

from wmr_cosim.controller import AdaptiveController
from wmr_cosim.controller.fast import step_kernel
from wmr_cosim.cosim.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper-cooperative.toml"


def plant_vector(p) -> np.ndarray:
    """[m, J, R, r, r_a, k_b, n_g, k_tau, b_v, b_w, f_v, f_w, d_v, d_w, u_max] of PlantParams `p` (L_a = 0)."""
    if p.L_a != 0:
        raise ValueError("the monolithic loop integrates the L_a = 0 plant (the paper's)")
    return np.array([p.m, p.J, p.R, p.r, p.r_a, p.k_b, p.n_g, p.k_tau, p.b_v, p.b_w, p.f_v, p.f_w, p.d_v, p.d_w,
                     p.u_max])


@njit(cache=True)
def _sgn(a):
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


@njit(cache=True)
def _acc(pp, t, v, w, uR, uL):
    m, J, R, r, r_a, k_b, n_g, k_tau = pp[0], pp[1], pp[2], pp[3], pp[4], pp[5], pp[6], pp[7]
    g = k_b * n_g
    iR = (uR - g * (v + R * w) / r) / r_a
    iL = (uL - g * (v - R * w) / r) / r_a
    tR = n_g * k_tau * iR
    tL = n_g * k_tau * iL
    vd = ((tR + tL) / r - pp[8] * v - pp[10] * _sgn(v) - pp[12] * math.sin(t)) / m
    wd = (R * (tR - tL) / r - pp[9] * w - pp[11] * _sgn(w) - pp[13] * math.cos(t)) / J
    return vd, wd


@njit(cache=True)
def plant_step(pp, s, uR, uL, dt, n):
    """One communication step of state s = [t, x, y, theta, v, omega], n RK4 substeps."""
    lim = pp[14]
    if lim > 0.0:
        uR = min(max(uR, -lim), lim)
        uL = min(max(uL, -lim), lim)
    h = dt / n
    t0 = s[0]
    for k in range(n):
        t = t0 + k * h
        th, v, w = s[3], s[4], s[5]
        a1, b1 = _acc(pp, t, v, w, uR, uL)
        c1x, c1y = v * math.cos(th), v * math.sin(th)
        th2, v2, w2 = th + h / 2 * w, v + h / 2 * a1, w + h / 2 * b1
        a2, b2 = _acc(pp, t + h / 2, v2, w2, uR, uL)
        c2x, c2y = v2 * math.cos(th2), v2 * math.sin(th2)
        th3, v3, w3 = th + h / 2 * w2, v + h / 2 * a2, w + h / 2 * b2
        a3, b3 = _acc(pp, t + h / 2, v3, w3, uR, uL)
        c3x, c3y = v3 * math.cos(th3), v3 * math.sin(th3)
        th4, v4, w4 = th + h * w3, v + h * a3, w + h * b3
        a4, b4 = _acc(pp, t + h, v4, w4, uR, uL)
        c4x, c4y = v4 * math.cos(th4), v4 * math.sin(th4)
        s[1] += h / 6 * (c1x + 2 * c2x + 2 * c3x + c4x)
        s[2] += h / 6 * (c1y + 2 * c2y + 2 * c3y + c4y)
        s[3] += h / 6 * (w + 2 * w2 + 2 * w3 + w4)
        s[4] += h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        s[5] += h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    s[0] = t0 + dt


@njit(cache=True)
def _loop(n_steps, dt, nsub, period, A, pp, S, traj, ref, P, W, nbr_sum, a_sum, beta, xi_prev, varrho, kk,
          learn, axes, axes_n, gbuf, tel, held, out_pose, out_u):
    R = S.shape[0]
    for k in range(n_steps):
        t = k * dt
        for i in range(R):
            st = step_kernel(t, S[i, 1], S[i, 2], S[i, 3], S[i, 4], S[i, 5], traj[i], ref[i], P[i], W[i],
                             nbr_sum[i], a_sum[i], beta[i], xi_prev[i], varrho[i], kk[i], learn, axes, axes_n,
                             gbuf[i], tel[i])
            if st != 0:
                return k  # a barrier reached: stop (the co-simulation would command 0 V)
            kk[i] += 1
            out_u[i, k, 0] = tel[i, 10]
            out_u[i, k, 1] = tel[i, 11]
        if k % period == 0:
            for j in range(R):
                held[j, :, :] = W[j]
            for i in range(R):
                nbr_sum[i, :, :] = 0.0
                a_sum[i] = 0.0
                for j in range(R):
                    if A[i, j] != 0.0:
                        nbr_sum[i] += A[i, j] * held[j]
                        a_sum[i] += A[i, j]
        for i in range(R):
            plant_step(pp[i], S[i], tel[i, 10], tel[i, 11], dt, nsub)
            out_pose[i, k, 0] = S[i, 1]
            out_pose[i, k, 1] = S[i, 2]
            out_pose[i, k, 2] = S[i, 3]
    return n_steps


def build(sc):
    """Controllers (the numba backend's kernels) and plant states of scenario `sc`."""
    R, A, run = sc.n_robots, sc.graph, sc.run
    ctrls = []
    for r in range(R):
        nb = {j: A[r, j] for j in range(R) if A[r, j] != 0}
        ctrls.append(AdaptiveController(replace(sc.controller), sc.robots[r].make_trajectory(), run.dt,
                                        neighbours=nb, backend="numba"))
    S = np.zeros((R, 6))
    for r, rb in enumerate(sc.robots):
        x, y, th, v, w = rb.initial_pose()
        S[r] = (0.0, x, y, th, v, w)
    return ctrls, S


def run(sc, loop: str = "njit") -> tuple[float, np.ndarray, np.ndarray]:
    """Run the closed loop of `sc`; returns (wall s of the loop, poses (R, n, 3), voltages (R, n, 2))."""
    ctrls, S = build(sc)
    R, n, dt = sc.n_robots, sc.run.n_steps, sc.run.dt
    nsub = max(1, math.ceil(dt / sc.robots[0].plant.h_max - 1e-9))
    period = max(1, int(round(sc.bus.weight_period / dt)))
    pp = np.array([plant_vector(rb.plant) for rb in sc.robots])
    A = np.asarray(sc.graph, dtype=float)
    out_pose = np.zeros((R, n, 3))
    out_u = np.zeros((R, n, 2))
    if loop == "njit":
        ks = [c._fast for c in ctrls]
        args = (np.array([k.traj for k in ks]), np.array([k.ref for k in ks]), np.array([k.P for k in ks]),
                np.array([c.W for c in ctrls]), np.array([c.nbr_sum for c in ctrls]), np.zeros(R),
                np.array([c.beta for c in ctrls]), np.zeros((R, 2)), np.zeros((R, 2)), np.zeros(R, dtype=np.int64),
                True, ks[0].axes, ks[0].axes_n, np.array([k.gbuf for k in ks]), np.zeros((R, len(ctrls[0].tel))))
        held = np.zeros_like(args[3])
        # compile / load the cache on a copy, outside the timing
        warm = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        _loop(2, dt, nsub, period, A, pp, S.copy(), *warm, held.copy(), out_pose.copy(), out_u.copy())
        t0 = time.perf_counter()
        _loop(n, dt, nsub, period, A, pp, S, *args, held, out_pose, out_u)
        return time.perf_counter() - t0, out_pose, out_u
    nbrs = [[j for j in range(R) if A[i, j] != 0] for i in range(R)]
    if loop == "fmu":
        return _fmu_loop(sc, ctrls, S, nbrs, period, out_pose, out_u)
    plant_step(pp[0], S[0].copy(), 0.0, 0.0, dt, nsub)  # compile / load the cache
    Y = [S[i, 1:6] for i in range(R)]  # views: plant_step updates S in place

    def advance(i, uR, uL):
        plant_step(pp[i], S[i], uR, uL, dt, nsub)
        return Y[i]

    return _python_loop(sc, ctrls, nbrs, period, Y, advance, out_pose, out_u), out_pose, out_u


def _python_loop(sc, ctrls, nbrs, period, Y, advance, out_pose, out_u) -> float:
    """The hand-written loop of the "python" and "fmu" forms: Y[i] is robot i's (x, y, theta, v,
    omega), ``advance(i, u_R, u_L)`` its plant over one step (returns the new Y[i]); the wall
    time of the loop, the kernel's cache loaded before it."""
    R, n, dt = sc.n_robots, sc.run.n_steps, sc.run.dt
    spare, _ = build(sc)  # controllers of their own: load the kernel's cache outside the timing
    spare[0].step(0.0, (Y[0][0], Y[0][1], Y[0][2]), (Y[0][3], Y[0][4]))
    t0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        for i in range(R):
            y = Y[i]
            uR, uL = ctrls[i].step(t, (y[0], y[1], y[2]), (y[3], y[4]))
            out_u[i, k] = uR, uL
        if k % period == 0:
            for i in range(R):
                for j in nbrs[i]:
                    ctrls[i].set_neighbour(j, ctrls[j].W)
        for i in range(R):
            Y[i] = y = advance(i, out_u[i, k, 0], out_u[i, k, 1])
            out_pose[i, k] = y[:3]
    return time.perf_counter() - t0


def _fmu_loop(sc, ctrls, S, nbrs, period, out_pose, out_u) -> tuple[float, np.ndarray, np.ndarray]:
    """The Python loop of `run` with the FMUs as plants (the assembly's construction)."""
    from dataclasses import asdict

    from wmr_cosim.plant_fmus import OUTPUT_NAMES
    from wmr_cosim.plant_fmus.fmu import PlantFMU

    dt = sc.run.dt
    plants = [PlantFMU(params=asdict(rb.plant), x0=S[r, 1], y0=S[r, 2], theta0=S[r, 3], v0=S[r, 4],
                       omega0=S[r, 5], name=rb.name) for r, rb in enumerate(sc.robots)]
    ix = [OUTPUT_NAMES.index(k) for k in ("x", "y", "theta", "v", "omega")]

    def advance(i, uR, uL):
        y = plants[i].step(uR, uL, dt).tolist()  # Python floats: the kernel's signature in a co-simulation
        return [y[j] for j in ix]

    try:
        Y = [[y[j] for j in ix] for y in (p.outputs().tolist() for p in plants)]
        return _python_loop(sc, ctrls, nbrs, period, Y, advance, out_pose, out_u), out_pose, out_u
    finally:
        for p in plants:
            p.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--loop", choices=("python", "njit", "fmu"), default="njit")
    ap.add_argument("--scenario", default=str(SCENARIO))
    args = ap.parse_args()
    sc = load_scenario(args.scenario).replace_run(duration=args.duration)
    wall, pose, _ = run(sc, args.loop)
    n = sc.run.n_steps
    print(f"monolithic {args.loop} loop: {sc.n_robots} robots, {n} steps of {sc.run.dt * 1e3:g} ms, h_max "
          f"{sc.robots[0].plant.h_max:g} s: wall {wall:.3f} s, {wall / n * 1e6:.1f} us/step; final x {pose[:, -1, 0]}")


if __name__ == "__main__":
    main()
