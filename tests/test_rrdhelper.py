"""The recording helper process (`cosim.records.rrdhelper`): its job round-trips, the recording it
writes holds what the in-process writer's holds, its errors reach the run, and it never leaves a
file or a process behind."""
from __future__ import annotations

import errno
import math
import os
from pathlib import Path

import numpy as np
import pytest
from test_recorder import entity_paths, read_series, small_trace

from wmr_cosim.cosim.records import rrdhelper
from wmr_cosim.cosim.records.recorder import write_recording
from wmr_cosim.cosim.records.sampler import TextLog


def _job() -> dict:
    t = np.array([0.0, 0.5, 1.0])
    return dict(bounds=[0.35, 0.35, 1.5, 1.2], recording_id="helper-test",
                extra_scalars={"lost": (t, np.array([0.0, 1.0, 3.0])),
                               "bus/latency/sensor": (t, np.array([[1.0, 2.0, 3.0]] * 3), ("p50", "p90", "max")),
                               "bus/exchange_log": TextLog(t, ["a", "b é", "c"], ["INFO", "WARN", "INFO"])},
                events=[(0.2, "start", "INFO"), (1.5, "robot2 missed a deadline", "WARN")],
                metrics={"rms": 1.5, "nan": float("nan"), "robots": {"robot1": {"w_norm": [1.0, 2.0]}}, "n": 3},
                scenario_toml='[run]\nname = "x"\n')


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def test_a_job_round_trips_without_pickle():
    job = _job()
    text, arrays = rrdhelper.encode_job(job)
    assert all(isinstance(v, np.ndarray) and not v.dtype.hasobject for v in arrays.values())
    back = rrdhelper.decode_job(text, arrays)
    assert _same(job, back) and isinstance(back["extra_scalars"]["bus/exchange_log"], TextLog)
    with pytest.raises(TypeError, match="extra_scalars.x"):
        rrdhelper.encode_job({"extra_scalars": {"x": object()}})


def test_the_helper_writes_what_this_process_writes(tmp_path):
    tr = small_trace(n=60)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    write_recording(tmp_path / "a" / "trace.rrd", tr.truncated(), **_job())
    stage = tmp_path / "b"
    tr.truncated().save_npz(stage / "trace.npz")
    helper = rrdhelper.start(always=True)
    assert helper is not None
    with helper:
        assert helper.write(stage, **_job()) is True
    assert helper.proc.returncode == 0
    assert sorted(p.name for p in stage.iterdir()) == ["trace.npz", "trace.rrd"]  # the job's files are gone
    a, b = tmp_path / "a" / "trace.rrd", stage / "trace.rrd"
    assert entity_paths(a) == entity_paths(b)
    for entity in ("/robot1/pose/theta", "/robot3/u/u_L", "/robot2/z/z31", "/extra/lost", "/weights/robot2/w_norm1"):
        ta, va = read_series(a, entity)
        tb, vb = read_series(b, entity)
        assert len(ta) > 0 and np.array_equal(ta, tb) and va == vb, entity


def test_any_directory_name_a_run_may_have(tmp_path):
    """Names that are not UTF-8 or hold spaces go to the helper as bytes; one with a newline,
    which the one-line job cannot carry, is written by the run itself."""
    for name in (b"caf\xe9 run", b"a\nb"):
        stage = tmp_path / os.fsdecode(name)
        stage.mkdir()
        small_trace(n=10).truncated().save_npz(stage / "trace.npz")
        with rrdhelper.start(always=True) as helper:
            done = helper.write(stage, **_job())
        assert done is (b"\n" not in name)
        assert (stage / "trace.rrd").exists() is done
        assert sorted(p.name for p in stage.iterdir()) == ["trace.npz"] + (["trace.rrd"] if done else [])


def test_a_helper_error_is_raised_in_the_run_and_leaves_no_job_behind(tmp_path):
    stage = tmp_path
    small_trace(n=10).truncated().save_npz(stage / "trace.npz")
    (stage / "trace.rrd").mkdir()  # the recording cannot be written: a directory is in its place
    with rrdhelper.start(always=True) as helper:
        with pytest.raises((OSError, RuntimeError), match="trace.rrd"):
            helper.write(stage, **_job())
    assert helper.proc.returncode != 0
    assert sorted(p.name for p in stage.iterdir()) == ["trace.npz", "trace.rrd"]


def test_an_oserror_of_the_helper_is_that_oserror(tmp_path, monkeypatch):
    """What the helper reports as an OSError ("oserror <errno> <text>") is raised as one, with the
    recording's path: a full disk stays ENOSPC for the run's storage-error message."""
    class Proc:
        returncode = 1

        def poll(self):
            return None

        def communicate(self, data):
            return f"oserror {errno.ENOSPC} No space left on device\n".encode(), b""

    small_trace(n=10).truncated().save_npz(tmp_path / "trace.npz")
    with pytest.raises(OSError) as ei:
        rrdhelper.RrdHelper(Proc()).write(tmp_path, **_job())
    assert ei.value.errno == errno.ENOSPC and ei.value.filename == str(tmp_path / "trace.rrd")


def test_a_helper_that_is_gone_leaves_the_recording_to_the_run(tmp_path):
    helper = rrdhelper.start(always=True)
    helper.proc.kill()
    helper.proc.wait()
    assert helper.write(tmp_path, **_job()) is False  # the caller writes it itself
    assert list(tmp_path.iterdir()) == []


def test_no_helper_where_it_would_not_save_time(monkeypatch):
    import sys

    from wmr_cosim.errors import UserError

    monkeypatch.setenv(rrdhelper.ENV, "auto")  # (the suite sets never)
    assert "rerun" in sys.modules and rrdhelper.start() is None  # (this test process has Rerun)
    monkeypatch.setenv(rrdhelper.ENV, "always")
    with rrdhelper.start() as helper:
        assert helper.proc.poll() is None
    monkeypatch.setenv(rrdhelper.ENV, "sometimes")
    with pytest.raises(UserError, match=r"^\$WMR_COSIM_RRD_HELPER: must be auto, always or never, got 'sometimes'$"):
        rrdhelper.start()
    monkeypatch.setenv(rrdhelper.ENV, "auto")
    monkeypatch.delitem(sys.modules, "rerun")
    monkeypatch.setattr(rrdhelper.os, "getloadavg", lambda: (0.2, 0.2, 0.2))
    monkeypatch.setattr(rrdhelper.os, "cpu_count", lambda: 1)
    assert rrdhelper.start() is None  # one core
    monkeypatch.setattr(rrdhelper.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(rrdhelper.os, "getloadavg", lambda: (1.6, 1.0, 1.0))
    assert rrdhelper.start() is None  # two cores, both busy
    monkeypatch.setattr(rrdhelper.os, "getloadavg", lambda: (0.4, 1.0, 1.0))
    with rrdhelper.start() as helper:  # one to spare
        assert helper.proc.poll() is None


def test_a_helper_without_a_job_ends_when_closed():
    helper = rrdhelper.start(always=True)
    helper.close()
    assert helper.proc.returncode is not None  # gone (killed: it held nothing)
    helper.close()  # (twice: nothing more)


def test_the_run_command_gives_its_recording_to_the_helper_and_a_bad_scenario_kills_it(tmp_path, monkeypatch):
    """`wmr-cosim run` starts the helper first; a run's recording comes from it (the in-process
    writer is not called), and a scenario error still ends in its one line with the helper gone."""
    from wmr_cosim.cosim import cli
    from wmr_cosim.cosim.records import recorder

    started = []
    real_start = rrdhelper.start

    def start(**kw):  # (this test process has Rerun, so the command would not start one)
        started.append(real_start(always=True))
        return started[-1]

    monkeypatch.setattr(rrdhelper, "start", start)
    monkeypatch.setattr(recorder, "write_recording", lambda *a, **k: pytest.fail("written in the run's process"))
    scn = Path(__file__).resolve().parents[1] / "scenarios" / "paper-cooperative.toml"
    assert cli.main(["run", str(scn), "--duration", "0.02", "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert started[0].proc.returncode == 0 and (tmp_path / "run" / "trace.rrd").stat().st_size > 0
    assert entity_paths(tmp_path / "run" / "trace.rrd") >= {"/robot1/pose/theta", "/robot3/u/u_L"}
    bad = tmp_path / "bad.toml"
    bad.write_text(scn.read_text().replace("dt = 0.002", "dt = -1.0"))
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    assert started[1].proc.returncode is not None and not (tmp_path / "bad").exists()
