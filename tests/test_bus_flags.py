"""One catalog for every frame kind and every clock: `[bus] brs` decides the BRS flag of every
frame, and `[bus] log` accepts exactly the suffixes the logger writes.

The expectation is read from the candump log itself (its FD flags nibble: bit 0 = BRS),
parsed here with python-can's own reader, independently of the code that wrote it.
"""
from __future__ import annotations

import threading
import uuid
from pathlib import Path

import can
import pytest
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.url import open_bus
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.hil.realtime import PlantLoop, run_controller_process
from wmr_cosim.cosim.run import fit_window, run_scenario
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
KINDS = ("sync", "sensor", "command", "weight", "heartbeat")


def _kinds_and_brs(log: Path) -> dict[str, set[bool]]:
    cat = Catalog()
    seen: dict[str, set[bool]] = {}
    for m in can.LogReader(str(log)):
        assert m.is_fd
        kind = cat.kind_of(m.arbitration_id)
        seen.setdefault(kind[0] if kind else "other", set()).add(bool(m.bitrate_switch))
    return seen


@pytest.mark.parametrize("brs", [False, True])
def test_lockstep_log_has_the_scenarios_brs_on_every_kind(tmp_path, brs):
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.3)).with_overrides({"bus.brs": brs, "bus.allow_overload": not brs})
    run_scenario(sc, tmp_path / "run")
    seen = _kinds_and_brs(tmp_path / "run" / "bus.log.gz")
    # SYNC, sensors, commands and weights logged (without BRS the 64-byte weight frames take
    # 0.6 ms each at 1 Mbit/s: the bus runs at 100 % and the lowest-priority heartbeats starve)
    assert {"sync", "sensor", "command", "weight"} <= set(seen) <= set(KINDS)
    assert brs is False or "heartbeat" in seen
    assert all(flags == {brs} for flags in seen.values()), seen


def test_realtime_frames_follow_brs_false(tmp_path):
    """Plant side and controller nodes (threads here, on one virtual channel) both send without BRS."""
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.4)).with_overrides(
        {"bus.brs": False, "run.dt": 0.005, "run.realtime": True, "bus.allow_overload": True})
    url = f"virtual://brs-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()
    errors: list[BaseException] = []

    def controller(r: int) -> None:
        try:
            run_controller_process(sc, r, url, idle_timeout=20.0, stop=stop)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=controller, args=(r,), daemon=True) for r in range(sc.n_robots)]
    for t in threads:
        t.start()
    bus = open_bus(url)
    log = tmp_path / "bus.log"
    loop = PlantLoop(sc, bus, log_path=log, bus_url=url)
    try:
        loop.wait_for_controllers(30.0)
        loop.run()
    finally:
        loop.close()
        stop.set()
        for t in threads:
            t.join(10.0)
        bus.shutdown()
    assert not errors, errors
    seen = _kinds_and_brs(log)
    assert {"sync", "sensor", "command"} <= set(seen)  # both sides' frames are in the log
    assert all(flags == {False} for flags in seen.values()), seen


@pytest.mark.parametrize("name, ok", [("bus.log", True), ("trace.asc", True), ("x.BLF", True), ("", True),
                                      ("x", False), ("bus.csv", False), ("bus.trc", False), ("bus.db", False),
                                      ("bus.mf4", True), ("bus.log.gz", True), ("x.LOG.GZ", True), ("bus.gz", False),
                                      ("bus.asc.gz", False), (".log", False)])
def test_bus_log_accepts_exactly_the_suffixes_the_logger_writes(name, ok):
    sc = load_scenario(COOP)
    if ok:
        assert sc.with_overrides({"bus.log": name}).bus.log == name
    else:
        with pytest.raises(ScenarioError, match=r"^bus\.log: .*unsupported CAN log suffix .*\.log, \.log\.gz, \.asc, \.blf, \.mf4"):
            sc.with_overrides({"bus.log": name})


def test_bad_log_suffix_is_one_line_and_exit_2(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('[bus]\nlog = "x"\n')
    assert main(["run", str(p), "--out", str(tmp_path / "out"), "--duration", "0.1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: bus.log: ") and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["frames.log", "bus.asc"])
def test_the_configured_log_name_reaches_the_run_directory(tmp_path, name):
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.1)).with_overrides({"bus.log": name})
    run_scenario(sc, tmp_path / "run")
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert name in files and "bus.log.gz" not in files
    n = sum(1 for _ in can.LogReader(str(tmp_path / "run" / name)))
    assert n >= 50 * (1 + 3 + 3)  # every SYNC, sensor frame and command of the 50 steps


def test_two_runs_into_one_directory_at_once_the_second_is_refused(tmp_path):
    """The run directory is locked for the whole run: a second run into it gets one line, exit 2."""
    import subprocess
    import sys

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "wmr_cosim.cosim.cli", "run", str(COOP), "--quiet", "--out", str(out), "--duration"]
    first = subprocess.Popen(cmd + ["300"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # killed below
    try:
        lock = tmp_path / ".run.lock"
        import time

        t0 = time.monotonic()
        while not lock.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        time.sleep(0.5)
        second = subprocess.run(cmd + ["1"], capture_output=True, text=True, timeout=120)
        assert first.poll() is None  # the first run was still going
        assert second.returncode == 2, second.stderr
        assert second.stderr.count("\n") == 1 and "another run is writing this run directory" in second.stderr
    finally:
        first.kill()
        first.wait()
    assert not out.exists() or not (out / "metrics.json").exists()  # neither left a result behind
