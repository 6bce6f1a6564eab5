"""The SocketCAN demo's parts that need no SocketCAN: its summary (examples/vcan/summary.py) on a
capture made here, and its script's checks of what it is given (examples/vcan/run.sh, before it
touches an interface). The whole script on vcan0 runs in the guest (tests/test_socketcan.py).

Expectations from outside the code under test: the frames of a lockstep run's bus log, read by
this test through the DBC with cantools, and an END frame this test encodes with cantools.
"""
from __future__ import annotations

import gzip
import json
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cantools
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "vcan"
DBC = ROOT / "bus" / "wmr.dbc"
BIN = Path(sys.executable).parent
WMR = [str(BIN / "wmr-cosim")] if (BIN / "wmr-cosim").exists() else [sys.executable, "-m", "wmr_cosim.cosim.cli"]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """The demo's scenario run in lockstep on a modelled bus (the frames the demo puts on vcan0,
    bar the real-time-only END), laid out as the script leaves its directory."""
    d = tmp_path_factory.mktemp("demo")
    text = (DEMO / "scenario.toml").read_text()
    assert 'url = "socketcan://vcan0"' in text
    (d / "scenario.toml").write_text(text.replace('url = "socketcan://vcan0"', 'url = "virtual://demo"'))
    p = subprocess.run(WMR + ["run", str(d / "scenario.toml"), "--out", str(d / "run"), "--duration", "0.6", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = gzip.decompress((d / "run" / "bus.log.gz").read_bytes()).decode().splitlines()
    steps = json.loads((d / "run" / "metrics.json").read_text())["steps"]
    return {"dir": d, "lines": lines, "steps": steps}


def _end_line(steps: int) -> str:
    db = cantools.database.load_file(str(DBC))
    end = db.get_message_by_name("END")
    data = end.encode({"steps": steps, "reason": "complete", "digest": 0x123456})
    return f"(946684801.000000) vcan0 {end.frame_id:03X}##1{data.hex().upper()}"


def _summary(d: Path, lines: list[str], capsys) -> subprocess.CompletedProcess:
    """summary.py on `lines` as d/candump.log: its main() in this process, as the script calls it
    (python summary.py DIR), its exit code and what it printed."""
    import importlib.util

    (d / "candump.log").write_text("\n".join(lines) + "\n")
    spec = importlib.util.spec_from_file_location("vcan_demo_summary", DEMO / "summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    capsys.readouterr()
    rc = mod.main([str(d)])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["summary.py", str(d)], rc, out.out, out.err)


def _kinds(lines: list[str]) -> Counter:
    """Frames per message kind (SYNC, CMD, ...), read here through the DBC with cantools."""
    db = cantools.database.load_file(str(DBC))
    out = Counter()
    for line in lines:
        fid, _, rest = line.split()[2].partition("##")
        msg = db.get_message_by_frame_id(int(fid, 16))
        msg.decode(bytes.fromhex(rest[1:]))
        out[msg.name.split("_")[0]] += 1
    return out


def test_the_summary_of_a_clean_capture_counts_every_kind_and_exits_0(capture, capsys):
    lines = capture["lines"] + [_end_line(capture["steps"])]
    p = _summary(capture["dir"], lines, capsys)
    assert p.returncode == 0, p.stdout + p.stderr
    kinds = _kinds(lines)
    assert kinds["SYNC"] == capture["steps"] and kinds["END"] == 1
    for kind, n in kinds.items():
        assert re.search(rf"^  {kind}\s+{n}\b", p.stdout, re.M), (kind, n, p.stdout)
    assert f"candump.log: {len(lines)} frames" in p.stdout
    assert f"END: the plant side ended the run after {capture['steps']} steps (complete)" in p.stdout
    assert "not decoded" not in p.stdout


def test_foreign_and_malformed_frames_are_counted_by_reason_and_fail_the_summary(capture, capsys):
    db = cantools.database.load_file(str(DBC))
    sens = db.get_message_by_name("SENS_00")
    foreign = [
        "(946684800.5) vcan0 7F0##1" + "00" * 64,  # no message of the DBC
        f"(946684800.5) vcan0 {sens.frame_id:08X}##1" + "00" * sens.length,  # the sensor's number, as an extended ID
        f"(946684800.5) vcan0 {sens.frame_id:03X}##1" + "00" * 8,  # the sensor's ID, too short to decode
        f"(946684800.5) vcan0 {sens.frame_id:03X}#R",  # remote frames carry no data: skipped
    ]
    lines = capture["lines"] + foreign + [_end_line(capture["steps"])]
    p = _summary(capture["dir"], lines, capsys)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "  not decoded: unknown ID: 2\n" in p.stdout and "  not decoded: SENS_00: does not decode: 1\n" in p.stdout
    assert f"candump.log: {len(lines) - 1} frames" in p.stdout  # the remote frame is not one of them
    kinds = _kinds(capture["lines"])
    assert re.search(rf"^  SENS\s+{kinds['SENS']}\b", p.stdout, re.M), p.stdout


def test_a_capture_without_the_end_frame_fails_the_summary(capture, capsys):
    p = _summary(capture["dir"], capture["lines"], capsys)
    assert p.returncode == 1 and "no END frame" in p.stdout, p.stdout


@pytest.mark.parametrize("env, scenario, says", [
    ({"CONTROLLERS": "4"}, None, "CONTROLLERS: robot 4 is not in"),
    ({"CONTROLLERS": "1 x"}, None, "CONTROLLERS: 'x' is not a robot number (1 to 3)"),
    ({"CONTROLLERS": "2 2"}, None, "CONTROLLERS: robot 2 twice"),
    ({"SCENARIO": "no-such.toml"}, None, "scenario no-such.toml not found"),
    # no [[robots]]: the loader's default, the paper's three robots, as every process reads it
    ({"CONTROLLERS": "4"}, '[run]\nduration = 1.0\n', "(1 to 3)"),
    ({}, '[run]\nduration = -1.0\n', "run.duration"),  # the scenario's own one-line error
])
def test_the_script_refuses_what_it_cannot_run_with_one_line_and_exit_2(tmp_path, env, scenario, says):
    if scenario is not None:
        (tmp_path / "s.toml").write_text(scenario)
        env = dict(env, SCENARIO=str(tmp_path / "s.toml"))
    if len(WMR) == 1:  # this interpreter's wmr-cosim (else the script's default, the checkout's .venv)
        env = dict(env, WMR_COSIM=WMR[0], WMR_PYTHON=sys.executable)
    p = subprocess.run([str(DEMO / "run.sh")], env=dict(os.environ, OUT=str(tmp_path / "out"), **env),
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 2, p.stdout + p.stderr
    assert p.stderr.count("\n") == 1 and says in p.stderr, p.stderr
    assert not (tmp_path / "out").exists()  # nothing started, nothing written
