"""The monolithic baseline of `bench_cosim.py`: the same closed loop as one hand-written numba loop.

Same closed loop as `wmr-cosim run scenarios/paper-cooperative.toml`: the scenario's robots
(3), controllers (the project's numba step kernel, `controller.fast.step_kernel`, 2160 x 2
neurons, the same gains, trajectories and initial states), the same control step dt (2 ms),
the plant integrated as the FMU integrates it (`plant_fmus/c/model.c`, L_a = 0, ported to numba
operation for operation: ceil(dt / h_max) equal substeps, each one classical RK4 step in the
Coulomb-friction modes decided at its start, cut where a speed reaches 0 or a stuck speed breaks
away, the instant located by the same Illinois iteration to the same tolerance; the same doubles
as the FMU, `tests/test_monolithic_baseline.py`), and NN-weight consensus with held neighbour
weights refreshed every `bus.weight_period` (all robots at once, exact float64 weights: no bus,
no frames, no log, no trace beyond the pose and the voltages).

Three forms, all kept here so the co-simulation is measured against them in one run:

* ``loop="python"``: a Python loop over steps and robots calling the compiled controller
  kernel and the compiled plant step per robot (what a hand-written script does);
* ``loop="njit"``: the whole loop in one numba function (the cost floor: physics and
  controllers only, no interpreter in the step);
* ``loop="fmu"``: the Python loop with the plants as the co-simulation's FMUs (`PlantFMU`,
  fmi2SetReal / fmi2DoStep / fmi2GetReal through ctypes) instead of the compiled plant step:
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
from wmr_cosim.plant_fmus.reference import EVENT_ITERATIONS, EVENT_TOLERANCE, MAX_EVENTS

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper-cooperative.toml"


def plant_vector(p) -> np.ndarray:
    """[m, J, R, r, r_a, k_b, n_g, k_tau, b_v, b_w, f_v, f_w, d_v, d_w, u_max] of PlantParams `p` (L_a = 0)."""
    if p.L_a != 0:
        raise ValueError("the monolithic loop integrates the L_a = 0 plant (the paper's)")
    return np.array([p.m, p.J, p.R, p.r, p.r_a, p.k_b, p.n_g, p.k_tau, p.b_v, p.b_w, p.f_v, p.f_w, p.d_v, p.d_w,
                     p.u_max])


# ---- the plant: plant_fmus/c/model.c (L_a = 0), operation for operation -----------------------
# pp = plant_vector(p): 0 m, 1 J, 2 R, 3 r, 4 r_a, 5 k_b, 6 n_g, 7 k_tau, 8 b_v, 9 b_w, 10 f_v,
# 11 f_w, 12 d_v, 13 d_w, 14 u_max.  A segment is (t, x, y, theta, v, omega) at its start and its
# friction modes (sv, sw, stuck_v, stuck_w), passed as scalars (no allocation in the step).


@njit(cache=True, nogil=True)
def _qs_currents(pp, uR, uL, v, w):
    """model.c quasi_static_currents."""
    wR = (v + pp[2] * w) / pp[3]
    wL = (v - pp[2] * w) / pp[3]
    g = pp[5] * pp[6]
    return (uR - g * wR) / pp[4], (uL - g * wL) / pp[4]


@njit(cache=True, nogil=True)
def _forces_at_rest(pp, sin_t, cos_t, iR, iL):
    """model.c forces_at_rest: force and moment without friction at v = 0 / omega = 0."""
    tR = pp[6] * pp[7] * iR
    tL = pp[6] * pp[7] * iL
    return (tR + tL) / pp[3] - pp[12] * sin_t, pp[2] * (tR - tL) / pp[3] - pp[13] * cos_t


@njit(cache=True, nogil=True)
def _accelerations(pp, sv, sw, stuck_v, stuck_w, sin_t, cos_t, v, w, iR, iL):
    """model.c accelerations in the friction modes (sv, sw, stuck_v, stuck_w)."""
    tR = pp[6] * pp[7] * iR
    tL = pp[6] * pp[7] * iL
    vd = 0.0 if stuck_v else ((tR + tL) / pp[3] - pp[8] * v - pp[10] * sv - pp[12] * sin_t) / pp[0]
    wd = 0.0 if stuck_w else (pp[2] * (tR - tL) / pp[3] - pp[9] * w - pp[11] * sw - pp[13] * cos_t) / pp[1]
    return vd, wd


@njit(cache=True, nogil=True)
def _decide_mode(speed, f, F):
    """model.c decide_mode: (direction of the Coulomb force, stuck) of one speed at a segment start."""
    if not f > 0:
        return 0.0, False
    if speed > 0:
        return 1.0, False
    if speed < 0:
        return -1.0, False
    if F > f:
        return 1.0, False
    if F < -f:
        return -1.0, False
    return 0.0, True


@njit(cache=True, nogil=True)
def _deriv(pp, uR, uL, sv, sw, stuck_v, stuck_w, sn, cs, th, v, w):
    """model.c rk4's DERIV (e = 0: the stages see i_qs + 0.0, as the C code adds ebR = 0)."""
    qR, qL = _qs_currents(pp, uR, uL, v, w)
    vd, wd = _accelerations(pp, sv, sw, stuck_v, stuck_w, sn, cs, v, w, qR + 0.0, qL + 0.0)
    return v * math.cos(th), v * math.sin(th), w, vd, wd


@njit(cache=True, nogil=True)
def _rk4(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, h):
    """model.c rk4: one RK4 step of length h over the segment (modes held): the end state and,
    where a speed is stuck, the forces at rest at the end (else 0, unused)."""
    t_mid = t + h / 2
    t_end = t + h
    s0, c0 = math.sin(t), math.cos(t)
    sm, cm = math.sin(t_mid), math.cos(t_mid)
    s1, c1 = math.sin(t_end), math.cos(t_end)
    a0, a1, a2, a3, a4 = _deriv(pp, uR, uL, sv, sw, stuck_v, stuck_w, s0, c0, th, v, w)
    b0, b1, b2, b3, b4 = _deriv(pp, uR, uL, sv, sw, stuck_v, stuck_w, sm, cm,
                                th + h / 2 * a2, v + h / 2 * a3, w + h / 2 * a4)
    c0_, c1_, c2_, c3_, c4_ = _deriv(pp, uR, uL, sv, sw, stuck_v, stuck_w, sm, cm,
                                     th + h / 2 * b2, v + h / 2 * b3, w + h / 2 * b4)
    d0, d1, d2, d3, d4 = _deriv(pp, uR, uL, sv, sw, stuck_v, stuck_w, s1, c1,
                                th + h * c2_, v + h * c3_, w + h * c4_)
    x1 = x + h / 6 * (a0 + 2 * b0 + 2 * c0_ + d0)
    y1 = y + h / 6 * (a1 + 2 * b1 + 2 * c1_ + d1)
    th1 = th + h / 6 * (a2 + 2 * b2 + 2 * c2_ + d2)
    v1 = v + h / 6 * (a3 + 2 * b3 + 2 * c3_ + d3)
    w1 = w + h / 6 * (a4 + 2 * b4 + 2 * c4_ + d4)
    Fv = Mw = 0.0
    if stuck_v or stuck_w:
        iR, iL = _qs_currents(pp, uR, uL, v1, w1)
        Fv, Mw = _forces_at_rest(pp, s1, c1, iR, iL)
    return x1, y1, th1, v1, w1, Fv, Mw


@njit(cache=True, nogil=True)
def _phi(f, sgn, stuck, speed, F):
    """model.c event_phi of one speed at a segment end: > 0 while the mode holds."""
    return f - abs(F) if stuck else sgn * speed


@njit(cache=True, nogil=True)
def _happened(stuck, phi):
    """model.c event_happened."""
    return phi < 0 if stuck else phi <= 0


@njit(cache=True, nogil=True)
def _locate(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, h, j, phi_h):
    """model.c locate_event: the first time in (0, h] of event j (3: v, 4: omega), Illinois on
    the RK4 step map, bisection where the secant leaves the bracket; returns the bracket's end b."""
    if j == 3:
        f, sgn, stuck, speed0 = pp[10], sv, stuck_v, v
    else:
        f, sgn, stuck, speed0 = pp[11], sw, stuck_w, w
    a = 0.0
    b = h
    fb = phi_h
    fa = f if stuck else sgn * speed0
    side = 0
    it = 0
    while it < EVENT_ITERATIONS and b - a > EVENT_TOLERANCE * h and fb != 0.0:
        xx = (a * fb - b * fa) / (fb - fa) if fb != fa else a
        if not (xx > a and xx < b):
            xx = 0.5 * (a + b)
        e = _rk4(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, xx)
        fx = _phi(f, sgn, stuck, e[3], e[5]) if j == 3 else _phi(f, sgn, stuck, e[4], e[6])
        if _happened(stuck, fx):
            b = xx
            fb = fx
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            a = xx
            fa = fx
            if side == 1:
                fb *= 0.5
            side = 1
        it += 1
    return b


@njit(cache=True, nogil=True)
def _substep(pp, s, uR, uL, t, h):
    """model.c substep on s = [t, x, y, theta, v, omega] (s[0] untouched): RK4 in the modes of
    the segment start; where a speed reaches 0 or a stuck speed breaks away, the step is cut at
    the located instant, that speed set to exactly 0 and the rest integrated in the new modes."""
    fv_on = pp[10] > 0
    fw_on = pp[11] > 0
    events = 0
    while h > 0:
        # begin_segment (L_a = 0: the currents are the quasi-static ones)
        x, y, th, v, w = s[1], s[2], s[3], s[4], s[5]
        Fv0 = Mw0 = 0.0
        if (fv_on and v == 0.0) or (fw_on and w == 0.0):
            qR, qL = _qs_currents(pp, uR, uL, v, w)
            Fv0, Mw0 = _forces_at_rest(pp, math.sin(t), math.cos(t), qR, qL)
        sv, stuck_v = _decide_mode(v, pp[10], Fv0)
        sw, stuck_w = _decide_mode(w, pp[11], Mw0)
        e = _rk4(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, h)
        tau = h
        hit = False
        if events < MAX_EVENTS:
            if fv_on:
                phi = _phi(pp[10], sv, stuck_v, e[3], e[5])
                if _happened(stuck_v, phi):
                    tj = _locate(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, h, 3, phi)
                    if not hit or tj < tau:
                        tau = tj
                    hit = True
            if fw_on:
                phi = _phi(pp[11], sw, stuck_w, e[4], e[6])
                if _happened(stuck_w, phi):
                    tj = _locate(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, h, 4, phi)
                    if not hit or tj < tau:
                        tau = tj
                    hit = True
        if tau < h:
            e = _rk4(pp, uR, uL, t, x, y, th, v, w, sv, sw, stuck_v, stuck_w, tau)
        s[1], s[2], s[3], s[4], s[5] = e[0], e[1], e[2], e[3], e[4]
        if not hit:
            return
        # a sliding speed that has reached 0 is 0
        if fv_on and not stuck_v and _happened(stuck_v, _phi(pp[10], sv, stuck_v, e[3], e[5])):
            s[4] = 0.0
        if fw_on and not stuck_w and _happened(stuck_w, _phi(pp[11], sw, stuck_w, e[4], e[6])):
            s[5] = 0.0
        events += 1
        t += tau
        h -= tau


@njit(cache=True, nogil=True)
def plant_step(pp, s, uR, uL, dt, n):
    """One communication step of state s = [t, x, y, theta, v, omega]: n substeps of model.c's
    doStep (inputs clipped to u_max, held), t advanced by dt."""
    lim = pp[14]
    if lim > 0.0:
        uR = min(max(uR, -lim), lim)
        uL = min(max(uL, -lim), lim)
    h = dt / n
    t0 = s[0]
    for k in range(n):
        _substep(pp, s, uR, uL, t0 + k * h, h)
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
