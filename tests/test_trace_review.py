"""Trace review (issue 13): recordings that say what they are, runs compared in one recording.

Everything is read back from the files with rerun.chunk.RrdReader and compared with the run
directory's own files (scenario.resolved.toml, metrics.json, trace.npz), which are written
by other code paths (tomli-w, json, numpy)."""
from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.compare import compare_runs, paper_pairs
from wmr_cosim.cosim.records.recorder import about_texts, add_about
from wmr_cosim.cosim.records.trace import Trace
from wmr_cosim.cosim.run import fit_window, run_scenario
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"

TWO_ROBOTS = """
[run]
name = "two-robots"
learning = "decentralized"
duration = 0.8
[[robots]]
[[robots]]
"""


def chunks(path):
    return list(RrdReader(path).stream().collect().stream().to_chunks())


def text_of(path, entity):
    for ch in chunks(path):
        if ch.entity_path == entity:
            rb = ch.to_record_batch()
            return rb.column(rb.schema.names.index("TextDocument:text")).to_pylist()[0][0]
    raise AssertionError(f"{entity} not in {path}")


def series_all(path, entity):
    """(times [ns], values (T, k)) of a Scalars entity, time-sorted."""
    ts, vs = [], []
    for ch in chunks(path):
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        if "Scalars:scalars" not in names:
            continue
        ts.append(rb.column(names.index("sim_time")).cast(pa.int64()).to_numpy())
        vs.extend(rb.column(names.index("Scalars:scalars")).to_pylist())
    assert ts, f"{entity} not in {path}"
    t = np.concatenate(ts)
    o = np.argsort(t, kind="stable")
    return t[o], np.asarray(vs, dtype=float)[o]


def series(path, entity):
    """(times [ns], first column of the values) of a Scalars entity, time-sorted."""
    ts, vs = [], []
    for ch in chunks(path):
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        if "Scalars:scalars" not in names:
            continue
        ts.append(rb.column(names.index("sim_time")).cast(pa.int64()).to_numpy())
        vs.extend(v[0] for v in rb.column(names.index("Scalars:scalars")).to_pylist())
    t = np.concatenate(ts)
    o = np.argsort(t, kind="stable")
    return t[o], np.asarray(vs)[o]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, fmu_path):
    base = tmp_path_factory.mktemp("runs")
    coop = fit_window(load_scenario(COOP).replace_run(duration=0.6))
    run_scenario(coop, base / "coop", fmu_path=fmu_path)
    (base / "two.toml").write_text(TWO_ROBOTS)
    two = fit_window(load_scenario(base / "two.toml"))
    run_scenario(two, base / "two", fmu_path=fmu_path)
    return base


def test_recording_carries_the_resolved_scenario_and_the_metrics(runs):
    for d in ("coop", "two"):
        rrd = runs / d / "trace.rrd"
        assert text_of(rrd, "/about/scenario") == (runs / d / "scenario.resolved.toml").read_text(encoding="utf-8")
        in_rrd = json.loads(text_of(rrd, "/about/metrics"))
        on_disk = json.loads((runs / d / "metrics.json").read_text())
        on_disk.pop("knowledge", None)  # added after the recording is written (rundir.write_run_files)
        assert in_rrd == on_disk


def test_verdicts_are_added_to_a_finished_recording_without_losing_anything(runs, tmp_path):
    src = runs / "coop" / "trace.rrd"
    rrd = tmp_path / "trace.rrd"
    shutil.copy(src, rrd)
    verdicts = {"cooperative: pos_rms <= 1e-3 m": True, "decentralized: spread >= 0.2": False}
    add_about(rrd, about_texts(verdicts=verdicts), ["robot1", "robot2", "robot3"])
    text = text_of(rrd, "/about/verdicts")
    assert "**PASS**: cooperative: pos_rms <= 1e-3 m" in text and "**MISS**: decentralized: spread >= 0.2" in text
    before = {c.entity_path for c in chunks(src)}
    assert {c.entity_path for c in chunks(rrd)} == before | {"/about/verdicts"}
    assert RrdReader(rrd).recordings()[0].recording_id == RrdReader(src).recordings()[0].recording_id
    for e in ("/robot2/z/z1", "/bus/load"):
        a, b = series(src, e), series(rrd, e)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert text_of(rrd, "/about/scenario") == text_of(src, "/about/scenario")


def test_compare_puts_each_run_under_its_name_with_its_own_values(runs, tmp_path):
    out = compare_runs([runs / "coop", runs / "two"], tmp_path / "cmp.rrd")
    paths = {c.entity_path for c in chunks(out)}
    coop, two = Trace.load_npz(runs / "coop" / "trace.npz"), Trace.load_npz(runs / "two" / "trace.npz")
    assert coop.n != two.n  # different durations
    for prefix, tr, d in (("/paper-cooperative", coop, "coop"), ("/two-robots", two, "two")):
        for r, name in enumerate(tr.names):
            t, v = series(out, f"{prefix}/{name}/z/z1")
            np.testing.assert_array_equal(t, np.round(tr.t[:tr.n] * 1e9).astype(np.int64))
            np.testing.assert_array_equal(v, tr.z[r, :tr.n, 0])
            t, v = series(out, f"{prefix}/{name}/f_err/f2")
            np.testing.assert_allclose(v, np.abs(tr.f[r, :tr.n, 1] - tr.fhat[r, :tr.n, 1]), rtol=0, atol=0)
        np.testing.assert_array_equal(series(out, f"{prefix}/bus/load")[1], tr.bus_load[:tr.n])
        assert text_of(out, f"{prefix}/about/scenario") == (runs / d / "scenario.resolved.toml").read_text()
    # the unmatched robot exists in one run only
    assert "/paper-cooperative/robot3/z/z1" in paths and not any(p.startswith("/two-robots/robot3") for p in paths)
    assert "/paper-cooperative/barriers/z1" in paths and "/two-robots/barriers/z1" in paths
    assert len(RrdReader(out).blueprints()) == 1


def test_compare_makes_shared_run_names_unique(runs, tmp_path):
    other = tmp_path / "coop-again"
    shutil.copytree(runs / "coop", other)
    out = compare_runs([runs / "coop", other, other], tmp_path / "same.rrd")
    prefixes = {c.entity_path.split("/")[1] for c in chunks(out)} - {"about", "__properties"}
    assert prefixes == {"coop", "coop-again", "coop-again-2"}


def test_paper_pairs_cover_the_kinds_and_each_exchange():
    runs = {n: Path(n) for n in ("cooperative", "decentralized", "static-cooperative", "static-decentralized",
                                 "exchange-A-cooperative", "exchange-A-decentralized",
                                 "exchange-B-cooperative", "exchange-B-decentralized")}
    pairs = paper_pairs(runs)
    assert pairs == {"compare-cooperative-vs-decentralized.rrd": [Path("cooperative"), Path("decentralized")],
                     "compare-exchange-A.rrd": [Path("exchange-A-cooperative"), Path("exchange-A-decentralized")],
                     "compare-exchange-B.rrd": [Path("exchange-B-cooperative"), Path("exchange-B-decentralized")]}


@pytest.mark.parametrize("case", ["not-a-dir", "no-trace", "bad-suffix", "out-is-dir", "bad-npz"])
def test_compare_bad_input_is_one_line_exit_2_and_writes_nothing(runs, tmp_path, capsys, case):
    args = [str(runs / "coop")]
    out = tmp_path / "x.rrd"
    if case == "not-a-dir":
        args.append(str(tmp_path / "missing"))
    elif case == "no-trace":
        (tmp_path / "empty").mkdir()
        args.append(str(tmp_path / "empty"))
    elif case == "bad-suffix":
        out = tmp_path / "x.txt"
    elif case == "out-is-dir":
        out.mkdir()
    else:
        (tmp_path / "bad").mkdir()
        (tmp_path / "bad" / "trace.npz").write_bytes(b"not a zip")
        args.append(str(tmp_path / "bad"))
    assert main(["compare", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ") and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix in (".rrd", ".txt") and p.is_file()) == []


# ---------------------------------------------------------------------------------------------
# the bus in the trace

def _kind_bytes():
    """Frame kind -> data bytes on the wire, from the DBC (cantools) and the catalog's ID map."""
    import cantools

    from wmr_cosim.bus.catalog import DBC_PATH, Catalog
    db = cantools.database.load_file(DBC_PATH)
    out = {}
    for fid, kind in Catalog().kind_map().items():
        out.setdefault(kind, db.get_message_by_frame_id(fid).length)
    return out


def _candump_frames(path):
    """[(id, data bytes)] of a candump FD log, parsed here (not with python-can)."""
    out = []
    for line in gzip.decompress(Path(path).read_bytes()).decode().splitlines():  # the default log: gzip
        _, _, frame = line.split()[:3]
        fid, data = frame.split("##")
        out.append((int(fid, 16), bytes.fromhex(data[1:])))
    return out


def test_bus_latency_is_at_least_the_frame_time_and_is_arbitration_plus_frame(runs):
    from wmr_cosim.bus.timing import fd_length, frame_time_ns
    sc = load_scenario(runs / "coop" / "scenario.resolved.toml")
    rrd = runs / "coop" / "trace.rrd"
    kinds = _kind_bytes()
    seen = 0
    for kind, nbytes in kinds.items():
        ft_us = frame_time_ns(fd_length(nbytes), sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs) / 1e3
        try:
            t, lat = series_all(rrd, f"/bus/latency/{kind}")
        except AssertionError:
            continue  # no frame of this kind in the run
        _, arb = series_all(rrd, f"/bus/arbitration/{kind}")
        ok = ~np.isnan(lat[:, 0])
        assert ok.all() if kind in ("sync", "command", "sensor") else ok.any(), kind  # every step / some windows
        lat, arb = lat[ok], arb[ok]
        assert (lat >= ft_us - 1e-9).all(), kind  # no frame arrives faster than the wire allows
        assert (lat[:, 0] <= lat[:, 1]).all() and (lat[:, 1] <= lat[:, 2]).all()
        assert (arb >= 0).all()
        # every frame of a kind has the same length: latency = arbitration delay + frame time
        np.testing.assert_allclose(lat[:, 2], arb[:, 1] + ft_us, rtol=0, atol=1e-6)
        seen += 1
    assert seen >= 4  # sync, command, sensor, weight at least


def test_bus_rates_add_up_to_the_frames_in_the_log(runs):
    from wmr_cosim.bus.catalog import Catalog
    sc = load_scenario(runs / "coop" / "scenario.resolved.toml")
    rrd = runs / "coop" / "trace.rrd"
    km = Catalog().kind_map()
    frames = _candump_frames(runs / "coop" / "bus.log.gz")
    for kind in ("sync", "command", "sensor", "weight"):
        t, rate = series_all(rrd, f"/bus/rate/{kind}")
        window = np.full(len(t), sc.run.record_period)
        window[0] = sc.run.dt
        counted = rate[:, 0] * window
        logged = sum(1 for fid, _ in frames if km.get(fid) == kind)
        assert np.allclose(counted, np.round(counted))
        assert 0 <= logged - counted.sum() <= counted.max() + 1e-9, kind  # the tail after the last sample


def test_weight_exchanges_match_the_complete_arrays_in_the_log(runs):
    from wmr_cosim.bus.timing import frame_time_ns
    sc = load_scenario(runs / "coop" / "scenario.resolved.toml")
    rrd = runs / "coop" / "trace.rrd"
    frames = _candump_frames(runs / "coop" / "bus.log.gz")
    ft_ms = frame_time_ns(64, sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs) / 1e6
    for r, name in enumerate(sc.names):
        last = []
        for fid, data in frames:
            if fid == 0x400 + r:
                h = int.from_bytes(data[:5], "little")
                if (h >> 16) & 0xFFF == ((h >> 28) & 0xFFF) - 1:
                    last.append((h >> 28) & 0xFFF)
        t, v = series_all(rrd, f"/bus/weight_exchange/{name}")
        assert len(last) >= 2 and list(v[:, 0].astype(int)) == last
        assert (v[:, 1] >= v[:, 0] * ft_ms - 1e-9).all()  # count frames take at least count frame times


def test_bus_series_state_round_trips_mid_window():
    """A checkpoint between two samples: the restored series go on exactly as the original."""
    from types import SimpleNamespace

    from wmr_cosim.cosim.records.sampler import BusSeries

    rng = np.random.default_rng(3)
    kinds = ["command", "sensor", "sync", "weight", "other"]
    seg = iter(range(10**6))

    def frames(n):
        out = []
        for _ in range(n):
            i = int(rng.integers(0, 5))
            t = int(rng.integers(0, 10**6))
            st = t + int(rng.integers(0, 10**5))
            item = None
            if i == 3:  # a weight segment: seq 7, index k of 3
                h = 7 | (next(seg) % 3) << 16 | 3 << 28
                item = (0, SimpleNamespace(data=h.to_bytes(5, "little") + bytes(59)))
            out.append((i, 0x400 if i == 3 else 0x80, t, st, st + 50_000, item))
        return out

    a, b = BusSeries(kinds, 6, ["r1"]), None
    for j in range(6):
        batch = frames(int(rng.integers(0, 40)))
        half = len(batch) // 2
        for f in batch[:half]:
            for s_ in [a] if b is None else [a, b]:
                s_.on_frame(f)
        if j == 3:  # checkpoint here, through JSON as cosim/checkpoint.py stores non-array state
            st = a.state(j)
            arrays = {k: st.pop(k) for k in ("stats", "backlog")}
            st = json.loads(json.dumps(st)) | arrays
            b = BusSeries(kinds, 6, ["r1"])
            b.load_state(st, j)
        for s_ in [a] if b is None else [a, b]:
            for f in batch[half:]:
                s_.on_frame(f)
            s_.close_window(j, 0.01, j)
    np.testing.assert_array_equal(a.stats, b.stats)
    np.testing.assert_array_equal(a.backlog, b.backlog)
    assert a.exchanges == b.exchanges and len(a.exchanges) >= 3
