"""Trace review (issue 13): recordings that say what they are, runs compared in one recording.

Everything is read back from the files with rerun.chunk.RrdReader and compared with the run
directory's own files (scenario.resolved.toml, metrics.json, trace.npz), which are written
by other code paths (tomli-w, json, numpy)."""
from __future__ import annotations

import gzip
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from wmr_cosim.cosim.cli import main
from wmr_cosim.cosim.compare import compare_runs, paper_pairs, write_paper_recordings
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


_CHUNKS: dict = {}


def chunks(path):
    """The chunks of a recording (read once per file version: the tests read the same files often)."""
    st = Path(path).stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    if key not in _CHUNKS:
        _CHUNKS[key] = list(RrdReader(path).stream().collect().stream().to_chunks())
    return _CHUNKS[key]


def view_names(path):
    """Display names of the views in the recording's blueprint."""
    reader = RrdReader(path)
    views = set()
    for ch in reader.stream(store=reader.blueprints()[0]).collect().stream().to_chunks():
        rb = ch.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            views.add(rb.column(rb.schema.names.index("ViewBlueprint:display_name")).to_pylist()[0][0])
    return views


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
    assert view_names(rrd) == view_names(src) | {"verdicts"}  # the same tabs (Bus included), and the verdicts


def test_compare_puts_each_run_under_its_name_with_its_own_values(runs, compared):
    out = compared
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


@pytest.mark.parametrize("case", ["not-a-dir", "no-trace", "bad-suffix", "out-is-dir", "bad-npz", "out-under-a-file"])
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
    elif case == "out-under-a-file":
        (tmp_path / "afile").write_bytes(b"")
        out = tmp_path / "afile" / "x.rrd"
    else:
        (tmp_path / "bad").mkdir()
        (tmp_path / "bad" / "trace.npz").write_bytes(b"not a zip")
        args.append(str(tmp_path / "bad"))
    assert main(["compare", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ") and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix in (".rrd", ".txt") and p.is_file()) == []


def _tree(d: Path) -> dict[str, str]:
    """Every entry of directory `d` (hidden ones included) -> sha256 of its bytes."""
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}


@pytest.mark.parametrize("case", ["a-run-file", "an-input-file", "a-new-name-in-a-run", "inside-an-input"])
def test_compare_out_never_writes_into_a_run_directory(runs, tmp_path, capsys, case):
    """A run directory holds only what its run wrote: --out on one of its files (listed in its
    .wmr-run.json) would replace it, a new name would stop the next run into it; one line, exit 2,
    before anything is written, every file of the run byte for byte as before."""
    run = tmp_path / "r1copy"
    shutil.copytree(runs / "coop", run)  # a finished run: its manifest lists trace.rrd
    assert "trace.rrd" in json.loads((run / ".wmr-run.json").read_text())["files"]
    inputs, out = [runs / "coop"], run / "trace.rrd"
    if case == "an-input-file":
        inputs = [run]
    elif case == "a-new-name-in-a-run":
        out = run / "compare.rrd"
    elif case == "inside-an-input":  # an input without a manifest (a run of an older version, a copy)
        (run / ".wmr-run.json").unlink()
        inputs, out = [run], run / "compare.rrd"
    before = _tree(run)
    assert main(["compare", *map(str, inputs), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: --out ") and str(out) in err
    assert _tree(run) == before


@pytest.mark.parametrize("case", ["under-a-file", "proc"])
def test_compare_out_that_cannot_be_written_is_one_line(runs, tmp_path, capsys, case):
    """A parent that is a file: exit 2 before anything is read. A directory that takes no file
    (/proc, where root may write as far as access(2) says): a file really created there decides,
    before anything is read (issue 23 item 15): exit 2, no traceback."""
    if case == "under-a-file":
        (tmp_path / "afile").write_bytes(b"mine")
        out, code = tmp_path / "afile" / "x.rrd", 2
    else:
        if not Path("/proc").is_dir():
            pytest.skip("no /proc")
        out, code = Path("/proc/wmr-cosim-compare.rrd"), 2
    assert main(["compare", str(runs / "coop"), "--out", str(out)]) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wmr-cosim: error: ") and str(out) in err
    assert not os.path.lexists(out)
    if case == "under-a-file":
        assert (tmp_path / "afile").read_bytes() == b"mine" and sorted(os.listdir(tmp_path)) == ["afile"]


def test_paper_writes_its_comparisons_beside_its_run_directories(runs, tmp_path):
    """`wmr-cosim paper`'s directory holds run directories but is none: compare-*.rrd go there."""
    paper = tmp_path / "paper"
    shutil.copytree(runs / "coop", paper / "cooperative")
    shutil.copytree(runs / "two", paper / "decentralized")
    dirs = {n: paper / n for n in ("cooperative", "decentralized")}
    outs = write_paper_recordings(paper, dirs, {"cooperative: pos_rms <= 1e-3 m": True})
    assert outs == [paper / "compare-cooperative-vs-decentralized.rrd"]
    prefixes = {c.entity_path.split("/")[1] for c in chunks(outs[0])} - {"about", "__properties"}
    assert prefixes == {"paper-cooperative", "two-robots"}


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


# ---------------------------------------------------------------------------------------------
# events in the trace: weight exchanges, deadline misses (a faulted run), and the bus in compare

SILENCE = (0.3, 0.5)  # controller 2 off the bus [s)
INJECT = {"robot": 2, "kind": "corrupted", "period": 0.3, "start": 0.15}  # on robot 2's (a neighbour's) ID
ARRAY_REASONS = ("incomplete", "malformed", "shape", "no_base", "checksum", "nonfinite", "bad_mac", "replay")


@pytest.fixture(scope="module")
def faulted(tmp_path_factory, fmu_path):
    d = tmp_path_factory.mktemp("faulted") / "faulted"
    sc = fit_window(load_scenario(COOP).replace_run(duration=1.0, name="faulted"))
    sc = sc.with_overrides({"faults.silent": [{"node": "controller:2", "start": SILENCE[0], "stop": SILENCE[1]}],
                            "faults.foreign_weights": [INJECT]})
    run_scenario(sc, d, fmu_path=fmu_path)
    return d


def text_log(path, entity):
    """[(time [ns], text, level)] of a TextLog entity, time-sorted."""
    rows = []
    for ch in chunks(path):
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        t = rb.column(names.index("sim_time")).cast(pa.int64()).to_pylist()
        rows.extend(zip(t, (v[0] for v in rb.column(names.index("TextLog:text")).to_pylist()),
                        (v[0] for v in rb.column(names.index("TextLog:level")).to_pylist())))
    assert rows, f"{entity} not in {path}"
    return sorted(rows, key=lambda r: r[0])


def _decisions(text):
    """{receiver: outcome} of an exchange row ("robot1 accepted, robot3 rejected (checksum)")."""
    import re
    return {m[0]: m[2] or m[1] for m in re.findall(r"(robot\d) (accepted|refused|no complete array|rejected \((\w+)\))",
                                                   text.split(": ", 1)[1])}


def test_weight_exchange_events_match_the_nodes_counts_and_the_injected_arrays(faulted):
    import re
    sc = load_scenario(faulted / "scenario.resolved.toml")
    m = json.loads((faulted / "metrics.json").read_text())
    rows = text_log(faulted / "trace.rrd", "/bus/exchange_log")
    sent = [(t, re.match(r"(robot\d) sends seq (\d+): (key-frame|delta)", x), x) for t, x, _ in rows if " sends seq " in x]
    foreign = [(t, x) for t, x, _ in rows if "not sent by" in x]
    assert len(sent) + len(foreign) == len(rows)
    # every exchange a node made is a row; key-frames are the first and every keyframe_every-th
    assert len(sent) == m["bus"]["weight_exchanges"]
    for t, g, _ in sent:
        assert (g[3] == "key-frame") == (int(g[2]) % sc.bus.weight_keyframe_every == 0)
        assert not (g[1] == "robot2" and SILENCE[0] <= t * 1e-9 < SILENCE[1])  # silent: sends nothing
    # the injected arrays (fault config): one row each, rejected by each of robot 2's graph neighbours
    expect = len(np.arange(INJECT["start"], sc.run.duration, INJECT["period"]))
    assert len(foreign) == expect == m["faults"]["injected"]["foreign_weight_arrays"]["corrupted"]
    nbrs = {f"robot{j + 1}" for j in range(sc.n_robots) if sc.graph[1, j] and j != 1}
    for _, x in foreign:
        d = _decisions(x)
        assert set(d) == nbrs and all(v in ("checksum", "malformed", "shape") for v in d.values()), x
    # each receiver's decisions in the rows are the node's own counts
    for r, name in enumerate(sc.names):
        ctl = m["faults"]["controllers"][name]
        got = [d[name] for _, x, _ in rows for d in [_decisions(x)] if name in d]
        assert got.count("accepted") == ctl["weight_arrays_accepted"] > 0
        assert got.count("refused") == ctl["weight_arrays_refused"]
        for reason in ARRAY_REASONS:
            assert got.count(reason) == ctl["weight_rejects"].get(reason, 0), (name, reason)
    # robot 2 was off the bus: its neighbours' arrays of that time never reached it
    missed = [t for t, x, _ in rows if _decisions(x).get("robot2") == "no complete array"]
    assert missed and all(SILENCE[0] <= t * 1e-9 < SILENCE[1] for t in missed)
    # the cumulative counts end at the totals
    t, c = series_all(faulted / "trace.rrd", "/bus/exchange_counts")
    keys = sum(1 for _, g, _ in sent if g[3] == "key-frame")
    accepted = sum(v["weight_arrays_accepted"] for v in m["faults"]["controllers"].values())
    assert (np.diff(c, axis=0) >= 0).all()
    assert c[-1, 0] == keys and c[-1, 1] == len(sent) - keys and c[-1, 2] == accepted
    assert c[-1, 3] == sum(len([o for o in _decisions(x).values() if o not in ("accepted", "no complete array")])
                           for _, x, _ in rows)


def test_deadline_miss_events_match_the_metrics_and_the_silence(faulted):
    import re
    sc = load_scenario(faulted / "scenario.resolved.toml")
    m = json.loads((faulted / "metrics.json").read_text())
    rows = text_log(faulted / "trace.rrd", "/bus/deadline_log")
    per = {name: 0 for name in sc.names}
    eps = []
    for t, x, level in rows:
        g = re.match(r"(\w+): (\d+) deadline miss(?:es)? in steps? (\d+)(?:-(\d+))?", x)
        per[g[1]] += int(g[2])
        eps.append((g[1], int(g[3]), int(g[4] or g[3]), int(g[2]), x, level))
    assert sum(per.values()) == m["bus"]["deadline_misses"] > 0
    for name, rb in m["robots"].items():
        assert per[name] == m["steps"] - rb["commands_applied"]
    # controller 2 was silent for [0.3, 0.5) s: its commands of those steps never came, one episode;
    # the bridge's watchdog stops the robot once command_timeout_steps steps had none (docs/design.md)
    k0, k1 = round(SILENCE[0] / sc.run.dt), round(SILENCE[1] / sc.run.dt)
    (ep,) = [e for e in eps if e[0] == "robot2"]
    assert ep[1:4] == (k0, k1 - 1, k1 - k0)
    timeout = round(m["faults"]["plant"]["command_timeout_s"] / sc.run.dt)
    assert f"then 0 V (safe stop) from step {k0 + timeout - 1}" in ep[4] and ep[5] == "ERROR"
    assert m["faults"]["plant"]["safe_stops"] == 1


def test_deadline_episodes_are_rate_limited(monkeypatch):
    """A long outage is one row per DEADLINE_SPAN_S, scattered misses merge within DEADLINE_MERGE_S,
    beyond DEADLINE_MAX_ROWS the rest is one summary row, and nothing is lost from the counts."""
    import re

    from wmr_cosim.cosim.records import sampler
    from wmr_cosim.cosim.records.sampler import DEADLINE_MERGE_S, DEADLINE_SPAN_S, DeadlineLog

    dt = 0.002
    log = DeadlineLog(["a", "b"], dt)
    span, merge = round(DEADLINE_SPAN_S / dt), round(DEADLINE_MERGE_S / dt)
    for k in range(1000, 1000 + 100_000):  # a 200 s outage of robot a, safe stop after 10 steps
        log.on_miss(0, k, k >= 1009)
    flaps = list(range(0, 3 * span, merge))  # robot b: a miss every `merge` steps for 3 s: merged
    flaps += [10 * span, 10 * span + merge + 1]  # two misses too far apart: two rows
    for k in flaps:
        log.on_miss(1, k, False)
    eps = log.episodes()
    a = [e for e in eps if e[0] == 0]
    b = [e for e in eps if e[0] == 1]
    assert len(a) == -(-100_000 // span) and sum(e[3] for e in a) == 100_000
    assert a[0][4] == 1009 and all(e[4] == e[1] for e in a[1:])  # 0 V from step 1009, then throughout
    assert len(b) == 3 + 2 and sum(e[3] for e in b) == len(flaps)
    tl = log.text_log()
    texts = [x for x in tl.texts if x.startswith("a: ")]
    assert len(tl.texts) == len(eps) and len(texts) == len(a)
    assert texts[0] == "a: 500 deadline misses in steps 1000-1499 (2.000-2.998 s): last command held, then 0 V (safe stop) from step 1009"
    assert all(x.endswith("0 V (safe stop) throughout") for x in texts[1:])
    monkeypatch.setattr(sampler, "DEADLINE_MAX_ROWS", 3)
    capped = DeadlineLog(["a"], dt)
    for k in range(0, 50 * 2 * merge, 2 * merge):  # 50 separate misses
        capped.on_miss(0, k, False)
    tl = capped.text_log()
    assert len(tl.texts) == 3 + 1 + 1  # kept, the open one, the summary
    (summary,) = [x for x in tl.texts if "not listed" in x]
    assert summary.startswith("46 later deadline-miss episodes (46 misses)")
    assert sum(int(re.match(r"a: (\d+)", x)[1]) for x in tl.texts if x.startswith("a: ")) + 46 == 50


@pytest.fixture(scope="module")
def compared(runs, faulted, tmp_path_factory):
    return compare_runs([runs / "coop", runs / "two", faulted], tmp_path_factory.mktemp("cmp") / "cmp.rrd")


def test_compare_has_each_runs_bus_series_and_logs_with_the_source_values(runs, faulted, compared):
    out = compared
    cmp_paths = {c.entity_path for c in chunks(out)}
    for prefix, d in (("/paper-cooperative", runs / "coop"), ("/two-robots", runs / "two"), ("/faulted", faulted)):
        src = d / "trace.rrd"
        bus = sorted({c.entity_path for c in chunks(src) if c.entity_path.startswith("/bus/")} - {"/bus/load"})
        assert any(p.startswith("/bus/latency/") for p in bus)
        for e in bus:
            assert prefix + e in cmp_paths, (prefix, e)
            if e.endswith("_log"):
                assert text_log(out, prefix + e) == text_log(src, e)
            else:
                a, b = series_all(src, e), series_all(out, prefix + e)
                np.testing.assert_array_equal(a[0], b[0])
                np.testing.assert_array_equal(a[1], b[1])
    # the decentralized run exchanges no weights: absent there, present for the cooperative runs
    assert "/faulted/bus/exchange_log" in cmp_paths and "/paper-cooperative/bus/exchange_log" in cmp_paths
    assert not any(p.startswith("/two-robots/bus/weight_exchange") or p == "/two-robots/bus/exchange_log"
                   for p in cmp_paths)
    # series names start with the run name
    for ch in chunks(out):
        if ch.is_static and ch.entity_path == "/faulted/bus/latency/sensor":
            rb = ch.to_record_batch()
            names = rb.column(rb.schema.names.index("SeriesLines:names")).to_pylist()[0]
            assert names and all(n.startswith("faulted sensor latency") for n in names)
    # the Bus tab overlays every run
    views = view_names(out)
    from wmr_cosim.cosim.records.recorder import BUS_LOGS
    assert {f"{v}, every run" for v in BUS_LOGS.values()} <= views
    assert "sensor: latency queued → end of frame [µs] (p50, p90, max per window), every run" in views
