"""cosim/records/metrics.py against hand-computed figures (from mutation testing).

Small stand-ins for the trace, the bus scheduler, the bridge and the nodes carry numbers whose
metrics are worked out by hand here from the definitions in the module docstring and the
metrics.json table of docs/runs.md: RMS over the last 10 % of the run, norms per weight column,
consensus spread = max_ij |W_i - W_j| / mean_i |W_i|, JSON-safe values.
"""
from __future__ import annotations

import json
import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from wmr_cosim.cosim.records.metrics import (bus_metrics, clean_json, consensus_spread, node_rejects,
                                             robot_metrics, run_metrics)


class _Trace:
    def __init__(self, **arrays):
        self.__dict__.update(arrays)

    def truncated(self):
        return self


def _trace(n=10, dt=1.0):
    """Robot 0 of 2: t = 0..9 s; position error 3-4-5 (distance 5) in the last 10 %, 0 before."""
    t = np.arange(n) * dt
    R = 2
    x, y = np.zeros((R, n)), np.zeros((R, n))
    xd, yd = np.zeros((R, n)), np.zeros((R, n))
    z = np.zeros((R, n, 4))
    f = np.zeros((R, n, 2))
    fhat = np.zeros((R, n, 2))
    return t, x, y, xd, yd, z, f, fhat


def test_robot_metrics_use_the_last_tenth_of_the_run():
    t, x, y, xd, yd, z, f, fhat = _trace()
    x[1], y[1] = 5.0, 5.0
    # duration 20 s, t[-1] = 9: the last 10 % is t >= 9 - 2 = 7: samples 7, 8, 9
    xd[0], yd[0] = 2.0, -1.5            # the reference point (the error is actual - desired)
    x[0, 7:] = np.array([3.0, 0.0, 6.0]) + 2.0
    y[0, 7:] = np.array([4.0, 1.0, 8.0]) - 1.5   # distances 5, 1, 10 -> RMS sqrt((25 + 1 + 100) / 3)
    x[0, :7] = 100.0                    # outside the window: must not count
    xd[1], yd[1] = 5.0, 5.0             # robot 1 sits on its reference
    z[0, 7:, 0] = [1.0, 2.0, 2.0]       # RMS sqrt(9 / 3) = sqrt(3)
    z[0, 7:, 3] = [-3.0, 0.0, 0.0]      # RMS sqrt(9 / 3) = sqrt(3)
    z[0, :7] = 50.0
    f[0, 7:, 0] = [2.0, 2.0, 2.0]
    fhat[0, 7:, 0] = [1.0, 3.0, 2.0]    # f - fhat: 1, -1, 0 -> RMS sqrt(2 / 3)
    f[0, 7:, 1] = [-4.0, 0.0, 0.0]      # f RMS sqrt(16 / 3); fhat 0: error RMS the same
    tr = _Trace(t=t, x=x, y=y, xd=xd, yd=yd, z=z, f=f, fhat=fhat)
    W = np.array([[3.0, 1.0], [4.0, 0.0], [0.0, 0.0]])  # columns: norms 5 and 1
    m = robot_metrics(tr, 0, z_max=np.array([0.1, 0.2, 0.3, 0.4]), violations=np.int64(7), W=W,
                      u_peak=np.float32(12.5), i_peak=3, duration=20.0)
    assert m["pos_rms_m"] == pytest.approx(math.sqrt(126 / 3))
    np.testing.assert_allclose(m["z_rms"], [math.sqrt(3), 0.0, 0.0, math.sqrt(3)])
    np.testing.assert_allclose(m["f_err_rms"], [math.sqrt(2 / 3), math.sqrt(16 / 3)])
    np.testing.assert_allclose(m["f_rms"], [2.0, math.sqrt(16 / 3)])
    np.testing.assert_allclose(m["w_norm"], [5.0, 1.0])
    np.testing.assert_allclose(m["z_max_ratio"], [0.1, 0.2, 0.3, 0.4])
    assert m["constraint_violations"] == 7 and type(m["constraint_violations"]) is int
    assert m["u_cmd_peak_V"] == 12.5 and type(m["u_cmd_peak_V"]) is float
    assert m["i_peak_A"] == 3.0 and type(m["i_peak_A"]) is float
    assert m["u_applied_peak_V"] == 12.5 and m["commands_applied"] is None and m["commanded"] is None
    for n, want in ((0, False), (1, True), (np.int64(7), True)):
        mm = robot_metrics(tr, 0, z_max=np.zeros(4), violations=0, W=np.ones((1, 2)), u_peak=12.5, i_peak=3.0,
                           duration=20.0, u_applied_peak=np.float64(2.0), commands_applied=n)
        assert mm["u_cmd_peak_V"] == 12.5 and mm["u_applied_peak_V"] == 2.0 and type(mm["u_applied_peak_V"]) is float
        assert mm["commands_applied"] == n and type(mm["commands_applied"]) is int and mm["commanded"] is want
    # robot 1 is all zeros: its figures are 0, robot 0's do not leak into it
    m1 = robot_metrics(tr, 1, z_max=np.zeros(4), violations=0, W=np.zeros((3, 2)), u_peak=0, i_peak=0, duration=20.0)
    assert m1["pos_rms_m"] == 0.0 and not np.any(m1["z_rms"]) and not np.any(m1["f_rms"])


def test_the_window_boundary_sample_counts_and_nan_samples_are_skipped():
    t, x, y, xd, yd, z, f, fhat = _trace()
    # duration 10 s: window t >= 9 - 1 = 8 (samples 8 and 9, sample 8 exactly on the boundary)
    x[0, 8] = 2.0                        # distance 2 at t = 8
    x[0, 9] = np.nan                     # a NaN sample (not recorded): skipped by the RMS
    x[0, 7] = 40.0                       # just outside
    z[0, 8, 1] = np.nan
    z[0, 9, 1] = 6.0                     # RMS over the one finite sample: 6
    tr = _Trace(t=t, x=x, y=y, xd=xd, yd=yd, z=z, f=f, fhat=fhat)
    m = robot_metrics(tr, 0, z_max=np.zeros(4), violations=0, W=np.ones((1, 2)), u_peak=0, i_peak=0, duration=10.0)
    assert m["pos_rms_m"] == pytest.approx(2.0)
    assert m["z_rms"][1] == pytest.approx(6.0)


def test_an_empty_trace_gives_nan_positions():
    n = 0
    tr = _Trace(t=np.zeros(0), x=np.zeros((1, n)), y=np.zeros((1, n)), xd=np.zeros((1, n)), yd=np.zeros((1, n)),
                z=np.zeros((1, n, 4)), f=np.zeros((1, n, 2)), fhat=np.zeros((1, n, 2)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NaN, and no "Mean of empty slice" on stderr
        m = robot_metrics(tr, 0, z_max=np.zeros(4), violations=0, W=np.ones((1, 2)), u_peak=0, i_peak=0,
                          duration=1.0)
    assert math.isnan(m["pos_rms_m"])


def test_consensus_spread_is_the_worst_pair_over_the_mean_norm():
    a = np.array([[3.0, 4.0]])           # norm 5
    b = np.array([[0.0, 0.0]])           # norm 0
    c = np.array([[3.0, 0.0]])           # norm 3
    # pairs: |a-b| = 5, |a-c| = 4, |b-c| = 3; mean norm 8 / 3
    assert consensus_spread([a, b, c]) == pytest.approx(5 / (8 / 3))
    # the worst pair is the last one (b, c) here: |a-b| = 1, |a-c| = 1, |b-c| = 2, mean norm (1+0+2)/3 = 1
    a, b, c = np.array([1.0, 0.0]), np.array([0.0, 0.0]), np.array([2.0, 0.0])
    # |a-b| = 1, |a-c| = 1, |b-c| = 2
    assert consensus_spread([a, b, c]) == pytest.approx(2.0)
    # two arrays: the one pair; a single robot or none: 0; all zero: 0 (no division by zero)
    assert consensus_spread([np.array([1.0, 0.0]), np.array([0.0, 1.0])]) == pytest.approx(math.sqrt(2))
    assert consensus_spread([np.array([7.0])]) == 0.0
    assert consensus_spread([]) == 0.0
    assert consensus_spread([np.zeros(3), np.zeros(3)]) == 0.0
    # identical arrays: spread 0 whatever their size
    W = np.arange(6.0).reshape(3, 2)
    assert consensus_spread([W, W.copy(), W.copy()]) == 0.0


def test_clean_json_turns_numpy_into_python_and_non_finite_into_null():
    x = {1: np.float64(1.5), "a": [np.int64(3), (np.float32(2.0), float("inf"))], "b": np.array([[1.0, np.nan]]),
         "c": np.bool_(True), "d": -math.inf, "e": "text", "f": None, "g": 4, "h": np.array([1, 2], dtype=np.int32),
         "i": np.float64(np.nan), "j": True}
    out = clean_json(x)
    assert out == {"1": 1.5, "a": [3, [2.0, None]], "b": [[1.0, None]], "c": True, "d": None, "e": "text",
                   "f": None, "g": 4, "h": [1, 2], "i": None, "j": True}
    assert type(out["a"][0]) is int and type(out["c"]) is bool and type(out["1"]) is float
    assert type(out["h"][0]) is int and type(out["g"]) is int and type(out["j"]) is bool
    json.dumps(out, allow_nan=False)  # strictly valid JSON


class _Stat(SimpleNamespace):
    pass


class _Sched:
    def __init__(self, with_total=True):
        self.max_backlog = np.int64(17)
        self._s = {"command": _Stat(frames=30, load_pct=12.5, worst_latency_us=140.0, worst_latency_steps=0),
                   "weight": _Stat(frames=294, load_pct=20.0, worst_latency_us=9000.0, worst_latency_steps=4)}
        if with_total:
            self._s["total"] = _Stat(frames=324, load_pct=32.5, worst_latency_us=9000.0, worst_latency_steps=4)

    def stats(self):
        return dict(self._s)


def test_bus_metrics_layout_and_totals():
    bridge = SimpleNamespace(deadline_misses=np.int64(3), stale_commands=np.int64(2))
    rej = {"unknown_id": 4, "checksum": 5}
    m = bus_metrics(_Sched(), bridge, rej, weight_exchanges=np.int64(6), weight_arrays_accepted=11)
    assert m == {"load_pct": 32.5, "frames": {"command": 30, "weight": 294, "total": 324},
                 "load_pct_by_kind": {"command": 12.5, "weight": 20.0, "total": 32.5},
                 "worst_latency_us": {"command": 140.0, "weight": 9000.0, "total": 9000.0},
                 "worst_latency_steps": {"command": 0, "weight": 4, "total": 4},
                 "weight_exchanges": 6, "weight_arrays_accepted": 11, "rejected_frames": rej, "rejected_total": 9,
                 "max_backlog_frames": 17, "deadline_misses": 3, "stale_commands": 2}
    for key in ("weight_exchanges", "rejected_total", "max_backlog_frames", "deadline_misses", "stale_commands"):
        assert type(m[key]) is int, key
    # frames given (real time: the frames seen) replace the scheduler's; no "total": load 0
    m = bus_metrics(_Sched(with_total=False), bridge, {}, weight_exchanges=0, weight_arrays_accepted=None,
                    frames={"command": 1})
    assert m["frames"] == {"command": 1} and m["load_pct"] == 0.0 and m["rejected_total"] == 0


def test_node_rejects_sum_the_catalog_and_every_node():
    nodes = [SimpleNamespace(rejects=lambda: {"checksum": 2, "stale": 1}),
             SimpleNamespace(rejects=lambda: {"checksum": 3}),
             SimpleNamespace(rejects=lambda: {})]
    cat = {"unknown_id": 7, "checksum": 1}
    assert node_rejects(cat, nodes) == {"unknown_id": 7, "checksum": 6, "stale": 1}
    assert cat == {"unknown_id": 7, "checksum": 1}  # the catalog's dict is not changed
    assert node_rejects({}, []) == {}


def _sc():
    return SimpleNamespace(run=SimpleNamespace(name="demo", learning="cooperative"),
                           controller=SimpleNamespace(freeze_beta=np.bool_(False)), sha256=lambda: "ab" * 32)


def test_run_metrics_lockstep_layout_and_rtf():
    m = run_metrics(_sc(), steps=5000, dt=0.002, robots={"robot1": {"pos_rms_m": np.float64(1e-3)}},
                    consensus=np.float64(0.25), bus={"load_pct": 10.0}, wall_s=2.5, faults={"injected": {}})
    assert m == {"scenario": "demo", "scenario_sha256": "ab" * 32, "learning": "cooperative", "freeze_beta": False,
                 "duration_s": 10.0, "dt_s": 0.002, "steps": 5000, "robots": {"robot1": {"pos_rms_m": 1e-3}},
                 "consensus_spread": 0.25, "bus": {"load_pct": 10.0}, "failures": [], "wall_s": 2.5, "rtf": 4.0,
                 "faults": {"injected": {}}}
    assert list(m) == ["scenario", "scenario_sha256", "learning", "freeze_beta", "duration_s", "dt_s", "steps",
                       "robots", "consensus_spread", "bus", "failures", "wall_s", "rtf", "faults"]
    # a robot that never got a command is named in failures; one not known on this side (None) is not
    m = run_metrics(_sc(), steps=5, dt=0.002, robots={"a": {"commanded": False}, "b": {"commanded": True},
                                                      "c": {"commanded": None}, "d": {}},
                    consensus=None, bus={}, wall_s=1.0)
    assert m["failures"] == ["a: never received a valid command"]
    assert type(m["freeze_beta"]) is bool
    # no wall time measured: no RTF; no faults section unless given
    m = run_metrics(_sc(), steps=10, dt=0.5, robots={}, consensus=None, bus={}, wall_s=0.0)
    assert m["rtf"] is None and "faults" not in m and "mode" not in m and "realtime" not in m
    assert m["duration_s"] == 5.0


def test_run_metrics_real_time_layout():
    rt = {"rtf": 0.98, "slips": 0}
    m = run_metrics(_sc(), steps=100, dt=0.005, robots={}, consensus=None, bus={}, wall_s=0.51, realtime=rt)
    assert m["mode"] == "realtime" and m["realtime"] == rt and m["rtf"] == 0.98
    assert list(m)[:5] == ["scenario", "scenario_sha256", "learning", "freeze_beta", "mode"]
    assert list(m)[-3:] == ["realtime", "wall_s", "rtf"]
    assert m["duration_s"] == pytest.approx(0.5)
    # a real-time section without an RTF: null, not simulated time over wall time
    m = run_metrics(_sc(), steps=100, dt=0.005, robots={}, consensus=None, bus={}, wall_s=0.5, realtime={})
    assert m["rtf"] is None and m["mode"] == "realtime"


def test_rtf_is_simulated_over_wall_time_for_any_positive_wall_time():
    for wall, rtf in [(0.5, 20.0), (1.0, 10.0), (40.0, 0.25)]:
        m = run_metrics(_sc(), steps=5000, dt=0.002, robots={}, consensus=None, bus={}, wall_s=wall)
        assert m["rtf"] == pytest.approx(rtf), wall


def test_robot_metrics_takes_its_figures_by_keyword_only():
    t, x, y, xd, yd, z, f, fhat = _trace()
    tr = _Trace(t=t, x=x, y=y, xd=xd, yd=yd, z=z, f=f, fhat=fhat)
    with pytest.raises(TypeError):
        robot_metrics(tr, 0, np.zeros(4), 0, np.ones((1, 2)), 0.0, 0.0, 1.0)


def test_bus_and_run_metrics_take_their_figures_by_keyword_only():
    bridge = SimpleNamespace(deadline_misses=0, stale_commands=0)
    with pytest.raises(TypeError):
        bus_metrics(_Sched(), bridge, {}, 0, 0)
    with pytest.raises(TypeError):
        run_metrics(_sc(), 10, 0.002, {}, None, {}, 1.0)


def test_the_summary_says_which_time_a_real_time_runs_wall_and_rtf_are():
    """Real time: wall_s counts the start-up (processes, handshake), rtf only the step loop; the
    summary line says so, so that "wall 7.2 s, rtf 1.0" for a 2 s run does not read as a
    contradiction. Lockstep lines are as before (rtf = duration / wall)."""
    from wmr_cosim.cosim.commands import _summary

    base = {"robots": {}, "consensus_spread": None, "bus": {"load_pct": 10.0}, "wall_s": 7.2, "rtf": 1.0}
    assert _summary(base).splitlines()[-1].endswith("wall 7.2 s, rtf 1.0")
    rt = {"jitter_us": {"p50": 10.0, "p99": 80.0, "max": 200.0}, "deadline_misses": 0,
          "deadline_miss_fraction": 0.0, "overruns": 0}
    lines = _summary({**base, "realtime": rt}).splitlines()
    assert lines[-2].endswith("wall 7.2 s (start-up included), rtf 1.0 (step loop)")
    assert lines[-1].startswith("  realtime: deadline misses 0 (0.00 %)")
