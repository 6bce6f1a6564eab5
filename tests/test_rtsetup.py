"""The real-time levers (cosim/hil/rtsetup.py): `--rt KEY=VALUE` / WMR_RT parsing, one-line errors with
exit 2, and what `apply` obtains from the OS (read back with os.sched_getscheduler / getaffinity)."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from wmr_cosim.cosim.hil.rtsetup import RtOptions, parse_rt_options
from wmr_cosim.errors import UserError

pytestmark = pytest.mark.realtime  # (collected last: tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "wmr_cosim.cosim.cli"]


def test_parse_round_trips_through_the_environment_form():
    o = parse_rt_options(["transport=relay", "sched=other", "spin_us=0", "pin=split", "gc=auto"])
    assert (o.transport, o.sched, o.spin_us, o.pin, o.gc) == ("relay", "other", 0, "split", "auto")
    assert parse_rt_options(o.env()) == o  # WMR_RT, what `run --realtime` hands its controllers
    assert parse_rt_options([]) == RtOptions()
    assert RtOptions().spin_s == pytest.approx(3e-4)
    for opts, url, fifo in ((RtOptions(), "virtual://wmr", True), (RtOptions(transport="relay"), "virtual://wmr", False),
                            (RtOptions(transport="relay", sched="fifo"), "virtual://wmr", True),
                            (RtOptions(), "remote://127.0.0.1:1", False), (RtOptions(), "shm://x", True),
                            (RtOptions(sched="other"), "shm://x", False), (RtOptions(), "socketcan://vcan0", False)):
        assert opts.fifo(url) is fifo, (opts, url)


@pytest.mark.parametrize("item, fragment", [
    ("bogus=1", "expected KEY=VALUE with KEY one of"),
    ("sched", "expected KEY=VALUE"),
    ("sched=rr", "sched='rr': expected one of auto | fifo | other"),
    ("spin_us=-1", "spin_us='-1': expected an integer 0..2000"),
    ("priority=99", "priority='99': expected an integer 1..98"),
    ("transport=tcp", "expected one of shm | relay"),
])
def test_bad_options_are_one_line_errors(item, fragment):
    with pytest.raises(UserError, match="--rt") as ei:
        parse_rt_options([item])
    assert fragment in str(ei.value) and "\n" not in str(ei.value)


def test_cli_refuses_bad_levers_with_exit_2(tmp_path):
    scen = ROOT / "scenarios" / "paper-cooperative.toml"
    for extra, fragment in ((["--realtime", "--rt", "sched=rr"], "--rt sched='rr'"),):  # one CLI start: CI time
        p = subprocess.run(CLI + ["run", str(scen), "--out", str(tmp_path / "x"), "--duration", "0.1"] + extra,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and fragment in lines[0], p.stderr
        assert not (tmp_path / "x").exists()


def test_apply_sets_every_thread_and_children_do_not_inherit_fifo():
    """In a child process (this one's scheduling stays as it is): SCHED_FIFO on every thread where
    permitted, else one line on stderr and SCHED_OTHER; a process it starts runs SCHED_OTHER."""
    code = textwrap.dedent("""
        import os, subprocess, sys, threading, time
        from wmr_cosim.cosim.hil.rtsetup import RtOptions, apply
        ev = threading.Event()
        th = threading.Thread(target=ev.wait, daemon=True); th.start()
        got = apply(RtOptions(mlock="off", pin="split"), "plant", bus_url="shm://x")
        pols = {os.sched_getscheduler(int(t)) & 0xFF for t in os.listdir("/proc/self/task")}
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0) & 0xFF)"],
                               capture_output=True, text=True).stdout.strip()
        print(got["sched"], sorted(pols), child, got["cpus"], sorted(os.sched_getaffinity(0)))
        ev.set()
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    sched, pols, child, cpus, aff = p.stdout.split(" ", 4)
    cpu_list = sorted(os.sched_getaffinity(0))
    if sched.startswith("fifo"):
        assert sched == "fifo:11" and pols == f"[{os.SCHED_FIFO}]" and not p.stderr
    else:
        assert "SCHED_FIFO not permitted" in p.stderr and len(p.stderr.strip().splitlines()) == 1
        assert pols == f"[{os.SCHED_OTHER}]"
    assert int(child) == os.SCHED_OTHER
    assert cpus.strip() == str([cpu_list[-1]]) and aff.strip() == str([cpu_list[-1]])  # the plant on the last CPU


def test_restore_undoes_apply_for_a_process_that_goes_on():
    """An in-process real-time run (tests, a notebook) must leave the caller as it was: after
    `restore`, every thread is back to its class and CPU set and no memory is locked (VmLck 0 in
    /proc/self/status; with MCL_FUTURE every later allocation would stay locked and faulted in)."""
    code = textwrap.dedent("""
        import os, threading
        from wmr_cosim.cosim.hil.rtsetup import RtOptions, apply, restore, snapshot
        def state():
            pols = sorted({os.sched_getscheduler(int(t)) & 0xFF for t in os.listdir("/proc/self/task")})
            lck = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck:"))
            return pols, sorted(os.sched_getaffinity(0)), lck
        ev = threading.Event()
        th = threading.Thread(target=ev.wait, daemon=True); th.start()
        first = state()
        before = snapshot()
        got = apply(RtOptions(pin="split"), "plant", bus_url="shm://x", quiet=True)
        during = state()
        restore(before, got)
        print(first, "|", during, "|", state(), "|", got["sched"], got["mlock"])
        ev.set()
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    first, during, after, got = p.stdout.strip().split(" | ")
    assert after == first
    sched, mlock = got.split()
    if sched.startswith("fifo") or mlock == "True":  # what this OS permits was applied, and undone
        assert during != first


def test_the_plant_side_holds_the_levers_for_its_loop_only(tmp_path):
    """An in-process `run --realtime` (shm://, sched auto: FIFO where permitted): the plant side's
    warm-up runs before it takes the levers and the run's files are written after it gave them back
    (SCHED_OTHER, no locked memory), and its memory is locked before it raises its priority: none of
    that work at SCHED_FIFO, where it starved the controllers of another run on the machine
    (rtsetup's docstring); during the loop it holds the levers."""
    code = textwrap.dedent(f"""
        import os, sys
        from wmr_cosim.cosim.commands import _load
        from wmr_cosim.cosim.hil import plant, realtime
        def state():
            lck = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck:"))
            return (os.sched_getscheduler(0) & 0xFF, lck > 0)
        seen = {{}}
        def spy(name, fn):
            def wrapped(*a, **k):
                seen.setdefault(name, state())
                return fn(*a, **k)
            return wrapped
        plant.warm_up_plant = spy("warm-up", plant.warm_up_plant)
        if hasattr(realtime, "warm_up_plant"):
            realtime.warm_up_plant = spy("warm-up", realtime.warm_up_plant)
        plant.write_run_files = spy("files", plant.write_run_files)
        from wmr_cosim.cosim.hil import rtsetup
        rtsetup._mlockall = spy("mlock", rtsetup._mlockall)
        run = plant.PlantLoop.run
        plant.PlantLoop.run = lambda self, *a, **k: (seen.setdefault("loop", state()), run(self, *a, **k))[1]
        sc = _load({str(ROOT / "scenarios" / "paper-cooperative.toml")!r}, 0.1, True)
        m = realtime.run_realtime(sc, {str(tmp_path / "out")!r})
        print(seen["warm-up"], seen["loop"], seen["files"], seen.get("mlock", str((os.SCHED_OTHER, False))),
              m["realtime"]["process_setup"]["plant"]["sched"], sep=" | ")
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    warm, loop, files, mlock, sched = p.stdout.strip().splitlines()[-1].split(" | ")
    other = str((os.SCHED_OTHER, False))
    assert warm == other and files == other and mlock == other, p.stdout  # (mlock: when it was called)
    if sched.startswith("fifo"):  # (where the OS permits it) the loop itself ran at SCHED_FIFO
        assert loop.startswith(f"({os.SCHED_FIFO},"), p.stdout
