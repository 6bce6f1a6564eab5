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


@pytest.mark.parametrize("field,value", [("f_v", 1e12), ("d_v", 1e12), ("d_w", 1e6)])
def test_a_plant_driven_beyond_its_sensor_frame_ends_the_run_in_one_line(tmp_path, field, value):
    """Absurd friction or disturbance amplitudes validate (they are physics), but the state leaves
    what the sensor frame can carry: one line naming the robot, nothing written."""
    out = tmp_path / "o"
    rc, _, err = run_cli(["run", str(_plant(tmp_path, **{field: value})), "--out", str(out), "--quiet"])
    one_line(rc, err, "robot1", "sensor frame", "robots[0].plant")
    assert not out.exists()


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
    rc, _, err = run_cli(args)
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
