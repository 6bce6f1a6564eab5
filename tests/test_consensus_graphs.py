"""NN-weight consensus of (39) on weighted and differently shaped graphs, both backends.

With the learning term switched off (gamma_w = 0; the robots also sit exactly on their
references, so z3 = 0 too), the weight law (39) of robot i is

    W_i' = -rho sum_j a_ij (W_i - W_j),   i.e.  W' = -rho (L kron I) W,  L = D - A,

and the controller integrates it with explicit Euler over the control period, so after k
steps W(k) = (I - dt rho L)^k W(0) exactly and W(t) ~ expm(-rho L t) W(0). Both are computed
here with numpy/scipy from the adjacency matrix alone and compared with what the controllers
do when they are fed each other's weights through set_neighbour. The graphs have edge weights
other than 0 and 1 (0.3, 1.7, ...) so that dropping or misplacing a_ij in the consensus sum
changes the result; a directed graph checks that a_ij (not a_ji) is used.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from wmr_cosim.controller import AdaptiveController, ControllerParams, Ellipse, RBFSpec, pose_from_chained
from wmr_cosim.controller.kinematics import velocity_from_chained
from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2

DT = 0.002
RHO = 2.0
SMALL = RBFSpec(n=(2, 1, 1, 1, 1, 2))  # 4 centres: the consensus does not depend on the lattice
TRAJ = [Ellipse(0.8, 1.0), Ellipse(1.0, 0.8), Ellipse(1.2, 1.0), Ellipse(0.9, 1.1), Ellipse(1.1, 0.9)]


def _graphs():
    path = np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], float)
    ring = np.roll(np.eye(5), 1, axis=1) + np.roll(np.eye(5), -1, axis=1)
    star = np.zeros((5, 5))
    star[0, 1:] = star[1:, 0] = 1.0
    complete = np.ones((4, 4)) - np.eye(4)
    weighted_path = np.array([[0, 0.3, 0], [0.3, 0, 1.7], [0, 1.7, 0]])
    weighted_ring = np.zeros((4, 4))
    for i, a in enumerate([0.3, 1.7, 0.8, 2.5]):
        weighted_ring[i, (i + 1) % 4] = weighted_ring[(i + 1) % 4, i] = a
    weighted_star = np.zeros((4, 4))
    weighted_star[0, 1:] = weighted_star[1:, 0] = [0.3, 1.7, 1.1]
    weighted_complete = np.array([[0, 0.3, 1.7], [0.3, 0, 0.9], [1.7, 0.9, 0]])
    directed = np.array([[0, 0.3, 0], [0, 0, 1.7], [0.6, 0.4, 0]])  # a_ij != a_ji
    return {"path": path, "ring": ring, "star": star, "complete": complete, "weighted-path": weighted_path,
            "weighted-ring": weighted_ring, "weighted-star": weighted_star,
            "weighted-complete": weighted_complete, "directed": directed}


GRAPHS = _graphs()


def _reference_state(traj, t):
    """Pose and velocity of a robot exactly on its reference at t (all tracking errors zero)."""
    r = traj.chained(t)
    pose = pose_from_chained(r[REF_X1], r[REF_X2], r[REF_X3])
    vel = velocity_from_chained(r[REF_X3], r[REF_XI1], r[REF_XI2])
    return pose, vel


def _controllers(A, backend, W0, params=None):
    params = params or ControllerParams(gamma_w=0.0, rho=RHO, rbf=SMALL)
    n = len(A)
    return [AdaptiveController(params, TRAJ[i], DT, backend=backend, W0=W0[i],
                               neighbours={j: A[i, j] for j in range(n) if A[i, j] != 0})
            for i in range(n)]


def _run(ctrls, steps, exchange=True):
    """Synchronous exchange: every robot gets the others' weights of the same step, then all step."""
    for k in range(steps):
        if exchange:
            snap = [c.W.copy() for c in ctrls]
            for c in ctrls:
                for j in c.a:
                    c.set_neighbour(j, snap[j])
        t = k * DT
        for i, c in enumerate(ctrls):
            c.step(t, *_reference_state(TRAJ[i], t))
    return np.array([c.W for c in ctrls])


def _laplacian(A):
    return np.diag(A.sum(axis=1)) - A


def _initial(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, SMALL.size, 2))


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("graph", list(GRAPHS))
def test_consensus_equals_euler_and_closed_form(graph, backend):
    A = GRAPHS[graph]
    n, steps = len(A), 250
    W0 = _initial(n)
    W = _run(_controllers(A, backend, W0), steps)
    L = _laplacian(A)
    # exact: explicit Euler of W' = -rho L W
    M = np.linalg.matrix_power(np.eye(n) - DT * RHO * L, steps)
    euler = np.einsum("ij,jkl->ikl", M, W0)
    assert np.allclose(W, euler, rtol=1e-9, atol=1e-12)
    # closed form: expm(-rho L t) W0, within the Euler error bound t dt (rho |L|)^2 / 2 |W0|
    t = steps * DT
    exact = np.einsum("ij,jkl->ikl", expm(-RHO * L * t), W0)
    lam = np.abs(np.linalg.eigvals(L)).max()
    bound = t * DT * (RHO * lam) ** 2 / 2 * np.abs(W0).max() * n
    assert np.abs(W - exact).max() <= bound
    # and the result really moved towards agreement (the test is not vacuous)
    assert np.abs(W - W0).max() > 0.1
    if np.allclose(A, A.T):
        # undirected: 1^T L = 0, so the robots' mean weight is invariant
        assert np.allclose(W.mean(axis=0), W0.mean(axis=0), rtol=0, atol=1e-12)
    else:
        # directed: the left null vector of L (not the plain mean) is conserved
        vals, vecs = np.linalg.eig(L.T)
        v = np.real(vecs[:, np.argmin(np.abs(vals))])
        assert np.allclose(np.einsum("i,ikl->kl", v, W), np.einsum("i,ikl->kl", v, W0), atol=1e-10)
        assert not np.allclose(W.mean(axis=0), W0.mean(axis=0), atol=1e-3)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_weighted_consensus_converges_to_the_weighted_agreement(backend):
    """Long run on the directed weighted graph: W_i -> sum_i v_i W_i(0) / sum_i v_i, v the left null vector."""
    A = GRAPHS["directed"]
    W0 = _initial(3, seed=4)
    W = _run(_controllers(A, backend, W0), 2500)
    vals, vecs = np.linalg.eig(_laplacian(A).T)
    v = np.real(vecs[:, np.argmin(np.abs(vals))])
    v /= v.sum()
    target = np.einsum("i,ikl->kl", v, W0)
    for i in range(3):
        assert np.allclose(W[i], target, atol=1e-3)
    # the plain mean is a different point: an unweighted law would converge elsewhere
    assert np.abs(target - W0.mean(axis=0)).max() > 0.05


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_stale_neighbour_weights_pull_towards_their_weighted_mean(backend):
    """Neighbours' arrays set once and never updated: W_i(k) = c + (1 - dt rho a_sum)^k (W_i(0) - c),
    c = sum_j a_ij W_j / sum_j a_ij (the latest array of each neighbour, however old)."""
    p = ControllerParams(gamma_w=0.0, rho=RHO, rbf=SMALL)
    rng = np.random.default_rng(9)
    W0, W1, W2 = (rng.normal(size=(SMALL.size, 2)) for _ in range(3))
    c = AdaptiveController(p, TRAJ[0], DT, backend=backend, W0=W0, neighbours={1: 0.3, 2: 1.7})
    c.set_neighbour(1, W1)
    c.set_neighbour(2, W2)
    steps = 400
    for k in range(steps):
        c.step(k * DT, *_reference_state(TRAJ[0], k * DT))
    centre = (0.3 * W1 + 1.7 * W2) / 2.0
    expect = centre + (1 - DT * RHO * 2.0) ** steps * (W0 - centre)
    assert np.allclose(c.W, expect, rtol=1e-9, atol=1e-12)
    # dropping a neighbour removes exactly its term: only W2 (a = 1.7) pulls now
    c.drop_neighbour(1)
    c.drop_neighbour(1)  # a second drop is a no-op
    Wd = c.W.copy()
    for k in range(steps, 2 * steps):
        c.step(k * DT, *_reference_state(TRAJ[0], k * DT))
    expect = W2 + (1 - DT * RHO * 1.7) ** steps * (Wd - W2)
    assert np.allclose(c.W, expect, rtol=1e-9, atol=1e-12)
    # no neighbour left: nothing pulls
    c.drop_neighbour(2)
    Wn = c.W.copy()
    for k in range(2 * steps, 2 * steps + 20):
        c.step(k * DT, *_reference_state(TRAJ[0], k * DT))
    assert np.array_equal(c.W, Wn)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_replacing_a_neighbours_array_replaces_its_term(backend):
    """A second set_neighbour(j, ...) replaces j's array in the sum (it is not added)."""
    p = ControllerParams(gamma_w=0.0, rho=RHO, rbf=SMALL)
    rng = np.random.default_rng(2)
    W0, Wa, Wb = (rng.normal(size=(SMALL.size, 2)) for _ in range(3))
    c = AdaptiveController(p, TRAJ[0], DT, backend=backend, W0=W0, neighbours={3: 0.3})
    c.set_neighbour(3, Wa)
    c.set_neighbour(3, Wb)
    steps = 300
    for k in range(steps):
        c.step(k * DT, *_reference_state(TRAJ[0], k * DT))
    expect = Wb + (1 - DT * RHO * 0.3) ** steps * (W0 - Wb)
    assert np.allclose(c.W, expect, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_static_controller_ignores_neighbours_and_rho_zero_is_decentralized(backend):
    rng = np.random.default_rng(5)
    W0, W1 = rng.normal(size=(2, SMALL.size, 2))
    for params, learn in [(ControllerParams(gamma_w=0.0, rho=RHO, rbf=SMALL), False),
                          (ControllerParams(gamma_w=0.0, rho=0.0, rbf=SMALL), True)]:
        c = AdaptiveController(params, TRAJ[0], DT, backend=backend, W0=W0, neighbours={1: 1.7}, learn=learn)
        c.set_neighbour(1, W1)
        for k in range(50):
            c.step(k * DT, *_reference_state(TRAJ[0], k * DT))
        assert np.array_equal(c.W, W0)


def test_neighbour_arguments_are_checked():
    p = ControllerParams(gamma_w=0.0, rbf=SMALL)
    c = AdaptiveController(p, TRAJ[0], DT, backend="numpy", neighbours={1: 0.3, 2: 0.0})
    with pytest.raises(KeyError):
        c.set_neighbour(2, np.zeros((SMALL.size, 2)))  # a zero edge weight is no edge
    with pytest.raises(KeyError):
        c.set_neighbour(5, np.zeros((SMALL.size, 2)))
    with pytest.raises(ValueError):
        c.set_neighbour(1, np.zeros((SMALL.size + 1, 2)))
    bad = np.zeros((SMALL.size, 2))
    bad[1, 1] = math.nan
    with pytest.raises(ValueError):
        c.set_neighbour(1, bad)
    assert c.nbr == {}
