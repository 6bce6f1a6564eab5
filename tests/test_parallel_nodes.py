"""Parallel nodes (`cosim.step.parallel`): the controller steps on a second thread give, bit for
bit, what the serial step gives (bus logs in text and gzip bytes, trace arrays, weights, FMU
outputs, counters, weight-exchange logs, rejects, bridge report, events, bus statistics).

The cases take the paths the parallel step changes: frames of a posted answer delivered before
their data exist (the log's record and the plant side's held frames filled in at the join), a
heartbeat with the command, weight exchanges answered serial, neighbours' weight frames to a
node whose answer is out, authenticated frames (the worker's own HMAC context), the 32-robot
ring on local buses, and frames of a foreign node with an unknown ID (the first node's reject
count, which the worker reads). A worker that never runs (the OS preempting it for the whole
run) has every answer taken back by the step's thread, with the same results. Runs that the
parallel step does not cover (injected faults) run serial, and `frame_lengths` (which nodes may
run in parallel: every command and heartbeat they can send encodes) is checked against the DBC
as cantools reads it.
"""
from __future__ import annotations

import gzip
import json
import subprocess
import sys

import can
import cantools
import numpy as np
import pytest

from test_compiled_lockstep import COOP, SCEN, _results, _scenario, assert_identical
from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.cosim.step import parallel
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.step.nodestate import F_U_LIMIT
from wmr_cosim.cosim.step.parallel import C_DONE, C_POSTED, C_TAKEN, frame_lengths
from wmr_cosim.cosim.step.system import serial_reason


def _run(sc, log, parallel_nodes: bool, inject=None) -> tuple[dict, np.ndarray]:
    sim = Cosimulation(sc, log_path=log, parallel_nodes=parallel_nodes)
    if inject is None:
        sim.run()
    else:
        for k, msgs in inject:
            sim.run(until_step=k)
            sim.inject(msgs)
        sim.run()
    ctl = sim.system.X.PN.ctl.copy()
    assert sim.system.parallel_nodes == parallel_nodes
    return _results(sim, sc, log), ctl


def _compare(tmp_path, sc, inject=None) -> np.ndarray:
    for d in ("serial", "parallel"):
        (tmp_path / d).mkdir(exist_ok=True)
    ref, _ = _run(sc, tmp_path / "serial" / "bus.log.gz", False, inject)
    got, ctl = _run(sc, tmp_path / "parallel" / "bus.log.gz", True, inject)
    assert_identical(ref, got)
    assert sum(len(x) for x in got["logs"]) > 0 and np.abs(got["W"]).max() > 0  # (not trivially equal)
    assert ctl[C_DONE] == ctl[C_POSTED] == ctl[C_TAKEN]
    return ctl


@pytest.mark.parametrize("path, duration, over", [
    (COOP, 0.6, {}),
    (SCEN / "paper-decentralized.toml", 0.3, {}),
    (SCEN / "paper-cooperative-frozen-beta.toml", 0.3, {}),
    (SCEN / "ring-32-local.toml", 0.2, {}),
    (COOP, 0.3, {"bus.weight_encoding": "float32", "bus.allow_overload": True}),  # weight frames spill over
], ids=["paper-cooperative", "paper-decentralized", "cooperative-frozen-beta", "ring-32-local", "float32"])
def test_parallel_nodes_are_bit_identical_to_the_serial_step(tmp_path, path, duration, over):
    sc = _scenario(path, duration, over)
    ctl = _compare(tmp_path, sc)
    # most answers went to the worker: one a step at least (the step posts one answer at a time)
    assert ctl[C_POSTED] >= 0.9 * sc.run.n_steps


def test_authenticated_frames_are_bit_identical(tmp_path):
    key = tmp_path / "wmr.key"
    key.write_text("00112233445566778899aabbccddeeff0123456789abcdeffedcba9876543210\n")
    key.chmod(0o600)
    sc = _scenario(COOP, 0.3, {"security.auth": True, "security.key_file": str(key), "security.mac_bytes": 6,
                               "bus.allow_overload": True})
    ctl = _compare(tmp_path, sc)
    assert ctl[C_POSTED] > 0


def test_foreign_frames_with_unknown_and_known_ids_are_bit_identical(tmp_path):
    sc = _scenario(COOP, 0.3)
    frames = [can.Message(arbitration_id=0x7F0, data=bytes(8), is_fd=True, is_extended_id=False),  # no DBC frame
              can.Message(arbitration_id=0x021, data=bytes(range(8)), is_fd=True, is_extended_id=False),  # CMD_01
              can.Message(arbitration_id=0x7F1, data=bytes(12), is_fd=True, is_extended_id=False, bitrate_switch=True)]
    inject = [(k, frames) for k in (3, 40, 41, 97)]
    _compare(tmp_path, sc, inject)


def test_a_worker_that_never_runs_has_every_answer_taken_back(tmp_path, monkeypatch):
    sc = _scenario(COOP, 0.3)
    (tmp_path / "serial").mkdir()
    (tmp_path / "alone").mkdir()
    ref, _ = _run(sc, tmp_path / "serial" / "bus.log.gz", False)
    monkeypatch.setattr(parallel.NodeWorker, "__enter__", lambda self: self)  # no worker thread at all
    got, ctl = _run(sc, tmp_path / "alone" / "bus.log.gz", True)
    assert_identical(ref, got)
    assert ctl[C_POSTED] >= 0.9 * sc.run.n_steps and ctl[C_DONE] == ctl[C_POSTED] == ctl[C_TAKEN]


def test_runs_with_injected_faults_run_serial(tmp_path):
    sc = _scenario(COOP, 0.2, {"faults.loss.sensor": 0.05})
    with Cosimulation(sc, parallel_nodes=True) as sim:
        assert not sim.system.parallel_nodes
        sim.run()
        assert sim.system.X.PN.ctl[C_POSTED] == 0
    assert serial_reason(sc).startswith("injected faults")
    assert serial_reason(_scenario(COOP, 0.2)) is None


def _cantools_lengths(db, robot: int, u_limit: float, k_last: int) -> tuple[int, int]:
    """(command, heartbeat) lengths if cantools encodes both ends of every range, else (0, 0)."""
    cmd = db.get_message_by_name(f"CMD_{robot:02d}")
    hb = db.get_message_by_name(f"HB_{robot:02d}")
    try:
        for k in (0, k_last):
            for uR in (-u_limit, u_limit):
                for uL in (-u_limit, u_limit):
                    vals = {s.name: 0 for s in cmd.signals}
                    vals.update({n: v for n, v in zip([s.name for s in cmd.signals if s.name.startswith("u_")],
                                                      (uR, uL))})
                    vals.update({s.name: k for s in cmd.signals if s.name == "step"})
                    cmd.encode(vals, scaling=True, strict=True)
            for state in (2, 3):
                for rej in (0, 65535):
                    vals = {s.name: 0 for s in hb.signals}
                    vals.update({s.name: k for s in hb.signals if s.name == "step"})
                    vals.update({s.name: state for s in hb.signals if s.name == "state"})
                    vals.update({s.name: rej for s in hb.signals if s.name == "rejects"})
                    hb.encode(vals, scaling=True, strict=True)
    except (cantools.database.EncodeError, ValueError, KeyError):
        return 0, 0
    return cmd.length, hb.length


@pytest.mark.parametrize("u_limit", [1.0, 12.0, 1e6])
@pytest.mark.parametrize("k_last", [10, 10**9])
def test_frame_lengths_agree_with_cantools(u_limit, k_last):
    sc = _scenario(COOP, 0.1)
    db = cantools.database.load_file(DBC_PATH)
    with Cosimulation(sc) as sim:
        ns = sim.system.ns
        lim = np.full(ns.Nd.iv.shape[0], u_limit)
        lens = np.zeros((ns.Nd.iv.shape[0], 2), np.int64)
        frame_lengths(sim.system.L, ns.KC, ns.Nd.iv, lim, np.int64(k_last), lens, np.zeros(128, np.uint8))
        assert ns.Nd.fv[0, F_U_LIMIT] > 0
    want = [_cantools_lengths(db, r, u_limit, k_last) for r in range(sc.n_robots)]
    assert [tuple(int(v) for v in row) for row in lens] == want


def _cli(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)


def test_cli_parallel_nodes_give_the_serial_run_directory(tmp_path):
    common = ["run", str(COOP), "--duration", "0.3", "--quiet"]
    a = _cli(tmp_path, *common, "--out", str(tmp_path / "serial"))
    b = _cli(tmp_path, *common, "--out", str(tmp_path / "parallel"), "--parallel-nodes")
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)
    assert b.stderr == ""  # (a fault-free run: no note)
    assert gzip.decompress((tmp_path / "serial" / "bus.log.gz").read_bytes()) == \
        gzip.decompress((tmp_path / "parallel" / "bus.log.gz").read_bytes())
    ma, mb = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("serial", "parallel"))
    for m in (ma, mb):
        m.pop("run", None)  # (wall-clock figures)
    assert ma["robots"] == mb["robots"]


def test_cli_parallel_nodes_refuse_real_time_and_note_a_faulted_run(tmp_path):
    p = _cli(tmp_path, "run", str(COOP), "--out", str(tmp_path / "rt"), "--realtime", "--parallel-nodes")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--parallel-nodes" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "rt").exists()
    p = _cli(tmp_path, "run", str(COOP), "--out", str(tmp_path / "lossy"), "--duration", "0.1", "--parallel-nodes",
             "--fault", "loss.sensor=0.05")
    assert p.returncode == 0, p.stderr
    assert "--parallel-nodes: this run's nodes answer on one thread: injected faults" in p.stderr
