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

from conftest import examples
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.url import open_bus, start_remote_server

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]
RT_DURATION = 3.0


def _load(duration: float, realtime: bool = True):
    from wmr_cosim.cosim.cli import _load as cli_load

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
    from wmr_cosim.cosim.engine import Cosimulation

    with Cosimulation(_rt_scenario(RT_DURATION, realtime=False)) as sim:
        sim.run()
        lock = sim.trace.truncated()
    return {"proc": proc, "out": out, "base": base, "wall": wall, "lockstep": lock}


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
    kinds: dict[str, int] = {}
    for msg in open_reader(out / "bus.log.gz"):
        fr = cat.decode(msg)
        assert fr is not None
        kinds[fr.kind] = kinds.get(fr.kind, 0) + 1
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
    for name, ctl in rt["controllers"].items():
        assert ctl["outcome"] == "stopped"  # ended by the parent's SIGTERM, counters written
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
    # lockstep (measured 0.2-0.65 mm at 5 ms, 3.1 mm in the run with 6.3 % misses; 0.1-4.1 mm at 2 ms)
    assert np.all(np.abs(rt_err - ls_err) < 6e-3), (rt_err, ls_err)
    assert np.all(np.isnan(tr.z)) and np.all(np.isnan(tr.f))  # telemetry lives in the controllers


# ------------------------------------------------------------------------------------------
# pacing and the command bridge, in this process on a virtual bus


def _loop(duration: float, url: str):
    from wmr_cosim.cosim.realtime import PlantLoop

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
    from wmr_cosim.cosim.realtime import PlantLoop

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
    from wmr_cosim.cosim.realtime import PlantLoop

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
    from wmr_cosim.cosim.realtime import PlantLoop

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
    from wmr_cosim.cosim.realtime import run_controller_process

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
    assert wait <= elapsed < wait + 15.0  # waited the full time, then gave up (interpreter start included)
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


def test_injected_faults_are_refused_in_real_time(tmp_path):
    """Fault injection acts on lockstep's modelled bus: a real-time run says so at once (exit 2)."""
    from wmr_cosim.errors import UserError
    from wmr_cosim.cosim.realtime import run_controller_process, run_plant_process, run_realtime

    sc = _load(1.0).with_overrides({"faults.loss.command": 0.05})
    for call in (lambda: run_realtime(sc, tmp_path / "run"), lambda: run_plant_process(sc, "virtual://x"),
                 lambda: run_controller_process(sc, 0, "virtual://x")):
        with pytest.raises(UserError, match=r"^\[faults\]: injected faults"):
            call()
    assert list(tmp_path.iterdir()) == []
    # the reactions alone are fine: a longer command timeout is honoured by the bridge
    sc2 = _load(0.1).with_overrides({"faults.command_timeout": 0.05})
    _, bus, loop = _loop(0.1, f"virtual://ct-{uuid.uuid4().hex[:8]}")
    loop.close()
    bus.shutdown()
    from wmr_cosim.cosim.realtime import PlantLoop

    bus = open_bus(f"virtual://ct-{uuid.uuid4().hex[:8]}")
    try:
        assert PlantLoop(sc2, bus).cmd_timeout_steps == 25
    finally:
        bus.shutdown()


def test_controller_without_a_plant_gives_up_after_its_idle_timeout():
    from wmr_cosim.cosim.realtime import NoPlant, run_controller_process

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
    assert 0.5 <= elapsed < 10.0
    assert len(states) >= 3 and all(s == (2, 1) for s in states)  # robot index 2, state "ready", ~every 0.1 s


# ------------------------------------------------------------------------------------------
# the pieces that keep the loops on time


def test_acceptance_filters_on_virtual_and_remote_buses():
    """open_bus(url, can_filters=...): the relay drops what a python-can-remote client did not ask for."""
    from wmr_cosim.cosim.realtime import acceptance_filters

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
    from wmr_cosim.cosim.realtime import PacedTx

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


def test_a_controller_killed_mid_run_stops_its_robot_and_the_run_goes_on(tmp_path):
    """kill -9 of robot2's controller process during `wmr-cosim run --realtime`: the run finishes
    (exit 0, a complete run directory), robot2's watchdog applies 0 V from command_timeout after
    the death on, the death is an ERROR event, and the other robots keep getting commands. Before
    that, a 65-byte frame sent through the relay is counted and changes nothing (issue 9 item 1)."""
    import signal

    tag = f"kill-{uuid.uuid4().hex[:8]}"
    out = tmp_path / tag
    duration = 4.0
    scenario = _rt_scenario(duration, realtime=False).dump_resolved(tmp_path / "scenario.toml")
    # over the python-can-remote relay (--rt transport=relay): shm:// refuses a 65-byte frame at send
    proc = subprocess.Popen(CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--rt", "transport=relay"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    err_lines: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        # the plant side says so once every controller is present and the steps begin
        while not any("present after" in ln for ln in err_lines) and time.monotonic() < deadline:
            assert proc.poll() is None, "".join(err_lines)[-2000:]
            time.sleep(0.05)
        hits = [h for h in _processes_mentioning(tag) if " controller " in h and "--robot 2 " in h]
        assert hits, "robot2's controller process not found"
        # a frame longer than any CAN FD frame, on robot1's command ID, through the relay (its URL is on
        # the controllers' command lines): counted by the plant side, the run goes on (issue 9 item 1)
        relay = hits[0].split(" --bus ")[1].split()[0]
        assert relay.startswith("remote://127.0.0.1:")
        inj = open_bus(relay)
        try:
            inj.send(can.Message(arbitration_id=Catalog().frame_id("command", 0), is_extended_id=False, is_fd=True,
                                 data=bytes(range(65)), check=False))
            time.sleep(1.0)
        finally:
            inj.shutdown()
        os.kill(int(hits[0].split(":")[0]), signal.SIGKILL)
        proc.wait(timeout=120)
        reader.join(10)
        stderr = "".join(err_lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    rt = m["realtime"]
    assert list(rt["controller_processes_died"]) == ["robot2"]
    died = [e for e in rt["events"] if e["level"] == "ERROR" and "robot2: controller process died" in e["text"]]
    assert len(died) == 1
    stops = [e for e in rt["events"] if e["text"].startswith("robot2: no valid command")]
    assert stops and stops[0]["t"] <= died[0]["t"] + 0.3  # safe stop at most command_timeout + a check period later
    assert rt["safe_stops"] >= 1 and rt["zero_voltage_steps"] > 0
    misses = rt["deadline_misses_by_robot"]
    n = rt["steps"]
    assert n == _rt_scenario(duration).run.n_steps
    remaining = n - int(round(died[0]["t"] / m["dt_s"]))
    assert misses["robot2"] >= remaining - 2  # nothing answers robot2's SYNCs after the death
    assert misses["robot1"] < 0.5 * n and misses["robot3"] < 0.5 * n  # the others go on
    assert m["bus"]["rejected_frames"].get("oversize") == 1 and m["complete"] is True
    for name in ("trace.rrd", "trace.npz", "bus.log.gz"):
        assert (out / name).is_file()
    _no_leftovers(tag)
