"""Bus topologies (bus.topology): which frame goes on which bus, and the load of each bus.

Independent expectations: a topology only moves frames between buses, so the frames per second
of every kind summed over the buses equal the one shared bus's (conservation); each local bus's
load is the hand sum of one robot's SYNC, command and sensor frame; the step cycle of a local bus
is that of a one-robot bus; `run` and `bus-load` refuse the same scenarios, naming the bus.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from wmr_cosim.bus.topology import LOCAL_KINDS, SHARED_KINDS, segment_index, segments
from wmr_cosim.cosim.feasibility import bus_load_tables, check_feasible, scenario_load_table, step_cycles
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario

from conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
RING32 = ROOT / "scenarios" / "ring-32-local.toml"


@pytest.mark.parametrize("n", [1, 3, 32])
def test_every_frame_has_exactly_one_bus(n):
    for topology in ("shared", "local"):
        segs = segments(n, topology)
        for kind in LOCAL_KINDS + SHARED_KINDS:
            for r in range(n):
                owners = [i for i, s in enumerate(segs) if kind in s.kinds and r in s.robots]
                assert owners == [segment_index(segs, kind, r)]
    local = segments(n, "local")
    assert len(local) == n + 1 and [s.name for s in local[1:]] == [f"local-{k}" for k in range(1, n + 1)]
    assert sum(s.carries_steps for s in local) == n  # SYNC on every robot's bus, not on the weight bus


def test_local_buses_carry_the_shared_buses_frames_split_not_changed():
    sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml")
    local = replace(sc, bus=replace(sc.bus, topology="local"))
    (one,) = bus_load_tables(sc)
    tables = bus_load_tables(local)
    assert [t.bus for t in tables] == ["shared", "local-1", "local-2", "local-3"]
    fps = {}
    for t in tables:
        for r in t.rows:
            fps[r.kind] = fps.get(r.kind, 0.0) + r.frames_per_s
    # SYNC goes out once per bus that carries steps: R times the shared bus's; every other kind is conserved
    expect = {r.kind: r.frames_per_s * (3 if r.kind == "sync" else 1) for r in one.rows}
    assert fps == pytest.approx(expect)
    # one robot's SYNC 48.6 us + command 56.6 us + sensor 105.6 us, 500 /s each (the frame-time formulas)
    for t in tables[1:]:
        assert t.total_pct == pytest.approx(100 * 500 * (48.6 + 56.6 + 105.6) * 1e-6)
    assert tables[0].total_pct == pytest.approx(sum(r.load_pct for r in one.rows if r.kind in SHARED_KINDS))
    assert scenario_load_table(local) is not None and scenario_load_table(local).bus == "shared"
    # the local step cycle is a one-robot bus's: SYNC, one sensor frame, one command behind one sensor frame
    (c1,) = [c for c in step_cycles(local) if c.bus == "local-1"]
    assert (c1.n_robots, c1.blocking_ns) == (1, c1.sensor_ns)
    assert c1.commands_done_ns == c1.sensor_ns + c1.sync_ns + c1.sensor_ns + c1.command_ns
    assert len(step_cycles(local)) == 3 and len(step_cycles(sc)) == 1 and step_cycles(sc)[0].bus == ""


def test_32_robots_fit_on_local_buses_and_not_on_one():
    sc = load_scenario(RING32)
    assert sc.n_robots == 32 and sc.bus.topology == "local"
    check_feasible(sc)  # every bus under the limit, every step cycle in time
    assert all(t.fits for t in bus_load_tables(sc)) and len(bus_load_tables(sc)) == 33
    one = replace(sc, bus=replace(sc.bus, topology="shared"))
    with pytest.raises(ScenarioError, match="run.dt"):  # 32 robots' frames do not fit in a 2 ms step
        check_feasible(one)
    slow = replace(one, run=replace(one.run, dt=0.02))  # the step fits; the load (about 59 %) does not
    with pytest.raises(ScenarioError, match=r"^bus: worst-case load"):  # the one bus has no name to give
        check_feasible(slow)


def test_an_overloaded_bus_of_several_is_named_by_run_and_bus_load(tmp_path):
    text = RING32.read_text().replace("weight_period = 0.5", "weight_period = 0.25")
    f = tmp_path / "busy.toml"
    f.write_text(text)
    sc = load_scenario(f)
    (shared,) = [t for t in bus_load_tables(sc) if t.bus == "shared"]
    assert not shared.fits and all(t.fits for t in bus_load_tables(sc) if t.bus != "shared")
    rc, out, err = run_cli(["run", str(f), "--out", str(tmp_path / "out"), "--duration", "0.01"])
    assert rc == 2 and err.strip().count("\n") == 0
    assert f"bus shared: worst-case load {shared.total_pct:.1f} %" in err
    assert not (tmp_path / "out").exists()
    rc, out, err = run_cli(["bus-load", str(f)])
    assert rc == 1 and "bus shared: worst-case bus load" in out and "NOT every bus fits" in out


def test_bus_load_json_lists_every_bus(tmp_path):
    rc, out, err = run_cli(["bus-load", str(RING32), "--json"])
    assert rc == 0, err
    d = json.loads(out)
    names = [b["name"] for b in d["buses"]]
    assert names == ["shared"] + [f"local-{k}" for k in range(1, 33)]
    assert d["fits_all"] and d["name"] == "shared"
    assert all(b["step_cycle"]["fits"] for b in d["buses"][1:]) and d["buses"][0]["step_cycle"] is None
    rc, out, err = run_cli(["bus-load", str(ROOT / "scenarios" / "paper-cooperative.toml"), "--json"])
    assert rc == 0 and [b["name"] for b in json.loads(out)["buses"]] == ["bus"]


def test_unknown_topology_is_one_line_naming_the_field(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('[bus]\ntopology = "star"\n')
    rc, out, err = run_cli(["bus-load", str(f)])
    assert rc == 2 and "bus.topology" in err and "star" in err and err.strip().count("\n") == 0


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """A 0.3 s lockstep run of the paper's robots on local buses (3 exchanges of weights)."""
    d = tmp_path_factory.mktemp("local")
    f = d / "local.toml"
    f.write_text('[run]\nduration = 0.3\n[bus]\ntopology = "local"\n')
    rc, out, err = run_cli(["run", str(f), "--out", str(d / "run"), "--quiet"])
    assert rc == 0, err
    return load_scenario(f), d / "run"


def _decoded(path: Path) -> list[tuple[int, float]]:
    import can

    with can.LogReader(str(path)) as r:
        return [(m.arbitration_id, m.timestamp) for m in r]


def test_frames_stay_on_their_bus_and_every_log_decodes_with_cantools(local_run):
    import cantools

    sc, run = local_run
    db = cantools.database.load_file(str(ROOT / "bus" / "wmr.dbc"))
    names = {m.frame_id: m.name for m in db.messages}
    logs = {p.name.removesuffix(".gz"): _decoded(p) for p in sorted(run.glob("bus-*.log.gz"))}  # the default .log.gz
    assert sorted(logs) == ["bus-local-1.log", "bus-local-2.log", "bus-local-3.log", "bus-shared.log"]
    steps = sc.run.n_steps
    for k in (1, 2, 3):
        ids = [fid for fid, _ in logs[f"bus-local-{k}.log"]]
        kinds = {names[fid] for fid in ids}
        assert kinds == {"SYNC", f"CMD_{k - 1:02d}", f"SENS_{k - 1:02d}"}  # DBC names count from 0
        assert len(ids) == 3 * steps  # one SYNC, one sensor frame, one command per step: nothing else
        for fid, _ in logs[f"bus-local-{k}.log"]:
            db.decode_message(fid, _payload(run / f"bus-local-{k}.log.gz", fid))
    shared = {names[fid].rstrip("0123456789").rstrip("_") for fid, _ in logs["bus-shared.log"]}
    assert shared <= {"WSEG", "HB"} and "WSEG" in shared
    m = json.loads((run / "metrics.json").read_text())
    buses = m["bus"]["buses"]
    assert {n: b["frames"]["total"] for n, b in buses.items()} == {
        n.removeprefix("bus-").removesuffix(".log"): len(v) for n, v in logs.items()}
    for name, lines in logs.items():
        assert [t for _, t in lines] == sorted(t for _, t in lines)  # each bus's frames in bus-time order


def _payload(path: Path, fid: int) -> bytes:
    import can

    with can.LogReader(str(path)) as r:
        return next(bytes(m.data) for m in r if m.arbitration_id == fid)


def test_measured_load_of_each_bus_matches_its_table(local_run):
    sc, run = local_run
    m = json.loads((run / "metrics.json").read_text())
    tables = {t.bus: t for t in bus_load_tables(sc)}
    for k in (1, 2, 3):  # periodic frames only: the worst case is what the bus carries
        assert m["bus"]["buses"][f"local-{k}"]["load_pct"] == pytest.approx(tables[f"local-{k}"].total_pct, rel=1e-9)
    # the shared bus: key-frames of every robot at the first exchange, deltas after, never above the
    # key-frame burst; its latencies are its own (commands on the local buses never wait for weights)
    assert 0 < m["bus"]["buses"]["shared"]["load_pct"]
    assert max(m["bus"]["buses"][f"local-{k}"]["worst_latency_us"]["command"] for k in (1, 2, 3)) < 200
    assert m["bus"]["load_pct"] == max(b["load_pct"] for b in m["bus"]["buses"].values())
    assert all(r["commanded"] and r["constraint_violations"] == 0 for r in m["robots"].values())


def test_what_several_buses_cannot_do_yet_is_one_line(tmp_path):
    f = tmp_path / "l.toml"
    f.write_text('[run]\nduration = 0.1\n[bus]\ntopology = "local"\n')
    rc, out, err = run_cli(["run", str(f), "--out", str(tmp_path / "a"), "--checkpoint-every", "0.05"])
    assert rc == 2 and "bus.topology" in err and err.strip().count("\n") == 0
    assert not (tmp_path / "a").exists()
    rc, out, err = run_cli(["run", str(f), "--out", str(tmp_path / "b"), "--realtime"])
    assert rc == 2 and "bus.topology" in err and "lockstep only" in err and err.strip().count("\n") == 0
    rc, out, err = run_cli(["controller", "--scenario", str(f), "--robot", "1", "--bus", "virtual://x"])
    assert rc == 2 and "bus.topology" in err
