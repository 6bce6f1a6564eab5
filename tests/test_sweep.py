"""Sweeps (`wmr-cosim sweep`, cosim/studies/sweep.py) on the executor (cosim/studies/executor.py, Dask distributed)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from conftest import run_cli
from wmr_cosim.cosim.run import run_scenario
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.studies.sweep import SweepError, flatten, load_sweep, resolve_points, run_sweep

ROOT = Path(__file__).resolve().parent.parent
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
SHORT = 0.06  # s simulated per point: 30 steps


def _sweep(tmp_path: Path, axes: str, *, extra: str = "", name: str = "s", overrides: str = "") -> Path:
    f = tmp_path / f"{name}.toml"
    f.write_text(f'[sweep]\nname = "{name}"\nbase = "{COOP}"\n{extra}\n'
                 f'[overrides]\n"run.duration" = {SHORT}\n{overrides}\n[axes]\n{axes}\n')
    return f




def _rows(out: Path) -> list[dict]:
    t = pq.read_table(out / "results.parquet").to_pylist()
    c = pacsv.read_csv(out / "results.csv").to_pylist()
    assert len(t) == len(c)
    return t


def _same_metrics(a: dict, b: dict) -> None:
    fa, fb = flatten(a), flatten(b)
    for k in ("wall_s", "rtf"):
        fa.pop(k, None)
        fb.pop(k, None)
    assert fa == fb


def test_grid_sweep_on_two_workers_gives_one_row_per_point_with_the_runs_metrics(tmp_path):
    f = _sweep(tmp_path, '"controller.gamma_w" = [150.0, 600.0]\n"controller.k1" = [1.0, 1.3]\n')
    rc, text, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--workers", "2"])
    assert rc == 0, err
    rows = _rows(tmp_path / "o")
    assert len(rows) == 4 and {r["status"] for r in rows} == {"ok"}
    assert sorted((r["axis.controller.gamma_w"], r["axis.controller.k1"]) for r in rows) == \
        [(150.0, 1.0), (150.0, 1.3), (600.0, 1.0), (600.0, 1.3)]
    assert err.count("/4 runs)") == 4 and "\r" not in err  # progress (not a terminal): a line per finished point
    # each row's metrics are those of its run directory, and those of the same scenario run directly
    sc = load_scenario(COOP).with_overrides({"run.duration": SHORT, "run.knowledge_window": [0.9 * SHORT, SHORT],
                                             "controller.gamma_w": 600.0, "controller.k1": 1.0})
    direct = run_scenario(sc, tmp_path / "direct")
    row = next(r for r in rows if r["axis.controller.gamma_w"] == 600.0 and r["axis.controller.k1"] == 1.0)
    m = json.loads((tmp_path / "o" / row["run_dir"] / "metrics.json").read_text())
    assert m["scenario_sha256"] == sc.sha256()
    _same_metrics(m, direct)
    assert row["metrics.robots.robot2.pos_rms_m"] == pytest.approx(direct["robots"]["robot2"]["pos_rms_m"], rel=0, abs=0)
    assert (tmp_path / "o" / "report.md").read_text().count("![") >= 2 * 3


def test_rerun_skips_finished_points_and_a_killed_sweep_resumes(tmp_path):
    f = _sweep(tmp_path, '"controller.gamma_w" = [100.0, 200.0, 300.0, 400.0]\n')
    out = tmp_path / "o"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "wmr_cosim.cosim.cli", "sweep", str(f), "--out", str(out),
                             "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    # kill it once the first point has finished (its line on stderr), before the last one
    line = ""
    while "1/4" not in line:
        line = proc.stderr.readline()
        assert line, "the sweep ended without reporting a point"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done_before = {p.name: (p / "metrics.json").stat().st_mtime_ns for p in (out / "runs").iterdir()
                   if (p / "metrics.json").is_file()}
    assert 1 <= len(done_before) < 4
    rc, _, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1"])
    assert rc == 0, err
    rows = _rows(out)
    assert [r["status"] for r in rows].count("reused") == len(done_before)
    assert [r["status"] for r in rows].count("ok") == 4 - len(done_before)
    for name, mtime in done_before.items():  # finished runs are not run again
        assert (out / "runs" / name / "metrics.json").stat().st_mtime_ns == mtime
    rc, _, _ = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])
    assert rc == 0 and {r["status"] for r in _rows(out)} == {"reused"}
    # a scheduler that cannot be reached: one line, exit 2, before anything is written, so the finished
    # sweep's tables stay byte for byte, and a new --out is not created
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]  # free, and nothing listens on it once closed
    before = {n: (out / n).read_bytes() for n in ("results.csv", "results.parquet", "sweep.json")}
    for target in (out, tmp_path / "new"):
        rc, _, err = run_cli(["sweep", str(f), "--out", str(target), "--scheduler", f"tcp://127.0.0.1:{port}"])
        assert rc == 2 and err.strip().startswith("wmr-cosim: error: --scheduler: cannot connect") \
            and len(err.strip().splitlines()) == 1, err
    assert {n: (out / n).read_bytes() for n in before} == before
    assert not (tmp_path / "new").exists()


def test_bad_points_are_refused_up_front_or_recorded(tmp_path):
    f = _sweep(tmp_path, '"controller.gamma_w" = [300.0, -1.0]\n')
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o")])
    assert rc == 2 and err.count("\n") == 1 and "point 1 (controller.gamma_w=-1)" in err and \
        "controller.gamma_w" in err, err
    assert not (tmp_path / "o").exists()  # nothing ran
    rc, text, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--workers", "1", "--skip-invalid"])
    assert rc == 1
    rows = _rows(tmp_path / "o")
    assert [r["status"] for r in rows] == ["ok", "invalid"]
    assert rows[1]["error"].startswith("controller.gamma_w:") and rows[1]["metrics.steps"] is None
    assert "invalid 1" in text


def test_a_point_that_fails_at_run_time_is_recorded_and_the_sweep_goes_on(tmp_path):
    """Static runs need knowledge: a knowledge file that exists (so the point validates) but is not
    one fails when its run loads it; the other point runs."""
    bad = tmp_path / "not-knowledge.npz"
    bad.write_bytes(b"PK\x03\x04 not a zip")
    good = tmp_path / "ok"
    sc = load_scenario(COOP).with_overrides({"run.duration": SHORT, "run.knowledge_window": [0.9 * SHORT, SHORT]})
    run_scenario(sc, good)
    f = _sweep(tmp_path, f'"run.knowledge" = ["{good / "knowledge.npz"}", "{bad}"]\n',
               overrides='"run.learning" = "static"\n')
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--workers", "1"])
    assert rc == 1
    rows = _rows(tmp_path / "o")
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert "not-knowledge" in rows[1]["error"] and "\n" not in rows[1]["error"]
    assert "FAILED" in err


def test_random_and_zip_modes_and_repetitions(tmp_path):
    f = _sweep(tmp_path, '"controller.gamma_w" = {log_uniform = [100.0, 1000.0]}\n"run.seed" = {integers = [0, 9]}\n'
                         '"bus.weight_period" = [0.1, 0.2]\n', extra='mode = "random"\nsamples = 5\nseed = 3\n')
    sw = load_sweep(f)
    pts = resolve_points(sw)
    again = resolve_points(load_sweep(f))
    assert [p.values for p in pts] == [p.values for p in again]  # seeded
    assert len(pts) == 5 and all(100.0 <= p.values["controller.gamma_w"] <= 1000.0 for p in pts)
    assert all(p.values["bus.weight_period"] in (0.1, 0.2) and 0 <= p.values["run.seed"] <= 9 for p in pts)
    assert all(p.scenario.controller.gamma_w == p.values["controller.gamma_w"] for p in pts)
    f = _sweep(tmp_path, '"controller.k1" = [1.0, 1.2, 1.4]\n"controller.k2" = [1.5, 1.6, 1.7]\n',
               extra='mode = "zip"\nrepeat = 2\n', name="z")
    pts = resolve_points(load_sweep(f))
    assert [(p.index, p.rep, p.scenario.controller.k1, p.scenario.controller.k2, p.scenario.run.seed) for p in pts] == \
        [(0, 0, 1.0, 1.5, 0), (0, 1, 1.0, 1.5, 1), (1, 0, 1.2, 1.6, 0), (1, 1, 1.2, 1.6, 1),
         (2, 0, 1.4, 1.7, 0), (2, 1, 1.4, 1.7, 1)]


@pytest.mark.parametrize("text,field", [
    ('[sweep]\nname = "x"\n', "sweep.base"),
    ('[sweep]\nname = "x"\nbase = "nope.toml"\n[axes]\n"run.seed" = [1]\n', "sweep.base"),
    ('[sweep]\nname = "x y"\nbase = "BASE"\n[axes]\n"run.seed" = [1]\n', "sweep.name"),
    ('[sweep]\nname = "x"\nbase = "BASE"\nmode = "cube"\n[axes]\n"run.seed" = [1]\n', "sweep.mode"),
    ('[sweep]\nname = "x"\nbase = "BASE"\n', "axes"),
    ('[sweep]\nname = "x"\nbase = "BASE"\n[axes]\n"run.seed" = 3\n', "axes.run.seed"),
    ('[sweep]\nname = "x"\nbase = "BASE"\n[axes]\n"run seed" = [1]\n', "axes.run seed"),
    ('[sweep]\nname = "x"\nbase = "BASE"\nmode = "zip"\n[axes]\n"run.seed" = [1, 2]\n"controller.k1" = [1.0]\n',
     "axes"),
    ('[sweep]\nname = "x"\nbase = "BASE"\nmode = "random"\n[axes]\n"run.seed" = [1]\n', "sweep.samples"),
    ('[sweep]\nname = "x"\nbase = "BASE"\nmode = "random"\nsamples = 2\n[axes]\n"controller.k1" = {uniform = [2, 1]}\n',
     "axes.controller.k1.uniform"),
    ('[sweep]\nname = "x"\nbase = "BASE"\nrepeat = 0\n[axes]\n"run.seed" = [1]\n', "sweep.repeat"),
    ('[sweep]\nname = "x"\nbase = "BASE"\ncolour = 1\n[axes]\n"run.seed" = [1]\n', "sweep.colour"),
    ('[sweep]\nname = "x"\nbase = "BASE"\n[axes]\n"controller.nonsense" = [1]\n', "controller.nonsense"),
    ('not toml [', "not TOML"),
])
def test_sweep_file_errors_are_one_line_naming_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text.replace("BASE", str(COOP)))
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o")])
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert field in err, err
    assert not (tmp_path / "o").exists()


def test_a_sweep_file_that_is_a_fifo_is_one_line_not_a_hang(tmp_path):
    f = tmp_path / "fifo.toml"
    os.mkfifo(f)  # opening it to read would wait for a writer for ever
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o")])
    assert rc == 2 and err.count("\n") == 1 and "fifo.toml: not a regular file" in err, err
    assert not (tmp_path / "o").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_scheduler_path_runs_on_a_cluster_started_by_hand(tmp_path):
    """A Dask scheduler and one worker as separate processes on 127.0.0.1, as on a cluster."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([str(bindir / "dask"), "worker", addr, "--host", "127.0.0.1", "--nworkers", "1",
                                       "--nthreads", "1", "--no-dashboard", "--local-directory", str(tmp_path / "w")],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(addr, timeout="5s") as c:
                    if c.scheduler_info()["workers"]:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "the hand-started cluster did not come up"
            time.sleep(0.5)
        f = _sweep(tmp_path, '"controller.gamma_w" = [200.0, 400.0]\n')
        rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--scheduler", addr, "--quiet"])
        assert rc == 0, err
        rows = _rows(tmp_path / "o")
        assert [r["status"] for r in rows] == ["ok", "ok"]
        # the worker built its own FMU in its own folder
        assert list((tmp_path / "w").rglob("WMRPlant.fmu"))
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs[::-1]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o2"), "--scheduler", addr])
    assert rc == 2 and "--scheduler" in err and err.count("\n") == 1, err


@pytest.mark.slow  # 20 short runs (1-3 min on 2 cores); benchmarks/bench_paper_workers.py measures the full one
def test_paper_on_two_workers_gives_the_metrics_of_one(tmp_path):
    """The learning runs in parallel, then the static and exchange runs: every metric but the wall
    time is the same as one after the other (each run is deterministic)."""
    from wmr_cosim.cosim.studies.experiments import run_paper

    lines: list[str] = []
    one = run_paper(tmp_path / "one", 0.3, progress=False, log=lambda *a: None, workers=1)
    two = run_paper(tmp_path / "two", 0.3, progress=False, log=lines.append, workers=2)
    assert list(one["experiments"]) == list(two["experiments"]) and len(one["experiments"]) == 10
    for name in one["experiments"]:
        a, b = dict(one["experiments"][name]), dict(two["experiments"][name])
        if name.startswith(("static-", "exchange-")):  # their scenarios name the knowledge file by its path
            a.pop("scenario_sha256"), b.pop("scenario_sha256")
        _same_metrics(a, b)
    assert one["verdicts"] == two["verdicts"]
    assert one["offline_approximation"] == two["offline_approximation"]
    assert sum("wall" in ln for ln in lines) == 10


def _tree(d: Path) -> dict[str, bytes | None]:
    """Every entry under `d` (hidden ones too): relative path -> bytes (files) or None (directories)."""
    out: dict[str, bytes | None] = {}
    for root, dirs, files in os.walk(d):
        for n in dirs:
            out[os.path.relpath(os.path.join(root, n), d)] = None
        for n in files:
            out[os.path.relpath(os.path.join(root, n), d)] = Path(root, n).read_bytes()
    return out


def test_sweep_out_is_never_a_run_directory_one_inside_it_or_one_holding_user_files(tmp_path):
    """`sweep --out` obeys `run`'s rule: a finished run directory, a directory inside one, or one
    holding a file no sweep wrote is one line, exit 2, before anything is written; a new one and the
    sweep's own earlier output are accepted, and a run cannot then be written into the sweep."""
    run_scenario(load_scenario(COOP).with_overrides({"run.duration": SHORT, "run.knowledge_window": [0.9 * SHORT, SHORT]}),
                 tmp_path / "r1")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    f = _sweep(tmp_path, '"controller.gamma_w" = [150.0, 300.0]\n')
    before = _tree(tmp_path)
    for out, fragment in ((tmp_path / "r1", "r1: a run directory (.wmr-run.json)"),
                          (tmp_path / "r1" / "sub", f"inside the run directory {tmp_path / 'r1'}"),
                          (tmp_path / "foreign", "holds 'notes.txt', which no sweep wrote")):
        rc, _, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("wmr-cosim: error: ") and fragment in lines[0], err
    assert _tree(tmp_path) == before  # nothing written, nothing removed
    out = tmp_path / "o"
    rc, text, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])
    assert rc == 0, err
    rc, text, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])
    assert rc == 0 and "reused 2" in text and {r["status"] for r in _rows(out)} == {"reused"}, err
    rc, _, err = run_cli(["run", str(COOP), "--duration", "0.1", "--out", str(out), "--quiet"])
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "which no run wrote" in err, err


@pytest.mark.parametrize("axes,extra,fragment", [
    ('"controller.gamma_w" = [150.0, 150.0]\n', "", "axes.controller.gamma_w: the value 150 is listed twice"),
    ('"controller.gamma_w" = [150.0, 300.0, 150]\n', "", "axes.controller.gamma_w: the value 150 is listed twice"),
    ('"controller.k1" = [1.0, 1.2, 1.0]\n"controller.k2" = [1.5, 1.6, 1.5]\n', 'mode = "zip"\n',
     "positions 0 and 2"),
])
def test_a_value_listed_twice_on_an_axis_is_refused(tmp_path, axes, extra, fragment):
    f = _sweep(tmp_path, axes, extra=extra)
    rc, _, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--workers", "1"])
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and fragment in lines[0] and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


def test_zip_axes_may_repeat_a_value_at_distinct_points(tmp_path):
    f = _sweep(tmp_path, '"controller.k1" = [1.0, 1.0]\n"controller.k2" = [1.5, 1.6]\n', extra='mode = "zip"\n')
    assert [p.values for p in resolve_points(load_sweep(f))] == [{"controller.k1": 1.0, "controller.k2": 1.5},
                                                                 {"controller.k1": 1.0, "controller.k2": 1.6}]


def test_points_that_share_a_run_are_counted_alike_by_the_command_and_the_report(tmp_path):
    """Random draws may repeat a point: one run, two rows; the summary line and report.md count rows."""
    f = _sweep(tmp_path, '"controller.gamma_w" = [150.0]\n', extra='mode = "random"\nsamples = 2\n')
    rc, text, err = run_cli(["sweep", str(f), "--out", str(tmp_path / "o"), "--workers", "1", "--quiet"])
    rows = _rows(tmp_path / "o")
    assert rc == 0 and len(rows) == 2 and rows[0]["run_dir"] == rows[1]["run_dir"], err
    assert "2 runs: ok 2, reused 0" in text
    assert "2 runs: ok 2." in (tmp_path / "o" / "report.md").read_text()


def test_a_finished_run_whose_files_were_cut_or_removed_is_run_again(tmp_path):
    """Reuse needs every file the manifest lists, of the size it records: a trace.npz cut in half and
    a deleted bus.log.gz are run again (the report says which); the whole run is reused."""
    import numpy as np

    import wmr_cosim.cosim.records.rundir as rd

    f = _sweep(tmp_path, '"controller.gamma_w" = [150.0, 300.0]\n')
    out = tmp_path / "o"
    assert run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])[0] == 0
    runs = sorted((out / "runs").iterdir())
    cut, whole = runs
    trace = cut / "trace.npz"
    trace.write_bytes(trace.read_bytes()[: trace.stat().st_size // 2])
    (cut / "bus.log.gz").unlink()
    whole_before = _tree(whole)
    rc, text, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1", "--quiet"])
    assert rc == 0, err
    status = {r["run_dir"]: r["status"] for r in _rows(out)}
    assert status == {f"runs/{cut.name}": "ok", f"runs/{whole.name}": "reused"}
    assert "ok 1, reused 1" in text
    assert _tree(whole) == whole_before
    m = rd.read_manifest(cut)
    assert {n: (cut / n).stat().st_size for n in m["files"]} == m["sizes"] and "bus.log.gz" in m["files"]
    with np.load(cut / "trace.npz") as z:
        assert len(z.files) > 0
    assert f"runs/{cut.name}: " in (out / "report.md").read_text()


def test_a_sweep_into_a_directory_that_cannot_be_written_is_exit_2_like_run(tmp_path, monkeypatch):
    """A --out whose directory (or nearest existing parent) cannot be written is a bad --out: one
    line, exit 2, before any run, as for `run` (it was exit 3 "while writing the output" once
    the first file failed). `os.access` stands in for a read-only mount (root may write anywhere)."""
    import os

    f = _sweep(tmp_path, '"controller.gamma_w" = [150.0, 300.0]\n')
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ro else real_access(p, mode))
    for out in (ro, ro / "sw"):
        rc, _, err = run_cli(["sweep", str(f), "--out", str(out), "--workers", "1"])
        assert rc == 2 and err.count("\n") == 1 and f"cannot write in {ro}" in err, err
    assert list(ro.iterdir()) == []
