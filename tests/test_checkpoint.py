"""Checkpoint and resume (cosim.checkpoint): atomic files, bit-identical continuation, one-line errors.

The main test kills a `wmr-cosim run --checkpoint-every 1` with SIGKILL once a checkpoint
exists, resumes it with `wmr-cosim resume DIR`, and compares everything the run leaves
(final FMU outputs and states, weights, beta, trace, orbits, knowledge, metrics except
wall time, bus.log) with an uninterrupted run of the same scenario.
"""
from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import wmr_cosim.cosim.step.lockstep as master
from wmr_cosim.cosim.checkpoint import CheckpointError, read_pointer
from wmr_cosim.cosim.run import fit_window, resume_run, run_scenario
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
FAULTS = {"faults.loss.sensor": 0.05, "faults.loss.command": 0.05, "faults.loss.weight": 0.1,
          "faults.weight_parity": 0.5, "faults.delay_random_steps.weight": 2, "faults.duplicate.weight": 0.05,
          "faults.reorder.weight": 0.05, "faults.reorder.sensor": 0.02, "faults.bitflip.weight": 0.01,
          "faults.bitflip.command": 0.01,
          "faults.silent": [{"node": "controller:2", "start": 1.0, "stop": 2.5}, {"node": "plant:3", "start": 1.9, "stop": 2.2}],
          "faults.babble": {"id": 0x100, "rate_hz": 3000, "start": 1.8, "stop": 3.5},
          "faults.foreign_weights": [{"robot": 5, "period": 0.7}, {"robot": 1, "kind": "stale", "period": 0.9},
                                     {"robot": 3, "kind": "nonfinite", "period": 1.1}]}
NPZ_FILES = ("final_state.npz", "trace.npz", "orbits.npz", "knowledge.npz")


def _scenario(duration, **over):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration))
    return sc.with_overrides(over) if over else sc


def _text_logs(path: Path) -> dict:
    """The recording's text logs (weight exchanges, deadline misses, events): entity -> [(t, text)]."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict = {}
    for ch in RrdReader(path).stream().filter(content=["+ /bus/**", "+ /events"]).to_chunks():
        rb = ch.to_record_batch()
        if ch.is_static or "TextLog:text" not in rb.schema.names:
            continue
        t = rb.column(rb.schema.names.index("sim_time")).cast(pa.int64()).to_pylist()
        out.setdefault(ch.entity_path, []).extend(zip(t, rb.column(rb.schema.names.index("TextLog:text")).to_pylist()))
    return {k: sorted(v) for k, v in out.items()}


def assert_same_run(a: Path, b: Path, *, log_bytes: bool = False) -> None:
    """Same results; the default bus.log.gz holds the same text (and, with `log_bytes`, for two
    runs checkpointed at the same steps, the same bytes: checkpoints end gzip members)."""
    for name in NPZ_FILES:
        with np.load(a / name, allow_pickle=False) as za, np.load(b / name, allow_pickle=False) as zb:
            assert set(za.files) == set(zb.files), name
            for k in za.files:
                x, y = za[k], zb[k]
                assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (name, k)
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for m in (ma, mb):
        m.pop("wall_s")
        m.pop("rtf")
    assert ma == mb
    la, lb = (a / "bus.log.gz").read_bytes(), (b / "bus.log.gz").read_bytes()
    assert gzip.decompress(la) == gzip.decompress(lb)
    assert la == lb or not log_bytes
    assert (a / "scenario.resolved.toml").read_text() == (b / "scenario.resolved.toml").read_text()
    assert _text_logs(a / "trace.rrd") == _text_logs(b / "trace.rrd")  # events and their episodes too


class Killed(Exception):
    pass


def _run_until_killed(monkeypatch, sc, out: Path, stop_step: int, every: float) -> None:
    """run_scenario with checkpoints, 'killed' (an exception) at stop_step, after the last checkpoint."""
    orig = master.Cosimulation.run

    def run(self, until_step=None, *, checkpoint=None):
        orig(self, until_step=stop_step, checkpoint=checkpoint)
        raise Killed

    monkeypatch.setattr(master.Cosimulation, "run", run)
    with pytest.raises(Killed):
        run_scenario(sc, out, checkpoint_every=every)
    monkeypatch.setattr(master.Cosimulation, "run", orig)


@pytest.mark.parametrize("over", [{}, FAULTS], ids=["fault-free", "every-fault"])
def test_resume_is_bit_identical_in_process(tmp_path, monkeypatch, over):
    sc = _scenario(4.0, **over)
    run_scenario(sc, tmp_path / "a", checkpoint_every=0.5)  # uninterrupted, checkpointed at the same steps
    _run_until_killed(monkeypatch, sc, tmp_path / "b", stop_step=1117, every=0.5)
    ckdir, ptr = read_pointer(tmp_path / "b")
    assert ptr["step"] == 1000  # checkpoints at 250, 500, ... steps; the last before 1117
    assert sorted(p.name for p in ckdir.glob("state-*.npz")) == ["state-000000001000.npz"]
    assert not (tmp_path / "b" / "metrics.json").exists()
    sc2, m = resume_run(tmp_path / "b")
    assert sc2 == sc
    assert not (tmp_path / "b" / "checkpoint").exists()
    assert_same_run(tmp_path / "a", tmp_path / "b", log_bytes=True)
    if over:  # the faults really were active across the checkpoint
        inj = m["faults"]["injected"]
        assert inj["lost"]["sensor"] > 0 and inj["babble_frames"]["0x100"] > 0 and inj["reordered"]


def test_checkpoint_writes_are_atomic(tmp_path, monkeypatch):
    """A crash while writing a checkpoint leaves the previous one intact and no temporary files."""
    sc = _scenario(2.0)
    calls = {"n": 0}
    real_savez = np.savez

    def savez(fh, **arrays):
        calls["n"] += 1
        if calls["n"] == 3:  # the third checkpoint dies half-way through writing its state
            fh.write(b"PK\x03\x04 half a zip")
            raise Killed
        return real_savez(fh, **arrays)

    monkeypatch.setattr(np, "savez", savez)
    with pytest.raises(Killed):
        run_scenario(sc, tmp_path / "run", checkpoint_every=0.5)
    monkeypatch.setattr(np, "savez", real_savez)
    ckdir, ptr = read_pointer(tmp_path / "run")
    assert ptr["step"] == 500
    assert sorted(p.name for p in ckdir.iterdir()) == ["bus.log.gz", "checkpoint.json", "lock", "scenario.resolved.toml",
                                                        "state-000000000500.npz"]
    resume_run(tmp_path / "run")
    run_scenario(sc, tmp_path / "ref")
    assert_same_run(tmp_path / "ref", tmp_path / "run")


def test_resume_refuses_what_is_not_a_usable_checkpoint(tmp_path, monkeypatch):
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        resume_run(tmp_path)
    with pytest.raises(CheckpointError, match="no such run directory"):
        resume_run(tmp_path / "nope")
    sc = _scenario(1.0)
    _run_until_killed(monkeypatch, sc, tmp_path / "run", stop_step=300, every=0.4)
    ckdir, ptr = read_pointer(tmp_path / "run")
    pointer = ckdir / "checkpoint.json"
    good = pointer.read_text()
    state = ckdir / ptr["state"]
    cases = [
        ("{not json", "not a readable checkpoint pointer"),
        (json.dumps({**ptr, "format": "other"}), "not a wmr-cosim checkpoint"),
        (json.dumps({**ptr, "version": 99}), "unsupported checkpoint version"),
        (json.dumps({**ptr, "state": "../../etc/passwd"}), "must be a file name"),
        (json.dumps({**ptr, "step": "200"}), "wrong type"),
        (json.dumps({**ptr, "state_sha256": "0" * 64}), "checksum mismatch"),
    ]
    for text, fragment in cases:
        pointer.write_text(text)
        with pytest.raises(CheckpointError, match=fragment) as ei:
            resume_run(tmp_path / "run")
        assert "\n" not in str(ei.value)
    # a pickle where the state should be: refused before anything is unpickled
    import hashlib
    import pickle

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))

    backup = state.read_bytes()
    state.write_bytes(pickle.dumps(Evil()))
    pointer.write_text(json.dumps({**ptr, "state_sha256": hashlib.sha256(state.read_bytes()).hexdigest()}))
    with pytest.raises(CheckpointError, match="not an npz archive"):
        resume_run(tmp_path / "run")
    assert not marker.exists()
    # an npz holding an object array (a pickle inside the zip)
    with open(state, "wb") as fh:
        np.savez(fh, __state_json__=np.frombuffer(b"{}", np.uint8), a0=np.array([Evil()], dtype=object))
    pointer.write_text(json.dumps({**ptr, "state_sha256": hashlib.sha256(state.read_bytes()).hexdigest()}))
    with pytest.raises(CheckpointError, match="unreadable checkpoint state"):
        resume_run(tmp_path / "run")
    assert not marker.exists()
    # intact again: resumes
    state.write_bytes(backup)
    pointer.write_text(good)
    resume_run(tmp_path / "run")
    assert (tmp_path / "run" / "metrics.json").exists()


def test_a_checkpointed_run_takes_the_lock(tmp_path, monkeypatch):
    import fcntl

    sc = _scenario(1.0)
    _run_until_killed(monkeypatch, sc, tmp_path / "run", stop_step=300, every=0.4)
    with open(tmp_path / "run" / "checkpoint" / "lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(CheckpointError, match="another process"):
            resume_run(tmp_path / "run")


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wmr_cosim.cosim.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)


def test_sigkill_mid_run_then_resume_is_bit_identical_to_an_uninterrupted_run(tmp_path):
    faults = ["--fault", "loss.sensor=0.05", "--fault", "loss.weight=0.1", "--fault", "weight_parity=0.5",
              "--fault", "bitflip.weight=0.01", "--fault", 'silent=[{node="controller:2", start=3.0, stop=4.0}]']
    common = [str(COOP), "--duration", "12", "--quiet", *faults]
    ref = _cli("run", *common, "--out", str(tmp_path / "ref"))  # runs alongside the one to be killed
    victim = _cli("run", *common, "--out", str(tmp_path / "run"), "--checkpoint-every", "1")
    pointer = tmp_path / "run" / "checkpoint" / "checkpoint.json"
    deadline = time.monotonic() + 120
    step = 0
    while time.monotonic() < deadline and victim.poll() is None:
        if pointer.exists():
            try:
                step = json.loads(pointer.read_text())["step"]
            except (OSError, ValueError, KeyError):
                step = 0
            if step >= 2500:  # 5 s of 12 simulated, after the silence, in the middle of the run
                break
        time.sleep(0.02)
    assert victim.poll() is None, "the run ended before it could be killed"
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL
    assert not (tmp_path / "run" / "metrics.json").exists() and not (tmp_path / "run" / "trace.rrd").exists()
    killed_at = json.loads(pointer.read_text())["step"]
    assert 2500 <= killed_at < 6000
    res = _cli("resume", str(tmp_path / "run"), "--quiet")
    out, err = res.communicate(timeout=300)
    assert res.returncode == 0, err
    assert "(resumed)" in out
    out, err = ref.communicate(timeout=300)
    assert ref.returncode == 0, err
    assert not (tmp_path / "run" / "checkpoint").exists()
    assert_same_run(tmp_path / "ref", tmp_path / "run")
    print(f"killed after the checkpoint at step {killed_at} (t = {killed_at * 0.002:g} s); resumed run identical")


def _read_state(ckdir: Path) -> dict:
    from wmr_cosim.cosim.checkpoint import load_state_file

    return load_state_file(ckdir, json.loads((ckdir / "checkpoint.json").read_text()))


def _state_at(scenario_toml: str, k: int, ckdir: str) -> dict:
    """The checkpoint a run of the scenario file writes at step k, as resume reads it back."""
    from wmr_cosim.cosim.checkpoint import Checkpointer

    Path(ckdir).mkdir(exist_ok=True)
    cp = Checkpointer(Path(ckdir), k, "-", None)
    with master.Cosimulation(load_scenario(scenario_toml)) as sim:
        sim.run(until_step=k + 1, checkpoint=cp)
    return _read_state(Path(ckdir))


def _leaves(obj, path=""):
    if isinstance(obj, dict):
        for key, v in obj.items():
            yield from _leaves(v, f"{path}.{key}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, obj


def test_a_checkpoint_holds_nothing_of_the_process_that_wrote_it(tmp_path):
    """The state another process saves at step k is, value for value, the state this process
    computes for step k: nothing process-local (an address, a handle) is in a checkpoint, where
    the resuming process would use it (the library CRC-32's address in the weight senders' and
    receivers' configuration was: a segfault or wrong CRCs after `resume` in a new process)."""
    sc = _scenario(1.0, **{**FAULTS, "faults.silent": [{"node": "controller:2", "start": 0.3, "stop": 0.6}]})
    toml = tmp_path / "scenario.toml"
    sc.dump_resolved(toml)
    code = (f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); from test_checkpoint import _state_at; "
            f"_state_at({str(toml)!r}, 400, {str(tmp_path / 'other')!r})")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    other = dict(_leaves(_read_state(tmp_path / "other")))
    here = dict(_leaves(_state_at(str(toml), 400, str(tmp_path / "here"))))
    assert other.keys() == here.keys()
    assert len(here) > 100 and here[".k"] == 400
    differ = []
    for key, a in here.items():
        b = other[key]
        if isinstance(a, np.ndarray):
            same = a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        else:
            same = a == b
        if not same and key != ".wall_s":
            differ.append(key)
    assert differ == []
    assert here[".nodes.WR.fcounts"].any()  # (parity rebuilt lost frames: the CRC of rebuilt arrays was used)


def test_cli_checkpoint_errors_are_one_line(tmp_path):
    cases = [
        (["resume", str(tmp_path)], "no checkpoint to resume"),
        (["run", str(COOP), "--out", str(tmp_path / "x"), "--checkpoint-every", "-1"], "--checkpoint-every"),
        (["run", str(COOP), "--out", str(tmp_path / "x"), "--checkpoint-every", "1", "--realtime"],
         "--checkpoint-every: not available in real-time mode"),
    ]
    for args, fragment in cases:
        p = _cli(*args)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 2, (args, err)
        assert err.count("\n") == 1 and fragment in err and "Traceback" not in err, err
    assert not (tmp_path / "x").exists()


def test_non_candump_logs_cannot_be_checkpointed(tmp_path):
    sc = _scenario(0.5, **{"bus.log": "bus.asc"})
    with pytest.raises(CheckpointError, match="candump"):
        run_scenario(sc, tmp_path / "run", checkpoint_every=0.1)


# ------------------------------------------------------------------------------------------
# resume at state boundaries: a checkpoint taken while something is half-way through

BOUNDARY = {"run.knowledge_window": [2.0, 3.0], "faults.loss.weight": 0.05, "faults.weight_parity": 0.5,
            "faults.silent": [{"node": "controller:2", "start": 1.0, "stop": 1.6}],
            "faults.babble": {"id": 0x100, "rate_hz": 3000, "start": 2.2, "stop": 2.6}}


def _weights_queued(sim) -> int:
    """Weight frames queued in the bus model or on the wire."""
    ids = sim.sched.queued_ids()
    assert len(ids) == sim.sched.pending()
    wids = {sim.cat.frame_id("weight", r) for r in range(sim.R)}
    return sum(1 for fid in ids if fid in wids)


@pytest.fixture(scope="module")
def boundary_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("boundary") / "ref"
    run_scenario(_scenario(3.0, **BOUNDARY), out)
    return out  # read only


@pytest.mark.parametrize("case, every, stop, holds", [
    # checkpoint at step 1010: a 135-frame weight exchange queued in the bus model, inside the knowledge window
    ("weights-in-flight-in-knowledge-window", 1.01, 1050,
     lambda sim: _weights_queued(sim) > 0 and all(n.acc.count > 0 for n in sim.nodes)),
    # checkpoint at step 606: controller 2 silent since 1.0 s, its robot in the watchdog's safe stop
    ("safe-stop-during-an-outage", 1.212, 700, lambda sim: sim.bridge.safe[1] and sim.faults.offline[("controller", 1)]),
    # checkpoint at step 1111: a babbling node's frame pending in the bus model, weight loss and parity active
    ("babbling-node-active", 2.222, 1150, lambda sim: any(b["pending"] for b in sim.faults.babblers)),
])
def test_resume_at_state_boundaries_is_bit_identical(tmp_path, monkeypatch, boundary_reference, case, every, stop,
                                                     holds):
    import wmr_cosim.cosim.checkpoint as ck

    seen = []
    real = ck.save_checkpoint

    def save(sim, *args, **kw):
        seen.append((sim.k, bool(holds(sim))))
        return real(sim, *args, **kw)

    monkeypatch.setattr(ck, "save_checkpoint", save)
    sc = _scenario(3.0, **BOUNDARY)
    _run_until_killed(monkeypatch, sc, tmp_path / "run", stop_step=stop, every=every)
    k_last, held = seen[-1]
    assert held, (case, seen)  # the checkpoint really fell on the boundary
    assert read_pointer(tmp_path / "run")[1]["step"] == k_last
    resume_run(tmp_path / "run")
    assert_same_run(boundary_reference, tmp_path / "run")
