"""Coulomb friction at v = 0 and omega = 0: reversals, sticking and breakaway located inside the step.

Independent expectations: scipy's DOP853 with events at v = 0, omega = 0 and at the breakaway
thresholds |F| = f (tests/stick_slip_reference.py, written from the equations, rtol 1e-12), and
closed forms (a robot held by static friction does not move at all; from rest above the
breakaway force the speed follows the first-order response of the linear dynamics).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from stick_slip_reference import StickSlipReference, run_stick_slip
from wmr_cosim.plant_fmus import PlantFMU, PlantParams


def u_sines(t: float) -> tuple[float, float]:
    """Voltages of two frequencies: v and omega reverse several times in 5 s."""
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def run_fmu(fmu_path, params, u_of_t, dt, n):
    with PlantFMU(fmu_path, params) as plant:
        return np.array([plant.step(*u_of_t(plant.time), dt)[:5] for _ in range(n)])


@pytest.fixture(scope="module")
def reversals():
    """The reference for u_sines over 5 s at 1 ms steps, with its number of mode changes."""
    return run_stick_slip(PlantParams(), u_sines, 1e-3, 5000)


def normalised_error(got, ref):
    return np.abs(got - ref).max(axis=0) / np.abs(ref).max(axis=0)


def test_the_inputs_reverse_v_and_omega_several_times(reversals):
    ref, events = reversals
    for col in (3, 4):
        assert np.count_nonzero(np.diff(np.sign(ref[:, col])) != 0) >= 3, col
    assert events >= 6


def test_reversals_are_fourth_order_accurate_at_the_default_h_max(fmu_path, reversals):
    """Measured: 9.6e-10 at h_max = 1e-3 (in v), 3.7e-12 at 2.5e-4: a ratio of 262 for a 4x
    smaller step (4^4 = 256). With sign(v) switching inside a substep it was 1.2e-3 and 3.0e-4
    (first order). The issue asks for <= 1e-5; 1e-8 allows 10x the measured figure."""
    ref, _ = reversals
    assert PlantParams().h_max == 1e-3
    err = normalised_error(run_fmu(fmu_path, {}, u_sines, 1e-3, 5000), ref)
    assert err.max() <= 1e-8, err
    fine = normalised_error(run_fmu(fmu_path, {"h_max": 2.5e-4}, u_sines, 1e-3, 5000), ref)
    assert err.max() / fine.max() > 60, (err, fine)  # first order would give 4


def test_a_robot_held_by_static_friction_does_not_move(fmu_path):
    """Below the breakaway force (|F| <= f) nothing moves, not by a rounding error: v, omega
    exactly 0 and the pose exactly the start pose, disturbance included."""
    p = PlantParams()
    u_break = p.f_v * p.r_a * p.r / (2 * p.n_g * p.k_tau)  # both wheels: F = 2 n_g k_tau u / (r_a r) = f_v
    u = 0.9 * u_break - p.d_v * p.r_a * p.r / (2 * p.n_g * p.k_tau)
    with PlantFMU(fmu_path, x0=1.5, y0=-0.5, theta0=0.3) as plant:
        out = np.array([plant.step(u, u, 2e-3) for _ in range(1000)])
    assert np.all(out[:, 3:5] == 0.0)
    assert np.all(out[:, :3] == [1.5, -0.5, 0.3])


def test_breakaway_from_rest_follows_the_first_order_response(fmu_path):
    """No disturbance, equal voltages above the breakaway force: omega stays exactly 0 and
    m v' = F0 - f_v - (b_v + 2 n_g^2 k_tau k_b / (r_a r^2)) v from v = 0, in closed form."""
    params = {"d_v": 0.0, "d_w": 0.0}
    p = PlantParams(**params)
    u = 1.0
    F0 = 2 * p.n_g * p.k_tau * u / (p.r_a * p.r)
    lam = p.b_v + 2 * p.n_g ** 2 * p.k_tau * p.k_b / (p.r_a * p.r ** 2)
    dt, n = 2e-3, 250
    with PlantFMU(fmu_path, params) as plant:
        out = np.array([plant.step(u, u, dt) for _ in range(n)])
    t = dt * np.arange(1, n + 1)
    v = (F0 - p.f_v) / lam * -np.expm1(-lam * t / p.m)
    x = (F0 - p.f_v) / lam * (t + np.expm1(-lam * t / p.m) * p.m / lam)
    assert np.all(out[:, 4] == 0.0)
    # RK4 at h = 1 ms on a mode of rate lam/m = 33 1/s: measured 3.9e-9 of the speed's range
    assert np.abs(out[:, 3] - v).max() <= 2e-8 * v.max()
    assert np.abs(out[:, 0] - x).max() <= 2e-8 * x.max()


def test_stop_stick_and_break_away_inside_a_step(fmu_path):
    """Drive, switch off (the robot stops and sticks), then hold a voltage just under the
    breakaway force: the disturbance -d_v sin t pushes the force over f_v at an instant that
    is no step boundary (sin t = -0.05/d_v after t = pi), 10 ms steps of ten substeps each."""
    p = PlantParams()
    u_hold = (p.f_v - 0.05) * p.r_a * p.r / (2 * p.n_g * p.k_tau)  # F = f_v - 0.05 - d_v sin t

    def u_of_t(t):
        return (4.0, 2.0) if t < 0.5 - 1e-9 else ((0.0, 0.0) if t < 1.5 - 1e-9 else (u_hold, u_hold))

    dt, n = 1e-2, 500
    t_release = math.pi + math.asin(0.05 / p.d_v)  # sin t = -0.5
    ref, events = run_stick_slip(p, u_of_t, dt, n)
    got = run_fmu(fmu_path, {}, u_of_t, dt, n)
    t = dt * np.arange(1, n + 1)
    stuck = (t > 1.0) & (t < t_release - dt)
    assert np.all(got[stuck, 3] == 0.0) and np.all(got[stuck, 4] == 0.0)
    assert np.all(np.diff(got[stuck, 0]) == 0.0)
    assert np.all(got[t > t_release + dt, 3] > 0) and np.all(got[t > 1.0, 4] == 0.0)
    assert events == 3  # v sticks, omega sticks (equal voltages: |M| = |d_w cos t| <= f_w), v breaks away
    assert normalised_error(got, ref).max() <= 2e-8  # measured 4.0e-9 (in v)


def test_reference_breaks_away_where_the_force_leaves_the_band():
    """The test's own reference: release at the instant the closed form gives (a check of the
    expectation itself, rather than of the FMU)."""
    p = PlantParams()
    u_hold = (p.f_v - 0.05) * p.r_a * p.r / (2 * p.n_g * p.k_tau)
    ref = StickSlipReference(p, t0=3.0)
    t_release = math.pi + math.asin(0.05 / p.d_v)
    ref.step(u_hold, u_hold, t_release - 3.0 - 1e-6)
    assert ref.s[3] == 0.0 and ref.events == 0
    ref.step(u_hold, u_hold, 2e-6)
    assert ref.s[3] > 0 and ref.events == 1
