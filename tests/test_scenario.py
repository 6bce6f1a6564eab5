"""Scenario loading: the shipped files, defaults, round trip, field-named errors, fuzzing."""
from __future__ import annotations

import copy
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from conftest import examples

from wmr_cosim.cosim.scenario import RobotConfig, Scenario, ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
SCENARIO_FILES = sorted(SCENARIOS.glob("*.toml"))
PAPER = SCENARIOS / "paper-cooperative.toml"


def paper_dict() -> dict:
    import tomllib

    return tomllib.loads(PAPER.read_text())


# ---------------------------------------------------------------------------------------------
# the shipped scenario files


def test_scenario_files_exist():
    names = {p.name for p in SCENARIO_FILES}
    assert {"paper-cooperative.toml", "paper-decentralized.toml", "paper-cooperative-frozen-beta.toml",
            "paper-decentralized-frozen-beta.toml"} <= names


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_every_scenario_file_loads_and_round_trips(path, tmp_path):
    overrides = {}
    if "[[network_fmus]]" in path.read_text():  # its FMU is built, not shipped: the C node, here into tmp_path
        from wmr_cosim.lsbus_fmus.c_node import build_c_node_fmu
        import tomllib

        for j, nf in enumerate(tomllib.loads(path.read_text())["network_fmus"]):
            robot = int(Path(nf["fmu"]).stem.removeprefix("WMRCNode"))
            overrides[f"network_fmus[{j}].fmu"] = str(build_c_node_fmu(tmp_path / "fmu", robot))
    scn = load_scenario(path, overrides) if overrides else load_scenario(path)
    assert isinstance(scn, Scenario)
    assert scn.run.name == path.stem  # file name and run name agree
    dumped = scn.dump_resolved(tmp_path / "resolved.toml")
    again = load_scenario(dumped)
    assert again == scn
    assert again.sha256() == scn.sha256()
    assert again.to_dict() == scn.to_dict()


def test_paper_cooperative_matches_section_5():
    scn = load_scenario(PAPER)
    assert scn.run.learning == "cooperative"
    assert scn.run.duration == 500.0 and scn.run.knowledge_window == (450.0, 500.0)
    assert scn.controller.rho == 2.0
    assert (scn.controller.k1, scn.controller.k2, scn.controller.k3) == (1.3, 1.5, 1.5)
    assert (scn.controller.k41, scn.controller.k42, scn.controller.Kv) == (2.0, 2.0, (60.0, 60.0))
    assert scn.controller.l_e == (0.35, 0.35, 1.5, 1.2)
    assert scn.controller.rbf.size == 2160
    np.testing.assert_array_equal(scn.graph, [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    assert [(r.trajectory["a"], r.trajectory["b"]) for r in scn.robots] == [(0.8, 1.0), (1.0, 0.8), (1.2, 1.0)]
    assert [r.x0 for r in scn.robots] == [(math.pi / 2, 0.0, 1.0), (math.pi / 2, 0.0, 1.2), (math.pi / 2, 0.0, 1.4)]
    assert all(r.xi0 == (0.0, 0.0) for r in scn.robots)
    # docs/errata.md T3: every robot starts at z1 = x3_d(0) - x3(0) = -0.2. On the ellipse (a cos t, b sin t),
    # at t = 0: position (a, 0), heading pi/2, so x3_d = a sin(pi/2) - 0 = a.
    for r in scn.robots:
        assert r.trajectory["a"] - r.x0[2] == pytest.approx(-0.2)


def test_paper_initial_errors_agree_with_the_controller():
    import wmr_cosim.controller.kinematics as kin

    scn = load_scenario(PAPER)
    for r in scn.robots:
        ratios = kin.initial_error_ratios(scn.controller, r.make_trajectory(), r.x0, r.xi0)
        assert ratios[0] == pytest.approx(0.2 / 0.35)
        assert np.all(ratios < 1)


def test_variants_differ_from_the_base_only_where_intended():
    base = load_scenario(PAPER).to_dict()
    dec = load_scenario(SCENARIOS / "paper-decentralized.toml").to_dict()
    assert dec["run"]["learning"] == "decentralized" and dec["controller"]["rho"] == 0.0
    for variant, changes in [
        (dec, {("run", "name"), ("run", "learning"), ("controller", "rho")}),
        (load_scenario(SCENARIOS / "paper-cooperative-frozen-beta.toml").to_dict(),
         {("run", "name"), ("controller", "freeze_beta")}),
        (load_scenario(SCENARIOS / "paper-decentralized-frozen-beta.toml").to_dict(),
         {("run", "name"), ("run", "learning"), ("controller", "rho"), ("controller", "freeze_beta")}),
    ]:
        diff = {(sec, k) for sec in ("run", "controller", "bus") for k in base[sec] if base[sec][k] != variant[sec][k]}
        assert diff == changes
        assert variant["robots"] == base["robots"] and variant["graph"] == base["graph"]
    frozen = load_scenario(SCENARIOS / "paper-cooperative-frozen-beta.toml")
    assert frozen.controller.freeze_beta is True


def test_empty_scenario_is_the_paper_experiment():
    """Every default is the paper's: an empty file resolves to paper-cooperative.toml exactly."""
    assert parse_scenario({}) == load_scenario(PAPER)


# ---------------------------------------------------------------------------------------------
# resolution, defaults, overrides


def test_defaults_fill_omitted_fields(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[run]\nduration = 20\n[[robots]]\ntrajectory = { kind = "ellipse", a = 1.1, b = 1.0 }\n')
    scn = load_scenario(p)
    assert scn.run.duration == 20.0 and isinstance(scn.run.duration, float)
    assert scn.run.knowledge_window == (18.0, 20.0)  # the last 10 %
    assert scn.robots[0].name == "robot1"
    # default start: the desired chained state at t = 0 shifted by +0.2 in x3 (z1 = -0.2 as in the paper)
    assert scn.robots[0].x0 == pytest.approx((math.pi / 2, 0.0, 1.3))
    assert scn.graph.shape == (1, 1)
    d = scn.to_dict()
    assert set(d["controller"]) >= {"k1", "gamma_w", "rbf"} and set(d["bus"]) >= {"url", "weight_period"}
    assert set(d["robots"][0]["plant"]) >= {"m", "J", "r", "R"}


def test_relative_knowledge_path_resolves_against_the_scenario_dir(tmp_path, monkeypatch):
    sub = tmp_path / "scn"
    sub.mkdir()
    (sub / "learned.npz").write_bytes(b"x")
    (sub / "s.toml").write_text('[run]\nlearning = "static"\nknowledge = "learned.npz"\n')
    monkeypatch.chdir(tmp_path)
    scn = load_scenario(sub / "s.toml")
    assert Path(scn.run.knowledge) == (sub / "learned.npz").resolve()
    # the resolved dump stays loadable from anywhere
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert load_scenario(scn.dump_resolved(other / "r.toml")) == scn


def test_plant_overrides_round_trip(tmp_path):
    d = paper_dict()
    d["robots"][1]["plant"] = {"m": 10, "L_a": 0.002, "u_max": 24.0}
    scn = parse_scenario(d)
    assert scn.robots[1].plant.m == 10.0 and scn.robots[1].plant.L_a == 0.002
    assert scn.robots[0].plant.m == 9.0
    assert load_scenario(scn.dump_resolved(tmp_path / "r.toml")) == scn


def test_sha256_is_stable_and_sensitive(tmp_path):
    a = load_scenario(PAPER)
    copy_path = tmp_path / "copy.toml"
    copy_path.write_text(PAPER.read_text())
    assert load_scenario(copy_path).sha256() == a.sha256()  # location does not matter
    assert len(a.sha256()) == 64
    assert a.replace_run(seed=1).sha256() != a.sha256()


def test_overrides_revalidate_and_window_follows_duration():
    scn = load_scenario(PAPER)
    short = scn.replace_run(duration=20.0)
    assert short.run.duration == 20.0 and short.run.knowledge_window == (18.0, 20.0)
    assert short.robots == scn.robots
    wp = scn.with_overrides({"bus.weight_period": 0.05, "robots[1].x0": [math.pi / 2, 0.0, 1.1]})
    assert wp.bus.weight_period == 0.05 and wp.robots[1].x0[2] == 1.1
    with pytest.raises(ScenarioError) as ei:
        scn.replace_run(dt=-1.0)
    assert str(ei.value).startswith("run.dt: ")
    with pytest.raises(ScenarioError) as ei:
        scn.with_overrides({"controller.gamma_w": "abc"})
    assert str(ei.value) == 'controller.gamma_w: expected a number, got "abc"'


def test_run_derived_sizes():
    r = load_scenario(PAPER).run
    assert r.n_steps == 250_000 and r.record_every == 5 and r.dt_us == 2000


# ---------------------------------------------------------------------------------------------
# initial pose: inverse of the chained transform (10)


@given(x=st.floats(-5, 5), y=st.floats(-5, 5), th=st.floats(-10, 10), v=st.floats(-3, 3), w=st.floats(-3, 3))
@settings(max_examples=examples(200), deadline=None)
def test_initial_pose_inverts_the_chained_transform(x, y, th, v, w):
    # forward map as the paper prints it (10): x1 = th, x2 = x c + y s, x3 = x s - y c; eta = Lambda xi
    c, s = math.cos(th), math.sin(th)
    x1, x2, x3 = th, x * c + y * s, x * s - y * c
    xi1 = w  # eta2 = omega = xi1
    xi2 = v - x3 * xi1  # eta1 = v = x3 xi1 + xi2
    r = RobotConfig(name="r", trajectory={"kind": "ellipse", "a": 1.0, "b": 1.0, "phase": 0.0},
                    x0=(x1, x2, x3), xi0=(xi1, xi2))
    px, py, pth, pv, pw = r.initial_pose()
    assert (px, py, pth, pv, pw) == pytest.approx((x, y, th, v, w), abs=1e-9)


def test_initial_pose_of_the_paper_robots():
    # robot 1 starts at x3 = 1.0 with heading pi/2: position (1, 0), at rest
    r1 = load_scenario(PAPER).robots[0]
    assert r1.initial_pose() == pytest.approx((1.0, 0.0, math.pi / 2, 0.0, 0.0), abs=1e-12)


# ---------------------------------------------------------------------------------------------
# bad inputs -> exact field named


def _set(d, path, value):
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


def _del(d, path):
    node = d
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]


BAD = [
    # (mutation, expected field, expected message fragment)
    (lambda d: _set(d, ["robots", 2, "x0"], [1.0, 2.0]), "robots[2].x0", "expected 3 numbers, got 2"),
    (lambda d: _set(d, ["controller", "gamma_w"], "abc"), "controller.gamma_w", 'expected a number, got "abc"'),
    (lambda d: _set(d, ["bus", "weight_periode"], 0.2), "bus.weight_periode", "unknown field"),
    (lambda d: _set(d, ["run", "duration"], 0.0), "run.duration", "must be > 0"),
    (lambda d: _set(d, ["run", "duration"], -5), "run.duration", "must be > 0"),
    (lambda d: _set(d, ["run", "duration"], 1e9), "run.duration", "must be <= 1e+06"),
    (lambda d: _set(d, ["run", "duration"], float("nan")), "run.duration", "finite"),
    (lambda d: _set(d, ["run", "duration"], float("inf")), "run.duration", "finite"),
    (lambda d: _set(d, ["run", "dt"], 0.0), "run.dt", "must be > 0"),
    (lambda d: _set(d, ["run", "dt"], 0.0000015), "run.dt", "microseconds"),
    (lambda d: _set(d, ["run", "dt"], True), "run.dt", "expected a number, got true"),
    (lambda d: _set(d, ["run", "seed"], 1.5), "run.seed", "expected an integer"),
    (lambda d: _set(d, ["run", "seed"], 10**30), "run.seed", "must be <="),
    (lambda d: _set(d, ["run", "learning"], "greedy"), "run.learning", "unknown mode"),
    (lambda d: _set(d, ["run", "realtime"], 1), "run.realtime", "expected true or false"),
    (lambda d: _set(d, ["run", "record_period"], 0.003), "run.record_period", "multiple of run.dt"),
    (lambda d: _set(d, ["run", "knowledge_window"], [480.0, 470.0]), "run.knowledge_window", "t1 < t2"),
    (lambda d: _set(d, ["run", "knowledge_window"], [450.0, 600.0]), "run.knowledge_window", "<= run.duration"),
    (lambda d: _set(d, ["run", "knowledge_window"], [450.0]), "run.knowledge_window", "expected 2 numbers, got 1"),
    (lambda d: _set(d, ["run", "name"], "a/b"), "run.name", "not a valid name"),
    (lambda d: _set(d, ["run", "learning"], "static"), "run.knowledge", "required"),
    (lambda d: (_set(d, ["run", "learning"], "static"), _set(d, ["run", "knowledge"], "/no/such/file.npz")),
     "run.knowledge", "file not found"),
    (lambda d: _set(d, ["run", "speed"], 2), "run.speed", "unknown field"),
    (lambda d: _set(d, ["extra"], {}), "extra", "unknown field"),
    (lambda d: _set(d, ["run"], 5), "run", "expected a table"),
    (lambda d: _set(d, ["controller", "l_e"], [0.35, 0.35, 1.5]), "controller.l_e", "expected 4 numbers, got 3"),
    (lambda d: _set(d, ["controller", "l_e"], [0.35, -0.35, 1.5, 1.2]), "controller.l_e[1]", "must be > 0"),
    (lambda d: _set(d, ["controller", "Kv"], 60.0), "controller.Kv", "expected 2 numbers, got 60.0"),
    (lambda d: _set(d, ["controller", "k1"], 0.0), "controller.k1", "must be > 0"),
    (lambda d: _set(d, ["controller", "gamma_w"], 1e300), "controller.gamma_w", "must be <="),
    (lambda d: _set(d, ["controller", "freeze_beta"], "yes"), "controller.freeze_beta", "expected true or false"),
    (lambda d: _set(d, ["controller", "rho"], 0.0), "controller.rho", "must be > 0"),
    (lambda d: _set(d, ["controller", "beta_box"], [2.0, 0.5]), "controller.beta_box", "lo < hi"),
    (lambda d: _set(d, ["controller", "rbf", "n"], [4, 5, 3, 4, 3, 2.5]), "controller.rbf.n[5]", "expected an integer"),
    (lambda d: _set(d, ["controller", "rbf", "n"], [4, 5, 3]), "controller.rbf", "same length"),
    (lambda d: _set(d, ["controller", "rbf", "hi"], [1.5, 2.0, 2.0, 1.5, 1.0, -1.0]), "controller.rbf.hi[5]", "must exceed"),
    (lambda d: _set(d, ["controller", "rbf", "widht"], 1.4), "controller.rbf.widht", "unknown field"),
    (lambda d: _set(d, ["controller", "rbf"], [1]), "controller.rbf", "expected a table"),
    (lambda d: _set(d, ["bus", "nominal_bitrate"], "fast"), "bus.nominal_bitrate", "expected an integer"),
    (lambda d: _set(d, ["bus", "data_bitrate"], -1), "bus.data_bitrate", "must be >= 1"),
    (lambda d: _set(d, ["bus", "weight_period"], 0.0), "bus.weight_period", "must be > 0"),
    (lambda d: _set(d, ["bus", "weight_period"], 0.003), "bus.weight_period", "multiple of run.dt"),
    (lambda d: _set(d, ["bus", "weight_encoding"], "int8"), "bus.weight_encoding", "must be one of"),
    (lambda d: _set(d, ["bus", "url"], "tcp://x"), "bus.url", "unknown bus URL scheme 'tcp'"),
    (lambda d: _set(d, ["bus", "url"], "can0"), "bus.url", "malformed bus URL"),
    (lambda d: _set(d, ["bus", "data_bitrate"], 500_000), "bus.data_bitrate", "must be >= nominal_bitrate"),
    (lambda d: _set(d, ["bus", "log"], "../x.log"), "bus.log", "file name"),
    (lambda d: _set(d, ["robots"], []), "robots", "at least 1"),
    (lambda d: _set(d, ["robots"], [{"trajectory": {"kind": "ellipse", "a": 1, "b": 1}}] * 33), "robots", "at most 32"),
    (lambda d: _set(d, ["robots"], {"name": "r"}), "robots", "array of tables"),
    (lambda d: _set(d, ["robots", 0, "trajectory", "kind"], "spiral"), "robots[0].trajectory.kind", "unknown kind"),
    (lambda d: _del(d, ["robots", 0, "trajectory", "kind"]), "robots[0].trajectory.kind", "required"),
    (lambda d: _del(d, ["robots", 1, "trajectory", "b"]), "robots[1].trajectory.b", "required"),
    (lambda d: _set(d, ["robots", 1, "trajectory", "a"], -1.0), "robots[1].trajectory.a", "must be > 0"),
    (lambda d: _set(d, ["robots", 1, "trajectory", "c"], 1.0), "robots[1].trajectory.c", "unknown field"),
    (lambda d: _set(d, ["robots", 2, "x0"], [1.0, "a", 2.0]), "robots[2].x0[1]", 'expected a number, got "a"'),
    (lambda d: _set(d, ["robots", 2, "x0"], [1.0, float("nan"), 2.0]), "robots[2].x0[1]", "finite"),
    (lambda d: _set(d, ["robots", 0, "xi0"], [0.0, 0.0, 0.0]), "robots[0].xi0", "expected 2 numbers, got 3"),
    (lambda d: _set(d, ["robots", 1, "name"], "robot1"), "robots[1].name", "duplicate name"),
    (lambda d: _set(d, ["robots", 1, "name"], "robot 2"), "robots[1].name", "not a valid robot name"),
    (lambda d: _set(d, ["robots", 1, "colour"], "red"), "robots[1].colour", "unknown field"),
    (lambda d: _set(d, ["robots", 1, "plant"], {"m": -9.0}), "robots[1].plant.m", "must be > 0"),
    (lambda d: _set(d, ["robots", 1, "plant"], {"L_a": -1e-3}), "robots[1].plant.L_a", "must be >= 0"),
    (lambda d: _set(d, ["robots", 1, "plant"], {"mass": 9.0}), "robots[1].plant.mass", "unknown field"),
    (lambda d: _set(d, ["robots", 1, "plant"], {"m": "heavy"}), "robots[1].plant.m", "expected a number"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, 1], [1, 0]]), "graph.adjacency", "expected 3 rows"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, 1, 0], [1, 0], [0, 1, 0]]), "graph.adjacency[1]",
     "expected 3 numbers"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, 1, 0], [0, 0, 1], [0, 1, 0]]), "graph.adjacency", "not symmetric"),
    (lambda d: _set(d, ["graph", "adjacency"], [[1, 1, 0], [1, 0, 1], [0, 1, 0]]), "graph.adjacency[0][0]", "diagonal"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, -1, 0], [-1, 0, 1], [0, 1, 0]]), "graph.adjacency[0][1]",
     "must be >= 0"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, 1, 0], [1, 0, 0], [0, 0, 0]]), "graph.adjacency", "not connected"),
    (lambda d: _set(d, ["graph", "adjacency"], [[0, "x", 0], [1, 0, 1], [0, 1, 0]]), "graph.adjacency[0][1]",
     'expected a number, got "x"'),
    (lambda d: _set(d, ["graph", "edges"], []), "graph.edges", "unknown field"),
]


@pytest.mark.parametrize("mutate,field,fragment", BAD, ids=[b[1] + ":" + b[2][:20] for b in BAD])
def test_bad_input_names_the_field(mutate, field, fragment):
    d = paper_dict()
    mutate(d)
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.split(": ", 1)[0] == field, msg
    assert fragment in msg, msg
    assert ei.value.field == field


def _generic_cases():
    """Every field of the dataclasses behind [controller], [controller.rbf], [bus], [robots.plant]:
    a wrong-typed value must be rejected naming that field (fields added later included)."""
    from dataclasses import fields

    from wmr_cosim.bus.config import BusConfig
    from wmr_cosim.controller.params import ControllerParams, RBFSpec
    from wmr_cosim.plant_fmus.reference import PlantParams

    cases = []
    for section, cls in (("controller", ControllerParams), ("controller.rbf", RBFSpec), ("bus", BusConfig),
                         ("robots[1].plant", PlantParams)):
        for f in fields(cls):
            if section == "controller" and f.name == "rbf":
                continue
            cases.append((section, f.name))
    return cases


@pytest.mark.parametrize("section,name", _generic_cases(), ids=lambda v: str(v))
def test_every_dataclass_field_is_type_checked(section, name):
    for wrong in ({"nested": 1}, [[1], [2]]):  # neither fits any scalar or tuple field
        d = paper_dict()
        node = d
        for part in section.replace("[1]", ".1").split("."):
            node = node[int(part)] if part.isdigit() else node.setdefault(part, {})
        node[name] = wrong
        with pytest.raises(ScenarioError) as ei:
            parse_scenario(d)
        where = str(ei.value).split(": ", 1)[0]
        assert where == f"{section}.{name}" or where.startswith(f"{section}.{name}["), str(ei.value)


def test_disconnected_graph_is_fine_when_decentralized():
    d = paper_dict()
    d["run"]["learning"] = "decentralized"
    del d["controller"]["rho"]
    d["graph"]["adjacency"] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
    assert parse_scenario(d).controller.rho == 0.0


def test_decentralized_rejects_a_nonzero_rho():
    d = paper_dict()
    d["run"]["learning"] = "decentralized"
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert str(ei.value).startswith("controller.rho: must be 0")


def test_initial_state_outside_the_barrier_names_x0():
    d = paper_dict()
    d["robots"][2]["x0"] = [math.pi / 2, 0.0, 1.2 + 0.43]  # z1 = 1.2 - 1.63 = -0.43, |z1|/0.35 = 1.23
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    msg = str(ei.value)
    assert msg.startswith("robots[2].x0: initial state outside the barrier bounds (|z1|/l_e1 = 1.23 with "
                          "x0 = [1.571, 0, 1.63]); the trajectory starts at x0 = [")
    # the hint is the trajectory's chained state at t = 0: starting there, z1 = z2 = 0
    hint = [float(v) for v in msg.rsplit("[", 1)[1].rstrip("]").split(",")]
    sc = parse_scenario(paper_dict())
    ref = sc.robots[2].make_trajectory().chained(0.0)
    np.testing.assert_allclose(hint, ref[:3], rtol=1e-3, atol=1e-4)


def test_the_default_rest_start_on_a_fast_trajectory_names_xi0_and_the_velocity_that_fits():
    """A trajectory too fast to start from rest (the default xi0 = [0, 0]) is refused naming
    xi0 and the velocity the kinematic law asks for; that velocity, as printed, is accepted
    and starts with |z3|/l_e3 near 0 (`initial_error_ratios`, independent of the hint)."""
    from wmr_cosim.controller.kinematics import initial_error_ratios

    d = paper_dict()
    d["robots"] = [{"trajectory": {"kind": "limacon", "a": 1.0, "b": 0.5}}]
    d.pop("graph", None)
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    msg = str(ei.value)
    assert msg.startswith("robots[0].xi0: initial state outside the barrier bounds (|z3,1|/l_e31 = ")
    assert "with xi0 = [0, 0]); xi0 = [" in msg and msg.endswith("starts on the kinematic law (z3 = 0)")
    xi = [float(v) for v in msg.split("); xi0 = [")[1].split("]")[0].split(",")]
    d["robots"][0]["xi0"] = xi
    sc = parse_scenario(d)
    r = sc.robots[0]
    ratios = initial_error_ratios(sc.controller, r.make_trajectory(), r.x0, r.xi0)
    assert max(ratios[:2]) < 1.0 and max(ratios[2:4]) < 0.01, ratios


def test_initial_velocity_outside_the_barrier_names_xi0():
    d = paper_dict()
    d["robots"][0]["xi0"] = [5.0, 0.0]  # z3,1 = xi_v1 - xi1 ~ 1.2 - 5 : far beyond l_e31 = 1.5
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert str(ei.value).startswith("robots[0].xi0: initial state outside the barrier bounds (|z3,1|/l_e31 = ")


def test_consensus_limit_check_wiring(monkeypatch):
    """The check calls bus.load.consensus_period_limit(rho, lambda_max(L)) and names bus.weight_period."""
    calls = []

    def fake_limit(rho, eig):
        calls.append((rho, eig))
        return 0.33

    fake = types.ModuleType("wmr_cosim.bus.load")
    fake.consensus_period_limit = fake_limit
    monkeypatch.setitem(sys.modules, "wmr_cosim.bus.load", fake)
    d = paper_dict()
    d["bus"]["weight_period"] = 0.5
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert str(ei.value) == "bus.weight_period: 0.5 s is unstable for rho=2 and this graph (limit 0.33 s)"
    # path graph on 3 nodes: Laplacian eigenvalues 0, 1, 3
    assert calls[-1][0] == 2.0 and calls[-1][1] == pytest.approx(3.0)
    d["bus"]["weight_period"] = 0.3
    assert parse_scenario(d).bus.weight_period == 0.3
    d["run"]["learning"] = "decentralized"  # no sharing, no check
    del d["controller"]["rho"]
    d["bus"]["weight_period"] = 5.0
    n = len(calls)
    parse_scenario(d)
    assert len(calls) == n


def test_consensus_limit_with_the_real_bus_model():
    import wmr_cosim.bus.load as load

    limit = load.consensus_period_limit(2.0, 3.0)
    assert load_scenario(PAPER).bus.weight_period < limit  # the paper scenario is stable
    d = paper_dict()
    d["bus"]["weight_period"] = round(math.ceil(limit / 0.002) * 0.002 + 0.002, 6)
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d)
    assert str(ei.value).startswith("bus.weight_period: ") and "unstable" in str(ei.value)


def test_loader_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nduration = 1")
    with pytest.raises(ScenarioError, match="invalid TOML"):
        load_scenario(bad)
    bad.write_bytes(b"\xff\xfe[run]")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="directory"):
        load_scenario(tmp_path)


def test_nan_and_inf_from_toml_text(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[controller]\nk1 = nan\n")
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert str(ei.value) == "controller.k1: expected a finite number, got nan"
    p.write_text("[bus]\nweight_period = -inf\n")
    with pytest.raises(ScenarioError, match=r"^bus\.weight_period: expected a finite number"):
        load_scenario(p)


# ---------------------------------------------------------------------------------------------
# fuzzing: the loader raises ScenarioError and nothing else

_FIELD_PATHS = [
    ("run",), ("run", "name"), ("run", "duration"), ("run", "dt"), ("run", "seed"), ("run", "learning"),
    ("run", "knowledge"), ("run", "knowledge_window"), ("run", "record_period"), ("run", "realtime"),
    ("graph",), ("graph", "adjacency"), ("graph", "adjacency", 1), ("graph", "adjacency", 0, 1),
    ("controller",), ("controller", "k1"), ("controller", "l_e"), ("controller", "l_e", 2), ("controller", "Kv"),
    ("controller", "rho"), ("controller", "gamma_w"), ("controller", "beta_box"), ("controller", "freeze_beta"),
    ("controller", "rbf"), ("controller", "rbf", "n"), ("controller", "rbf", "n", 0), ("controller", "rbf", "lo"),
    ("controller", "rbf", "width"), ("bus",), ("bus", "url"), ("bus", "nominal_bitrate"), ("bus", "weight_period"),
    ("bus", "weight_encoding"), ("bus", "log"), ("robots",), ("robots", 0), ("robots", 1, "name"),
    ("robots", 2, "x0"), ("robots", 2, "x0", 2), ("robots", 0, "xi0"), ("robots", 1, "trajectory"),
    ("robots", 1, "trajectory", "kind"), ("robots", 1, "trajectory", "a"), ("robots", 0, "plant"),
    ("robots", 0, "plant", "m"), ("robots", 0, "plant", "h_max"),
]

_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**40), max_value=10**40),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from([0, 1, -1, 0.0, 1e-12, 1e12, 1e308, "cooperative", "static", "ellipse", "virtual://x",
                     float("nan"), float("inf"), 2**63, 0.002, 0.5]),
)
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=4)), max_leaves=12)
_DELETE = object()


def _apply(d, path, value):
    node = d
    for k in path[:-1]:
        try:
            node = node[k]
        except (KeyError, IndexError, TypeError):
            return
    last = path[-1]
    try:
        if value is _DELETE:
            del node[last]
        elif isinstance(node, dict) or (isinstance(node, list) and isinstance(last, int) and last < len(node)):
            node[last] = value
    except (KeyError, IndexError, TypeError):
        pass


def _check_only_scenario_error(d):
    try:
        scn = parse_scenario(d)
    except ScenarioError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg
        return
    # accepted: it must be a consistent, dumpable scenario
    assert isinstance(scn, Scenario)
    assert parse_scenario(scn.to_dict()) == scn


@given(st.lists(st.tuples(st.sampled_from(_FIELD_PATHS), st.one_of(_values, st.just(_DELETE))), min_size=1, max_size=4))
@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fuzz_mutated_scenarios_raise_only_scenario_error(mutations):
    d = copy.deepcopy(_PAPER_DICT)
    for path, value in mutations:
        if value is None:  # TOML has no null: use None to mean "an unknown extra key"
            _apply(d, path[:-1] + ("unknown_" + str(path[-1]),), 1)
        else:
            _apply(d, path, value)
    _check_only_scenario_error(d)


@given(_values)
@settings(max_examples=examples(150), deadline=None)
def test_fuzz_arbitrary_documents(doc):
    _check_only_scenario_error(doc)


@given(st.binary(max_size=300))
@settings(max_examples=examples(200), deadline=None)
def test_fuzz_random_bytes_file(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("fz") / "s.toml"
    p.write_bytes(data)
    try:
        load_scenario(p)
    except ScenarioError as exc:
        assert "\n" not in str(exc)


@given(st.dictionaries(st.sampled_from(["run", "graph", "controller", "bus", "robots", "x"]),
                       st.dictionaries(st.text(min_size=1, max_size=10), _scalars.filter(lambda v: v is not None),
                                       max_size=4), max_size=4))
@settings(max_examples=examples(150), deadline=None)
def test_fuzz_toml_text_round_trip_through_the_loader(tmp_path_factory, doc):
    p = tmp_path_factory.mktemp("tt") / "s.toml"  # a fresh file per example
    p.write_text(tomli_w.dumps(doc))
    try:
        load_scenario(p)
    except ScenarioError as exc:
        assert "\n" not in str(exc)


_PAPER_DICT = paper_dict()


def test_readme_documents_every_field():
    """scenarios/README.md names every accepted field (a field added to a dataclass needs a line there)."""
    from dataclasses import fields

    from wmr_cosim.bus.config import BusConfig
    from wmr_cosim.controller.params import ControllerParams, RBFSpec
    from wmr_cosim.cosim.scenario import RunConfig
    from wmr_cosim.plant_fmus.reference import PlantParams

    text = (SCENARIOS / "README.md").read_text()
    missing = [f"{sec}.{f.name}" for sec, cls in (("run", RunConfig), ("controller", ControllerParams),
                                                  ("controller.rbf", RBFSpec), ("bus", BusConfig),
                                                  ("robots.plant", PlantParams))
               for f in fields(cls) if f"`{f.name}`" not in text]
    assert not missing, f"scenarios/README.md does not document: {', '.join(missing)}"
