"""Real-time process faults with real processes (issue 9 items 1, 3 and 12).

`wmr-cosim plant` and one `wmr-cosim controller` per robot as OS processes on a
python-can-remote relay on 127.0.0.1 (a free port); the test process is one more client
that injects frames. At dt = 10 ms and 1-3 s simulated, so that a loaded 2-core machine
keeps the steps; the tests assert what the processes do (exit codes, one-line errors,
run-directory contents, events, counters), never latency. The killed controller (item 2)
is `test_a_controller_killed_mid_run_...` below, with an oversized
frame sent into that run through the relay.
"""
from __future__ import annotations

import json
import random
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import tomli_w
from test_realtime import _no_leftovers

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.log import open_reader
from wmr_cosim.bus.url import open_bus, start_remote_server

pytestmark = pytest.mark.realtime  # (collected last: tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]
CAT = Catalog()
DT = 0.01


def _scenario(tmp: Path, fname: str, *, dt: float = DT, duration: float = 3.0, shuffle: int | None = None,
              overrides: dict | None = None, **run) -> Path:
    """The paper scenario resolved at `dt`; `shuffle`: written again with every table's keys in a random order."""
    from wmr_cosim.cosim.run import fit_window
    from wmr_cosim.cosim.scenario import load_scenario

    sc = fit_window(load_scenario(SCENARIO).replace_run(duration=duration, dt=dt, **run))
    if overrides:
        sc = sc.with_overrides(overrides)
    path = sc.dump_resolved(tmp / fname)
    if shuffle is not None:
        rng = random.Random(shuffle)

        def mix(obj):
            if isinstance(obj, dict):
                items = list(obj.items())
                rng.shuffle(items)
                return {k: mix(v) for k, v in items}
            return [mix(v) for v in obj] if isinstance(obj, list) else obj

        path.write_text(tomli_w.dumps(mix(tomllib.loads(path.read_text()))))
    return path


class _Proc:
    """A CLI process whose stderr is read line by line as it comes."""

    def __init__(self, args: list[str], cwd: Path):
        self.p = subprocess.Popen(CLI + args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, cwd=cwd)
        self.lines: list[str] = []
        self._t = threading.Thread(target=lambda: self.lines.extend(iter(self.p.stderr.readline, "")), daemon=True)
        self._t.start()
        threading.Thread(target=self.p.stdout.read, daemon=True).start()

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in ln for ln in self.lines):
            assert self.p.poll() is None, f"exited {self.p.returncode}: {''.join(self.lines)[-2000:]}"
            assert time.monotonic() < deadline, f"no {text!r} within {timeout} s: {''.join(self.lines)[-2000:]}"
            time.sleep(0.05)

    def finish(self, timeout: float) -> tuple[int, list[str]]:
        try:
            self.p.wait(timeout)
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait()
        self._t.join(5)
        # progress lines are "\r"-separated updates without a newline: keep the lines that say something
        return self.p.returncode, [ln.strip() for ln in "".join(self.lines).replace("\r", "\n").splitlines()
                                   if ln.strip() and not ln.lstrip().startswith("[")]


def _error_line(lines: list[str]) -> str:
    """Exactly one line of error, the CLI's, and no traceback."""
    assert not any("Traceback" in ln for ln in lines), "\n".join(lines)
    errors = [ln for ln in lines if ln.startswith("wmr-cosim: error: ")]
    assert len(errors) == 1 and len([ln for ln in lines if "error" in ln.lower()]) == 1, "\n".join(lines)
    return errors[0]


def test_relay_gone_mid_run_leaves_an_incomplete_run_directory_and_one_line_everywhere(tmp_path):
    """Two-terminal mode: the relay (`python -m can_remote`) is stopped during the steps. The plant side
    exits 3 with one line and commits what it recorded, marked incomplete; every controller exits 3
    with one line. Also: the controllers run the same scenario written in another key order, under
    another name and log name and without the duration (the handshake accepts it: item 12), and a
    65-byte frame sent into the run through the relay is counted, not fatal (item 1)."""
    tag = f"relay-{uuid.uuid4().hex[:8]}"
    plant_sc = _scenario(tmp_path, "plant.toml")
    ctl_sc = _scenario(tmp_path, "controllers.toml", shuffle=7, name="controllers-side", duration=500.0,
                       overrides={"bus.log": "frames.log"})
    assert ctl_sc.read_text() != plant_sc.read_text()
    out = tmp_path / tag
    server = start_remote_server(0, channel=tag, mode="process")
    procs: list[_Proc] = []
    try:
        plant = _Proc(["plant", "--scenario", str(plant_sc), "--bus", server.url, "--wait", "60", "--out", str(out)],
                      tmp_path)
        procs.append(plant)
        for k in (1, 2, 3):
            procs.append(_Proc(["controller", "--scenario", str(ctl_sc), "--robot", str(k), "--bus", server.url,
                                "--idle-timeout", "60"], tmp_path))
        plant.wait_for("present after", 90)  # the handshake passed: the steps begin
        inj = open_bus(server.url)
        try:
            time.sleep(0.3)
            bad = can.Message(arbitration_id=CAT.frame_id("command", 0), is_extended_id=False, is_fd=True,
                              data=bytes(range(65)), check=False)
            inj.send(bad)
            time.sleep(0.7)
        finally:
            inj.shutdown()
        t_stop = time.monotonic()
        server.stop()  # the relay goes away mid-run (SIGTERM to python -m can_remote)
        rc, lines = plant.finish(60)
        t_exit = time.monotonic() - t_stop
        ctl = [p.finish(60) for p in procs[1:]]
    finally:
        for p in procs:
            if p.p.poll() is None:
                p.p.kill()
                p.p.wait()
        server.stop()
    assert rc == 3, lines
    line = _error_line(lines)
    assert f"lost the bus {server.url} at t = " in line and "marked incomplete" in line and str(out) in line
    assert t_exit < 30
    for k, (crc, clines) in enumerate(ctl, start=1):
        assert crc == 3, clines
        assert f"robot{k}: lost the bus {server.url}" in _error_line(clines)
    # the run directory: what was recorded, marked incomplete
    m = json.loads((out / "metrics.json").read_text())
    n_total = round(3.0 / DT)
    assert m["complete"] is False and m["incomplete_reason"].startswith(f"lost the bus {server.url}")
    assert 0 < m["steps"] < n_total and m["realtime"]["steps"] == m["steps"]
    ev = [e for e in m["realtime"]["events"] if e["level"] == "ERROR" and e["text"].startswith("lost the bus")]
    assert len(ev) == 1 and ev[0]["t"] == pytest.approx(m["steps"] * DT)
    assert m["bus"]["rejected_frames"].get("oversize") == 1  # the 65-byte frame: counted, the loop went on
    from wmr_cosim.cosim.records.trace import Trace

    tr = Trace.load_npz(out / "trace.npz")
    assert 0 < tr.n and tr.t[-1] <= m["steps"] * DT
    assert np.all(np.isfinite(tr.x[:, : tr.n]))
    kinds: dict[str, int] = {}
    for msg in open_reader(out / "bus.log.gz"):
        fr = CAT.decode(msg)
        assert fr is not None
        kinds[fr.kind] = kinds.get(fr.kind, 0) + 1
    assert kinds["sync"] == m["steps"] or kinds["sync"] == m["steps"] + 1  # (the step the bus went away in)
    assert kinds["hello"] >= 3 + 1  # the handshake is in the log: every controller's HELLO and the plant's
    assert (out / "trace.rrd").stat().st_size > 0 and (out / "scenario.resolved.toml").is_file()
    assert not list(tmp_path.glob(f".{tag}.partial-*"))
    _no_leftovers(tag)


def test_plant_and_controller_on_different_scenarios_both_refuse(tmp_path):
    """Two terminals started on different scenarios (dt 5 ms vs 2 ms): both sides stop with one line naming
    both digests and dts, exit 2, before any step; the plant side writes nothing."""
    tag = f"hello-{uuid.uuid4().hex[:8]}"
    plant_sc = _scenario(tmp_path, "plant.toml", dt=0.005)
    ctl_sc = _scenario(tmp_path, "controller.toml", dt=0.002)
    from wmr_cosim.cosim.hil.handshake import handshake_digest
    from wmr_cosim.cosim.scenario import load_scenario

    d_plant, d_ctl = (f"{handshake_digest(load_scenario(p)):016x}" for p in (plant_sc, ctl_sc))
    out = tmp_path / tag
    with start_remote_server(0, channel=tag) as server:
        probe = open_bus(server.url)
        procs = []
        try:
            # the controller first (the plant side then sees its HELLO at once and must still make it stop)
            ctl = _Proc(["controller", "--scenario", str(ctl_sc), "--robot", "2", "--bus", server.url,
                         "--idle-timeout", "60"], tmp_path)
            procs.append(ctl)
            deadline = time.monotonic() + 90
            while True:
                msg = probe.recv(0.1)
                if msg is not None and msg.arbitration_id == CAT.frame_id("hello", 1):
                    break
                assert ctl.p.poll() is None and time.monotonic() < deadline, ctl.lines
            plant = _Proc(["plant", "--scenario", str(plant_sc), "--bus", server.url, "--wait", "60", "--out",
                           str(out)], tmp_path)
            procs.append(plant)
            rc_p, lines_p = plant.finish(90)
            rc_c, lines_c = ctl.finish(30)
            syncs = 0
            while (msg := probe.recv(0.05)) is not None:
                syncs += msg.arbitration_id == CAT.frame_id("sync")
        finally:
            for p in procs:
                if p.p.poll() is None:
                    p.p.kill()
                    p.p.wait()
            probe.shutdown()
    assert rc_p == 2 and rc_c == 2, (lines_p, lines_c)
    lp, lc = _error_line(lines_p), _error_line(lines_c)
    assert "scenario mismatch: robot2's controller runs scenario" in lp
    assert f"{d_ctl} (dt 2 ms, 3 robots)" in lp and f"this plant side {d_plant} (dt 5 ms, 3 robots)" in lp
    assert f"robot2: scenario mismatch: the plant side on {server.url} runs scenario {d_plant} (dt 5 ms" in lc
    assert f"this controller {d_ctl} (dt 2 ms" in lc
    assert syncs == 0  # not one step
    assert not out.exists() and not list(tmp_path.glob(f".{tag}.partial-*"))
    _no_leftovers(tag)


# ------------------------------------------------------------------------------------------
# injected faults in real time (issue 11 item 2) and a controller killed mid-run (issue 9 item 2,
# issue 11 item 4): one `run --realtime` shared by the tests below

FAULT_DURATION = 4.0
FAULT_DT = 0.005
P_LOSS, P_DUP = 0.1, 0.05
SILENT = (1.0, 1.5)  # robot3's controller off the bus [s]


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    """`wmr-cosim run --realtime` at dt = 5 ms for 4 s with --fault: every command frame lost with p = 0.1
    and duplicated with p = 0.05 (each controller process, its own frames), robot3's controller silent in
    [1.0, 1.5) s; a 65-byte frame sent through the relay; robot2's controller killed (SIGKILL) ~2.5 s
    into the steps."""
    import os
    import signal

    from test_realtime import _processes_mentioning

    base = tmp_path_factory.mktemp("rtf")
    tag = f"kill-{uuid.uuid4().hex[:8]}"
    out = base / tag
    scenario = _scenario(base, "scenario.toml", dt=FAULT_DT, duration=FAULT_DURATION)
    faults = [f"loss.command={P_LOSS}", f"duplicate.command={P_DUP}",
              f'silent=[{{node="controller:3", start={SILENT[0]}, stop={SILENT[1]}}}]']
    # over the python-can-remote relay (--rt transport=relay): shm:// refuses a 65-byte frame at send
    proc = subprocess.Popen(CLI + ["run", str(scenario), "--realtime", "--out", str(out), "--rt", "transport=relay"]
                            + [a for f in faults for a in ("--fault", f)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=base)
    err_lines: list[str] = []
    out_chunks: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    # stdout in its own thread too: communicate() would read (and close) stderr under the reader's feet
    out_reader = threading.Thread(target=lambda: out_chunks.append(proc.stdout.read()), daemon=True)
    out_reader.start()
    try:
        deadline = time.monotonic() + 120
        while not any("present after" in ln for ln in err_lines) and time.monotonic() < deadline:
            assert proc.poll() is None, "".join(err_lines)[-2000:]
            time.sleep(0.05)
        t_start = time.monotonic()
        hits = [h for h in _processes_mentioning(tag) if " controller " in h and "--robot 2 " in h]
        assert hits, "robot2's controller process not found"
        # a frame longer than any CAN FD frame, on robot1's command ID, through the relay (its URL is on
        # the controllers' command lines): counted by the plant side, the run goes on (issue 9 item 1)
        relay = hits[0].split(" --bus ")[1].split()[0]
        assert relay.startswith("remote://127.0.0.1:")
        inj = open_bus(relay)
        try:
            inj.send(can.Message(arbitration_id=CAT.frame_id("command", 0), is_extended_id=False, is_fd=True,
                                 data=bytes(range(65)), check=False))
        finally:
            inj.shutdown()
        time.sleep(max(0.0, 2.5 - (time.monotonic() - t_start)))
        os.kill(int(hits[0].split(":")[0]), signal.SIGKILL)
        proc.wait(timeout=120)
        reader.join(10)
        out_reader.join(10)
        stdout = "".join(out_chunks)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    m = json.loads((out / "metrics.json").read_text())
    return {"rc": proc.returncode, "stdout": stdout, "stderr": "".join(err_lines), "out": out, "m": m, "tag": tag,
            "base": base}


def test_a_controller_killed_mid_run_stops_its_robot_the_run_goes_on_and_exits_1(faulty_run):
    """kill -9 of robot2's controller: the run finishes with a complete run directory, robot2's watchdog
    applies 0 V from command_timeout after the death on, the death is an ERROR event, the other robots
    keep getting commands. The run did not do what was asked: exit 1 and one line naming the death
    (metrics.json "failures"). Its records are absent, never half-written: no knowledge file, no
    consensus spread (both need every robot), its series NaN, the others' merged."""
    from wmr_cosim.cosim.records.trace import Trace

    m, out = faulty_run["m"], faulty_run["out"]
    rt = m["realtime"]
    assert faulty_run["rc"] == 1, faulty_run["stderr"][-2000:]
    assert "Traceback" not in faulty_run["stderr"] + faulty_run["stdout"]
    named = [ln for ln in (faulty_run["stdout"] + faulty_run["stderr"]).splitlines() if "died" in ln]
    assert len(named) == 1 and named[0].startswith("  FAILED: robot2: controller process died at t = "), named
    assert "killed by SIGKILL" in named[0]
    # robots that mostly ran on held commands (> 50 %: a loaded machine) are failures too (issue 23 item 5);
    # the relay's own 5 % rule does not apply to a run with injected faults
    mostly_held = {n for n, f in rt["deadline_miss_fraction_by_robot"].items() if f > 0.5 and n != "robot2"}
    assert list(rt["controller_processes_died"]) == ["robot2"] and len(m["failures"]) == 1 + len(mostly_held)
    assert {f.split(":")[0] for f in m["failures"] if "held commands" in f} == mostly_held
    died = [e for e in rt["events"] if e["level"] == "ERROR" and "robot2: controller process died" in e["text"]]
    assert len(died) == 1
    stops = [e for e in rt["events"] if e["text"].startswith("robot2: no valid command") and e["t"] >= died[0]["t"] - 0.3]
    assert stops and stops[0]["t"] <= died[0]["t"] + 0.3  # safe stop at most command_timeout + a check period later
    misses = rt["deadline_misses_by_robot"]
    n = rt["steps"]
    assert n == round(FAULT_DURATION / FAULT_DT) and m["complete"] is True
    remaining = n - int(round(died[0]["t"] / m["dt_s"]))
    assert misses["robot2"] >= remaining - 2  # nothing answers robot2's SYNCs after the death
    # the others go on: their controllers answer (about) every SYNC they get, robot3 apart from its
    # silence; how many answers come in time is latency (0-20 % missed here on a quiet machine, 39 % and
    # 64 % in one CI run beside the SocketCAN guest), so only "not all of them" is asserted
    sent = {k: rt["controllers"][k]["commands_sent"] for k in ("robot1", "robot3")}
    assert sent["robot1"] >= 0.9 * n and sent["robot3"] >= 0.9 * (n - round((SILENT[1] - SILENT[0]) / FAULT_DT)), sent
    assert misses["robot1"] < 0.9 * n and misses["robot3"] < 0.9 * n, misses
    assert m["bus"]["rejected_frames"].get("oversize") == 1
    assert m["records"]["controllers"] == ["robot1", "robot3"]
    assert m["records"]["missing"]["robot2"].startswith("controller process died")
    assert m["consensus_spread"] is None and "knowledge" not in m
    assert not (out / "knowledge.npz").exists() and not (out / "knowledge.json").exists()
    tr = Trace.load_npz(out / "trace.npz")
    # robot2's series NaN, robot1's merged: its kinematic errors z1, z2 (defined wherever the robot
    # is; z3, z4 are NaN once a robot that ran on held commands on a loaded machine crossed its
    # barrier, which this run does not judge: the commands and misses above do)
    assert np.all(np.isnan(tr.z[1])) and np.isfinite(tr.z[0][:, :2]).mean() > 0.9
    assert not list(faulty_run["base"].glob(f".{faulty_run['tag']}.*"))  # no stage, no lock left
    _no_leftovers(faulty_run["tag"])


def test_command_loss_in_real_time_is_counted_as_in_lockstep(faulty_run):
    """Each controller process loses its own command frames with p = 0.1 (seeded from run.seed, a stream per
    process): the count is binomial in the commands it sent, the run's total is the processes' sum, and
    each loss the duplicate did not cover is a deadline miss at the plant side."""
    m = faulty_run["m"]
    rt, inj = m["realtime"], m["faults"]["injected"]
    total_lost = total_dup = 0
    for name in ("robot1", "robot3"):  # (robot2's counters died with it)
        ctl = rt["controllers"][name]
        n_sent = ctl["commands_sent"]
        lost = ctl["faults_injected"]["lost"]["command"]
        dup = ctl["faults_injected"]["duplicated"]["command"]
        for k, p in ((lost, P_LOSS), (dup, P_DUP)):
            assert abs(k - p * n_sent) <= 4 * np.sqrt(n_sent * p * (1 - p)), (name, k, n_sent, p)
        assert rt["deadline_misses_by_robot"][name] >= lost - dup
        total_lost += lost
        total_dup += dup
    assert inj["lost"]["command"] == total_lost and inj["duplicated"]["command"] == total_dup
    assert rt["duplicate_commands"] > 0  # the relay itself duplicates nothing (the fault-free run: 0)
    assert m["faults"]["plant"]["deadline_misses"] == rt["deadline_misses"]


def test_a_silent_controller_in_real_time_gets_the_safe_stop(faulty_run):
    """robot3's controller off the bus in [1.0, 1.5) s: it receives and sends nothing, the plant bridge
    safe-stops the robot after command_timeout (20 ms), and the robot comes back afterwards."""
    m = faulty_run["m"]
    ev = m["faults"]["events"]
    t0, t1 = SILENT
    silent = [e for e in ev if e["text"] == "controller:robot3 goes silent"]
    back = [e for e in ev if e["text"] == "controller:robot3 is back on the bus"]
    assert len(silent) == 1 and silent[0]["t"] == pytest.approx(t0) and len(back) == 1 and back[0]["t"] == pytest.approx(t1)
    # robot3's watchdog transitions; it may already be in a safe stop when the silence starts (lost
    # commands or a late step just before t0 on a loaded machine), so the test asks for the state
    trans = sorted((e["t"], e["text"].startswith("robot3: no valid command")) for e in ev
                   if e["text"].startswith(("robot3: no valid command", "robot3: valid command again")))

    def safe_at(t: float) -> bool:
        before = [s for ts, s in trans if ts <= t + 1e-9]
        return bool(before) and before[-1]

    t_stop = t0 + 0.02 + 2 * FAULT_DT  # command_timeout after the last command, plus two steps of slack
    assert safe_at(t_stop), trans
    assert not any(not s and t_stop < ts < t1 for ts, s in trans), trans  # and stays stopped while silent
    again = next(ts for ts, s in trans if not s and ts >= t1)
    assert again <= t1 + 0.2
    ctl = m["realtime"]["controllers"]["robot3"]
    n = m["steps"]
    silent_steps = round((t1 - t0) / FAULT_DT)
    assert n - silent_steps - 10 <= ctl["commands_sent"] <= n - silent_steps + 1  # nothing computed while silent
    assert m["faults"]["controllers"]["robot3"]["filter_restarts"] >= 1  # the gap restarts its filter
    assert any(e["text"].startswith("controller:robot3: controller restarts after") for e in ev)


def test_the_trace_and_pos_rms_follow_the_reference_robot3_tracked_after_its_silence(faulty_run):
    """robot3 comes back from its silence and its controller may delay its reference (re-entry: it does
    when the robot stands where the delayed reference puts it deeper inside its barriers, which the
    wall clock decides here; in some runs of this fixture it does, in others not). A re-entry follows
    any gap, so on a loaded machine steps the controller missed before the silence can bring one too
    (measured in CI: re-entries at 0.305 and 0.435 s, none after the silence). Either way the run's
    trace holds the reference robot3 tracked, the trajectory at t - delay as the test evaluates it
    (delay 0 before the first re-entry, the run's total delay after the last one), and pos_rms is
    against it, as in lockstep. The merge's own rule is pinned without timing in
    tests/test_controller_record.py."""
    from wmr_cosim.cosim.records.trace import Trace
    from wmr_cosim.cosim.scenario import load_scenario

    m, out = faulty_run["m"], faulty_run["out"]
    delay = m["faults"]["controllers"]["robot3"]["reference_delay_s"]
    re_entries = [e["t"] for e in m["faults"]["events"]
                  if e["text"].startswith("controller:robot3: re-entry: reference delayed by")]
    assert (delay > 0) == bool(re_entries), (delay, re_entries)
    sc = load_scenario(out / "scenario.resolved.toml")
    traj = sc.robots[2].make_trajectory()
    tr = Trace.load_npz(out / "trace.npz").truncated()
    t = tr.t
    ref = lambda ts: np.array([traj.position(v) for v in ts]).T  # noqa: E731
    before = t < min([SILENT[0], *re_entries])
    after = t >= max([SILENT[1], *re_entries]) + sc.run.record_period
    assert after.sum() > 10 and (before.sum() > 10 or re_entries)
    np.testing.assert_allclose(np.stack([tr.xd[2, before], tr.yd[2, before]]), ref(t[before]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.stack([tr.xd[2, after], tr.yd[2, after]]), ref(t[after] - delay), rtol=0, atol=1e-9)
    sel = t >= t[-1] - 0.1 * m["steps"] * sc.run.dt
    assert sel.sum() > 10 and np.all(after[sel])  # the pos_rms window lies after the silence and any re-entry
    want = ref(t[sel] - delay)
    pos = np.sqrt(np.mean((tr.x[2, sel] - want[0]) ** 2 + (tr.y[2, sel] - want[1]) ** 2))
    assert m["robots"]["robot3"]["pos_rms_m"] == pytest.approx(pos, rel=1e-6)


def test_realtime_faults_decide_as_the_lockstep_manipulator_and_delay_in_wall_time():
    """`RealtimeFaults` is lockstep's `FaultInjector` in front of a real bus: fed the same frames, one per
    step, it loses, duplicates and corrupts the same ones as the injector does in lockstep order (each
    frame delivered before the next is sent); a delay of d steps holds a frame d * dt of (here a fake)
    wall clock; a reordered frame goes out after the next of its ID."""
    from wmr_cosim.cosim.faults import FaultConfig, KindRates, KindSteps
    from oracles.faults import FaultInjector
    from wmr_cosim.cosim.hil.faults import RealtimeFaults

    dt, names = 0.005, ["robot1", "robot2", "robot3"]
    cfg = FaultConfig(loss=KindRates(command=0.2), duplicate=KindRates(command=0.2), bitflip=KindRates(command=0.2))
    frames = [CAT.encode_command(0, k, 0.01 * k, -0.01 * k) for k in range(400)]
    ref: list[bytes] = []
    queued: list = []
    inj = FaultInjector(cfg, seed=7, dt=dt, names=names, catalog=CAT, enqueue=lambda fid, nb, t, item: queued.append(item),
                        weight_shape=(4, 2), event=lambda *a: None, set_offline=lambda *a: None, stream=(1,))
    for k, msg in enumerate(frames):
        inj.begin_step(k)
        inj.send(0, msg, k * inj.dt_ns)
        while queued:
            out = inj.deliver(*queued.pop(0), k, k * inj.dt_ns)
            if out is not None:
                ref.append(bytes(out.data))
    now = [0.0]

    def realtime(stream: tuple[int, ...]) -> tuple[list[bytes], dict]:
        sent: list[bytes] = []
        rtf = RealtimeFaults(cfg, seed=7, dt=dt, names=names, catalog=CAT, weight_shape=(4, 2),
                             event=lambda *a: None, set_offline=lambda *a: None,
                             transmit=lambda m: sent.append(bytes(m.data)), stream=stream, clock=lambda: now[0])
        for k, msg in enumerate(frames):
            now[0] = k * dt
            rtf.step(k)
            rtf.send(0, msg)
        return sent, rtf.report()

    got, c = realtime((1,))
    assert got == ref
    assert c["lost"]["command"] > 40 and c["duplicated"]["command"] > 40 and c["corrupted"]["command"] > 40
    assert len(got) == 400 + c["duplicated"]["command"] - c["lost"]["command"]
    assert realtime((2,))[0] != got  # another stream (another process) draws apart

    # delays: a command 3 steps late, in wall time
    out: list[tuple[float, int]] = []
    rtd = RealtimeFaults(FaultConfig(delay_steps=KindSteps(command=3)), seed=0, dt=dt, names=names, catalog=CAT,
                         weight_shape=(4, 2), event=lambda *a: None, set_offline=lambda *a: None,
                         transmit=lambda m: out.append((now[0], CAT.decode(m).fields["step"])), clock=lambda: now[0])
    now[0] = 1.0
    rtd.step(0)
    rtd.send(0, CAT.encode_command(0, 0, 0.0, 0.0))
    for i in range(1, 80):
        now[0] = 1.0 + i * dt / 10
        if rtd.pending:
            assert rtd.wait(now[0], 1.0) == pytest.approx(max(0.0, 1.0 + 3 * dt - now[0]), abs=1e-9)
        rtd.release()
    assert out == [(pytest.approx(1.0 + 3 * dt, abs=dt / 10 + 1e-12), 0)]
    assert rtd.report()["delayed"] == {"command": 1}

    # reordering: a held frame goes after the next of its ID
    seq: list[int] = []
    rto = RealtimeFaults(FaultConfig(reorder=KindRates(command=1.0)), seed=0, dt=dt, names=names, catalog=CAT,
                         weight_shape=(4, 2), event=lambda *a: None, set_offline=lambda *a: None,
                         transmit=lambda m: seq.append(CAT.decode(m).fields["step"]), clock=lambda: now[0])
    for k in range(6):
        now[0] = 2.0 + k * dt
        rto.step(k)
        rto.send(0, CAT.encode_command(0, k, 0.0, 0.0))
    assert seq == [1, 0, 3, 2, 5, 4]


def _refused_before_the_steps(tmp_path, monkeypatch, robot2_cmd) -> str:
    """`run --realtime` with robot2's controller command replaced by `robot2_cmd(cmd)`: exit 3 with one
    line (returned), no run directory, no stage, no controller process left."""
    from conftest import run_cli
    from wmr_cosim.cosim.hil import realtime

    start = realtime._Controllers.start

    def start_with_robot2_replaced(self):
        self.cmds[1] = robot2_cmd(self.cmds[1])
        start(self)

    monkeypatch.setattr(realtime._Controllers, "start", start_with_robot2_replaced)
    scenario = _scenario(tmp_path, "scenario.toml", dt=FAULT_DT, duration=1.0)
    out = tmp_path / "run"
    rc, _, err = run_cli(["run", str(scenario), "--realtime", "--out", str(out), "--quiet"])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 3 and len(lines) == 1, lines
    assert not out.exists() and not list(tmp_path.glob(".run.*"))
    _no_leftovers(str(tmp_path))  # (the controllers ran on the stage's resolved scenario, in tmp_path)
    return lines[0]


def test_a_controller_dying_before_the_steps_is_one_line_exit_3_and_nothing_written(tmp_path, monkeypatch):
    """`run --realtime` whose robot2 controller process is killed (SIGKILL) before the steps begin: one line
    naming the robot and the signal, exit 3 (the run's environment, as a lost bus), no run directory, no
    stage, no controller process left."""
    line = _refused_before_the_steps(tmp_path, monkeypatch, lambda cmd: [
        sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    assert line == ("wmr-cosim: error: controller process of robot2 failed before the run: killed by SIGKILL; "
                    "nothing written")


def test_a_run_refused_before_the_steps_stops_its_controllers_before_it_removes_its_stage(tmp_path, monkeypatch):
    """The stage goes only after every controller has ended: robot2's process dies before the steps
    while robot1's writes into its scratch in the stage until it is stopped (as a controller writes
    its files there on its way out). Removing the stage first left it behind (CI at 29fb43c)."""
    writer = tmp_path / "writer.py"
    writer.write_text(
        "import os, pathlib, signal, sys\n"
        "scratch = pathlib.Path(sys.argv[sys.argv.index('--stats') + 1]).parent\n"
        "signal.signal(signal.SIGTERM, lambda *_: os._exit(0))\n"
        "i = 0\n"
        "while True:\n"
        "    scratch.mkdir(parents=True, exist_ok=True)\n"
        "    (scratch / f'late{i % 64}').write_bytes(b'x')\n"
        "    i += 1\n")
    from wmr_cosim.cosim.hil import realtime

    start = realtime._Controllers.start

    def start_with_robot1_writing(self):
        self.cmds[0] = [sys.executable, str(writer)] + self.cmds[0][1:]
        start(self)

    monkeypatch.setattr(realtime._Controllers, "start", start_with_robot1_writing)
    line = _refused_before_the_steps(tmp_path, monkeypatch, lambda cmd: [
        sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    assert "controller process of robot2 failed before the run: killed by SIGKILL" in line


def test_a_controller_process_that_cannot_start_is_one_line_exit_3_and_nothing_written(tmp_path, monkeypatch):
    """robot2's controller cannot be started (its interpreter not executable for this user, as for a
    user without access to the venv's Python): one line naming the robot and the OS's reason, exit 3,
    no run directory, no stage, and robot1's controller, already started, is not left running."""
    noexec = tmp_path / "python-not-executable"
    noexec.write_text("#!/bin/sh\n")
    noexec.chmod(0o644)
    line = _refused_before_the_steps(tmp_path, monkeypatch, lambda cmd: [str(noexec)] + cmd[1:])
    assert line == (f"wmr-cosim: error: controller process of robot2 cannot start: {noexec}: Permission denied; "
                    "nothing written")
