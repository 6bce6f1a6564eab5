"""One control step of AdaptiveController, both backends, against an independent reference.

The reference below is written from the formulas of controller/adaptive.py's docstring
(the docs/errata.md corrections of (37), (39) and the projected beta law) in matrix form: u solves
Lambda B(beta) u = tau with numpy's linear solver, Phi is the direct sum over all 2160
centres (RBFNetwork.phi_direct, not the lattice product or the numba loops), the chained
transform is written out here. Only kinematics.kinematic_laws (xi_v and its derivative,
checked in test_controller_units against finite differences) is shared.

Also: barrier checks exactly at the barrier (dyadic bounds and a straight-line reference
make z exactly equal to l_e), argument checks, telemetry layout, checkpoint arrays. Run with
NUMBA_DISABLE_JIT=1 too (tools/mutation does, for controller/fast.py): the numba kernel
then runs as Python.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_cosim.controller import (AdaptiveController, BarrierViolation, ControllerParams, Ellipse, FunctionTrajectory,
                                  RBFNetwork, pose_from_chained)
from wmr_cosim.controller import adaptive as A
from wmr_cosim.controller.kinematics import kinematic_laws, velocity_from_chained
from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2

DT = 0.002
BACKENDS = ["numpy", "numba"]


def lissajous(t):
    a, b, w1, w2 = 1.1, 0.7, 1.0, 2.0
    p = (a * math.cos(w1 * t) + 0.2, b * math.sin(w2 * t) + 0.6 * math.sin(w1 * t))
    out = [p]
    for k in range(1, 5):
        out.append((a * w1 ** k * math.cos(w1 * t + k * math.pi / 2),
                    b * w2 ** k * math.sin(w2 * t + k * math.pi / 2) + 0.6 * w1 ** k * math.sin(w1 * t + k * math.pi / 2)))
    return tuple(out)


def reference_step(p, traj, dt, st, t, pose, vel, nbrs, learn=True):
    """Expected (u, W, beta, varrho, tel-dict) of one step from state st (dict of arrays)."""
    x, y, th = pose
    v, om = vel
    x1, x2, x3 = th, x * math.cos(th) + y * math.sin(th), x * math.sin(th) - y * math.cos(th)
    xi = np.array([om, v - x3 * om])
    varrho = st["varrho"].copy()
    if st["k"] > 0:
        raw = (xi - st["xi_prev"]) / dt
        varrho = varrho + dt / (p.varrho_tau + dt) * (raw - varrho) if p.varrho_tau > 0 else raw
    ref = traj.chained(t)
    kin = kinematic_laws(p, ref, (x1, x2, x3), xi, varrho)
    z3 = kin.xi_v - xi
    X = np.array([kin.xi_v[0], kin.xi_v[1], kin.dxi_v[0], kin.dxi_v[1], x2 * xi[0], x3])
    phi = RBFNetwork(p.rbf).phi_direct(X)
    W = st["W"]
    fhat = W.T @ phi
    l31, l32 = p.l_e[2], p.l_e[3]
    D = np.array([l31 ** 2 - z3[0] ** 2, l32 ** 2 - z3[1] ** 2])
    s = np.sum(z3 * (kin.dxi_v - varrho) / D) + np.sum(np.array([p.k41, p.k42]) * z3 ** 2 / D)
    tau = fhat + np.array(p.Kv) * z3 + p.k_s * np.sign(z3) + z3 / (z3 @ z3 + p.eps_pinv ** 2) * s
    Lam = np.array([[x3, 1.0], [1.0, 0.0]])
    b1, b2 = st["beta"]
    B = np.array([[b1, b1], [b2, -b2]])
    u = np.linalg.solve(Lam @ B, tau)
    W_new = W.copy()
    if learn:
        cons = sum(a * (W - Wj) for a, Wj in nbrs.values()) if nbrs else 0.0
        W_new = W + dt * (p.gamma_w * np.outer(phi, z3) - p.rho * cons)
    beta = st["beta"].copy()
    if not p.freeze_beta:
        U = np.diag([u[0] + u[1], u[0] - u[1]])
        rate = -np.array(p.gamma_beta) * (U.T @ (Lam @ z3))
        nominal = np.array([1 / p.nominal_r, p.nominal_R / p.nominal_r])
        lo, hi = p.beta_box[0] * nominal, p.beta_box[1] * nominal
        beta = np.clip(beta + dt * rate, lo, hi)  # Proj: a rate pushing out of the box is dropped
    tel = {"z": [ref[REF_X3] - x3, kin.z2, z3[0], z3[1]],
           "ratio": [abs(ref[REF_X3] - x3) / p.l_e[0], abs(kin.z2) / p.l_e[1], abs(z3[0]) / l31, abs(z3[1]) / l32],
           "fhat": fhat, "u": u, "X": X, "xv": kin.xi_v, "dxv": kin.dxi_v, "xi": xi, "varrho": varrho,
           "beta": beta, "x1e": [kin.x1e]}
    return u, W_new, beta, varrho, tel


TEL = {"z": A.TEL_Z, "ratio": A.TEL_RATIO, "fhat": A.TEL_FHAT, "u": A.TEL_U, "X": A.TEL_X, "xv": A.TEL_XV,
       "dxv": A.TEL_DXV, "xi": A.TEL_XI, "varrho": slice(A.TEL_VR1, A.TEL_VR2 + 1), "beta": A.TEL_BETA,
       "x1e": slice(A.TEL_X1E, A.TEL_X1E + 1)}


def _cases():
    """(name, params, trajectory, t, chained offsets, velocity offsets, k, beta factor, learn)."""
    base = ControllerParams()
    return [
        ("ellipse-k0", base, Ellipse(0.8, 1.0), 0.7, (0.02, -0.01, 0.03), (0.05, -0.1), 0, (1.0, 1.0), True),
        ("ellipse-k5", base, Ellipse(1.0, 0.8), 2.3, (-0.04, 0.02, -0.05), (-0.2, 0.15), 5, (1.1, 0.9), True),
        ("phase", base, Ellipse(1.2, 1.0, phase=0.3), 4.1, (0.03, 0.03, 0.02), (0.1, 0.3), 3, (0.8, 1.3), True),
        ("lissajous", base, FunctionTrajectory(lissajous), 1.3, (0.01, -0.02, 0.04), (-0.1, 0.05), 2, (1.0, 1.0), True),
        ("no-filter", ControllerParams(varrho_tau=0.0), Ellipse(0.8, 1.0), 3.3, (0.02, 0.01, -0.02), (0.1, -0.2), 4,
         (1.2, 1.1), True),
        ("frozen-beta", ControllerParams(freeze_beta=True), Ellipse(0.8, 1.0), 1.1, (0.01, 0.02, 0.01), (0.2, 0.1), 1,
         (0.7, 1.4), True),
        ("static", base, Ellipse(1.0, 0.8), 5.0, (-0.02, 0.02, 0.02), (0.05, 0.05), 7, (1.0, 1.0), False),
        ("heading+2pi", base, Ellipse(0.8, 1.0), 0.9, (0.02 + 2 * math.pi, 0.01, 0.01), (0.1, 0.1), 1, (1.0, 1.0), True),
        ("heading-2pi", base, Ellipse(0.8, 1.0), 0.9, (0.02 - 4 * math.pi, 0.01, 0.01), (0.1, 0.1), 1, (1.0, 1.0), True),
        # beta on the box: a rate pushing outwards is dropped, inwards it moves
        ("beta-lo", ControllerParams(gamma_beta=(50.0, 20.0)), Ellipse(0.8, 1.0), 0.4, (0.03, -0.02, 0.05), (0.4, -0.3),
         2, (0.5, 0.5), True),
        ("beta-hi", ControllerParams(gamma_beta=(50.0, 20.0)), Ellipse(0.8, 1.0), 0.4, (0.03, -0.02, 0.05), (0.4, -0.3),
         2, (2.0, 2.0), True),
        ("beta-hi-neg", ControllerParams(gamma_beta=(50.0, 20.0)), Ellipse(0.8, 1.0), 0.4, (-0.03, 0.02, -0.05),
         (-0.4, 0.3), 2, (2.0, 2.0), True),
        ("beta-lo-neg", ControllerParams(gamma_beta=(50.0, 20.0)), Ellipse(0.8, 1.0), 0.4, (-0.03, 0.02, -0.05),
         (-0.4, 0.3), 2, (0.5, 0.5), True),
        # beta2 on the upper bound with an outward (positive) rate: the projection drops it
        ("beta-hi-out", ControllerParams(gamma_beta=(50.0, 20.0)), Ellipse(0.8, 1.0), 0.4, (0.03, -0.02, 0.05),
         (1.0, 0.0), 2, (2.0, 2.0), True),
    ]


CASES = _cases()


def _setup(case, backend, seed):
    name, p, traj, t, dxc, dvel, k, bf, learn = case
    rng = np.random.default_rng(seed)
    r = traj.chained(t)
    pose = pose_from_chained(r[REF_X1] + dxc[0], r[REF_X2] + dxc[1], r[REF_X3] + dxc[2])
    v, w = velocity_from_chained(r[REF_X3], r[REF_XI1], r[REF_XI2])
    vel = (v + dvel[0], w + dvel[1])
    N = p.rbf.size
    W = rng.normal(scale=0.5, size=(N, 2))
    nbrs = {1: (0.3, rng.normal(size=(N, 2))), 4: (1.7, rng.normal(size=(N, 2)))}
    c = AdaptiveController(p, traj, DT, backend=backend, W0=W, learn=learn, neighbours={j: a for j, (a, _) in nbrs.items()})
    for j, (_, Wj) in nbrs.items():
        c.set_neighbour(j, Wj)
    nominal = np.array([1 / p.nominal_r, p.nominal_R / p.nominal_r])
    c.beta[:] = np.array(bf) * nominal
    c.xi_prev[:] = rng.normal(scale=0.1, size=2) + [w, v]
    c.varrho[:] = rng.normal(scale=0.3, size=2)
    c.k = k
    st = {"W": W.copy(), "beta": c.beta.copy(), "xi_prev": c.xi_prev.copy(), "varrho": c.varrho.copy(), "k": k}
    return c, st, p, traj, t, pose, vel, nbrs, learn


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_one_step_equals_the_reference(case, backend):
    c, st, p, traj, t, pose, vel, nbrs, learn = _setup(case, backend, seed=len(case[0]))
    u_exp, W_exp, beta_exp, varrho_exp, tel_exp = reference_step(p, traj, DT, st, t, pose, vel, nbrs, learn)
    u = c.step(t, pose, vel)
    assert np.allclose(u, u_exp, rtol=1e-9, atol=1e-9), (u, u_exp)
    assert np.allclose(c.W, W_exp, rtol=1e-9, atol=1e-12)
    assert np.allclose(c.beta, beta_exp, rtol=1e-12, atol=0)
    assert np.allclose(c.varrho, varrho_exp, rtol=1e-9, atol=1e-12)
    for key, sl in TEL.items():
        assert np.allclose(c.tel[sl], tel_exp[key], rtol=1e-9, atol=1e-10), key
    assert c.k == st["k"] + 1 and np.allclose(c.xi_prev, tel_exp["xi"], rtol=1e-13, atol=1e-15)
    if case[0] == "static":
        assert np.array_equal(c.W, st["W"])
    if p.freeze_beta:
        assert np.array_equal(c.beta, st["beta"])


def test_beta_cases_really_exercise_the_projection():
    """Each beta-box case pushes outwards in at least one component (so projection matters) and
    the clipped result differs from an unprojected Euler step."""
    pushed = 0
    for case in CASES:
        if not case[0].startswith("beta-"):
            continue
        c, st, p, traj, t, pose, vel, nbrs, learn = _setup(case, "numpy", seed=len(case[0]))
        _, _, beta_exp, _, _ = reference_step(p, traj, DT, st, t, pose, vel, nbrs, learn)
        nominal = np.array([20.0, 4.0])
        on_box = np.isclose(st["beta"], 0.5 * nominal) | np.isclose(st["beta"], 2.0 * nominal)
        pushed += int(np.sum(on_box & np.isclose(beta_exp, st["beta"], rtol=0, atol=0)))
        if case[0] == "beta-hi-out":  # beta2 held on the upper bound (an outward rate was dropped)
            assert st["beta"][1] == 8.0 and beta_exp[1] == 8.0 and beta_exp[0] < 40.0
    assert pushed >= 3


def test_sign_of_an_exactly_zero_error_is_zero():
    """On the reference with x1 = x1d and omega = xi1d, z31 = 0 exactly: k_s sign(0) adds nothing."""
    traj = Ellipse(0.8, 1.0)
    t = 1.7
    r = traj.chained(t)
    pose = pose_from_chained(r[REF_X1], r[REF_X2], r[REF_X3])
    pose = (pose[0], pose[1], r[REF_X1])
    vel = (velocity_from_chained(r[REF_X3], r[REF_XI1], r[REF_XI2])[0] + 0.05, r[REF_XI1])
    out = []
    for ks in (0.5, 0.0):
        for backend in BACKENDS:
            c = AdaptiveController(ControllerParams(k_s=ks), traj, DT, backend=backend)
            c.step(t, pose, vel)
            assert c.tel[A.TEL_Z31] == 0.0 and c.tel[A.TEL_Z32] != 0.0
            out.append(c.tel[A.TEL_U].copy())
    # with z31 = 0 only the second component carries k_s: k_s sign(z32) changes tau2 by 0.5
    ks_on, ks_on2, ks_off, ks_off2 = out
    assert np.allclose(ks_on, ks_on2, rtol=1e-12) and np.allclose(ks_off, ks_off2, rtol=1e-12)
    x3 = c.tel[A.TEL_X5]
    Lam = np.array([[x3, 1.0], [1.0, 0.0]])
    B = np.array([[20.0, 20.0], [4.0, -4.0]])
    dtau = Lam @ B @ (ks_on - ks_off)
    assert np.allclose(dtau, [0.0, 0.5 * np.sign(c.tel[A.TEL_Z32])], atol=1e-9)


# --- barriers exactly at l_e: straight line x_d = t, y_d = -1 (theta_d = 0, xi1d = 0, x3d = 1) ---------
LINE = FunctionTrajectory(lambda t: ((t, -1.0), (1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)))
DYADIC = ControllerParams(l_e=(0.375, 0.25, 1.5, 1.25))


def _line_state(z1=0.0, z2=0.0, z31=0.0, z32=0.0, t=0.5):
    # theta = 0: x2 = x, x3 = -y exactly; z1 = x3d - x3 = 1 + y, z2 = alpha - x2 = t - x (xi1d = 0);
    # xi_v = (0, 1) so z31 = -omega, z32 = 1 - xi2 = 1 - (v - x3 omega) (exact when omega = 0)
    omega = -z31
    return (t - z2, z1 - 1.0, 0.0), ((1.0 - z32) + (1.0 - z1) * omega, omega)


@pytest.mark.parametrize("backend", BACKENDS)
def test_barriers_are_exclusive_at_exactly_l_e(backend):
    t = 0.5
    l1, l2, l31, l32 = DYADIC.l_e

    def step(**kw):
        c = AdaptiveController(DYADIC, LINE, DT, backend=backend)
        pose, vel = _line_state(t=t, **kw)
        return c.step(t, pose, vel), c

    for kw, name in [({"z1": l1}, "z1"), ({"z1": -l1}, "z1"), ({"z2": l2}, "z2"), ({"z2": -l2}, "z2"),
                     ({"z31": l31}, "z3"), ({"z31": -l31}, "z3"), ({"z32": l32}, "z3"), ({"z32": -l32}, "z3")]:
        with pytest.raises(BarrierViolation, match=name):
            step(**kw)
    # just inside every barrier a step is taken, and the telemetry ratios are just below 1
    inside = 1 - 2.0**-20
    for kw, idx in [({"z1": l1 * inside}, A.TEL_R1), ({"z2": -l2 * inside}, A.TEL_R2),
                    ({"z31": l31 * inside}, A.TEL_R31), ({"z32": -l32 * inside}, A.TEL_R32)]:
        _, c = step(**kw)
        assert c.tel[idx] == pytest.approx(inside, rel=1e-12)
        assert c.k == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_barrier_violation_changes_nothing(backend):
    c = AdaptiveController(DYADIC, LINE, DT, backend=backend)
    c.step(0.5, *_line_state(z1=0.1, t=0.5))
    before = {k: np.array(v, copy=True) for k, v in c.state_arrays().items() if k not in ("xi_prev", "varrho")}
    with pytest.raises(BarrierViolation):
        c.step(0.502, *_line_state(z1=0.375, t=0.502))
    after = c.state_arrays()
    for k, v in before.items():
        assert np.array_equal(after[k], v), k


@pytest.mark.parametrize("which", ["z1", "z2", "z31", "z32"])
def test_a_violating_step_reports_the_errors_that_reached_the_barrier(which):
    """The step that raises puts its errors into tel's z and |z|/l_e (ratio exactly 1 at exactly l_e),
    NaN past the first one at its barrier (not computed), and leaves the rest of tel as the last
    completed step's; both backends alike."""
    l_e = dict(zip(("z1", "z2", "z31", "z32"), DYADIC.l_e))
    computed = {"z1": 1, "z2": 2, "z31": 4, "z32": 4}[which]  # z3's pair is checked together
    tels = {}
    for backend in BACKENDS:
        c = AdaptiveController(DYADIC, LINE, DT, backend=backend)
        c.step(0.5, *_line_state(z1=0.1, t=0.5))
        before = c.tel.copy()
        with pytest.raises(BarrierViolation):
            c.step(0.502, *_line_state(t=0.502, **{which: -l_e[which]}))
        tel = c.tel
        z, ratio = tel[A.TEL_Z], tel[A.TEL_RATIO]
        j = list(l_e).index(which)
        assert z[j] == -l_e[which] and ratio[j] == 1.0
        assert np.all(np.isfinite(z[:computed])) and np.all(np.isnan(z[computed:])), z
        assert np.all(np.isnan(ratio[computed:]))
        others = [i for i in range(computed) if i != j]
        assert np.all(ratio[others] < 1.0) and np.allclose(z[others], 0.0, atol=1e-12)
        np.testing.assert_array_equal(ratio[:computed], np.abs(z[:computed]) / np.array(DYADIC.l_e)[:computed])
        rest = np.ones(A.TEL_SIZE, bool)
        rest[A.TEL_Z] = rest[A.TEL_RATIO] = False
        np.testing.assert_array_equal(tel[rest], before[rest])  # f^, u, X, beta: the last completed step's
        assert c.k == 1
        tels[backend] = tel.copy()
    np.testing.assert_allclose(tels["numba"][:8], tels["numpy"][:8], rtol=0, atol=1e-12, equal_nan=True)


def test_constructor_checks():
    p, tr = ControllerParams(), Ellipse(0.8, 1.0)
    for dt in (0.0, -0.002, math.nan, math.inf):
        with pytest.raises(ValueError):
            AdaptiveController(p, tr, dt, backend="numpy")
    with pytest.raises(ValueError):
        AdaptiveController(p, tr, DT, backend="cuda")
    with pytest.raises(ValueError):
        AdaptiveController(p, tr, DT, backend="numpy", W0=np.zeros((2160, 3)))
    bad = np.zeros((2160, 2))
    bad[3, 0] = math.inf
    with pytest.raises(ValueError):
        AdaptiveController(p, tr, DT, backend="numpy", W0=bad)
    W0 = np.ones((2160, 2))
    c = AdaptiveController(p, tr, DT, backend="numpy", W0=W0)
    W0[:] = 5.0
    assert np.all(c.W == 1.0)  # a copy
    assert np.array_equal(c.beta, [20.0, 4.0])  # [1/r, R/r] nominal
    assert np.array_equal(c.beta_lo, [10.0, 2.0]) and np.array_equal(c.beta_hi, [40.0, 8.0])
    assert np.array_equal(AdaptiveController(p, tr, DT, backend="numpy").W, np.zeros((2160, 2)))


def test_w_norm_is_the_column_norm():
    W = np.random.default_rng(0).normal(size=(2160, 2))
    c = AdaptiveController(ControllerParams(), Ellipse(0.8, 1.0), DT, backend="numpy", W0=W)
    assert np.allclose(c.w_norm(), np.linalg.norm(W, axis=0), rtol=1e-13)


@pytest.mark.parametrize("backend", BACKENDS)
def test_state_arrays_round_trip_continues_identically(backend):
    tr = Ellipse(0.8, 1.0)
    p = ControllerParams()

    def pose_vel(t):
        r = tr.chained(t)
        pose = pose_from_chained(r[REF_X1] + 0.01, r[REF_X2] - 0.01, r[REF_X3] + 0.02)
        v, w = velocity_from_chained(r[REF_X3], r[REF_XI1], r[REF_XI2])
        return pose, (v + 0.02 * math.sin(9 * t), w + 0.03 * math.cos(7 * t))

    a = AdaptiveController(p, tr, DT, backend=backend)
    for k in range(8):
        a.step(k * DT, *pose_vel(k * DT))
    b = AdaptiveController(p, tr, DT, backend=backend)
    b.load_state_arrays(a.state_arrays())
    assert b.k == 8
    for k in range(8, 14):
        ua = a.step(k * DT, *pose_vel(k * DT))
        ub = b.step(k * DT, *pose_vel(k * DT))
        assert ua == ub
    assert np.array_equal(a.W, b.W) and np.array_equal(a.beta, b.beta) and np.array_equal(a.varrho, b.varrho)


def test_telemetry_slices_cover_exactly_their_entries():
    idx = list(range(A.TEL_SIZE))
    assert idx[A.TEL_Z] == [A.TEL_Z1, A.TEL_Z2, A.TEL_Z31, A.TEL_Z32]
    assert idx[A.TEL_RATIO] == [A.TEL_R1, A.TEL_R2, A.TEL_R31, A.TEL_R32]
    assert idx[A.TEL_FHAT] == [A.TEL_FH1, A.TEL_FH2] and idx[A.TEL_U] == [A.TEL_UR, A.TEL_UL]
    assert idx[A.TEL_X] == [A.TEL_X0, A.TEL_X1, A.TEL_X2, A.TEL_X3, A.TEL_X4, A.TEL_X5]
    assert idx[A.TEL_XV] == [A.TEL_XV1, A.TEL_XV2] and idx[A.TEL_DXV] == [A.TEL_DXV1, A.TEL_DXV2]
    assert idx[A.TEL_XI] == [A.TEL_XI1, A.TEL_XI2] and idx[A.TEL_BETA] == [A.TEL_B1, A.TEL_B2]
    # the 29 names are distinct and fill the vector
    names = [getattr(A, n) for n in dir(A) if n.startswith("TEL_") and isinstance(getattr(A, n), int) and n != "TEL_SIZE"]
    assert sorted(names) == idx


def test_numba_backend_needs_a_six_dimensional_lattice():
    from wmr_cosim.controller import RBFSpec
    five = RBFSpec(lo=(0,) * 5, hi=(1,) * 5, n=(2,) * 5)
    with pytest.raises(ValueError, match="6-dimensional"):
        AdaptiveController(ControllerParams(rbf=five), Ellipse(0.8, 1.0), DT, backend="numba")
    AdaptiveController(ControllerParams(rbf=five), Ellipse(0.8, 1.0), DT, backend="numpy")  # fine without numba


def test_options_are_keyword_only():
    with pytest.raises(TypeError):
        AdaptiveController(ControllerParams(), Ellipse(0.8, 1.0), DT, {1: 0.3})


@pytest.mark.parametrize("traj", [Ellipse(0.8, 1.0), Ellipse(1.2, 1.0, phase=0.3), FunctionTrajectory(lissajous)],
                         ids=["ellipse", "ellipse-phase", "lissajous"])
def test_numba_kernel_reference_vector_is_the_chained_reference(traj):
    """The kernel evaluates ellipses itself: its reference vector equals Trajectory.chained(t), all 12 entries."""
    c = AdaptiveController(ControllerParams(), traj, DT, backend="numba")
    for t in (0.3, 2.0, 4.4):
        r = traj.chained(t)
        pose = pose_from_chained(r[REF_X1] + 0.01, r[REF_X2], r[REF_X3] + 0.01)
        c.step(t, pose, velocity_from_chained(r[REF_X3], r[REF_XI1], r[REF_XI2]))
        assert np.allclose(c._fast.ref, r, rtol=1e-12, atol=1e-12)
