"""Trajectory kinds (controller/trajectory.py) and their scenario schema (cosim/scenario.py).

Expectations: high-order finite differences of the positions (derivatives), the closed forms of
the curves written out here (placement, direction, minimum speeds), the rotation invariance of the
chained coordinates, the numpy path of the controller (numba kernel with a placed trajectory), the
pre-existing schema of the paper's scenarios (resolved form and hash), and a short lockstep
co-simulation per kind (tracking inside the barriers).
"""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.controller import AdaptiveController, ControllerParams, pose_from_chained
from wmr_cosim.controller.trajectory import (KINDS, REF_X1, Circle, Ellipse, Lemniscate, Limacon, chained_many,
                                             make_trajectory)
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario, parse_scenario
from wmr_cosim.plant_fmus import PlantParams, ReferencePlant

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "diverse-trajectories"

lengths = st.floats(0.2, 2.0)
placement = st.fixed_dictionaries({
    "phase": st.floats(-4.0, 4.0), "rotation": st.floats(-4.0, 4.0), "cx": st.floats(-2.0, 2.0),
    "cy": st.floats(-2.0, 2.0), "direction": st.sampled_from(["ccw", "cw"]), "rate": st.floats(0.2, 1.5)})


@st.composite
def trajectories(draw):
    kind = draw(st.sampled_from(sorted(KINDS)))
    spec = {"kind": kind, **draw(placement)}
    if kind == "circle":
        spec.pop("rotation")
        spec["radius"] = draw(lengths)
    else:
        spec["a"], spec["b"] = draw(lengths), draw(lengths)
        if kind == "limacon" and abs(spec["a"] - spec["b"]) < 0.05:
            spec["b"] = spec["a"] + 0.1
    return make_trajectory(spec)


def _fd(traj, t, k, h=1e-3):
    """5-point central difference of the k-th derivative (error O(h^4))."""
    f = [np.array(traj.derivatives(t + j * h)[k]) for j in (-2, -1, 1, 2)]
    return (f[0] - 8.0 * f[1] + 8.0 * f[2] - f[3]) / (12.0 * h)


@settings(max_examples=examples(60))
@given(trajectories(), st.floats(0.0, 20.0))
def test_derivatives_match_finite_differences(traj, t):
    d = traj.derivatives(t)
    for k in range(4):
        scale = 1.0 + float(np.abs(d[k + 1]).max())
        assert np.allclose(d[k + 1], _fd(traj, t, k), rtol=0, atol=2e-7 * scale * 16), (k, traj)


@settings(max_examples=examples(40))
@given(trajectories(), st.floats(0.0, 20.0))
def test_periodic_with_every_derivative(traj, t):
    a, b = traj.derivatives(t), traj.derivatives(t + traj.period)
    assert np.allclose(np.array(a), np.array(b), rtol=0, atol=1e-9 * (1 + np.abs(np.array(a)).max()))
    ca, cb = traj.chained(t), traj.chained(t + traj.period)
    assert np.allclose(ca[1:], cb[1:], atol=1e-8)
    assert math.cos(ca[REF_X1] - cb[REF_X1]) == pytest.approx(1.0)


@settings(max_examples=examples(30))
@given(lengths, lengths, placement)
def test_placement_is_the_closed_form(a, b, pl):
    """p(t) = c + R(rot) (a cos s, b sin s), s = d rate t + phase, written out here for the ellipse."""
    tr = Ellipse(a, b, pl["phase"], rotation=pl["rotation"], cx=pl["cx"], cy=pl["cy"], direction=pl["direction"],
                 rate=pl["rate"])
    t = np.linspace(0.0, 10.0, 17)
    s = (1.0 if pl["direction"] == "ccw" else -1.0) * pl["rate"] * t + pl["phase"]
    qx, qy = a * np.cos(s), b * np.sin(s)
    cr, sr = math.cos(pl["rotation"]), math.sin(pl["rotation"])
    x, y = tr.position(t)
    assert np.allclose(x, pl["cx"] + cr * qx - sr * qy) and np.allclose(y, pl["cy"] + sr * qx + cr * qy)
    # a circle is the ellipse with a = b; its chained reference too
    c = Circle(a, pl["phase"], cx=pl["cx"], cy=pl["cy"], direction=pl["direction"], rate=pl["rate"])
    e = Ellipse(a, a, pl["phase"], cx=pl["cx"], cy=pl["cy"], direction=pl["direction"], rate=pl["rate"])
    assert np.allclose(c.chained(1.3), e.chained(1.3))
    # the sense of travel: omega_d = +rate on a ccw circle, -rate on a cw one
    assert c.chained(0.7)[3] == pytest.approx((1 if pl["direction"] == "ccw" else -1) * pl["rate"])


@settings(max_examples=examples(30))
@given(lengths, lengths, st.floats(0.2, 1.5))
def test_minimum_speed_is_the_analytic_one(a, b, rate):
    # limacon: |q'|^2 = a^2 + b^2 + 2ab cos s, minimum |b - a|
    if abs(a - b) > 1e-3:
        assert Limacon(a, b, rate=rate).min_speed() == pytest.approx(rate * abs(b - a), rel=1e-4)
    # Gerono: |q'|^2 = a^2 u + 4 b^2 (1 - 2u)^2 with u = sin^2 s in [0, 1]; its minimum over u
    u = np.clip((1.0 - a * a / (16.0 * b * b)) / 2.0, 0.0, 1.0)
    vmin = math.sqrt(min(a * a * u + 4 * b * b * (1 - 2 * u) ** 2, 4 * b * b, a * a + 4 * b * b))
    got = Lemniscate(a, b, rate=rate, rotation=0.3, cx=1.0).min_speed(n=20000)
    assert got > 0 and got == pytest.approx(rate * vmin, rel=1e-3)


@settings(max_examples=examples(30))
@given(trajectories(), st.floats(-3.0, 3.0), st.floats(0.0, 10.0))
def test_chained_coordinates_are_rotation_invariant(traj, psi, t):
    """Turning the whole trajectory about the origin shifts x1 by psi and leaves every other entry alone."""
    spec = {k: getattr(traj, k) for k in ("phase", "cx", "cy", "direction", "rate")}
    c, s = math.cos(psi), math.sin(psi)
    spec["cx"], spec["cy"] = c * traj.cx - s * traj.cy, s * traj.cx + c * traj.cy
    if isinstance(traj, Circle):
        turned = Circle(traj.radius, traj.phase + psi, cx=spec["cx"],
                        cy=spec["cy"], direction=traj.direction, rate=traj.rate)
    else:
        turned = type(traj)(traj.a, traj.b, traj.phase, rotation=traj.rotation + psi, cx=spec["cx"], cy=spec["cy"],
                            direction=traj.direction, rate=traj.rate)
    a, b = traj.chained(t), turned.chained(t)
    assert np.allclose(a[1:8], b[1:8], atol=1e-8)
    assert math.cos(b[REF_X1] - a[REF_X1] - psi) == pytest.approx(1.0)


def test_chained_many_equals_the_scalar_reference():
    tr = Limacon(0.3, 0.8, 0.2, rotation=0.4, cx=0.3, cy=-0.2, direction="cw", rate=0.7)
    t = np.linspace(0.0, 9.0, 31)
    assert np.allclose(chained_many(tr, t), np.stack([tr.chained(x) for x in t]), rtol=1e-12, atol=1e-12)


def test_unplaced_ellipse_is_bit_identical_to_the_paper_formula():
    tr = Ellipse(0.8, 1.0, 0.3)
    for t in (0.0, 0.1, 2.7, 33.3):
        c, s = math.cos(t + 0.3), math.sin(t + 0.3)
        assert tr.derivatives(t) == ((0.8 * c, 1.0 * s), (-0.8 * s, 1.0 * c), (-0.8 * c, -1.0 * s),
                                     (0.8 * s, -1.0 * c), (0.8 * c, 1.0 * s))


@settings(max_examples=examples(60))
@given(trajectories(), st.floats(0.0, 600.0))
def test_kernel_reference_equals_the_python_one_to_the_last_bits(traj, t):
    """fast._curve_ref (the kernel's own evaluation of every kind, placed or not) = Trajectory.chained,
    to rounding: LLVM may fuse a multiply-add that Python rounds twice (seen here: a component that
    cancels to ~0 came out -2.49e-18 against -2.17e-18), so bit identity depends on the compiled target."""
    from wmr_cosim.controller.fast import T_CODE, reference, trajectory_vector

    v = trajectory_vector(traj)
    assert v[T_CODE] != 0.0
    out = np.empty(12)
    reference(v, t, out)
    ref = traj.chained(t)
    # a few ULP of the state's scale: terms that cancel to ~0 keep rounding noise of their O(1) parts
    assert np.allclose(out, ref, rtol=1e-14, atol=1e-15 * max(1.0, float(np.abs(ref).max()))), (traj, t, out - ref)


def test_kernel_evaluates_the_kinds_and_hands_other_trajectories_to_python():
    from wmr_cosim.controller.fast import trajectory_vector
    from wmr_cosim.controller.trajectory import FunctionTrajectory

    class Squashed(Ellipse):  # another curve under a known kind: must not take the kernel's ellipse code
        def _canonical(self, s):
            return super()._canonical(2.0 * s)

    assert trajectory_vector(Circle(1.0, cx=0.5))[0] == 1.0 and trajectory_vector(Limacon(0.2, 0.5))[0] == 3.0
    assert not trajectory_vector(Squashed(1.0, 0.5)).any()
    assert not trajectory_vector(FunctionTrajectory(Ellipse(1.0, 0.5).derivatives)).any()


TRAJS = [Ellipse(1.0, 0.8, rotation=0.5, cx=0.2), Circle(1.0, 0.78, cx=-0.6, cy=1.0, rate=0.8),
         Lemniscate(1.2, 0.3, math.pi / 2, cx=1.0, rate=0.4), Limacon(0.15, 0.5, math.pi, cx=0.2, cy=0.3),
         Limacon(0.15, 0.5, math.pi)]


@pytest.mark.parametrize("traj", TRAJS, ids=["placed-ellipse", "circle", "lemniscate", "limacon", "unplaced-limacon"])
def test_kernel_with_its_own_reference_equals_the_python_reference_run(traj):
    """300 steps of the numba controller: the reference evaluated in the kernel gives the same weights and
    voltages as the reference evaluated in Python and handed in (the code before), to 1e-12 relative
    (the two references may differ in the last bit, see above)."""
    from wmr_cosim.controller import fast

    p, dt = ControllerParams(), 0.002
    x0 = traj.chained(0.0)[:3] + np.array([0.0, 0.0, 0.2])
    out = []
    for in_kernel in (True, False):
        ctrl = AdaptiveController(p, traj, dt, backend="numba")
        if not in_kernel:
            ctrl._fast.traj[:] = 0.0
            ctrl._fast.in_kernel = False
        x, y, th = pose_from_chained(*x0)
        plant = ReferencePlant.create(PlantParams(h_max=dt), x0=x, y0=y, theta0=th)
        us = []
        for k in range(300):
            s = plant.s
            u = ctrl.step(k * dt, (s.x, s.y, s.theta), (s.v, s.omega))
            us.append(u)
            plant.step(u[0], u[1], dt)
        out.append((ctrl.W.copy(), np.array(us)))
    assert isinstance(fast.Kernel, type) and np.abs(out[0][0]).max() > 1e-3
    assert np.allclose(out[0][0], out[1][0], rtol=1e-12, atol=1e-15)
    assert np.allclose(out[0][1], out[1][1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("traj", [Ellipse(1.0, 0.8, rotation=0.5, cx=0.2), Lemniscate(1.2, 0.3, math.pi / 2, cx=1.0, rate=0.4)],
                         ids=["placed-ellipse", "lemniscate"])
def test_numba_kernel_uses_the_placed_reference(traj):
    """The numba kernel with a placed reference against the numpy controller (trajectory.chained)."""
    p, dt = ControllerParams(), 0.002
    x0 = traj.chained(0.0)[:3] + np.array([0.0, 0.0, 0.2])
    out = []
    for backend in ("numba", "numpy"):
        ctrl = AdaptiveController(p, traj, dt, backend=backend)
        x, y, th = pose_from_chained(*x0)
        plant = ReferencePlant.create(PlantParams(h_max=dt), x0=x, y0=y, theta0=th)
        for k in range(300):
            s = plant.s
            u = ctrl.step(k * dt, (s.x, s.y, s.theta), (s.v, s.omega))
            plant.step(u[0], u[1], dt)
        out.append((ctrl.W.copy(), np.array([plant.s.x, plant.s.y])))
    assert np.abs(out[0][0]).max() > 1e-3
    assert np.allclose(out[0][0], out[1][0], rtol=1e-8, atol=1e-10)
    assert np.allclose(out[0][1], out[1][1], rtol=1e-9, atol=1e-12)


# -- the scenario schema ------------------------------------------------------------------------

def _one(traj: dict) -> dict:
    return {"run": {"learning": "decentralized"}, "controller": {"rho": 0.0}, "robots": [{"trajectory": traj}]}


PLACEMENT_DEFAULTS = {"rotation": 0.0, "cx": 0.0, "cy": 0.0, "direction": "ccw", "rate": 1.0}


@pytest.mark.parametrize("name", ["paper-cooperative", "paper-decentralized", "paper-cooperative-frozen-beta",
                                  "paper-decentralized-frozen-beta"])
def test_paper_scenarios_keep_their_resolved_form_and_hash(name):
    sc = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    # the schema before placements existed: exactly these keys
    assert all(set(r["trajectory"]) == {"kind", "a", "b", "phase"} for r in sc.to_dict()["robots"])
    explicit = sc.with_overrides({f"robots[{k}].trajectory": dict(r.trajectory, **PLACEMENT_DEFAULTS)
                                  for k, r in enumerate(sc.robots)})
    assert explicit.sha256() == sc.sha256()
    moved = sc.with_overrides({"robots[0].trajectory": dict(sc.robots[0].trajectory, cx=0.01)})
    assert moved.sha256() != sc.sha256() and moved.robots[0].trajectory["cx"] == 0.01


@pytest.mark.parametrize("spec", [
    {"kind": "circle", "radius": 0.7, "cx": 0.1, "direction": "cw", "rate": 0.6},
    {"kind": "lemniscate", "a": 1.2, "b": 0.3, "cx": 1.0, "rate": 0.4, "phase": 1.5707963267948966},
    {"kind": "limacon", "a": 0.15, "b": 0.5, "cx": 0.2, "cy": 0.3, "phase": 3.141592653589793},
    {"kind": "ellipse", "a": 1.3, "b": 1.4, "rotation": 0.7854, "cx": -0.2, "cy": -0.1, "rate": 0.4},
], ids=lambda s: s["kind"])
def test_new_kinds_resolve_fully_and_round_trip(spec, tmp_path):
    sc = parse_scenario(_one(spec))
    tr = sc.robots[0].trajectory
    for k, v in spec.items():
        assert tr[k] == v
    if spec["kind"] != "ellipse":  # every placement field written out
        assert set(PLACEMENT_DEFAULTS) - ({"rotation"} if spec["kind"] == "circle" else set()) <= set(tr)
    # default x0: the desired chained state at t = 0 with x3 + 0.2
    ref = sc.robots[0].make_trajectory().chained(0.0)
    assert sc.robots[0].x0 == pytest.approx((ref[0], ref[1], ref[2] + 0.2))
    path = sc.dump_resolved(tmp_path / "s.toml")
    again = load_scenario(path)
    assert again.sha256() == sc.sha256()
    assert np.allclose(again.robots[0].make_trajectory().chained(2.0), ref * 0 + sc.robots[0].make_trajectory().chained(2.0))


BAD = [
    ({"kind": "circle"}, "robots[0].trajectory.radius", "required"),
    ({"kind": "circle", "radius": 0.0}, "robots[0].trajectory.radius", "must be > 0"),
    ({"kind": "circle", "radius": 1.0, "rotation": 0.5}, "robots[0].trajectory.rotation", "unknown field"),
    ({"kind": "circle", "radius": 1.0, "a": 0.5}, "robots[0].trajectory.a", "unknown field"),
    ({"kind": "circle", "radius": 1.0, "direction": "left"}, "robots[0].trajectory.direction", '"ccw" or "cw"'),
    ({"kind": "circle", "radius": 1.0, "direction": 1}, "robots[0].trajectory.direction", "expected a string"),
    ({"kind": "circle", "radius": 1.0, "rate": 0.0}, "robots[0].trajectory.rate", "must be > 0"),
    ({"kind": "circle", "radius": 1.0, "rate": 1000.0}, "robots[0].trajectory.rate", "must be <= 100"),
    ({"kind": "ellipse", "a": 1.0, "b": 1.0, "cx": float("nan")}, "robots[0].trajectory.cx", "finite"),
    ({"kind": "ellipse", "a": 1.0, "b": 1.0, "cy": "0"}, "robots[0].trajectory.cy", "expected a number"),
    ({"kind": "ellipse", "a": 1.0, "b": 1.0, "rotation": 1e9}, "robots[0].trajectory.rotation", "must be <="),
    ({"kind": "ellipse", "a": 1.0, "b": 1.0, "radius": 1.0}, "robots[0].trajectory.radius", "unknown field"),
    ({"kind": "lemniscate", "a": 1.0}, "robots[0].trajectory.b", "required"),
    ({"kind": "lemniscate", "a": -1.0, "b": 0.3}, "robots[0].trajectory.a", "must be > 0"),
    ({"kind": "lemniscate", "a": 1e-6, "b": 1e-6}, "robots[0].trajectory", "slows to"),
    ({"kind": "limacon", "a": 0.5, "b": 0.5}, "robots[0].trajectory.b", "cardioid"),
    ({"kind": "limacon", "a": 0.5, "b": 0.5002}, "robots[0].trajectory", "slows to"),
    ({"kind": "spiral", "a": 1.0}, "robots[0].trajectory.kind", "unknown kind"),
]


@pytest.mark.parametrize("traj,field,fragment", BAD, ids=[f"{b[1]}:{b[2]}" for b in BAD])
def test_bad_trajectory_names_the_field(traj, field, fragment):
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(_one(traj))
    msg = str(ei.value)
    assert "\n" not in msg and ei.value.field == field and fragment in msg, msg


# -- closed loop: a few seconds of lockstep co-simulation per kind -------------------------------

@pytest.fixture(scope="module")
def study_run(fmu_path, tmp_path_factory):
    """The study's four robots (one per kind), cooperative: a 10 s run directory (lockstep)."""
    from wmr_cosim.cosim.run import run_scenario

    sc = load_scenario(STUDY / "cooperative.toml").replace_run(duration=10.0)
    out = tmp_path_factory.mktemp("study") / "run"
    metrics = run_scenario(sc, out, fmu_path=fmu_path)
    with np.load(out / "trace.npz", allow_pickle=False) as z:
        tr = {k: z[k] for k in ("t", "x", "y", "xd", "yd")}
    return sc, out, tr, metrics


@pytest.mark.parametrize("r", range(4), ids=["ellipse", "circle", "lemniscate", "limacon"])
def test_every_kind_is_tracked_inside_the_barriers(study_run, r):
    sc, _, tr, metrics = study_run
    rb = sc.robots[r]
    assert rb.trajectory["kind"] == ["ellipse", "circle", "lemniscate", "limacon"][r]
    m = metrics["robots"][rb.name]
    assert m["constraint_violations"] == 0 and max(m["z_max_ratio"]) < 0.9, m["z_max_ratio"]
    err = np.hypot(tr["x"][r] - tr["xd"][r], tr["y"][r] - tr["yd"][r])
    assert err[0] == pytest.approx(0.2, abs=1e-3)  # z1(0) = -0.2 at rest: 0.2 m off
    # the robot stays with its moving reference, where standing still at the start would not. Measured
    # max 0.22-0.25 m (the slow references, 0.4 rad/s, pull z1 in slowly: z1' ~ -k1 omega_d^2 z1) and
    # 0.38 m for the circle, whose neighbours' weights, learned on other orbits, pull its f^ off during
    # the transient (decentralized it stays within 0.2 m)
    assert err.max() < 0.45, err.max()
    assert np.hypot(tr["x"][r][0] - tr["xd"][r], tr["y"][r][0] - tr["yd"][r]).max() > 0.9
    assert err[-50:].max() < err.max()  # and it is no longer at its worst


def test_run_orbits_agree_with_the_analytic_orbits(study_run):
    """orbits.npz (NN inputs of the last 10 %, here 9-10 s) lies on the robot's own analytic orbit:
    measured 0.06-0.15 grid spacings from it, and at least 0.23 from every other robot's."""
    from wmr_cosim.controller.orbits import directed, nn_orbit, normalise, run_orbits

    sc, out, _, _ = study_run
    rbf = sc.controller.rbf
    X = run_orbits(out)
    assert X.shape[:1] == (4,) and X.shape[2] == 6 and X.shape[1] >= 90 and np.all(np.isfinite(X))
    analytic = [normalise(nn_orbit(rb.make_trajectory()), rbf) for rb in sc.robots]
    for r in range(4):
        d = [float(directed(normalise(X[r], rbf), o).mean()) for o in analytic]
        own = d.pop(r)
        assert own < 0.2 and own < 0.7 * min(d), (r, own, d)
