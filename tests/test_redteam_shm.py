"""Issue 23 (the second red-team pass), items 5-8: the shared-memory bus against careless use,
hostile files in /dev/shm and killed processes.

Expectations: the error contract (one line, exit 2; 3 where the machine has no room), the kernel's
own answers (truncate refused: EPERM; what /proc says a descriptor is), header fields crafted in
the test, the frames a scripted controller sends (every fourth step answered: 75 % held, written
here), and the directories left behind (/dev/shm, the run's parent, the temporary directory).
"""
from __future__ import annotations

import fcntl
import json
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.bus import shm
from wmr_cosim.bus.shm import ShmBus, ShmHost, shm_available, shm_path

pytestmark = [pytest.mark.skipif(not shm_available()[0], reason=shm_available()[1]),
              pytest.mark.realtime]  # (collected last: tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]
QUIET_RT = {**os.environ, "WMR_RT": "sched=other,mlock=off"}  # no SCHED_FIFO from a test's children


def _name() -> str:
    return f"t-{uuid.uuid4().hex[:10]}"


def one_line(rc: int, err: str, *fragments: str, code: int = 2) -> str:
    assert rc == code, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    assert "Traceback" not in err and "error" in err, err
    for f in fragments:
        assert f in err, (f, err)
    return err.strip()


def _fd(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_fd=True, is_extended_id=False)


def _scenario(tmp_path: Path, url: str, duration: float = 1.0, dt: float = 0.005) -> Path:
    from wmr_cosim.cosim.scenario import load_scenario

    sc = load_scenario(COOP).with_overrides({"run.duration": duration, "run.dt": dt, "run.record_period": dt,
                                             "run.knowledge_window": [0.9 * duration, duration], "bus.url": url})
    return sc.dump_resolved(tmp_path / f"s-{uuid.uuid4().hex[:6]}.toml")


# -- item 6: the ring cannot shrink under its readers; no room is one line -----------------------

def test_a_ring_cannot_be_truncated_and_its_readers_go_on(tmp_path):
    """The ring is a sealed memfd: truncating it through its /dev/shm name (or opening it with
    O_TRUNC) is refused by the kernel (EPERM), so a reader in another process never gets SIGBUS;
    it receives every frame sent before and after the attempts."""
    with ShmHost(_name()) as host:
        child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
            from wmr_cosim.bus.url import open_bus
            bus = open_bus({host.url!r})
            print("ready", flush=True)
            got = 0
            while got < 200:
                m = bus.recv(20.0)
                assert m is not None
                got += 1
            print(got, flush=True)
            bus.shutdown()
        """)], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            tx = ShmBus(host.name)
            for i in range(100):
                tx.send(_fd(0x100, bytes([i % 256]) * 8))
            for attempt in (lambda: os.truncate(host.path, 100), lambda: os.truncate(host.path, 0),
                            lambda: open(host.path, "r+b").truncate(10), lambda: open(host.path, "wb")):
                with pytest.raises(PermissionError):
                    attempt()
            assert os.stat(host.path).st_size == host.size
            for i in range(100):
                tx.send(_fd(0x100, bytes([i % 256]) * 8))
            assert child.stdout.readline().strip() == "200"
            tx.shutdown()
        finally:
            child.wait(30)
        assert child.returncode == 0


def _fake_ring(path: str, header: bytes, size: int | None = None) -> None:
    with open(path, "wb") as f:
        f.write(header)
        if size is not None:
            f.truncate(size)


def test_an_unsealed_file_posing_as_a_ring_is_refused(tmp_path):
    """A regular file in /dev/shm with a perfect version-2 header (it could be truncated later):
    refused in one line before it is mapped."""
    name = _name()
    slots, cap = 2, 8
    hdr = struct.pack("<8I", shm.MAGIC, shm.VERSION, slots, cap, 0, 0, os.getpid(), 0).ljust(64, b"\0")
    _fake_ring(shm_path(name), hdr, shm._size(slots, cap))
    try:
        with pytest.raises(can.CanInitializationError, match="not a sealed ring") as ei:
            ShmBus(name)
        assert "\n" not in str(ei.value)
    finally:
        os.unlink(shm_path(name))


def test_no_room_for_the_ring_is_one_line_exit_3(monkeypatch):
    """The pages are reserved when the ring is made (posix_fallocate): no room is ShmNoRoom then,
    StorageError from the run (exit 3), never a SIGBUS later."""
    import errno

    from wmr_cosim.cosim.hil import realtime
    from wmr_cosim.cosim.scenario import load_scenario
    from wmr_cosim.errors import StorageError

    def full(fd, off, n):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    name, run_name = _name(), _name()  # (other test files running beside this one make rings of their own)
    with pytest.raises(shm.ShmNoRoom, match="no room") as ei:
        ShmHost(name)
    assert "\n" not in str(ei.value)
    with pytest.raises(StorageError, match="no room"):
        realtime._shm_host(load_scenario(COOP), run_name)
    assert not [n for n in os.listdir("/dev/shm") if name in n or run_name in n]


def _unshare_ok() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _unshare_ok(), reason="needs root and unshare(1) for a private /dev/shm")
@pytest.mark.parametrize("full", ["bytes", "inodes"])
def test_run_realtime_on_a_full_dev_shm(tmp_path, full):
    """A private mount namespace with a tiny tmpfs on /dev/shm, filled up: with its bytes full the
    run goes on (the ring's memory is not /dev/shm's; its name is a link); with no inode left the
    name cannot be made: one line, exit 3, nothing written. Never a SIGBUS (exit 135)."""
    sc = _scenario(tmp_path, "virtual://wmr", duration=0.3)
    out = tmp_path / "out"
    opts = "size=64k" if full == "bytes" else "size=1m,nr_inodes=2"
    fill = ("dd if=/dev/zero of=/dev/shm/filler bs=4k 2>/dev/null; " if full == "bytes"
            else "touch /dev/shm/filler; ")
    script = (f"mount -t tmpfs -o {opts} tmpfs /dev/shm && {fill}"
              f"{sys.executable} -m wmr_cosim.cosim.cli run {sc} --realtime --out {out} --quiet; rc=$?; "
              "ls -A /dev/shm >&2; exit $rc")
    res = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script], capture_output=True,
                         text=True, timeout=180, cwd=ROOT, env=QUIET_RT)
    lines = res.stderr.splitlines()
    assert lines and lines[-1] == "filler", res.stderr  # nothing of the run left in /dev/shm
    if full == "bytes":
        assert res.returncode in (0, 1), res.stderr  # (1: a loaded machine's held commands; never 135)
        assert (out / "metrics.json").is_file()
    else:
        one_line(res.returncode, "\n".join(lines[:-1]) + "\n", "no room", "/dev/shm", code=3)
        assert not out.exists()


# -- item 7: whatever sits at the bus's name, one line -------------------------------------------

def _sealed(header: bytes, size: int) -> int:
    fd = os.memfd_create("wmr-can-fake", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    os.ftruncate(fd, size)
    os.pwrite(fd, header, 0)
    fcntl.fcntl(fd, fcntl.F_ADD_SEALS, shm.SEALS)
    return fd


_WORDS = st.one_of(st.sampled_from([0, 1, 2, 8, 16, 64, 65, 1024, 65536, 65537, 2**31, 2**32 - 1]),
                   st.integers(0, 2**32 - 1))


@settings(max_examples=examples(40), deadline=None)
@given(magic=st.one_of(st.just(shm.MAGIC), _WORDS), version=st.one_of(st.sampled_from([1, 2, 3]), _WORDS),
       slots=_WORDS, cap=_WORDS, size_delta=st.sampled_from([0, 0, 0, -1, 1, 4096]), closed=st.sampled_from([0, 1]),
       length=st.sampled_from([64, 64, 63, 16, 0]))
def test_garbage_ring_headers_are_one_line(magic, version, slots, cap, size_delta, closed, length):
    """Sealed rings (memfds of this test, linked where a bus's name goes) with crafted header
    words and sizes: ShmBus raises CanInitializationError with one line (mmap of a wrong length,
    OverflowError and modulo by zero before), or opens a well-formed ring."""
    hdr = struct.pack("<8I", magic, version, slots, cap, 0, closed, os.getpid(), 0).ljust(64, b"\0")[:length]
    ok_shape = 1 <= slots <= shm.MAX_SLOTS and 1 <= cap <= shm.MAX_CAPACITY
    size = max(0, (shm._size(slots, cap) if ok_shape else 4096) + size_delta) if length == 64 else length
    fd = _sealed(hdr, size)
    name = _name()
    os.symlink(f"/proc/{os.getpid()}/fd/{fd}", shm_path(name))
    try:
        try:
            bus = ShmBus(name)
        except can.CanInitializationError as exc:
            assert "\n" not in str(exc) and f"shm://{name}" in str(exc)
            valid = False
        else:
            bus.shutdown()
            valid = True
        # well-formed means: every field right (a host lock is not held by this fake: never valid)
        assert not valid
    finally:
        os.unlink(shm_path(name))
        os.close(fd)


@pytest.mark.parametrize("kind", ["empty", "short", "junk", "fifo", "dir", "dangling", "v1-dead"])
def test_whatever_sits_at_a_bus_name_is_one_line_through_the_command_line(tmp_path, kind):
    """`wmr-cosim controller --bus shm://NAME` where NAME is an empty, short or junk file, a FIFO
    (opening one blocks), a directory, a link to nothing, a version-1 ring of a dead host: one
    line, exit 2, within seconds. A new host of that name replaces the stale kinds only."""
    name = _name()
    p = shm_path(name)
    if kind == "empty":
        _fake_ring(p, b"")
    elif kind == "short":
        _fake_ring(p, struct.pack("<4I", shm.MAGIC, shm.VERSION, 16, 1024))
    elif kind == "junk":
        _fake_ring(p, random.Random(7).randbytes(4096))  # seeded: the same junk every run
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        os.mkdir(p)
    elif kind == "dangling":
        os.symlink("/proc/999999999/fd/3", p)
    else:
        _fake_ring(p, struct.pack("<7I", shm.MAGIC, 1, 2, 8, 0, 0, 999999999).ljust(64, b"\0"), 64 + 128 + 2 * 8 * 80)
    try:
        t = time.monotonic()
        res = subprocess.run(CLI + ["controller", "--scenario", str(COOP), "--robot", "1", "--bus", f"shm://{name}",
                                    "--idle-timeout", "3"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        one_line(res.returncode, res.stderr, f"shm://{name}")
        assert time.monotonic() - t < 30
        stale = kind in ("dangling", "v1-dead")
        if stale:
            with ShmHost(name):
                pass
            assert not os.path.lexists(p)
        else:
            with pytest.raises(can.CanInitializationError, match=name):
                ShmHost(name)  # a file nobody's ring: never removed by a host
            assert os.path.lexists(p)
    finally:
        if os.path.isdir(p) and not os.path.islink(p):
            os.rmdir(p)
        elif os.path.lexists(p):
            os.unlink(p)


# -- item 5: one plant side per bus ---------------------------------------------------------------

def test_a_second_plant_side_on_a_bus_is_refused_before_anything_runs(tmp_path):
    """While this test holds shm://NAME's plant claim (as a running plant side does), `wmr-cosim
    plant` and `run --realtime` on it are one line each, exit 2, nothing written, no controller
    process started; once released, a plant side may claim it."""
    with ShmHost(_name()) as host:
        claim = shm.claim_plant(host.name)
        try:
            sc = _scenario(tmp_path, host.url, duration=0.2)
            res = subprocess.run(CLI + ["plant", "--scenario", str(sc), "--bus", host.url, "--out", str(tmp_path / "p"),
                                        "--wait", "5", "--quiet"], capture_output=True, text=True, timeout=60,
                                 cwd=ROOT, env=QUIET_RT)
            one_line(res.returncode, res.stderr, host.url, "already has a plant side", str(os.getpid()))
            assert not (tmp_path / "p").exists()
            res = subprocess.run(CLI + ["run", str(sc), "--realtime", "--out", str(tmp_path / "r"), "--quiet"],
                                 capture_output=True, text=True, timeout=60, cwd=ROOT, env=QUIET_RT)
            one_line(res.returncode, res.stderr, host.url, "already has a plant side")
            assert not (tmp_path / "r").exists()
            assert ShmBus(host.name).peers_lost == 0  # (the bus itself is untouched)
        finally:
            claim.release()
        shm.claim_plant(host.name).release()  # free again


def test_two_realtime_runs_on_one_shm_name(tmp_path):
    """The first `run --realtime` on shm://NAME hosts it and is its plant side; a second one on the
    same NAME while the first runs: one line, exit 2, nothing written; the first finishes."""
    name = _name()
    url = f"shm://{name}"
    sc = _scenario(tmp_path, url, duration=1.0)
    first = subprocess.Popen(CLI + ["run", str(sc), "--realtime", "--out", str(tmp_path / "a"), "--quiet"], cwd=ROOT,
                             env=QUIET_RT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and first.poll() is None:
            if shm.hosted(name):
                try:
                    shm.claim_plant(name).release()
                except can.CanInitializationError:
                    break  # the first holds the plant side
            time.sleep(0.02)
        assert first.poll() is None, first.communicate()
        res = subprocess.run(CLI + ["run", str(sc), "--realtime", "--out", str(tmp_path / "b"), "--quiet"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT, env=QUIET_RT)
        one_line(res.returncode, res.stderr, url, "already has a plant side", str(first.pid))
        assert not (tmp_path / "b").exists()
        out, err = first.communicate(timeout=120)
        assert first.returncode in (0, 1), err  # (1: held commands on a loaded machine, said in one FAILED line)
        m = json.loads((tmp_path / "a" / "metrics.json").read_text())
        assert m["realtime"]["steps"] == 200
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert not os.path.lexists(shm_path(name))


def _fake_controllers(url: str, sc, answer, stop: threading.Event, ready: threading.Event) -> None:
    """Every robot's controller on `url`, scripted: HELLO with the scenario's digest, then a
    (zero-voltage) command for step k only when answer(k)."""
    from wmr_cosim.bus.url import open_bus
    from wmr_cosim.cosim.parts import make_catalog
    from wmr_cosim.cosim.hil.handshake import handshake_digest

    cat = make_catalog(sc)
    bus = open_bus(url)
    ready.set()
    digest = handshake_digest(sc)
    sync_id, hello_master = cat.frame_id("sync"), cat.frame_id("hello", None)
    t_hello = 0.0
    try:
        while not stop.is_set():
            now = time.monotonic()
            if now - t_hello > 0.1:
                t_hello = now
                for r in range(sc.n_robots):  # the start-up handshake: HELLO, then "ready" (docs/realtime.md)
                    bus.send(cat.encode_hello(r, sc.n_robots, sc.run.dt, digest))
                    bus.send(cat.encode_heartbeat(r, 0, "ready"))
            try:
                m = bus.recv(0.01)
            except Exception:  # noqa: BLE001 - the bus went away: the plant side is done
                return
            if m is None or m.arbitration_id == hello_master:
                continue
            if m.arbitration_id == sync_id:
                k = int(cat.decode(m).fields["step"])
                if answer(k):
                    for r in range(sc.n_robots):
                        bus.send(cat.encode_command(r, k, 0.0, 0.0))
    finally:
        bus.shutdown()


def _plant_with_fake_controllers(tmp_path: Path, url: str, answer, dt: float, duration: float = 1.0):
    """`wmr-cosim plant --bus URL` (a process) against `_fake_controllers` (a thread here)."""
    from wmr_cosim.cosim.scenario import load_scenario

    path = _scenario(tmp_path, url, duration=duration, dt=dt)
    sc = load_scenario(path).with_overrides({"run.realtime": True})
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=_fake_controllers, args=(url, sc, answer, stop, ready), daemon=True)
    th.start()
    assert ready.wait(30)
    out = tmp_path / f"p-{uuid.uuid4().hex[:6]}"
    try:
        res = subprocess.run(CLI + ["plant", "--scenario", str(path), "--bus", url, "--out", str(out), "--wait", "30",
                                    "--quiet"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=QUIET_RT)
    finally:
        stop.set()
        th.join(10)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else None
    return res, m, sc


def test_a_run_that_mostly_ran_on_held_commands_is_marked_failed(tmp_path):
    """`wmr-cosim plant` with controllers that answer one step in four: 75 % of every robot's
    steps on held commands. Not a success: one FAILED line per robot, metrics.json "failures",
    exit 1 (it was exit 0). The same with nine steps in ten answered (10 % held) on shm://: exit 0."""
    with ShmHost(_name()) as host:
        res, m, sc = _plant_with_fake_controllers(tmp_path, host.url, lambda k: k % 4 == 0, dt=0.01)
        assert res.returncode == 1, res.stderr
        frac = m["realtime"]["deadline_miss_fraction_by_robot"]
        assert all(f >= 0.74 for f in frac.values()), frac  # 3 steps in 4 were never answered
        held = [f for f in m["failures"] if "held commands" in f]
        assert len(held) == sc.n_robots and all(rb in " ".join(held) for rb in sc.names)
        assert res.stdout.count("FAILED:") == sc.n_robots
        res, m, sc = _plant_with_fake_controllers(tmp_path, host.url, lambda k: k % 10 != 0, dt=0.01)
        assert res.returncode == 0 and m["failures"] == [], (res.stderr, m["failures"])
        assert all(0.09 <= f < 0.5 for f in m["realtime"]["deadline_miss_fraction_by_robot"].values())
        assert "warning" not in res.stderr


# -- item 17: the relay below the step it carries ------------------------------------------------

@pytest.mark.parametrize("dt", [0.005, 0.01])
def test_over_the_relay_a_step_it_cannot_carry_is_said_and_held_steps_fail_the_run(tmp_path, dt):
    """`wmr-cosim plant` over python-can-remote (a relay of this test) with controllers answering nine
    steps in ten: at 5 ms one warning line with the measured figures before the steps (the relay
    does not carry 5 ms: benchmarks/bench_realtime.py --relay-two-terminal), none at 10 ms; at
    both, more than 5 % of a robot's steps held over the relay (10 % never answered) fails the
    run, exit 1, one FAILED line per robot naming the relay (it was exit 0)."""
    from wmr_cosim.bus.url import start_remote_server
    from wmr_cosim.cosim.hil.common import RELAY_HELD_LIMIT

    with start_remote_server(0, channel=f"t-{uuid.uuid4().hex[:8]}", mode="thread") as server:
        res, m, sc = _plant_with_fake_controllers(tmp_path, server.url, lambda k: k % 10 != 0, dt=dt)
    assert res.returncode == 1, res.stderr
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("wmr-cosim: warning:")]
    if dt < 0.01:
        assert len(warnings) == 1 and "does not carry dt = 5 ms" in warnings[0] and "held" in warnings[0]
        assert "error" not in warnings[0].lower()
        assert m["realtime"]["transport_warning"] in warnings[0]
    else:
        assert warnings == [] and "transport_warning" not in m["realtime"]
    frac = m["realtime"]["deadline_miss_fraction_by_robot"]
    assert all(f >= 0.09 for f in frac.values()), frac
    held = [f for f in m["failures"] if "python-can-remote relay" in f]
    assert len(held) == sc.n_robots, m["failures"]
    assert RELAY_HELD_LIMIT == 0.05 and all(f"more than {100 * RELAY_HELD_LIMIT:g} %" in h for h in held)


# -- item 8: what a SIGKILL leaves, and what the next host makes of it -----------------------------

def test_sigkill_of_run_realtime_leaves_nothing_that_lasts(tmp_path):
    """`run --realtime` killed with SIGKILL mid-run: its ring's memory goes with it (a memfd), its
    name in /dev/shm is a dangling link that the next host on the machine removes; its controller
    processes end on their own (the host is gone); its controllers' files were in its stage
    (none in the temporary directory), which the next run into the same DIR removes."""
    tmpdir = tmp_path / "tmp"  # its own temporary directory: other tests' runs may use the machine's meanwhile
    tmpdir.mkdir()
    shm_before = set(os.listdir("/dev/shm"))
    sc = _scenario(tmp_path, "virtual://wmr", duration=30.0)
    out = tmp_path / "run"
    proc = subprocess.Popen(CLI + ["run", str(sc), "--realtime", "--out", str(out)], cwd=ROOT,
                            env={**QUIET_RT, "TMPDIR": str(tmpdir)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # the progress line says the controllers are present
            line = proc.stderr.readline()
            if "present after" in line or not line:
                break
        assert proc.poll() is None
        # (the rings of other tests' runs, if any run meanwhile, point into other processes)
        ours = [n for n in set(os.listdir("/dev/shm")) - shm_before if n.startswith("wmr-can-")
                and os.readlink(f"/dev/shm/{n}").startswith(f"/proc/{proc.pid}/fd/")]
        assert len(ours) == 1
        link = f"/dev/shm/{ours[0]}"
        target = os.readlink(link)
        assert target.startswith(f"/proc/{proc.pid}/fd/")
        assert os.readlink(target).startswith("/memfd:wmr-can-")  # the ring is the plant process's memfd
        assert len(_controllers_of(tmp_path)) == 3  # the scenario's three, found by their stage
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and _controllers_of(tmp_path):
        time.sleep(0.1)
    assert _controllers_of(tmp_path) == []  # they saw the host go and ended
    assert os.path.islink(link) and not os.path.exists(link)  # only a name, no memory
    assert not list(tmpdir.glob("wmr-rt-*"))
    stages = list(tmp_path.glob(".run.partial-*"))
    assert len(stages) == 1 and (stages[0] / ".scratch").is_dir()
    with ShmHost(_name()):
        assert not os.path.lexists(link)  # reclaimed by the next host, whatever its name
    # the next run into the same DIR takes its lock, which removes the stage with its scratch
    from wmr_cosim.cosim.records.rundir import run_lock

    with run_lock(out):
        assert not list(tmp_path.glob(".run.partial-*"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run")]  # no lock, stage or old run left


def _controllers_of(run_parent: Path) -> list[str]:
    """The live controller processes of runs into `run_parent`: their scenario and files are in
    the run's stage there (`run --realtime` hands them `STAGE/scenario.resolved.toml`)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if " controller " in cmd and f" {run_parent}/" in cmd:
            out.append(cmd)
    return out


def test_a_host_killed_does_not_block_its_name_for_a_run(tmp_path):
    """`python -m wmr_cosim.bus.shm NAME` killed with SIGKILL: `run --realtime` on shm://NAME hosts
    it anew (the killed host's ring blocked the name for every later run until deleted by hand)."""
    name = _name()
    host = subprocess.Popen([sys.executable, "-m", "wmr_cosim.bus.shm", name], stderr=subprocess.PIPE, text=True)
    try:
        assert "hosting shm://" in host.stderr.readline()
        os.kill(host.pid, signal.SIGKILL)
        host.wait(10)
    finally:
        if host.poll() is None:
            host.kill()
    assert os.path.islink(shm_path(name)) and not shm.hosted(name)
    # what `run --realtime` on shm://NAME does before its controllers start: nobody hosts NAME, so
    # the run hosts it (and is its plant side)
    from wmr_cosim.cosim.hil import realtime
    from wmr_cosim.cosim.scenario import load_scenario

    assert not realtime._shm_hosted(name)
    again = realtime._shm_host(load_scenario(_scenario(tmp_path, f"shm://{name}")), name)
    try:
        assert shm.hosted(name) and os.readlink(shm_path(name)).startswith(f"/proc/{os.getpid()}/")
        realtime.plant_claim(again.url).release()
    finally:
        again.stop()
    assert not os.path.lexists(shm_path(name))


@settings(max_examples=examples(30), deadline=None)
@given(head=st.integers(0, 2**32 - 1), gen=st.integers(0, 2**32 - 1), base=st.integers(0, 2**32 - 1),
       junk=st.binary(min_size=80 * 8, max_size=80 * 8))
def test_a_participant_writing_garbage_into_its_ring_never_breaks_a_reader(head, gen, base, junk):
    """A process on the bus (same user, no key) scribbles over its own slot header (head, generation,
    base) and its records: every reader's receive returns frames a bus can carry (an 11- or 29-bit
    ID, at most 64 bytes, the reader's clock as time stamp) or nothing, counts what it skipped, and
    never raises."""
    with ShmHost(_name(), slots=2, capacity=8) as host:
        rx, rogue = ShmBus(host.name), ShmBus(host.name)
        try:
            w, mm = rogue.seg.words, rogue.seg.mm
            b = rogue._own
            w[b + shm.S_GEN], w[b + shm.S_BASE], w[b + shm.S_HEAD] = gen, base, head
            off = rogue._rings + shm.REC.size * rogue.slot * rogue.cap
            mm[off:off + len(junk)] = junk
            t0 = time.time()
            for _ in range(20):
                m = rx.recv(0)
                if m is None:
                    continue
                assert m.arbitration_id <= (0x1FFFFFFF if m.is_extended_id else 0x7FF)
                assert len(m.data) <= 64 and t0 - 1 <= m.timestamp <= time.time() + 1
        finally:
            rx.shutdown()
            rogue.shutdown()
