"""Run directories that never lose data (cosim/records/rundir.py, cosim/run.py; issue 9 items 4, 5,
7, 9, 15 (outputs) and 16 (SIGTERM)).

- the directory swap, crashed (a forked child that `os._exit`s) before every single file-system
  operation of `commit`, with the atomic exchange and with the two-rename fallback: after
  `recover`, DIR is byte for byte the old run or the new one, never a mix, the new one from the
  swap on, a file the user put in DIR survives, no hidden stage is left;
- EXDEV injected at every rename: the same, and the error reaches the caller only before the swap;
- real cross-device runs into a tmpfs mount (as root): --out on it, a symlink into it, a symlinked
  parent; a mount point is refused; a full tmpfs gives one line, exit 3, the old run untouched;
- every --out that cannot take a run gives one line and exit 2 before anything is simulated;
- a finished run removes the checkpoint it supersedes; resume refuses newer results, symlinked
  checkpoint files and a bus log whose prefix is not the checkpointed one;
- SIGTERM / SIGINT of a real `wmr-cosim run` removes its stage and lock (exit 143 / 130); a stage
  left by SIGKILL is removed by the next run, never while a live lock holds it.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import wmr_cosim.cosim.step.lockstep as engine
import wmr_cosim.cosim.records.rundir as rd
import wmr_cosim.cosim.records.staging as staging
from conftest import examples
from wmr_cosim.cosim.checkpoint import CheckpointError, read_pointer
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.run import fit_window, resume_run, run_scenario
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]


def _sc(duration: float, **over):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration))
    return sc.with_overrides(over) if over else sc


def _contents(d: Path) -> dict[str, bytes]:
    """The run files of `d` (what a run wrote, without the manifest), name -> bytes."""
    m = rd.read_manifest(d)
    assert m is not None, f"{d}: no manifest"
    return {n: (d / n).read_bytes() for n in m["files"]}


def _siblings(real: Path) -> list[str]:
    return sorted(p.name for p in real.parent.iterdir() if p.name.startswith(f".{real.name}."))


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("wmr-cosim: error: ") and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------------------------------
# the swap, crashed at every step


def _staged(real: Path, tag: str) -> tuple[Path, dict[str, bytes]]:
    stage = rd.stage_dir(real)
    files = {n: f"{tag}:{n}\n".encode() * (1 + len(n)) for n in ("metrics.json", "bus.log", "trace.npz")}
    if tag == "new":
        files["orbits.npz"] = b"only in the new run"
    for n, b in files.items():
        (stage / n).write_bytes(b)
    (stage / "scratch.tmp").write_bytes(b"the run's scratch")  # not a run file: dropped by commit
    return stage, files


class _Ops:
    """Counts the file-system operations that change directories; `os._exit(9)` before call `crash_at`."""

    NAMES = ("rename", "replace", "unlink", "rmdir")

    def __init__(self, crash_at: int | None, log: Path | None = None):
        self.n, self.crash_at, self.log = 0, crash_at, log

    def wrap(self, name, fn):
        def op(*a, **kw):
            self.n += 1
            if self.log is not None:
                with open(self.log, "a") as fh:
                    fh.write(f"{self.n} {name} {Path(str(a[0])).name} -> {Path(str(a[1])).name if len(a) > 1 else ''}\n")
            if self.n == self.crash_at:
                os._exit(9)
            return fn(*a, **kw)
        return op

    def install(self, exchange_ok: bool):
        for name in self.NAMES:
            setattr(os, name, self.wrap(name, getattr(os, name)))
        shutil.rmtree = self.wrap("rmtree", shutil.rmtree)
        staging.exchange = self.wrap("exchange", staging.exchange) if exchange_ok else (lambda a, b: False)


def _commit_in_child(stage: Path, real: Path, crash_at: int | None, exchange_ok: bool, log: Path | None = None) -> int:
    pid = os.fork()
    if pid == 0:  # the child: commit, crashed (os._exit, as a kill would) before operation `crash_at`
        code = 1
        try:
            _Ops(crash_at, log).install(exchange_ok)
            rd.commit(stage, real, ("metrics.json", "bus.log", "trace.npz", "orbits.npz"))
            code = 0
        finally:
            os._exit(code)
    return os.waitpid(pid, 0)[1] >> 8


def _dry_run_ops(tmp_path: Path, exchange_ok: bool, with_old: bool = True) -> list[str]:
    """The directory-changing operations of one commit, in order (a child that does not crash)."""
    real = tmp_path / "dry" / "run"
    if with_old:
        stage, old = _staged(real, "old")
        rd.commit(stage, real, tuple(old))
        (real / "notes.txt").write_text("mine")
    stage, _ = _staged(real, "new")
    log = tmp_path / "dry" / "ops.log"
    assert _commit_in_child(stage, real, None, exchange_ok, log) == 0
    ops = log.read_text().splitlines()
    shutil.rmtree(tmp_path / "dry")
    return ops


@pytest.mark.parametrize("exchange_ok", [True, False], ids=["renameat2-exchange", "two-renames"])
def test_a_crash_at_any_step_of_the_swap_leaves_the_old_or_the_new_run_whole(tmp_path, exchange_ok):
    if exchange_ok and not REAL_EXCHANGE(tmp_path, tmp_path):  # a name exchanged with itself: supported?
        pytest.skip("renameat2(RENAME_EXCHANGE) not available here")
    ops = _dry_run_ops(tmp_path, exchange_ok)
    swap = next(i for i, op in enumerate(ops, 1) if " exchange " in op or (" rename run -> " in op and ".old-" in op))
    assert 2 <= swap < len(ops)  # operations before and after the swap
    for n in range(1, len(ops) + 1):
        real = tmp_path / f"case{n}" / "run"
        stage, old = _staged(real, "old")
        rd.commit(stage, real, tuple(old))
        (real / "notes.txt").write_text("mine")  # the user's, put in DIR during the new run
        stage, new = _staged(real, "new")
        assert _commit_in_child(stage, real, n, exchange_ok) == 9  # killed before operation n
        rd.recover(real)  # what the next run into DIR does first
        got = _contents(real)
        assert got == (new if n > swap else old), (n, ops[n - 1])  # never a mix; new from the swap on
        assert (real / "notes.txt").read_text() == "mine", (n, ops[n - 1])
        assert not (real / "scratch.tmp").exists()
        assert _siblings(real) == [], (n, ops[n - 1])


def test_a_first_run_crashed_at_any_step_of_its_commit(tmp_path):
    """No DIR yet: nothing before the manifest is in place, the new run from then on (a complete
    stage is rolled forward)."""
    ops = _dry_run_ops(tmp_path, True, with_old=False)
    complete = next(i for i, op in enumerate(ops, 1) if " replace " in op and "-> .wmr-run.json" in op)
    for n in range(1, len(ops) + 1):
        real = tmp_path / f"c{n}" / "run"
        stage, new = _staged(real, "new")
        assert _commit_in_child(stage, real, n, True) == 9
        rd.recover(real)
        if n > complete:
            assert _contents(real) == new, (n, ops)
        else:
            assert not real.exists(), (n, ops)
        assert _siblings(real) == []


@pytest.mark.parametrize("exchange_ok", [True, False], ids=["renameat2-exchange", "two-renames"])
def test_exdev_at_any_rename_loses_nothing(tmp_path, monkeypatch, exchange_ok):
    """EXDEV (cross-device) raised by the i-th rename: before the swap the caller gets the error
    and the old run stays; after it the new run stays and the leftover goes on the next recover."""
    real_rename = os.rename
    for i in range(1, 6):
        real = tmp_path / f"c{i}" / "run"
        stage, old = _staged(real, "old")
        rd.commit(stage, real, tuple(old))
        (real / "notes.txt").write_text("mine")
        stage, new = _staged(real, "new")
        calls = {"n": 0}

        def exdev(fn, _i=i):
            def op(a, b):
                calls["n"] += 1
                if calls["n"] == _i:
                    raise OSError(errno.EXDEV, os.strerror(errno.EXDEV), str(a), None, str(b))
                return fn(a, b)
            return op

        monkeypatch.setattr(os, "rename", exdev(real_rename))
        monkeypatch.setattr(staging, "exchange", exdev(REAL_EXCHANGE) if exchange_ok else (lambda a, b: False))
        try:
            rd.commit(stage, real, tuple(new))
            raised = None
        except OSError as exc:
            raised = exc
            shutil.rmtree(stage, ignore_errors=True)  # what every caller does
        monkeypatch.setattr(os, "rename", real_rename)
        monkeypatch.setattr(staging, "exchange", REAL_EXCHANGE)
        rd.recover(real)
        assert _contents(real) == (old if raised is not None else new), i
        assert raised is None or raised.errno == errno.EXDEV
        assert (real / "notes.txt").read_text() == "mine" and _siblings(real) == []


REAL_EXCHANGE = staging.exchange


# ------------------------------------------------------------------------------------------
# real cross-device runs (tmpfs), a full disk


def _mount_tmpfs(path: Path, size: str, *opts: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join((f"size={size}", *opts)), "tmpfs", str(path)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")


@pytest.fixture
def tmpfs(tmp_path):
    mounts = []

    def mount(name: str, size: str = "16m", *opts: str) -> Path:
        p = tmp_path / name
        _mount_tmpfs(p, size, *opts)
        mounts.append(p)
        return p

    yield mount
    for p in reversed(mounts):
        subprocess.run(["umount", "-l", str(p)], capture_output=True)


def _run(out, duration="0.1", *extra) -> int:
    return main(["run", str(COOP), "--out", str(out), "--duration", duration, "--quiet", *extra])


def test_runs_into_another_file_system_land_where_the_user_sees_them(tmp_path, tmpfs, capsys):
    mnt = tmpfs("mnt")
    assert os.stat(mnt).st_dev != os.stat(tmp_path).st_dev
    (tmp_path / "link").symlink_to(mnt / "run")  # --out: a symlink into the tmpfs
    (mnt / "run").mkdir()
    (tmp_path / "plink").symlink_to(mnt)  # --out's parent: a symlink to the tmpfs
    ids = []
    for out in (tmp_path / "link", tmp_path / "link", mnt / "run", tmp_path / "plink" / "run"):
        assert _run(out) == 0, capsys.readouterr().err
        assert (tmp_path / "link").is_symlink()  # the symlink stays; the results are behind it
        m = rd.read_manifest(mnt / "run")
        ids.append(m["run_id"])
        assert set(m["files"]) >= {"metrics.json", "bus.log.gz", "trace.npz", "trace.rrd"}
        assert sorted(p.name for p in mnt.iterdir()) == ["run"]  # no stage, no old run, no lock
        assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "mnt", "plink"]
    assert len(set(ids)) == 4  # each run replaced the one before
    # a mount point cannot be swapped: refused before simulating
    assert _run(mnt) == 2
    assert "a mount point" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("helper", ["never", "always"])  # the recording written here, or by the helper process
def test_a_full_disk_is_one_line_exit_3_and_the_old_run_stays(tmp_path, tmpfs, capsys, monkeypatch, helper):
    monkeypatch.setenv("WMR_COSIM_RRD_HELPER", helper)
    mnt = tmpfs("small", "1500k")
    assert _run(mnt / "run") == 0  # the old run: about 0.4 MB
    old = _contents(mnt / "run")
    # 2 s write about 1.9 MB: more than is free, but more than the pre-check's lower bound too
    assert rd.estimate_bytes(_sc(2.0)) < shutil.disk_usage(mnt).free
    assert _run(mnt / "run", "2") == 3
    line = _one_line(capsys.readouterr().err)
    assert "no space left on device" in line and "previous results are untouched" in line
    assert _contents(mnt / "run") == old and sorted(p.name for p in mnt.iterdir()) == ["run"]
    # with checkpoints: the same, and what was checkpointed is kept
    assert _run(mnt / "run", "2", "--checkpoint-every", "0.5") == 3
    assert "wmr-cosim resume" in _one_line(capsys.readouterr().err)
    assert _contents(mnt / "run") == old and sorted(p.name for p in mnt.iterdir()) == ["run"]
    # far too little space: refused before simulating (exit 2), nothing written
    tiny = tmpfs("tiny", "64k")
    called = []
    monkeypatch.setattr(engine.Cosimulation, "__init__", lambda *a, **k: called.append(1) or 1 / 0)
    assert _run(tiny / "run", "2") == 2
    assert "MB free" in _one_line(capsys.readouterr().err) and not called and list(tiny.iterdir()) == []


def test_a_disk_error_while_writing_the_files_is_exit_3(tmp_path, monkeypatch, capsys):
    assert _run(tmp_path / "run") == 0
    old = _contents(tmp_path / "run")
    import wmr_cosim.cosim.records.recorder as mod  # write_run_files imports write_rrd from it when it writes

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(mod, "write_rrd", full)
    assert _run(tmp_path / "run") == 3
    assert "no space left on device" in _one_line(capsys.readouterr().err)
    assert _contents(tmp_path / "run") == old and _siblings(tmp_path / "run") == []


# ------------------------------------------------------------------------------------------
# outputs checked before simulating


@pytest.fixture
def no_simulation(monkeypatch):
    called = []
    monkeypatch.setattr(engine.Cosimulation, "__init__", lambda *a, **k: called.append(1) or 1 / 0)
    return called


def _bad_outputs(tmp_path: Path) -> list[tuple[str, Path, str]]:
    (tmp_path / "file").write_text("precious")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "tofile").symlink_to(tmp_path / "file")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("precious")
    (tmp_path / "foreign" / "metrics.json").write_text("{}")
    (tmp_path / "linked").mkdir()
    (tmp_path / "linked" / "bus.log").symlink_to(tmp_path / "file")
    (tmp_path / "ckf").mkdir()
    (tmp_path / "ckf" / "checkpoint").mkdir()
    (tmp_path / "ckf" / "checkpoint" / "mine.txt").write_text("precious")
    return [
        ("regular file", tmp_path / "file", "exists and is not a directory"),
        ("dangling symlink", tmp_path / "dangling", "which does not exist"),
        ("symlink to a file", tmp_path / "tofile", "a symlink to a file"),
        ("file as a parent", tmp_path / "file" / "run", "exists and is not a directory"),
        ("250-character name", tmp_path / ("r" * 250), "bytes; at most 237"),
        ("foreign file", tmp_path / "foreign", "holds 'notes.txt', which no run wrote"),
        ("symlink inside", tmp_path / "linked", "bus.log is a symlink"),
        ("foreign file in checkpoint/", tmp_path / "ckf", "checkpoint/mine.txt is not a file a checkpoint writes"),
        ("the scenario's own folder", COOP.parent, "holds this run's input"),
    ]


def test_every_bad_out_is_one_line_exit_2_before_simulating(tmp_path, capsys, no_simulation):
    cases = _bad_outputs(tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and not p.is_symlink()}
    for what, out, fragment in cases:
        assert _run(out) == 2, what
        line = _one_line(capsys.readouterr().err)
        assert fragment in line, (what, line)
    (tmp_path / "here").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path / "here")
        for out in (".", str(tmp_path)):  # the directory the user is in, or one holding it
            assert _run(out) == 2
            assert "the current directory" in _one_line(capsys.readouterr().err)
    assert not no_simulation
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and not p.is_symlink()}
    assert after == before  # nothing written, nothing removed
    assert not list(tmp_path.glob(".*")) and not list(COOP.parent.glob(".*.lock"))


def test_a_read_only_parent_is_refused(tmp_path, tmpfs, capsys, no_simulation):
    ro = tmpfs("ro", "1m", "ro")
    assert _run(ro / "run") == 2
    assert "read-only file system" in _one_line(capsys.readouterr().err) and not no_simulation


def test_other_commands_refuse_a_file_as_out(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    for argv in (["build-fmu", "--out", str(tmp_path / "f")], ["build-fmu", "--out", str(tmp_path / "f" / "sub")],
                 ["paper", "--out", str(tmp_path / "f"), "--duration", "0.1", "--quiet"]):
        assert main(argv) == 2, argv
        assert "exists and is not a directory" in _one_line(capsys.readouterr().err)
    assert (tmp_path / "f").read_text() == "x"


@settings(max_examples=examples(25), deadline=None)
@given(n=st.integers(1, 300))
def test_name_length_is_checked_exactly_where_the_stage_would_fail(tmp_path_factory, n):
    """Accepted iff the stage name ".NAME.partial-XXXXXXXX" fits NAME_MAX; what is accepted stages."""
    base = tmp_path_factory.mktemp("len")
    out = base / ("n" * n)
    name_max = os.pathconf(base, "PC_NAME_MAX")
    try:
        rd.check_output(out)
        ok = True
    except rd.OutputError as exc:
        ok = False
        assert "bytes; at most" in str(exc) and "\n" not in str(exc)
    assert ok == (n + 18 <= name_max)
    if ok:
        with rd.run_lock(out) as real:
            stage = rd.stage_dir(real)
            (stage / "metrics.json").write_text("{}")
            rd.commit(stage, real, ("metrics.json",))
        assert (out / "metrics.json").exists() and _siblings(out) == []


# ------------------------------------------------------------------------------------------
# inputs (item 5), checkpoints superseded (item 7), no symlinks followed (item 9)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    d = tmp_path_factory.mktemp("learned")
    run_scenario(_sc(0.2), d / "coop")
    return d / "coop"


def _static_scenario(tmp: Path, knowledge: Path) -> Path:
    p = tmp / "static.toml"
    p.write_text(f'[run]\nlearning = "static"\nknowledge = "{knowledge}"\nduration = 0.1\n')
    return p


def test_a_run_never_replaces_the_folder_of_its_knowledge(tmp_path, learned, capsys, no_simulation):
    d = tmp_path / "coop"
    shutil.copytree(learned, d)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    scen = _static_scenario(tmp_path, d / "knowledge.npz")
    for extra in ([], ["--checkpoint-every", "0.05"]):
        assert main(["run", str(scen), "--out", str(d), "--quiet", *extra]) == 2
        line = _one_line(capsys.readouterr().err)
        assert "holds this run's input" in line and "knowledge.npz" in line and "(run.knowledge)" in line
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before and not no_simulation


class Killed(Exception):
    pass


def _killed_checkpointed_run(monkeypatch, sc, out: Path, stop_step: int, every: float) -> None:
    orig = engine.Cosimulation.run

    def run(self, until_step=None, *, checkpoint=None):
        orig(self, until_step=stop_step, checkpoint=checkpoint)
        raise Killed

    monkeypatch.setattr(engine.Cosimulation, "run", run)
    with pytest.raises(Killed):
        run_scenario(sc, out, checkpoint_every=every)
    monkeypatch.setattr(engine.Cosimulation, "run", orig)


def test_a_finished_run_supersedes_the_checkpoint(tmp_path, monkeypatch):
    d = tmp_path / "d"
    run_scenario(_sc(0.1), d)
    first = _contents(d)
    _killed_checkpointed_run(monkeypatch, _sc(0.4), d, stop_step=170, every=0.1)
    assert read_pointer(d)[1]["step"] == 150 and _contents(d) == first  # the old run stays whole meanwhile
    saved = tmp_path / "saved-checkpoint"
    shutil.copytree(d / "checkpoint", saved)
    run_scenario(_sc(0.2), d)  # a plain run completes
    assert not (d / "checkpoint").exists()
    newer = _contents(d)
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        resume_run(d)
    shutil.copytree(saved, d / "checkpoint")  # a stale checkpoint beside newer results
    with pytest.raises(CheckpointError, match="newer than its checkpoint") as ei:
        resume_run(d)
    assert "\n" not in str(ei.value) and _contents(d) == newer
    # without the newer run in between, resume finishes the checkpointed run
    shutil.rmtree(d)
    _killed_checkpointed_run(monkeypatch, _sc(0.4), d, stop_step=170, every=0.1)
    resume_run(d)
    assert not (d / "checkpoint").exists() and json.loads((d / "metrics.json").read_text())["steps"] == 200


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck") / "d"
    with pytest.MonkeyPatch.context() as mp:
        _killed_checkpointed_run(mp, _sc(0.4), d, stop_step=170, every=0.1)
    return d


def test_resume_follows_no_symlink_and_leaves_their_targets_alone(tmp_path, checkpointed):
    d = tmp_path / "d"
    shutil.copytree(checkpointed, d)
    ck = d / "checkpoint"
    victim = tmp_path / "unrelated.txt"
    for name in ("bus.log.gz", "checkpoint.json", read_pointer(d)[1]["state"], "scenario.resolved.toml"):
        keep = tmp_path / (name + ".keep")
        os.rename(ck / name, keep)
        shutil.copyfile(keep, victim)  # even the right bytes are not read through a symlink
        data = victim.read_bytes()
        (ck / name).symlink_to(victim)
        with pytest.raises(UserError, match="symlink") as ei:
            resume_run(d)
        assert "\n" not in str(ei.value)
        assert victim.read_bytes() == data, name  # neither truncated nor appended to
        (ck / name).unlink()
        os.rename(keep, ck / name)
    os.rename(ck, tmp_path / "elsewhere")
    (d / "checkpoint").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UserError, match="symlink"):
        resume_run(d)
    (d / "checkpoint").unlink()
    os.rename(tmp_path / "elsewhere", ck)
    resume_run(d)  # intact again: resumes
    assert rd.read_manifest(d) is not None and not ck.exists()


@settings(max_examples=examples(12), deadline=None)
@given(data=st.data())
def test_resume_refuses_a_log_whose_prefix_is_not_the_checkpointed_one(checkpointed, data):
    """Any edit of the first log_bytes bytes, a shorter log, or an edited log_bytes: refused,
    the log left as it was."""
    ck = checkpointed / "checkpoint"
    pp = ck / "checkpoint.json"
    ptr = json.loads(pp.read_text())
    log = ck / "bus.log.gz"
    good_log, good_ptr = log.read_bytes(), pp.read_text()
    n = ptr["log_bytes"]
    kind = data.draw(st.sampled_from(["flip", "shorter", "log_bytes"]))
    try:
        if kind == "flip":
            i = data.draw(st.integers(0, n - 1))
            b = bytearray(good_log)
            b[i] ^= 1 << data.draw(st.integers(0, 7))
            log.write_bytes(bytes(b))
            fragment = "sha256 mismatch"
        elif kind == "shorter":
            log.write_bytes(good_log[:data.draw(st.integers(0, n - 1))])
            fragment = "shorter"
        else:
            pp.write_text(json.dumps({**ptr, "log_bytes": data.draw(st.integers(0, n - 1))}))
            fragment = "sha256 mismatch"
        edited = log.read_bytes()
        with pytest.raises(CheckpointError, match=fragment):
            resume_run(checkpointed)
        assert log.read_bytes() == edited
    finally:
        log.write_bytes(good_log)
        pp.write_text(good_ptr)


# ------------------------------------------------------------------------------------------
# signals: SIGTERM / SIGINT clean up; a SIGKILLed run's stage goes with the next run


def _start(out: Path, duration: str = "60") -> subprocess.Popen:
    return subprocess.Popen(CLI + ["run", str(COOP), "--out", str(out), "--duration", duration, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _wait_for_stage(real: Path, proc: subprocess.Popen, timeout: float = 60.0) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and proc.poll() is None:
        stages = [p for p in real.parent.glob(f".{real.name}.partial-*") if (p / "bus.log.gz").exists()]
        if stages and (stages[0] / "bus.log.gz").stat().st_size > 10000:  # simulating
            return stages[0]
        time.sleep(0.05)
    raise AssertionError(f"no stage appeared (rc {proc.poll()})")


def test_sigterm_of_a_real_run_removes_its_stage_and_lock(tmp_path):
    out = tmp_path / "run"
    assert _run(out) == 0
    old = _contents(out)
    proc = _start(out)
    _wait_for_stage(out, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "terminated (SIGTERM)" in lines[0] and "earlier results are untouched" in lines[0], err
    assert _contents(out) == old and _siblings(out) == []  # no stage, no lock


def test_sigint_mid_run_is_130_and_leaves_the_old_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    assert _run(out) == 0
    old = _contents(out)
    orig = engine.Cosimulation.run

    def run(self, until_step=None, *, checkpoint=None):
        orig(self, until_step=20, checkpoint=checkpoint)
        signal.raise_signal(signal.SIGINT)  # a real SIGINT to this process, half-way through the run
        orig(self, until_step=until_step, checkpoint=checkpoint)

    monkeypatch.setattr(engine.Cosimulation, "run", run)
    # Ctrl-C as in a terminal: the default handler (an xdist worker or a background job may have
    # inherited SIGINT ignored, and then an interrupt is, by convention, ignored too)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = _run(out)
    finally:
        signal.signal(signal.SIGINT, before)
    assert rc == 130
    assert "interrupted" in capsys.readouterr().err
    assert _contents(out) == old and _siblings(out) == []


def test_a_stage_left_by_sigkill_goes_with_the_next_run_but_not_under_a_live_lock(tmp_path, capsys):
    out = tmp_path / "run"
    proc = _start(out)
    stage = _wait_for_stage(out, proc)
    proc.kill()
    proc.wait()
    assert stage.is_dir() and (tmp_path / ".run.lock").exists()  # what a kill leaves
    with open(tmp_path / ".run.lock", "a+") as fh:  # a live holder: nothing is touched
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        assert _run(out) == 2
        assert "another run is writing this run directory" in _one_line(capsys.readouterr().err)
        assert stage.is_dir()
    assert _run(out) == 0
    assert not stage.exists() and _siblings(out) == [] and rd.read_manifest(out) is not None


def test_a_stale_stage_that_will_not_go_is_a_warning_and_the_next_lock_removes_it(tmp_path, capsys, monkeypatch):
    """A killed real-time run's controllers may still be writing into its stage's scratch when
    the next run into DIR takes the lock: the removal fails (ENOTEMPTY); that run goes on with
    one warning naming the stage, and the lock after it removes the stage."""
    out = tmp_path / "run"
    stage = rd.stage_dir(out)
    (stage / rd.SCRATCH).mkdir()
    (stage / rd.SCRATCH / "controller1.json").write_text("{}")
    real_rmtree = shutil.rmtree

    def busy(path, *a, **k):
        raise OSError(errno.ENOTEMPTY, os.strerror(errno.ENOTEMPTY), str(path))

    monkeypatch.setattr(staging.shutil, "rmtree", busy)
    with rd.run_lock(out) as real:
        assert real == out.resolve()
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("wmr-cosim: warning: "), err
    warning = lines[0]
    assert stage.name in warning and "not fully removed" in warning and "Directory not empty" in warning
    assert (stage / rd.SCRATCH / "controller1.json").exists()
    monkeypatch.setattr(staging.shutil, "rmtree", real_rmtree)
    with rd.run_lock(out):
        pass
    assert not stage.exists() and _siblings(out) == []
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------------------
# a run inside a run, and what a finished run must hold to be reused


def test_a_run_inside_a_finished_run_is_refused_and_the_outer_run_stays_usable(tmp_path, capsys):
    outer = tmp_path / "P"
    assert _run(outer) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for inner in (outer / "inner", outer / "a" / "b"):
        assert _run(inner) == 2
        assert f"inside the run directory {outer}" in _one_line(capsys.readouterr().err)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["P"]
    assert _run(outer) == 0  # the outer run can still be replaced
    # a directory of runs that is no run itself (a sweep's DIR/runs/, a paper's DIR) may hold runs
    assert _run(tmp_path / "sweep" / "runs" / "x") == 0


def test_incomplete_run_checks_every_file_against_the_manifest(tmp_path):
    sc = _sc(0.1)
    d = tmp_path / "r"
    run_scenario(sc, d)
    assert rd.incomplete_run(d, sc) is None
    m = rd.read_manifest(d)
    assert set(m["sizes"]) == set(m["files"]) and set(rd.run_files(sc)) <= set(m["files"])
    trace = d / "trace.npz"
    whole = trace.read_bytes()
    trace.write_bytes(whole[: len(whole) // 2])
    assert rd.incomplete_run(d, sc) == f"trace.npz is {len(whole) // 2} bytes, the run wrote {len(whole)}"
    # a manifest of an older version records no sizes: the cut trace has lost its zip directory
    legacy = {k: v for k, v in m.items() if k != "sizes"}
    (d / rd.MANIFEST).write_text(json.dumps(legacy))
    assert rd.incomplete_run(d, sc) == "trace.npz cannot be read"
    trace.write_bytes(whole)
    assert rd.incomplete_run(d, sc) is None
    (d / "bus.log.gz").write_bytes(b"")
    assert rd.incomplete_run(d, sc) == "bus.log.gz is empty"
    (d / "bus.log.gz").unlink()
    assert rd.incomplete_run(d, sc) == "bus.log.gz is missing"
    (d / rd.MANIFEST).unlink()
    assert rd.incomplete_run(d, sc).startswith("no .wmr-run.json")


@pytest.mark.parametrize("umask, dmode, fmode", [(0o077, 0o700, 0o600), (0o022, 0o755, 0o644), (0o002, 0o775, 0o664)])
def test_run_directories_and_files_follow_the_umask(tmp_path, fmu_path, umask, dmode, fmode):
    """The run directory and every file in it get the modes open()/mkdir() would give under the
    user's umask (temporary files are made 0600 and the stage 0700 by tempfile, then set): a
    private umask keeps results private, and the usual one leaves them readable."""
    old = os.umask(umask)
    try:
        run_scenario(_sc(0.05), tmp_path / "r", fmu_path=fmu_path)
    finally:
        os.umask(old)
    d = tmp_path / "r"
    assert d.stat().st_mode & 0o777 == dmode
    modes = {p.name: p.stat().st_mode & 0o777 for p in d.iterdir() if p.is_file()}
    assert {"metrics.json", "trace.npz", "trace.rrd", rd.MANIFEST} <= set(modes)
    assert set(modes.values()) == {fmode}, modes
