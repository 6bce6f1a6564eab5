"""What passes validation must run; what cannot run as specified is refused before anything starts.

Issue 9, items 11 (lockstep on non-virtual buses), 13 (bus load, step cycle, robots never
commanded), 14 (memory bound) and 15 (tracebacks from scenarios that validated).
"""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from conftest import examples, run_cli
from wmr_cosim.bus.timing import frame_time_ns
from wmr_cosim.bus.url import BusURLError
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.feasibility import check_feasible, memory_limit, scenario_load_table, step_cycle
from wmr_cosim.cosim.records.sampler import Sampler
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario, parse_scenario
from wmr_cosim.plant_fmus.fmu import PlantFMU, PlantFMUError
from wmr_cosim.plant_fmus.reference import RK4_STABLE_HLAMBDA, PlantParams

ROOT = Path(__file__).resolve().parent.parent
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
HALF_PI = math.pi / 2


def _robots(n: int) -> list[dict]:
    """n robots on ellipses a = 0.8 ... 0.89 (every start inside the barriers, z1(0) = -0.2)."""
    out = []
    for i in range(n):
        a = 0.8 + 0.01 * (i % 10)
        out.append({"name": f"robot{i + 1}", "trajectory": {"kind": "ellipse", "a": a, "b": 1.0},
                    "x0": [HALF_PI, 0.0, a + 0.2]})
    return out


def _scenario(n_robots: int = 3, *, run: dict | None = None, bus: dict | None = None, **top):
    d = {"run": {"name": "feas", "duration": 0.04, "learning": "decentralized", **(run or {})},
         "bus": dict(bus or {}), "robots": _robots(n_robots), **top}
    return parse_scenario(d)




def _one_line_error(rc: int, err: str, *fragments: str) -> None:
    assert rc == 2, (rc, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in err, (f, err)


# -- item 11: lockstep only on the bus it models --------------------------------------------

@pytest.mark.parametrize("url", ["remote://127.0.0.1:1", "socketcan://vcan0"])
def test_lockstep_refuses_buses_that_deliver_on_their_own_schedule(tmp_path, url):
    sc = _scenario(bus={"url": url})
    with pytest.raises(BusURLError, match=r"^bus\.url: .*not supported by lockstep"):
        Cosimulation(sc)
    f = tmp_path / "s.toml"
    f.write_text(f'[run]\nname = "x"\nduration = 0.01\n[bus]\nurl = "{url}"\n')
    rc, _, err = run_cli(["run", str(f), "--out", str(tmp_path / "out"), "--quiet"])
    _one_line_error(rc, err, "bus.url", "--realtime")
    assert not (tmp_path / "out").exists()


# -- item 13: the step cycle, checked against the bus model ------------------------------------

@settings(max_examples=examples(12), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 12), dt_us=st.sampled_from([250, 500, 1000, 2000, 5000]),
       rates=st.sampled_from([(125_000, 125_000), (500_000, 1_000_000), (500_000, 2_000_000),
                              (1_000_000, 5_000_000), (1_000_000, 8_000_000)]),
       brs=st.booleans())
@example(n=3, dt_us=2000, rates=(1_000_000, 5_000_000), brs=True)  # the paper's: fits
@example(n=12, dt_us=1000, rates=(500_000, 2_000_000), brs=True)  # cannot fit even at best
@example(n=6, dt_us=2000, rates=(1_000_000, 5_000_000), brs=False)  # between the bounds
def test_step_cycle_verdict_against_the_modelled_bus(n, dt_us, rates, brs):
    """A cycle that fits: every robot's command for every step reaches the plant (no miss, no
    sensor hold) in the bus model. A cycle that cannot fit even at best (SYNC, then every sensor
    and command frame back to back, nothing blocking): some controller answers late (a miss)
    or from a held measurement (its sensor frame came after the wait)."""
    sc = _scenario(n, run={"dt": dt_us * 1e-6, "duration": 25 * dt_us * 1e-6, "record_period": dt_us * 1e-6},
                   bus={"nominal_bitrate": rates[0], "data_bitrate": rates[1], "brs": brs, "allow_overload": True,
                        "heartbeat_period": 0.0})
    cyc = step_cycle(sc)
    # the frame times again, from the wire format (bus.timing), not from the cycle object
    t = {k: frame_time_ns(n_bytes, rates[0], rates[1], True, brs) for k, n_bytes in
         (("sync", 4), ("sensor", 32), ("command", 8))}
    assert (cyc.sync_ns, cyc.sensor_ns, cyc.command_ns) == (t["sync"], t["sensor"], t["command"])
    best = t["sync"] + n * (t["sensor"] + t["command"])
    with Cosimulation(sc) as sim:
        sim.run()
        misses = sim.bridge.deadline_misses
        holds = sum(nd.counts["sensor_holds"] + nd.counts["sensor_timeout_steps"] for nd in sim.nodes)
    if cyc.fits:
        assert misses == 0 and holds == 0, (cyc, misses, holds)
    if best > dt_us * 1000:
        assert not cyc.fits and misses + holds > 0, (cyc, misses, holds)


def test_run_refuses_what_bus_load_refuses(tmp_path):
    """`run` and `bus-load` judge the same resolved scenario (no [[robots]]: the paper's three)."""
    cases = {
        "defaults": ("", 0),
        "slow bus": ("[bus]\nnominal_bitrate = 500000\ndata_bitrate = 1000000\n", 1),
        "tiny dt": ("[run]\ndt = 1e-6\n", 1),
        "full float32 weights": ("[bus]\nweight_encoding = \"float32\"\n", 1),
        "decentralized sends no weights": ("[run]\nlearning = \"decentralized\"\n[bus]\nweight_encoding = \"float32\"\n", 0),
    }
    for name, (text, want) in cases.items():
        f = tmp_path / f"{name.replace(' ', '_')}.toml"
        f.write_text(text)
        rc, out, err = run_cli(["bus-load", str(f), "--json"])
        assert rc == want, (name, rc, err)
        d = json.loads(out)
        assert d["n_robots"] == 3
        sc = load_scenario(f)
        table = scenario_load_table(sc)
        assert d["total_pct"] == pytest.approx(table.total_pct)
        o = tmp_path / f"o-{f.stem}"
        rc, _, err = run_cli(["run", str(f), "--out", str(o), "--duration", "0.02", "--quiet"])
        if want:
            _one_line_error(rc, err, "allow_overload")
            assert not o.exists()
        else:
            assert rc == 0, (name, err)
            assert (o / "metrics.json").is_file()


def test_allow_overload_runs_and_reports_robots_never_commanded(tmp_path):
    """32 robots at the defaults: refused; with bus.allow_overload they run, and the robots whose
    commands never reached the plant are failures (metrics, summary, exit 1), not zeros."""
    sc = _scenario(32, run={"duration": 0.02})
    with pytest.raises(ScenarioError, match="allow_overload"):
        check_feasible(sc)
    import tomli_w

    d = {"run": {"name": "r32", "duration": 0.02, "learning": "decentralized"}, "bus": {"allow_overload": True},
         "robots": _robots(32)}
    f = tmp_path / "r32.toml"
    f.write_text(tomli_w.dumps(d))
    out = tmp_path / "o"
    rc, text, err = run_cli(["run", str(f), "--out", str(out), "--quiet"])
    m = json.loads((out / "metrics.json").read_text())
    never = [name for name, r in m["robots"].items() if r["commands_applied"] == 0]
    assert never, "the overloaded bus should starve some robots"
    assert all(m["robots"][n]["commanded"] is False for n in never)
    assert all(r["commanded"] for n, r in m["robots"].items() if n not in never)
    assert sorted(m["failures"]) == sorted(f"{n}: never received a valid command" for n in never)
    assert rc == 1, err
    assert text.count("FAILED:") == len(never) and "NEVER COMMANDED" in text
    # the plant bridge's own count agrees: a never-commanded robot missed every step
    assert m["faults"]["plant"]["deadline_misses"] >= len(never) * m["steps"]


def test_a_robot_silenced_for_the_whole_run_is_a_failure(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[run]\nname = "mute"\nduration = 0.05\n'
                 '[faults]\nsilent = [{node = "controller:2", start = 0.0, stop = 1.0}]\n')
    rc, text, err = run_cli(["run", str(f), "--out", str(tmp_path / "o"), "--quiet"])
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["failures"] == ["robot2: never received a valid command"], m["failures"]
    assert m["robots"]["robot1"]["commands_applied"] == m["steps"]
    assert rc == 1 and "FAILED: robot2" in text


# -- item 14: memory bound --------------------------------------------------------------------

def _allocated_bytes(s: Sampler) -> int:
    tr = s.trace
    n = sum(v.nbytes for v in vars(tr).values() if isinstance(v, np.ndarray) and v is not tr.l_e)
    n += s.X.nbytes + (s.fault_rec.nbytes if s.fault_rec is not None else 0)
    n += s.bus.stats.nbytes + s.bus.backlog.nbytes if s.bus is not None else 0  # the bus series
    return n


@pytest.mark.parametrize("over", [
    {},
    {"run.record_period": 0.002, "run.duration": 3.0},
    {"run.learning": "decentralized", "controller.rho": 0.0, "run.duration": 1.0},
    {"faults.loss.sensor": 0.01, "run.duration": 0.5},
    {"controller.rbf.n": [2, 2, 2, 2, 2, 2], "run.duration": 2.0},
])
def test_memory_estimate_is_what_the_sampler_allocates(over):
    sc = load_scenario(COOP).replace_run(duration=1.0).with_overrides(over)
    with Cosimulation(sc) as sim:
        got = _allocated_bytes(sim.system.sampler)
    assert Sampler.memory_bytes(sc) == got


def test_a_trace_that_cannot_fit_is_refused_with_its_size(tmp_path):
    sc = load_scenario(COOP)
    need = Sampler.memory_bytes(sc)
    with pytest.raises(ScenarioError, match=r"^run\.duration: the trace of 50001 samples needs \d+ MB"):
        check_feasible(sc, limit_bytes=need - 1)
    check_feasible(sc, limit_bytes=need)
    f = tmp_path / "long.toml"
    f.write_text('[run]\nname = "long"\nduration = 1e6\n')
    rc, _, err = run_cli(["run", str(f), "--out", str(tmp_path / "o"), "--quiet"])
    _one_line_error(rc, err, "run.duration", f"{Sampler.memory_bytes(load_scenario(f)) / 1e9:.1f} GB", "record_period")
    assert Sampler.memory_bytes(load_scenario(f)) > memory_limit()
    assert not (tmp_path / "o").exists()


# -- item 15: plant stiffness: the RK4 stability limit --------------------------------------------

@settings(max_examples=examples(30), deadline=None)
@given(m=st.floats(1e-7, 50.0), J=st.floats(1e-7, 50.0), h_exp=st.floats(-5.0, -3.0),
       L_a=st.sampled_from([0.0, 1e-4]))
def test_plant_validation_is_the_rk4_stability_limit(fmu_path, m, J, h_exp, L_a):
    """Accepted parameters run (the FMU stays finite under +-12 V steps); refused ones name m or J.
    lambda_v, lambda_w, computed here from the equations in plant_fmus/reference.py's docstring."""
    p = PlantParams(m=m, J=J, h_max=10 ** h_exp, L_a=L_a)
    emf = 2 * p.n_g ** 2 * p.k_tau * p.k_b / (p.r_a * p.r ** 2)
    lam_v, lam_w = (emf + p.b_v) / m, (p.R ** 2 * emf + p.b_w) / J
    ok = lam_v * p.h_max <= RK4_STABLE_HLAMBDA and lam_w * p.h_max <= RK4_STABLE_HLAMBDA
    if not ok:
        with pytest.raises(ValueError, match=r"plant parameter (m|J) .* too small for the solver step"):
            p.validate()
        return
    p.validate()
    from dataclasses import asdict

    plant = PlantFMU(fmu_path, params=asdict(p))
    try:
        for k in range(20):
            y = plant.step(12.0 if k % 4 < 2 else -12.0, -12.0 if k % 3 else 12.0, 0.005)
            assert np.all(np.isfinite(y))
    finally:
        plant.close()


@pytest.mark.parametrize("h_lambda", [2.0, 3.0, 4.0])
def test_beyond_the_rk4_limit_the_fmu_does_diverge(fmu_path, h_lambda):
    """The bound is not arbitrary: past h lambda = 2.785 (RK4's real-axis stability limit) the
    FMU's own integrator blows up, below it the speed settles (validation refuses the former)."""
    from dataclasses import asdict

    base = PlantParams(f_v=0.0, f_w=0.0, d_v=0.0, d_w=0.0)
    emf = 2 * base.n_g ** 2 * base.k_tau * base.k_b / (base.r_a * base.r ** 2)
    h = 1e-4
    m = (emf + base.b_v) * h / h_lambda
    J = (base.R ** 2 * emf + base.b_w) * h / 1.0  # yaw mode well inside the limit
    p = PlantParams(m=m, J=J, h_max=h, f_v=0.0, f_w=0.0, d_v=0.0, d_w=0.0)
    if h_lambda > RK4_STABLE_HLAMBDA:
        with pytest.raises(ValueError, match="plant parameter m"):
            p.validate()
    else:
        p.validate()
    plant = PlantFMU(fmu_path, params=asdict(p))
    diverged = False
    try:
        for _ in range(100):
            y = plant.step(1.0, 1.0, 0.01)
            if not np.all(np.isfinite(y)) or abs(y[3]) > 1e6:
                diverged = True
                break
    except PlantFMUError:
        diverged = True
    finally:
        plant.close()
    assert diverged == (h_lambda > 2.785)
    if not diverged:  # settled at the steady speed of 1 V on both wheels: (2 k_u1 u / r) / (emf + b_v)
        k_u1 = base.n_g * base.k_tau / base.r_a
        assert y[3] == pytest.approx(2 * k_u1 * 1.0 / base.r / (emf + base.b_v), rel=1e-6)


def test_scenario_field_errors_instead_of_tracebacks(tmp_path):
    base = COOP.read_text()
    cases = {
        "stiff plant": (base.replace('xi0 = [0.0, 0.0]\n', 'xi0 = [0.0, 0.0]\n[robots.plant]\nm = 1e-9\nJ = 1e-9\n', 1),
                        "robots[0].plant.m"),
        "tiny width": ('[controller.rbf]\nwidth = 1e-300\n', "controller.rbf.width"),
        "too many centres to exchange": ('[controller.rbf]\nn = [8, 8, 8, 8, 8, 2]\n', "controller.rbf.n"),
    }
    for name, (text, field) in cases.items():
        f = tmp_path / "s.toml"
        f.write_text(text)
        rc, _, err = run_cli(["run", str(f), "--out", str(tmp_path / "o"), "--duration", "0.01", "--quiet"])
        _one_line_error(rc, err, field)
        assert not (tmp_path / "o").exists(), name


def test_what_the_centre_limit_lets_through_runs():
    """65 536 centres cannot be exchanged, but a decentralized run does not exchange them; and a
    width just above the refusal runs (every activation underflows to 0 between centres)."""
    sc = _scenario(2, run={"duration": 0.004}, controller={"rbf": {"n": [8, 8, 8, 8, 8, 2]}})
    with Cosimulation(sc) as sim:
        sim.run()
        assert sim.nodes[0].ctrl.W.shape == (65536, 2)
    sc = _scenario(2, run={"duration": 0.004, "learning": "cooperative"}, controller={"rbf": {"width": 1e-150}},
                   graph={"adjacency": [[0.0, 1.0], [1.0, 0.0]]})
    with Cosimulation(sc) as sim:
        sim.run()
        assert np.all(np.isfinite(sim.nodes[0].ctrl.W))


# -- "what passes validation must run": in-range values of numeric fields ----------------------

_FIELDS = {  # dotted path -> strategy of in-range values (log-uniform where the range spans decades)
    "run.dt": st.sampled_from([1e-4, 5e-4, 1e-3, 0.002, 0.01, 0.05]),
    "controller.k1": st.floats(1e-3, 1e3), "controller.k3": st.floats(1e-3, 1e3),
    "controller.gamma_w": st.floats(1e-3, 1e6), "controller.k_s": st.floats(0.0, 1e3),
    "controller.Kv": st.lists(st.floats(1e-3, 1e5), min_size=2, max_size=2),
    "controller.eps_pinv": st.floats(1e-9, 1.0), "controller.varrho_tau": st.floats(0.0, 10.0),
    "controller.rbf.width": st.floats(1e-120, 1e6), "controller.rbf.n": st.lists(st.integers(1, 6), min_size=6,
                                                                                   max_size=6),
    "robots[0].plant.m": st.floats(1e-6, 1e3), "robots[1].plant.J": st.floats(1e-6, 1e3),
    "robots[0].plant.L_a": st.floats(0.0, 1.0), "robots[2].plant.u_max": st.floats(0.0, 100.0),
    "robots[1].plant.h_max": st.floats(1e-6, 1e-2), "robots[2].plant.r_a": st.floats(1e-3, 1e2),
    "robots[0].plant.k_b": st.floats(0.0, 10.0), "robots[1].plant.n_g": st.floats(1e-2, 1e3),
    "bus.weight_period": st.floats(0.01, 0.3), "bus.data_bitrate": st.sampled_from([1_000_000, 2_000_000, 8_000_000]),
}


@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(picked=st.dictionaries(st.sampled_from(sorted(_FIELDS)), st.none(), min_size=1, max_size=4), data=st.data())
def test_whatever_validates_runs(picked, data):
    over = {k: data.draw(_FIELDS[k], label=k) for k in picked}
    over["run.record_period"] = over.get("run.dt", 0.002)
    try:
        sc = load_scenario(COOP).replace_run(duration=0.02).with_overrides(over)
        check_feasible(sc)
    except ScenarioError as exc:
        assert "\n" not in str(exc) and ":" in str(exc)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with Cosimulation(sc) as sim:
            sim.run()
            assert np.all(np.isfinite(sim.y))
