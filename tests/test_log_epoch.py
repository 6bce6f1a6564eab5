"""The CAN logs' time base (bus/logtime.py): lockstep logs stamped epoch + simulated time.

Expectations, each from something the writers did not produce:

* the stamp text: Python's ``decimal`` adds the epoch to ``'%f' % t`` (the compiled writer's
  digits and `stamp_text`'s equal it for every int64 nanosecond time, hypothesis);
  the default epoch is 2000-01-01 00:00:00 UTC by ``datetime``;
* a compiled run's bus.log.gz: every line's stamp is the epoch plus the time of the frame the
  bus model delivered (the run's tap), in decimal; each sensor frame of step k lies in
  [k dt, (k + 1) dt) after the epoch; the run's manifest records the epoch;
* can-utils' ``log2asc`` (the real binary) on ``zcat bus.log.gz``: one ASC header, stamps that
  increase from the first frame on, and python-can's ASCReader reads back the log's frames;
* readers: a log of the same frames stamped from 0 in a run without the epoch record (an old
  run) reads as the same simulated times, bit for bit; export-log's MF4 starts at the epoch on
  simulated seconds (asammdf), its ASC and BLF at the epoch (python-can).
"""
from __future__ import annotations

import gzip
import json
import os
import shutil
import subprocess
from datetime import datetime, timezone
from decimal import Decimal
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.bus.capture import read_capture
from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.compiled.candump import format_stamp
from wmr_cosim.bus.logtime import LOG_EPOCH, check_epoch, parse_stamp, stamp_text
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.records.rundir import MANIFEST, log_epoch_of
from wmr_cosim.cosim.review import review_capture
from wmr_cosim.cosim.run import fit_window, run_scenario
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
DB = cantools.database.load_file(str(DBC_PATH))
LOG2ASC = shutil.which("log2asc")


def decimal_stamp(t: float, epoch: int) -> str:
    """'%f' % t plus the epoch, by the decimal module."""
    return f"{Decimal(f'{t:f}') + epoch:f}"


def stamps(log: Path) -> list[str]:
    return [line.split(")", 1)[0][1:] for line in gzip.decompress(log.read_bytes()).decode().splitlines()]


def test_default_epoch_is_2000_01_01_utc():
    assert LOG_EPOCH == int(datetime(2000, 1, 1, tzinfo=timezone.utc).timestamp())
    for bad in (-1, 1.5, True, "946684800", 2 ** 40):
        with pytest.raises(ValueError):
            check_epoch(bad)


@settings(max_examples=examples(300))
@given(t_ns=st.integers(-(10 ** 12), 10 ** 13), epoch=st.sampled_from([0, 1, LOG_EPOCH, 2 ** 31 - 1]))
def test_stamp_digits_are_the_decimal_sum(t_ns, epoch):
    x = float(t_ns) * 1e-9
    out = np.zeros(64, np.uint8)
    n = format_stamp(x, epoch, out, 0)
    want = decimal_stamp(x, epoch) if epoch else f"{x:f}"
    assert out[:n].tobytes().decode() == stamp_text(x, epoch) == want
    if x >= 0:  # read back: the float an epoch-0 log gave
        assert parse_stamp(want, epoch) == float(f"{x:f}")


@pytest.fixture(scope="module")
def run(tmp_path_factory, fmu_path):
    d = tmp_path_factory.mktemp("epoch")
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.2))
    run_scenario(sc, d / "run", fmu_path=fmu_path)
    return {"dir": d / "run", "log": d / "run" / "bus.log.gz", "sc": sc, "tmp": d}


def test_log_stamps_are_the_epoch_plus_the_delivered_times(tmp_path, fmu_path):
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.1))
    delivered: list = []
    sim = Cosimulation(sc, log_path=tmp_path / "bus.log.gz", fmu_path=fmu_path)
    sim.tap(lambda origin, msg: delivered.append(msg))
    sim.run()
    sim.close()
    got = stamps(tmp_path / "bus.log.gz")
    assert len(got) == len(delivered) > 500
    assert got == [decimal_stamp(m.timestamp, LOG_EPOCH) for m in delivered]


def test_sensor_frames_lie_in_their_step_after_the_epoch_and_the_manifest_records_it(run):
    dt = Decimal(str(run["sc"].run.dt))
    n = 0
    for line in gzip.decompress(run["log"].read_bytes()).decode().splitlines():
        stamp, rest = line[1:].split(") ", 1)
        ident, _, data = rest.split()[1].partition("#")
        if 0x080 <= int(ident, 16) < 0x0A0:  # SENS_00.. (FD: "##" and the flag digit)
            k = DB.decode_message(int(ident, 16), bytes.fromhex(data[2:] if data[:1] == "#" else data))["step"]
            assert k * dt <= Decimal(stamp) - LOG_EPOCH < (k + 1) * dt, line
            n += 1
    assert n == 3 * run["sc"].run.n_steps
    assert json.loads((run["dir"] / MANIFEST).read_text())["log_epoch"] == LOG_EPOCH == log_epoch_of(run["log"])


@pytest.mark.skipif(LOG2ASC is None, reason="can-utils' log2asc is not installed (apt-get install can-utils)")
def test_log2asc_reads_the_log_from_the_first_frame(run, tmp_path):
    text = gzip.decompress(run["log"].read_bytes())
    asc = subprocess.run([LOG2ASC, "vcan0"], input=text, capture_output=True, check=True, timeout=60,
                         env={**os.environ, "TZ": "UTC"}).stdout.decode()  # (its date line is local time)
    lines = asc.splitlines()
    assert sum(line.startswith("date ") for line in lines) == 1 and lines[0] == "date Sat Jan  1 00:00:00 2000"
    assert sum(line.startswith("base hex") for line in lines) == 1
    body = [line for line in lines[3:] if line.strip()]
    t = np.array([float(line.split()[0]) for line in body])
    log = list(can.LogReader(str(run["log"])))
    assert len(body) == len(log) and t[0] == 0.0 and np.all(np.diff(t) >= 0) and t[-1] > 0.19
    first = Decimal(stamps(run["log"])[0])
    assert np.array_equal(t, [float(Decimal(s) - first) for s in stamps(run["log"])])  # from the first frame
    (tmp_path / "bus.asc").write_text(asc)
    back = list(can.ASCReader(str(tmp_path / "bus.asc"), relative_timestamp=True))
    key = lambda m: (m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_rx, m.is_remote_frame)  # noqa: E731
    assert [key(m) for m in back] == [key(m) for m in log]
    assert np.allclose([m.timestamp for m in back], t, rtol=0, atol=1e-9)


def _old_style(run: dict, dst: Path) -> Path:
    """The run as one made before the epoch: its log stamped from 0, no log_epoch in its manifest."""
    shutil.copytree(run["dir"], dst)
    lines = gzip.decompress(run["log"].read_bytes()).decode().splitlines(keepends=True)
    old = "".join(f"({Decimal(s) - LOG_EPOCH:f}){line.split(')', 1)[1]}" for s, line in zip(stamps(run["log"]), lines))
    (dst / "bus.log.gz").write_bytes(gzip.compress(old.encode(), mtime=0))
    m = json.loads((dst / MANIFEST).read_text())
    del m["log_epoch"]
    m["sizes"]["bus.log.gz"] = (dst / "bus.log.gz").stat().st_size
    (dst / MANIFEST).write_text(json.dumps(m))
    return dst


def test_old_and_new_logs_read_as_the_same_simulated_times(run, tmp_path):
    old = _old_style(run, tmp_path / "old")
    assert stamps(old / "bus.log.gz")[0].startswith("0.0000") and log_epoch_of(old / "bus.log.gz") == 0
    new = [(f.timestamp, f.arbitration_id, f.data) for f in read_capture(run["log"], log_epoch_of(run["log"])).frames()]
    was = [(f.timestamp, f.arbitration_id, f.data) for f in read_capture(old / "bus.log.gz").frames()]
    assert new == was and new[0][0] < 1e-3
    a = review_capture(run["dir"], tmp_path / "new.rrd", recording_id="a")
    b = review_capture(old, tmp_path / "old.rrd", recording_id="a")
    assert {k: v for k, v in a.items() if k not in ("capture", "out")} == \
        {k: v for k, v in b.items() if k not in ("capture", "out")}
    assert a["t_first"] == new[0][0]


def mf4_axis(path: Path):
    """(start time, time axis of the CAN_DataFrame group) of an MF4 log, by asammdf."""
    from asammdf import MDF

    mdf = MDF(str(path))
    i = next(i for i, g in enumerate(mdf.groups) if any(c.name == "CAN_DataFrame" for c in g.channels))
    return mdf.header.start_time, np.asarray(mdf.get_master(i))


def test_export_log_starts_at_the_epoch(run, tmp_path, capsys):
    sim = np.array([f.timestamp for f in read_capture(run["log"], LOG_EPOCH).frames()])
    out = tmp_path / "bus.mf4"
    assert main(["export-log", str(run["dir"]), "--to", "mf4", "--out", str(out)]) == 0
    start, axis = mf4_axis(out)
    assert start == datetime(2000, 1, 1, tzinfo=timezone.utc)
    assert np.array_equal(axis, sim)  # simulated seconds, the floats of the log's digits less the epoch
    for fmt, reader in (("asc", lambda p: can.ASCReader(str(p), relative_timestamp=False)),
                        ("blf", lambda p: can.BLFReader(str(p)))):
        p = tmp_path / f"bus.{fmt}"
        assert main(["export-log", str(run["dir"]), "--to", fmt, "--out", str(p)]) == 0
        t = np.array([m.timestamp for m in reader(p)])
        assert len(t) == len(sim) and abs(t[0] - LOG_EPOCH) < 1e-3, fmt  # (ASC: the header's ms)
        assert np.allclose(t - t[0], sim - sim[0], rtol=0, atol=2e-6), fmt
    old = _old_style(run, tmp_path / "old")  # an old run: exported as before, from 1970 on
    out = tmp_path / "old.mf4"
    assert main(["export-log", str(old), "--to", "mf4", "--out", str(out)]) == 0
    start, axis = mf4_axis(out)
    assert start == datetime(1970, 1, 1, tzinfo=timezone.utc) and np.array_equal(axis, sim)
    capsys.readouterr()
