"""controller/kinematics.py and controller/rbf.py: cases mutation testing found untested.

Independent expectations: angle wrapping against numpy's complex argument, V2' of (24)
with xi1 != xi1d against the BLF derivative written out, initial error ratios against
z1, z2 computed from (22) here, barriers exactly at l_e (dyadic bounds, straight-line
reference), RBF activations against a double loop over itertools.product centres.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from wmr_cosim.controller import ControllerParams, Ellipse, FunctionTrajectory, RBFNetwork, RBFSpec, initial_error_ratios
from wmr_cosim.controller.kinematics import kinematic_laws, lyapunov_v2_rate, wrap_angle
from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3, REF_XI1


def test_wrap_angle_is_the_principal_argument():
    rng = np.random.default_rng(0)
    for a in np.concatenate([rng.uniform(-40, 40, 500), [0.0, 1e-12, -1e-12, 3.0, -3.0, 7.0, -7.0]]):
        w = wrap_angle(float(a))
        assert -math.pi <= w < math.pi
        assert w == pytest.approx(float(np.angle(np.exp(1j * a))), abs=1e-9)
    # the ends: [-pi, pi) (the docstring said (-pi, pi]; the code, numpy and numba alike, gives this)
    assert wrap_angle(math.pi) == -math.pi and wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi) and wrap_angle(2 * math.pi) == 0.0


def test_v2_rate_with_xi1_off_the_reference():
    """(24) with xi2 = xi_v2 but xi1 != xi1d: V2' = z1 z1'/(l1^2 - z1^2) + z2 z2'/(l2^2 - z2^2)."""
    p = ControllerParams()
    l1, l2 = p.l_e[0], p.l_e[1]
    tr = Ellipse(0.8, 1.0)
    rng = np.random.default_rng(11)
    for _ in range(100):
        t = rng.uniform(0, 2 * math.pi)
        ref = tr.chained(t)
        z1 = rng.uniform(-0.9, 0.9) * l1
        x3 = ref[REF_X3] - z1
        alpha = ref[REF_X2] + (l1 ** 2 - z1 ** 2) * p.k1 * z1 * ref[REF_XI1]
        z2 = rng.uniform(-0.9, 0.9) * l2
        x2 = alpha - z2
        xi1 = ref[REF_XI1] + rng.uniform(-0.5, 0.5)
        xi2 = kinematic_laws(p, ref, (ref[REF_X1], x2, x3), (xi1, 0.0), (0.0, 0.0)).xi_v[1]
        kin = kinematic_laws(p, ref, (ref[REF_X1], x2, x3), (xi1, xi2), (0.0, 0.0))
        dz1 = ref[REF_X2] * ref[REF_XI1] - x2 * xi1
        dz2 = kin.dalpha - xi2
        v2dot = z1 * dz1 / (l1 ** 2 - z1 ** 2) + z2 * dz2 / (l2 ** 2 - z2 ** 2)
        assert lyapunov_v2_rate(p, kin, ref, x2, xi1) == pytest.approx(v2dot, rel=1e-9, abs=1e-12)
        assert kin.dz1 == pytest.approx(dz1, rel=1e-12, abs=1e-15) and kin.dz2 == pytest.approx(dz2, rel=1e-12, abs=1e-15)


LINE = FunctionTrajectory(lambda t: ((t, -1.0), (1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)))
DYADIC = ControllerParams(l_e=(0.375, 0.25, 1.5, 1.25))


def test_initial_error_ratios_on_each_barrier():
    """Straight line x_d = t, y_d = -1: x3d = 1, x2d = t, xi1d = 0, xi2d = 1; alpha = x2d."""
    p = DYADIC
    l1, l2, l31, l32 = p.l_e
    t0 = 0.5
    # inside: z1 = 0.25, z2 = -0.125, xi0 = (0.3, 0.5): xi_v = (0, 1) so z3 = (-0.3, 0.5)
    r = initial_error_ratios(p, LINE, (0.0, t0 + 0.125, 1.0 - 0.25), (0.3, 0.5), t0=t0)
    assert r.tolist() == pytest.approx([0.25 / l1, 0.125 / l2, 0.3 / l31, 0.5 / l32], rel=1e-12)
    # exactly on the z1 barrier: the others are undefined (inf)
    r = initial_error_ratios(p, LINE, (0.0, t0, 1.0 - l1), (0.0, 1.0), t0=t0)
    assert r[0] == 1.0 and np.all(np.isinf(r[1:]))
    # z1 inside, exactly on the z2 barrier
    r = initial_error_ratios(p, LINE, (0.0, t0 - l2, 1.0), (0.0, 1.0), t0=t0)
    assert r[0] == 0.0 and r[1] == 1.0 and np.all(np.isinf(r[2:]))
    # the time argument is used: at t0 = 0.75 the same state has z2 = 0.75 - 0.625
    r = initial_error_ratios(p, LINE, (0.0, 0.625, 1.0), (0.0, 1.0), t0=0.75)
    assert r[1] == pytest.approx(0.125 / l2)


def test_virtual_velocity_heading_term():
    """xi_v1 = xi1d + k3 wrap(x1d - x1) (25), also across the +-pi seam."""
    p = ControllerParams()
    tr = Ellipse(0.8, 1.0)
    ref = tr.chained(1.0)
    for dx1 in (0.1, -0.2, 2 * math.pi + 0.1, -2 * math.pi - 0.2):
        kin = kinematic_laws(p, ref, (ref[REF_X1] - dx1, ref[REF_X2], ref[REF_X3]), (ref[REF_XI1], 0.0), (0.0, 0.0))
        e = float(np.angle(np.exp(1j * dx1)))
        assert kin.x1e == pytest.approx(e, abs=1e-12)
        assert kin.xi_v[0] == pytest.approx(ref[REF_XI1] + p.k3 * e, abs=1e-12)


def _direct(spec, X):
    axes = [np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2]) for lo, hi, n in zip(spec.lo, spec.hi, spec.n)]
    out = []
    for c in itertools.product(*axes):  # last dimension fastest (C order)
        out.append(math.exp(-sum((x - ci) ** 2 for x, ci in zip(X, c)) / spec.width ** 2))
    return np.array(out)


@pytest.mark.parametrize("spec", [RBFSpec(), RBFSpec(lo=(0, -1, 2), hi=(1, 1, 4), n=(1, 3, 2), width=0.7),
                                  RBFSpec(lo=(-1,), hi=(3,), n=(5,), width=2.0)],
                         ids=["paper", "with-single-centre-axis", "one-dimensional"])
def test_rbf_activations_against_a_direct_double_loop(spec):
    net = RBFNetwork(spec)
    rng = np.random.default_rng(4)
    assert net.size == int(np.prod(spec.n)) and net.dim == len(spec.n)
    assert net.inv_b2 == pytest.approx(1 / spec.width ** 2, rel=1e-15)
    W = rng.normal(size=(net.size, 2))
    for _ in range(5):
        X = rng.uniform(np.array(spec.lo) - 0.5, np.array(spec.hi) + 0.5)
        ref = _direct(spec, X)
        assert np.allclose(net.phi(X), ref, rtol=1e-12, atol=1e-300)
        assert np.allclose(net.phi_direct(X), ref, rtol=1e-12, atol=1e-300)
        assert np.allclose(net(W, X), ref @ W, rtol=1e-11)
    assert np.allclose(net.centres(), np.array(list(itertools.product(*net.axes))))
    # a centre gives exactly 1 in its own activation
    c = net.centres()[net.size // 2]
    assert net.phi(c)[net.size // 2] == pytest.approx(1.0, rel=1e-15)


@pytest.mark.parametrize("spec", [RBFSpec(lo=(0, 0), hi=(1,), n=(2, 2)), RBFSpec(lo=(0,), hi=(1,), n=(2, 2)),
                                  RBFSpec(lo=(0,), hi=(1,), n=(2,), width=0.0), RBFSpec(lo=(0,), hi=(1,), n=(2,), width=-1.0),
                                  RBFSpec(lo=(0,), hi=(1,), n=(0,))])
def test_rbf_spec_is_checked(spec):
    with pytest.raises(ValueError):
        RBFNetwork(spec)
