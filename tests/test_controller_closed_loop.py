"""Closed loop with the Python plant reference (direct calls, no bus, no FMU), paper gains and states."""
import math

import numpy as np
import pytest

from wmr_cosim.controller import AdaptiveController, ControllerParams, Ellipse, pose_from_chained
from wmr_cosim.controller.oracle import chained_matrices, true_f_from_telemetry
from wmr_cosim.cosim.direct import PAPER_ADJACENCY, PAPER_TRAJECTORIES, PAPER_X0, direct_closed_loop
from wmr_cosim.plant_fmus import PlantParams, ReferencePlant

DT = 0.002


def _paper(rho, duration, **kw):
    return direct_closed_loop(ControllerParams(rho=rho), [Ellipse(a, b) for a, b in PAPER_TRAJECTORIES],
                              list(PAPER_X0), PAPER_ADJACENCY, DT, duration, **kw)


@pytest.fixture(scope="module")
def cooperative():
    return _paper(2.0, 60.0)


@pytest.fixture(scope="module")
def decentralized():
    return _paper(0.0, 60.0)


@pytest.mark.parametrize("which", ["cooperative", "decentralized"])
def test_sixty_seconds_track_without_crossing_a_barrier(which, request):
    res = request.getfixturevalue(which)
    assert np.all(res.z_ratio_max < 1.0), res.z_ratio_max
    late, early = res.pos_rms(50, 60), res.pos_rms(20, 30)
    assert np.all(late < 0.015), late
    assert np.all(late < early), (late, early)


def test_cooperative_weights_reach_consensus(cooperative, decentralized):
    coop, dec = cooperative.consensus_spread(), decentralized.consensus_spread()
    assert coop < 0.15
    assert coop < dec / 3, (coop, dec)


def test_numba_kernel_equals_numpy_path():
    a = _paper(2.0, 2.0, backend="numba")
    b = _paper(2.0, 2.0, backend="numpy")
    for Wa, Wb in zip(a.W, b.W):
        assert np.allclose(Wa, Wb, rtol=1e-8, atol=1e-10)
    assert np.allclose(a.pos_err, b.pos_err, rtol=1e-8, atol=1e-11)
    assert np.allclose(a.beta, b.beta, rtol=1e-10)


def test_beta_projection_never_leaves_its_box():
    # aggressive adaptation gains so the projection is exercised
    p = ControllerParams(gamma_beta=(50.0, 20.0), beta_box=(0.9, 1.1))
    res = direct_closed_loop(p, [Ellipse(0.8, 1.0)], [PAPER_X0[0]], [[0]], DT, 5.0)
    nominal = np.array([20.0, 4.0])
    assert np.all(res.beta_min[0] >= 0.9 * nominal - 1e-12) and np.all(res.beta_max[0] <= 1.1 * nominal + 1e-12)
    # the box was actually reached
    assert np.any(np.isclose(res.beta_min[0], 0.9 * nominal)) or np.any(np.isclose(res.beta_max[0], 1.1 * nominal))


def test_frozen_beta_stays_nominal_and_static_controller_keeps_weights():
    p = ControllerParams(freeze_beta=True)
    learned = direct_closed_loop(p, [Ellipse(0.8, 1.0)], [PAPER_X0[0]], [[0]], DT, 20.0)
    assert np.array_equal(learned.beta[0], [20.0, 4.0])
    W0 = [learned.W[0].copy()]
    static = direct_closed_loop(p, [Ellipse(0.8, 1.0)], [PAPER_X0[0]], [[0]], DT, 3.0, W0=W0, learn=False)
    assert np.array_equal(static.W[0], W0[0])
    assert np.all(static.z_ratio_max < 1.0)


def test_oracle_f_satisfies_the_error_dynamics():
    """(31): M1 z3' = f - C1 z3 + tau~ - B1 u, with f from the oracle, along a closed-loop run."""
    plant_p = PlantParams(h_max=DT / 4)
    traj = Ellipse(1.0, 0.8)
    x, y, th = pose_from_chained(*PAPER_X0[1])
    plant = ReferencePlant.create(plant_p, x0=x, y0=y, theta0=th)
    ctrl = AdaptiveController(ControllerParams(varrho_tau=0.0), traj, DT, backend="numpy")
    ku1 = plant_p.k_u1
    rows = []
    for k in range(1500):
        t = k * DT
        s = plant.s
        u = ctrl.step(t, (s.x, s.y, s.theta), (s.v, s.omega))
        tel = ctrl.tel.copy()
        f = true_f_from_telemetry(plant_p, tel, s.v, s.omega)
        rows.append((t, tel, f, np.array(u), s.v, s.omega))
        plant.step(u[0], u[1], DT)
    # the balance is f ~ Lambda^T B u (both about 1 V-equivalent per unit: 50x the tolerance below); the
    # residual of (31) is at most 0.46 % of |f| here (finite-difference z3', h_max = dt / 4): 1 % allowed
    for k in range(300, 1400, 7):
        t, tel, f, u, v, w = rows[k]
        z3 = tel[2:4]
        dz3 = (rows[k + 1][1][2:4] - rows[k - 1][1][2:4]) / (2 * DT)
        x3, dx3 = tel[17], tel[16]
        M1, C1, _ = chained_matrices(plant_p, x3, dx3)
        Lam = np.array([[x3, 1.0], [1.0, 0.0]])
        B = np.array([[1 / plant_p.r, 1 / plant_p.r], [plant_p.R / plant_p.r, -plant_p.R / plant_p.r]])
        tau_d = Lam.T @ np.array([0.1 * math.sin(t), 0.1 * math.cos(t)]) / ku1
        lhs = M1 @ dz3
        rhs = f - C1 @ z3 - tau_d - Lam.T @ B @ u
        tol = 0.01 * np.abs(f).max()
        assert np.allclose(lhs, rhs, rtol=0, atol=tol), (t, lhs, rhs)
        assert np.abs(Lam.T @ B @ u).max() > 10 * tol  # a comparison of large terms, not of two zeros
