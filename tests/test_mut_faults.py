"""The compiled fault manipulator (cosim.step.faults) at unit level: each fault on frames handed
to it, against hand-computed outcomes (from mutation testing).

The manipulator is driven directly (no co-simulation), through `compiled_faults.CompiledFaults`
(the compiled `fault_send` / `fault_deliver` / `fault_begin_step` / `fault_end_step` on the
arrays of `cosim.step.faultview.FaultManipulator`, with the Python twin's call interface) and a
recording `enqueue`, so every delay, copy, hold, loss, bit flip, silence, babble frame and
injected array is checked against the rules of cosim/step/faults.py's docstring and
scenarios/README.md ([faults]); the random decisions against probabilities 0 and 1 or draws
fixed in the compiled state (no draw needed to know the outcome), and the fault stream against
its own statement (SeedSequence([run.seed, "fault" as an integer]), uniforms in blocks of 4096
as numpy's `Generator.random`). The last test holds the compiled manipulator to the Python twin
(`oracles.faults.FaultInjector`) on one stream of frames with every fault on. test_faults.py
covers the same faults end to end.
"""
from __future__ import annotations

import can
import numpy as np
import pytest
from compiled_faults import CompiledFaults, drive_one_wire, key
from wmr_cosim.bus.catalog import Catalog
from oracles.weights import WeightReceiver, WeightSender
from wmr_cosim.cosim.faults import MAX_TIME, Babble, FaultConfig, ForeignWeights, KindRates, KindSteps, Silence, origin_babble, parse_node
from wmr_cosim.cosim.step.faultview import FaultManipulator
from wmr_cosim.cosim.step.pcg import to_numpy
from oracles.faults import FaultInjector

DT = 0.002
DT_NS = 2_000_000
NAMES = ["robot1", "robot2", "robot3"]
SHAPE = (60, 2)  # 12 + 240 bytes of float16 stream: 5 weight frames


class Rig:
    def __init__(self, cfg: FaultConfig, seed: int = 15, impl=CompiledFaults):
        self.cat = Catalog()
        self.queued: list[tuple[int, int, int, tuple]] = []  # (fid, n_bytes, t_ns, (origin, msg))
        self.events: list[tuple[float, str, str]] = []
        self.offline_calls: list[tuple[str, int, bool]] = []
        self.fi = impl(cfg, seed=seed, dt=DT, names=NAMES, catalog=self.cat, enqueue=self._enqueue,
                       weight_shape=SHAPE, event=lambda t, text, lv: self.events.append((t, text, lv)),
                       set_offline=lambda side, r, v: self.offline_calls.append((side, r, v)))

    def _enqueue(self, fid, n, t, item):
        self.queued.append((fid, n, t, item))

    def cmd(self, r=0, step=0):
        return self.cat.encode_command(r, step, 1.0, -1.0)

    def out(self) -> list[tuple]:
        """The queue with frames as (ID, flags, bytes)."""
        return [(fid, n, t, (origin, key(m))) for fid, n, t, (origin, m) in self.queued]


def _ids(rig):
    return [(q[0], q[2]) for q in rig.queued]


# -- configuration ----------------------------------------------------------------------------

def test_kind_values_and_any():
    assert KindRates().values() == (0.0,) * 5 and not KindRates().any()
    assert KindRates(heartbeat=0.1).values() == (0.0, 0.0, 0.0, 0.0, 0.1) and KindRates(heartbeat=0.1).any()
    assert KindSteps(sync=2).values() == (2, 0, 0, 0, 0) and KindSteps(sync=2).any() and not KindSteps().any()


@pytest.mark.parametrize("cfg", [FaultConfig(loss=KindRates(sensor=0.1)), FaultConfig(delay_steps=KindSteps(weight=1)),
                                 FaultConfig(delay_random_steps=KindSteps(command=2)),
                                 FaultConfig(duplicate=KindRates(weight=0.5)), FaultConfig(reorder=KindRates(sync=0.5)),
                                 FaultConfig(bitflip=KindRates(weight=0.5)),
                                 FaultConfig(silent=(Silence("controller:1", 0.0, 1.0),)),
                                 FaultConfig(babble=(Babble(),)), FaultConfig(foreign_weights=(ForeignWeights(robot=5),))])
def test_every_fault_kind_makes_the_config_inject(cfg):
    assert cfg.injects and not cfg.is_default()


def test_reactions_alone_inject_nothing():
    assert not FaultConfig().injects and FaultConfig().is_default()
    cfg = FaultConfig(command_timeout=0.05, sensor_hold_steps=3, weight_parity=0.5, reentry="wait")
    assert not cfg.injects and not cfg.is_default()


def test_parse_node():
    assert parse_node("controller:2", NAMES) == ("controller", 1)
    assert parse_node("plant:robot3", NAMES) == ("plant", 2)
    assert parse_node("plant:1", NAMES) == ("plant", 0) and parse_node("controller:3", NAMES) == ("controller", 2)
    for bad, frag in [("controller2", "expected"), ("sensor:1", "expected"), ("plant:", "expected"),
                      ("controller:0", "not in 1..3"), ("controller:4", "not in 1..3"), ("plant:robot9", "no robot named")]:
        with pytest.raises(ValueError, match=frag):
            parse_node(bad, NAMES)


def test_uniform_draws_are_the_generators_stream_across_blocks():
    """Loss of p = 0.5 on sensor frames takes one uniform per frame: the losses are exactly the draws
    of the fault stream below 0.5, across blocks of 4096 (the block in use is the stream's third)."""
    word = int.from_bytes(b"fault", "big")
    n = 4096 * 2 + 5
    want = np.random.Generator(np.random.PCG64(np.random.SeedSequence([7, word]))).random(4096 * 3)
    rig = Rig(FaultConfig(loss=KindRates(sensor=0.5)), seed=7)
    s = rig.cat.encode_sensor(0, 0, [0.0] * 9)
    lost = np.array([rig.fi.deliver(-1, s, 0, 100) is None for _ in range(n)])
    np.testing.assert_array_equal(lost, want[:n] < 0.5)
    np.testing.assert_array_equal(rig.fi.F.ubuf, want[8192:])  # the values themselves, not only their side
    assert rig.fi.counts["lost"][2] == int(lost.sum())


def test_the_fault_stream_is_seeded_from_run_seed_and_the_word_fault():
    word = int.from_bytes(b"fault", "big")
    for seed, stream in ((42, ()), (42, (3,)), (0, ())):  # stream: one more key per real-time process
        fm = FaultManipulator(FaultConfig(loss=KindRates(sensor=0.5)), seed=seed, dt=DT, names=NAMES,
                              catalog=Catalog(), weight_shape=SHAPE, stream=stream)
        ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, word, *stream])))
        gen = np.random.Generator(np.random.PCG64())
        to_numpy(fm.F.pcg, gen)  # the compiled stream's state, as a numpy Generator
        assert gen.bit_generator.state == ref.bit_generator.state, (seed, stream)
    rig = Rig(FaultConfig(loss=KindRates(sensor=0.5)), seed=42)
    rig.fi.deliver(-1, rig.cat.encode_sensor(0, 0, [0.0] * 9), 0, 100)  # the first draw fetches a block
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence([42, word])))
    np.testing.assert_array_equal(rig.fi.F.ubuf, ref.random(4096))


# -- send: silence, delay, reorder, duplicate ------------------------------------------------

def test_untouched_frames_pass_through_at_their_time():
    rig = Rig(FaultConfig(delay_steps=KindSteps(sensor=3)))
    m = rig.cmd(0, 0)
    rig.fi.send(0, m, 123)
    assert rig.out() == [(m.arbitration_id, 8, 123, (0, key(m)))] and rig.fi.counts["delayed"] == [0] * 5
    # an ID outside the catalog (no kind): through, untouched, even with every fault on
    odd = can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(3))
    rig.fi.send(-1, odd, 5)
    assert rig.out()[-1] == (0x123, 3, 5, (-1, key(odd)))


def test_a_silent_controller_sends_nothing_and_it_is_counted_by_kind():
    rig = Rig(FaultConfig(silent=(Silence("controller:2", 0.004, 0.010),)))
    fi = rig.fi
    fi.begin_step(1)
    assert rig.offline_calls == [] and not fi.is_silent("controller", 1)
    fi.begin_step(2)  # 4 ms = step 2: silent from here
    assert rig.offline_calls == [("controller", 1, True)] and fi.is_silent("controller", 1)
    assert rig.events == [(pytest.approx(0.004), "controller:robot2 goes silent", "WARN")]
    fi.send(1, rig.cmd(1, 2), 2 * DT_NS)
    hb = rig.cat.encode_heartbeat(1, 2, 0)
    fi.send(1, hb, 2 * DT_NS)
    fi.send(0, rig.cmd(0, 2), 2 * DT_NS)  # another robot: through
    fi.send(-1, rig.cat.encode_sync(2), 2 * DT_NS)  # the plant side: through
    assert [q[0] for q in rig.queued] == [rig.cat.frame_id("command", 0), rig.cat.frame_id("sync")]
    assert fi.counts["silenced"] == [0, 1, 0, 0, 1]  # sync, command, sensor, weight, heartbeat
    for k in (3, 4):
        fi.begin_step(k)
    assert len(rig.offline_calls) == 1  # no repeated calls while it stays silent
    fi.begin_step(5)  # 10 ms: back (the interval is [start, stop))
    assert rig.offline_calls[-1] == ("controller", 1, False) and not fi.is_silent("controller", 1)
    assert rig.events[-1] == (pytest.approx(0.010), "controller:robot2 is back on the bus", "WARN")
    assert fi.totals()["silenced"] == 2


def test_a_silent_plant_side_is_switched_offline_and_back():
    rig = Rig(FaultConfig(silent=(Silence("plant:robot3", 0.0, 0.002),)))
    rig.fi.begin_step(0)
    rig.fi.begin_step(1)
    assert rig.offline_calls == [("plant", 2, True), ("plant", 2, False)]
    assert [e[1] for e in rig.events] == ["plant:robot3 goes silent", "plant:robot3 is back on the bus"]


def test_fixed_and_random_delays_in_steps():
    rig = Rig(FaultConfig(delay_steps=KindSteps(command=2), delay_random_steps=KindSteps(sensor=3)))
    fi = rig.fi
    fi.send(0, rig.cmd(0, 5), 5 * DT_NS + 7)
    assert rig.queued[-1][2] == 7 * DT_NS + 7 and fi.counts["delayed"][1] == 1
    # random: uniform in 0..3 whole steps, so the delay is a multiple of dt in [0, 3 dt]; the count
    # is of frames actually delayed (extra > 0); over many frames every value 0..3 occurs
    seen = set()
    n_delayed = 0
    for i in range(400):
        t0 = (10 + i) * DT_NS
        fi.send(0, rig.cat.encode_sensor(0, 10 + i, [0.0] * 9), t0)
        extra = rig.queued[-1][2] - t0
        assert extra % DT_NS == 0
        seen.add(extra // DT_NS)
        n_delayed += extra > 0
    assert seen == {0, 1, 2, 3}
    assert fi.counts["delayed"][2] == n_delayed


def test_faults_act_only_inside_their_window():
    rig = Rig(FaultConfig(start=0.010, stop=0.020, delay_steps=KindSteps(command=1), loss=KindRates(command=1.0)))
    fi = rig.fi
    for k, delayed in [(4, False), (5, True), (9, True), (10, False)]:
        rig.queued.clear()
        fi.send(0, rig.cmd(0, k), k * DT_NS)
        assert rig.queued[0][2] == (k + delayed) * DT_NS, k
        lost = fi.deliver(0, rig.cmd(0, k), k, k * DT_NS + 100) is None
        assert lost == delayed, k
    assert fi.counts["delayed"][1] == 2 and fi.counts["lost"][1] == 2


def test_reordered_frame_goes_out_after_the_next_frame_of_its_id():
    rig = Rig(FaultConfig(reorder=KindRates(command=1.0)))
    fi = rig.fi
    a, b, c = rig.cmd(0, 1), rig.cmd(0, 2), rig.cmd(1, 2)
    fi.send(0, a, 10)
    assert rig.queued == [] and fi.counts["reordered"][1] == 1
    fi.send(1, c, 12)  # another ID: does not release the held frame; held itself
    assert rig.queued == [] and fi.counts["reordered"][1] == 2
    fi.send(0, b, 20)  # the next frame of a's ID: b goes out, then a, at b's time
    assert [(q[3][1], q[2]) for q in rig.out()] == [(key(b), 20), (key(a), 20)]
    assert fi.counts["reordered"][1] == 2  # b itself was not held (a was held for its ID)


def test_a_held_frame_keeps_its_own_time_if_that_is_later():
    rig = Rig(FaultConfig(reorder=KindRates(command=1.0), delay_steps=KindSteps(command=3)))
    fi = rig.fi
    a = rig.cmd(0, 1)
    fi.send(0, a, 0)  # delayed to 3 dt, then held
    rig.fi.set_probability("reorder", (0.0,) * 5)  # the next frame is not held
    b = rig.cmd(0, 2)
    fi.send(0, b, 1 * DT_NS)  # b at 1 dt + 3 dt = 4 dt; a released at max(4 dt, 3 dt)
    assert [(q[3][1], q[2]) for q in rig.out()] == [(key(b), 4 * DT_NS), (key(a), 4 * DT_NS)]


def test_held_frames_without_a_successor_leave_at_the_end_of_the_next_step():
    rig = Rig(FaultConfig(reorder=KindRates(weight=1.0)))
    fi = rig.fi
    seg = rig.cat.encode_segment(0, 1, 0, 1, bytes(59))
    fi.send(0, seg, 3 * DT_NS + 5)
    fi.end_step(3)  # held in step 3: not yet
    assert rig.queued == []
    fi.end_step(4)
    assert rig.out() == [(seg.arbitration_id, len(seg.data), 5 * DT_NS, (0, key(seg)))] and fi.n_held == 0


def test_passing_frames_release_a_held_frame_of_their_id():
    rig = Rig(FaultConfig(reorder=KindRates(command=1.0), start=0.0, stop=0.004))
    fi = rig.fi
    a = rig.cmd(0, 1)
    fi.send(0, a, DT_NS)
    b = rig.cmd(0, 2)
    fi.send(0, b, 2 * DT_NS + 1)  # outside the window: passes, and lets a out right before it
    assert [(q[3][1], q[2]) for q in rig.out()] == [(key(a), 2 * DT_NS + 1), (key(b), 2 * DT_NS + 1)]


def test_duplicates_are_copies_queued_right_after():
    rig = Rig(FaultConfig(duplicate=KindRates(command=1.0)))
    m = rig.cmd(2, 9)
    rig.fi.send(2, m, 77)
    (f1, n1, t1, (o1, m1)), (f2, n2, t2, (o2, m2)) = rig.queued
    assert (f1, n1, t1, o1) == (f2, n2, t2, o2) == (m.arbitration_id, 8, 77, 2)
    assert key(m1) == key(m2) == key(m) and m2.is_fd and m2.dlc == 8  # ID, flags (FD, BRS), bytes
    assert m.bitrate_switch and m2.bitrate_switch  # (the catalog's default: BRS on)
    assert rig.fi.counts["duplicated"] == [0, 1, 0, 0, 0] and rig.fi.totals()["duplicated"] == 1


# -- deliver: loss and bit flips ---------------------------------------------------------------

def test_loss_returns_nothing_and_counts_by_kind():
    rig = Rig(FaultConfig(loss=KindRates(sensor=1.0)))
    s = rig.cat.encode_sensor(1, 0, [0.0] * 9)
    assert rig.fi.deliver(-1, s, 0, 100) is None
    c = rig.cmd(1, 0)
    assert rig.fi.deliver(1, c, 0, 100) is c  # another kind: untouched (delivered as it is, not a copy)
    assert rig.fi.counts["lost"] == [0, 0, 1, 0, 0] and rig.fi.totals()["lost"] == 1


def test_a_bit_flip_changes_exactly_one_bit_of_a_copy():
    rig = Rig(FaultConfig(bitflip=KindRates(command=1.0)))
    flipped_bits = set()
    for i in range(200):
        m = rig.cmd(0, i)
        before = bytes(m.data)
        out = rig.fi.deliver(0, m, i, 100)
        assert bytes(m.data) == before and out is not m  # the sender's frame is never changed
        diff = int.from_bytes(bytes(out.data), "little") ^ int.from_bytes(before, "little")
        assert diff and diff & (diff - 1) == 0  # one bit
        flipped_bits.add(diff.bit_length() - 1)
        assert out.arbitration_id == m.arbitration_id and len(out.data) == 8
    assert rig.fi.counts["corrupted"][1] == 200
    assert min(flipped_bits) < 8 and max(flipped_bits) >= 56  # first and last byte both reachable
    assert rig.fi.corrupted_weights == []


def test_a_flipped_weight_frame_names_its_array():
    rig = Rig(FaultConfig(bitflip=KindRates(weight=1.0)))
    snd = WeightSender(1, SHAPE, "float16", catalog=rig.cat)
    snd._seq = 0x1234
    msgs = snd.encode(np.ones(SHAPE))
    for m in msgs:
        rig.fi.deliver(1, m, 0, 100)
    seq = snd.last.seq
    assert rig.fi.corrupted_weights == [(1, seq)] * len(msgs)
    assert rig.fi.report()["corrupted_weight_arrays"] == 1


# -- babbling node ------------------------------------------------------------------------------

def test_a_babbler_keeps_one_frame_queued_at_its_rate():
    cfg = FaultConfig(babble=(Babble(id=0x101, rate_hz=1000.0, start=0.004, stop=0.0105, dlc=12, payload="ones"),))
    rig = Rig(cfg)
    fi = rig.fi
    for k in range(2):
        fi.begin_step(k)
    assert rig.queued == []
    fi.begin_step(2)  # starts at 4 ms
    assert rig.events == [(pytest.approx(0.004), "babbling node starts on ID 0x101 at 1000 Hz", "WARN")]
    (fid, n, t, (origin, msg)), = rig.queued
    assert (fid, n, t, origin) == (0x101, 12, 4 * 10**6, origin_babble(0)) and bytes(msg.data) == b"\xff" * 12
    fi.begin_step(2)  # pending: nothing more until it is out
    assert len(rig.queued) == 1
    fi.deliver(origin_babble(0), msg, 2, 4 * 10**6 + 300_000)  # out after 0.3 ms: next one 1 ms after the first
    assert rig.queued[-1][2] == 5 * 10**6 and fi.babble_frames == [1]
    fi.deliver(origin_babble(0), msg, 2, 9 * 10**6)  # out late: the next one at once
    assert rig.queued[-1][2] == 9 * 10**6
    times = [q[2] for q in rig.queued]
    fi.deliver(origin_babble(0), msg, 4, 9_500_000)  # next due 10 ms < stop 10.5 ms
    assert rig.queued[-1][2] == 10 * 10**6
    fi.deliver(origin_babble(0), msg, 5, 10_200_000)  # next due 11 ms >= stop: it stops
    assert len(rig.queued) == len(times) + 1
    assert rig.events[-1] == (pytest.approx(0.0102), "babbling node on ID 0x101 stops (4 frames delivered)", "INFO")
    assert fi.report()["babble_frames"] == {"0x101": 4} and fi.totals()["babble"] == 4


def test_babble_payloads():
    for payload, want in [("zeros", b"\x00" * 8), ("ones", b"\xff" * 8)]:
        rig = Rig(FaultConfig(babble=(Babble(dlc=8, payload=payload),)))
        rig.fi.begin_step(0)
        assert bytes(rig.queued[0][3][1].data) == want and rig.queued[0][0] == 0x100
    rig = Rig(FaultConfig(babble=(Babble(dlc=64),)))
    rig.fi.begin_step(0)
    data = bytes(rig.queued[0][3][1].data)
    assert len(data) == 64 and len(set(data)) > 16  # random bytes


def test_a_babbler_does_not_start_before_its_step_or_after_its_stop():
    rig = Rig(FaultConfig(babble=(Babble(start=0.0, stop=0.0),)))
    rig.fi.begin_step(0)
    assert rig.queued == []  # next (0) is not before stop (0)


# -- injected weight arrays ------------------------------------------------------------------------

def _received(rig, robot, frames):
    got = []
    rx = WeightReceiver([robot], SHAPE, catalog=rig.cat, on_array=lambda s, q, W: got.append((s, q, W)))
    for fr in frames:
        rx.feed(fr)
    return got, rx


def test_valid_foreign_arrays_every_period_with_their_own_sequence_numbers():
    rig = Rig(FaultConfig(foreign_weights=(ForeignWeights(robot=5, kind="valid", period=0.004, start=0.002,
                                                          stop=0.012),)))
    for k in range(10):
        rig.fi.begin_step(k)
    # steps 1, 3, 5 (start 2 ms, every 2 steps, stop 12 ms = step 6 excluded... step 5 < 6)
    fid = rig.cat.frame_id("weight", 4)
    assert {q[0] for q in rig.queued} == {fid} and all(q[3][0] == -2 for q in rig.queued)
    assert sorted({q[2] for q in rig.queued}) == [1 * DT_NS, 3 * DT_NS, 5 * DT_NS]
    assert rig.fi.injected_arrays == {"valid": 3, "stale": 0, "incomplete": 0, "corrupted": 0, "nonfinite": 0}
    assert rig.fi.injected_frames == len(rig.queued) == 3 * 5
    assert [x[:2] for x in rig.fi.injected_log] == [(4, 0x8000), (4, 0x8001), (4, 0x8002)]
    got, _ = _received(rig, 4, [q[3][1] for q in rig.queued])
    assert [(s, q) for s, q, _ in got] == [(4, 0x8000), (4, 0x8001), (4, 0x8002)]
    assert all(np.all(np.isfinite(W)) and W.shape == SHAPE for _, _, W in got)
    rep = rig.fi.report()
    assert rep["foreign_weight_arrays"] == {"valid": 3} and rep["foreign_weight_frames"] == 15
    assert rig.fi.totals()["injected"] == 15


@pytest.mark.parametrize("kind, reject", [("incomplete", None), ("corrupted", "checksum"), ("nonfinite", "nonfinite")])
def test_bad_foreign_arrays_are_never_accepted(kind, reject):
    n = 60  # arrays: the corrupted kind flips one of the 8 bits of a byte, each equally likely
    rig = Rig(FaultConfig(foreign_weights=(ForeignWeights(robot=2, kind=kind, period=0.002),)))
    for k in range(n):
        rig.fi.begin_step(k)
    frames = [q[3][1] for q in rig.queued]
    per = 2 if kind == "incomplete" else 5  # incomplete: the first half (5 // 2 = 2 frames)
    assert len(frames) == n * per and rig.fi.injected_arrays[kind] == n
    got, rx = _received(rig, 1, frames)
    assert got == []
    if kind == "nonfinite":
        assert rx.rejects["nonfinite"] == n
    if kind == "corrupted":  # mostly the CRC; a flip in the stream's descriptor is refused as its shape/format
        assert rx.rejects.total == n and rx.rejects["checksum"] > n // 2
    if kind == "corrupted":  # one payload bit flipped: the segment headers stay valid
        for fr in frames:
            assert rig.cat.decode_segment_header(fr.data) is not None


def test_stale_replays_need_a_captured_exchange():
    rig = Rig(FaultConfig(foreign_weights=(ForeignWeights(robot=2, kind="stale", period=0.002),)))
    rig.fi.begin_step(0)
    assert rig.queued == [] and rig.fi.injected_arrays["stale"] == 0  # nothing captured yet
    snd = WeightSender(1, SHAPE, "float16", catalog=rig.cat)
    snd._seq = 0x1234
    msgs = snd.encode(np.full(SHAPE, 0.25))
    assert snd.last.seq == 0x1234
    for m in msgs[:-1]:  # an incomplete exchange is not kept
        rig.fi.deliver(1, m, 0, 100)
    rig.fi.begin_step(1)
    assert rig.queued == []
    rig.fi.deliver(-2, msgs[-1], 1, 100)  # an injected frame is not captured
    rig.fi.begin_step(2)
    assert rig.queued == []
    rig.fi.deliver(1, msgs[-1], 2, 100)
    rig.fi.begin_step(3)
    replay = [q[3][1] for q in rig.queued]
    assert [bytes(m.data) for m in replay] == [bytes(m.data) for m in msgs]
    assert rig.fi.injected_log == [(1, snd.last.seq, "stale")] and rig.fi.injected_frames == 5


# -- checkpoints -----------------------------------------------------------------------------------

def test_state_round_trip_continues_identically():
    cfg = FaultConfig(loss=KindRates(sensor=0.3), bitflip=KindRates(weight=0.5), reorder=KindRates(command=0.5),
                      delay_random_steps=KindSteps(command=2), duplicate=KindRates(command=0.3),
                      silent=(Silence("plant:2", 0.0, 0.02),), babble=(Babble(rate_hz=500.0),),
                      foreign_weights=(ForeignWeights(robot=3, kind="valid", period=0.004),
                                       ForeignWeights(robot=1, kind="stale", period=0.004)))

    def drive(rig, k0, k1):
        snd = WeightSender(0, SHAPE, "float16", catalog=rig.cat)
        for k in range(k0, k1):
            rig.fi.begin_step(k)
            for r in range(3):
                rig.fi.send(r, rig.cmd(r, k), k * DT_NS + r)
                rig.fi.deliver(-1, rig.cat.encode_sensor(r, k, [0.0] * 9), k, k * DT_NS + 10)
            if k % 3 == 0:
                for m in snd.encode(np.full(SHAPE, k / 10.0)):
                    rig.fi.deliver(0, m, k, k * DT_NS + 20)
            rig.fi.end_step(k)
        return [(q[0], q[2], q[3][0], bytes(q[3][1].data)) for q in rig.queued]

    a = Rig(cfg)
    drive(a, 0, 7)
    assert a.fi.n_held and a.fi.injected_log  # mid-run: a reordered frame waits, arrays were injected
    st = a.fi.state()
    b = Rig(cfg)
    b.fi.load_state(st)
    assert b.offline_calls == [("plant", 1, True)] and b.fi.is_silent("plant", 1)
    a.queued.clear()
    ta, tb = drive(a, 7, 15), drive(b, 7, 15)
    assert ta == tb and len(ta) > 20
    assert a.offline_calls[-1] == b.offline_calls[-1] == ("plant", 1, False)  # back at 20 ms = step 10
    assert a.fi.report() == b.fi.report() and a.fi.totals() == b.fi.totals()
    assert a.fi.injected_log == b.fi.injected_log and a.fi.corrupted_weights == b.fi.corrupted_weights
    sa, sb = a.fi.state(), b.fi.state()
    assert all(np.array_equal(sa["F"][f], sb["F"][f]) for f in sa["F"])  # every array of the manipulator
    assert {k: v for k, v in sa.items() if k != "F"} == {k: v for k, v in sb.items() if k != "F"}


def test_max_time_means_never():
    rig = Rig(FaultConfig(loss=KindRates(command=1.0)))
    assert rig.fi.k_stop == 2**62 and rig.fi.k_start == 0 and MAX_TIME == 1e6
    k = 10**9  # about 23 days of 2 ms steps: still inside the window
    assert rig.fi.deliver(0, rig.cmd(0, 0), k, k * DT_NS) is None


def test_the_manipulator_takes_its_settings_by_keyword_only():
    with pytest.raises(TypeError):
        FaultManipulator(FaultConfig(), 15, DT, NAMES, Catalog(), SHAPE)


def test_fault_config_defaults_are_the_documented_ones():
    """scenarios/README.md, [faults]: every default (start 0, stop 1e6, command_timeout 0.02, ...)."""
    c = FaultConfig()
    assert (c.start, c.stop, c.command_timeout, c.sensor_wait, c.sensor_hold_steps, c.neighbour_timeout,
            c.weight_parity, c.reentry) == (0.0, 1e6, 0.02, 0.0, 5, 0.0, 0.0, "retime")
    assert (c.silent, c.babble, c.foreign_weights) == ((), (), ())
    b, f = Babble(), ForeignWeights()
    assert (b.id, b.rate_hz, b.start, b.stop, b.dlc, b.payload) == (0x100, 1000.0, 0.0, 1e6, 64, "random")
    assert (f.kind, f.period, f.start, f.stop) == ("valid", 1.0, 0.0, 1e6)


@pytest.mark.parametrize("name, where", [("loss", "deliver"), ("bitflip", "deliver"), ("duplicate", "send"),
                                         ("reorder", "send")])
def test_a_fault_of_probability_p_happens_iff_the_draw_is_below_p(name, where):
    """Draws are uniform on [0, 1): the fault happens for u < p (probability exactly p), not for u = p."""
    counter = {"loss": "lost", "bitflip": "corrupted", "duplicate": "duplicated", "reorder": "reordered"}[name]
    for u, hit in [(0.25, False), (0.2499999, True), (0.0, True), (0.9, False)]:
        rig = Rig(FaultConfig(**{name: KindRates(command=0.25)}))
        rig.fi.fix_draws(u)
        m = rig.cmd(0, 0)
        if where == "deliver":
            rig.fi.deliver(0, m, 0, 100)
        else:
            rig.fi.send(0, m, 100)
        assert rig.fi.counts[counter][1] == int(hit), (name, u)


def test_frame_origins_are_distinct_and_never_a_node():
    """The lockstep clock routes a delivered frame by its origin: nodes r >= 0, the plant side,
    injected arrays and every babbling node must each have their own (negative) origin."""
    from wmr_cosim.cosim.faults import ORIGIN_INJECT, ORIGIN_MASTER

    origins = [ORIGIN_MASTER, ORIGIN_INJECT] + [origin_babble(i) for i in range(8)]
    assert len(set(origins)) == len(origins) and max(origins) < 0


def test_two_babblers_each_get_their_frames_back():
    rig = Rig(FaultConfig(babble=(Babble(id=0x100, rate_hz=100.0), Babble(id=0x101, rate_hz=100.0))))
    rig.fi.begin_step(0)
    assert [(q[0], q[3][0]) for q in rig.queued] == [(0x100, origin_babble(0)), (0x101, origin_babble(1))]
    for fid, _, t, (origin, msg) in list(rig.queued):
        rig.fi.deliver(origin, msg, 0, t + 1000)
    assert rig.fi.babble_frames == [1, 1] and len(rig.queued) == 4  # each queued its next frame
    assert rig.fi.report()["babble_frames"] == {"0x100": 1, "0x101": 1}


def test_a_segment_index_beyond_its_count_does_not_complete_a_capture():
    rig = Rig(FaultConfig(foreign_weights=(ForeignWeights(robot=2, kind="stale", period=0.002),)))
    fid = rig.cat.frame_id("weight", 1)
    rig.fi.deliver(1, rig.cat.encode_segment(1, 7, 0, 2, bytes(59)), 0, 100)
    # index 2 of count 2 is not a segment of the exchange (the encoder refuses it: built by hand,
    # header = seq | index << 16 | count << 28, bus/wmr.dbc)
    bad = rig.cat.encode_segment(1, 7, 1, 2, bytes(59))
    bad.data = bytearray((7 | 2 << 16 | 2 << 28).to_bytes(5, "little") + bytes(59))
    assert rig.cat.decode_segment_header(bad.data)["index"] == 2
    rig.fi.deliver(1, bad, 0, 100)
    rig.fi.begin_step(0)
    assert rig.queued == [] and rig.fi.injected_arrays["stale"] == 0
    rig.fi.deliver(1, rig.cat.encode_segment(1, 7, 1, 2, bytes(59)), 0, 100)  # index 1 of 2: complete
    rig.fi.begin_step(1)
    assert {q[0] for q in rig.queued} == {fid} and rig.fi.injected_arrays["stale"] == 1


def test_a_corrupted_array_differs_from_the_valid_one_in_the_drawn_bit():
    """Draws fixed at 0.99: the last frame, the last payload byte, bit int(0.99 * 8) = 7."""
    rig = Rig(FaultConfig(foreign_weights=(ForeignWeights(robot=2, kind="corrupted", period=0.002),)))
    twin = np.random.Generator(np.random.PCG64())
    to_numpy(rig.fi.F.pcg, twin)  # the compiled stream's state
    W = twin.normal(0.0, 0.5, SHAPE)  # the array the injector draws first
    snd = WeightSender(1, SHAPE, "float16", catalog=rig.cat)
    snd._seq = 0x8000
    valid = [bytes(m.data) for m in snd.encode(W)]
    rig.fi.fix_draws(0.99)
    rig.fi.begin_step(0)
    got = [bytes(q[3][1].data) for q in rig.queued]
    assert got[:-1] == valid[:-1]
    hb = rig.cat.weight_layout.header_bytes
    i = hb + int(0.99 * (len(valid[-1]) - hb))
    want = bytearray(valid[-1])
    want[i] ^= 0x80
    assert got[-1] == bytes(want)


def test_the_compiled_manipulator_decides_as_the_python_twin():
    """One stream of frames (SYNC, sensor frames, commands, heartbeats, robot 2's weight arrays) for 300
    steps with every fault on: loss, bit flips, duplicates, reordering, fixed and random delays, a silent
    controller and a silent plant side, two babblers, every kind of injected array. The compiled
    manipulator queues and delivers exactly the frames the Python twin (`oracles.faults.FaultInjector`)
    does, at the same times, and reports the same counts, corrupted arrays, injected arrays and events."""
    kinds = ("valid", "stale", "incomplete", "corrupted", "nonfinite")
    cfg = FaultConfig(loss=KindRates(sensor=0.1, command=0.05, weight=0.1),
                      bitflip=KindRates(command=0.05, weight=0.05, heartbeat=0.2),
                      duplicate=KindRates(command=0.1, weight=0.05), reorder=KindRates(sync=0.05, command=0.1, weight=0.1),
                      delay_steps=KindSteps(heartbeat=1), delay_random_steps=KindSteps(sensor=2, weight=1),
                      silent=(Silence("controller:1", 0.1, 0.2), Silence("plant:3", 0.3, 0.35)),
                      babble=(Babble(id=0x100, rate_hz=2000.0, start=0.05, stop=0.25, dlc=16),
                              Babble(id=0x7F0, rate_hz=700.0, payload="zeros")),
                      foreign_weights=tuple(ForeignWeights(robot=2, kind=kd, period=0.05, start=0.01 * (i + 1))
                                            for i, kd in enumerate(kinds)), stop=0.55)
    cat = Catalog()
    snd = WeightSender(1, SHAPE, "float16", catalog=cat)
    rng = np.random.default_rng(11)
    steps = {}
    for k in range(300):
        t0 = k * DT_NS
        fr = [(-1, cat.encode_sync(k), t0)] + [(-1, cat.encode_sensor(r, k, [0.01 * k] * 9), t0 + 1000 * r)
                                               for r in range(3)]
        fr += [(r, cat.encode_command(r, k, 0.1 * r, -0.1 * r), t0 + 300_000 + 1000 * r) for r in range(3)]
        if k % 25 == 0:
            fr += [(r, cat.encode_heartbeat(r, k, 0), t0 + 400_000) for r in range(3)]
        if k % 10 == 3:
            fr += [(1, m, t0 + 500_000) for m in snd.encode(rng.normal(size=SHAPE))]
        steps[k] = fr
    a, b = Rig(cfg, seed=5), Rig(cfg, seed=5, impl=FaultInjector)
    ga, gb = drive_one_wire(a, steps.__getitem__, 300, DT_NS), drive_one_wire(b, steps.__getitem__, 300, DT_NS)
    assert ga == gb
    fa, fb = a.fi, b.fi
    assert fa.counts == fb.counts and fa.report() == fb.report() and fa.totals() == fb.totals()
    assert fa.corrupted_weights == fb.corrupted_weights and fa.injected_log == fb.injected_log
    assert [(round(t, 9), text, lv) for t, text, lv in a.events] == [(round(t, 9), text, lv) for t, text, lv in b.events]
    assert a.offline_calls == b.offline_calls
    # every fault happened (the comparison is not of two idle manipulators)
    rep = fa.report()
    assert all(rep[c] for c in ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced"))
    assert all(rep["babble_frames"].values()) and set(rep["foreign_weight_arrays"]) == set(kinds)
    assert rep["corrupted_weight_arrays"] > 0 and sum(o is None for *_, o in ga) > 50
