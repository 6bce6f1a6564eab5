"""Issue 23 (the second red-team pass), items 9-16: careless and hostile inputs to the tools.

Every case is a user error or a damaged file: ONE line on stderr, exit 2 (3 where the machine,
not the input, failed), no traceback, no hang, nothing lost or half-written. Expectations are
the stated error contract, limits read from their source (the FMU's C header), files damaged
in the test itself (gzip members cut and bit-flipped, zlib's own view of them), and the
permutation count of the derangements computed here (the subfactorial recurrence).
"""
from __future__ import annotations

import gzip
import math
import os
import re
import socket
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"


def one_line(rc: int, err: str, *fragments: str, code: int = 2) -> str:
    assert rc == code, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    assert "Traceback" not in err and "error" in err, err
    for f in fragments:
        assert f in err, (f, err)
    return err.strip()


def _plant(tmp_path: Path, **plant) -> Path:
    f = tmp_path / "s.toml"
    body = "".join(f"{k} = {v!r}\n" for k, v in plant.items())
    f.write_text(f'[run]\nname = "p"\nduration = 0.01\n[[robots]]\n[robots.plant]\n{body}')
    return f


# -- item 14: what validates must run: the FMU's substep limit, plants that leave the sensor range ----

def _max_substeps() -> float:
    text = (ROOT / "plant_fmus" / "c" / "config.h").read_text()
    return float(re.search(r"#define\s+WMR_MAX_SUBSTEPS\s+([0-9.eE+]+)", text).group(1))


def test_a_solver_step_the_fmu_cannot_take_is_refused_at_load(tmp_path):
    out = tmp_path / "o"
    rc, _, err = run_cli(["run", str(_plant(tmp_path, h_max=1e-12)), "--out", str(out), "--quiet"])
    one_line(rc, err, "robots[0].plant.h_max", "substeps")
    assert not out.exists()
    # the boundary is the FMU's own limit (plant_fmus/c/config.h), ceil(dt / h_max - 1e-9) substeps
    n = _max_substeps()
    dt = 0.002
    load_scenario(_plant(tmp_path, h_max=dt / n))  # exactly the limit: accepted (not run: 1e8 substeps)
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.plant\.h_max"):
        load_scenario(_plant(tmp_path, h_max=dt / (n + 2)))
    # the limit follows run.dt (a sweep axis changes it)
    sc = load_scenario(_plant(tmp_path, h_max=1e-10))
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.plant\.h_max"):
        sc.with_overrides({"run.dt": 0.05, "run.record_period": 0.05, "run.duration": 0.1})


@pytest.mark.parametrize("field,value", [("d_v", 1e12), ("d_w", 1e6), ("d_w", 1e12)])
def test_a_plant_driven_beyond_its_sensor_frame_ends_the_run_in_one_line(tmp_path, field, value):
    """Absurd disturbance amplitudes validate (they are physics), but the state leaves what the
    sensor frame can carry: one line naming the robot, nothing written. (An absurd Coulomb
    friction does not: with stick-slip the robot sticks, `test_an_enormous_friction_sticks`.)"""
    out = tmp_path / "o"
    rc, _, err = run_cli(["run", str(_plant(tmp_path, **{field: value})), "--out", str(out), "--quiet"])
    one_line(rc, err, "robot1", "sensor frame", "robots[0].plant")
    assert not out.exists()


def test_an_enormous_friction_sticks_the_robot_where_it_stands(tmp_path, fmu_path):
    """f_v = 1e12 N: static friction takes up any force the motors make (|F| <= f_v), so the
    robot starts at rest and never moves (the stick rule of the plant, docs/fmu.md)."""
    from wmr_cosim.cosim.step.lockstep import Cosimulation

    def poses(**plant):
        sc = load_scenario(_plant(tmp_path, **plant)).replace_run(duration=0.2)
        with Cosimulation(sc, fmu_path=fmu_path) as sim:
            sim.run()
            tr = sim.trace
            n = tr.n
            return sc.robots[0].initial_pose(), tr.x[0, :n].copy(), tr.y[0, :n].copy(), tr.u[0, :n].copy()

    pose0, x, y, u = poses(f_v=1e12)
    assert len(x) > 10 and (x == pose0[0]).all() and (y == pose0[1]).all()
    assert np.abs(u).max() > 1.0  # the controller does push (it sees the error grow)
    _, x, y, _ = poses()
    assert np.ptp(x) + np.ptp(y) > 1e-3  # the same robot with its default friction moves


# -- item 15: an output the kernel refuses: one line before anything is done ------------------------

LONG = "a" * 300
# root "may write" in /proc and /sys (os.access says yes); the kernel refuses the file or directory
KERNEL_REFUSES = ["/proc/wmr-x", "/sys/wmr-x", "/proc/self/wmr-x"]


@pytest.mark.parametrize("out", [*KERNEL_REFUSES, "LONG", "LONG/sub", "/sys/kernel"])
def test_build_fmu_out_that_cannot_be_created_is_one_line(tmp_path, out):
    out = str(tmp_path / LONG) + out[4:] if out.startswith("LONG") else out
    existed = os.path.lexists(out)
    rc, _, err = run_cli(["build-fmu", "--out", out])
    one_line(rc, err, "--out")
    assert not os.path.lexists(Path(out) / "WMRPlant.fmu") if existed else not os.path.lexists(out)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run") / "r"
    rc, _, err = run_cli(["run", str(COOP), "--duration", "0.02", "--quiet", "--out", str(d)])
    assert rc == 0, err
    return d


def _not_regular(tmp_path: Path, kind: str) -> Path:
    p = tmp_path / f"target-{kind}.asc"
    if kind == "fifo":
        os.mkfifo(p)
    else:
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(p))
        s.close()
    return p


@pytest.mark.parametrize("cmd", ["compare", "export-log", "controller-stats", "controller-records"])
@pytest.mark.parametrize("where", [*KERNEL_REFUSES, "LONG", "fifo", "socket"])
def test_file_outputs_the_kernel_refuses_or_that_are_no_files_are_one_line(tmp_path, small_run, cmd, where):
    """A file output in /proc or /sys, a name longer than NAME_MAX, or an existing FIFO or socket
    (never replaced: as root, a rename onto /dev/full replaces the device): one line, exit 2,
    before anything runs; the FIFO or socket is still there."""
    if where == "LONG":
        target = tmp_path / (LONG + ".asc")
    elif where in ("fifo", "socket"):
        target = _not_regular(tmp_path, where)
    else:
        target = Path(where + ".asc")
    args = {"compare": ["compare", str(small_run), "--out", str(target)],
            "export-log": ["export-log", str(small_run), "--to", "asc", "--out", str(target)],
            "controller-stats": ["controller", "--scenario", str(COOP), "--robot", "1", "--bus", "virtual://x",
                                 "--idle-timeout", "0.5", "--stats", str(target)],
            "controller-records": ["controller", "--scenario", str(COOP), "--robot", "1", "--bus", "virtual://x",
                                   "--idle-timeout", "0.5", "--records", str(target)]}[cmd]
    import sys

    had = "asammdf" in sys.modules
    try:
        rc, _, err = run_cli(args)
    finally:  # (`wmr-cosim controller` hides asammdf for its process: not for the tests after this one)
        if not had and sys.modules.get("asammdf", 0) is None:
            del sys.modules["asammdf"]
    one_line(rc, err, "--out" if not cmd.startswith("controller") else "--" + cmd.split("-")[1])
    if where in ("fifo", "socket"):
        assert not target.is_file() and os.path.lexists(target)
    else:
        assert not os.path.lexists(target)


@pytest.mark.parametrize("cmd", ["paper", "study", "sweep"])
@pytest.mark.parametrize("where", [*KERNEL_REFUSES, "LONG"])
def test_results_directories_the_kernel_refuses_are_one_line(tmp_path, cmd, where):
    out = str(tmp_path / LONG) if where == "LONG" else where
    args = {"paper": ["paper", "--duration", "0.03"],
            "study": ["study", str(ROOT / "studies" / "diverse-trajectories"), "--duration", "0.03"],
            "sweep": ["sweep", str(ROOT / "studies" / "gamma-period.toml")]}[cmd]
    rc, _, err = run_cli([*args, "--out", out, "--workers", "1", "--quiet"])
    one_line(rc, err, Path(out).name[:20])
    assert not os.path.lexists(out)


# -- item 16: compare on damaged run directories; knowledge paths that are no files ------------------

def _damaged_copy(src: Path, dst: Path, name: str, damage) -> Path:
    import shutil

    shutil.copytree(src, dst)
    p = dst / name
    data = bytearray(p.read_bytes())
    p.write_bytes(bytes(damage(data)))
    return dst


def test_compare_on_a_truncated_recording_is_one_line_and_nothing_else(tmp_path, small_run):
    """Rerun warns (RerunWarning on stderr) before it fails on a cut file: only the one line
    (a process of its own: pytest would catch the warning)."""
    import subprocess
    import sys

    d = _damaged_copy(small_run, tmp_path / "cut", "trace.rrd", lambda b: b[:1000])
    res = subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", "compare", str(d), "--out",
                          str(tmp_path / "c.rrd")], capture_output=True, text=True, timeout=300, cwd=ROOT)
    one_line(res.returncode, res.stderr, "trace.rrd")
    assert not (tmp_path / "c.rrd").exists()


_SCAN = """
import random, sys, warnings
warnings.simplefilter("ignore")
from rerun.chunk import RrdReader
src = open(sys.argv[1], "rb").read()
rng = random.Random(23)
for _ in range(int(sys.argv[3])):
    off = rng.randrange(len(src))
    b = bytearray(src)
    b[off] ^= 0xFF
    open(sys.argv[2], "wb").write(b)
    print(off, flush=True)
    try:
        list(RrdReader(sys.argv[2]).stream().filter(content=["+ /bus/**", "- /bus/load", "+ /events"]).to_chunks())
    except Exception:
        pass
"""


def test_compare_survives_a_recording_that_crashes_rerun(tmp_path, small_run):
    """Rerun's reader (Rust) aborts the whole process (a panic in one of its threads, SIGABRT) on
    some single flipped bytes of a recording (1 in 20-50 here). A child process finds such a
    flip (seeded offsets, the first whose reading kills it); `compare` on that run directory is
    one line naming the file, exit 2, no recording written."""
    import shutil
    import subprocess
    import sys

    d = tmp_path / "flipped"
    shutil.copytree(small_run, d)
    res = subprocess.run([sys.executable, "-c", _SCAN, str(small_run / "trace.rrd"), str(d / "trace.rrd"), "400"],
                         capture_output=True, text=True, timeout=300)
    if res.returncode == 0:
        pytest.skip("no flipped byte of 400 crashes Rerun's reader any more (the reader was hardened)")
    assert res.returncode < 0, res.stderr[-500:]  # killed by a signal (SIGABRT)
    out = tmp_path / "c.rrd"
    cmp = subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", "compare", str(d), "--out", str(out)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    one_line(cmp.returncode, cmp.stderr, "trace.rrd", "crashed")
    assert not out.exists()


def _trace_npz(src: Path, dst: Path, **change) -> Path:
    import shutil

    import numpy as np

    shutil.copytree(src, dst)
    with np.load(dst / "trace.npz", allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data.update(change)
    np.savez(dst / "trace.npz", **data)
    return dst


def test_compare_on_inconsistent_trace_arrays_is_one_line(tmp_path, small_run):
    """Archives that are whole (their CRCs hold) but whose arrays lie: a capacity of 10^13 samples,
    metadata that is not JSON, no robot names, a string where sizes belong."""
    import numpy as np

    cases = {"huge": {"capacity": np.array([10 ** 13, 10, 4], dtype=np.int64)},
             "negative": {"capacity": np.array([-5, 10, 4], dtype=np.int64)},
             "meta": {"meta_json": np.array("{not json")},
             "names": {"names": np.array([], dtype=np.str_)},
             "sizes": {"capacity": np.array(["a", "b", "c"])}}
    for name, change in cases.items():
        d = _trace_npz(small_run, tmp_path / name, **change)
        rc, _, err = run_cli(["compare", str(d), "--out", str(tmp_path / "c.rrd")])
        one_line(rc, err, "trace.npz")


def test_compare_on_a_zip_member_python_cannot_read_is_one_line(tmp_path, small_run):
    """Flag bits of a zip member that Python's zipfile does not implement (NotImplementedError),
    and an encrypted member (RuntimeError): one line."""
    def flag(bit: int):
        def damage(b):
            i = bytes(b).find(b"PK\x03\x04")  # the first local file header: general purpose flags at +6
            b[i + 6] |= bit
            j = bytes(b).find(b"PK\x01\x02")  # and in the central directory (+8)
            b[j + 8] |= bit
            return b
        return damage

    for name, bit in (("patched", 0x20), ("encrypted", 0x01)):
        d = _damaged_copy(small_run, tmp_path / name, "trace.npz", flag(bit))
        rc, _, err = run_cli(["compare", str(d), "--out", str(tmp_path / "c.rrd")])
        one_line(rc, err, "trace.npz")


@pytest.mark.parametrize("target", ["/dev/zero", "dir", "fifo"])
def test_a_knowledge_path_that_is_no_file_is_named_as_such(tmp_path, target):
    if target == "dir":
        target = str(tmp_path)
    elif target == "fifo":
        target = str(tmp_path / "k.fifo")
        os.mkfifo(target)
    f = tmp_path / "s.toml"
    f.write_text(f'[run]\nlearning = "static"\nknowledge = "{target}"\nduration = 0.01\n')
    rc, _, err = run_cli(["run", str(f), "--out", str(tmp_path / "o"), "--quiet"])
    msg = one_line(rc, err, "run.knowledge", "not a regular file")
    assert "not found" not in msg


# -- items 9 and 10: the real-time log's time stamps; export-log on damaged logs ---------------------

class _NullBus:
    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return None

    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        pass


def test_the_plant_side_stamps_received_frames_with_its_own_clock(tmp_path):
    """A node can put any time stamp into its frames (shm:// carries the sender's f64; the relay
    preserves it): inf, nan, 1e300, a negative time. The plant side's log gets the time the plant
    side received each frame, and the log exports to BLF."""
    import time

    import can

    from wmr_cosim.bus.catalog import Catalog
    from wmr_cosim.bus.log import convert_log
    from wmr_cosim.cosim.hil.realtime import PlantLoop
    from wmr_cosim.cosim.run import fit_window

    cat = Catalog()
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.1)).with_overrides({"run.realtime": True})
    log = tmp_path / "bus.log.gz"
    loop = PlantLoop(sc, _NullBus(), log_path=log)
    hostile = [math.inf, math.nan, -math.inf, 1e300, -5.0, None]
    t0 = time.time()
    try:
        clock = loop.clock
        clock.s.bridge.begin(0)
        for i, ts in enumerate(hostile):
            m = cat.encode_command(i % 3, 0, 1.0, -1.0)
            m.timestamp = ts
            clock.on_frame(m)
            hb = cat.encode_heartbeat(i % 3, 0, "ready")
            hb.timestamp = ts
            clock.on_frame(hb)
            other = can.Message(arbitration_id=0x7AB, data=b"\x01", is_fd=True, timestamp=ts)  # no kind
            clock.on_frame(other)
        h = cat.encode_hello(0, sc.n_robots, sc.run.dt, clock.hello["hash"])
        h.timestamp = math.nan
        clock.on_hello(h)
        clock._flush_log()
    finally:
        loop.close()
    t1 = time.time()
    got = [m.timestamp for m in can.LogReader(str(log))]
    assert len(got) >= 3 * len(hostile) + 1
    assert all(math.isfinite(t) and t0 - 1 <= t <= t1 + 1 for t in got), got
    assert convert_log(log, tmp_path / "bus.blf") == len(got)


@pytest.fixture(scope="module")
def format_runs(tmp_path_factory) -> dict[str, Path]:
    """One 0.02 s lockstep run per log format (the lockstep logs are deterministic: mtime 0 in gzip)."""
    out = {}
    base = tmp_path_factory.mktemp("formats")
    for fmt in ("log.gz", "log", "asc", "blf", "mf4"):
        f = base / f"{fmt}.toml"
        f.write_text(f'[run]\nname = "f"\nduration = 0.02\n[bus]\nlog = "bus.{fmt}"\n')
        rc, _, err = run_cli(["run", str(f), "--out", str(base / fmt.replace(".", "-")), "--quiet"])
        assert rc == 0, err
        out[fmt] = base / fmt.replace(".", "-")
    return out


def test_export_log_of_a_corrupt_deflate_block_is_one_line(tmp_path, format_runs):
    """One byte flipped in the middle of bus.log.gz's compressed data: zlib.error in the reader."""
    import shutil

    d = tmp_path / "run"
    shutil.copytree(format_runs["log.gz"], d)
    good = (d / "bus.log.gz").read_bytes()
    for off in range(len(good) // 2, len(good)):  # the first flip from the middle on that zlib calls a bad block
        raw = bytearray(good)
        raw[off] ^= 0xFF
        try:
            gzip.decompress(bytes(raw))
        except zlib.error:
            break
        except (gzip.BadGzipFile, EOFError):  # a block that decodes, with the wrong CRC: not this case
            continue
    else:
        pytest.fail("no single flipped byte gives a zlib.error")
    (d / "bus.log.gz").write_bytes(bytes(raw))
    for to in ("blf", "asc", "mf4"):
        rc, _, err = run_cli(["export-log", str(d), "--to", to])
        one_line(rc, err, "bus.log.gz")
        assert not (d / f"bus.{to}").exists()


@pytest.mark.parametrize("fmt", ["log.gz", "log", "asc", "blf", "mf4"])
def test_export_log_of_damaged_logs_of_every_format_is_one_line_or_a_log(tmp_path, format_runs, fmt):
    """Cuts and seeded bit flips of every format the runs write: exit 0 with nothing on stderr
    (the damage is in a frame's data bytes) or one line, exit 2; never a traceback, never
    "Exception ignored in" (asammdf's half-opened objects)."""
    import random
    import shutil
    import subprocess
    import sys

    src = format_runs[fmt] / f"bus.{fmt}"
    size = src.stat().st_size
    rng = random.Random(10)
    cases = [("cut", 0), ("cut", 11), ("cut", size // 3), ("cut", size - 1)]
    cases += [("flip", rng.randrange(size)) for _ in range(6)] + [("junk", 0)]
    dirs = []
    for i, (kind, at) in enumerate(cases):
        d = tmp_path / f"c{i}"
        shutil.copytree(format_runs[fmt], d)
        p = d / src.name
        b = bytearray(p.read_bytes())
        if kind == "cut":
            b = b[:at]
        elif kind == "flip":
            b[at] ^= 0xFF
        else:
            b = bytearray(random.Random(i).randbytes(5000))
        p.write_bytes(bytes(b))
        dirs.append(d)
    to = "log" if fmt in ("blf", "mf4") else "blf"
    # one interpreter for every case (stderr as the process writes it: warnings and finalizers too)
    code = ("import sys, io, contextlib\nfrom wmr_cosim.cosim import cli\n"
            "for d in sys.argv[2:]:\n"
            "    rc = cli.main(['export-log', d, '--to', sys.argv[1]])\n"
            "    sys.stdout.write(f'@@ {rc}\\n'); sys.stdout.flush(); sys.stderr.write('@@\\n'); sys.stderr.flush()\n")
    res = subprocess.run([sys.executable, "-c", code, to, *map(str, dirs)], capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    rcs = [int(line.split()[1]) for line in res.stdout.splitlines() if line.startswith("@@ ")]
    errs = res.stderr.split("@@\n")[:-1]
    assert len(rcs) == len(errs) == len(dirs), (rcs, res.stderr[-2000:])
    for (kind, at), rc, err in zip(cases, rcs, errs):
        assert (rc == 0 and err == "") or (rc == 2 and err.count("\n") == 1 and "Traceback" not in err
                                           and "Exception ignored" not in err), (kind, at, rc, err)


@pytest.mark.parametrize("stamp", ["inf", "nan", "-inf", "9" * 300 + ".0", "1e20"])
def test_export_log_refuses_a_time_stamp_no_format_holds(tmp_path, format_runs, stamp):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(format_runs["log"], d)
    (d / "bus.log").write_text(f"(1.000000) vcan0 010##10000000A R\n({stamp}) vcan0 010##10000000B R\n")
    for to in ("blf", "asc", "mf4", "log.gz"):
        rc, _, err = run_cli(["export-log", str(d), "--to", to])
        one_line(rc, err, "frame 2", "time stamp")
        assert not (d / f"bus.{to}").exists()
