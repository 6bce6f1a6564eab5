"""Test harness: the Python weight transport (`bus.weights`, `bus.fec`) and its compiled twin
(`bus.compiled.weights`, `bus.compiled.fec`) driven with the same inputs and compared bit for bit
after every call: frames (ID, flags, bytes, time), per-frame results, outcomes, reject counters,
mirrors, delivered arrays and every evolving number of the states.
"""
from __future__ import annotations

import can
import numpy as np

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.compiled.fec import (
    F_PARITY_IN, F_REBUILT_ARRAYS, F_REBUILT_FRAMES, F_UNUSED_PARITY, FT_FORWARD, FT_PARITY, G_COUNT, G_DONE, G_SEQ,
    fec_parity, fec_take, make_fec, parity_count,
)
from wmr_cosim.bus.compiled.frames import FL_BRS, FL_EXT, FL_FD, flags_of, frames_append, make_frames
from wmr_cosim.bus.compiled.weights import (
    E_OK, S_EXCHANGES, S_FORCE_KEY, S_FRESH, S_HAS_MIRROR, S_SEQ, last_stats, make_outcomes, make_receiver,
    make_sender, make_weight_mac, outcome_rows, peer_slots, receiver_feed, receiver_feed_frames, rejects_dict,
    sender_encode,
)
from wmr_cosim.bus.compiled.weights_rx import (
    C_ARRAYS_IN, C_FRAMES_IN, PV_ASM_COUNT, PV_ASM_SEQ, PV_DONE_SEQ, PV_FRESH, PV_HAVE, PV_LATEST_SEQ,
    PV_MIRROR_SEQ, PV_PENDING,
)
from oracles.fec import ErasureDecoder, parity_frames
from wmr_cosim.bus.secoc import SecOC
from oracles.weights import WeightReceiver, WeightSender

CAT = Catalog()
SHAPE = (2160, 2)
TEST_KEY = bytes(range(7, 7 + 32))  # a fixed test key: never a real one


def secoc(on: bool, mac_bytes: int = 8) -> SecOC | None:
    return SecOC(TEST_KEY, mac_bytes) if on else None


def _none(v) -> int:
    return -1 if v is None else int(v)


class SenderTwin:
    """WeightSender and the compiled sender with the same arguments."""

    def __init__(self, robot: int, encoding: str, shape=SHAPE, *, sec=None, capacity: int = 600, **kw) -> None:
        self.py = WeightSender(robot, shape, encoding, catalog=CAT, secoc=sec, **kw)
        self.cfg, self.S = make_sender(robot, shape, encoding, catalog=CAT, secoc=sec, **kw)
        self.K = make_weight_mac(sec)
        self.F = make_frames(capacity)
        self.robot = robot

    def encode(self, W, t: float = 0.0, parity: float = 0.0):
        """Both encode W; asserts identical results; the Python frames (data + parity), or the
        compiled status code where Python raised ValueError."""
        try:
            msgs = self.py.encode(W, t)
            err = None
        except ValueError as exc:
            msgs, err = None, exc
        F = self.F
        F.n[0] = 0
        st = sender_encode(self.S, self.cfg, np.ascontiguousarray(W, np.float64), F, round(t * 1e9), self.K)
        self.check_state()
        if err is not None:
            assert st != E_OK and F.n[0] == 0, (st, err)
            return st
        assert st == E_OK, st
        n = int(F.n[0])
        if parity > 0:
            par = parity_frames(msgs, parity, CAT.weight_layout)
            p = parity_count(n, parity)
            assert fec_parity(F, 0, n, p, self.cfg) == p == len(par)
            msgs = msgs + par
        assert_frames_equal(F, msgs, origin=self.robot, t_ns=round(t * 1e9))
        return msgs

    def check_state(self) -> None:
        st = self.py.state()
        v = self.S.v
        assert (v[S_SEQ], v[S_EXCHANGES], bool(v[S_FORCE_KEY]), v[S_FRESH]) == \
            (st["seq"], st["exchanges"], st["force_key"], st["fresh"])
        assert bool(v[S_HAS_MIRROR]) == (st["mirror"] is not None)
        if st["mirror"] is not None:
            assert np.array_equal(self.S.mirror.view(np.int64), st["mirror"].ravel().view(np.int64))
        assert last_stats(self.S) == self.py.last


def assert_frames_equal(F, msgs, *, origin=None, t_ns=None) -> None:
    assert int(F.n[0]) == len(msgs)
    for i, m in enumerate(msgs):
        assert F.fid[i] == m.arbitration_id and F.dlen[i] == len(m.data) == 64
        assert F.flags[i] == (FL_FD if m.is_fd else 0) | (FL_BRS if m.bitrate_switch else 0) \
            | (FL_EXT if m.is_extended_id else 0)
        assert F.data[i].tobytes() == bytes(m.data), i
        if origin is not None:
            assert F.origin[i] == origin and F.t[i] == t_ns


class RxTwin:
    """WeightReceiver (behind an ErasureDecoder if fec) and the compiled receiver (and decoder)."""

    def __init__(self, senders, shape=SHAPE, *, sec=None, stale_window: int = 16, fec: bool = False,
                 batch: bool = False) -> None:
        self.senders = tuple(senders)
        self.py = WeightReceiver(senders, shape, catalog=CAT, stale_window=stale_window, secoc=sec)
        self.outs: list = []
        self.py.on_outcome = lambda *a: self.outs.append(a)
        self.cfg, self.R = make_receiver(senders, shape, catalog=CAT, stale_window=stale_window, secoc=sec)
        self.O = make_outcomes(4096)
        self.K = make_weight_mac(sec)
        self.slots = peer_slots(self.cfg)
        self.dec = ErasureDecoder(CAT, senders, self.py.feed) if fec else None
        self.D = make_fec(self.cfg) if fec else None
        self.buf = np.zeros(64, np.uint8)
        self.results: list = []  # (Python result, compiled code) per WSEG frame
        self.accepted = 0
        # batch: a second compiled receiver fed whole lists through receiver_feed_frames (feed_all only)
        self.batch = make_receiver(senders, shape, catalog=CAT, stale_window=stale_window, secoc=sec)[1] \
            if batch else None
        self.O2 = make_outcomes(4096)

    def feed(self, msg: can.Message) -> None:
        kind = CAT.kind_of(msg.arbitration_id)
        wseg = (kind is not None and kind[0] == "weight" and not msg.is_extended_id and not msg.is_remote_frame
                and not msg.is_error_frame)
        data = bytes(msg.data)
        if self.dec is None:
            r_py = self.py.feed(msg)
        elif wseg:
            r_py = self.dec.feed(kind[1], msg)
        else:
            r_py = self.py.feed(msg)
        if not wseg:  # the caller's filter: the compiled receiver sees WSEG frames only
            assert r_py is False
            return
        assert len(data) <= 64
        self.buf[:] = 0
        self.buf[:len(data)] = np.frombuffer(data, np.uint8)
        slot = self.slots.get(msg.arbitration_id, -1)
        if self.D is None:
            code = receiver_feed(self.R, self.cfg, slot, self.buf, len(data), self.O, self.K)
            assert (code > 0) == r_py, (code, r_py)
        else:  # the caller's loop of bus.compiled.fec's docstring
            code = fec_take(self.D, self.cfg, slot, self.buf, len(data))
            assert (code != FT_FORWARD) == r_py, (code, r_py)
            if code != FT_PARITY:
                receiver_feed(self.R, self.cfg, slot, self.buf, len(data), self.O, self.K)
            for i in range(int(self.D.nout[0])):
                receiver_feed(self.R, self.cfg, slot, self.D.out[i], self.cfg.length, self.O, self.K)
        self.results.append((r_py, code))
        assert outcome_rows(self.O) == self.outs

    def feed_all(self, msgs) -> None:
        before = sum(1 for r, _ in self.results if r)
        for m in msgs:
            self.feed(m)
        if self.batch is not None and msgs:
            F = make_frames(len(msgs))
            for m in msgs:  # all flags kept (from_messages would cut nothing: no frame exceeds 64 bytes)
                frames_append(F, m.arbitration_id, flags_of(m), len(m.data), np.frombuffer(bytes(m.data), np.uint8)
                              if len(m.data) else np.zeros(1, np.uint8), 0, 0, 0)
            taken = receiver_feed_frames(self.batch, self.cfg, F, 0, len(msgs), self.O2, self.K)
            assert taken == sum(1 for r, _ in self.results if r) - before
            for k in self.R._fields:
                if k not in ("cand", "head", "mac"):
                    assert np.array_equal(getattr(self.batch, k), getattr(self.R, k)), k
            assert np.array_equal(self.O2.rows[:self.O2.n[0]], self.O.rows[:self.O.n[0]])
            self.batch.pv[:, PV_PENDING] = 0  # (check() takes R's)
        self.check()

    def check(self) -> None:
        """Every evolving number of the two receivers (and decoders) is the same."""
        py, R = self.py, self.R
        assert rejects_dict(R) == py.rejects.as_dict()
        assert (R.counts[C_FRAMES_IN], R.counts[C_ARRAYS_IN]) == (py.frames_in, py.arrays_in)
        st = py.state()
        got = py.poll()
        assert sorted(self.senders[p] for p in range(len(self.senders)) if R.pv[p, PV_PENDING]) == \
            [d.sender for d in got]
        R.pv[:, PV_PENDING] = 0  # taken, as poll
        self.accepted += len(got)
        for p, s in enumerate(self.senders):
            pd, pv = st["peers"][str(s)], R.pv[p]
            assert (pv[PV_ASM_SEQ], pv[PV_ASM_COUNT], pv[PV_DONE_SEQ], pv[PV_MIRROR_SEQ], pv[PV_FRESH]) == \
                (_none(pd["asm_seq"]), pd["asm_count"], _none(pd["done_seq"]), _none(pd["mirror_seq"]), pd["fresh"])
            if pd["asm_seq"] is not None:
                c = pd["asm_count"]
                assert pv[PV_HAVE] == pd["have"] and [bool(x) for x in R.have[p, :c]] == pd["seg_set"]
                for i in range(c):
                    if pd["seg_set"][i]:
                        assert R.segs[p, i].tobytes() == pd["segs"][i]
            if pd["mirror"] is not None:
                assert np.array_equal(R.mirror[p].view(np.int64), pd["mirror"].ravel().view(np.int64))
            lt = pd["latest"]
            assert pv[PV_LATEST_SEQ] == (-1 if lt is None else lt["seq"])
            if lt is not None:
                assert np.array_equal(R.latest[p].view(np.int64), lt["array"].ravel().view(np.int64))
        if self.D is not None:
            self.check_fec()

    def check_fec(self) -> None:
        st, D = self.dec.state(), self.D
        assert [st["parity_in"], st["rebuilt_frames"], st["rebuilt_arrays"], st["unused_parity"]] == \
            [D.counts[F_PARITY_IN], D.counts[F_REBUILT_FRAMES], D.counts[F_REBUILT_ARRAYS], D.counts[F_UNUSED_PARITY]]
        for p, s in enumerate(self.senders):
            gd, g = st["groups"][str(s)], D.gv[p]
            if gd is None:
                assert g[G_SEQ] == -1
                continue
            assert (g[G_SEQ], g[G_COUNT], bool(g[G_DONE])) == (gd["seq"], gd["count"], gd["done"])
            assert sorted(int(i) for i in gd["data"]) == [int(i) for i in np.flatnonzero(D.dmask[p, :gd["count"]])]
            pj = sorted(int(j) for j in gd["parity"])
            assert pj == [int(j) for j in np.flatnonzero(D.pmask[p])]
            for j in pj:
                assert D.ppay[p, j].tobytes() == gd["parity"][str(j)]


def frame(fid: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_fd=True, is_extended_id=False, **kw)
