"""`wmr-cosim study` (cosim/studies/study.py): the exchange sets, and a 2-robot study end to end at 0.3 s.

Expectations: the definition of a derangement and its count (the recurrence D(n) = (n - 1)
(D(n - 1) + D(n - 2))), the Latin-square property of the cyclic shifts, the paper's two
exchanges, the study README's list; the run directories on disk (their metrics.json and
resolved scenarios, read independently of the study's table); the chained desired state of
the new trajectory (the exchanged start); a static run with another partner trajectory (the
robots of a static run do not interact: bit-identical traces).
"""
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from wmr_cosim.cosim.studies.experiments import PERMUTATIONS, static_scenario
from wmr_cosim.cosim.studies.study import exchange_name, exchange_set, load_study, run_study, study_scenarios

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "diverse-trajectories"
DURATION = 0.3


def _derangements(n: int) -> int:
    d = [1, 0]
    for k in range(2, n + 1):
        d.append((k - 1) * (d[k - 1] + d[k - 2]))
    return d[n]


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_exchange_sets(n):
    der = exchange_set(n, "derangements")
    assert len(der) == len(set(der)) == _derangements(n)
    assert all(sorted(p) == list(range(n)) and all(p[r] != r for r in range(n)) for p in der)
    cyc = exchange_set(n, "cyclic")
    assert len(cyc) == n - 1 and set(cyc) <= set(der)
    # a Latin square: every (knowledge i, trajectory j != i) pair exactly once
    pairs = [(r, p[r]) for p in cyc for r in range(n)]
    assert sorted(pairs) == [(i, j) for i in range(n) for j in range(n) if i != j]
    if n == 3:  # the paper's exchanges A and B are the cyclic shifts (and the only derangements)
        assert set(cyc) == set(der) == set(PERMUTATIONS.values())


def test_the_studys_exchanges_are_the_ones_its_docs_list():
    st = load_study(STUDY)
    n = study_scenarios(st)["cooperative"].n_robots
    names = [f"exchange-{exchange_name(p)}" for p in exchange_set(n, st["exchanges"])]
    assert st["exchanges"] == "cyclic" and names == ["exchange-2341", "exchange-3412", "exchange-4123"]
    doc = (STUDY / "README.md").read_text()
    assert all(f"`{x}`" in doc for x in names)
    assert exchange_name((1, 2, 3, 0)) == "2341" and exchange_name(tuple(range(1, 10)) + (0,)).startswith("2,3,")


@pytest.fixture(scope="module")
def two(tmp_path_factory, fmu_path):
    """A 2-robot study (the circle and the lemniscate of diverse-trajectories), 0.3 s per run."""
    d = tmp_path_factory.mktemp("study")
    for kind in ("cooperative", "decentralized"):
        data = tomllib.loads((STUDY / f"{kind}.toml").read_text())
        data["robots"] = data["robots"][1:3]
        data["graph"]["adjacency"] = [[0.0, 1.0], [1.0, 0.0]]
        (d / f"{kind}.toml").write_text(tomli_w.dumps(data))
    (d / "study.toml").write_text('[study]\nname = "two"\ncooperative = "cooperative.toml"\n'
                                  'decentralized = "decentralized.toml"\n')
    lines: list[str] = []
    m = run_study(d, d / "out", DURATION, progress=False, log=lines.append)
    return d, d / "out", m, lines


RUNS = ["cooperative", "decentralized", "cooperative-frozen-beta", "decentralized-frozen-beta",
        "static-cooperative", "static-decentralized", "exchange-21-cooperative", "exchange-21-decentralized"]


def test_study_table_has_every_knowledge_trajectory_pair_from_the_run_directories(two):
    d, out, m, _ = two
    assert list(m["experiments"]) == RUNS
    base = tomllib.loads((out / "cooperative" / "scenario.resolved.toml").read_text())
    names = [r["name"] for r in base["robots"]]
    assert names == ["circle", "lemniscate"]
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0].startswith("start,knowledge,robot,trajectory,runs,pos_rms_m")
    assert all(r.startswith("rest,") for r in rows[1:])  # the study's one start (study.starts)
    rows = [r.split(",")[1:] for r in rows[1:]]
    assert sorted((r[0], r[1], r[2]) for r in rows) == sorted(
        (k, a, b) for k in ("cooperative", "decentralized") for a in names for b in names)
    for kind, robot, traj, run, pos, own, ratio, viol, zmax in rows:
        i, j = names.index(robot), names.index(traj)
        assert run == (f"static-{kind}" if i == j else f"exchange-21-{kind}")
        disk = json.loads((out / run / "metrics.json").read_text())["robots"][robot]
        assert float(pos) == disk["pos_rms_m"] and int(viol) == disk["constraint_violations"]
        assert float(zmax) == max(disk["z_max_ratio"])
        sc = tomllib.loads((out / run / "scenario.resolved.toml").read_text())
        assert sc["run"]["learning"] == "static"
        assert Path(sc["run"]["knowledge"]) == out / kind / "knowledge.npz"
        rb = sc["robots"][i]
        assert rb["trajectory"] == base["robots"][j]["trajectory"]
        # the exchanged robot starts as on its own trajectory: at the new desired chained state, x3 + 0.2
        from wmr_cosim.controller.trajectory import make_trajectory
        xd = make_trajectory(rb["trajectory"]).chained(0.0)[:3]
        assert np.allclose(rb["x0"], xd + np.array([0.0, 0.0, 0.2]), rtol=0, atol=1e-12)
        own_disk = json.loads((out / f"static-{kind}" / "metrics.json").read_text())["robots"][traj]["pos_rms_m"]
        assert float(own) == own_disk and float(ratio) == pytest.approx(float(pos) / own_disk, rel=1e-15)
    # the learning runs: weights over the bus for cooperative only, beta frozen where named
    for name in RUNS[:4]:
        sc = tomllib.loads((out / name / "scenario.resolved.toml").read_text())
        assert sc["run"]["duration"] == DURATION and sc["controller"]["freeze_beta"] == name.endswith("frozen-beta")
        assert sc["run"]["learning"] == name.split("-")[0]
    assert m["experiments"]["cooperative"]["bus"]["weight_exchanges"] > 0


def test_study_report_holds_the_verdicts_matrices_and_plots(two):
    _, out, m, _ = two
    disk = json.loads((out / "metrics.json").read_text())
    assert disk["verdicts"] == m["verdicts"] and len(m["verdicts"]) == 5
    assert all(isinstance(v, bool) for v in m["verdicts"].values())
    for beta in ("adaptive_beta", "frozen_beta"):
        ratio = disk["offline_approximation"][beta]["foreign_ratio_dec_over_coop"]
        assert set(ratio) == {"circle", "lemniscate"} and all(math.isfinite(v) and v > 0 for v in ratio.values())
    report = (out / "report.md").read_text()
    assert "## Does cooperative knowledge generalise to distinct orbits?" in report and m["answer"] in report
    for k, ok in m["verdicts"].items():
        assert f"| {k} | {'PASS' if ok else 'MISS'} |" in report
    for f in ("static-pos-rms.png", "offline-errors.png"):
        assert (out / "plots" / f).stat().st_size > 1000 and f"](plots/{f})" in report
    assert "| circle | lemniscate |" in report and "| exchange-21-decentralized |" in report


def test_study_rerun_reuses_every_finished_run(two):
    d, out, m, _ = two
    stamps = {n: (out / n / "metrics.json").stat().st_mtime_ns for n in RUNS}
    lines: list[str] = []
    again = run_study(d, out, DURATION, progress=False, log=lines.append)
    assert sum("reusing" in s for s in lines) == len(RUNS)
    assert {n: (out / n / "metrics.json").stat().st_mtime_ns for n in RUNS} == stamps
    assert again["static_matrices"] == m["static_matrices"] and again["verdicts"] == m["verdicts"]


def test_robots_of_a_static_run_do_not_interact(two, fmu_path):
    """Why the cyclic shifts suffice: robot 1's run on W_bar_1 and trajectory 2 is the same, bit for
    bit, whether robot 2 tracks trajectory 1 (exchange-21) or trajectory 2 too."""
    from wmr_cosim.cosim.run import run_scenario

    d, out, _, _ = two
    base = study_scenarios(load_study(d), DURATION)["cooperative"]
    sc = static_scenario(base, out / "cooperative" / "knowledge.npz", "check", (1, 1), shift=(0, 1, 2))
    run_scenario(sc, out.parent / "check", fmu_path=fmu_path)
    with np.load(out / "exchange-21-cooperative" / "trace.npz") as a, np.load(out.parent / "check" / "trace.npz") as b:
        per_robot = [k for k in a.files if a[k].ndim >= 2 and a[k].shape[0] == 2 and k != "w_snap"]
        assert {"x", "y", "z", "u", "fhat"} <= set(per_robot)
        for k in per_robot:
            assert np.array_equal(a[k][0], b[k][0]), k
        assert not np.array_equal(a["xd"][1], b["xd"][1])  # the partner did change trajectory


@pytest.mark.parametrize("text, fragment", [
    ('[study]\nname = "x"\ncooperative = "d.toml"\n', "study.decentralized: required"),
    ('[study]\nname = "x"\ncooperative = "nope.toml"\ndecentralized = "d.toml"\n', "study.cooperative: file not found"),
    ('[study]\nname = "x"\nexchanges = "all"\n', "study.exchanges: expected one of cyclic, derangements"),
    ('[study]\nname = "x"\nworkers = 2\n', "study.workers: unknown field"),
    ('[sweep]\nname = "x"\n', "expected exactly one table [study]"),
])
def test_bad_study_file_is_one_line_exit_2(tmp_path, capsys, text, fragment):
    from wmr_cosim.cosim.cli import main

    (tmp_path / "study.toml").write_text(text)
    (tmp_path / "d.toml").write_text("")
    assert main(["study", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_study_out_is_never_a_run_directory_or_one_holding_user_files(tmp_path, capsys, monkeypatch):
    """`study --out` obeys the rule of `run`, `sweep` and `paper`: a run directory, one inside a
    run, or one holding a file no study wrote is one line, exit 2, nothing written, nothing run."""
    import os

    import wmr_cosim.cosim.studies.study as study
    from wmr_cosim.cosim.cli import main

    r1 = tmp_path / "r1"
    r1.mkdir()
    (r1 / ".wmr-run.json").write_text('{"format": "wmr-cosim/run"}')
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    monkeypatch.setattr(study, "run_experiments", lambda *a, **k: 1 / 0)  # nothing may run
    before = sorted(os.walk(tmp_path))
    for out, fragment in ((r1, "a run directory (.wmr-run.json)"), (r1 / "st", f"inside the run directory {r1}"),
                          (tmp_path / "foreign", "holds 'notes.txt', which no study wrote")):
        assert main(["study", str(STUDY), "--out", str(out), "--duration", "0.5", "--quiet"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], lines
    assert sorted(os.walk(tmp_path)) == before
