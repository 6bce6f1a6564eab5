"""Trace review (issue 13): recordings that say what they are, runs compared in one recording.

Everything is read back from the files with rerun.chunk.RrdReader and compared with the run
directory's own files (scenario.resolved.toml, metrics.json, trace.npz), which are written
by other code paths (tomli-w, json, numpy)."""
from __future__ import annotations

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
