"""`wmr-cosim review CAPTURE --out FILE.rrd` (cosim/review.py, bus/capture.py): a CAN capture as a recording.

Expectations, each from something the review did not produce:

* a 2 s lockstep run's own bus.log.gz: the decoded series read back from the .rrd (rerun's
  RrdReader) equal the run's trace.npz at the steps the frames carry, within half the DBC
  resolution of each signal (read from the DBC with cantools: x, y 5 um, theta 0.5 urad, currents
  1 mA) where the trace holds the FMU's floats, and exactly where it holds a decoded frame (the
  bridge's commands); the frames' times are python-can's reading of the log less the epoch
  (bus.logtime: the run's manifest records it, review takes it off); the frame rates per
  window are the frames python-can reads in each window; the mean bus load is the run's own
  (metrics.json, from the modelled bus); every weight array the run sent is one row, verified;
* a synthetic candump capture written here with cantools (robot 2's frames, IDs the DBC does not
  have, frames the DBC rejects, error and remote frames, lines that are no frames): each counted
  and listed under its reason, in the summary line, /about/capture and /bus/unknown_log;
* the same log as ASC, BLF and MF4 (bus.log.convert_log): the same series and texts;
* bad input: one line, exit 2, nothing written (no --out, no temporary file).
"""
from __future__ import annotations

import gzip
import json
import random
from pathlib import Path

import can
import cantools
import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.log import convert_log
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.records.trace import Trace
from wmr_cosim.cosim.review import review_capture, summary_line
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DB = cantools.database.load_file(str(DBC_PATH))
SENS = ("x", "y", "theta", "i_R", "i_L")
ENTITY = {"x": "pose/x", "y": "pose/y", "theta": "pose/theta", "i_R": "i/i_R", "i_L": "i/i_L"}


def half_lsb(message: str, signal: str) -> float:
    return DB.get_message_by_name(message).get_signal_by_name(signal).scale / 2


def series(rrd: Path, entity: str) -> dict[str, np.ndarray]:
    """The temporal rows of one entity: sim_time [ns], step (if any) and the values (rows x columns)."""
    cols: dict[str, list] = {"sim_time": [], "step": [], "values": []}
    for ch in RrdReader(rrd).stream().collect().stream().to_chunks():
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        cols["sim_time"].append(rb.column(names.index("sim_time")).cast(pa.int64()).to_numpy())
        if "step" in names:
            cols["step"].append(rb.column(names.index("step")).to_numpy())
        comp = next(n for n in names if n.split(":")[-1] in ("scalars", "text", "positions"))
        cols["values"] += rb.column(names.index(comp)).to_pylist()
    out = {"sim_time": np.concatenate(cols["sim_time"]) if cols["sim_time"] else np.zeros(0, np.int64),
           "step": np.concatenate(cols["step"]) if cols["step"] else np.zeros(0, np.int64)}
    vals = cols["values"]
    out["values"] = (np.asarray([np.ravel(v) for v in vals], dtype=np.float64)
                     if vals and not isinstance(vals[0][0], str) else vals)
    order = np.argsort(out["sim_time"], kind="stable")
    out["sim_time"] = out["sim_time"][order]
    if len(out["step"]):
        out["step"] = out["step"][order]
    out["values"] = out["values"][order] if isinstance(out["values"], np.ndarray) else [vals[i] for i in order]
    return out


def entities(rrd: Path) -> set[str]:
    return {ch.entity_path for ch in RrdReader(rrd).stream().collect().stream().to_chunks()}


def text_doc(rrd: Path, entity: str) -> str:
    for ch in RrdReader(rrd).stream().collect().stream().to_chunks():
        if ch.entity_path == entity:
            return ch.to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    raise KeyError(entity)


@pytest.fixture(scope="module")
def run(tmp_path_factory, fmu_path):
    from wmr_cosim.cosim.run import run_scenario

    d = tmp_path_factory.mktemp("review")
    sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").with_overrides(
        {"run.duration": 2.0, "run.knowledge_window": [1.8, 2.0]})
    metrics = run_scenario(sc, d / "run", fmu_path=fmu_path)
    rrd = d / "review.rrd"
    summary = review_capture(d / "run" / "bus.log.gz", rrd, recording_id="review-test")
    log = list(can.LogReader(str(d / "run" / "bus.log.gz")))
    for m in log:  # stamped LOG_EPOCH + t (bus.logtime): t, from the log's microseconds
        m.timestamp = (round(m.timestamp * 1e6) - LOG_EPOCH * 10**6) / 1e6
    return {"dir": d, "sc": sc, "metrics": metrics, "rrd": rrd, "summary": summary,
            "trace": Trace.load_npz(d / "run" / "trace.npz"), "log": log}


def test_decoded_series_equal_the_trace_within_the_dbc_resolution(run):
    tr, sc = run["trace"], run["sc"]
    steps = np.round(tr.t[:tr.n] / sc.run.dt).astype(np.int64)
    for r, name in enumerate(tr.names):
        for f in SENS:
            s = series(run["rrd"], f"/{name}/{ENTITY[f]}")
            assert len(s["step"]) == sc.run.n_steps == 1000  # one sensor frame a step
            at = {int(k): v for k, v in zip(s["step"], s["values"][:, 0])}
            got = np.array([at[int(k)] for k in steps])
            want = getattr(tr, f)[r, :tr.n] if f in ("x", "y", "theta") else tr.i[r, :tr.n, ("i_R", "i_L").index(f)]
            err = np.abs(got - want)
            bound = half_lsb(f"SENS_{r:02d}", f)
            assert err.max() <= bound * (1 + 1e-9) + 1e-15, (name, f, err.max(), bound)
            assert err.max() > bound / 100  # quantised, not the trace copied: the bound is the right scale
        for j, f in enumerate(("u_R", "u_L")):
            s = series(run["rrd"], f"/{name}/u/{f}")
            at = {int(k): v for k, v in zip(s["step"], s["values"][:, 0])}
            got = np.array([at[int(k)] for k in steps])
            # the trace holds the bridge's decoding of the same command frames: equal
            assert np.array_equal(got, tr.u[r, :tr.n, j]), (name, f)
            assert np.ptp(got) > 1.0  # the commands moved


def test_frame_times_and_values_are_the_logs(run):
    """Robot 2's sensor frames: sim_time = python-can's time stamps; x = cantools' decoding."""
    frames = [m for m in run["log"] if m.arbitration_id == 0x081]
    s = series(run["rrd"], "/robot2/pose/x")
    assert np.array_equal(s["sim_time"], np.round(np.array([m.timestamp for m in frames]) * 1e9).astype(np.int64))
    msg = DB.get_message_by_frame_id(0x081)
    dec = [msg.decode(bytes(m.data)) for m in frames]
    assert np.array_equal(s["values"][:, 0], np.array([d["x"] for d in dec]))
    assert np.array_equal(s["step"], np.array([d["step"] for d in dec]))


def test_bus_rates_load_and_weight_arrays(run):
    log, m = run["log"], run["metrics"]
    t = np.array([f.timestamp for f in log])
    window = 0.1
    rate = series(run["rrd"], "/bus/rate/sensor")
    w = np.floor(t / window).astype(int)
    sens = np.array([0x080 <= f.arbitration_id < 0x0A0 for f in log])
    expect = np.bincount(w[sens], minlength=w.max() + 1) / window
    assert np.allclose(rate["values"][:, 0], expect, rtol=0, atol=1e-9)
    assert np.array_equal(rate["sim_time"], np.round((np.arange(len(expect)) + 1) * window * 1e9).astype(np.int64))
    # the mean load over the whole windows is the modelled bus's (the run's metrics)
    load = series(run["rrd"], "/bus/load")["values"][:, 0]
    assert len(load) == 20 and abs(load.mean() - m["bus"]["load_pct"]) < 0.5, (load.mean(), m["bus"]["load_pct"])
    rows = series(run["rrd"], "/bus/exchange_log")["values"]
    assert len(rows) == m["bus"]["weight_exchanges"] == 60
    assert all(r[0].endswith("verified (complete, CRC-32 ok)") for r in rows), rows[:3]
    # key-frames: arrays whose first segment's stream starts with format 1 or 2 (bus/weights.py's
    # descriptor, after the 5-byte segment header seq:16 | index:12 | count:12), read from the log here
    first = [f for f in log if 0x400 <= f.arbitration_id < 0x420
             and (int.from_bytes(bytes(f.data[:5]), "little") >> 16) & 0xFFF == 0]
    keys = sum(f.data[5] in (1, 2) for f in first)
    assert len(first) == 60 and keys == 6  # every 10th exchange of each robot (bus.weight_keyframe_every)
    assert sum("(key-frame)" in r[0] for r in rows) == keys
    counts = series(run["rrd"], "/bus/exchange_counts")["values"]
    assert counts[-1].tolist() == [keys, 60 - keys, 60, 0]
    s = run["summary"]
    assert s["frames"] == len(log) == m["bus"]["frames"]["total"] and s["unknown_frames"] == 0 and not s["rejected"]
    assert s["kinds"] == {k: v for k, v in m["bus"]["frames"].items() if k != "total"}
    assert s["robots"] == ["robot1", "robot2", "robot3"]
    assert {"/robot3/heartbeat/state", "/map/robot1/actual", "/bus/weight_exchange/robot2", "/about/capture",
            "/events"} <= entities(run["rrd"])
    # the quantities a run's recording has too are under its entity paths (its blueprint shows them)
    shared = {"/robot1/u/u_R", "/robot2/i/i_L", "/robot3/pose/theta", "/map/robot1/actual", "/map/robot2/position",
              "/bus/load", "/bus/rate/sensor", "/bus/rate/weight", "/bus/weight_exchange/robot3", "/bus/exchange_log",
              "/bus/exchange_counts"}
    assert shared <= entities(run["rrd"]) & entities(run["dir"] / "run" / "trace.rrd")


def test_asc_blf_mf4_conversions_give_the_same_recording(run, tmp_path):
    ref = run["rrd"]
    names = sorted(p for p in entities(ref) if not p.startswith(("/about", "/__")))
    want = {p: series(ref, p) for p in names}
    for fmt in ("asc", "blf", "mf4"):
        log = tmp_path / f"bus.{fmt}"
        assert convert_log(run["dir"] / "run" / "bus.log.gz", log) == len(run["log"])
        out = tmp_path / f"{fmt}.rrd"
        s = review_capture(log, out)
        skip = ("capture", "out", "t_first", "t_last")
        assert {k: v for k, v in s.items() if k not in skip} == \
            {k: v for k, v in run["summary"].items() if k not in skip}, fmt
        # python-can writes ASC times from the first frame (its header's date has ms resolution): the
        # ASC capture starts at the epoch, the others at the first frame's 49 us after it, as the log.
        # Converted outside the run (no epoch record), the files hold the absolute stamps
        shift = -run["summary"]["t_first"] if fmt == "asc" else 0.0
        assert abs(s["t_last"] - LOG_EPOCH - run["summary"]["t_last"] - shift) < 1e-6, fmt
        assert sorted(p for p in entities(out) if not p.startswith(("/about", "/__"))) == names
        for p in names:
            got = series(out, p)
            windowed = p.startswith("/bus/rate/") or p == "/bus/load"  # 0.1 s windows from the capture's whole second
            lag = 0 if windowed else round(shift * 1e9)
            assert np.abs(got["sim_time"] - want[p]["sim_time"] - lag).max(initial=0) <= 1000, (fmt, p)  # 1 us
            assert np.array_equal(got["step"], want[p]["step"]), (fmt, p)
            if windowed and shift:  # shifted frames cross window edges: the same frames, summed
                assert np.isclose(got["values"].sum(), want[p]["values"].sum(), rtol=1e-12), (fmt, p)
            elif p.startswith("/bus/weight_exchange/"):  # frames, and ms between two frame times: to 1 us,
                # the stamps' resolution (these files hold 2000-01-01 + t, a double's 0.24 us there)
                assert np.allclose(got["values"], want[p]["values"], rtol=0, atol=1e-3), (fmt, p)
            elif isinstance(want[p]["values"], np.ndarray):  # decoded values: bit for bit
                assert np.array_equal(got["values"], want[p]["values"], equal_nan=True), (fmt, p)
            else:
                assert got["values"] == want[p]["values"], (fmt, p)


def _candump(lines: list[str], path: Path) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


def test_a_capture_with_unknown_ids_and_garbage_is_counted_and_listed(tmp_path, capsys):
    t0 = 1_750_000_000.25  # a hardware capture: Unix time
    sens, cmd, hb = (DB.get_message_by_name(n) for n in ("SENS_01", "CMD_01", "HB_01"))
    lines = []
    for k in range(5):
        t = t0 + k * 0.01
        lines.append(f"({t:.6f}) can0 081##1" + sens.encode(
            {"x": 0.5 + k * 1e-3, "y": -2.5, "theta": 0.25, "v": 0.1, "omega": 0.0, "omega_R": 1.0, "omega_L": 1.0,
             "i_R": 0.5, "i_L": -0.5, "step": 100 + k}).hex().upper())
        lines.append(f"({t + 0.001:.6f}) can0 021##1" + cmd.encode({"u_R": 2.0, "u_L": -1.5, "step": 100 + k}).hex().upper())
    lines.append(f"({t0 + 0.05:.6f}) can0 701##1" + hb.encode({"state": 2, "rejects": 0, "step": 105}).hex().upper())
    unknown = [(0x123, False)] * 3 + [(0x7F0, False)] * 2 + [(0x1ABCDE00, True)]
    for i, (fid, ext) in enumerate(unknown):
        lines.append(f"({t0 + 0.06 + i * 1e-3:.6f}) can0 {f'{fid:08X}' if ext else f'{fid:03X}'}##1" + "AB" * 8)
    lines += [f"({t0 + 0.07:.6f}) can0 081##1" + "00" * 12,       # a sensor frame of the wrong length
              f"({t0 + 0.071:.6f}) can0 021#" + "00" * 8,          # a command as classic CAN (not FD)
              f"({t0 + 0.072:.6f}) can0 701#R",                     # a remote frame
              f"({t0 + 0.073:.6f}) can0 20000080#0000000000000000",  # an error frame
              "hello, this is no frame", f"({t0 + 0.08:.6f}) can0 XYZ#00", f"({t0 + 0.09:.6f}) can0 081##1DEA"]
    cap = _candump(lines, tmp_path / "can0.log")
    out = tmp_path / "can0.rrd"
    assert main(["review", str(cap), "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert line.count("\n") == 1
    assert "6 frames not in the DBC (0x123 x3, 0x7F0 x2, 1ABCDE00 x1)" in line
    assert "4 rejected (error_frame 1, not_fd 1, remote_frame 1, wrong_length 1)" in line
    assert "3 unreadable lines" in line and "robots robot2;" in line
    about = text_doc(out, "/about/capture")
    for ident, n in (("0x123", 3), ("0x7F0", 2), ("1ABCDE00", 1)):
        assert f"| {ident} | {n} |" in about
    assert "- wrong_length: 1" in about and "hello, this is no frame" in about
    listed = series(out, "/bus/unknown_log")["values"]
    assert len(listed) == 6 + 3  # unknown IDs, and the rejected frames (error frames are counted only)
    assert sum("not in the DBC" in r[0] for r in listed) == 6
    assert {r[0].split(": ")[1] for r in listed if "rejected" in r[0]} == \
        {"rejected (wrong_length)", "rejected (not_fd)", "rejected (remote_frame)"}
    # the robot's frames decoded: sim_time from the capture's whole second, capture_time absolute
    x = series(out, "/robot2/pose/x")
    assert np.allclose(x["values"][:, 0], 0.5 + np.arange(5) * 1e-3, atol=half_lsb("SENS_01", "x"))
    assert x["step"].tolist() == [100, 101, 102, 103, 104]
    # Unix time stamps as float64 hold 0.24 us: sim_time to within 1 us
    assert np.abs(x["sim_time"] - np.array([250_000_000 + k * 10_000_000 for k in range(5)])).max() < 1000
    u = series(out, "/robot2/u/u_L")["values"][:, 0]
    assert np.allclose(u, -1.5, atol=half_lsb("CMD_01", "u_L"))
    # with a scenario: its names (robot k of the DBC is the scenario's k-th robot)
    assert main(["review", str(cap), "--out", str(out), "--scenario", str(ROOT / "scenarios" / "paper-cooperative.toml")]) == 0
    assert "robots robot2;" in capsys.readouterr().out and "/robot2/pose/x" in entities(out)


def test_bad_captures_are_one_line_exit_2_and_write_nothing(run, tmp_path, capsys):
    good = (run["dir"] / "run" / "bus.log.gz").read_bytes()
    rng = random.Random(11)  # seeded: the same damaged captures every run
    (tmp_path / "noise.log").write_bytes(rng.randbytes(4096).replace(b"\n", b" "))
    (tmp_path / "cut.log.gz").write_bytes(good[: len(good) // 2])
    (tmp_path / "notgz.log.gz").write_bytes(b"plain text, not gzip\n")
    (tmp_path / "dump.txt").write_text("(0.1) can0 080##100\n")
    (tmp_path / "empty.log").write_text("")
    (tmp_path / "garbage.blf").write_bytes(b"LOGG" + rng.randbytes(200))
    (tmp_path / "noise.mf4").write_bytes(rng.randbytes(2000))
    sync_only = gzip.decompress(good).decode().splitlines()
    _candump([ln for ln in sync_only if " 010##" in ln][:20] + ["(1.0) can0 123##1AA"], tmp_path / "sync.log")
    cases = {"noise.log": "not a CAN capture", "cut.log.gz": "truncated or damaged",
             "notgz.log.gz": "not a gzip file", "dump.txt": "unsupported CAN log suffix '.txt'",
             "empty.log": "the capture is empty", "garbage.blf": "no frame in it (an empty BLF file, or not one)",
             "noise.mf4": "not a readable MF4 file",
             "sync.log": "no frame of a robot in 21 frames", "missing.log": "no such file"}
    for name, fragment in cases.items():
        out = tmp_path / "out" / "r.rrd"
        out.parent.mkdir(exist_ok=True)
        assert main(["review", str(tmp_path / name), "--out", str(out)]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ") and fragment in err, (name, err)
        assert list(out.parent.iterdir()) == [], name  # nothing written, no temporary file left
    assert main(["review", str(run["dir"] / "run" / "bus.log.gz"), "--out", str(tmp_path / "r.txt")]) == 2
    assert "must end in .rrd" in capsys.readouterr().err
    # a run directory as CAPTURE is its log; its recording may not go inside the run
    assert main(["review", str(run["dir"] / "run"), "--out", str(run["dir"] / "run" / "r.rrd")]) == 2
    assert "run directory" in capsys.readouterr().err
    assert main(["review", str(run["dir"] / "run"), "--out", str(tmp_path / "w.rrd"), "--window", "1e-7"]) == 2
    assert "windows for a capture of" in capsys.readouterr().err and not (tmp_path / "w.rrd").exists()
    assert main(["review", str(run["dir"] / "run"), "--out", str(tmp_path / "dir.rrd")]) == 0
    assert summary_line(json.loads(json.dumps(dict(run["summary"], out="x.rrd")))).startswith("x.rrd: 8806 frames")
