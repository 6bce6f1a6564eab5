"""Merging real-time controller records into the plant side's trace (`merge_records`).

The plant side samples every robot's desired position on the schedule. A controller whose
reference runs behind it after a re-entry (`ref_delay_steps`) tracks another point; the merged
trace must hold that point, as lockstep's sampler records it, or the tracking error and
pos_rms of a real-time run with an outage are measured against a reference the robot was never
given (seen: 1.01 m against lockstep's 0.20 m for the same run). The expectation here is the
trajectory evaluated by the test at (k - delay) * dt.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.controller import telemetry as tl
from wmr_cosim.cosim.records.controller_record import RecordError, load_record, merge_records
from wmr_cosim.cosim.records.trace import Trace
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _scenario():
    return load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").replace_run(duration=1.0)


def _plant_trace(sc, n: int) -> Trace:
    """What the plant side samples: poses (arbitrary here) and the scheduled reference."""
    re, dt = int(sc.run.record_every), sc.run.dt
    tr = Trace.allocate([rb.name for rb in sc.robots], n, 0, 0)
    rng = np.random.default_rng(7)
    for j in range(n):
        tr.t[j] = j * re * dt
        for r, rb in enumerate(sc.robots):
            tr.xd[r, j], tr.yd[r, j] = rb.make_trajectory().position(j * re * dt)
    tr.x[:], tr.y[:] = rng.normal(size=tr.x.shape), rng.normal(size=tr.y.shape)
    tr.n = n
    return tr


def _record(sc, samples: list[int], delays: list[int]) -> dict:
    re = int(sc.run.record_every)
    k = np.asarray([j * re for j in samples], dtype=np.int64)
    m = len(k)
    return {"k": k, "tel": np.zeros((m, tl.TEL_SIZE)), "vel": np.zeros((m, 2)), "w_norm": np.ones((m, 2)),
            "faults": np.zeros((0, 0), dtype=np.int64), "snap_k": np.zeros(0, dtype=np.int64),
            "snaps": np.zeros((0, 0, 2), dtype=np.float32), "W": np.zeros((0, 2)),
            "ref_delay": np.asarray(delays, dtype=np.int64)}


def test_a_delayed_reference_replaces_the_scheduled_one_from_the_re_entry_on_and_between_samples():
    sc = _scenario()
    n = 40
    re, dt = int(sc.run.record_every), sc.run.dt
    plant = _plant_trace(sc, n)
    D = 317  # steps behind the schedule from sample 12 on; samples 20-25 not recorded (controller not stepped)
    samples = [j for j in range(n) if not 20 <= j <= 25]
    delays = [0 if j < 12 else D for j in samples]
    merged, _ = merge_records(plant, sc, {1: _record(sc, samples, delays)})
    traj = sc.robots[1].make_trajectory()
    for j in range(n):
        want = traj.position((j * re - D) * dt) if j >= 12 else traj.position(j * re * dt)
        assert (merged.xd[1, j], merged.yd[1, j]) == pytest.approx(want, abs=1e-15), j
    for r in (0, 2):  # robots without a record keep the plant side's reference and pose
        np.testing.assert_array_equal(merged.xd[r, :n], plant.xd[r, :n])
        np.testing.assert_array_equal(merged.yd[r, :n], plant.yd[r, :n])
    np.testing.assert_array_equal(merged.x[:, :n], plant.x[:, :n])
    # the delayed reference is really another point (the test would pass on a no-op otherwise)
    assert np.hypot(merged.xd[1, 30] - plant.xd[1, 30], merged.yd[1, 30] - plant.yd[1, 30]) > 0.1


def test_without_a_delay_the_reference_is_the_plant_sides():
    sc = _scenario()
    n = 30
    plant = _plant_trace(sc, n)
    merged, _ = merge_records(plant, sc, {r: _record(sc, list(range(n)), [0] * n) for r in range(sc.n_robots)})
    np.testing.assert_array_equal(merged.xd[:, :n], plant.xd[:, :n])
    np.testing.assert_array_equal(merged.yd[:, :n], plant.yd[:, :n])


def test_a_record_whose_delays_do_not_match_its_samples_is_refused(tmp_path):
    sc = _scenario()
    rec = _record(sc, [0, 1, 2], [0, 0, 0])
    rec["ref_delay"] = np.zeros(2, dtype=np.int64)
    rec["format"] = np.array("wmr-cosim/controller-record")
    rec["meta_json"] = np.array('{"robot": "%s"}' % sc.robots[0].name)
    rec["events_json"] = np.array("[]")
    path = tmp_path / "rec.npz"
    np.savez(path, **rec)
    with pytest.raises(RecordError, match="inconsistent array shapes"):
        load_record(path, sc, 0)


def test_a_controllers_record_carries_its_reference_delay_through_the_file_into_the_merge(tmp_path):
    """ControllerRecord -> save -> load_record -> merge_records, driven as a controller process drives
    it: the node is stepped on every step but a gap (an outage, no samples) and delays its
    reference when it comes back."""
    from types import SimpleNamespace

    from wmr_cosim.cosim.records.controller_record import ControllerRecord

    sc = _scenario()
    re, dt = int(sc.run.record_every), sc.run.dt
    n = 40
    node = SimpleNamespace(index=2, ctrl=SimpleNamespace(tel=np.zeros(tl.TEL_SIZE), W=np.zeros((6, 2)), beta=np.zeros(2)),
                           vel=(0.0, 0.0), ref_delay_steps=0, ctrl_step=-1, acc=None, events=[], z_max=np.zeros(4))
    rec = ControllerRecord(sc, node)
    gap = range(15 * re, 22 * re)  # not stepped
    D = 211
    for k in range(n * re):
        if k in gap:
            continue
        if k == gap.stop:
            node.ref_delay_steps = D  # the re-entry on the first step back
        node.ctrl_step = k
        rec.on_command(k)
    path = rec.save(tmp_path / "robot3.npz")
    merged, _ = merge_records(_plant_trace(sc, n), sc, {2: load_record(path, sc, 2)})
    traj = sc.robots[2].make_trajectory()
    for j in range(n):
        k = j * re
        want = traj.position((k - D) * dt) if k >= gap.stop else traj.position(k * dt)
        assert (merged.xd[2, j], merged.yd[2, j]) == pytest.approx(want, abs=1e-15), j


def test_the_recorded_nn_inputs_go_into_the_samplers_array():
    """`merge_records(..., X=)` fills lockstep's NN-input array (orbits.npz) at the recorded samples only."""
    sc = _scenario()
    n = 20
    rec = _record(sc, [j for j in range(n) if j % 3], [0] * n)
    rec["ref_delay"] = rec["ref_delay"][:len(rec["k"])]
    rec["tel"] = np.random.default_rng(3).normal(size=rec["tel"].shape)
    X = np.full((sc.n_robots, n, 6), np.nan)
    merge_records(_plant_trace(sc, n), sc, {0: rec}, X=X)
    j = rec["k"] // int(sc.run.record_every)
    np.testing.assert_array_equal(X[0, j], rec["tel"][:, tl.TEL_X])
    assert np.isnan(X[0, [j_ for j_ in range(n) if j_ % 3 == 0]]).all() and np.isnan(X[1:]).all()
