"""Fault injection (cosim.step.faults) and the nodes' and bridge's reactions, end to end in the
compiled lockstep co-simulation.

The issue's figures, each against a fault-free run of the same scenario and seed:
5 % sensor + command loss on a 60 s cooperative run, 20 % weight-frame loss, one
controller silent for 1 s, bit-flipped and foreign weight frames; plus a babbling node,
delays, duplicates, reordering, a silent plant side and determinism.

`ArrayAudit` holds the weight arrays the compiled receivers accept to two independent
expectations: what the sending node's compiled sender says the receivers must hold after that
exchange (its mirror, read after the step of the send), and what the Python weight receiver
(`oracles.weights.WeightReceiver`, behind `oracles.fec.ErasureDecoder` with parity) makes of
the same delivered frames, taken from the bus with `Cosimulation.tap`.

Units: the erasure code on the Python twins (`oracles.fec`, `oracles.weights`; test_compiled_fec.py
holds the compiled decoder to them bit for bit), the compiled bus model (bus/compiled/sched.py)
against a continuous-time model of one wire written here, and the `[faults]` configuration.
"""
from __future__ import annotations

import hashlib
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.compiled import sched as cs
from wmr_cosim.bus.timing import frame_time_ns
from oracles.weights import WeightReceiver, WeightSender
from wmr_cosim.bus.fec import parity_count
from oracles.fec import ErasureDecoder, parity_frames
from wmr_cosim.cosim.faults import Babble, FaultConfig, ForeignWeights, KindRates, KindSteps, Silence
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.records.metrics import consensus_spread
from wmr_cosim.cosim.run import lockstep_metrics
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"


def scenario(duration: float, **over):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration))
    return sc.with_overrides(over) if over else sc


class Result:
    """What a test needs of a finished run (the FMUs are closed)."""

    def __init__(self, sim: Cosimulation, hooks=None):
        self.metrics = lockstep_metrics(sim)
        self.trace = sim.trace.truncated()
        self.nodes = sim.nodes
        self.counters = sim.bridge
        self.events = sim.all_events()
        self.spread = consensus_spread([n.ctrl.W for n in sim.nodes])
        self.faults = sim.faults
        self.filtered = sim.filtered_weight_frames()
        self.sched = sim.sched
        self.hooks = hooks
        self.dt = sim.dt

    def pos_rms(self, t1: float, t2: float = np.inf) -> np.ndarray:
        tr = self.trace
        sel = (tr.t >= t1 - 1e-9) & (tr.t <= t2 + 1e-9)
        d2 = (tr.x[:, sel] - tr.xd[:, sel]) ** 2 + (tr.y[:, sel] - tr.yd[:, sel]) ** 2
        return np.sqrt(d2.mean(axis=1))

    def violations(self) -> list[int]:
        return [n.counts["barrier_violations"] for n in self.nodes]


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()


class ArrayAudit:
    """What every sender sent (sha256 of the array per seq), what every receiver accepted, and what
    an independent receiver accepts from the same frames (module docstring).

    The run goes one step per chunk, so the tap is called after every step that delivered a frame;
    its first call after a step reads the nodes' new weight-log rows: a sent row, the sender's
    mirror then (at most one exchange per node between two reads, or the audit fails); an accepted
    row, the array the compiled receiver now holds from that sender (`receiver.latest`; when one
    sender had two arrays accepted between two reads, only the second is observed). The delivered
    WSEG frames are fed, in delivery order, to one Python receiver per node (its neighbours); the
    controller side (silence) is not modelled, so the audit refuses silent controllers."""

    def __init__(self, sim: Cosimulation):
        if any(s.node.startswith("controller:") for s in sim.sc.faults.silent):
            raise ValueError("ArrayAudit does not model silent controllers")
        if sim.chunk_steps != 1:
            raise ValueError("ArrayAudit needs Cosimulation(..., chunk_steps=1)")
        self.sim = sim
        self.sent: dict[tuple[int, int], str] = {}
        self.accepted: list[tuple[int, int, int, str | None]] = []  # (receiver, sender, seq, sha or None: unobserved)
        self.n_sent = [0] * len(sim.nodes)
        self.n_recv = [0] * len(sim.nodes)
        self.read_k = 0
        cat = sim.cat
        self.oracle_log: list[list[tuple]] = [[] for _ in sim.nodes]  # (sender, seq, frames, outcome)
        self.oracle_accepted: list[list[tuple[int, int, str]]] = [[] for _ in sim.nodes]
        self.oracle_rx: list = []
        self.feed: dict[int, list] = {}  # WSEG ID -> [(feed(sender, msg), sender)]
        parity = sim.sc.faults.weight_parity > 0
        for i, node in enumerate(sim.nodes):
            self.oracle_rx.append(None)
            if node.receiver is None:
                continue
            W = node.ctrl.W
            rx = WeightReceiver(node.neighbours, W.shape, catalog=cat,
                                on_array=lambda s, q, A, i=i: self.oracle_accepted[i].append((s, q, sha(A))))
            rx.on_outcome = lambda s, q, n, o, i=i: self.oracle_log[i].append((s, q, n, o))
            self.oracle_rx[i] = rx
            dec = ErasureDecoder(cat, list(node.neighbours), rx.feed) if parity else None
            for j in node.neighbours:
                fn = dec.feed if dec is not None else (lambda s, m, rx=rx: rx.feed(m))
                self.feed.setdefault(cat.frame_id("weight", j), []).append((fn, j))
        sim.tap(self._tap)

    def _tap(self, origin: int, msg) -> None:
        if self.sim.k != self.read_k:
            self.read()
        for fn, j in self.feed.get(msg.arbitration_id, ()):
            fn(j, msg)

    def read(self) -> None:
        """The nodes' weight-log rows since the last read."""
        self.read_k = self.sim.k
        for i, node in enumerate(self.sim.nodes):
            rows = node.weight_sent_from(self.n_sent[i])
            self.n_sent[i] += len(rows)
            assert len(rows) <= 1, ("two exchanges of one node between two reads", i, rows)
            if rows:
                self.sent[(node.index, rows[0][1])] = sha(node.sender.mirror)
            rows = node.weight_recv_from(self.n_recv[i])
            self.n_recv[i] += len(rows)
            last = {}  # sender -> index of its last row that changed what the receiver holds
            for t, row in enumerate(rows):
                if row[4] in ("accepted", "refused"):
                    last[row[1]] = t
            for t, (_, j, q, _, outcome) in enumerate(rows):
                if outcome != "accepted":
                    continue
                h = None
                if last[j] == t:
                    held = node.receiver.latest(j)
                    assert held is not None and held.seq == q, (i, j, q, held)
                    h = sha(held.array)
                self.accepted.append((node.index, j, q, h))

    def finish(self) -> "ArrayAudit":
        self.read()
        for i, node in enumerate(self.sim.nodes):
            assert node.counts["weight_log_dropped"] == 0, "the weight logs are complete"
        return self

    def all_genuine(self) -> bool:
        """Every accepted array is exactly what its sender sent under that seq (where observed), and the
        compiled receivers accepted exactly what the independent receivers accepted, in order, with the
        same arrays; every other outcome is the independent receiver's too."""
        for r, s, q, h in self.accepted:
            if (s, q) not in self.sent or (h is not None and self.sent[(s, q)] != h):
                return False
        for i, node in enumerate(self.sim.nodes):
            if self.oracle_rx[i] is None:
                if node.weight_recv:
                    return False
                continue
            mine = [(j, q) for r, j, q, _ in self.accepted if r == node.index]
            theirs = self.oracle_accepted[i]
            if mine != [(j, q) for j, q, _ in theirs]:
                return False
            if any(self.sent.get((j, q)) != h for j, q, h in theirs):
                return False
            if [row[1:] for row in node.weight_recv] != self.oracle_log[i]:
                return False
        return True

    @property
    def observed(self) -> int:
        return sum(h is not None for *_, h in self.accepted)


def run(sc, audit: bool = False) -> Result:
    with Cosimulation(sc, chunk_steps=1 if audit else 500) as sim:
        hooks = ArrayAudit(sim) if audit else None
        sim.run()
        return Result(sim, hooks.finish() if hooks else None)


# ---------------------------------------------------------------------------------------
# the 60 s figures


@pytest.fixture(scope="module")
def ref60():
    return run(scenario(60.0))


@pytest.fixture(scope="module")
def loss5():
    return run(scenario(60.0, **{"faults.loss.sensor": 0.05, "faults.loss.command": 0.05}))


@pytest.fixture(scope="module")
def wloss20():
    return run(scenario(60.0, **{"faults.loss.weight": 0.2, "faults.weight_parity": 0.5}), audit=True)


def test_five_percent_sensor_and_command_loss(ref60, loss5):
    inj = loss5.metrics["faults"]["injected"]["lost"]
    n = 60.0 / 0.002 * 3
    assert 0.04 * n < inj["sensor"] < 0.06 * n and 0.04 * n < inj["command"] < 0.06 * n
    # reactions: lost sensor frames -> held measurement; lost commands -> the bridge holds the last one
    holds = sum(nd.counts["sensor_holds"] for nd in loss5.nodes)
    assert holds == inj["sensor"]  # never 6 in a row at 5 %: every loss is bridged by a hold
    assert loss5.counters.deadline_misses == inj["command"] and loss5.counters.safe_stops == 0
    # no constraint violation, tracking in the last 10 s within 10 % of the fault-free run's (measured
    # 0.99-1.02 x: a held measurement or command for one 2 ms step costs almost nothing; seeded, so exact)
    assert loss5.violations() == [0, 0, 0]
    assert max(max(r["z_max_ratio"]) for r in loss5.metrics["robots"].values()) < 1.0
    faulty, clean = loss5.pos_rms(50.0), ref60.pos_rms(50.0)
    print("pos RMS last 10 s [mm]: fault-free", np.round(clean * 1e3, 3), "5 % loss", np.round(faulty * 1e3, 3))
    assert np.all(faulty <= 1.1 * clean), (faulty, clean)


def test_twenty_percent_weight_frame_loss(ref60, wloss20):
    m = wloss20.metrics
    inj = m["faults"]["injected"]["lost"]["weight"]
    frames = m["bus"]["frames"]["weight"]
    assert 0.18 < inj / frames < 0.22
    # only complete, verified arrays are used: every accepted array is bit for bit what was sent
    audit = wloss20.hooks
    assert audit.accepted and audit.all_genuine()
    rebuilt = sum(nd.fec.rebuilt_arrays for nd in wloss20.nodes)
    rejects = {}
    for nd in wloss20.nodes:
        for k, v in nd.receiver.rejects.as_dict().items():
            rejects[k] = rejects.get(k, 0) + v
    assert rejects.get("incomplete", 0) > 0  # some exchanges lost more frames than the parity covers
    print("20 % weight loss: arrays accepted", len(audit.accepted), "of", sum(len(n.neighbours) for n in wloss20.nodes)
          * 600, "| rebuilt from parity", rebuilt, "| rejects", rejects,
          f"| spread {wloss20.spread:.4f} vs fault-free {ref60.spread:.4f}", "| bus load", round(m["bus"]["load_pct"], 1))
    assert wloss20.spread <= 1.25 * ref60.spread  # measured 1.08 x
    assert wloss20.violations() == [0, 0, 0]


def test_without_parity_twenty_percent_loss_leaves_no_complete_array():
    """Why weight_parity exists: 0.8^16 = 2.8 % for a capped delta, 0.8^147 ~ 6e-15 for a key-frame."""
    res = run(scenario(6.0, **{"faults.loss.weight": 0.2}), audit=True)
    assert res.hooks.accepted == [] and res.hooks.all_genuine()  # the independent receivers: none either
    assert res.hooks.sent  # (the senders did send)
    assert all(nd.receiver.rejects["incomplete"] > 0 for nd in res.nodes)


# ---------------------------------------------------------------------------------------
# silence


@pytest.fixture(scope="module")
def silent2():
    # robot 2 (the middle of the path graph) is silent for 1 s; neighbours time out after 0.5 s here
    return run(scenario(16.0, **{"faults.silent": [{"node": "controller:2", "start": 10.0, "stop": 11.0}],
                                 "faults.neighbour_timeout": 0.5}))


def test_silent_controller_zero_voltage_within_the_timeout(silent2):
    ev = [(t, text) for t, text, _ in silent2.events]
    t_silent = next(t for t, text in ev if "controller:robot2 goes silent" in text)
    t_stop = next(t for t, text in ev if "robot2: no valid command" in text)
    latency = t_stop - t_silent
    print(f"silent controller: 0 V {latency * 1e3:.0f} ms after the silence began (timeout 20 ms)")
    # the last command robot 2 sent is the one of the step before the silence: 0 V exactly at the first
    # step that starts command_timeout after that step's start (a later watchdog fails this)
    assert t_stop == pytest.approx(_expected_stop_step(10.0, 0.002, 0.020) * 0.002, abs=1e-9)
    tr = silent2.trace
    during = (tr.t >= t_stop - 1e-9) & (tr.t < 11.0 - 1e-9)
    assert during.sum() >= 95 and np.all(tr.u[1, during] == 0.0)
    assert silent2.counters.safe_stops == 1
    assert silent2.counters.deadline_misses == 500  # exactly the silent steps, robot 2 only


def _expected_stop_step(silence_start: float, dt: float, timeout: float) -> int:
    """The step the watchdog must apply 0 V in, from the scenario alone: the silent controller's last
    command is for step k0 = start / dt - 1 (the command of step k0 + 1 would be sent after the start);
    0 V from the first step k whose start is command_timeout or more after step k0's start."""
    k0 = round(silence_start / dt) - 1
    k = k0 + 1
    while (k - k0) * dt < timeout - 1e-12:
        k += 1
    return k


@pytest.mark.parametrize("dt, timeout", [(0.002, 0.020), (0.002, 0.031), (0.005, 0.020), (0.005, 0.050)])
def test_watchdog_applies_zero_volts_exactly_when_the_command_timeout_has_elapsed(dt, timeout):
    start, stop = 1.0, 1.3
    res = run(scenario(2.0, **{"run.dt": dt, "run.record_period": dt, "faults.command_timeout": timeout,
                               "faults.silent": [{"node": "controller:2", "start": start, "stop": stop}]}))
    k_stop, k_back = _expected_stop_step(start, dt, timeout), round(stop / dt)
    tr = res.trace
    k = np.round(tr.t / dt).astype(int)
    assert np.array_equal(k, np.arange(tr.n))  # every step recorded
    zero = (tr.u[1] == 0.0).all(axis=1)
    # held: the last command (of step start/dt - 1) up to k_stop - 1; 0 V from k_stop until the controller is back
    held = (k >= round(start / dt)) & (k < k_stop)
    assert held.any() and not zero[held].any()
    assert np.all(tr.u[1, held] == tr.u[1, round(start / dt) - 1])
    assert np.array_equal(np.flatnonzero(zero & (k > 10)), np.arange(k_stop, k_back))
    stops = [t for t, text, _ in res.events if "robot2: no valid command" in text]
    assert stops == [pytest.approx(k_stop * dt, abs=1e-9)]
    assert res.counters.safe_stops == 1 and res.counters.zero_voltage_steps == k_back - k_stop


def test_silent_controller_others_keep_tracking_and_it_rejoins(silent2, ref60):
    ev = [(t, text) for t, text, _ in silent2.events]
    # the others: tracking barely worse than without the fault while robot 2 re-enters
    # (measured 1.57 x and 1.23 x the fault-free 12-16 s RMS of 17 and 43 mm)
    for r in (0, 2):
        assert silent2.violations()[r] == 0
        faulty, clean = silent2.pos_rms(12.0, 16.0)[r], ref60.pos_rms(12.0, 16.0)[r]
        assert faulty <= 2.0 * clean, (r, faulty, clean)
    # robot 2 rejoins: commands applied again at once, re-entry, tracking again, neighbours take its weights
    assert any(abs(t - 11.0) < 1e-9 and "robot2: valid command again" in text for t, text in ev)
    assert any("robot2: re-entry: reference delayed" in text for t, text in ev)
    assert silent2.violations()[1] == 0
    assert silent2.pos_rms(14.0, 16.0)[1] < 0.05
    drops = [(t, text) for t, text in ev if "neighbour robot 2 dropped" in text]
    rejoins = [(t, text) for t, text in ev if "neighbour robot 2 rejoins" in text]
    assert len(drops) == 2 and len(rejoins) == 2  # robots 1 and 3 both
    assert all(10.4 < t < 11.0 for t, _ in drops) and all(11.0 < t < 12.5 for t, _ in rejoins)
    print("silent controller: neighbours drop it at", [round(t, 3) for t, _ in drops], "rejoin at",
          [round(t, 3) for t, _ in rejoins], "| robot 2 pos RMS 14-16 s", round(silent2.pos_rms(14.0, 16.0)[1] * 1e3, 2),
          "mm | others", np.round(silent2.pos_rms(12.0, 16.0)[[0, 2]] * 1e3, 2), "mm vs fault-free",
          np.round(ref60.pos_rms(12.0, 16.0)[[0, 2]] * 1e3, 2))


def test_silent_plant_side_times_out_sensor_and_command():
    res = run(scenario(3.0, **{"faults.silent": [{"node": "plant:3", "start": 1.0, "stop": 1.3}]}))
    n3 = res.nodes[2]
    # no sensor frames for 150 steps: 5 held, the rest commanded 0 V by the node; the bridge times out too
    assert n3.counts["sensor_holds"] == 5 and n3.counts["sensor_timeout_steps"] == 145
    assert res.counters.offline_commands > 0 and res.counters.safe_stops == 1
    assert res.violations() == [0, 0, 0]
    texts = [text for _, text, _ in res.events]
    assert any("controller:robot3: no sensor frame for 6 steps" in t for t in texts)
    assert any("controller:robot3: sensor frames back" in t for t in texts)


# ---------------------------------------------------------------------------------------
# bit flips and foreign weights


def test_bit_flipped_weight_frames_are_all_rejected():
    res = run(scenario(5.0, **{"faults.bitflip.weight": 0.02}), audit=True)
    fi = res.faults
    corrupted = set(fi.corrupted_weights)
    assert fi.counts["corrupted"][3] > 20 and corrupted
    accepted = {(s, q) for _, s, q, _ in res.hooks.accepted}
    assert not (accepted & corrupted)  # zero accepted
    assert res.hooks.all_genuine()
    rej = {}
    for nd in res.nodes:
        for k, v in nd.receiver.rejects.as_dict().items():
            rej[k] = rej.get(k, 0) + v
    assert sum(rej.values()) >= len(corrupted)  # each corrupted array rejected (and its delta successors)
    print("bit flips:", fi.counts["corrupted"][3], "weight frames flipped in", len(corrupted), "arrays; accepted",
          len(accepted & corrupted), "; rejects", rej)


def test_foreign_and_bad_weight_arrays_are_rejected_and_counted():
    over = {"faults.foreign_weights": [
        {"robot": 5, "kind": "valid", "period": 1.0, "start": 0.25},       # no graph neighbour of anyone
        {"robot": 2, "kind": "corrupted", "period": 2.0, "start": 0.45},   # on robot 2's (a neighbour's) ID
        {"robot": 2, "kind": "incomplete", "period": 2.0, "start": 0.85},
        {"robot": 2, "kind": "nonfinite", "period": 2.0, "start": 1.25},
        {"robot": 2, "kind": "stale", "period": 2.0, "start": 1.65}]}
    res = run(scenario(6.0, **over), audit=True)
    fi = res.faults
    n = fi.injected_arrays
    assert n == {"valid": 6, "corrupted": 3, "incomplete": 3, "nonfinite": 3, "stale": 3}
    # robot 5: filtered (no local node listens to it), all frames counted, nothing accepted
    assert res.filtered == 6 * 147
    assert not any(s == 4 for _, s, _, _ in res.hooks.accepted)
    # on robot 2's ID: nothing injected is accepted (injected seqs start at 0x8000; replays are not re-accepted)
    assert res.hooks.all_genuine()
    assert not any(s == 1 and q >= 0x8000 for _, s, q, _ in res.hooks.accepted)
    pairs = [(r, s, q) for r, s, q, _ in res.hooks.accepted]
    assert len(pairs) == len(set(pairs))
    for r in (0, 2):  # robot 2's neighbours
        rej = res.nodes[r].receiver.rejects
        assert rej["nonfinite"] == 3
        assert rej["checksum"] + rej["malformed"] + rej["shape"] >= 3
        assert rej["incomplete"] >= 3
        assert rej["duplicate"] + rej["stale"] >= 3
        assert np.all(np.isfinite(res.nodes[r].ctrl.nbr_sum))
    m = res.metrics["faults"]
    assert m["weight_frames_not_neighbour"] == 6 * 147
    assert m["injected"]["foreign_weight_arrays"] == n
    print("foreign weights: injected", n, "| robot 1 rejects", res.nodes[0].receiver.rejects.as_dict(),
          "| filtered frames", res.filtered)


# ---------------------------------------------------------------------------------------
# babbling node, delays, duplicates, reordering


def test_babbling_node_starves_low_priority_traffic_but_not_commands():
    res = run(scenario(4.0, **{"faults.babble": {"id": 0x100, "rate_hz": 20000, "start": 1.0, "stop": 2.5}}))
    st = res.sched.stats()
    assert res.metrics["faults"]["injected"]["babble_frames"]["0x100"] > 5000
    # higher priority: every command applied in its own step, sensor frames never late
    assert res.counters.deadline_misses == 0 and res.counters.commands_applied == 3 * 2000
    assert st["command"].worst_latency_steps == 0 and st["sensor"].worst_latency_steps == 0
    # lower priority: weights and heartbeats wait through the whole babble
    assert st["weight"].worst_latency_steps > 600 and st["heartbeat"].worst_latency_steps > 600
    texts = [text for _, text, _ in res.events]
    assert sum("dropped from the consensus" in t for t in texts) == 4
    assert sum("rejoins the consensus" in t for t in texts) == 4
    assert res.nodes[0].rejects()["unknown_id"] > 5000  # the babble frames, counted by the receivers
    print("babble 0x100 @ 20 kHz for 1.5 s: worst latency [steps] command", st["command"].worst_latency_steps,
          "sensor", st["sensor"].worst_latency_steps, "weight", st["weight"].worst_latency_steps,
          "heartbeat", st["heartbeat"].worst_latency_steps)


def test_command_delay_makes_every_command_stale_and_the_watchdog_stops_the_robots():
    res = run(scenario(0.5, **{"faults.delay_steps.command": 1}))
    c = res.counters
    assert c.commands_applied == 0 and c.stale_commands == 3 * 249 and c.safe_stops == 3
    assert np.all(res.trace.u[:, res.trace.t >= 0.02] == 0.0)


def test_sensor_delay_is_bridged_by_held_measurements():
    res = run(scenario(3.0, **{"faults.delay_steps.sensor": 1}))
    for nd in res.nodes:  # every step on the previous step's measurement (step 0 has none: 0 V)
        assert nd.counts["sensor_holds"] == 1499 and nd.counts["sensor_timeout_steps"] == 1
    assert res.violations() == [0, 0, 0]


def test_duplicates_delays_and_reordering_of_weights_are_harmless(ref60):
    res = run(scenario(4.0, **{"faults.duplicate.weight": 0.05, "faults.duplicate.command": 0.2,
                               "faults.reorder.weight": 0.1, "faults.delay_random_steps.weight": 3}), audit=True)
    fi = res.faults.counts
    assert fi["duplicated"][3] > 0 and fi["reordered"][3] > 0 and fi["delayed"][3] > 0
    assert res.counters.duplicate_commands == fi["duplicated"][1]
    assert res.hooks.all_genuine() and len(res.hooks.accepted) > 100
    assert res.violations() == [0, 0, 0]


def test_fault_runs_are_bit_identical_for_the_same_seed_and_differ_for_another():
    over = {"faults.loss.sensor": 0.05, "faults.loss.weight": 0.1, "faults.bitflip.weight": 0.01,
            "faults.reorder.weight": 0.05, "faults.weight_parity": 0.3}
    a, b = run(scenario(1.5, **over)), run(scenario(1.5, **over))
    c = run(scenario(1.5, **over, **{"run.seed": 1}))
    assert a.trace.equals(b.trace)
    assert all(np.array_equal(x.ctrl.W, y.ctrl.W) for x, y in zip(a.nodes, b.nodes))
    assert a.faults.counts == b.faults.counts
    assert a.faults.counts != c.faults.counts


def test_fault_free_metrics_have_an_empty_injected_section(ref60):
    f = ref60.metrics["faults"]
    assert f["injected"] == {} and f["plant"]["deadline_misses"] == 0 and f["events"] == []
    assert ref60.faults is None


def test_recording_shows_fault_series_and_events(tmp_path):
    from rerun.chunk import RrdReader

    from wmr_cosim.cosim.run import run_scenario

    sc = scenario(1.5, **{"faults.silent": [{"node": "controller:1", "start": 0.5, "stop": 0.7}],
                          "faults.loss.sensor": 0.05})
    m = run_scenario(sc, tmp_path / "run")
    paths = {ch.entity_path for ch in RrdReader(tmp_path / "run" / "trace.rrd").stream().collect().stream().to_chunks()}
    assert "/events" in paths and "/extra/lost" in paths and "/extra/zero_voltage_steps" in paths
    assert m["faults"]["plant"]["safe_stops"] == 1


# ---------------------------------------------------------------------------------------
# units: erasure code, timed scheduler, configuration


def test_erasure_code_rebuilds_any_n_of_n_plus_p_frames():
    rng = np.random.default_rng(3)
    cat = Catalog()
    for n_values, enc in ((4320, "float16"), (300, "float16"), (4320, "delta")):
        snd = WeightSender(0, (n_values // 2, 2), enc, max_frames=16, catalog=cat)
        got = []
        rx = WeightReceiver([0], (n_values // 2, 2), catalog=cat, on_array=lambda s, q, W: got.append(W.copy()))
        dec = ErasureDecoder(cat, [0], rx.feed)
        W = rng.normal(size=(n_values // 2, 2))
        for ex in range(6):
            W = W + rng.normal(size=W.shape) * 0.01
            data = snd.encode(W)
            par = parity_frames(data, 0.4, cat.weight_layout)
            assert len(par) == parity_count(len(data), 0.4)
            frames = data + par
            keep = sorted(rng.choice(len(frames), size=len(data), replace=False))  # exactly n of n + p
            for i in rng.permutation(keep):
                dec.feed(0, frames[i])
            assert got and np.array_equal(got[-1], snd.mirror), (n_values, enc, ex)
            got.clear()


def test_erasure_code_never_lets_a_corrupted_frame_through():
    """A flipped bit in a data frame, or in a parity frame the rebuild used, fails the array's CRC; a
    corrupted parity frame that was not needed leaves the (correct) array."""
    rng = np.random.default_rng(4)
    cat = Catalog()
    snd = WeightSender(0, (2160, 2), "float16", catalog=cat)
    got = []
    rx = WeightReceiver([0], (2160, 2), catalog=cat, on_array=lambda s, q, W: got.append(W))
    dec = ErasureDecoder(cat, [0], rx.feed)
    good = 0
    for trial in range(12):
        data = snd.encode(rng.normal(size=(2160, 2)))
        frames = data + parity_frames(data, 0.3, cat.weight_layout)
        lost = set(rng.choice(len(data), size=10, replace=False).tolist())
        bad = int(rng.choice([i for i in range(len(frames)) if i not in lost]))
        for i, m in enumerate(frames):
            if i in lost:
                continue
            if i == bad:
                d = bytearray(m.data)
                d[5 + int(rng.integers(0, 59))] ^= 1 << int(rng.integers(0, 8))
                m = m.__class__(arbitration_id=m.arbitration_id, is_extended_id=False, is_fd=True, data=d)
            dec.feed(0, m)
        if got:
            assert np.array_equal(got.pop(), snd.mirror)
            good += 1
    # rejected as checksum, malformed (non-zero padding) or nonfinite (a flipped float16 exponent)
    assert rx.rejects.total + good == 12 and good < 12


def _reference_arbitration(frames, step_ns: int, n_steps: int):
    """An independent model of the CAN bus: continuous time, one wire, lowest ID wins.

    frames: (t_enqueued, id, n_bytes, tag); whenever the wire is idle, the frame with the
    lowest ID among those enqueued by then starts (equal IDs: the one sent first); a frame is delivered
    in the step in which its transmission ends (ending exactly on a step boundary: the
    earlier step). Returns {step: [(tag, t_start, t_done), ...]}."""
    pending = sorted((t, i, fid, nb, tag) for i, (t, fid, nb, tag) in enumerate(frames))
    out: dict[int, list] = {}
    now, ready = 0, []
    while pending or ready:
        while pending and pending[0][0] <= now:
            t, i, fid, nb, tag = pending.pop(0)
            ready.append((fid, t, i, nb, tag))
        if not ready:
            now = pending[0][0]
            continue
        ready.sort()
        fid, t, i, nb, tag = ready.pop(0)
        done = now + frame_time_ns(nb, 1_000_000, 5_000_000, True, True)
        k = (done - 1) // step_ns
        if k < n_steps:
            out.setdefault(k, []).append((tag, now, done))
        now = done
    return out


def _compiled_bus(step_ns: int):
    """The compiled bus model of the lockstep step (bus/compiled/sched.py): one wire at the default
    rates (1 Mbit/s arbitration, 5 Mbit/s data, FD with BRS), the catalog's kinds."""
    kind_of, names = cs.kind_table(Catalog().kind_map())
    return cs.make_sched(1, step_ns, 1_000_000, 5_000_000, True, True, kind_of, len(names), None, [0], 8192, 64, 8192)


def _play_step(S, on_delivery, on_timer=None) -> None:
    """One step of the compiled bus model: every delivery (pool index, t_start, t_done) and timer
    (t, node mask, step) to the callbacks, in order."""
    out = np.zeros(4, np.int64)
    cs.sched_begin_step(S)
    while (ev := cs.sched_next(S, out)) != cs.EV_END:
        if ev == cs.EV_TIMER:
            on_timer(int(out[2]), int(out[0]), int(out[1]))
            continue
        x = int(out[0])
        on_delivery(x, int(out[2]), int(out[3]))
        assert cs.sched_release(S, x) == 0
    cs.sched_end_step(S)
    cs.obs_clear(S)


def _tag(S, x: int) -> int:
    return int.from_bytes(S.data[x, :4].tobytes(), "little")


def test_bus_scheduler_matches_an_independent_arbitration_model():
    """The compiled per-step bus model (spill-over, in-flight frames across step ends, idle waits for
    later frames, timers absent) delivers exactly what a continuous-time model of one wire with ID
    arbitration delivers, frame for frame and nanosecond for nanosecond."""
    rng = np.random.default_rng(5)
    kinds = Catalog().kind_map()
    step, n_steps = 2_000_000, 400
    ids = list(kinds) + [0x100, 0x7FF]
    frames = []
    for k in range(n_steps):
        for _ in range(int(rng.integers(0, 25))):
            frames.append((k * step + int(rng.integers(0, 2_500_000)), int(rng.choice(ids)),
                           int(rng.choice([4, 8, 32, 64])), len(frames)))
    ref = _reference_arbitration(frames, step, n_steps)
    S = _compiled_bus(step)
    by_step: dict[int, list] = {}
    for t, fid, nb, tag in frames:
        by_step.setdefault(t // step, []).append((t, fid, nb, tag))
    got: dict[int, list] = {}
    buf = np.zeros(64, np.uint8)
    for k in range(n_steps):
        for t, fid, nb, tag in sorted(by_step.get(k, [])):  # senders hand frames over in time order
            buf[:4] = np.frombuffer(tag.to_bytes(4, "little"), np.uint8)  # the frame's tag in its bytes
            assert cs.sched_enqueue(S, fid, 0, nb, buf, -1, t) >= 0
        _play_step(S, lambda x, t0, t1, k=k: got.setdefault(k, []).append((_tag(S, x), t0, t1)))
    assert got == ref
    assert sum(len(v) for v in ref.values()) > 3000  # a busy bus: spill-over happens


def test_timers_fire_between_frames_at_their_bus_time():
    S = _compiled_bus(2_000_000)
    buf = np.zeros(64, np.uint8)
    fired, out = [], []

    def timer(t, mask, step):
        fired.append((t, mask, step))
        buf[:4] = np.frombuffer((99).to_bytes(4, "little"), np.uint8)
        cs.sched_enqueue(S, 0x20, 0, 8, buf, 7, t)  # a command, sent by the timer at its time

    for fid, tag in ((0x400, 1), (0x401, 2)):
        buf[:4] = np.frombuffer(tag.to_bytes(4, "little"), np.uint8)
        cs.sched_enqueue(S, fid, 0, 64, buf, -1, 0)
    assert cs.sched_add_timer(S, 100_000, 7, 0) == 0  # during w1 (0..169.6 us): fires when the wire is free again
    assert cs.sched_add_timer(S, 100_000, 2, 0) == 0  # same time and step: one entry, node mask 0b10000100
    _play_step(S, lambda x, t0, t1: out.append((_tag(S, x), t0, t1)), timer)
    assert fired == [(100_000, (1 << 7) | (1 << 2), 0)]
    w1_done = frame_time_ns(64, 1_000_000, 5_000_000, True, True)
    assert [o[0] for o in out] == [1, 99, 2]  # the command wins arbitration over w2
    assert out[0][1:] == (0, w1_done) and out[1][1] == w1_done  # the timer's frame starts when w1 is done


def test_fault_config_errors_name_the_field():
    cases = [({"faults.loss.sensor": 1.5}, "faults.loss.sensor"), ({"faults.loss.sensr": 0.1}, "faults.loss.sensr"),
             ({"faults.delay_steps.command": 0.5}, "faults.delay_steps.command"),
             ({"faults.silent": [{"node": "controller:4", "start": 1, "stop": 2}]}, "faults.silent[0].node"),
             ({"faults.silent": [{"node": "plant:1", "start": 2, "stop": 1}]}, "faults.silent[0].stop"),
             ({"faults.silent": [{"node": "plant:1"}]}, "faults.silent[0].start"),
             ({"faults.babble": {"id": 0x800, "rate_hz": 10}}, "faults.babble[0].id"),
             ({"faults.babble": {"id": 1, "rate_hz": 0}}, "faults.babble[0].rate_hz"),
             ({"faults.babble": {"id": 1, "rate_hz": 10, "payload": "x"}}, "faults.babble[0].payload"),
             ({"faults.foreign_weights": [{"robot": 33}]}, "faults.foreign_weights[0].robot"),
             ({"faults.foreign_weights": [{"robot": 2, "kind": "evil"}]}, "faults.foreign_weights[0].kind"),
             ({"faults.sensor_wait": 0.002}, "faults.sensor_wait"), ({"faults.reentry": "pray"}, "faults.reentry"),
             ({"faults.weight_parity": 0.5, "bus.weight_encoding": "float32"}, "faults.weight_parity"),
             ({"faults.command_timeout": float("nan")}, "faults.command_timeout"),
             ({"faults.loss": 0.1}, "faults.loss"), ({"faults.silent": 3}, "faults.silent")]
    base = scenario(1.0)
    for over, where in cases:
        with pytest.raises(ScenarioError) as ei:
            base.with_overrides(over)
        assert str(ei.value).split(": ", 1)[0] == where, (over, str(ei.value))
        assert "\n" not in str(ei.value)


def test_fault_free_scenarios_resolve_and_hash_as_before(tmp_path):
    base = load_scenario(COOP)
    assert "faults" not in base.to_dict()
    assert base.with_overrides({"faults.loss.sensor": 0.0}).sha256() == base.sha256()
    faulty = base.with_overrides({"faults.loss.sensor": 0.05, "faults.babble": {"id": 0x100, "rate_hz": 100}})
    assert faulty.sha256() != base.sha256()
    again = load_scenario(faulty.dump_resolved(tmp_path / "r.toml"))
    assert again == faulty and again.faults == faulty.faults


def test_readme_documents_every_fault_field():
    text = (ROOT / "scenarios" / "README.md").read_text()
    missing = [f"{cls.__name__}.{f.name}" for cls in (FaultConfig, KindRates, KindSteps, Silence, Babble, ForeignWeights)
               for f in fields(cls) if f"`{f.name}`" not in text]
    assert not missing, missing
