"""The paper pipeline end to end at a short duration: every experiment, the report, the figures."""
import json
import math

import numpy as np

from wmr_cosim.cosim.studies.experiments import PERMUTATIONS, paper_scenarios, run_paper


def test_paper_scenarios_start_every_robot_at_the_paper_offset():
    base = paper_scenarios(10.0)["cooperative"]
    assert base.run.knowledge_window == (9.0, 10.0)
    for rb in base.robots:
        x3d0 = rb.make_trajectory().chained(0.0)[2]
        assert abs(rb.x0[2] - x3d0 - 0.2) < 1e-12 and rb.xi0 == (0.0, 0.0)


def test_paper_short_run_writes_report_figures_and_metrics(tmp_path, fmu_path, monkeypatch):
    lines = []
    monkeypatch.chdir(tmp_path.parent)  # a relative --out, as in the README's first command
    m = run_paper(tmp_path.name, 2.0, progress=False, log=lines.append)
    names = {"cooperative", "decentralized", "cooperative-frozen-beta", "decentralized-frozen-beta",
             "static-cooperative", "static-decentralized", "exchange-A-cooperative", "exchange-A-decentralized",
             "exchange-B-cooperative", "exchange-B-decentralized"}
    assert set(m["experiments"]) == names
    for n in names:
        assert (tmp_path / n / "metrics.json").is_file() and (tmp_path / n / "trace.rrd").is_file()
    # exchanged robots really run on the other trajectories
    for p, perm in PERMUTATIONS.items():
        from wmr_cosim.cosim.scenario import load_scenario
        sc = load_scenario(tmp_path / f"exchange-{p}-cooperative" / "scenario.resolved.toml")
        base = load_scenario(tmp_path / "cooperative" / "scenario.resolved.toml")
        for r, j in enumerate(perm):
            assert sc.robots[r].trajectory == base.robots[j].trajectory
            x3d0 = sc.robots[r].make_trajectory().chained(0.0)[2]
            assert abs(sc.robots[r].x0[2] - x3d0 - 0.2) < 1e-12
        assert sc.run.learning == "static"
    disk = json.loads((tmp_path / "metrics.json").read_text())
    assert set(disk["verdicts"]) == set(m["verdicts"]) and all(isinstance(v, bool) for v in disk["verdicts"].values())
    # 2 s is not the paper's 500 s: every verdict N/A, with the reason and the length it needs
    assert disk["verdict_status"] == {k: "N/A" for k in m["verdicts"]}
    assert disk["verdict_scope"]["applies"] is False and disk["verdict_scope"]["paper_duration_s"] == 500.0
    assert "runs of 500 s, and these ran 2 s" in disk["verdict_scope"]["reason"]
    approx = disk["offline_approximation"]
    for kind in ("adaptive_beta", "frozen_beta"):
        table = approx[kind]["relative_rms_error"]
        assert set(table) == {"cooperative", "decentralized"}
        for rows in table.values():
            assert set(rows) == {"robot1", "robot2", "robot3"}
            for row in rows.values():
                # every orbit has samples after 2 s, and no W_bar predicts f exactly: finite and > 0
                assert all(v is not None and math.isfinite(v) and v > 0 for v in row.values()), row
        assert set(approx[kind]["foreign_ratio_dec_over_coop"]) == {"robot1", "robot2", "robot3"}
    report = (tmp_path / "report.md").read_text()
    assert "## Verdicts" in report and "| exchange-B-decentralized |" in report
    verdict_lines = [ln for ln in report.splitlines() if ln.startswith("- ") and ln[2:].split(":")[0] in
                     ("PASS", "MISS", "N/A")]
    assert len(verdict_lines) == len(m["verdicts"]) and all(ln.startswith("- N/A: ") for ln in verdict_lines)
    assert "runs of 500 s" in report and "--duration 500" in report
    assert "`bus.log.gz`" in report and "`bus.log`" not in report  # the file the runs wrote (issue 26)
    assert all((tmp_path / n / "bus.log.gz").is_file() for n in names)
    figs = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert "cooperative-tracking-errors.png" in figs and "cooperative-weights-robot2.png" in figs
    assert "exchange-A-cooperative-xy.png" in figs
    for f in figs:
        assert f"figures/{f}" in report
    # comparison recordings, linked from the report; the verdicts are in every run's recording
    from rerun.chunk import RrdReader
    for f in ("compare-cooperative-vs-decentralized.rrd", "compare-exchange-A.rrd", "compare-exchange-B.rrd"):
        assert (tmp_path / f).is_file() and f"]({f})" in report
    verdict_docs = [ch for ch in RrdReader(tmp_path / "static-cooperative" / "trace.rrd").stream().collect().stream()
                    .to_chunks() if ch.entity_path == "/about/verdicts"]
    text = verdict_docs[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert all(f"**N/A**: {k}" in text for k in m["verdicts"]) and "runs of 500 s" in text
    assert "PASS" not in text and "MISS" not in text
    # a second call reuses every finished run instead of running it again
    lines.clear()
    run_paper(tmp_path.name, 2.0, progress=False, log=lines.append)
    assert sum("reusing" in s for s in lines) == len(names)


def test_paper_out_is_never_a_run_directory_or_one_holding_user_files(tmp_path, capsys, monkeypatch):
    """`paper --out` obeys `run`'s rule: one line, exit 2, nothing written, before any run starts."""
    import os
    from pathlib import Path

    import wmr_cosim.cosim.studies.experiments as ex
    from wmr_cosim.cosim.cli import main
    from wmr_cosim.cosim.run import run_scenario

    run_scenario(paper_scenarios(0.1)["cooperative"], tmp_path / "r1")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    (tmp_path / "mixed" / "cooperative").mkdir(parents=True)  # an earlier paper's run ... and a user's file
    (tmp_path / "mixed" / "todo.md").write_text("mine")
    monkeypatch.setattr(ex, "run_experiments", lambda *a, **k: 1 / 0)  # nothing may run
    snap = lambda: {os.path.relpath(os.path.join(r, n), tmp_path): (Path(r, n).read_bytes() if n in fs else None)  # noqa: E731
                    for r, ds, fs in os.walk(tmp_path) for n in ds + fs}
    before = snap()
    for out, fragment in ((tmp_path / "r1", "a run directory (.wmr-run.json)"),
                          (tmp_path / "r1" / "paper", f"inside the run directory {tmp_path / 'r1'}"),
                          (tmp_path / "foreign", "holds 'notes.txt', which no paper wrote"),
                          (tmp_path / "mixed", "holds 'todo.md', which no paper wrote")):
        assert main(["paper", "--out", str(out), "--duration", "0.5", "--workers", "1", "--quiet"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("wmr-cosim: error: ") and fragment in lines[0], lines
    assert snap() == before


def test_verdicts_apply_from_the_paper_length_on_and_say_so(monkeypatch, capsys):
    """`verdict_scope`: the paper's thresholds judge runs of its own length (500 s, read from the
    paper scenario) or longer; below, every verdict is N/A with the reason, which `wmr-cosim paper`
    prints; a MISS at full length is printed as MISS; the exit code is 0 either way (as before)."""
    import tomllib
    from pathlib import Path

    import wmr_cosim.cosim.studies.experiments as ex
    from wmr_cosim.cosim.cli import main

    toml = tomllib.loads((Path(ex.SCENARIO_DIR) / "paper-cooperative.toml").read_text())
    assert ex.paper_duration() == toml["run"]["duration"] == 500.0
    v = {"claim a": True, "claim b": False}
    for d, applies in ((500.0, True), (600.0, True), (499.9, False), (20.0, False)):
        scope = ex.verdict_scope(d)
        assert scope["applies"] is applies and scope["paper_duration_s"] == 500.0
        assert ex.verdict_status(v, scope) == ({"claim a": "PASS", "claim b": "MISS"} if applies
                                               else {"claim a": "N/A", "claim b": "N/A"})
        assert (scope["reason"] is None) == applies
    assert "runs of 500 s, and these ran 20 s" in ex.verdict_scope(20.0)["reason"]

    for d in (20.0, 500.0):
        def fake(out, duration, **kw):
            scope = ex.verdict_scope(d)
            return {"wall_s": 1.0, "verdicts": v, "verdict_scope": scope, "verdict_status": ex.verdict_status(v, scope)}

        monkeypatch.setattr(ex, "run_paper", fake)
        assert main(["paper", "--out", "unused", "--duration", f"{d:g}", "--quiet"]) == 0
        out = capsys.readouterr().out.splitlines()[1:]
        if d == 20.0:
            assert out[0].startswith("  verdicts not applicable: the thresholds are the paper's, for runs of 500 s")
            assert out[1:] == ["  N/A: claim a", "  N/A: claim b"]
        else:
            assert out == ["  PASS: claim a", "  MISS: claim b"]
