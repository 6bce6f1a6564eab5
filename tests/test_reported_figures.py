"""Every figure a run reports, recomputed by this file's own code from the run's files.

Two short lockstep runs of the paper's cooperative scenario (fixed seed 0) are made once per
module, with `record_period = dt` so that the trace holds every control step:

* `healthy`: 3 s, nothing injected;
* `decimated`: the same with the default record_period (every 5th step in the trace): the
  same simulation, so its every-step figures must equal those recomputed from `healthy`'s trace;
* `outage`:  3 s, controller 1 silent on [1.0, 2.0) s with `faults.reentry = "wait"`: its robot
  stops (watchdog, 0 V) while the reference runs on, so after the outage its errors are beyond
  the barriers and the node counts barrier violations.

The expectations come from trace.npz, final_state.npz, bus.log and the scenario, through
formulas written here (RMS windows, the ellipse reference and the chained z1, the CAN FD
frame length, the consensus spread), never from the functions that produced metrics.json.
Hand-computed cases cover `verdicts()` and the real-time percentile helper.
"""
from __future__ import annotations

import gzip
import json
import math
import re
import subprocess
import sys
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.bus.load import load_table
from wmr_cosim.cosim.studies.experiments import paper_scenarios, verdicts
from wmr_cosim.cosim.hil.wallclock import percentiles as jitter_percentiles
from wmr_cosim.cosim.run import run_scenario
from wmr_cosim.cosim.scenario import parse_scenario
from wmr_cosim.cosim.records.trace import Trace

REPO = Path(__file__).resolve().parent.parent
DURATION = 3.0
DT = 0.002
N_STEPS = int(round(DURATION / DT))
L_E = np.array([0.35, 0.35, 1.5, 1.2])  # the paper's barriers as corrected in docs/errata.md (scenarios/README.md)
# the paper's ellipses (scenarios/paper-cooperative.toml): x_d = a cos t, y_d = b sin t
ELLIPSES = [(0.8, 1.0), (1.0, 0.8), (1.2, 1.0)]
SILENT = (1.0, 2.0)  # controller 1 off the bus in the outage run


# ----------------------------------------------------------------------------- the runs
def _short(name: str, extra: dict):
    sc = paper_scenarios(DURATION)["cooperative"]
    ov = {"run.record_period": DT, "run.seed": 0, "run.name": name}  # every step in the trace
    ov.update(extra)
    return sc.with_overrides(ov)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, fmu_path):
    base = tmp_path_factory.mktemp("figures")
    out = {}
    for name, extra in [
        ("healthy", {}),
        ("decimated", {"run.record_period": 5 * DT}),
        ("outage", {"faults.reentry": "wait",
                    "faults.silent": [{"node": "controller:1", "start": SILENT[0], "stop": SILENT[1]}]}),
    ]:
        sc = _short(name, extra)
        d = base / name
        returned = run_scenario(sc, d, fmu_path=fmu_path)
        out[name] = {"dir": d, "sc": sc, "returned": returned,
                     "m": json.loads((d / "metrics.json").read_text()),
                     "trace": Trace.load_npz(d / "trace.npz"),
                     "final": dict(np.load(d / "final_state.npz", allow_pickle=False))}
    return out


@pytest.fixture(scope="module")
def healthy(runs):
    return runs["healthy"]


@pytest.fixture(scope="module")
def outage(runs):
    return runs["outage"]


# ------------------------------------------------------------------ independent formulas
def last_tenth(t: np.ndarray, duration: float) -> np.ndarray:
    """The documented window: samples within the final tenth of the duration, from the last sample."""
    return t >= t[-1] - 0.1 * duration


def rms(a: np.ndarray, axis=0):
    a = np.asarray(a, dtype=float)
    return np.sqrt(np.nanmean(a ** 2, axis=axis))


def ellipse_ref(r: int, t: np.ndarray):
    a, b = ELLIPSES[r]
    xd, yd = a * np.cos(t), b * np.sin(t)
    thd = np.arctan2(b * np.cos(t), -a * np.sin(t))  # heading of the velocity (-a sin t, b cos t)
    return xd, yd, thd


def chained_z1(r: int, t, x, y, th):
    """z1 = x3d - x3 with x3 = x sin(theta) - y cos(theta) (chained form, paper (10))."""
    xd, yd, thd = ellipse_ref(r, t)
    return (xd * np.sin(thd) - yd * np.cos(thd)) - (x * np.sin(th) - y * np.cos(th))


FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_frame_us(n_bytes: int, nominal=1e6, data=5e6) -> float:
    """Worst-case CAN FD frame time, 11-bit ID, BRS: stuff(22 + 8n) + CRC + 12 bits, 34 at nominal."""
    n = next(L for L in FD_LENGTHS if L >= n_bytes)
    body = 22 + 8 * n
    bits = body + (body - 1) // 4 + (28 if n <= 16 else 33) + 9 + 3
    return (34 / nominal + (bits - 34) / data) * 1e6


def test_frame_formula_against_hand_values():
    # the 1M/5M figures worked out by hand: 8 B = 147 bits -> 34 + 113/5 us; 64 B = 712 bits -> 34 + 678/5 us
    assert fd_frame_us(8) == pytest.approx(56.6, abs=1e-9)
    assert fd_frame_us(64) == pytest.approx(169.6, abs=1e-9)
    assert fd_frame_us(4) == pytest.approx(34 + (22 + 32 + 13 + 28 + 12 - 34) / 5, abs=1e-9)  # 107 bits
    assert fd_frame_us(9) == fd_frame_us(12)  # rounded up to a valid FD length


KINDS = [("sync", 0x010, 0x010), ("command", 0x020, 0x07F), ("sensor", 0x080, 0x0FF),
         ("weight", 0x400, 0x4FF), ("heartbeat", 0x700, 0x7FF)]


def parse_bus_log(path: Path):
    """candump log lines `(t) iface ID##<flags><hex>` -> list of (t, id, data bytes); t is the stamp less
    the log's epoch (the run's manifest records it, docs/runs.md), in decimal."""
    out = []
    epoch = json.loads((path.parent / ".wmr-run.json").read_text()).get("log_epoch", 0)
    pat = re.compile(r"^\((\d+\.\d+)\)\s+\S+\s+([0-9A-Fa-f]+)##([0-9A-Fa-f])([0-9A-Fa-f]*)")
    for line in gzip.decompress(path.read_bytes()).decode().splitlines():  # the default log: gzip
        m = pat.match(line)
        assert m, f"not a CAN FD candump line: {line!r}"
        out.append((float(Decimal(m.group(1)) - epoch), int(m.group(2), 16), bytes.fromhex(m.group(4))))
    return out


def kind_of(fid: int) -> str:
    for kind, lo, hi in KINDS:
        if lo <= fid <= hi:
            return kind
    return "other"


# ------------------------------------------------------------------- per-robot figures
def test_run_returns_what_it_writes_and_counts_steps(healthy):
    m = healthy["m"]
    assert healthy["returned"] == m
    assert m["steps"] == N_STEPS and m["dt_s"] == DT
    assert m["duration_s"] == pytest.approx(N_STEPS * DT, rel=1e-12)
    assert m["rtf"] == pytest.approx(m["duration_s"] / m["wall_s"], rel=1e-9)
    assert tuple(healthy["sc"].controller.l_e) == tuple(L_E)  # the barriers this file assumes
    tr = healthy["trace"]
    assert tr.n == N_STEPS  # record_period = dt: one sample per control step
    np.testing.assert_allclose(tr.t, np.arange(N_STEPS) * DT, rtol=0, atol=1e-9)


def test_reference_in_the_trace_is_the_paper_ellipse(healthy):
    tr = healthy["trace"]
    for r in range(3):
        xd, yd, _ = ellipse_ref(r, tr.t)
        np.testing.assert_allclose(tr.xd[r], xd, atol=1e-12)
        np.testing.assert_allclose(tr.yd[r], yd, atol=1e-12)


def test_z1_in_the_trace_is_the_chained_error_of_the_recorded_pose(healthy):
    # the node sees the pose through its sensor frame, quantized to the DBC's resolution
    # (bus/wmr.dbc SENS_xx: x, y 1e-5 m, theta 1e-6 rad); with the same rounding the chained z1
    # of the recorded pose matches to 4e-16 (measured); unquantized it differs by up to 7e-6 m
    tr = healthy["trace"]
    for r in range(3):
        x, y = np.round(tr.x[r] / 1e-5) * 1e-5, np.round(tr.y[r] / 1e-5) * 1e-5
        th = np.round(tr.theta[r] / 1e-6) * 1e-6
        np.testing.assert_allclose(tr.z[r, :, 0], chained_z1(r, tr.t, x, y, th), rtol=0, atol=1e-12)


def test_pos_rms_last_tenth(healthy):
    tr, m = healthy["trace"], healthy["m"]
    sel = last_tenth(tr.t, DURATION)
    assert sel.sum() == pytest.approx(0.1 * N_STEPS, abs=2)
    for r, name in enumerate(tr.names):
        xd, yd, _ = ellipse_ref(r, tr.t[sel])
        e2 = (tr.x[r, sel] - xd) ** 2 + (tr.y[r, sel] - yd) ** 2
        assert m["robots"][name]["pos_rms_m"] == pytest.approx(math.sqrt(e2.mean()), rel=1e-9)


def test_z_rms_f_err_rms_f_rms_last_tenth(healthy):
    tr, m = healthy["trace"], healthy["m"]
    sel = last_tenth(tr.t, DURATION)
    for r, name in enumerate(tr.names):
        rm = m["robots"][name]
        np.testing.assert_allclose(rm["z_rms"], [rms(tr.z[r, sel, j]) for j in range(4)], rtol=1e-9)
        f, fh = tr.f[r, sel], tr.fhat[r, sel]
        np.testing.assert_allclose(rm["f_err_rms"], [rms(f[:, j] - fh[:, j]) for j in range(2)], rtol=1e-9)
        np.testing.assert_allclose(rm["f_rms"], [rms(f[:, j]) for j in range(2)], rtol=1e-9)
        assert all(v > 0 for v in rm["f_rms"])  # a live oracle, not an empty window


def test_z_max_ratio_is_the_max_over_every_step(healthy):
    tr, m = healthy["trace"], healthy["m"]
    for r, name in enumerate(tr.names):
        own = np.nanmax(np.abs(tr.z[r]), axis=0) / L_E
        np.testing.assert_allclose(m["robots"][name]["z_max_ratio"], own, rtol=1e-9)
        # z1 starts at the paper's offset -0.2: the max is at least 0.2 / 0.35
        assert m["robots"][name]["z_max_ratio"][0] >= 0.2 / 0.35 - 1e-9


def test_no_violation_when_every_error_stays_inside(healthy):
    tr, m = healthy["trace"], healthy["m"]
    for r, name in enumerate(tr.names):
        assert np.nanmax(np.abs(tr.z[r]) / L_E) < 1
        assert m["robots"][name]["constraint_violations"] == 0


def test_u_peak_and_i_peak(healthy):
    tr, m, fin = healthy["trace"], healthy["m"], healthy["final"]
    for r, name in enumerate(tr.names):
        rm = m["robots"][name]
        # the trace holds the voltage applied at every step (record_period = dt)
        assert rm["u_cmd_peak_V"] == pytest.approx(np.abs(tr.u[r]).max(), rel=1e-12)
        # currents: the trace holds the outputs before each step; the last step's are in final_state y
        i_all = np.concatenate([np.abs(tr.i[r]).ravel(), np.abs(fin["y"][r, 7:9])])
        assert rm["i_peak_A"] == pytest.approx(i_all.max(), rel=1e-12)
        assert rm["u_cmd_peak_V"] > 0 and rm["i_peak_A"] > 0


def test_w_norm_and_consensus_spread_from_the_final_weights(healthy):
    m, W = healthy["m"], healthy["final"]["W"].astype(float)  # (R, N, 2)
    R = W.shape[0]
    for r, name in enumerate(healthy["trace"].names):
        np.testing.assert_allclose(m["robots"][name]["w_norm"],
                                   [math.sqrt(float(np.sum(W[r, :, j] ** 2))) for j in range(2)], rtol=1e-9)
    # spread = max_ij |W_i - W_j|_F / mean_i |W_i|_F (metrics.py docstring), written out here
    norms = [math.sqrt(float(np.sum(W[i] ** 2))) for i in range(R)]
    pair = max(math.sqrt(float(np.sum((W[i] - W[j]) ** 2))) for i in range(R) for j in range(R) if i < j)
    assert m["consensus_spread"] == pytest.approx(pair / (sum(norms) / R), rel=1e-9)
    assert 0 < m["consensus_spread"] < 2


def test_knowledge_lies_near_the_final_weights(healthy):
    # W_bar (mean of W_hat over [2.7, 3.0] s) must lie close to the final weights, not be zero or
    # another run's (measured |W_bar - W_end| / |W_end| = 0.015-0.020 for the three robots)
    Wb = np.load(healthy["dir"] / "knowledge.npz", allow_pickle=False)["W_bar"]
    W = healthy["final"]["W"]
    for r in range(3):
        rel = np.linalg.norm(Wb[r] - W[r]) / np.linalg.norm(W[r])
        assert 0 < rel < 0.05


# ------------------------------------------------------------------ constraint violations
def crossed_steps(z: np.ndarray, l_e) -> tuple[np.ndarray, np.ndarray]:
    """(controller ran, an error at or beyond its barrier) per sample, from z alone: z1 is computed at
    every step the controller runs (NaN: it did not), a violating step records its errors up to the
    one at its barrier and NaN past it."""
    ran = np.isfinite(z[:, 0])
    ratio = np.abs(z) / np.asarray(l_e)
    with np.errstate(invalid="ignore"):
        crossed = ran & np.any(ratio >= 1.0, axis=1)  # NaN compares False
    return ran, crossed


def check_violating_samples(z: np.ndarray, l_e) -> None:
    """Each violating sample: the errors before the first one at its barrier are inside, the ones the
    laws never reached (past z1, past z2; z3's two are computed together) are NaN."""
    ratio = np.abs(z) / np.asarray(l_e)
    _, crossed = crossed_steps(z, l_e)
    for j in np.flatnonzero(crossed):
        with np.errstate(invalid="ignore"):
            first = int(np.argmax(ratio[j] >= 1.0))
        assert np.all(ratio[j, :first] < 1.0), (j, z[j])
        upto = first + 1 if first < 2 else 4
        assert np.all(np.isfinite(z[j, :upto])) and np.all(np.isnan(z[j, upto:])), (j, z[j])


def test_violations_are_the_steps_that_raised(outage):
    """A step whose laws raised (an error reached its barrier) records that step's errors, so the
    trace shows |z|/l_e >= 1 there; a silent controller records nothing (NaN). Measured (seed 0):
    500 violating steps, i.e. every step from 2.0 s to the end."""
    tr, m = outage["trace"], outage["m"]
    r = 0
    z = tr.z[r]
    ran, crossed = crossed_steps(z, L_E)
    silent = (tr.t >= SILENT[0] - 1e-9) & (tr.t < SILENT[1] - 1e-9)
    assert not ran[silent].any() and ran[~silent].all()
    count = int(crossed.sum())
    assert m["robots"]["robot1"]["constraint_violations"] == count
    assert count > 0
    check_violating_samples(z, L_E)
    # independent of the telemetry: a node whose laws raised commands exactly 0 V (a running
    # controller never does otherwise), and lockstep applies the command of the same step
    zero_v = ran & np.all(tr.u[r] == 0.0, axis=1)
    assert np.array_equal(zero_v, crossed)
    assert tr.t[crossed].min() >= SILENT[1] - 1e-9  # only after the outage
    # z_max_ratio is the max over every step (record_period = dt), the crossings included
    own = np.nanmax(np.abs(z), axis=0) / L_E
    np.testing.assert_allclose(m["robots"]["robot1"]["z_max_ratio"], own, rtol=1e-9)
    assert max(m["robots"]["robot1"]["z_max_ratio"]) >= 1.0
    # the trace's ratio is |z| / l_e, at the violating samples too
    np.testing.assert_allclose(tr.z_ratio[r], np.abs(z) / L_E, rtol=1e-12, equal_nan=True)
    # the other robots' controllers ran throughout and stayed inside
    for name in ("robot2", "robot3"):
        assert m["robots"][name]["constraint_violations"] == 0


def test_outage_robot_stands_still_at_zero_volts(outage):
    tr = outage["trace"]
    after = tr.t >= SILENT[0] + 0.03  # the plant's 20 ms command watchdog has fired
    quiet = after & (tr.t < SILENT[1])
    assert np.all(tr.u[0, quiet] == 0.0)


# ---------------------------------------------- a robot crossing a barrier on its own
# One robot on a lemniscate (a = 1, b = 0.5) from rest with the default gains: its z2 reaches the
# barrier at t = 0.924 s and the robot stands at 0 V from there (measured: 38 violating steps of 500).
CROSSING = {"run": {"name": "crossing", "duration": 1.0, "seed": 0},
            "robots": [{"trajectory": {"kind": "lemniscate", "a": 1.0, "b": 0.5}}]}


def _crossing_sc(record_period: float | None = None):
    data = json.loads(json.dumps(CROSSING))
    if record_period is not None:
        data["run"]["record_period"] = record_period
    return parse_scenario(data)


@pytest.fixture(scope="module")
def crossing(tmp_path_factory, fmu_path):
    base = tmp_path_factory.mktemp("crossing")
    out = {}
    for name, rp in (("full", DT), ("decimated", None)):  # every step in the trace / the default period
        sc = _crossing_sc(rp)
        d = base / name
        run_scenario(sc, d, fmu_path=fmu_path)
        out[name] = {"sc": sc, "m": json.loads((d / "metrics.json").read_text())["robots"]["robot1"],
                     "trace": Trace.load_npz(d / "trace.npz")}
    return out


def test_a_crossing_shows_in_z_max_ratio_and_the_trace(crossing):
    full = crossing["full"]
    tr, m, sc = full["trace"], full["m"], full["sc"]
    assert sc.run.record_every == 1
    l_e = np.asarray(tr.l_e, dtype=float)
    np.testing.assert_array_equal(l_e, sc.controller.l_e)
    z = tr.z[0]
    ran, crossed = crossed_steps(z, l_e)
    assert ran.all()
    assert m["constraint_violations"] == int(crossed.sum()) > 0
    check_violating_samples(z, l_e)
    # |z| / l_e recomputed from the trace's z: z_max_ratio is its max over every step, >= 1 after a crossing
    own = np.nanmax(np.abs(z) / l_e, axis=0)
    np.testing.assert_allclose(m["z_max_ratio"], own, rtol=1e-12)
    assert max(m["z_max_ratio"]) >= 1.0
    np.testing.assert_allclose(tr.z_ratio[0], np.abs(z) / l_e, rtol=1e-12, equal_nan=True)
    assert np.nanmax(tr.z_ratio[0]) >= 1.0  # the Tracking tab's |z|/l_e view shows it
    # the crossing is the z2 barrier, from the first violating step on (the robot then stands at 0 V)
    first = int(np.flatnonzero(crossed)[0])
    assert abs(z[first, 1]) >= l_e[1] and abs(z[first, 0]) < l_e[0]
    assert np.all(tr.u[0, crossed] == 0.0) and not np.any(np.all(tr.u[0, ~crossed] == 0.0, axis=1))
    assert crossed[first:].all()


def test_a_crossing_reaches_z_max_ratio_between_the_samples(crossing):
    full, dec = crossing["full"], crossing["decimated"]
    assert dec["sc"].run.record_every > 1
    # the same simulation: z_max_ratio and the violations come from every step, not from the samples
    np.testing.assert_array_equal(dec["m"]["z_max_ratio"], full["m"]["z_max_ratio"])
    assert dec["m"]["constraint_violations"] == full["m"]["constraint_violations"]
    td, tf = dec["trace"], full["trace"]
    step = dec["sc"].run.record_every
    np.testing.assert_array_equal(td.z[0], tf.z[0, ::step][:td.n])
    assert np.nanmax(td.z_ratio[0]) >= 1.0
    assert np.all(np.nanmax(td.z_ratio[0], axis=0) <= np.asarray(dec["m"]["z_max_ratio"]))


def test_a_crossing_is_recorded_alike_by_both_controller_backends(fmu_path):
    """The compiled co-simulation (numba kernel) against the Python oracle with the numpy
    controller (tests/oracles): the same crossing, counted and recorded alike."""
    from oracles.engine import Cosimulation as PythonCosimulation
    from wmr_cosim.cosim.step.lockstep import Cosimulation

    sc = _crossing_sc(DT)
    res = {}
    for backend, cls, kw in (("numba", Cosimulation, {}), ("numpy", PythonCosimulation, {"backend": "numpy"})):
        with cls(sc, fmu_path=fmu_path, **kw) as sim:
            sim.run()
            node = sim.nodes[0]
            res[backend] = (node.counts["barrier_violations"], node.z_max.copy(), sim.trace.truncated().z[0].copy())
    (va, za, ta), (vb, zb, tb) = res["numba"], res["numpy"]
    assert va == vb > 0
    np.testing.assert_allclose(za, zb, rtol=1e-7)
    assert np.array_equal(np.isnan(ta), np.isnan(tb))
    np.testing.assert_allclose(ta, tb, rtol=0, atol=1e-7, equal_nan=True)
    assert max(za) >= 1.0


# ------------------------------------------------------------------------- bus figures
@pytest.mark.parametrize("run", ["healthy", "outage"])
def test_bus_frames_and_load_from_the_log(runs, run):
    d, m = runs[run]["dir"], runs[run]["m"]
    frames = parse_bus_log(d / "bus.log.gz")
    counts: dict[str, int] = {}
    busy: dict[str, float] = {}
    for _, fid, data in frames:
        k = kind_of(fid)
        counts[k] = counts.get(k, 0) + 1
        busy[k] = busy.get(k, 0.0) + fd_frame_us(len(data))
    bus = m["bus"]
    assert "other" not in counts
    assert {k: v for k, v in bus["frames"].items() if k != "total"} == counts
    assert bus["frames"]["total"] == len(frames)
    dur_us = m["duration_s"] * 1e6
    for k, us in busy.items():
        assert bus["load_pct_by_kind"][k] == pytest.approx(100 * us / dur_us, rel=1e-9)
    assert bus["load_pct"] == pytest.approx(100 * sum(busy.values()) / dur_us, rel=1e-9)
    # one SYNC per step, one command and one sensor frame per robot per step, minus the silent ones
    assert counts["sync"] == N_STEPS
    silent_steps = int(round((SILENT[1] - SILENT[0]) / DT)) if run == "outage" else 0
    assert counts["command"] == 3 * N_STEPS - silent_steps
    assert counts["sensor"] == 3 * N_STEPS


def decode_commands(frames):
    """{(robot, step): (t, u_R, u_L)} of the command frames (DBC CMD_xx: int16 u_R, u_L at 2 mV, uint32 step)."""
    out = {}
    for t, fid, data in frames:
        if 0x020 <= fid <= 0x07F:
            uR = int.from_bytes(data[0:2], "little", signed=True) * 0.002
            uL = int.from_bytes(data[2:4], "little", signed=True) * 0.002
            out.setdefault((fid - 0x020, int.from_bytes(data[4:8], "little")), (t, uR, uL))
    return out


@pytest.mark.parametrize("run", ["healthy", "outage"])
def test_deadline_misses_and_applied_voltages_from_the_log(runs, run):
    """A robot's step k is served iff its controller's command for step k is on the wire within
    step k; the trace's voltage is that command (held, or 0 V after 20 ms, otherwise)."""
    d, m, tr = runs[run]["dir"], runs[run]["m"], runs[run]["trace"]
    cmds = decode_commands(parse_bus_log(d / "bus.log.gz"))
    misses = 0
    for r in range(3):
        last = (0.0, 0.0)
        missed_since = None
        for k in range(N_STEPS):
            c = cmds.get((r, k))
            if c is not None and c[0] <= (k + 1) * DT + 1e-7:
                last, missed_since = (c[1], c[2]), None
            else:
                misses += 1
                missed_since = k if missed_since is None else missed_since
                if k - missed_since + 1 >= int(round(0.020 / DT)):  # plant watchdog: 0 V after 20 ms
                    last = (0.0, 0.0)
            np.testing.assert_allclose(tr.u[r, k], last, rtol=0, atol=1e-9, err_msg=f"robot {r + 1} step {k}")
    assert m["bus"]["deadline_misses"] == misses
    assert misses == (0 if run == "healthy" else int(round((SILENT[1] - SILENT[0]) / DT)))


def test_sync_latency_and_frame_contents(healthy):
    frames = parse_bus_log(healthy["dir"] / "bus.log.gz")
    syncs = [(t, int.from_bytes(data, "little")) for t, fid, data in frames if fid == 0x010]
    assert [k for _, k in syncs] == list(range(N_STEPS))  # SYNC(k) carries the step number
    # SYNC(k) is queued at k dt: its latency is its delivery time minus k dt (log stamps are in us)
    worst = max(t - k * DT for t, k in syncs) * 1e6
    assert healthy["m"]["bus"]["worst_latency_us"]["sync"] == pytest.approx(worst, abs=1.0)
    assert worst >= fd_frame_us(4) - 1.0


def test_weight_exchanges_counted_as_bursts_on_the_wire(healthy):
    """Each exchange is one burst of a robot's weight frames; bursts are 100 ms apart."""
    frames = parse_bus_log(healthy["dir"] / "bus.log.gz")
    bursts = 0
    for r in range(3):
        ts = [t for t, fid, _ in frames if fid == 0x400 + r]
        assert ts, f"robot {r + 1} sent no weights"
        bursts += 1 + sum(1 for a, b in zip(ts, ts[1:]) if b - a > 0.05)
    assert healthy["m"]["bus"]["weight_exchanges"] == bursts
    # one exchange per robot every 0.1 s from t = 0: 30 per robot in 3 s
    assert bursts == 3 * 30


def test_bus_load_table_against_own_formula_and_the_wire(healthy):
    """`wmr-cosim bus-load --json` vs frames/s and frame times worked out here, sizes from the log."""
    out = subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", "bus-load",
                          str(REPO / "scenarios" / "paper-cooperative.toml"), "--json"],
                         capture_output=True, text=True, check=True).stdout
    table = json.loads(out)
    rows = {r["kind"]: r for r in table["rows"]}
    frames = parse_bus_log(healthy["dir"] / "bus.log.gz")
    size = {}
    for _, fid, data in frames:
        size.setdefault(kind_of(fid), set()).add(len(data))
    # frames per weight exchange: robot 1's (ID 0x400: IDs count robots from 0) first exchange is a
    # full key-frame; it is one burst, ended by the first gap > 20 ms (exchanges are 100 ms apart)
    w1 = [t for t, fid, _ in frames if fid == 0x400]
    key = 1 + next(i for i, (a, b) in enumerate(zip(w1, w1[1:])) if b - a > 0.02)
    n, dt, T = 3, 0.002, 0.1
    expect_fps = {"sync": 1 / dt, "command": n / dt, "sensor": n / dt,
                  "weight": n * (key + 9 * 16) / 10 / T,  # key-frame every 10 exchanges, deltas <= 16
                  "heartbeat": n / 0.1}
    assert set(rows) == set(expect_fps)
    total = 0.0
    for kind, fps in expect_fps.items():
        row = rows[kind]
        assert size[kind] == {row["bytes"]}, kind  # the table's frame size is what goes on the wire
        assert row["frames_per_s"] == pytest.approx(fps, rel=1e-12), kind
        assert row["us_per_frame"] == pytest.approx(fd_frame_us(row["bytes"]), rel=1e-12), kind
        assert row["load_pct"] == pytest.approx(fps * fd_frame_us(row["bytes"]) * 1e-4, rel=1e-12), kind
        total += fps * fd_frame_us(row["bytes"]) * 1e-4
    assert table["total_pct"] == pytest.approx(total, rel=1e-12)
    assert table["fits"] == (total <= 50.0)
    # the worst case bounds what the run put on the wire
    assert healthy["m"]["bus"]["load_pct"] <= table["total_pct"] + 1e-9


def test_load_table_scales_with_robots_and_period():
    # hand sums: 1 robot at dt = 1 ms, 1M/5M, no weights: SYNC 1000 x 48.6 us + 1000 x 56.6 + 1000 x 105.6
    from wmr_cosim.bus.config import BusConfig

    t = load_table(1, 0.001, BusConfig(heartbeat_period=0.0), n_weights=0)
    assert {r.kind for r in t.rows} == {"sync", "command", "sensor"}
    assert t.total_pct == pytest.approx((48.6 + 56.6 + 105.6) * 1000 * 1e-4, rel=1e-12)


# -------------------------------------------------------------------------- verdicts()
def _exp(pos_mm, viol=0, spread=0.0):
    return {"robots": {f"robot{i + 1}": {"pos_rms_m": p * 1e-3, "constraint_violations": v}
                       for i, (p, v) in enumerate(zip(pos_mm, viol if isinstance(viol, list) else [viol] * 3))},
            "consensus_spread": spread}


def _paper_metrics(**changes):
    ex = {
        "cooperative": _exp([0.5, 0.7, 0.6], spread=0.003),
        "decentralized": _exp([0.4, 0.3, 0.4], spread=0.4),
        "exchange-A-cooperative": _exp([4.0, 4.2, 3.0]),
        "exchange-A-decentralized": _exp([5.0, 900.0, 800.0], viol=[0, 10, 20]),
        "exchange-B-cooperative": _exp([4.7, 2.0, 3.0]),
        "exchange-B-decentralized": _exp([700.0, 5.0, 600.0], viol=[30, 0, 40]),
    }
    ex.update(changes)
    ratios = {"robot1": 13.1, "robot2": 13.1, "robot3": 21.0}
    return {"experiments": ex, "offline_approximation": {"frozen_beta": {"foreign_ratio_dec_over_coop": ratios}}}


def _by_prefix(v: dict) -> dict:
    return {k.split(":")[0]: b for k, b in v.items()}


def test_verdicts_all_pass_on_the_readme_figures():
    v = verdicts(_paper_metrics())
    assert len(v) == 7 and all(v.values())


@pytest.mark.parametrize("change, failing", [
    ({"cooperative": _exp([0.5, 1.01, 0.6], spread=0.003)}, "cooperative"),            # 1.01 mm > 1 mm
    ({"cooperative": _exp([0.5, 0.7, 0.6], spread=0.0101)}, "cooperative"),            # spread > 0.01
    ({"cooperative": _exp([0.5, 0.7, 0.6], viol=[0, 0, 1], spread=0.003)}, "cooperative"),
    ({"decentralized": _exp([0.4, 0.3, 0.4], spread=0.199)}, "decentralized"),         # spread < 0.2
    ({"exchange-A-cooperative": _exp([4.0, 10.5, 3.0])}, "exchange-A-cooperative"),    # 10.5 mm > 10
    ({"exchange-B-cooperative": _exp([4.0, 1.0, 3.0], viol=[0, 1, 0])}, "exchange-B-cooperative"),
    # A moves robot 2 to trajectory 3 and robot 3 away from it: robot 3 tracking only 5x worse than
    # with cooperative knowledge (15 mm vs 3 mm) and not crossing -> fails
    ({"exchange-A-decentralized": _exp([5.0, 900.0, 15.0], viol=[0, 10, 0])}, "exchange-A-decentralized"),
])
def test_verdicts_fail_on_the_right_claim(change, failing):
    v = _by_prefix(verdicts(_paper_metrics(**change)))
    assert v[failing] is False
    assert all(b for k, b in v.items() if k != failing)


def test_verdicts_decentralized_exchange_rule_hand_cases():
    # B: robots 1 (to trajectory 3) and 3 (from it) must violate or track >= 10x worse; robot 2 is free
    # (cooperative B: robot 1 4.7 mm, robot 3 3.0 mm)
    ok = _paper_metrics(**{"exchange-B-decentralized": _exp([47.1, 1.0, 30.1], viol=[0, 0, 0])})
    assert _by_prefix(verdicts(ok))["exchange-B-decentralized"] is True   # 47.1 >= 47, 30.1 >= 30
    bad = _paper_metrics(**{"exchange-B-decentralized": _exp([46.9, 1.0, 30.1], viol=[0, 0, 0])})
    assert _by_prefix(verdicts(bad))["exchange-B-decentralized"] is False  # 46.9 < 47
    crossed = _paper_metrics(**{"exchange-B-decentralized": _exp([5.0, 1.0, 30.1], viol=[1, 0, 0])})
    assert _by_prefix(verdicts(crossed))["exchange-B-decentralized"] is True  # robot 1 crossed a barrier


def test_verdicts_offline_ratio_needs_every_robot():
    m = _paper_metrics()
    m["offline_approximation"]["frozen_beta"]["foreign_ratio_dec_over_coop"]["robot2"] = 9.99
    v = verdicts(m)
    assert [k for k, b in v.items() if not b] == [
        "offline error on foreign orbits, decentralized / cooperative >= 10 (frozen beta)"]


# ------------------------------------------------------------- real-time jitter figures
def test_jitter_percentiles_hand_computed():
    # 1..10: linear-interpolation percentiles (numpy's default, the usual definition):
    # p50 at rank 4.5 -> 5.5; p90 at rank 8.1 -> 9.1; p99 at rank 8.91 -> 9.91
    s = jitter_percentiles(np.arange(1.0, 11.0)[::-1].copy())
    assert s == pytest.approx({"p50": 5.5, "p90": 9.1, "p99": 9.91, "max": 10.0, "mean": 5.5})
    one = jitter_percentiles(np.array([7.0]))
    assert one == {"p50": 7.0, "p90": 7.0, "p99": 7.0, "max": 7.0, "mean": 7.0}
    # 99 zeros and one 100: p99 at rank 98.01 -> 0.01 x 100 = 1.0
    s = jitter_percentiles(np.r_[np.zeros(99), 100.0])
    assert s["p50"] == 0.0 and s["p90"] == 0.0 and s["p99"] == pytest.approx(1.0) and s["max"] == 100.0
    assert s["mean"] == pytest.approx(1.0)
    assert jitter_percentiles(np.zeros(0)) == {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}


# ----------------------------------------------------------------------- decimated trace
def test_decimated_trace_every_step_figures_equal_the_full_trace_recomputation(runs):
    full, dec = runs["healthy"], runs["decimated"]
    tf, td, m = full["trace"], dec["trace"], dec["m"]
    # the recording does not change the simulation: the decimated trace is every 5th sample
    assert td.n == N_STEPS // 5
    np.testing.assert_array_equal(td.t, tf.t[::5])
    np.testing.assert_array_equal(td.x, tf.x[:, ::5])
    for r, name in enumerate(tf.names):
        rm = m["robots"][name]
        # figures over every control step come from the run, not from the decimated trace
        np.testing.assert_allclose(rm["z_max_ratio"], np.nanmax(np.abs(tf.z[r]), axis=0) / L_E, rtol=1e-9)
        assert rm["u_cmd_peak_V"] == pytest.approx(np.abs(tf.u[r]).max(), rel=1e-12)
        i_all = np.concatenate([np.abs(tf.i[r]).ravel(), np.abs(full["final"]["y"][r, 7:9])])
        assert rm["i_peak_A"] == pytest.approx(i_all.max(), rel=1e-12)
        assert rm["constraint_violations"] == 0
        # last-10 % figures come from the trace's own samples
        sel = last_tenth(td.t, DURATION)
        xd, yd, _ = ellipse_ref(r, td.t[sel])
        pos = math.sqrt(float(np.mean((td.x[r, sel] - xd) ** 2 + (td.y[r, sel] - yd) ** 2)))
        assert rm["pos_rms_m"] == pytest.approx(pos, rel=1e-9)
        np.testing.assert_allclose(rm["f_rms"], [rms(td.f[r, sel, j]) for j in range(2)], rtol=1e-9)
    np.testing.assert_array_equal(dec["final"]["W"], full["final"]["W"])
    assert m["consensus_spread"] == pytest.approx(full["m"]["consensus_spread"], rel=1e-12)
    assert m["bus"]["frames"] == full["m"]["bus"]["frames"]


def test_bus_load_series_in_the_trace_from_the_log(healthy):
    """trace.bus_load[k] = 100 x (bus time of the frames that ended during step k) / dt. The log's
    stamps are rounded to 1 us, so a frame ending within 1 us of a step boundary may fall on either
    side: compare the running sums, which may differ by at most one frame (169.6 us) at a boundary."""
    tr = healthy["trace"]
    frames = parse_bus_log(healthy["dir"] / "bus.log.gz")
    per_step = np.zeros(N_STEPS)
    for t, _, data in frames:
        k = min(N_STEPS - 1, max(0, math.ceil(round(t * 1e6) / (DT * 1e6)) - 1))
        per_step[k] += fd_frame_us(len(data))
    mine = np.cumsum(per_step)
    code = np.cumsum(tr.bus_load * DT / 100 * 1e6)
    assert np.max(np.abs(mine - code)) <= fd_frame_us(64) + 1e-6
    assert code[-1] == pytest.approx(mine[-1], rel=1e-9)
