"""Real-time (HIL) mode: wall-clock pacing, the command bridge, controllers in other processes.

Expectations come from outside the code under test: the wall clock (time.perf_counter
around the loop), the scenario (steps, robots, weight period), the frames a scripted
responder sends, and a lockstep run of the same scenario. Every test stops what it
started (threads, servers, child processes); `_no_leftovers` checks /proc.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_hostile import _frames as _hostile_frames
from test_hostile import _valid as _hostile_valid
from test_hostile import _weights as _hostile_weights

from conftest import examples, rrd_scalars
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.url import open_bus, start_remote_server

pytestmark = pytest.mark.realtime  # (collected last: tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]
RT_DURATION = 3.0


def _load(duration: float, realtime: bool = True):
    from wmr_cosim.cosim.commands import _load as cli_load

    return cli_load(str(SCENARIO), duration, realtime)


def _processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes that contain `text` (zombies have none)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            out.append(f"{d.name}: {cmd}")
    return out


def _no_leftovers(text: str, wait: float = 3.0) -> None:
    deadline = time.monotonic() + wait
    while _processes_mentioning(text) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _processes_mentioning(text) == []


def _last_second_rms(trace_t, x, y, xd, yd, t_end: float) -> np.ndarray:
    sel = trace_t >= t_end - 1.0 - 1e-9
    e2 = (x[:, sel] - xd[:, sel]) ** 2 + (y[:, sel] - yd[:, sel]) ** 2
    return np.sqrt(e2.mean(axis=1))


# ------------------------------------------------------------------------------------------
# the all-in-one run: controllers in separate OS processes over python-can-remote


# The paper scenario at 5 ms steps (docs/errata.md K3: 1 ms and 2 ms behave the same; lockstep at 5 ms tracks
# within 1.3 mm of 2 ms here). At 2 ms the relay's round trip (python-can-remote, ~0.9-1.2 ms median
# on these 2-core VMs) leaves 3-14 % of the steps on a held command when the machine is quiet and
# 13-30 % when other jobs run, and a 20-90 ms freeze of a controller process in the first second's
# transient (z31 reaches 0.8 l_e even in lockstep) can push a robot into its barrier: measured and
# reported, too load-dependent to assert in CI. At 5 ms: 0.3-2.3 % misses, no barrier, no safe stop,
# within 0.65 mm of lockstep, with other jobs running (measured). The 2 ms loop itself (pacing, the
# bridge's rules) is tested below without the relay.
RT_OVERRIDES = {"run.dt": 0.005}


def _rt_scenario(duration: float, realtime: bool = True):
    return _load(duration, realtime).with_overrides(RT_OVERRIDES)


@pytest.fixture(scope="module")
def rt_run(tmp_path_factory):
    """`wmr-cosim run --realtime` (3 s) as a subprocess, plus a lockstep run of the same scenario."""
    base = tmp_path_factory.mktemp("rt")
    out = base / "run"
    scenario = _rt_scenario(RT_DURATION, realtime=False).dump_resolved(base / "scenario.toml")
    t = time.perf_counter()
    proc = subprocess.run(CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=base)
    wall = time.perf_counter() - t
    from wmr_cosim.cosim.step.lockstep import Cosimulation
    from wmr_cosim.cosim.run import knowledge_of, lockstep_metrics

    with Cosimulation(_rt_scenario(RT_DURATION, realtime=False)) as sim:
        sim.run()
        lock = sim.trace.truncated()
        lock_metrics = lockstep_metrics(sim)
        lock_knowledge = knowledge_of(sim)
    return {"proc": proc, "out": out, "base": base, "wall": wall, "lockstep": lock, "lockstep_metrics": lock_metrics,
            "lockstep_knowledge": lock_knowledge}


def test_realtime_run_writes_a_run_directory(rt_run):
    proc, out = rt_run["proc"], rt_run["out"]
    assert proc.returncode == 0, proc.stderr
    for name in ("metrics.json", "bus.log.gz", "trace.rrd", "trace.npz", "scenario.resolved.toml"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not list(rt_run["base"].glob(".run.partial-*"))  # staging directory moved in, none left behind
    m = json.loads((out / "metrics.json").read_text())
    rt = m["realtime"]
    sc = _rt_scenario(RT_DURATION)
    assert m["mode"] == "realtime" and m["steps"] == rt["steps"] == sc.run.n_steps == 600
    # the default transport: shared-memory rings hosted by the plant process (bus/shm.py)
    assert rt["bus_url"].startswith("shm://") and "shared memory" in rt["relay"]
    assert rt["transport"] == {"frames_lost": 0, "refused": 0, "peers_lost": 0}
    j = rt["jitter_us"]
    assert 0 <= j["p50"] <= j["p90"] <= j["p99"] <= j["max"]
    # the jitter histogram counts every step once, in the bin of its jitter
    h = rt["jitter_histogram"]
    assert sum(h["counts"]) == rt["steps"] and len(h["counts"]) == len(h["edges_us"])
    assert h["counts"][0] >= 0.5 * rt["steps"] or j["p50"] >= h["edges_us"][1]
    for name, n in rt["deadline_misses_by_robot"].items():
        assert rt["deadline_miss_fraction_by_robot"][name] == pytest.approx(n / rt["steps"])
    # every process got the levers this machine permits (as root: SCHED_FIFO and mlockall)
    ps = rt["process_setup"]
    assert set(ps) == {"plant", *sc.names}
    assert rt["options"]["transport"] == "shm" and rt["options"]["sched"] == "auto"  # auto: fifo on shm
    if os.geteuid() == 0:
        assert ps["plant"]["sched"] == "fifo:11" and all(ps[n]["sched"] == "fifo:10" for n in sc.names)
    # the loop keeps the wall clock except for the time it slipped with host stalls (the slip itself,
    # 0.07-0.76 s measured, depends on the load: benchmarks/bench_realtime.py prints it)
    assert rt["loop_wall_s"] == pytest.approx(RT_DURATION + rt["slipped_s"], abs=0.1)
    assert 0 <= rt["slipped_s"] <= rt["loop_wall_s"]
    assert rt["rtf"] == pytest.approx(RT_DURATION / rt["loop_wall_s"])
    from wmr_cosim.cosim.records.trace import Trace

    tr = Trace.load_npz(out / "trace.npz")
    for r, name in enumerate(sc.names):
        r_m = m["robots"][name]
        # pos_rms_m: RMS distance to the reference over the last 10 % of the run, recomputed from the trace
        sel = tr.t >= tr.t[-1] - 0.1 * RT_DURATION
        pos = np.sqrt(np.mean((tr.x[r, sel] - tr.xd[r, sel]) ** 2 + (tr.y[r, sel] - tr.yd[r, sel]) ** 2))
        assert r_m["pos_rms_m"] == pytest.approx(pos, rel=1e-9)
        # peaks over every step; the trace holds every record_every-th step
        assert r_m["u_cmd_peak_V"] >= np.abs(tr.u[r]).max() > 0 and r_m["i_peak_A"] > 0
        assert len(r_m["z_max_ratio"]) == 4  # from the controller process
        assert r_m["constraint_violations"] == 0  # lockstep reaches 0.83 of a barrier here
    # the candump log holds the frames the plant side saw: one SYNC per step, a sensor frame per robot and step
    from wmr_cosim.bus.log import open_reader

    cat = Catalog()
    end_id = cat.db.get_message_by_name("END").frame_id  # the run's end (real time only, no catalog kind)
    kinds: dict[str, int] = {}
    for msg in open_reader(out / "bus.log.gz"):
        fr = cat.decode(msg) if msg.arbitration_id != end_id else None
        assert fr is not None or msg.arbitration_id == end_id
        kind = "end" if fr is None else fr.kind
        kinds[kind] = kinds.get(kind, 0) + 1
    assert kinds["end"] == 1  # the plant side's END, once, after the last step
    assert kinds["sync"] == 600 and kinds["sensor"] == 3 * 600
    assert kinds["command"] >= 0.95 * 3 * 600
    assert rt["deadline_misses"] == sum(rt["deadline_misses_by_robot"].values())
    # the recording: jitter per step and each robot's misses so far, ending at metrics.json's counts
    from rerun.chunk import RrdReader

    rows = []
    store = RrdReader(str(out / "trace.rrd")).stream().filter(content="/extra/realtime_deadline_misses",
                                                               components="Scalars:scalars").collect()
    for ch in store.stream().to_chunks():
        rb = ch.to_record_batch()
        col = next(rb.column(i) for i, n in enumerate(rb.schema.names) if n.endswith("scalars") or "Scalars" in n)
        rows.extend(col.to_pylist())
    assert len(rows) == rt["steps"]
    assert np.max(np.array(rows, dtype=float), axis=0).tolist() == [rt["deadline_misses_by_robot"][n] for n in sc.names]
    paths = {ch.entity_path for ch in RrdReader(str(out / "trace.rrd")).stream().collect().stream().to_chunks()}
    assert "/extra/realtime_jitter_us" in paths
    _no_leftovers(str(rt_run["base"]))


def test_every_robot_gets_its_commands_in_time(rt_run):
    m = json.loads((rt_run["out"] / "metrics.json").read_text())
    rt = m["realtime"]
    steps = rt["steps"]
    assert rt["duplicate_commands"] == 0  # nothing duplicates a frame without an injected fault
    assert m["faults"]["injected"] == {} and m["faults"]["plant"]["deadline_misses"] == rt["deadline_misses"]
    for name, ctl in rt["controllers"].items():
        # ended by the plant side's END frame (cosim/hil/endframe.py), before the parent's SIGTERM
        assert ctl["outcome"] == "end of run" and ctl["end"] == {"steps": steps, "reason": "complete"}, ctl
        assert ctl["commands_sent"] >= steps - 1  # the controller answered (about) every SYNC
        # measured 0.3-3.3 % per robot at 5 ms with other jobs running, 6.3 % once (see RT_OVERRIDES;
        # benchmarks/bench_realtime.py prints them): the test only asks that most commands are in time,
        # which a bridge that drops or mis-times commands fails (a loaded machine does not)
        assert rt["deadline_misses_by_robot"][name] < 0.5 * steps, rt["deadline_misses_by_robot"]
        lat = rt["command_latency_us"][name]
        # fewer than half the commands late: the median SYNC -> command latency is inside the step
        assert 0 < lat["p50"] <= lat["p99"] and lat["p50"] < 1e6 * m["dt_s"]


def test_weights_travel_between_controller_processes(rt_run):
    m = json.loads((rt_run["out"] / "metrics.json").read_text())
    rt = m["realtime"]
    ctl = rt["controllers"]
    sc = _rt_scenario(RT_DURATION)
    expected = round(RT_DURATION / sc.bus.weight_period)  # exchanges per robot over the run
    names = sc.names
    for r, name in enumerate(names):
        assert abs(ctl[name]["weight_exchanges"] - expected) <= 1
        # every weight frame a controller sent was seen on the bus by the plant process
        assert ctl[name]["weight_queue_max"] <= 147 + 16  # paced: each exchange out before the next
        assert rt["weight_frames_seen_by_robot"][name] == ctl[name]["weight_frames_sent"] - ctl[name]["weight_frames_unsent"]
        assert rt["weight_exchanges_seen_by_robot"][name] >= ctl[name]["weight_exchanges"] - 1
        # arrays accepted = the exchanges of its graph neighbours (path graph 1 - 2 - 3), none lost
        nbrs = [j for j in range(len(names)) if sc.graph[r, j] != 0]
        sent = sum(ctl[names[j]]["weight_exchanges"] for j in nbrs)
        assert sent - len(nbrs) <= ctl[name]["weight_arrays_accepted"] <= sent
        assert ctl[name]["rejected_frames"] == 0
    assert ctl[names[1]]["weight_arrays_accepted"] > ctl[names[0]]["weight_arrays_accepted"]  # two neighbours


def test_realtime_tracks_like_lockstep(rt_run):
    from wmr_cosim.cosim.records.trace import Trace

    tr = Trace.load_npz(rt_run["out"] / "trace.npz")
    lock = rt_run["lockstep"]
    assert tr.n == lock.n
    np.testing.assert_allclose(tr.t, lock.t)
    np.testing.assert_allclose(tr.xd, lock.xd)  # the plant side knows the references from the scenario
    rt_err = _last_second_rms(tr.t, tr.x, tr.y, tr.xd, tr.yd, RT_DURATION)
    ls_err = _last_second_rms(lock.t, lock.x, lock.y, lock.xd, lock.yd, RT_DURATION)
    # robots left at their initial positions would be 1.7-2.4 m off the moving references over the last
    # second (computed from the trace: initial pose vs reference); tracking keeps them at 7-9 % of that
    # in lockstep and in real time (measured: 120, 187, 195 mm; lockstep is deterministic)
    rest = np.sqrt(((tr.x[:, :1] - tr.xd[:, tr.t >= RT_DURATION - 1.0 - 1e-9]) ** 2
                    + (tr.y[:, :1] - tr.yd[:, tr.t >= RT_DURATION - 1.0 - 1e-9]) ** 2).mean(axis=1))
    assert np.all(rest > 1.0), rest
    assert np.all(rt_err < 0.15 * rest) and np.all(ls_err < 0.15 * rest), (rt_err, ls_err, rest)
    # a few held commands and weights paced to the bus's capacity cost little: within 6 mm of
    # lockstep (measured 0.2-0.65 mm at 5 ms, 3.1 mm in the run with 6.3 % misses; 0.1-4.1 mm at 2 ms).
    # Many held commands cost more (a CI run on a loaded machine: 75 mm): the closeness to lockstep is
    # asserted for the runs that held their deadlines as those measured, the tracking above for all
    m = json.loads((rt_run["out"] / "metrics.json").read_text())
    held = m["realtime"]["deadline_miss_fraction"]
    print(f"real time against lockstep: {1e3 * np.abs(rt_err - ls_err)} mm with {100 * held:.1f} % of robot-steps "
          "on a held command", file=sys.stderr)
    if held <= 0.065:
        assert np.all(np.abs(rt_err - ls_err) < 6e-3), (rt_err, ls_err, held)


def test_controller_records_are_merged_into_the_trace(rt_run):
    """Each controller process records its own telemetry; the plant side merges it into the run's
    trace at the same samples as lockstep's sampler (step k is sample k // record_every)."""
    from wmr_cosim.cosim.records.trace import Trace

    tr = Trace.load_npz(rt_run["out"] / "trace.npz")
    lock = rt_run["lockstep"]
    m = json.loads((rt_run["out"] / "metrics.json").read_text())
    assert m["records"] == {"controllers": ["robot1", "robot2", "robot3"], "missing": {}}
    at_start = 0
    for r, name in enumerate(tr.names):
        have = np.isfinite(tr.z[r, :, 0])
        # a sample is missing only where the controller did not compute that step (0 V for want of a
        # measurement: under load the first sensor frame can come after the node's sensor deadline); a late
        # command still has its step recorded
        assert have.mean() > 0.9, have.mean()
        if have[0]:  # t = 0: the initial state, lockstep's (z1 = -0.2: docs/errata.md T3), and so are z and f
            at_start += 1
            assert tr.z[r, 0] == pytest.approx(lock.z[r, 0], abs=1e-6)
            assert tr.f[r, 0] == pytest.approx(lock.f[r, 0], rel=1e-9)
        # the ratio is |z| / l_e with the scenario's bounds, and z_max_ratio (every step) bounds the samples
        np.testing.assert_allclose(tr.z_ratio[r, have], np.abs(tr.z[r, have]) / tr.l_e, rtol=1e-9)
        zmax = np.asarray(m["robots"][name]["z_max_ratio"])
        assert np.all(np.nanmax(tr.z_ratio[r], axis=0) <= zmax + 1e-12)
        assert np.all(np.nanmax(tr.z_ratio[r], axis=0) >= 0.9 * zmax)  # samples every 2nd step: near the peak
        # the true f (the evaluation oracle, from the telemetry and the measured velocities) wherever the
        # controller recorded; f_err_rms (metrics) is the RMS of f - f^ over the last 10 % of the trace
        assert np.isfinite(tr.f[r, have]).all()
        sel = (tr.t >= tr.t[-1] - 0.1 * RT_DURATION) & have
        f_err = np.sqrt(np.mean((tr.f[r, sel] - tr.fhat[r, sel]) ** 2, axis=0))
        assert m["robots"][name]["f_err_rms"] == pytest.approx(f_err, rel=1e-9)
        # the last weight norms recorded are the controller's final ones (metrics, from its last W^) within
        # the learning of the last sample interval
        w_last = tr.w_norm[r, np.flatnonzero(np.isfinite(tr.w_norm[r, :, 0]))[-1]]
        assert w_last == pytest.approx(m["robots"][name]["w_norm"], rel=0.02)
    assert at_start >= 1
    assert tr.n_snap == rt_run["lockstep"].n_snap and tr.n_weights == rt_run["lockstep"].n_weights
    # orbits.npz, as lockstep writes it: the NN inputs and the true f over the last 10 % of the samples,
    # recorded where the controller recorded
    with np.load(rt_run["out"] / "orbits.npz", allow_pickle=False) as z:
        X, f = z["X"], z["f"]
    tail = tr.t >= tr.t[-1] - 0.1 * RT_DURATION
    assert X.shape == (3, int(tail.sum()), 6) and f.shape == (3, int(tail.sum()), 2)
    np.testing.assert_array_equal(f, tr.f[:, tail])
    np.testing.assert_array_equal(np.isfinite(X).all(axis=2), np.isfinite(tr.z[:, tail]).all(axis=2))
    assert np.isfinite(X).all(axis=2).mean() > 0.9


def test_a_crossing_reaches_z_max_ratio_and_the_merged_trace(tmp_path):
    """One robot on a lemniscate from rest crosses its z2 barrier (lockstep: at 0.924 s, 38 violating
    steps of 500). The controller process records the violating steps' errors as lockstep does: its
    z_max_ratio (every step) is >= 1 and equals the max of |z|/l_e of the merged trace, which holds
    every step the controller computed (record_period = dt)."""
    scenario = tmp_path / "crossing.toml"
    scenario.write_text('[run]\nduration = 1.0\nrecord_period = 0.002\n'
                        '[[robots]]\ntrajectory = { kind = "lemniscate", a = 1.0, b = 0.5 }\n')
    out = tmp_path / "run"
    proc = subprocess.run(CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    from wmr_cosim.cosim.records.trace import Trace

    m = json.loads((out / "metrics.json").read_text())["robots"]["robot1"]
    tr = Trace.load_npz(out / "trace.npz")
    z = tr.z[0]
    ratio = np.abs(z) / tr.l_e
    assert m["constraint_violations"] > 0
    zmax = np.asarray(m["z_max_ratio"], dtype=float)
    assert zmax.max() >= 1.0
    np.testing.assert_array_equal(np.nanmax(ratio, axis=0), zmax)
    np.testing.assert_allclose(tr.z_ratio[0], ratio, rtol=1e-12, equal_nan=True)
    with np.errstate(invalid="ignore"):
        crossed = np.isfinite(z[:, 0]) & np.any(ratio >= 1.0, axis=1)
    assert crossed.sum() == m["constraint_violations"]  # every computed step is in the trace


def test_knowledge_and_consensus_spread_like_lockstep(rt_run):
    """knowledge.npz/.json from the controllers' W-bar (lockstep's format: load_knowledge checks it) and
    consensus_spread by lockstep's definition, both near the lockstep run of the same scenario."""
    from wmr_cosim.controller import load_knowledge

    out = rt_run["out"]
    m = json.loads((out / "metrics.json").read_text())
    sc = _rt_scenario(RT_DURATION)
    kn = load_knowledge(out / "knowledge.npz", expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    ls = rt_run["lockstep_knowledge"]
    assert kn.window == ls.window and kn.W_bar.shape == ls.W_bar.shape
    assert abs(kn.samples - ls.samples) <= 1  # one sample per control step in the window
    assert m["knowledge"]["samples"] == kn.samples
    # consensus_spread = max_ij |W_i - W_j| / mean_i |W_i| of the final weights (final_state.npz, lockstep's file)
    with np.load(out / "final_state.npz", allow_pickle=False) as f:
        W, k_end = f["W"], int(f["k"])
    assert W.shape == (sc.n_robots, *ls.W_bar.shape[1:]) and k_end == sc.run.n_steps
    pairs = [np.sqrt(((W[i] - W[j]) ** 2).sum()) for i in range(3) for j in range(i + 1, 3)]
    spread = max(pairs) / np.mean([np.sqrt((w ** 2).sum()) for w in W])
    assert m["consensus_spread"] == pytest.approx(spread, rel=1e-9)
    # plausible against lockstep's after 3 s (still the transient; held commands and later weights widen it:
    # measured 2.6x at load average 17, i.e. 25 % of the robot-steps held). The 60 s figure (within 2x) is
    # measured by benchmarks/bench_realtime_learning.py, not asserted here
    ls_spread = rt_run["lockstep_metrics"]["consensus_spread"]
    assert 0.25 * ls_spread < spread < 4 * ls_spread, (spread, ls_spread)
    # W_bar is the mean of W^ over the last 0.3 s: near each robot's final W^ (final_state.npz; measured 0.03-0.06,
    # 0.25 for a robot that reached its barrier at load average 17)
    for r in range(sc.n_robots):
        assert np.linalg.norm(kn.W_bar[r] - W[r]) < 0.5 * np.linalg.norm(W[r]), r
    # the same learning from the same start, some held commands apart: |W_bar - W_bar(lockstep)| / |W_bar(lockstep)|
    # measured 0.32 at load average 14 (25 % of the robot-steps on a held command), 0.67 at 17 with a barrier
    # reached; a W_bar of zeros would give 1
    rel = np.linalg.norm(kn.W_bar - ls.W_bar) / np.linalg.norm(ls.W_bar)
    assert rel < 1.0, rel


def test_recording_has_the_controllers_entities(rt_run):
    """One recording: the plant's and every controller's series under lockstep's entity paths, read back
    with rerun's RrdReader; the values are the controllers' (trace.npz, metrics)."""
    from rerun.chunk import RrdReader

    from wmr_cosim.cosim.records.trace import Trace

    out = rt_run["out"]
    reader = RrdReader(str(out / "trace.rrd"))
    assert len(reader.recordings()) == 1
    tr = Trace.load_npz(out / "trace.npz")
    m = json.loads((out / "metrics.json").read_text())
    for entity, expect in [("/robot2/z/z31", tr.z[1, :, 2]), ("/robot1/fhat/f1", tr.fhat[0, :, 0]),
                           ("/robot3/f/f2", tr.f[2, :, 1]), ("/robot1/beta/beta2", tr.beta[0, :, 1]),
                           ("/weights/robot2/w_norm1", tr.w_norm[1, :, 0]), ("/robot3/u/u_L", tr.u[2, :, 1])]:
        t, got = rrd_scalars(out / "trace.rrd", entity)
        assert np.isfinite(expect).sum() > 0.9 * len(expect), entity
        np.testing.assert_allclose(got, expect, rtol=1e-6, atol=1e-9, equal_nan=True, err_msg=entity)
        np.testing.assert_allclose(t, tr.t, atol=1e-9)
    _, w = rrd_scalars(out / "trace.rrd", "/weights/robot3/w_norm2")
    assert w[np.isfinite(w)][-1] == pytest.approx(m["robots"]["robot3"]["w_norm"][1], rel=0.02)
    paths = {ch.entity_path for ch in reader.stream().collect().stream().to_chunks()}
    assert {"/weights_top/robot1/w1", "/robot2/z_ratio", "/robot3/f_err/f1", "/map/robot1/actual"} <= paths


# ------------------------------------------------------------------------------------------
# pacing and the command bridge, in this process on a virtual bus


def _loop(duration: float, url: str):
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _load(duration)
    bus = open_bus(url)
    return sc, bus, PlantLoop(sc, bus, bus_url=url)


def test_wall_clock_pacing_without_controllers():
    """Nobody answers: every step waits for its deadline, holds u = 0, and the loop still keeps time."""
    duration = 1.5
    sc, bus, loop = _loop(duration, f"virtual://pace-{uuid.uuid4().hex[:8]}")
    try:
        t = time.perf_counter()
        loop.run()
        wall = time.perf_counter() - t
        m = loop.metrics()
    finally:
        loop.close()
        bus.shutdown()
    rt = m["realtime"]
    # the loop never runs ahead of the wall clock: its last step starts at (n - 1) dt at the earliest
    assert wall >= (sc.run.n_steps - 1) * sc.run.dt, wall
    # and keeps it except for the time it slipped (host stalls; measured 1.0-1.5 x the duration under load,
    # benchmarks/bench_realtime.py): a loop that waited a whole extra deadline per step would take 2 x
    assert rt["loop_wall_s"] <= wall and rt["loop_wall_s"] == pytest.approx(duration + rt["slipped_s"], abs=0.1)
    assert wall < 5 * duration, wall
    n = sc.run.n_steps
    assert rt["steps"] == n == 750
    assert rt["deadline_misses"] == 3 * n and all(v == n for v in rt["deadline_misses_by_robot"].values())
    assert rt["stale_commands"] == rt["duplicate_commands"] == rt["future_commands"] == 0
    # the watchdog: [faults] command_timeout = 20 ms = 10 steps without a command, then 0 V from step 9 on
    assert rt["command_timeout_s"] == pytest.approx(0.02)
    assert rt["safe_stops"] == 3 and rt["zero_voltage_steps"] == 3 * (n - 9)
    j = rt["jitter_us"]
    # jitter figures (p50 0.4-124 us, p99 up to 6 ms under load) are printed by benchmarks/bench_realtime.py
    assert 0 <= j["p50"] <= j["p90"] <= j["p99"] <= j["max"]
    assert all(r["u_cmd_peak_V"] == 0.0 for r in m["robots"].values())  # the initial command (0 V) held


class _ScriptedBus:
    """A bus whose "other side" answers every SYNC(k) at once, the same way every time:

    robot1: its command for k on even steps only, then the same command again (a duplicate), and
    from step 3 on a command for step k - 3 (stale); robot2: a command for step k + 3 (future);
    an ID of a robot the scenario does not have. No file descriptor: the plant loop polls it."""

    def __init__(self):
        from collections import deque

        self.cat = Catalog()
        self.inbox = deque()
        self.sent: dict[int, tuple[float, float]] = {}
        self._sync = self.cat.frame_id("sync")

    def send(self, msg, timeout=None) -> None:
        if msg.arbitration_id != self._sync:
            return
        cat, box = self.cat, self.inbox
        k = int(cat.decode(msg).fields["step"])
        if k % 2 == 0:
            u = (round(1.0 + 0.01 * k, 3), -2.0)
            self.sent[k] = u
            box.append(cat.encode_command(0, k, *u))
            box.append(cat.encode_command(0, k, *u))  # duplicate (a different one would be a conflict)
        if k >= 3:
            box.append(cat.encode_command(0, k - 3, 7.0, 7.0))  # stale: an older step
        box.append(cat.encode_command(1, k + 3, 3.0, 3.0))  # more than one step ahead
        box.append(cat.encode_command(7, k, 5.0, 5.0))  # a robot this scenario does not have

    def recv(self, timeout=None):
        return self.inbox.popleft() if self.inbox else None

    def fileno(self) -> int:
        raise NotImplementedError

    def shutdown(self) -> None:
        pass


def test_bridge_holds_the_last_command_and_rejects_stale_and_foreign():
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _load(0.5)
    bus = _ScriptedBus()
    loop = PlantLoop(sc, bus)
    try:
        loop.run()
        m = loop.metrics()
        tr = loop.trace.truncated()
    finally:
        loop.close()
    n = sc.run.n_steps
    rt = m["realtime"]
    assert n == 250 and len(bus.sent) == n // 2
    # robot1 misses every odd step (held command), robot2's commands are all too far ahead
    assert rt["deadline_misses_by_robot"] == {"robot1": n // 2, "robot2": n, "robot3": n}
    assert rt["duplicate_commands"] == n // 2 and rt["stale_commands"] == n - 3
    assert rt["future_commands"] == n and rt["foreign_commands"] == n
    # the watchdog: no valid command for 20 ms = 10 steps, 0 V from step 9 on, for robot2 and robot3
    assert rt["safe_stops"] == 2 and rt["zero_voltage_steps"] == 2 * (n - 9)
    # robot2's commands for k + 3: one "future" episode from step 0 on (an event once, counted every step)
    assert [e[1] for e in loop.events] == ["robot2: command for step 3 during step 0: refused (future)"] + [
        f"{name}: no valid command for 20 ms: 0 V (safe stop)" for name in ("robot2", "robot3")]
    assert [e[0] for e in loop.events] == [0.0] + [pytest.approx(9 * sc.run.dt)] * 2
    # applied during each recorded step: robot1's command of that step if even, else the one before
    for j in range(tr.n):
        k = int(round(tr.t[j] / sc.run.dt))
        np.testing.assert_allclose(tr.u[0, j], bus.sent[k - k % 2], atol=1e-3)
    np.testing.assert_array_equal(tr.u[1:], 0.0)
    lat = rt["command_latency_us"]["robot1"]
    assert 0 <= lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]  # measured on robot1's commands


class _StrangerBus(_ScriptedBus):
    """Answers every SYNC(k) with one frame of a fourth node the scenario (3 robots) does not have."""

    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind

    def send(self, msg, timeout=None) -> None:
        if msg.arbitration_id != self._sync:
            return
        k = int(self.cat.decode(msg).fields["step"])
        if self.kind == "weight":
            self.inbox.append(self.cat.encode_segment(3, k & 0xFFFF, 0, 1, bytes(self.cat.weight_layout.payload_bytes)))
        else:
            self.inbox.append(self.cat.encode_heartbeat(3, k, "running"))


@pytest.mark.parametrize("kind", ["weight", "heartbeat"])
def test_plant_loop_ignores_frames_of_a_robot_the_scenario_does_not_have(kind):
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = _load(0.1)
    bus = _StrangerBus(kind)
    loop = PlantLoop(sc, bus)
    try:
        loop.run()
        m = loop.metrics()
    finally:
        loop.close()
    rt = m["realtime"]
    assert rt["steps"] == sc.run.n_steps == 50
    # nothing attributed to the scenario's robots; no controller answered: every step a miss;
    # the stranger's 50 frames are counted as rejects
    assert set(rt["weight_frames_seen_by_robot"].values()) == {0}
    assert rt["deadline_misses"] == 3 * 50
    assert m["bus"]["rejected_frames"].get("not_a_robot_of_the_scenario", 0) >= 49


@settings(max_examples=examples(10), deadline=None)  # 0.4 s each: the loop's start-up and wall-clock steps
@given(frames=st.lists(st.one_of(_hostile_frames, _hostile_weights, _hostile_valid), min_size=1, max_size=60))
def test_random_frames_into_the_real_time_bridge_never_raise(frames):
    """Random, malformed and valid-looking frames arrive at the plant loop (15 steps): it never raises,
    runs every step and applies only finite voltages within the command range."""
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    class Bus(_ScriptedBus):
        def send(self, msg, timeout=None) -> None:  # the frames arrive whatever the loop sends
            pass

    bus = Bus()
    bus.inbox.extend(frames)
    sc = _load(0.03)
    loop = PlantLoop(sc, bus)
    try:
        loop.run()
        m = loop.metrics()
        tr = loop.trace.truncated()
    finally:
        loop.close()
    assert m["realtime"]["steps"] == sc.run.n_steps == 15
    assert np.all(np.isfinite(tr.u)) and np.all(np.abs(tr.u) <= 65.534)


# ------------------------------------------------------------------------------------------
# the separate commands and their one-line errors


def _one_line_error(proc) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("wmr-cosim: error: ")
    return lines[0]


def test_plant_without_controllers_names_the_missing_robots(tmp_path):
    """robot2's controller is on the bus, robot1's and robot3's are not."""
    from wmr_cosim.cosim.hil.realtime import run_controller_process

    sc = _load(2.0)
    wait = 2.0
    with start_remote_server(0, channel=f"miss-{uuid.uuid4().hex[:8]}") as server:
        stop = threading.Event()
        errors = []

        def controller():
            try:
                run_controller_process(sc, 1, server.url, idle_timeout=30.0, stop=stop)
            except Exception as exc:  # noqa: BLE001
                errors.append(exc)

        th = threading.Thread(target=controller, daemon=True)
        th.start()
        try:
            t = time.perf_counter()
            proc = subprocess.run(CLI + ["plant", "--scenario", str(SCENARIO), "--bus", server.url, "--wait",
                                         str(wait), "--out", str(tmp_path / "run"), "--quiet"],
                                  capture_output=True, text=True, timeout=60, cwd=tmp_path)
            elapsed = time.perf_counter() - t
        finally:
            stop.set()
            th.join(5)
    assert not th.is_alive() and errors == []
    assert proc.returncode == 2
    line = _one_line_error(proc)
    assert "robot1" in line and "robot3" in line and "robot2" not in line
    assert f"within {wait:g} s" in line
    assert wait <= elapsed < wait + 45.0  # waited the full time, then gave up (interpreter start on a loaded CI machine included)
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob(".run.partial-*"))


def test_controller_with_a_bad_bus_url_exits_2(tmp_path):
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for url, words in ((f"remote://127.0.0.1:{port}", "cannot connect"), ("can://x", "unknown bus URL scheme")):
        proc = subprocess.run(CLI + ["controller", "--scenario", str(SCENARIO), "--robot", "1", "--bus", url],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert words in _one_line_error(proc)


@pytest.mark.parametrize("opt", ["--stats", "--records"])
def test_controller_output_files_are_checked_before_the_node_starts(tmp_path, capsys, opt):
    """--stats DIR (a directory) or a path under a regular file: one line, exit 2, at once (the
    node would have run and then failed writing it at its end); nothing is created."""
    from wmr_cosim.cosim.cli import main

    (tmp_path / "afile").write_text("mine")
    for bad, words in ((tmp_path, f"{opt} {tmp_path}: is a directory"),
                       (tmp_path / "afile" / "x", "exists and is not a directory")):
        t0 = time.monotonic()
        rc = main(["controller", "--scenario", str(SCENARIO), "--robot", "1", "--bus", "virtual://never",
                   "--idle-timeout", "30", opt, str(bad)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and words in err[0], err
        assert time.monotonic() - t0 < 10.0  # refused, not after waiting for a plant
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"] and (tmp_path / "afile").read_text() == "mine"


def test_real_time_refuses_only_a_babbler_faster_than_the_wire(tmp_path):
    """Every [faults] kind runs in real time (tests/test_realtime_faults.py) but a babbling node faster
    than the wire carries its frames: that one is defined by lockstep's modelled arbitration. One line
    naming the field, before anything is started or written."""
    from wmr_cosim.bus.timing import frame_time
    from wmr_cosim.errors import UserError
    from wmr_cosim.cosim.hil.realtime import check_realtime_scenario, run_controller_process, run_plant_process, run_realtime

    sc = _load(1.0)
    cap = 1.0 / frame_time(64, sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs)
    fast = sc.with_overrides({"faults.babble": [{"id": 0x100, "rate_hz": 1.01 * cap}]})
    for call in (lambda: run_realtime(fast, tmp_path / "run"), lambda: run_plant_process(fast, "virtual://x"),
                 lambda: run_controller_process(fast, 0, "virtual://x")):
        with pytest.raises(UserError, match=r"^\[faults\] babble\[0\]\.rate_hz: .* than the bus carries"):
            call()
    assert list(tmp_path.iterdir()) == []
    check_realtime_scenario(sc.with_overrides({"faults.babble": [{"id": 0x100, "rate_hz": 0.99 * cap}],
                                               "faults.loss.command": 0.05, "faults.reorder.weight": 0.1,
                                               "faults.foreign_weights": [{"robot": 2, "kind": "stale"}]}))
    # the reactions are honoured as before: a longer command timeout by the bridge
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    bus = open_bus(f"virtual://ct-{uuid.uuid4().hex[:8]}")
    try:
        assert PlantLoop(_load(0.1).with_overrides({"faults.command_timeout": 0.05}), bus).cmd_timeout_steps == 25
    finally:
        bus.shutdown()


def test_controller_without_a_plant_gives_up_after_its_idle_timeout():
    from wmr_cosim.cosim.hil.realtime import NoPlant, run_controller_process

    sc = _load(1.0)
    url = f"virtual://noplant-{uuid.uuid4().hex[:8]}"
    probe = open_bus(url)  # a listener on the same channel sees the node's heartbeats
    try:
        t = time.perf_counter()
        with pytest.raises(NoPlant, match="robot3: no SYNC frame"):
            run_controller_process(sc, 2, url, idle_timeout=0.5)
        elapsed = time.perf_counter() - t
        cat = Catalog()
        states = []
        while (msg := probe.recv(0)) is not None:
            fr = cat.decode(msg)
            if fr is not None and fr.kind == "heartbeat":
                states.append((fr.robot, fr.fields["state"]))
    finally:
        probe.shutdown()
    # The idle time is counted from the end of the warm-up, which on a loaded 2-core machine takes 4-11 s
    # (CI): the wall clock only guards against a hang. How long it waited idle is the heartbeats' count:
    # one at the start, then one every hb_period (the documented rule: bus.heartbeat_period, at most 0.1 s)
    # until the 0.5 s are over, fewer if the machine holds the process up.
    assert 0.5 <= elapsed < 60.0
    hb = min(0.1, sc.bus.heartbeat_period) if sc.bus.heartbeat_period > 0 else 0.1
    assert 3 <= len(states) <= int(0.5 / hb + 1e-9) + 1, len(states)
    assert all(s == (2, 1) for s in states)  # robot index 2, state "ready"


# ------------------------------------------------------------------------------------------
# the pieces that keep the loops on time


def test_acceptance_filters_on_virtual_and_remote_buses():
    """open_bus(url, can_filters=...): the relay drops what a python-can-remote client did not ask for."""
    from wmr_cosim.cosim.hil.realtime import acceptance_filters

    cat = Catalog()
    want = {cat.frame_id("sync"), cat.frame_id("sensor", 1)}
    frames = [cat.encode_sync(3), cat.encode_sensor(0, 3, [0.0] * 9), cat.encode_sensor(1, 3, [1.0] * 9),
              cat.encode_command(2, 3, 1.0, -1.0)]
    channel = f"filt-{uuid.uuid4().hex[:8]}"
    with start_remote_server(0, channel=channel) as server:
        for url in (f"virtual://{channel}", server.url):
            rx = open_bus(url, can_filters=acceptance_filters(want))
            tx = open_bus(url)
            try:
                time.sleep(0.05)
                for m in frames:
                    tx.send(m)
                got = []
                t_end = time.monotonic() + 1.0
                while len(got) < 2 and time.monotonic() < t_end:
                    m = rx.recv(0.1)
                    if m is not None:
                        got.append(m.arbitration_id)
                while (m := rx.recv(0.1)) is not None:  # nothing else follows
                    got.append(m.arbitration_id)
            finally:
                rx.shutdown()
                tx.shutdown()
            assert got == [cat.frame_id("sync"), cat.frame_id("sensor", 1)], url


def test_paced_tx_lets_weights_out_after_commands_only():
    from wmr_cosim.cosim.hil.realtime import PacedTx

    cat = Catalog()
    out = []
    tx = PacedTx(out.append, cat, period_steps=10)  # drains whatever is queued within 10 steps
    segs = [cat.encode_segment(0, 1, i, 30, bytes(cat.weight_layout.payload_bytes)) for i in range(30)]
    for m in segs:
        tx(m)
    assert out == [] and not tx.pending  # queued; no command yet, so no budget
    hb = cat.encode_heartbeat(0, 0, "running")
    tx(hb)
    assert out == [hb] and not tx.pending  # heartbeats pass, open no budget
    cmd = cat.encode_command(0, 5, 1.0, 1.0)
    tx(cmd)
    assert out == [hb, cmd] and tx.pending  # the command first, at once
    assert tx.release() == 3 and out[2:] == segs[:3] and not tx.pending  # ceil(30 / 10)
    sent = 3
    steps = 1
    while tx.queue:
        tx(cat.encode_command(0, 5 + steps, 1.0, 1.0))
        n = tx.release()
        assert out[-n:] == segs[sent:sent + n]  # FIFO
        sent += n
        steps += 1
    assert sent == 30 and steps <= 10  # all out within one period, nothing lost
    assert tx.max_queued == 30
