"""NN-input orbits and their distances (controller/orbits.py).

Expectations: the controller's own kinematic laws (kinematics.kinematic_laws) evaluated on the
desired state, the rotation invariance of the chained coordinates (the paper's trajectories 1 and
2), analytic distances between simple polylines, and the measured figures of the study's four
trajectories (studies/diverse-trajectories/README.md).
"""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.controller import ControllerParams, RBFSpec
from wmr_cosim.controller.kinematics import kinematic_laws
from wmr_cosim.controller.orbits import box_excursion, directed, distance_table, distances, grid_spacing, nn_orbit
from wmr_cosim.controller.trajectory import REF_DXI1, REF_DXI2, REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2, Ellipse
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "diverse-trajectories"
RBF = RBFSpec()


@pytest.fixture(scope="module")
def study():
    sc = load_scenario(STUDY / "cooperative.toml")
    return sc, {rb.name: nn_orbit(rb.make_trajectory(), 256) for rb in sc.robots}


def test_orbit_is_the_controllers_nn_input_under_perfect_tracking(study):
    """X of adaptive._step_numpy with the measured state = the desired one and varrho = xi_d'."""
    sc, _ = study
    p = ControllerParams()
    for rb in sc.robots:
        traj = rb.make_trajectory()
        n = 64
        orbit = nn_orbit(traj, n)
        for k in range(0, n, 7):
            t = k * traj.period / n
            ref = traj.chained(t)
            xc = (ref[REF_X1], ref[REF_X2], ref[REF_X3])
            xi = (ref[REF_XI1], ref[REF_XI2])
            kin = kinematic_laws(p, ref, xc, xi, (ref[REF_DXI1], ref[REF_DXI2]))
            assert kin.z1 == 0.0 and abs(kin.z2) < 1e-12
            X = [kin.xi_v[0], kin.xi_v[1], kin.dxi_v[0], kin.dxi_v[1], xc[1] * xi[0], xc[2]]
            assert np.allclose(orbit[k], X, atol=1e-9), (rb.name, k)


def test_paper_trajectories_1_and_2_share_one_orbit_and_3_differs():
    o1, o2, o3 = (nn_orbit(Ellipse(a, b), 256) for a, b in ((0.8, 1.0), (1.0, 0.8), (1.2, 1.0)))
    d12 = distances(o1, o2, RBF)
    assert d12["mean"] < 1e-3 and d12["hausdorff"] < 5e-3 and d12["overlap_ab"] == d12["overlap_ba"] == 1.0
    d13 = distances(o1, o3, RBF)
    # measured 0.21 grid spacings (mean and Hausdorff): a different orbit, yet within half a spacing
    assert 0.15 < d13["mean"] < 0.3 and d13["hausdorff"] < 0.3
    assert d13["mean"] > 100 * d12["mean"]


@settings(max_examples=examples(10))
@given(st.floats(-3.0, 3.0), st.floats(0.3, 1.5), st.floats(0.3, 1.5))
def test_orbit_is_invariant_under_rotation_about_the_origin(psi, a, b):
    plain, turned = Ellipse(a, b, cx=0.3), Ellipse(a, b, rotation=psi, cx=0.3 * math.cos(psi), cy=0.3 * math.sin(psi))
    assert distances(nn_orbit(plain, 256), nn_orbit(turned, 256), RBF)["hausdorff"] < 0.02


def test_distances_of_simple_polylines():
    t = np.linspace(0.0, 1.0, 11)
    line = np.stack([t, np.zeros_like(t)], axis=1)
    # a parallel line 0.3 away: every point is exactly 0.3 from the (open) polyline
    assert np.allclose(directed(line + [0.0, 0.3], line, closed=False), 0.3)
    # points between the samples are measured to the segment, not to the nearest vertex
    mid = np.array([[0.05, 0.0], [0.55, 0.1]])
    assert np.allclose(directed(mid, line, closed=False), [0.0, 0.1])
    # a closed square: the closing edge counts
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert directed(np.array([[0.0, 0.5]]), sq)[0] == pytest.approx(0.0)
    assert directed(np.array([[0.0, 0.5]]), sq, closed=False)[0] == pytest.approx(0.5)


def test_distances_are_in_grid_spacings():
    spec = RBFSpec(lo=(0.0, 0.0), hi=(4.0, 1.0), n=(5, 3), width=1.0)  # spacings 1 and 0.5
    assert np.allclose(grid_spacing(spec), [1.0, 0.5])
    A = np.array([[0.0, 0.0], [1.0, 0.0]])
    d = distances(A, A + [0.0, 0.2], spec, eps=0.5)  # 0.2 in dimension 2 = 0.4 spacings
    assert d["mean"] == pytest.approx(0.4) and d["hausdorff"] == pytest.approx(0.4) and d["overlap_ab"] == 1.0
    assert distances(A, A + [0.0, 0.3], spec, eps=0.5)["overlap_ab"] == 0.0  # 0.6 spacings
    assert np.allclose(box_excursion(np.array([[-0.5, 0.2], [4.0, 1.25]]), spec), [0.5, 0.5])


def test_the_studys_orbits_differ_pairwise_and_stay_near_the_box(study):
    """The study's claim (README.md): measured pairwise mean distances 0.83-1.65 grid spacings
    (Hausdorff 1.28-2.16), no point of one orbit within half a spacing of another; every orbit within
    half a spacing of the RBF box, like the paper's own (0.47: xi_v1' < 0 while the box starts at 0)."""
    sc, orbits = study
    rbf = sc.controller.rbf
    table = distance_table(orbits, rbf)
    assert len(table) == 6
    paper = nn_orbit(Ellipse(0.8, 1.0), 256)
    for (p, q), d in table.items():
        assert d["mean"] > 0.75 and d["hausdorff"] > 1.1, (p, q, d)
        assert d["overlap_ab"] < 0.02 and d["overlap_ba"] < 0.02, (p, q, d)
    for name, X in orbits.items():
        assert box_excursion(X, rbf).max() <= 0.5, (name, box_excursion(X, rbf))
        # and none of them is the paper's trajectory 1 seen from elsewhere
        assert distances(X, paper, rbf)["mean"] > 0.5, name  # measured 0.57 (limacon) to 1.43
    assert 0.4 < box_excursion(paper, rbf).max() < 0.5

