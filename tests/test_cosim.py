"""Co-simulation master (lockstep): determinism, run directory, recording, agreement with the direct loop."""
import gzip
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.cosim.direct import direct_closed_loop
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.run import fit_window, run_scenario
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.records.trace import Trace

ROOT = Path(__file__).resolve().parent.parent
COOP = ROOT / "scenarios" / "paper-cooperative.toml"


def _sc(duration, path=COOP, **over):
    sc = fit_window(load_scenario(path).replace_run(duration=duration))
    return sc.with_overrides(over) if over else sc


def _final(sim):
    return (sim.y.copy(), [n.ctrl.W.copy() for n in sim.nodes], [n.ctrl.beta.copy() for n in sim.nodes],
            sim.trace.truncated())


def test_lockstep_is_bit_identical_for_the_same_scenario(fmu_path):
    sc = _sc(1.5)
    outs = []
    for _ in range(2):
        with Cosimulation(sc, fmu_path=fmu_path) as sim:
            sim.run()
            outs.append(_final(sim))
    (ya, Wa, ba, ta), (yb, Wb, bb, tb) = outs
    assert np.array_equal(ya, yb)
    assert all(np.array_equal(a, b) for a, b in zip(Wa, Wb))
    assert all(np.array_equal(a, b) for a, b in zip(ba, bb))
    assert ta.equals(tb)
    # and the weights did move: the comparison is not between two trivial states
    assert all(np.abs(W).max() > 1e-3 for W in Wa)


@pytest.mark.parametrize("scenario,bus,tol", [
    ("paper-decentralized.toml", {}, 2e-4),
    # full float16 arrays every 0.1 s on a 1M/8M bus: the weights the nodes fold in are the direct loop's
    # to float16 precision, a little later (segments spread over ~10 steps)
    ("paper-cooperative.toml", {"bus.weight_encoding": "float16", "bus.data_bitrate": 8_000_000, "bus.allow_overload": True}, 5e-3),
    # the default delta coding caps every exchange at 16 frames: during learning the neighbours' copies
    # lag (error feedback, key-frame every 1 s); measured 7-13 mm here
    ("paper-cooperative.toml", {}, 2e-2),
], ids=["decentralized", "cooperative-float16", "cooperative-delta"])
def test_cosimulation_agrees_with_the_direct_loop(fmu_path, scenario, bus, tol):
    """FMU (bit-identical to the reference plant) + bus (quantised signals) stay close to the direct loop.

    Decentralized: the only differences are the sensor quantisation (10 um, 1 urad, 1 um/s) and the
    2 mV command resolution, so the paths agree to a fraction of a millimetre. Cooperative: the bus
    also delays and delta-codes the weights (staggered exchanges, segments spread over steps), where
    the direct loop folds in exact weights every 0.1 s: agreement within a centimetre during the
    learning transient."""
    sc = _sc(4.0, ROOT / "scenarios" / scenario, **bus)
    with Cosimulation(sc, fmu_path=fmu_path) as sim:
        sim.run()
        tr = sim.trace.truncated()
    rb = sc.robots
    period = int(round(sc.bus.weight_period / sc.run.dt))
    params = sc.controller
    res = direct_closed_loop(params, [r.make_trajectory() for r in rb], [r.x0 for r in rb], sc.graph,
                             sc.run.dt, sc.run.duration, plant=rb[0].plant, exchange_every=period)
    every = sc.run.record_every
    for r in range(3):
        pe_direct = res.pos_err[r, ::every][: tr.n]
        pe_cosim = np.hypot(tr.x[r] - tr.xd[r], tr.y[r] - tr.yd[r])
        assert np.max(np.abs(pe_cosim - pe_direct)) < tol, r
        # both start 0.2 m off and have come closer after 4 s
        assert pe_cosim[0] == pytest.approx(0.2, abs=1e-4) and pe_cosim[-1] < pe_cosim[0]


def test_run_directory_has_every_record(tmp_path, fmu_path):
    sc = _sc(2.0)
    out = tmp_path / "run"
    m = run_scenario(sc, out, fmu_path=fmu_path)
    for name in ("trace.rrd", "metrics.json", "bus.log.gz", "scenario.resolved.toml", "trace.npz",
                 "knowledge.npz", "knowledge.json"):
        assert (out / name).stat().st_size > 0, name
    assert not list(tmp_path.glob(".run.partial-*")), "staging directory left behind"
    disk = json.loads((out / "metrics.json").read_text())
    assert disk["scenario_sha256"] == sc.sha256() == m["scenario_sha256"]
    for r in disk["robots"].values():
        for key in ("pos_rms_m", "z_rms", "z_max_ratio", "constraint_violations", "f_err_rms", "f_rms",
                    "w_norm", "u_cmd_peak_V", "i_peak_A"):
            assert key in r
        assert len(r["z_max_ratio"]) == 4 and 0 < max(r["z_max_ratio"]) < 1
        assert 5 < r["u_cmd_peak_V"] < 40
    bus = disk["bus"]
    assert bus["frames"]["sync"] == sc.run.n_steps
    assert bus["frames"]["command"] == bus["frames"]["sensor"] == 3 * sc.run.n_steps
    assert bus["weight_arrays_accepted"] > 0 and bus["deadline_misses"] == 0
    assert 0 < bus["load_pct"] < 50
    # the resolved scenario loads back to the same scenario
    assert load_scenario(out / "scenario.resolved.toml") == sc
    # the candump log (gzip, the default) has every frame and cantools decodes it (zcat | cantools decode)
    lines = gzip.decompress((out / "bus.log.gz").read_bytes()).decode().splitlines()
    assert len(lines) == bus["frames"]["total"]
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(ROOT / "bus" / "wmr.dbc")],
                         input="\n".join(lines[:200]) + "\n", capture_output=True, text=True, check=True)
    assert "SYNC(step: 0)" in dec.stdout and "CMD_00(" in dec.stdout and "SENS_02(" in dec.stdout


def test_recording_reads_back_with_the_trace_values(tmp_path, fmu_path):
    from conftest import rrd_scalars

    sc = _sc(1.0)
    out = tmp_path / "run"
    run_scenario(sc, out, fmu_path=fmu_path)
    tr = Trace.load_npz(out / "trace.npz")
    for entity, expect in [("/robot2/z/z1", tr.z[1, :, 0]), ("/robot1/u/u_R", tr.u[0, :, 0]),
                           ("/robot3/fhat/f2", tr.fhat[2, :, 1]), ("/weights/robot2/w_norm1", tr.w_norm[1, :, 0])]:
        t, got = rrd_scalars(out / "trace.rrd", entity)
        assert len(got) == len(expect) and np.allclose(t, tr.t, atol=1e-9), entity
        assert np.allclose(got, expect, rtol=1e-6, atol=1e-9, equal_nan=True), entity


def test_static_run_keeps_the_knowledge_and_exchanges_no_weights(tmp_path, fmu_path):
    sc = _sc(2.0)
    learn_dir = tmp_path / "learn"
    run_scenario(sc, learn_dir, fmu_path=fmu_path)
    static = sc.with_overrides({"run.learning": "static", "run.knowledge": str(learn_dir / "knowledge.npz"),
                                "run.name": "static"})
    m = run_scenario(static, tmp_path / "static", fmu_path=fmu_path)
    assert "weight" not in m["bus"]["frames"] and m["bus"]["weight_exchanges"] == 0
    kn = np.load(learn_dir / "knowledge.npz")["W_bar"]
    for r, rob in enumerate(m["robots"].values()):
        assert np.allclose(rob["w_norm"], np.sqrt((kn[r] ** 2).sum(axis=0)), rtol=1e-12)
    assert not (tmp_path / "static" / "knowledge.npz").exists()
