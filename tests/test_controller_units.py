"""Unit tests of controller/: each part against an independent expectation."""
import json
import math
import os
import pickle
import zipfile

import numpy as np
import pytest

from wmr_cosim.controller import (AdaptiveController, ControllerParams, Ellipse, FunctionTrajectory, Knowledge,
                        KnowledgeAccumulator, KnowledgeError, RBFNetwork, RBFSpec, chained_state,
                        chained_velocity, initial_error_ratios, load_knowledge, pose_from_chained,
                        save_knowledge)
from wmr_cosim.controller.kinematics import kinematic_laws, lyapunov_v2_rate, velocity_from_chained
from wmr_cosim.controller.trajectory import (REF_DDXI1, REF_DXI1, REF_DXI2, REF_X1, REF_X2, REF_X3, REF_XI1,
                                   REF_XI2)


def d5(f, t, h):
    """Five-point central difference."""
    return (-f(t + 2 * h) + 8 * f(t + h) - 8 * f(t - h) + f(t - 2 * h)) / (12 * h)


def lissajous(t):
    """A non-elliptic test curve with its derivatives (speed varies, never zero)."""
    a, b, w1, w2 = 1.1, 0.7, 1.0, 2.0
    p = (a * math.cos(w1 * t) + 0.2, b * math.sin(w2 * t) + 0.6 * math.sin(w1 * t))
    out = [p]
    for k in range(1, 5):
        out.append((a * w1 ** k * math.cos(w1 * t + k * math.pi / 2),
                    b * w2 ** k * math.sin(w2 * t + k * math.pi / 2) + 0.6 * w1 ** k * math.sin(w1 * t + k * math.pi / 2)))
    return tuple(out)


@pytest.mark.parametrize("traj", [Ellipse(0.8, 1.0), Ellipse(1.2, 1.0, phase=0.3), FunctionTrajectory(lissajous)],
                         ids=["ellipse1", "ellipse3-phase", "lissajous"])
def test_chained_reference_derivatives_match_finite_differences(traj):
    h = 1e-3
    for t in np.linspace(0.1, 6.0, 13):
        r = traj.chained(t)
        g = lambda idx: (lambda s: traj.chained(s)[idx])
        # unwrap theta locally for the derivative
        th = lambda s: np.unwrap([traj.chained(t)[REF_X1], traj.chained(s)[REF_X1]])[1]
        assert d5(th, t, h) == pytest.approx(r[REF_XI1], abs=1e-8)          # x1d' = xi1d
        assert d5(g(REF_X2), t, h) == pytest.approx(r[REF_XI2], abs=1e-8)   # x2d' = xi2d
        assert d5(g(REF_X3), t, h) == pytest.approx(r[REF_X2] * r[REF_XI1], abs=1e-8)  # x3d' = x2d xi1d
        assert d5(g(REF_XI1), t, h) == pytest.approx(r[REF_DXI1], abs=1e-7)
        assert d5(g(REF_DXI1), t, h) == pytest.approx(r[REF_DDXI1], abs=1e-6)
        assert d5(g(REF_XI2), t, h) == pytest.approx(r[REF_DXI2], abs=1e-7)


def test_paper_ellipse_chained_bounds_match_errata():
    """docs/errata.md T2: on the paper's ellipses x3d lies in [0.8, 1.2] and |x2d| <= 0.2."""
    ts = np.linspace(0, 2 * math.pi, 400)
    for a, b in [(0.8, 1.0), (1.0, 0.8), (1.2, 1.0)]:
        tr = Ellipse(a, b)
        r = np.array([tr.chained(t) for t in ts])
        assert r[:, REF_X3].min() >= 0.8 - 1e-9 and r[:, REF_X3].max() <= 1.2 + 1e-9
        assert np.abs(r[:, REF_X2]).max() <= 0.2 + 1e-9


def test_chained_transform_roundtrip_and_dynamics():
    rng = np.random.default_rng(1)
    for _ in range(50):
        x, y, th, v, w = rng.uniform(-2, 2, 5)
        x1, x2, x3 = chained_state(x, y, th)
        assert pose_from_chained(x1, x2, x3) == pytest.approx((x, y, th), abs=1e-12)
        xi1, xi2 = chained_velocity(x3, v, w)
        assert velocity_from_chained(x3, xi1, xi2) == pytest.approx((v, w), abs=1e-12)
        # (11): d/dt Omega(q) along the unicycle q' = S(q) eta is [xi1, xi2, x2 xi1]
        h = 1e-4
        q = lambda s: chained_state(x + v * math.cos(th) * s - 0.5 * v * w * math.sin(th) * s * s,
                                    y + v * math.sin(th) * s + 0.5 * v * w * math.cos(th) * s * s, th + w * s)
        dq = [(q(h)[i] - q(-h)[i]) / (2 * h) for i in range(3)]
        assert dq == pytest.approx([xi1, xi2, x2 * xi1], abs=1e-6)


def _synthetic_state(t):
    """A smooth chained-state path (x1, x2, x3) with x3' = x2 x1' exactly: x2 := x3' / x1'."""
    x1 = math.pi / 2 + 1.05 * t + 0.1 * math.sin(0.9 * t)
    dx1 = 1.05 + 0.09 * math.cos(0.9 * t)
    x3 = 1.0 + 0.05 * math.sin(0.7 * t) + 0.03 * math.cos(1.3 * t)
    dx3 = 0.035 * math.cos(0.7 * t) - 0.039 * math.sin(1.3 * t)
    return x1, dx3 / dx1, x3


def test_virtual_velocity_derivative_closed_form_matches_finite_differences():
    p = ControllerParams()
    tr = Ellipse(1.0, 0.8)
    h = 2e-3

    def state(t):
        xc = _synthetic_state(t)
        xi = (d5(lambda s: _synthetic_state(s)[0], t, 1e-4), d5(lambda s: _synthetic_state(s)[1], t, 1e-4))
        return xc, xi

    def xi_dot(t):
        return (d5(lambda s: state(s)[1][0], t, 1e-3), d5(lambda s: state(s)[1][1], t, 1e-3))

    def xv(t, i):
        xc, xi = state(t)
        return kinematic_laws(p, tr.chained(t), xc, xi, xi_dot(t)).xi_v[i]

    def alpha(t):
        xc, xi = state(t)
        return kinematic_laws(p, tr.chained(t), xc, xi, (0.0, 0.0)).alpha

    for t in [0.3, 1.1, 2.5, 4.0]:
        xc, xi = state(t)
        kin = kinematic_laws(p, tr.chained(t), xc, xi, xi_dot(t))
        assert abs(kin.z1) < p.l_e[0] and abs(kin.z2) < p.l_e[1]
        assert d5(alpha, t, h) == pytest.approx(kin.dalpha, rel=1e-6, abs=1e-7)
        assert d5(lambda s: xv(s, 0), t, h) == pytest.approx(kin.dxi_v[0], rel=1e-6, abs=1e-7)
        assert d5(lambda s: xv(s, 1), t, h) == pytest.approx(kin.dxi_v[1], rel=1e-5, abs=1e-6)


def test_kinematic_laws_make_v2_rate_negative():
    """Along sampled states with xi2 = xi_v2 and xi1 = xi1d, (24) holds and V2' < 0."""
    p = ControllerParams()
    rng = np.random.default_rng(7)
    l1, l2 = p.l_e[0], p.l_e[1]
    tr = Ellipse(0.8, 1.0)
    for _ in range(400):
        t = rng.uniform(0, 2 * math.pi)
        ref = tr.chained(t)
        z1 = rng.uniform(-0.98, 0.98) * l1
        x3 = ref[REF_X3] - z1
        alpha = ref[REF_X2] + (l1 ** 2 - z1 ** 2) * p.k1 * z1 * ref[REF_XI1]
        z2 = rng.uniform(-0.98, 0.98) * l2
        x2 = alpha - z2
        xi1 = ref[REF_XI1]
        # xi2 = xi_v2 does not depend on xi2 itself except through varrho (here 0): iterate once
        kin0 = kinematic_laws(p, ref, (ref[REF_X1], x2, x3), (xi1, 0.0), (0.0, 0.0))
        xi2 = kin0.xi_v[1]
        kin = kinematic_laws(p, ref, (ref[REF_X1], x2, x3), (xi1, xi2), (0.0, 0.0))
        assert kin.z1 == pytest.approx(z1) and kin.z2 == pytest.approx(z2)
        dz1 = ref[REF_X2] * ref[REF_XI1] - x2 * xi1
        dz2 = kin.dalpha - xi2
        v2dot = z1 * dz1 / (l1 ** 2 - z1 ** 2) + z2 * dz2 / (l2 ** 2 - z2 ** 2)
        assert v2dot == pytest.approx(lyapunov_v2_rate(p, kin, ref, x2, xi1), rel=1e-9, abs=1e-12)
        assert v2dot == pytest.approx(-(p.k1 * z1 ** 2 + p.k2 * z2 ** 2) * ref[REF_XI1] ** 2, rel=1e-9, abs=1e-12)
        assert v2dot < 0


def test_rbf_lattice_equals_direct_sum():
    net = RBFNetwork()
    assert net.size == 2160 and net.centres().shape == (2160, 6)
    assert np.allclose(net.centres().min(axis=0), RBFSpec().lo) and np.allclose(net.centres().max(axis=0), RBFSpec().hi)
    rng = np.random.default_rng(3)
    W = rng.normal(size=(2160, 2))
    for _ in range(20):
        X = rng.uniform(-2, 2, 6)
        direct = net.phi_direct(X)
        assert np.allclose(net.phi(X), direct, rtol=1e-12, atol=1e-300)
        assert np.allclose(net(W, X), direct @ W, rtol=1e-11)
    small = RBFNetwork(RBFSpec(lo=(0, -1), hi=(1, 1), n=(2, 3), width=0.5))
    X = np.array([0.3, 0.2])
    assert np.allclose(small.phi(X), small.phi_direct(X))


def test_initial_error_ratios_for_paper_states():
    p = ControllerParams()
    for (a, b), x3 in [((0.8, 1.0), 1.0), ((1.0, 0.8), 1.2), ((1.2, 1.0), 1.4)]:
        r = initial_error_ratios(p, Ellipse(a, b), (math.pi / 2, 0.0, x3), (0.0, 0.0))
        assert r[0] == pytest.approx(0.2 / 0.35)
        assert np.all(r < 1)
    r = initial_error_ratios(p, Ellipse(0.8, 1.0), (math.pi / 2, 0.0, 1.2), (0.0, 0.0))
    assert r[0] == pytest.approx(0.4 / 0.35) and r[0] > 1


def test_knowledge_accumulator_is_the_window_mean():
    acc = KnowledgeAccumulator(1.0, 2.0, (3, 2))
    samples = []
    for k in range(300):
        t = k * 0.01
        W = np.full((3, 2), math.sin(t))
        acc.update(t, W)
        if 1.0 <= t <= 2.0:
            samples.append(W)
    assert acc.count == len(samples) > 90
    assert np.allclose(acc.mean(), np.mean(samples, axis=0))
    with pytest.raises(ValueError):
        KnowledgeAccumulator(2.0, 1.0, (1,))


def _knowledge(rng, robots=3):
    return Knowledge(W_bar=rng.normal(size=(robots, 2160, 2)), robots=[f"robot{i+1}" for i in range(robots)],
                     grid=RBFSpec(), window=(450.0, 500.0), samples=25000,
                     scenario={"name": "paper-cooperative", "sha256": "ab" * 32})


def test_knowledge_roundtrip(tmp_path):
    kn = _knowledge(np.random.default_rng(0))
    npz, meta = save_knowledge(tmp_path / "knowledge", kn)
    assert npz.name == "knowledge.npz" and meta.name == "knowledge.json"
    back = load_knowledge(npz, expect_grid=RBFSpec(), expect_robots=3)
    assert np.array_equal(back.W_bar, kn.W_bar) and back.robots == kn.robots
    assert back.window == (450.0, 500.0) and back.scenario == kn.scenario
    assert json.loads(meta.read_text())["sha256"] == back.metadata()["sha256"]


def _corrupt(tmp_path, how):
    kn = _knowledge(np.random.default_rng(0))
    npz, meta = save_knowledge(tmp_path / "k", kn)
    m = json.loads(meta.read_text())
    if how == "truncated":
        data = npz.read_bytes()
        npz.write_bytes(data[: len(data) // 2])
    elif how == "tampered":
        W = kn.W_bar.copy()
        W[2, 100, 1] += 1e-9
        np.savez(npz, W_bar=W)
    elif how == "pickle":
        npz.write_bytes(pickle.dumps({"W_bar": kn.W_bar}))
    elif how == "pickle-in-npz":
        with zipfile.ZipFile(npz, "w") as z:
            z.writestr("W_bar.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (1,), }"
                       .ljust(127) + b"\n" + pickle.dumps([1]))
    elif how == "wrong-grid":
        m["grid"]["n"] = [4, 5, 3, 4, 3, 2]
        meta.write_text(json.dumps(m))
    elif how == "nan":
        W = kn.W_bar.copy()
        W[0, 0, 0] = np.nan
        np.savez(npz, W_bar=W)
    elif how == "extra-array":
        np.savez(npz, W_bar=kn.W_bar, evil=np.zeros(3))
    elif how == "no-json":
        meta.unlink()
    elif how == "bad-json":
        meta.write_text("{not json")
    elif how == "missing-field":
        del m["sha256"]
        meta.write_text(json.dumps(m))
    elif how == "wrong-format":
        m["format"] = "something-else"
        meta.write_text(json.dumps(m))
    elif how in ("fifo-json", "fifo-npz"):  # reading either would block until a writer came
        f = meta if how == "fifo-json" else npz
        f.unlink()
        os.mkfifo(f)
    return npz


@pytest.mark.parametrize("how", ["truncated", "tampered", "pickle", "pickle-in-npz", "wrong-grid", "nan",
                                 "extra-array", "no-json", "bad-json", "missing-field", "wrong-format",
                                 "fifo-json", "fifo-npz"])
def test_knowledge_rejects_bad_files(tmp_path, how):
    npz = _corrupt(tmp_path, how)
    with pytest.raises(KnowledgeError) as exc:
        load_knowledge(npz, expect_grid=RBFSpec(), expect_robots=3)
    msg = str(exc.value)
    assert "\n" not in msg and len(msg) < 300


def test_knowledge_rejects_grid_the_controller_does_not_use(tmp_path):
    npz, _ = save_knowledge(tmp_path / "k", _knowledge(np.random.default_rng(0)))
    with pytest.raises(KnowledgeError, match="grid"):
        load_knowledge(npz, expect_grid=RBFSpec(width=1.5))
    with pytest.raises(KnowledgeError, match="robots"):
        load_knowledge(npz, expect_robots=2)


def test_oracle_scalar_formula_equals_matrix_formula():
    from wmr_cosim.controller.oracle import true_f, true_f_scalar
    from wmr_cosim.plant_fmus import PlantParams
    rng = np.random.default_rng(5)
    p = PlantParams(m=7.0, J=3.0, R=0.25, r=0.06)
    for _ in range(50):
        x3, dx3, xi1, xi2, xv1, xv2, dxv1, dxv2, v, w = rng.normal(size=10)
        a = true_f(p, x3, dx3, (xi1, xi2), (xv1, xv2), (dxv1, dxv2), v, w)
        b = true_f_scalar(p, x3, dx3, xi1, xi2, xv1, xv2, dxv1, dxv2, v, w)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# the consensus term of (39), independently of the shared neighbour-sum code


_GRAPHS = {
    # weighted, non-0/1 a_ij; a_ij != a_ji in the directed one
    "path": [[0, 0.7, 0], [0.7, 0, 1.9], [0, 1.9, 0]],
    "star": [[0, 0.5, 1.5, 2.5, 0.25], [0.5, 0, 0, 0, 0], [1.5, 0, 0, 0, 0], [2.5, 0, 0, 0, 0], [0.25, 0, 0, 0, 0]],
    "complete": [[0, 1.1, 0.3, 2.2], [1.1, 0, 0.9, 0.4], [0.3, 0.9, 0, 1.7], [2.2, 0.4, 1.7, 0]],
    "directed-ring": [[0, 0.6, 0, 0, 1.3], [2.1, 0, 0.8, 0, 0], [0, 0.45, 0, 3.0, 0], [0, 0, 1.2, 0, 0.2],
                      [0.9, 0, 0, 1.6, 0]],
}


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("graph", list(_GRAPHS))
def test_consensus_term_equals_the_direct_weighted_sum(graph, backend):
    """W_i(k+1) - W_i(k) = dt (gamma_w Phi z3^T - rho sum_j a_ij (W_i - W_j)): the learning part is the same
    for a controller without neighbours (it does not depend on W), so the difference of the two updates must
    be -dt rho sum_j a_ij (W_i - W_j), computed here term by term from the adjacency matrix. Also after
    dropping a neighbour (the sum runs over present neighbours only) and after a neighbour's update."""
    from wmr_cosim.controller import pose_from_chained
    from wmr_cosim.cosim.direct import PAPER_X0

    A = np.array(_GRAPHS[graph])
    n = len(A)
    dt, rho = 0.002, 1.7
    p = ControllerParams(rho=rho)
    rng = np.random.default_rng(100 + n)
    size = AdaptiveController(p, Ellipse(0.8, 1.0), dt, backend="numpy").W.shape
    Ws = [rng.normal(size=size) for _ in range(n)]
    pose = pose_from_chained(*PAPER_X0[0])
    for i in range(n):
        nbrs = {j: A[i, j] for j in range(n) if A[i, j] != 0}
        ctrl = AdaptiveController(p, Ellipse(0.8, 1.0), dt, neighbours=nbrs, W0=Ws[i], backend=backend)
        alone = AdaptiveController(p, Ellipse(0.8, 1.0), dt, W0=Ws[i], backend=backend)
        for j in nbrs:
            ctrl.set_neighbour(j, Ws[j])
        present = dict(nbrs)
        held = {j: Ws[j] for j in nbrs}
        for step in range(3):
            before = ctrl.W.copy()
            t = step * dt
            ctrl.step(t, pose, (0.0, 0.0))
            alone_before = alone.W.copy()
            alone.step(t, pose, (0.0, 0.0))
            consensus = np.zeros(size)
            for j, a in present.items():
                consensus += a * (before - held[j])
            got = (ctrl.W - before) - (alone.W - alone_before)
            np.testing.assert_allclose(got, -dt * rho * consensus, rtol=1e-9, atol=1e-13)
            assert np.abs(consensus).max() > 0.1  # the term is not zero in this check
            if step == 0:  # drop the neighbour with the largest a_ij, update another one
                j_drop = max(present, key=present.get)
                ctrl.drop_neighbour(j_drop)
                del present[j_drop]
                if not present:  # a leaf of the star: give it back with new weights
                    present[j_drop] = nbrs[j_drop]
                j_new = next(iter(present))
                held[j_new] = held[j_new] + rng.normal(size=size)
                ctrl.set_neighbour(j_new, held[j_new])
            alone.W[:] = ctrl.W  # same W going into the next step
