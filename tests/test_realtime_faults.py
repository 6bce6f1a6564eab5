"""Real-time process faults with real processes (issue 9 items 1, 3 and 12).

`wmr-cosim plant` and one `wmr-cosim controller` per robot as OS processes on a
python-can-remote relay on 127.0.0.1 (a free port); the test process is one more client
that injects frames. At dt = 10 ms and 1-3 s simulated, so that a loaded 2-core machine
keeps the steps; the tests assert what the processes do (exit codes, one-line errors,
run-directory contents, events, counters), never latency. The killed controller (item 2)
is in tests/test_realtime.py (`test_a_controller_killed_mid_run_...`), with an oversized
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
    from wmr_cosim.cosim.handshake import handshake_digest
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
