"""The numpy/pure-Python reference plant against independent expectations.

Independent expectations used here: a tight-tolerance scipy solution of the
ODEs written out afresh below (not the reference's code), closed-form steady
states, and the convergence orders the scheme must show.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wmr_cosim.plant_fmus import PlantParams, ReferencePlant


def u_sines(t: float) -> tuple[float, float]:
    """Voltages of different frequencies: v and omega both change sign in 5 s."""
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def fine_solution(p: PlantParams, u_of_t, dt: float, n: int, state0) -> np.ndarray:
    """DOP853 at rtol = atol = 1e-12 of the plant ODEs, inputs held over each [k dt, (k+1) dt].

    States (x, y, theta, v, omega) and, when L_a > 0, (i_R, i_L) with
    L_a di/dt = u - r_a i - k_b n_g omega_wheel.  Coulomb friction must be 0
    (sign() would defeat the adaptive solver).  Returns the states at the n step ends.
    """
    assert p.f_v == 0 and p.f_w == 0
    back_emf = p.k_b * p.n_g
    torque = p.n_g * p.k_tau

    def rhs(t, s, uR, uL):
        x, y, th, v, w = s[:5]
        wR = (v + p.R * w) / p.r
        wL = (v - p.R * w) / p.r
        if p.L_a > 0:
            iR, iL = s[5], s[6]
        else:
            iR = (uR - back_emf * wR) / p.r_a
            iL = (uL - back_emf * wL) / p.r_a
        force = torque * (iR + iL) / p.r
        moment = p.R * torque * (iR - iL) / p.r
        out = [v * math.cos(th), v * math.sin(th), w,
               (force - p.b_v * v - p.d_v * math.sin(t)) / p.m,
               (moment - p.b_w * w - p.d_w * math.cos(t)) / p.J]
        if p.L_a > 0:
            out += [(uR - p.r_a * iR - back_emf * wR) / p.L_a,
                    (uL - p.r_a * iL - back_emf * wL) / p.L_a]
        return out

    s = np.asarray(state0, float)
    res = np.empty((n, len(s)))
    for k in range(n):
        uR, uL = u_of_t(k * dt)
        sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), s, method="DOP853", rtol=1e-12,
                        atol=1e-12, args=(uR, uL))
        assert sol.success
        s = sol.y[:, -1]
        res[k] = s
    return res


def run_reference(p: PlantParams, u_of_t, dt: float, n: int, with_currents: bool = False) -> np.ndarray:
    plant = ReferencePlant.create(p)
    rows = []
    for k in range(n):
        plant.step(*u_of_t(k * dt), dt)
        s = plant.s
        row = [s.x, s.y, s.theta, s.v, s.omega]
        if with_currents:
            row += list(plant.currents())
        rows.append(row)
    return np.array(rows)


def rest_state(p: PlantParams) -> list[float]:
    """At rest with zero voltage; with L_a > 0 also the (zero) currents."""
    return [0.0] * (7 if p.L_a > 0 else 5)


# -- parameters -----------------------------------------------------------------
def test_defaults_are_the_papers_section_5():
    p = PlantParams()
    k_u1 = 10 * 0.2639 / 1.6
    assert p.k_u1 == pytest.approx(1.649375, rel=1e-15)
    assert (p.m, p.J, p.R, p.r, p.r_a, p.k_b, p.k_tau, p.n_g) == (9, 5, 0.2, 0.05, 1.6, 0.019, 0.2639, 10)
    assert p.b_v == p.b_w == 30 * k_u1 and p.f_v == p.f_w == 4 * k_u1
    assert (p.d_v, p.d_w, p.L_a, p.u_max, p.h_max) == (0.1, 0.1, 0.0, 0.0, 1e-3)


@pytest.mark.parametrize("name,value", [
    ("m", 0.0), ("J", -1.0), ("R", 0.0), ("r", -0.05), ("r_a", 0.0), ("n_g", 0.0),
    ("k_tau", -0.1), ("h_max", 0.0), ("L_a", -1e-3), ("b_v", -1.0), ("u_max", -2.0),
    ("m", math.nan), ("d_v", math.inf),
])
def test_unphysical_parameters_are_rejected(name, value):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        ReferencePlant.create(**{name: value})


def test_nonfinite_input_and_bad_step_rejected():
    plant = ReferencePlant.create()
    with pytest.raises(ValueError, match="non-finite"):
        plant.step(math.nan, 0.0, 1e-3)
    with pytest.raises(ValueError, match="step"):
        plant.step(1.0, 1.0, 0.0)


# -- against a fine solution ----------------------------------------------------
NO_COULOMB = PlantParams(f_v=0.0, f_w=0.0)
DT, T_FINE = 8e-3, 5.0
N_FINE = round(T_FINE / DT)


@pytest.fixture(scope="module")
def fine_L0():
    return fine_solution(NO_COULOMB, u_sines, DT, N_FINE, rest_state(NO_COULOMB))


def test_profile_crosses_zero(fine_L0):
    """The test signal really makes v and omega change sign (several times)."""
    for col in (3, 4):
        assert np.count_nonzero(np.diff(np.sign(fine_L0[:, col]))) >= 2


def test_reference_matches_fine_solution_at_default_step(fine_L0):
    # RK4 at the default h = 1e-3 on dynamics with |lambda| <= ~35 1/s: global error ~ C h^4,
    # C from the order test below: ~1e-9 of the signal scale (measured 9.8e-10, in v);
    # 5e-9 leaves room and still catches any wrong term (those are >= 1e-4).
    assert PlantParams().h_max == 1e-3
    ref = run_reference(NO_COULOMB, u_sines, DT, N_FINE)
    scale = np.abs(fine_L0).max(axis=0)
    err = np.abs(ref - fine_L0).max(axis=0)
    assert np.all(err <= 5e-9 * scale), err


def test_reference_is_fourth_order(fine_L0):
    errs = []
    for h in (4e-3, 2e-3, 1e-3):  # 2, 4, 8 substeps per 8 ms step
        ref = run_reference(replace(NO_COULOMB, h_max=h), u_sines, DT, N_FINE)
        errs.append(np.abs(ref - fine_L0).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), (errs, orders)


def test_reference_with_inductance_matches_fine_solution():
    """L_a = 1e-3 H (tau_e = 0.625 ms): the exponential current update with
    di_qs/dt frozen per substep is first-order in h; at h = 1e-4 the measured
    error is ~5e-6 m/s and ~3e-5 A (of ~1 m/s and ~2 A)."""
    p = replace(NO_COULOMB, L_a=1e-3)
    n = round(2.0 / DT)
    fine = fine_solution(p, u_sines, DT, n, rest_state(p))
    errs = {}
    for h in (1e-3, 1e-4):
        ref = run_reference(replace(p, h_max=h), u_sines, DT, n, with_currents=True)
        errs[h] = np.abs(ref - fine).max(axis=0)
    e = errs[1e-4]
    assert e[3] < 2e-5 and e[4] < 2e-6 and max(e[5], e[6]) < 1e-4, e
    assert np.all(errs[1e-3][3:] > 5 * errs[1e-4][3:]), errs  # converges at least first order


def test_inductance_to_zero_converges_to_algebraic_model():
    """Same steps, L_a -> 0: the difference to the L_a = 0 run falls like L_a
    (no Coulomb friction, whose sign chattering would add an O(h f/m) floor)."""
    dt, n = 1e-3, 2000
    base = run_reference(NO_COULOMB, u_sines, dt, n, with_currents=True)
    errs = []
    for La in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        run = run_reference(replace(NO_COULOMB, L_a=La), u_sines, dt, n, with_currents=True)
        errs.append(np.abs(run - base).max())
    errs = np.array(errs)
    assert np.all(np.diff(errs) < 0), errs
    # once tau_e = L_a/r_a << h_max the error is proportional to L_a
    ratios = errs[2:-1] / errs[3:]
    assert np.all((ratios > 8) & (ratios < 12)), errs
    assert errs[-1] < 5e-5  # worst component: the currents [A]


# -- closed-form steady states -----------------------------------------------------
def settle(p: PlantParams, uR: float, uL: float, T: float, dt: float = 0.01) -> ReferencePlant:
    plant = ReferencePlant.create(p)
    for _ in range(round(T / dt)):
        plant.step(uR, uL, dt)
    return plant


def test_steady_state_without_friction_and_disturbance():
    # back-EMF balances the voltage: omega_wheel = u / (k_b n_g), no current
    p = PlantParams(b_v=0.0, b_w=0.0, f_v=0.0, f_w=0.0, d_v=0.0, d_w=0.0, h_max=1e-3)
    uR, uL = 6.0, 4.0
    plant = settle(p, uR, uL, T=20.0)  # slowest time constant J r^2 r_a / (2 R^2 n_g^2 k_tau k_b) = 0.5 s
    out = plant.outputs()
    assert out["omega_R"] == pytest.approx(uR / (p.k_b * p.n_g), rel=1e-10)
    assert out["omega_L"] == pytest.approx(uL / (p.k_b * p.n_g), rel=1e-10)
    assert abs(out["i_R"]) < 1e-9 and abs(out["i_L"]) < 1e-9


def test_steady_state_with_viscous_friction_only():
    p = PlantParams(f_v=0.0, f_w=0.0, d_v=0.0, d_w=0.0, h_max=1e-3)
    uR, uL = 6.0, 4.0
    plant = settle(p, uR, uL, T=5.0)
    # by hand: c = n_g k_tau / r_a, g = k_b n_g,
    #   sum of wheel forces = b_v v:   c (uR + uL - 2 g v / r) / r = b_v v
    #   moment            = b_w omega: R c (uR - uL - 2 g R omega / r) / r = b_w omega
    c, g = p.n_g * p.k_tau / p.r_a, p.k_b * p.n_g
    v = c * (uR + uL) / p.r / (p.b_v + 2 * c * g / p.r ** 2)
    w = p.R * c * (uR - uL) / p.r / (p.b_w + 2 * c * g * p.R ** 2 / p.r ** 2)
    out = plant.outputs()
    assert out["v"] == pytest.approx(v, rel=1e-10)
    assert out["omega"] == pytest.approx(w, rel=1e-10)
    assert out["i_R"] == pytest.approx((uR - g * (v + p.R * w) / p.r) / p.r_a, rel=1e-9)
    assert out["i_L"] == pytest.approx((uL - g * (v - p.R * w) / p.r) / p.r_a, rel=1e-9)


def test_supply_limit_clips_voltages():
    p = PlantParams(u_max=3.0, h_max=1e-3)
    clipped = settle(p, 10.0, -10.0, T=1.0)
    direct = settle(replace(p, u_max=0.0), 3.0, -3.0, T=1.0)
    assert clipped.outputs() == direct.outputs()
