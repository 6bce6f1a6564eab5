"""cosim/checkpoint.py in process, without a co-simulation (from mutation testing).

The state <-> (JSON, arrays) split, the files `save_checkpoint` writes for a stand-in system,
and every rule of `read_pointer` / `load_state_file`, each against the format the module
docstring describes (pointer fields, file names, sha256 of the state file, no pickle) and
hashlib as the independent checksum. test_checkpoint.py covers resuming real runs.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from wmr_cosim.cosim import checkpoint as ck
from wmr_cosim.cosim.checkpoint import (VERSION, CheckpointError, Checkpointer, load_state_file, read_pointer,
                                        save_checkpoint)
from wmr_cosim.errors import UserError


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Logger:
    def __init__(self, path: Path, content: bytes, last):
        self.file = open(path, "ab")
        self.file.write(content)  # not flushed yet: the checkpoint flushes it
        self.last_timestamp = last


class _Sim:
    def __init__(self, k, state, logger=None, n_steps=1000, dt=0.002):
        self.k, self._state, self.logger, self.n_steps, self.dt = k, state, logger, n_steps, dt

    def state(self):
        return self._state


STATE = {"k": np.int64(250), "u": np.arange(6.0).reshape(3, 2), "flags": [True, False, None],
         "name": "robot1", "x": np.float32(0.5), "n": 7, "f": 1.25,
         "frames": [b"\x01\x02", bytearray(b"\x03"), memoryview(b"\x04\x05\x06")],
         "nested": {"ids": np.array([16, 32], dtype=np.int16), "pair": (1, 2), "empty": {}}}


def _expected_join():
    return {"k": 250, "u": np.arange(6.0).reshape(3, 2), "flags": [True, False, None], "name": "robot1", "x": 0.5,
            "n": 7, "f": 1.25, "frames": [b"\x01\x02", b"\x03", b"\x04\x05\x06"],
            "nested": {"ids": np.array([16, 32], dtype=np.int16), "pair": [1, 2], "empty": {}}}


def _assert_same(a, b, path="s"):
    if isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b), path
    elif isinstance(b, dict):
        assert isinstance(a, dict) and list(a) == list(b), path
        for k in b:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def test_split_keeps_arrays_and_bytes_apart_and_join_restores_them():
    arrays = {}
    doc = ck._split(STATE, arrays)
    # the JSON part holds no array and no bytes; each one is a reference to its own entry
    text = json.dumps(doc)
    assert json.loads(text) == doc
    assert doc["u"] == {"$a": "a0"} and doc["frames"] == [{"$b": "a1"}, {"$b": "a2"}, {"$b": "a3"}]
    assert doc["nested"]["ids"] == {"$a": "a4"} and sorted(arrays) == ["a0", "a1", "a2", "a3", "a4"]
    assert doc["k"] == 250 and type(doc["k"]) is int and doc["x"] == 0.5 and type(doc["x"]) is float
    assert arrays["a3"].dtype == np.uint8 and arrays["a3"].tobytes() == b"\x04\x05\x06"
    _assert_same(ck._join(json.loads(text), arrays), _expected_join())


def test_join_only_replaces_single_key_references():
    arrays = {"a0": np.array([1, 2]), "a1": np.frombuffer(b"xy", np.uint8)}
    _assert_same(ck._join({"$a": "a0"}, arrays), np.array([1, 2]))
    assert ck._join({"$b": "a1"}, arrays) == b"xy"
    # a dict with more than the reference key is an ordinary dict
    out = ck._join({"$a": "a0", "more": 1}, arrays)
    assert out == {"$a": "a0", "more": 1}
    out = ck._join({"$b": "a1", "more": [2]}, arrays)
    assert out == {"$b": "a1", "more": [2]}
    assert ck._join([{"$a": "a0"}, 3, "s", None], arrays)[1:] == [3, "s", None]


@pytest.mark.parametrize("bad, fragment", [
    ({"w": [1, np.array([object()], dtype=object)]}, r"s\.w\[1\]: object arrays"),
    ({"d": {3: 1}}, r"s\.d: non-string key 3"),
    ({"d": {"$a": 1}}, r"s\.d: reserved key '\$a'"),
    ({"q": [0, {1, 2}]}, r"s\.q\[1\]: cannot checkpoint a set"),
    ({"c": 1j}, r"s\.c: cannot checkpoint a complex"),
])
def test_split_refuses_what_json_and_npz_cannot_hold(bad, fragment):
    with pytest.raises(TypeError, match=fragment):
        ck._split(bad, {})


def test_save_checkpoint_writes_the_state_and_a_pointer(tmp_path):
    ckdir = tmp_path / "checkpoint"
    log = tmp_path / "bus.log"
    sim = _Sim(250, STATE, _Logger(log, b"(0.000000) can0 010#00000000\n", 0.498), n_steps=1000, dt=0.002)
    path = save_checkpoint(sim, ckdir, every_steps=250, scenario_sha256="ab" * 32, log_name="bus.log", source="s.toml")
    assert path == ckdir / "state-000000000250.npz"
    ptr = json.loads((ckdir / "checkpoint.json").read_text())
    assert ptr == {"format": "wmr-cosim/checkpoint", "version": VERSION, "step": 250, "steps_total": 1000,
                   "t": pytest.approx(0.5), "state": "state-000000000250.npz", "state_sha256": _sha(path),
                   "scenario": "scenario.resolved.toml", "scenario_sha256": "ab" * 32, "source": "s.toml",
                   "every_steps": 250, "log": "bus.log", "log_bytes": 29,
                   "log_sha256": hashlib.sha256(b"(0.000000) can0 010#00000000\n").hexdigest(),
                   "log_last_timestamp": 0.498, "results": None, "log_epoch": 0}  # (a logger without an epoch)
    assert (ckdir / "checkpoint.json").read_text().endswith("}\n")
    # the npz holds no pickle and reads back to the state
    with np.load(path, allow_pickle=False) as z:
        assert "__state_json__" in z.files
    ck_dir, ptr2 = read_pointer(tmp_path)
    assert ck_dir == ckdir and ptr2 == ptr
    _assert_same(load_state_file(ckdir, ptr), _expected_join())
    sim.logger.file.close()


def test_a_new_checkpoint_replaces_the_old_state_file(tmp_path):
    ckdir = tmp_path / "checkpoint"
    for k in (100, 200):
        save_checkpoint(_Sim(k, {"k": k}), ckdir, every_steps=100, scenario_sha256="0" * 64, log_name=None)
    assert sorted(p.name for p in ckdir.iterdir()) == ["checkpoint.json", "state-000000000200.npz"]
    ptr = json.loads((ckdir / "checkpoint.json").read_text())
    assert ptr["step"] == 200 and ptr["log"] is None and ptr["log_bytes"] is None and ptr["source"] is None
    assert ptr["log_last_timestamp"] is None
    # the same step again: the state file is the one the pointer names, it stays
    save_checkpoint(_Sim(200, {"k": 201}), ckdir, every_steps=100, scenario_sha256="0" * 64, log_name=None)
    assert sorted(p.name for p in ckdir.iterdir()) == ["checkpoint.json", "state-000000000200.npz"]
    assert load_state_file(ckdir, json.loads((ckdir / "checkpoint.json").read_text())) == {"k": 201}
    # a log name but no logger (nothing logged): no byte count
    save_checkpoint(_Sim(300, {"k": 3}), ckdir, every_steps=100, scenario_sha256="0" * 64, log_name="bus.log")
    ptr = json.loads((ckdir / "checkpoint.json").read_text())
    assert ptr["log"] == "bus.log" and ptr["log_bytes"] is None


def test_an_unreadable_old_pointer_does_not_stop_a_checkpoint(tmp_path):
    ckdir = tmp_path / "checkpoint"
    ckdir.mkdir()
    (ckdir / "checkpoint.json").write_text("{half")
    (ckdir / "state-000000000001.npz").write_bytes(b"old")
    save_checkpoint(_Sim(5, {"k": 5}), ckdir, every_steps=5, scenario_sha256="0" * 64, log_name=None)
    assert json.loads((ckdir / "checkpoint.json").read_text())["step"] == 5
    assert (ckdir / "state-000000000001.npz").exists()  # not named by a readable pointer: left alone
    (ckdir / "checkpoint.json").write_text("[1, 2]")  # JSON, but no pointer object
    save_checkpoint(_Sim(6, {"k": 6}), ckdir, every_steps=5, scenario_sha256="0" * 64, log_name=None)
    assert json.loads((ckdir / "checkpoint.json").read_text())["step"] == 6
    # the pointer names a state file that is already gone: nothing to remove, no error
    ptr = json.loads((ckdir / "checkpoint.json").read_text())
    (ckdir / ptr["state"]).unlink()
    save_checkpoint(_Sim(7, {"k": 7}), ckdir, every_steps=5, scenario_sha256="0" * 64, log_name=None)
    assert json.loads((ckdir / "checkpoint.json").read_text())["step"] == 7


def test_the_checksum_covers_files_larger_than_one_read(tmp_path):
    p = tmp_path / "big"
    data = np.random.default_rng(15).integers(0, 256, (1 << 20) * 2 + 17, dtype=np.uint8).tobytes()
    p.write_bytes(data)
    assert ck._sha256(p) == hashlib.sha256(data).hexdigest()
    (tmp_path / "empty").write_bytes(b"")
    assert ck._sha256(tmp_path / "empty") == hashlib.sha256(b"").hexdigest()


def test_checkpointer_passes_its_settings(tmp_path, monkeypatch):
    seen = {}

    def fake(sim, ckdir, **kw):
        seen.update(sim=sim, ckdir=ckdir, **kw)
        return Path(ckdir) / "x"

    monkeypatch.setattr(ck, "save_checkpoint", fake)
    c = Checkpointer(str(tmp_path), 7.0, "cd" * 32, "bus.log", source="a.toml")
    assert c.every_steps == 7 and type(c.every_steps) is int and c.dir == tmp_path
    sim = object()
    assert c(sim) == tmp_path / "x"
    assert seen == {"sim": sim, "ckdir": tmp_path, "every_steps": 7, "scenario_sha256": "cd" * 32,
                    "log_name": "bus.log", "source": "a.toml", "results": None, "log_hash": c.log_hash}
    c2 = Checkpointer(str(tmp_path), 7, "cd" * 32, None, results="r1")
    c2(sim)
    assert seen["results"] == "r1" and seen["log_hash"] is c2.log_hash and c2.log_hash is not c.log_hash


def test_checkpoint_errors_are_user_errors():
    assert issubclass(CheckpointError, UserError) and issubclass(CheckpointError, ValueError)
    assert ck.checkpoint_dir("runs/a") == Path("runs/a/checkpoint")


# -- read_pointer: every rule -------------------------------------------------------------

GOOD = {"format": "wmr-cosim/checkpoint", "version": VERSION, "step": 1, "steps_total": 2, "t": 0.002,
        "state": "state-000000000001.npz", "state_sha256": "0" * 64, "scenario": "scenario.resolved.toml",
        "scenario_sha256": "0" * 64, "source": None, "every_steps": 1, "log": None, "log_bytes": None,
        "log_sha256": None, "log_last_timestamp": None, "results": None}
SHA = "5e" * 32  # a well-formed log_sha256


def _write(tmp_path: Path, ptr) -> Path:
    d = tmp_path / "checkpoint"
    d.mkdir(exist_ok=True)
    (d / "checkpoint.json").write_text(ptr if isinstance(ptr, str) else json.dumps(ptr))
    return tmp_path


@pytest.mark.parametrize("ptr", [
    GOOD,
    {**GOOD, "step": 998, "steps_total": 999, "every_steps": 500},
    {**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 0},
    {**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 10, "log_last_timestamp": 3},
    {**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 10, "log_last_timestamp": 0.5},
    {**GOOD, "source": "scenarios/a.toml"},
])
def test_read_pointer_accepts_a_consistent_pointer(tmp_path, ptr):
    ckdir, got = read_pointer(_write(tmp_path, ptr))
    assert ckdir == tmp_path / "checkpoint" and got == ptr


def _without(key):
    d = dict(GOOD)
    del d[key]
    return d


@pytest.mark.parametrize("ptr, fragment", [
    ("{oops", "not a readable checkpoint pointer (JSONDecodeError)"),
    ("[1, 2]", "not a wmr-cosim checkpoint"),
    ({**GOOD, "format": "x"}, "not a wmr-cosim checkpoint"),
    (_without("format"), "not a wmr-cosim checkpoint"),
    ({**GOOD, "version": VERSION - 1}, f"unsupported checkpoint version {VERSION - 1}"),
    ({**GOOD, "version": VERSION + 1}, f"unsupported checkpoint version {VERSION + 1}"),
    (_without("version"), "unsupported checkpoint version None"),
    *[(_without(k), f"field '{k}' missing or of the wrong type")
      for k in ("step", "steps_total", "state", "state_sha256", "scenario", "scenario_sha256", "every_steps")],
    ({**GOOD, "step": True}, "field 'step' missing or of the wrong type"),
    ({**GOOD, "every_steps": 1.0}, "field 'every_steps' missing or of the wrong type"),
    ({**GOOD, "state_sha256": 5}, "field 'state_sha256' missing or of the wrong type"),
    ({**GOOD, "state": "sub/state.npz"}, "field 'state' must be a file name in checkpoint/"),
    ({**GOOD, "state": ".."}, "field 'state' must be a file name"),
    ({**GOOD, "state": "."}, "field 'state' must be a file name"),
    ({**GOOD, "scenario": "../s.toml"}, "field 'scenario' must be a file name"),
    ({**GOOD, "scenario": ".."}, "field 'scenario' must be a file name"),
    ({**GOOD, "log": 5, "log_bytes": 1}, "field 'log' must be a file name"),
    ({**GOOD, "log": "a/bus.log", "log_bytes": 1}, "field 'log' must be a file name"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA}, "field 'log_bytes' missing or of the wrong type"),
    ({**GOOD, "log": "bus.log", "log_bytes": 1}, "field 'log_sha256' missing or not a sha256"),
    ({**GOOD, "log": "bus.log", "log_bytes": 1, "log_sha256": "AB" * 32}, "field 'log_sha256' missing or not a sha256"),
    ({**GOOD, "log": "bus.log", "log_bytes": 1, "log_sha256": SHA[:-1]}, "field 'log_sha256' missing or not a sha256"),
    ({**GOOD, "log": "bus.log", "log_bytes": True, "log_sha256": SHA}, "field 'log_bytes' missing"),
    ({**GOOD, "results": 5}, "field 'results' must be a run id or null"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": -1}, "field 'log_bytes' missing"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": "3"}, "field 'log_bytes' missing"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 1, "log_last_timestamp": "0.5"}, "'log_last_timestamp' must be a finite"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 1, "log_last_timestamp": math.inf}, "'log_last_timestamp' must be a fin"),
    ({**GOOD, "log": "bus.log", "log_sha256": SHA, "log_bytes": 1, "log_last_timestamp": math.nan}, "'log_last_timestamp' must be a fin"),
    ({**GOOD, "log_epoch": -1}, "field 'log_epoch': must be whole seconds"),
    ({**GOOD, "log_epoch": 1.5}, "field 'log_epoch': must be whole seconds"),
    ({**GOOD, "source": 3}, "field 'source' must be a path or null"),
    ({**GOOD, "step": 0}, "inconsistent steps"),
    ({**GOOD, "step": 2, "steps_total": 2}, "inconsistent steps"),
    ({**GOOD, "step": 3, "steps_total": 2}, "inconsistent steps"),
    ({**GOOD, "every_steps": 0}, "inconsistent steps"),
])
def test_read_pointer_refuses_with_one_line(tmp_path, ptr, fragment):
    with pytest.raises(CheckpointError) as ei:
        read_pointer(_write(tmp_path, ptr))
    assert fragment in str(ei.value) and "\n" not in str(ei.value)


def test_read_pointer_without_a_run_directory_or_pointer(tmp_path):
    with pytest.raises(CheckpointError, match="no such run directory"):
        read_pointer(tmp_path / "nope")
    with pytest.raises(CheckpointError, match=r"no checkpoint to resume \(checkpoint/checkpoint.json not found"):
        read_pointer(tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="no such run directory"):
        read_pointer(tmp_path / "file")
    (tmp_path / "checkpoint" / "checkpoint.json").mkdir(parents=True)  # a directory, not a file
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        read_pointer(tmp_path)


def test_read_pointer_refuses_a_pointer_that_is_not_utf8(tmp_path):
    d = tmp_path / "checkpoint"
    d.mkdir()
    (d / "checkpoint.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(CheckpointError, match=r"not a readable checkpoint pointer \(UnicodeDecodeError\)"):
        read_pointer(tmp_path)


# -- load_state_file --------------------------------------------------------------------------

def _state_file(tmp_path: Path, write) -> tuple[Path, dict]:
    d = tmp_path / "checkpoint"
    d.mkdir(exist_ok=True)
    p = d / "state.npz"
    write(p)
    return d, {**GOOD, "state": "state.npz", "state_sha256": _sha(p)}


def test_load_state_file_refusals(tmp_path):
    d = tmp_path / "checkpoint"
    d.mkdir()
    with pytest.raises(CheckpointError, match="checkpoint state file not found"):
        load_state_file(d, {**GOOD, "state": "missing.npz"})
    d, ptr = _state_file(tmp_path, lambda p: p.write_bytes(b"not a zip"))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_state_file(d, {**ptr, "state_sha256": hashlib.sha256(b"other").hexdigest()})
    with pytest.raises(CheckpointError, match="not an npz archive"):
        load_state_file(d, ptr)
    # an npz without the JSON part, or with a JSON part that is not JSON / not UTF-8
    for arrays, exc in [({"a0": np.zeros(2)}, "KeyError"),
                        ({"__state_json__": np.frombuffer(b"{bad", np.uint8)}, "JSONDecodeError"),
                        ({"__state_json__": np.frombuffer(b"\xff\xfe", np.uint8)}, "UnicodeDecodeError")]:
        d, ptr = _state_file(tmp_path, lambda p: np.savez(open(p, "wb"), **arrays))
        with pytest.raises(CheckpointError, match=rf"unreadable checkpoint state \({exc}\)") as ei:
            load_state_file(d, ptr)
        assert "\n" not in str(ei.value)
    # a well-formed one
    d, ptr = _state_file(tmp_path, lambda p: np.savez(open(p, "wb"), a0=np.arange(3),
                                                      __state_json__=np.frombuffer(b'{"v": {"$a": "a0"}, "n": 1}',
                                                                                   np.uint8)))
    out = load_state_file(d, ptr)
    assert out["n"] == 1 and np.array_equal(out["v"], np.arange(3))


def test_save_checkpoint_takes_its_settings_by_keyword_only(tmp_path):
    with pytest.raises(TypeError):
        save_checkpoint(_Sim(1, {"k": 1}), tmp_path, 1, "0" * 64, None)
    assert not (tmp_path / "checkpoint.json").exists()


def test_the_state_and_the_pointer_are_flushed_to_disk_before_their_rename(tmp_path, monkeypatch):
    """The module docstring: each file is written to a temporary file, flushed to disk and renamed."""
    import os

    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    save_checkpoint(_Sim(5, {"k": 5}), tmp_path, every_steps=5, scenario_sha256="0" * 64, log_name=None)
    assert any(n.startswith("state-000000000005.npz.") and n.endswith(".tmp") for n in synced), synced
    assert any(n.startswith("checkpoint.json.") and n.endswith(".tmp") for n in synced), synced
