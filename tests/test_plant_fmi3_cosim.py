"""The co-simulation on the FMI 3.0 plant FMU: ``[plant] fmi = 3`` (issue 24 item 3).

Expectations: the same runs on the FMI 2.0 FMU (`WMRPlant.fmu`; both FMUs run the same model.c,
so the FMI 3.0 one is documented as giving the same doubles): a lockstep run, a checkpointed and
resumed run, and the real-time plant loop answered by a scripted bus give, bit for bit, what
``fmi = 2`` gives; the uninterrupted run (for the resume); the digest recipe of
cosim/hil/handshake.py recomputed here from the resolved TOML file (tomllib); direct
``PlantFMU`` stepping at 0 V (for the loop on a ``virtual://`` bus). Every comparison also
checks that the plants really are `PlantFMU3` instances stepped through the fmi3 functions.
"""
from __future__ import annotations

import gzip
import hashlib
import json
import tomllib
import uuid
from pathlib import Path

import numpy as np
import pytest
from test_checkpoint import _run_until_killed, assert_same_run
from test_realtime import _ScriptedBus

from wmr_cosim.bus.url import open_bus
from wmr_cosim.cosim.checkpoint import read_pointer
from wmr_cosim.cosim.hil.handshake import EXCLUDED, handshake_digest
from wmr_cosim.cosim.run import fit_window, resume_run, run_scenario
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario, parse_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.plant_fmus import compiled as C
from wmr_cosim.plant_fmus.compiled import F_VERSION
from wmr_cosim.plant_fmus.fmu import PlantFMU, PlantFMUError
from wmr_cosim.plant_fmus.fmu3 import PlantFMU3

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"


def _scenario(duration: float, fmi: int | None = None, realtime: bool = False):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration, realtime=realtime))
    return sc if fmi is None else sc.with_overrides({"plant.fmi": fmi})


# -- the scenario field ----------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [4, 0, "3", True, 3.5, [3]], ids=["4", "0", "str", "true", "3.5", "list"])
def test_anything_but_2_or_3_is_a_one_line_error_naming_plant_fmi(bad):
    data = tomllib.loads(COOP.read_text())
    data["plant"] = {"fmi": bad}
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(data, COOP.parent)
    msg = str(ei.value)
    assert ei.value.field == "plant.fmi" and msg.startswith("plant.fmi: ") and "\n" not in msg, msg


def test_plant_table_takes_only_fmi():
    data = tomllib.loads(COOP.read_text())
    data["plant"] = {"fmi": 3, "m": 9.0}  # a robot's parameter in the wrong table
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(data, COOP.parent)
    assert ei.value.field == "plant.m" and "robots[i].plant.m" in str(ei.value)


def test_default_is_2_and_hashes_as_before(tmp_path):
    base = tomllib.loads(COOP.read_text())
    sc0 = parse_scenario(base, COOP.parent)
    sc2 = parse_scenario({**base, "plant": {"fmi": 2}}, COOP.parent)
    sc3 = parse_scenario({**base, "plant": {"fmi": 3}}, COOP.parent)
    assert (sc0.plant.fmi, sc2.plant.fmi, sc3.plant.fmi) == (2, 2, 3)
    assert sc0.sha256() == sc2.sha256() != sc3.sha256()
    assert "plant" not in sc2.to_dict() and sc3.to_dict()["plant"] == {"fmi": 3}
    # the resolved file round-trips the field
    again = load_scenario(sc3.dump_resolved(tmp_path / "r.toml"))
    assert again.plant.fmi == 3 and again.sha256() == sc3.sha256()


def test_handshake_digest_covers_fmi(tmp_path):
    """The plant side and the controllers must run the same FMU version: the digest differs; it is
    the documented SHA-256 of the resolved file, [plant] included."""
    sc3 = _scenario(2.0, 3)
    path = sc3.dump_resolved(tmp_path / "resolved.toml")
    data = tomllib.loads(path.read_text())
    assert data["plant"] == {"fmi": 3}
    for dotted in EXCLUDED:
        section, key = dotted.split(".")
        data.get(section, {}).pop(key, None)
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    expect = int.from_bytes(hashlib.sha256(b"wmr-cosim handshake 1\n" + blob.encode()).digest()[:8], "little")
    assert handshake_digest(load_scenario(path)) == expect
    assert handshake_digest(_scenario(2.0, 2)) == handshake_digest(_scenario(2.0)) != expect


# -- lockstep ----------------------------------------------------------------------------------------
def _lockstep(sc, log: Path) -> dict:
    with Cosimulation(sc, log_path=log) as sim:
        s = sim.system
        kinds = {type(p) for p in s.plants}
        fn_version = int(s.X.fn[F_VERSION])
        sim.run()
        out = {"trace": {k: v.copy() for k, v in sim.trace.arrays().items()}, "y": sim.y.copy(),
               "W": np.stack([n.ctrl.W.copy() for n in sim.nodes]), "counts": [n.counts for n in sim.nodes],
               "bridge": sim.bridge.report(), "events": sim.all_events(), "kinds": kinds, "fn": fn_version}
    out["log_gz"] = log.read_bytes()
    return out


def test_lockstep_run_on_fmi3_is_bit_identical_to_fmi2(tmp_path):
    a = _lockstep(_scenario(0.3, 2), tmp_path / "a.log.gz")
    b = _lockstep(_scenario(0.3, 3), tmp_path / "b.log.gz")
    assert (a["kinds"], a["fn"]) == ({PlantFMU}, 2)
    assert (b["kinds"], b["fn"]) == ({PlantFMU3}, 3)
    assert a["trace"].keys() == b["trace"].keys()
    for k in a["trace"]:
        x, y = a["trace"][k], b["trace"][k]
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True), k
    for k in ("y", "W"):
        assert np.array_equal(a[k], b[k]), k
    for k in ("counts", "bridge", "events"):
        assert a[k] == b[k], k
    assert gzip.decompress(a["log_gz"]) == gzip.decompress(b["log_gz"]) and a["log_gz"] == b["log_gz"]
    # not trivially equal: the robots moved, weights were learned, frames were logged
    tr = b["trace"]
    assert np.ptp(tr["x"], axis=1).min() > 1e-3 and np.abs(b["W"]).max() > 0
    assert gzip.decompress(b["log_gz"]).count(b"\n") > 1000


def test_checkpoint_and_resume_on_fmi3_is_bit_identical(tmp_path, monkeypatch):
    sc = _scenario(0.5, 3)
    run_scenario(sc, tmp_path / "a", checkpoint_every=0.1)  # uninterrupted, checkpointed at the same steps
    _run_until_killed(monkeypatch, sc, tmp_path / "b", stop_step=230, every=0.1)
    ckdir, ptr = read_pointer(tmp_path / "b")
    assert ptr["step"] == 200  # checkpoints every 50 steps of 2 ms; the last before 230
    sc2, _ = resume_run(tmp_path / "b")
    assert sc2 == sc and sc2.plant.fmi == 3
    assert_same_run(tmp_path / "a", tmp_path / "b", log_bytes=True)
    # the saved FMU states are FMI 3.0 ones: a PlantFMU3 takes them, at the run's end time
    with np.load(tmp_path / "b" / "final_state.npz", allow_pickle=False) as z:
        st, y = z["fmu_state_0"].tobytes(), z["y"][0]
    with PlantFMU3(name="check") as p:
        p.set_state_bytes(st)
        assert p.time == pytest.approx(0.5, abs=1e-9)
        assert np.array_equal(p.outputs(), y)


# -- real time ---------------------------------------------------------------------------------------
def _scripted_loop(fmi: int) -> dict:
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _scenario(0.2, fmi, realtime=True)
    bus = _ScriptedBus()
    loop = PlantLoop(sc, bus)
    try:
        kinds = {type(p) for p in loop.system.plants}
        loop.run()
        m = loop.metrics()
        tr = loop.trace.truncated().arrays()
        y = loop.system.y.copy()
    finally:
        loop.close()
    return {"kinds": kinds, "trace": tr, "y": y, "steps": m["realtime"]["steps"], "sent": bus.sent}


def test_real_time_plant_loop_on_fmi3_is_bit_identical_to_fmi2():
    """The plant loop (compiled bridge, wall-clock steps) with robot1's commands answered at once by a
    scripted bus: the same plant trace on either FMU."""
    a, b = _scripted_loop(2), _scripted_loop(3)
    assert a["kinds"] == {PlantFMU} and b["kinds"] == {PlantFMU3}
    assert a["steps"] == b["steps"] == 100 and a["sent"] == b["sent"]
    for k in ("t", "x", "y", "theta", "u", "i"):
        assert np.array_equal(a["trace"][k], b["trace"][k]), k
    assert np.array_equal(a["y"], b["y"])
    assert np.abs(b["trace"]["u"][0]).max() > 1.0 and np.ptp(b["trace"]["theta"][0]) > 0  # robot1 was driven


def test_real_time_plant_loop_on_a_virtual_bus_steps_the_fmi3_plants():
    """Nobody answers on the virtual bus: every robot holds 0 V; the loop's FMU outputs are those of
    the FMI 2.0 FMU stepped the same number of times at 0 V."""
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _scenario(0.1, 3, realtime=True)
    url = f"virtual://fmi3-{uuid.uuid4().hex[:8]}"
    bus = open_bus(url)
    try:
        loop = PlantLoop(sc, bus, bus_url=url)
        try:
            assert {type(p) for p in loop.system.plants} == {PlantFMU3}
            loop.run()
            steps = loop.metrics()["realtime"]["steps"]
            y = loop.system.y.copy()
        finally:
            loop.close()
    finally:
        bus.shutdown()
    assert steps == sc.run.n_steps == 50
    from dataclasses import asdict

    for r, rb in enumerate(sc.robots):
        x0, y0, th, v, w = rb.initial_pose()
        with PlantFMU(params=asdict(rb.plant), x0=x0, y0=y0, theta0=th, v0=v, omega0=w) as p:
            for _ in range(steps):
                ref = p.step(0.0, 0.0, sc.run.dt)
        assert np.array_equal(y[r], ref), rb.name


# -- the compiled calls: fmi3SetFloat64 / fmi3DoStep / fmi3GetFloat64 by address ----------------------
DT = 2e-3
INIT = [dict(x0=0.0, y0=0.0, theta0=0.0), dict(x0=1.0, y0=-0.5, theta0=0.3, v0=0.2),
        dict(x0=-2.0, y0=1.5, theta0=-1.0, omega0=0.1)]
PARAMS = [None, {"m": 11.0}, {"h_max": 2.5e-4}]


def _plants(cls, compiled_log: bool, prefix: str) -> list:
    return [cls(None, PARAMS[i], name=f"{prefix}{i}", compiled_log=compiled_log, **INIT[i]) for i in range(3)]


def _arrays(plants):
    vr_in, vr_out = C.value_references(plants)
    return C.function_addresses(plants), C.comp_addresses(plants), vr_in, vr_out, C.plant_times(plants)


def _close(*groups):
    for g in groups:
        for p in g:
            p.close()


def test_step_plants_on_fmi3_is_bit_identical_to_plantfmu3_and_plantfmu():
    n = 300
    rng = np.random.default_rng(20261223)
    U = rng.uniform(-12.0, 12.0, size=(n, 3, 2))
    comp = _plants(PlantFMU3, True, "c")
    plain3 = _plants(PlantFMU3, False, "p")  # Python logger, stepped by PlantFMU3.step
    plain2 = _plants(PlantFMU, False, "q")  # the FMI 2.0 FMU, stepped by PlantFMU.step
    try:
        fn, comps, vr_in, vr_out, t = _arrays(comp)
        assert fn.tolist()[:3] == list(comp[0].c_api()[1:4]) and fn[C.F_VERSION] == 3
        y = np.zeros((3, 9))
        status = np.zeros(3, np.int32)
        Yc = np.empty((n, 3, 9))
        for k in range(n):
            assert C.step_plants(fn, comps, np.ascontiguousarray(U[k]), y, t, DT, vr_in, vr_out, status) == -1
            assert status.tolist() == [0, 0, 0]
            Yc[k] = y
        C.store_times(comp, t)
        for p in comp:  # the FMU's own clock agrees with the times handed back
            assert p.time == p.get("time")
        Y3 = np.array([[plain3[r].step(U[k, r, 0], U[k, r, 1], DT) for r in range(3)] for k in range(n)])
        Y2 = np.array([[plain2[r].step(U[k, r, 0], U[k, r, 1], DT) for r in range(3)] for k in range(n)])
        assert np.array_equal(Yc.view(np.int64), Y3.view(np.int64))
        assert np.array_equal(Yc.view(np.int64), Y2.view(np.int64))
        assert np.all(np.abs(Yc[-1] - Yc[0]).max(axis=1) > 1e-2)  # not trivially equal: they moved
    finally:
        _close(comp, plain3, plain2)


def test_fmi3_errors_return_the_robot_and_status_and_log_the_fmus_message():
    comp = _plants(PlantFMU3, True, "r")
    ref = _plants(PlantFMU3, False, "r")  # same names: the same texts from the Python logger
    try:
        fn, comps, vr_in, vr_out, t = _arrays(comp)
        y = np.zeros((3, 9))
        status = np.zeros(3, np.int32)
        u = np.full((3, 2), 1.5)
        assert C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status) == -1
        for p in ref:
            p.step(1.5, 1.5, DT)
        # NaN voltage of robot 1: fmi3SetFloat64 rejects it; robot 0 has stepped, robot 2 is not reached
        u[1, 0] = np.nan
        t_before = t.copy()
        code = C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status)
        assert code == 4 * 1 + C.CALL_SET_REAL and C.failure(code, 3) == (1, "fmi3SetFloat64")
        assert status.tolist() == [0, 3, -1]
        assert t[0] == t_before[0] + DT and t[1] == t_before[1] and t[2] == t_before[2]
        got = comp[1].drain_log()
        with pytest.raises(PlantFMUError) as exc:
            ref[1].step(np.nan, 1.5, DT)
        assert got == [ref[1].log[-1]] and got[0][0] == 3 and "must be finite" in got[0][2]
        assert exc.value.messages == [got[0][2]]
        # wrong communication point of robot 2 (robots 0, 1 step on): fmi3DoStep refuses it
        ref[0].step(1.5, 1.5, DT)
        u[1, 0] = 1.5
        t[2] += 0.25
        code = C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status)
        assert C.failure(code, 3) == (2, "fmi3DoStep") and status.tolist() == [0, 0, 3]
        got = comp[2].drain_log()
        ref[2]._t += 0.25
        with pytest.raises(PlantFMUError):
            ref[2].step(1.5, 1.5, DT)
        assert got == [ref[2].log[-1]] and got[0][0] == 3
        # nothing was changed by the rejected calls: fix the time, and every robot steps on as before
        t[2] -= 0.25
        ref[2]._t -= 0.25
        ref[0].step(1.5, 1.5, DT)
        ref[1].step(1.5, 1.5, DT)
        for _ in range(3):
            assert C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status) == -1
            yr = np.array([p.step(1.5, 1.5, DT) for p in ref])
            assert np.array_equal(y.view(np.int64), yr.view(np.int64))
    finally:
        _close(comp, ref)


@pytest.mark.parametrize("fmi", [2, 3])
def test_an_fmu_error_ends_the_lockstep_chunk_and_names_the_function(tmp_path, fmi):
    """Robot 2's FMU refuses a step at the wrong communication point: the run stops with
    PlantFMUError naming robot2, the function of its FMI version and the FMU's message."""
    with Cosimulation(_scenario(0.2, fmi), log_path=tmp_path / "bus.log.gz") as sim:
        sim.run(until_step=10)
        sim.system.X.ft[1] += 0.25
        with pytest.raises(PlantFMUError) as ei:
            sim.run()
        assert sim.k == 11  # stopped in the step after the change
    e = ei.value
    assert str(e).startswith("robot2: ") and e.function == f"fmi{fmi}DoStep" and e.status == 3
    assert e.messages and all("\n" not in m for m in e.messages)
