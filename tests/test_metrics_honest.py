"""Metrics that say what they measure (issue 9, item 16)."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.studies.experiments import paper_scenarios, window_steps
from wmr_cosim.cosim.records.metrics import robot_metrics
from wmr_cosim.cosim.records.trace import Trace
from wmr_cosim.cosim.run import lockstep_metrics
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
COOP = ROOT / "scenarios" / "paper-cooperative.toml"




def test_commanded_and_applied_voltages_are_reported_apart():
    """robot1's supply is limited to 1 mV: the controller still commands volts (it cannot move the
    robot), the motors see at most 1 mV, and the current obeys the armature equation for that."""
    sc = load_scenario(COOP).replace_run(duration=0.3).with_overrides({"robots[0].plant.u_max": 0.001})
    wheel_max = np.zeros(sc.n_robots)
    with Cosimulation(sc) as sim:
        sampler = sim.system.sampler
        track = sampler.track_currents

        def spy(y):  # the FMU outputs after each step: omega_R, omega_L are columns 5, 6
            np.maximum(wheel_max, np.abs(y[:, 5:7]).max(axis=1), out=wheel_max)
            track(y)
        sampler.track_currents = spy
        sim.run()
        m = lockstep_metrics(sim)
        tr = sampler.trace.truncated()
    r1, r2 = m["robots"]["robot1"], m["robots"]["robot2"]
    assert r1["u_cmd_peak_V"] > 1.0
    assert r1["u_applied_peak_V"] == pytest.approx(0.001)
    assert r2["u_applied_peak_V"] == r2["u_cmd_peak_V"] > 1.0  # no limit on robot2
    # L_a = 0: i = (u - k_b n_g omega_wheel) / r_a, so |i| <= (u_max + k_b n_g max|omega_wheel|) / r_a
    p = sc.robots[0].plant
    assert r1["i_peak_A"] <= (0.001 + p.k_b * p.n_g * wheel_max[0]) / p.r_a * (1 + 1e-9)
    assert r1["i_peak_A"] < 0.01 < r2["i_peak_A"]
    # the trace's voltage is the command (what the bridge set on the FMU's inputs)
    assert np.nanmax(np.abs(tr.u[0])) <= r1["u_cmd_peak_V"]


def test_metrics_of_an_empty_window_warn_nothing():
    """A trace window without samples gives NaN figures (JSON null), never a RuntimeWarning on stderr."""
    tr = Trace.allocate(["a"], 10, 4, 2)
    tr.t[:3] = [0.0, 0.1, 0.2]
    tr.n = 3  # x, y, ... all NaN: no telemetry
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = robot_metrics(tr, 0, z_max=np.zeros(4), violations=0, W=np.zeros((4, 2)), u_peak=0.0, i_peak=0.0,
                          duration=0.2)
    assert math.isnan(m["pos_rms_m"]) and all(math.isnan(v) for v in m["z_rms"])


def test_paper_quiet_prints_only_the_result_and_refuses_an_empty_knowledge_window(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(["paper", "--duration", "0.002", "--out", "p", "--quiet"])
    assert rc == 2 and err.count("\n") == 1 and "knowledge window" in err and "--duration" in err, err
    assert not (tmp_path / "p").exists()
    assert window_steps(paper_scenarios(0.002)["cooperative"]) == 0
    assert window_steps(paper_scenarios(0.02)["cooperative"]) == 1  # [0.018, 0.02]: k = 9 only (k < 10)
    assert window_steps(paper_scenarios(1.0)["cooperative"]) == 50  # [0.9, 1.0]: k = 450 ... 499
    # --quiet: the CLI hands run_paper no progress and a silent log (the run itself: test_paper.py)
    from wmr_cosim.cosim.studies import experiments

    seen = {}

    def fake_run_paper(out, duration, *, progress=True, log=print, fresh=False, **executor):
        seen.update(progress=progress)
        log("[1] cooperative: ...")
        return {"wall_s": 1.0, "verdicts": {"a": True, "b": False}, "verdict_scope": {"applies": True},
                "verdict_status": {"a": "PASS", "b": "MISS"}}
    monkeypatch.setattr(experiments, "run_paper", fake_run_paper)
    for quiet in (True, False):
        rc, out, err = run_cli(["paper", "--duration", "1", "--out", "p"] + (["--quiet"] if quiet else []))
        assert rc == 0 and err == "" and seen["progress"] is (not quiet)
        assert ("[1] cooperative" in out) is (not quiet)
        assert out.splitlines()[-3:] == ["p/report.md written (1 s)", "  PASS: a", "  MISS: b"]
