"""Logs CAN tools open (issue 13): the .mf4 log of a run decodes in asammdf with bus/wmr.dbc into
the frames and values cantools decodes from the candump log of the same run; `export-log`
converts a run's log; logs that cannot be appended to are refused with checkpoints."""
from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import re
import shutil
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from asammdf import MDF
from cantools.logreader import Parser

from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.run import fit_window, run_scenario
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
DB = cantools.database.load_file(DBC_PATH)


@pytest.fixture(scope="module")
def two_logs(tmp_path_factory, fmu_path):
    """The same 0.4 s lockstep run (bit-identical frames) logged as candump and as MF4."""
    base = tmp_path_factory.mktemp("logs")
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.4))
    run_scenario(sc.with_overrides({"bus.log": "bus.log"}), base / "candump", fmu_path=fmu_path)
    run_scenario(sc.with_overrides({"bus.log": "bus.mf4"}), base / "mf4", fmu_path=fmu_path)
    return base


def cantools_frames(text: str):
    """{frame id: (timestamps [s], [raw signal dicts], [physical signal dicts])} by cantools alone."""
    out: dict[int, tuple[list, list, list]] = {}
    for fr in Parser(io.StringIO(text)):
        if fr is None:
            continue
        msg = DB.get_message_by_frame_id(fr.frame_id)
        ts, raw, phys = out.setdefault(fr.frame_id, ([], [], []))
        ts.append(fr.timestamp.timestamp() - LOG_EPOCH)  # stamped epoch + t (bus.logtime); an MF4's axis is t
        raw.append(msg.decode(fr.data, decode_choices=False, scaling=False))
        phys.append(msg.decode(fr.data, decode_choices=False))
    return out


def asammdf_frames(path):
    """{frame id: (timestamps, {signal: raw}, {signal: physical})} from MDF.extract_bus_logging."""
    dec = MDF(path).extract_bus_logging({"CAN": [(str(DBC_PATH), 0)]})
    out = {}
    for i, g in enumerate(dec.groups):
        m = re.search(r"ID=0x([0-9A-Fa-f]+)", g.channel_group.acq_name or "")
        if not m:
            continue
        names = [c.name for c in g.channels[1:]]
        raw = {n: dec.get(n, group=i, raw=True).samples for n in names}
        phys = {n: dec.get(n, group=i).samples for n in names}
        out[int(m.group(1), 16)] = (dec.get(names[0], group=i).timestamps, raw, phys)
    return out


def assert_same_decoding(ct, am):
    assert set(am) == set(ct) and len(ct) >= 10  # SYNC, 3 commands, 3 sensors, weights, heartbeats
    for fid, (ts, raws, physs) in ct.items():
        msg = DB.get_message_by_frame_id(fid)
        ats, araw, aphys = am[fid]
        assert len(ats) == len(ts), msg.name
        np.testing.assert_allclose(ats, ts, rtol=0, atol=1e-6)  # candump keeps microseconds
        for sig in msg.signals:
            a = np.asarray(araw[sig.name])
            np.testing.assert_array_equal(a, np.array([r[sig.name] for r in raws], dtype=a.dtype), err_msg=sig.name)
            if not sig.choices:
                np.testing.assert_allclose(np.asarray(aphys[sig.name], dtype=float),
                                           np.array([p[sig.name] for p in physs], dtype=float),
                                           rtol=1e-12, atol=abs(sig.scale) / 2, err_msg=sig.name)


def test_mf4_log_decodes_in_asammdf_like_the_candump_log_in_cantools(two_logs):
    ct = cantools_frames((two_logs / "candump" / "bus.log").read_text())
    am = asammdf_frames(two_logs / "mf4" / "bus.mf4")
    assert_same_decoding(ct, am)
    assert sum(len(v[0]) for v in ct.values()) > 1000


@pytest.mark.parametrize("fmt", ["mf4", "log.gz", "blf", "asc"])
def test_export_log_converts_the_candump_log(two_logs, tmp_path, fmt):
    out = tmp_path / f"bus.{fmt}"
    assert main(["export-log", str(two_logs / "candump"), "--to", fmt, "--out", str(out)]) == 0
    ct = cantools_frames((two_logs / "candump" / "bus.log").read_text())
    if fmt == "mf4":
        assert_same_decoding(ct, asammdf_frames(out))
    elif fmt == "log.gz":  # the documented one-liner: zcat bus.log.gz | cantools decode
        assert_same_decoding(ct, {fid: (np.array(t), {s.name: [r[s.name] for r in raw] for s in DB.get_message_by_frame_id(fid).signals},
                                        {s.name: [p[s.name] for p in phys] for s in DB.get_message_by_frame_id(fid).signals})
                                  for fid, (t, raw, phys) in cantools_frames(gzip.open(out, "rt").read()).items()})
    else:  # back to candump through python-can's reader for the format, then cantools
        back = tmp_path / "back.log"
        from wmr_cosim.bus.log import convert_log
        convert_log(out, back)
        t2 = cantools_frames(back.read_text())
        assert {k: len(v[0]) for k, v in t2.items()} == {k: len(v[0]) for k, v in ct.items()}
        assert all(t2[k][1] == ct[k][1] for k in ct)


def test_export_log_from_mf4_back_to_candump_keeps_every_frame(two_logs, tmp_path):
    out = tmp_path / "bus.log"
    assert main(["export-log", str(two_logs / "mf4"), "--to", "log", "--out", str(out)]) == 0
    a = (two_logs / "candump" / "bus.log").read_text()
    assert out.read_text() == a  # same frames, same simulated-time stamps, same channel name


@pytest.mark.parametrize("case", ["not-a-dir", "no-log", "bad-format", "same-format", "out-suffix", "out-dir",
                                  "out-under-a-file"])
def test_export_log_bad_input_is_one_line_exit_2(two_logs, tmp_path, capsys, case):
    d, fmt, extra = two_logs / "candump", "mf4", []
    if case == "not-a-dir":
        d = tmp_path / "missing"
    elif case == "no-log":
        d = tmp_path
    elif case == "bad-format":
        fmt = "csv"
    elif case == "same-format":
        fmt = "log"
    elif case == "out-suffix":
        extra = ["--out", str(tmp_path / "x.asc")]
    elif case == "out-under-a-file":
        (tmp_path / "afile").write_bytes(b"")
        extra = ["--out", str(tmp_path / "afile" / "x.mf4")]
    else:
        (tmp_path / "x.mf4").mkdir()
        extra = ["--out", str(tmp_path / "x.mf4")]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["export-log", str(d), "--to", fmt, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert not list((two_logs / "candump").glob(".bus*partial*"))


@pytest.mark.parametrize("log", ["bus.mf4", "bus.blf"])
def test_checkpoints_refuse_logs_that_cannot_be_truncated(tmp_path, capsys, log):
    scen = tmp_path / "s.toml"
    scen.write_text(f'[bus]\nlog = "{log}"\n')
    rc = main(["run", str(scen), "--out", str(tmp_path / "run"), "--duration", "0.1", "--checkpoint-every", "0.05",
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "checkpoints need a candump .log" in err
    assert not (tmp_path / "run").exists()


def test_a_run_after_export_log_replaces_the_export_with_the_old_run(tmp_path):
    """export-log writes bus.mf4 beside bus.log: it describes that run, so the next run into the
    directory is not refused for it and it goes with the old run; a file no run or export wrote
    still stops the next run."""
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.05))
    d = tmp_path / "run"
    run_scenario(sc, d)
    assert main(["export-log", str(d), "--to", "mf4"]) == 0 and (d / "bus.mf4").is_file()
    assert main(["run", str(COOP), "--out", str(d), "--duration", "0.05", "--quiet"]) == 0
    assert not (d / "bus.mf4").exists() and (d / "bus.log.gz").is_file()
    (d / "notes.mf4").write_bytes(b"mine")  # not an export of this run's log (another stem)
    assert main(["run", str(COOP), "--out", str(d), "--duration", "0.05", "--quiet"]) == 2
    assert (d / "notes.mf4").read_bytes() == b"mine"


def _tree(d: Path) -> dict[str, str]:
    """Every entry of directory `d` (hidden ones included) -> sha256 of its bytes."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}


@pytest.mark.parametrize("case", ["its-primary-log", "an-export-name", "a-new-name", "own-dir-not-an-export"])
def test_export_log_never_writes_into_another_runs_directory(two_logs, tmp_path, capsys, case):
    """--out on a finished run's own CAN log (listed in its .wmr-run.json) would replace it; any other
    file in another run's directory, or one in the run's own directory not named after its log,
    would stop the next run into it: one line, exit 2, the directory byte for byte as before. The
    run's own export beside its log stays allowed."""
    pl = tmp_path / "pl"
    shutil.copytree(two_logs / "candump", pl)
    assert "bus.log" in json.loads((pl / ".wmr-run.json").read_text())["files"]
    src, fmt, out = two_logs / "mf4", "log", pl / "bus.log"
    if case == "an-export-name":  # named like an export of pl's log, but another run's frames
        fmt, out = "asc", pl / "bus.asc"
    elif case == "a-new-name":
        fmt, out = "asc", pl / "other.asc"
    elif case == "own-dir-not-an-export":
        src, fmt, out = pl, "asc", pl / "notes.asc"
    before = _tree(pl)
    assert main(["export-log", str(src), "--to", fmt, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: --out ") and str(out) in err
    assert _tree(pl) == before
    assert main(["export-log", str(pl), "--to", "asc", "--out", str(pl / "bus.asc")]) == 0  # its own export
    assert _tree(pl).keys() == before.keys() | {"bus.asc"}


def test_export_log_to_a_path_that_cannot_be_written_is_one_line(two_logs, capsys):
    if not Path("/proc").is_dir():
        pytest.skip("no /proc")
    out = Path("/proc/wmr-cosim-export.asc")
    # root may write there as far as access(2) says: a file really created decides, before converting (issue 23)
    assert main(["export-log", str(two_logs / "candump"), "--to", "asc", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ") and str(out) in err
    assert not os.path.lexists(out)


@pytest.fixture(scope="module")
def multi_bus(tmp_path_factory, fmu_path):
    """A 0.3 s run on a local bus per robot and a shared weight bus: bus-shared.log.gz, bus-local-k.log.gz."""
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.3).with_overrides({"bus.topology": "local"}))
    d = tmp_path_factory.mktemp("multi") / "run"
    run_scenario(sc, d, fmu_path=fmu_path)
    return d


MULTI_LOGS = ["bus-shared", "bus-local-1", "bus-local-2", "bus-local-3"]
READERS = {"asc": lambda p: can.ASCReader(str(p), relative_timestamp=False), "blf": lambda p: can.BLFReader(str(p)),
           "log": lambda p: can.LogReader(str(p))}


def _frames(reader, fmt: str):
    """(time since the first frame, id, data, FD, BRS, rx, channel) of every frame, by python-can alone.
    The channel as each format keeps it: the candump interface name, else its number (can.util.channel2int)."""
    msgs = list(reader)
    t0 = msgs[0].timestamp
    return [(round(m.timestamp - t0, 6), m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_rx,
             m.channel if fmt == "log" else int(m.channel)) for m in msgs]


@pytest.mark.parametrize("fmt", ["asc", "blf", "log"])
def test_export_log_of_a_multi_bus_run_exports_every_bus_log(multi_bus, capsys, fmt):
    """One output per bus log, beside it and named after it, with the frames of its source log."""
    assert sorted(p.name for p in multi_bus.glob("bus*.log.gz")) == sorted(f"{n}.log.gz" for n in MULTI_LOGS)
    assert main(["export-log", str(multi_bus), "--to", fmt]) == 0
    assert capsys.readouterr().out.split() == [str(multi_bus / f"{n}.{fmt}") for n in MULTI_LOGS]
    for n in MULTI_LOGS:
        src = list(can.LogReader(str(multi_bus / f"{n}.log.gz")))
        assert len(src) > 100 and {m.channel for m in src} == {f"vcan0-{n[4:]}"}
        want = _frames(src, "log")
        if fmt != "log":  # ASC, BLF: the bus's channel number, as a run logging that format writes it
            want = [w[:-1] + (can.util.channel2int(w[-1]) or 0,) for w in want]
        assert _frames(READERS[fmt](multi_bus / f"{n}.{fmt}"), fmt) == want, n


def test_export_log_of_a_multi_bus_run_to_one_file_is_refused(multi_bus, tmp_path, capsys):
    out = tmp_path / "bus.asc"
    before = _tree(multi_bus)
    assert main(["export-log", str(multi_bus), "--to", "asc", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "4 CAN logs, one per bus" in err and str(out) in err
    assert not out.exists() and _tree(multi_bus) == before


@pytest.mark.parametrize("sig, rc, word", [("SIGTERM", 143, "terminated (SIGTERM)"), ("SIGINT", 130, "interrupted")])
def test_a_signal_during_export_log_leaves_nothing_partial(two_logs, tmp_path, capsys, monkeypatch, sig, rc, word):
    """SIGTERM (a service manager, `kill`) unwinds export-log like Ctrl-C: the temporary file
    beside the target is removed, one line, exit 143 (130), the run directory byte for byte as
    before. The signal is real: sent to this process while the conversion is writing."""
    import signal as signal_mod

    import wmr_cosim.cosim.records.rundir as rd

    if signal_mod.getsignal(signal_mod.SIGTERM) is not signal_mod.SIG_DFL:
        pytest.skip("the test runner handles SIGTERM itself: main() leaves such a handler alone")
    d = tmp_path / "run"
    shutil.copytree(two_logs / "candump", d)
    before = {p.name: p.read_bytes() for p in d.iterdir()}

    def convert_then_signal(src, dst, channel, **kw):
        Path(dst).write_bytes(b"half an export")  # the converter has begun writing
        os.kill(os.getpid(), getattr(signal_mod, sig))

    monkeypatch.setattr(rd, "convert_log", convert_then_signal)
    # Ctrl-C's handler as in a terminal (a shell's background job, CI's, inherits SIGINT ignored)
    old_int = signal_mod.signal(signal_mod.SIGINT, signal_mod.default_int_handler)
    try:
        got = main(["export-log", str(d), "--to", "asc"])
    finally:
        signal_mod.signal(signal_mod.SIGINT, old_int)
    assert got == rc
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0] and "nothing partial is left" in err[0], err
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    assert signal_mod.getsignal(signal_mod.SIGTERM) is signal_mod.SIG_DFL  # restored for the caller


def test_the_command_line_ignores_signals_once_its_command_is_done(two_logs, tmp_path, capsys):
    """`wmr-cosim` (cli.entry: main(exiting=True)) ignores SIGINT and SIGTERM from the moment its
    command has finished until the process exits, so that exit 130/143 keeps its meaning (the
    unfinished output removed) and a finished run is never reported as interrupted; in-process
    callers (exiting=False) get their handlers back."""
    import signal as signal_mod

    d = tmp_path / "run"
    shutil.copytree(two_logs / "candump", d)
    before = [signal_mod.getsignal(s) for s in (signal_mod.SIGINT, signal_mod.SIGTERM)]
    assert main(["export-log", str(d), "--to", "asc"]) == 0
    assert [signal_mod.getsignal(s) for s in (signal_mod.SIGINT, signal_mod.SIGTERM)] == before
    try:
        assert main(["export-log", str(d), "--to", "blf"], exiting=True) == 0
        assert [signal_mod.getsignal(s) for s in (signal_mod.SIGINT, signal_mod.SIGTERM)] == [signal_mod.SIG_IGN] * 2
    finally:
        signal_mod.signal(signal_mod.SIGINT, before[0])
        signal_mod.signal(signal_mod.SIGTERM, before[1])
    assert (d / "bus.asc").is_file() and (d / "bus.blf").is_file()
