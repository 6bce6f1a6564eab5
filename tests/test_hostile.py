"""Hostile and malformed input, end to end: the CLI with broken scenario files, tampered or pickled
learned-knowledge files and bad arguments; the nodes and the plant bridge fed random CAN frames.

Every user error must give ONE line on stderr naming what is wrong, exit code 2, no traceback,
no output left behind that looks complete (no metrics.json / trace.rrd), and never run code
from a file (pickles are never loaded: a pickle whose unpickling would create a marker file
must leave no marker).
"""
from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import pickle
import subprocess
import sys
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from conftest import examples

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.controller import Knowledge, save_knowledge
from wmr_cosim.controller.params import RBFSpec
from wmr_cosim.cosim import cli
from wmr_cosim.cosim.checkpoint import VERSION
from wmr_cosim.cosim.faults import ORIGIN_INJECT
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
PAPER = tomllib.loads(COOP.read_text())


def wmr(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def assert_user_error(res: subprocess.CompletedProcess, out: Path | None, fragment: str = "") -> str:
    err = res.stderr
    assert res.returncode == 2, (res.returncode, err, res.stdout)
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    assert "Traceback" not in err and "error" in err, err
    assert fragment in err, (fragment, err)
    if out is not None:
        assert not (out / "metrics.json").exists() and not (out / "trace.rrd").exists()
    return err.strip()


def _toml(d: dict) -> str:
    return tomli_w.dumps(d)


def _with(path: list, value) -> str:
    d = json.loads(json.dumps(PAPER))
    node = d
    for p in path[:-1]:
        node = node.setdefault(p, {}) if isinstance(p, str) else node[p]
    node[path[-1]] = value
    return _toml(d)


# ---------------------------------------------------------------------------------------
# broken scenario files through `wmr-cosim run`

BROKEN = {
    "broken-toml": ("[run\nname = 1\n", "invalid TOML"),
    "not-utf8": (b"\xff\xfe[run]\n", "not UTF-8"),
    "wrong-type": (_with(["run", "duration"], "long"), 'run.duration: expected a number, got "long"'),
    "unknown-field": (_with(["bus", "weight_periode"], 0.1), "bus.weight_periode: unknown field"),
    "missing-required": (_toml({"run": {"learning": "static"}}), "run.knowledge: required"),
    "nan": ("[controller]\nk1 = nan\n", "controller.k1: expected a finite number"),
    "inf": ("[run]\nduration = inf\n", "run.duration: expected a finite number"),
    "huge-number": ("[run]\nduration = 1e300\n", "run.duration: must be <="),
    "huge-int": ("[run]\nseed = 99999999999999999999999999\n", "run.seed: must be <="),
    "deep-nesting": ("a = " + "[" * 5000 + "]" * 5000 + "\n", "error"),
    "bad-fault": ("[faults]\nloss = { sensor = 1.5 }\n", "faults.loss.sensor: must be <= 1"),
    "bad-silence": ('[faults]\nsilent = [{ node = "controller:7", start = 1.0, stop = 2.0 }]\n',
                    "faults.silent[0].node"),
    "array-for-table": ("run = [1, 2]\n", "run: expected a table"),
}


@pytest.mark.parametrize("name", list(BROKEN))
def test_broken_scenario_file(tmp_path, name):
    text, fragment = BROKEN[name]
    f = tmp_path / "s.toml"
    (f.write_bytes if isinstance(text, bytes) else f.write_text)(text)
    out = tmp_path / "out"
    assert_user_error(wmr("run", str(f), "--out", str(out), "--quiet"), out, fragment)
    assert not out.exists()


def test_missing_and_directory_scenarios(tmp_path):
    out = tmp_path / "out"
    assert_user_error(wmr("run", str(tmp_path / "nope.toml"), "--out", str(out)), out, "not found")
    assert_user_error(wmr("run", str(tmp_path), "--out", str(out)), out, "is a directory")


# ---------------------------------------------------------------------------------------
# fuzzed scenarios through the CLI (in-process main(): same code path, no interpreter start-up)

_PATHS = [["run", "duration"], ["run", "dt"], ["run", "seed"], ["run", "learning"], ["run", "name"],
          ["run", "record_period"], ["controller", "k1"], ["controller", "l_e"], ["controller", "gamma_w"],
          ["controller", "rbf", "n"], ["controller", "rbf", "width"], ["bus", "weight_period"], ["bus", "url"],
          ["bus", "log"], ["graph", "adjacency"], ["robots"], ["robots", 0, "x0"], ["robots", 1, "plant"],
          ["faults"], ["faults", "loss"], ["faults", "silent"], ["faults", "babble"], ["faults", "command_timeout"],
          ["nonsense"], ["run", "nonsense"]]
_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-2**70, max_value=2**70),
    st.booleans(), st.text(max_size=30), st.lists(st.floats(allow_nan=False, width=32), max_size=7),
    st.lists(st.integers(-5, 5), max_size=7), st.dictionaries(st.text(max_size=8), st.integers(-3, 3), max_size=3),
    st.just([[0, 1, 0], [1, 0, 1], [0, 1, 0]]), st.just({"sensor": 0.01}), st.just([{"node": "plant:1"}]))


def _cli_main(args: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = cli.main(args)
        except SystemExit as exc:  # argparse
            rc = int(exc.code)
    return rc, err.getvalue()


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(mutations=st.lists(st.tuples(st.sampled_from(_PATHS), _VALUES), min_size=1, max_size=3),
       drop=st.lists(st.sampled_from(["run", "graph", "controller", "bus", "robots"]), max_size=2))
@example(mutations=[(["bus", "log"], "x")], drop=[])  # a log name python-can cannot write (bus/config.py)
def test_fuzzed_scenarios_through_the_cli(tmp_path_factory, mutations, drop):
    d = json.loads(json.dumps(PAPER))
    for k in drop:
        d.pop(k, None)
    for path, value in mutations:
        node = d
        try:
            for p in path[:-1]:
                node = node.setdefault(p, {}) if isinstance(p, str) else node[p]
            node[path[-1]] = value
        except (KeyError, IndexError, TypeError, AttributeError):
            continue
    try:
        text = tomli_w.dumps(d)
    except (TypeError, ValueError):
        return  # not representable in TOML at all
    base = tmp_path_factory.mktemp("fz")
    f = base / "s.toml"
    f.write_text(text)
    out = base / "out"
    rc, err = _cli_main(["run", str(f), "--out", str(out), "--duration", "0.004", "--quiet"])
    if rc in (0, 1):  # 1: it ran, and a robot never got a command (metrics "failures")
        assert (out / "metrics.json").exists()
    else:
        assert rc == 2, err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert not out.exists() or not (out / "metrics.json").exists()


_TEXT_FIELDS = [["run", "name"], ["run", "learning"], ["run", "knowledge"], ["bus", "url"], ["bus", "log"],
                ["bus", "weight_encoding"], ["robots", 1, "name"], ["robots", 0, "trajectory", "kind"],
                ["faults", "reentry"]]
_TEXTS = st.one_of(st.text(max_size=24), st.from_regex(r"[A-Za-z0-9_.-]{1,12}", fullmatch=True),
                   st.from_regex(r"[a-z]{1,8}\.(log|asc|blf|csv|txt|gz|db|mf4|trc|x)", fullmatch=True),
                   st.from_regex(r"(virtual|remote|socketcan)://[a-z0-9.:]{0,12}", fullmatch=True))


@settings(max_examples=examples(60), deadline=None)
@given(path=st.sampled_from(_TEXT_FIELDS), value=_TEXTS)
@example(path=["bus", "log"], value="x")  # python-can cannot write a log without a known suffix (bus/config.py)
def test_fuzzed_text_fields_through_the_cli(tmp_path_factory, path, value):
    """One string field of the paper scenario replaced: either it runs, or one line, exit 2, no output."""
    d = json.loads(json.dumps(PAPER))
    node = d
    for p in path[:-1]:
        node = node.setdefault(p, {}) if isinstance(p, str) else node[p]
    node[path[-1]] = value
    base = tmp_path_factory.mktemp("tf")
    f = base / "s.toml"
    f.write_text(tomli_w.dumps(d))
    out = base / "out"
    rc, err = _cli_main(["run", str(f), "--out", str(out), "--duration", "0.004", "--quiet"])
    if rc in (0, 1):
        assert (out / "metrics.json").exists()
    else:
        assert rc == 2, err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert not out.exists() or not (out / "metrics.json").exists()


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=200))
def test_random_text_as_a_scenario(tmp_path_factory, text):
    base = tmp_path_factory.mktemp("tx")
    f = base / "s.toml"
    f.write_text(text, encoding="utf-8")
    try:
        tomllib.loads(text)
        valid_toml = True
    except tomllib.TOMLDecodeError:
        valid_toml = False
    rc, err = _cli_main(["run", str(f), "--out", str(base / "out"), "--duration", "0.004", "--quiet"])
    assert rc in (0, 2), err
    if rc == 2:
        assert err.count("\n") == 1 and "Traceback" not in err
    if not valid_toml:
        assert rc == 2 and "invalid TOML" in err


# ---------------------------------------------------------------------------------------
# learned-knowledge files through a static scenario


class Evil:
    """Unpickling this creates the marker file: the test proves nothing unpickles it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def knowledge_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("kn")
    spec = RBFSpec()
    kn = Knowledge(W_bar=np.zeros((3, spec.size, 2)), robots=["robot1", "robot2", "robot3"], grid=spec,
                   window=(0.0, 1.0), samples=10, scenario={"name": "x", "sha256": "0" * 64})
    save_knowledge(d / "good", kn)
    return d


def _static_run(tmp_path: Path, npz: Path) -> tuple[subprocess.CompletedProcess, Path]:
    sc = tmp_path / "static.toml"
    sc.write_text(f'[run]\nlearning = "static"\nknowledge = "{npz}"\nduration = 0.1\n')
    out = tmp_path / "out"
    return wmr("run", str(sc), "--out", str(out), "--quiet"), out


def _copy_knowledge(src: Path, dst: Path) -> tuple[Path, Path]:
    npz, meta = dst / "k.npz", dst / "k.json"
    npz.write_bytes((src / "good.npz").read_bytes())
    meta.write_text((src / "good.json").read_text())
    return npz, meta


def test_good_knowledge_runs(tmp_path, knowledge_dir):
    npz, _ = _copy_knowledge(knowledge_dir, tmp_path)
    res, out = _static_run(tmp_path, npz)
    assert res.returncode == 0, res.stderr
    assert (out / "metrics.json").exists()


@pytest.mark.parametrize("case", ["checksum", "truncated", "wrong-grid", "wrong-robots", "bad-json", "pickle",
                                  "object-array", "missing-npz"])
def test_hostile_knowledge_files(tmp_path, knowledge_dir, case):
    npz, meta = _copy_knowledge(knowledge_dir, tmp_path)
    marker = tmp_path / "pwned"
    m = json.loads(meta.read_text())
    fragment = ""
    if case == "checksum":
        m["sha256"] = "f" * 64
        meta.write_text(json.dumps(m))
        fragment = "checksum mismatch"
    elif case == "truncated":
        npz.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])
        fragment = "k.npz"
    elif case == "wrong-grid":
        m["width"] = 1.5
        meta.write_text(json.dumps(m))
        fragment = "does not match the controller"
    elif case == "wrong-robots":
        m["robots"], m["shape"] = ["a", "b"], [2, m["shape"][1], 2]
        meta.write_text(json.dumps(m))
        fragment = "2 robots"
    elif case == "bad-json":
        meta.write_text("{ this is not json")
        fragment = "not valid JSON"
    elif case == "pickle":  # a pickle disguised as .npz
        npz.write_bytes(pickle.dumps(Evil(marker)))
        fragment = "not an npz archive"
    elif case == "object-array":  # a real zip whose array is a pickled object
        with open(npz, "wb") as fh:
            np.savez(fh, W_bar=np.array([Evil(marker)], dtype=object))
        fragment = "unreadable weights"
    elif case == "missing-npz":
        npz.unlink()
        fragment = "run.knowledge: file not found"
    res, out = _static_run(tmp_path, npz)
    assert_user_error(res, out, fragment)
    assert not marker.exists()


# ---------------------------------------------------------------------------------------
# bad arguments

BAD_ARGS = {
    "duration-word": (["--duration", "abc"], "argument --duration"),
    "duration-negative": (["--duration", "-1"], "argument --duration: must be > 0 s and at most 1e+06 s, got -1"),
    "duration-nan": (["--duration", "nan"], "argument --duration: expected a finite number of seconds, got nan"),
    "duration-inf": (["--duration", "inf"], "argument --duration: expected a finite number of seconds, got inf"),
    "duration-huge": (["--duration", "1e9"], "argument --duration: must be > 0 s and at most 1e+06 s, got 1e9"),
    "duration-just-over": (["--duration", "1.000001e6"], "at most 1e+06 s"),
    "duration-too-short": (["--duration", "1e-6"], "run.duration"),
    "fault-no-value": (["--fault", "loss"], "argument --fault: expected KEY=VALUE"),
    "fault-empty-key": (["--fault", "=1"], "argument --fault"),
    "fault-bad-key": (["--fault", "loss..sensor=1"], "argument --fault"),
    "fault-unknown": (["--fault", "lost.sensor=0.1"], "faults.lost: unknown field"),
    "fault-nan": (["--fault", "loss.sensor=nan"], "faults.loss.sensor: expected a finite number"),
    "fault-huge": (["--fault", "loss.sensor=1e400"], "faults.loss.sensor"),
    "fault-word": (["--fault", "loss.sensor=lots"], 'faults.loss.sensor: expected a number, got "lots"'),
    "fault-babble-no-id": (["--fault", "babble.rate_hz=5"], "faults.babble[0].id: required"),
    "fault-silence-robot": (["--fault", 'silent=[{node="controller:9", start=1.0, stop=2.0}]'],
                            "faults.silent[0].node"),
    "checkpoint-negative": (["--checkpoint-every", "-2"], "argument --checkpoint-every"),
    "unknown-option": (["--bogus"], "unrecognized arguments"),
}


def test_the_command_lines_duration_limit_is_the_scenarios():
    from wmr_cosim.cosim import cli, scenario

    assert cli.MAX_SECONDS == scenario.MAX_DURATION
    assert cli._positive("1e6") == 1e6 and cli._positive("0.002") == 0.002


@pytest.mark.parametrize("name", list(BAD_ARGS))
def test_bad_arguments(tmp_path, name):
    extra, fragment = BAD_ARGS[name]
    out = tmp_path / "out"
    assert_user_error(wmr("run", str(COOP), "--out", str(out), "--quiet", *extra), out, fragment)
    assert not out.exists()


def test_missing_arguments_and_resume_of_a_non_run_directory(tmp_path):
    assert_user_error(wmr("run", str(COOP)), None, "--out")
    assert_user_error(wmr("resume"), None, "DIR")
    (tmp_path / "some.txt").write_text("not a run")
    assert_user_error(wmr("resume", str(tmp_path)), None, "no checkpoint to resume")
    assert_user_error(wmr("resume", str(tmp_path / "some.txt")), None, "no such run directory")
    (tmp_path / "checkpoint").mkdir()
    (tmp_path / "checkpoint" / "checkpoint.json").write_text('{"format": "wmr-cosim/checkpoint", "version": %d}' % VERSION)
    assert_user_error(wmr("resume", str(tmp_path)), None, "missing or of the wrong type")
    assert not (tmp_path / "metrics.json").exists()


# ---------------------------------------------------------------------------------------
# CAN frames: random frames into the nodes and the bridge never raise, and are counted
#
# The compiled co-simulation: each frame goes to robot 2's node through its real-time entry
# (`on_message`) and to the plant bridge (`accept`), and all of them onto the modelled bus as a
# foreign node's (`Cosimulation.inject`), where the compiled step routes them to every node that
# reads the ID and to the bridge (the former NodePort.dispatch); the steps run until the bus has
# delivered every one of them (a tap counts the injected deliveries).


@pytest.fixture(scope="module")
def frames_sim():
    """A co-simulation at step 60, its state there (Cosimulation.state(), the checkpoint state) and the
    origins of the frames delivered since the last clear (a tap): every example of the frame fuzz
    restores that state first, so no example sees another's frames (building a fresh Cosimulation
    per example costs 0.05-0.2 s, 15-50 s per run)."""
    sc = fit_window(load_scenario(COOP).replace_run(duration=2.0)).with_overrides({"faults.weight_parity": 0.3})
    with Cosimulation(sc) as s:
        s.run(until_step=60)  # nodes mid-run: measurements, neighbours, reassemblies in flight
        seen: list[int] = []
        s.tap(lambda origin, msg: seen.append(origin))
        yield s, s.state(), seen


CAT = Catalog()
_IDS = sorted(CAT.kind_map())
_frames = st.builds(
    lambda fid, ext, data, fd, brs, rtr, err: can.Message(arbitration_id=fid, is_extended_id=ext, data=data, is_fd=fd,
                                                          bitrate_switch=brs, is_remote_frame=rtr, is_error_frame=err,
                                                          check=False),
    fid=st.one_of(st.sampled_from(_IDS), st.integers(0, 0x7FF)), ext=st.booleans(), data=st.binary(max_size=64),
    fd=st.booleans(), brs=st.booleans(), rtr=st.booleans(), err=st.booleans())


def _weight_frame(fid: int, seq: int, index: int, count: int, payload: bytes) -> can.Message:
    wl = CAT.weight_layout
    h = (seq << wl.seq[0]) | (index << wl.index[0]) | (count << wl.count[0])
    return can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True,
                       data=h.to_bytes(wl.header_bytes, "little") + payload.ljust(wl.payload_bytes, b"\0")[:wl.payload_bytes])


_weights = st.builds(_weight_frame, fid=st.sampled_from([CAT.frame_id("weight", r) for r in range(4)]),
                     seq=st.integers(0, 0xFFFF), index=st.integers(0, 300), count=st.integers(0, 300),
                     payload=st.binary(min_size=59, max_size=59))
_valid = st.one_of(
    st.builds(lambda r, k, v: CAT.encode_sensor(r, k, v), r=st.integers(0, 3), k=st.integers(0, 2**32 - 1),
              v=st.lists(st.floats(-60, 60), min_size=9, max_size=9)),
    st.builds(lambda r, k, a, b: CAT.encode_command(r, k, a, b), r=st.integers(0, 3), k=st.integers(0, 2**32 - 1),
              a=st.floats(-65, 65), b=st.floats(-65, 65)),
    st.builds(lambda k: CAT.encode_sync(k), k=st.integers(0, 2**32 - 1)))


def _sane(s: Cosimulation) -> None:
    for n in s.nodes:
        c = n.ctrl  # (its arrays are rows of the compiled node's)
        assert np.all(np.isfinite(c.W)) and np.all(np.isfinite(c.nbr_sum)) and np.all(np.isfinite(c.beta))
        assert all(np.all(np.isfinite(W)) for W in n.neighbour_weights().values())
        assert all(math.isfinite(v) for v in n.u)
    assert np.all(np.isfinite(s.u))


@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.one_of(_frames, _weights, _valid), min_size=1, max_size=40))
def test_random_frames_never_raise_and_are_counted(frames_sim, frames):
    sim, start, seen = frames_sim
    sim.load_state(copy.deepcopy(start))  # the same starting state for every example
    _feed_random_frames(sim, seen, frames)


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=np.asarray(a).dtype.kind == "f")
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def test_restoring_the_frame_fuzz_state_undoes_an_example(frames_sim):
    """What the fuzz relies on: after random frames, load_state(start) gives back exactly `start`."""
    sim, start, seen = frames_sim
    sim.load_state(copy.deepcopy(start))
    assert _same(sim.state(), start)
    frames = [_weight_frame(CAT.frame_id("weight", 0), 7, i, 3, bytes(range(59))) for i in range(2)]
    frames += [CAT.encode_sensor(1, 61, [0.5] * 9), CAT.encode_sync(61)]
    _feed_random_frames(sim, seen, frames)
    assert not _same(sim.state(), start)  # the frames changed something
    sim.load_state(copy.deepcopy(start))
    assert _same(sim.state(), start)


def _catalog_rejects(node) -> int:
    """Frames the node's catalog refused (its rejects without the weight receiver's)."""
    return sum(n for key, n in node.rejects().items() if not key.startswith("weight_"))


def _feed_random_frames(sim: Cosimulation, seen: list[int], frames) -> None:
    node = sim.nodes[1]  # robot 2: two neighbours, parity decoder
    plant = lambda: sum(sim.bridge.rejects().values())  # noqa: E731 - the compiled state's count (metrics.json)
    before = (plant(), sim.cat.rejects.total, _catalog_rejects(node))
    bad_for_node = bad_for_bridge = 0
    fresh = Catalog()
    for m in frames:
        kind = fresh.kind_of(m.arbitration_id)
        undecodable = kind is not None and kind[0] != "weight" and fresh.decode(m) is None
        if m.arbitration_id in (fresh.frame_id("sync"), fresh.frame_id("sensor", 1)) and undecodable:
            bad_for_node += 1
        if kind is not None and kind[0] == "command" and kind[1] < sim.R and undecodable:
            bad_for_bridge += 1
        node.on_message(m)
        sim.bridge.accept(m)
    k0 = sim.k
    seen.clear()
    assert sim.inject(frames) == len(frames)
    while seen.count(ORIGIN_INJECT) < len(frames):  # (spill-over: a long list takes a few steps)
        assert sim.k < k0 + 20, (seen.count(ORIGIN_INJECT), len(frames))
        sim.run(until_step=sim.k + 1)
    _sane(sim)
    # every undecodable frame on an ID they read was counted once by that receiver's catalog, each time
    assert _catalog_rejects(node) - before[2] >= 2 * bad_for_node  # via on_message and via the bus
    assert plant() - before[0] >= 2 * bad_for_bridge  # via accept and via the bus
    assert sim.cat.rejects.total - before[1] >= bad_for_bridge  # (accept also counts in the catalog it was given)


def test_random_payloads_at_high_rate_on_the_bus():
    """Babbling nodes with random payloads on robot 2's own sensor, command and weight IDs. Step by
    step, what each sender sent under each seq (its mirror: what a receiver must reconstruct) and,
    for every array a receiver accepted, what its node then holds of that neighbour."""
    sc = fit_window(load_scenario(COOP).replace_run(duration=2.0)).with_overrides({"faults.babble": [
        {"id": CAT.frame_id("sensor", 1), "rate_hz": 2000, "start": 0.5, "stop": 1.5, "dlc": 32},
        {"id": CAT.frame_id("command", 1), "rate_hz": 2000, "start": 0.5, "stop": 1.5, "dlc": 8},
        {"id": CAT.frame_id("weight", 1), "rate_hz": 2000, "start": 0.5, "stop": 1.5, "dlc": 64},
        {"id": 0x3FF, "rate_hz": 1000, "start": 0.5, "stop": 1.5, "dlc": 12}]})
    with Cosimulation(sc) as s:
        sent: dict[tuple[int, int], np.ndarray] = {}
        accepted: list[tuple[int, int, int]] = []  # (receiver, sender, seq)
        n_sent = [0] * s.R
        n_recv = [0] * s.R
        while s.k < s.n_steps:
            s.run(until_step=s.k + 1)
            for nd in s.nodes:
                last = nd.sender.last
                if last is not None and (nd.index, last.seq) not in sent:
                    assert len(nd.weight_sent) == n_sent[nd.index] + 1  # one exchange this step: its mirror
                    n_sent[nd.index] += 1
                    sent[(nd.index, last.seq)] = nd.sender.mirror
            for nd in s.nodes:
                if nd.counts["weight_arrays_accepted"] == len([a for a in accepted if a[0] == nd.index]):
                    continue
                rows = nd.weight_recv[n_recv[nd.index]:]
                n_recv[nd.index] += len(rows)
                new = [(j, q) for _, j, q, _, out in rows if out == "accepted"]
                assert len({j for j, _ in new}) == len(new)  # at most one array of each neighbour this step
                held = nd.neighbour_weights()
                for j, q in new:
                    assert np.array_equal(held[j], sent[(j, q)]), (nd.index, j, q)  # never a garbage array
                    accepted.append((nd.index, j, q))
        assert s.k == s.n_steps
        _sane(s)
        assert sum(nd.counts["weight_arrays_accepted"] for nd in s.nodes) == len(accepted) > 0
        assert [nd.counts["weight_arrays_refused"] for nd in s.nodes] == [0, 0, 0]
        n2 = s.nodes[1]
        assert n2.counts["implausible_sensor_frames"] + _catalog_rejects(n2) > 500
        c = s.bridge
        assert c.future_commands + c.stale_commands + sum(c.rejects().values()) > 500
        assert sum(s.nodes[r].receiver.rejects.total for r in (0, 2)) > 100
        assert c.rejects()["unknown_id"] > 0  # 0x3FF
        assert [n.counts["barrier_violations"] for n in s.nodes] == [0, 0, 0]
