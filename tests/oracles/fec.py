"""The Python erasure code: `parity_frames`, `ErasureDecoder`, the twins of `bus.compiled.fec`
(the code: `bus.fec`'s module docstring)."""
from __future__ import annotations

import can
import numpy as np

from wmr_cosim.bus.fec import INV, MAX_SEGMENTS, MUL, _header, parity_count

__all__ = ["parity_frames", "ErasureDecoder", "parity_count"]

_CAUCHY: dict[tuple[int, int], np.ndarray] = {}


def _cauchy(p: int, n: int) -> np.ndarray:
    """(p, n) matrix 1 / (x_j ^ y_i), x_j = 255 - j, y_i = i."""
    key = (p, n)
    c = _CAUCHY.get(key)
    if c is None:
        x = (255 - np.arange(p))[:, None]
        y = np.arange(n)[None, :]
        c = INV[x ^ y]
        _CAUCHY[key] = c
    return c


def _gf_matvec(C: np.ndarray, D: np.ndarray) -> np.ndarray:
    """XOR-sum over i of C[j, i] * D[i, :] (GF(2^8)); C (p, n), D (n, L) uint8 -> (p, L)."""
    return np.bitwise_xor.reduce(MUL[C[:, :, None], D[None, :, :]], axis=1)


def _gf_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve A X = B over GF(2^8) (A square, invertible) by Gauss-Jordan elimination."""
    A = A.copy()
    B = B.copy()
    m = A.shape[0]
    for c in range(m):
        piv = c + int(np.flatnonzero(A[c:, c])[0])  # Cauchy sub-matrices are invertible
        if piv != c:
            A[[c, piv]] = A[[piv, c]]
            B[[c, piv]] = B[[piv, c]]
        inv = INV[A[c, c]]
        A[c] = MUL[inv, A[c]]
        B[c] = MUL[inv, B[c]]
        f = A[:, c].copy()
        f[c] = 0
        rows = np.flatnonzero(f)
        if rows.size:
            A[rows] ^= MUL[f[rows, None], A[c][None, :]]
            B[rows] ^= MUL[f[rows, None], B[c][None, :]]
    return B


def parity_frames(frames: list[can.Message], ratio: float, layout) -> list[can.Message]:
    """Parity frames for the data frames of one exchange (``layout``: the catalog's WeightLayout)."""
    n = len(frames)
    p = parity_count(n, ratio)
    if p == 0:
        return []
    hb = layout.header_bytes
    first = frames[0]
    h = int.from_bytes(bytes(first.data[:hb]), "little")
    seq = (h >> layout.seq[0]) & layout.seq[1]
    D = np.frombuffer(b"".join(bytes(m.data[hb:]) for m in frames), dtype=np.uint8).reshape(n, -1)
    P = _gf_matvec(_cauchy(p, n), D)
    return [can.Message(timestamp=first.timestamp, arbitration_id=first.arbitration_id, is_extended_id=False,
                        is_fd=True, bitrate_switch=first.bitrate_switch,
                        data=_header(layout, seq, n + j, n) + P[j].tobytes())
            for j in range(p)]


class _Group:
    __slots__ = ("seq", "count", "data", "parity", "done")

    def __init__(self, seq: int, count: int) -> None:
        self.seq, self.count = seq, count
        self.data: dict[int, bytes] = {}
        self.parity: dict[int, bytes] = {}
        self.done = False


class ErasureDecoder:
    """Sits in front of a WeightReceiver: forwards data frames, rebuilds lost ones from parity.

    ``feed(sender, msg)`` returns True if the frame was a WSEG frame of a known sender
    (data or parity). Data frames go to ``forward(msg)`` at once (so a loss-free exchange
    completes exactly as without the code); when a parity frame makes n segments
    available, the missing data segments are rebuilt and forwarded.
    """

    def __init__(self, catalog, senders, forward) -> None:
        self.catalog = catalog
        self.layout = catalog.weight_layout
        self.forward = forward
        self._groups: dict[int, _Group | None] = {int(s): None for s in senders}
        self.parity_in = 0  # parity frames received
        self.rebuilt_frames = 0
        self.rebuilt_arrays = 0  # exchanges completed with rebuilt segments
        self.unused_parity = 0  # parity frames of exchanges that were already complete

    def feed(self, sender: int, msg: can.Message) -> bool:
        if sender not in self._groups:
            self.forward(msg)
            return False
        data = msg.data
        wl = self.layout
        if len(data) != wl.length:
            self.forward(msg)  # the receiver counts it
            return False
        hdr = self.catalog.decode_segment_header(data)
        if hdr is None:
            self.forward(msg)
            return False
        seq, index, count = hdr["seq"], hdr["index"], hdr["count"]
        g = self._groups[sender]
        if g is None or g.seq != seq or g.count != count:
            g = self._groups[sender] = _Group(seq, count)
        if index < count:
            g.data.setdefault(index, hdr["payload"])
            self.forward(msg)
            if g.parity and not g.done and len(g.data) < count <= len(g.data) + len(g.parity):
                self._rebuild(sender, g, msg)  # parity came first (reordered frames)
            return True
        self.parity_in += 1
        j = index - count
        if count + j >= MAX_SEGMENTS:
            return True  # not a parity index this code produces
        if g.done or len(g.data) >= count:
            self.unused_parity += 1
            return True
        g.parity.setdefault(j, hdr["payload"])
        if len(g.data) + len(g.parity) >= count:
            self._rebuild(sender, g, msg)
        return True

    def _rebuild(self, sender: int, g: _Group, like: can.Message) -> None:
        g.done = True
        n = g.count
        missing = [i for i in range(n) if i not in g.data]
        m = len(missing)
        rows = sorted(g.parity)[:m]
        have = sorted(g.data)
        L = self.layout.payload_bytes
        P = np.frombuffer(b"".join(g.parity[j] for j in rows), dtype=np.uint8).reshape(m, L)
        C = _cauchy(max(rows) + 1, n)[rows]
        if have:
            D = np.frombuffer(b"".join(g.data[i] for i in have), dtype=np.uint8).reshape(len(have), L)
            P = P ^ _gf_matvec(C[:, have], D)
        X = _gf_solve(C[:, missing], P)
        self.rebuilt_arrays += 1
        self.rebuilt_frames += m
        for row, i in enumerate(missing):
            payload = X[row].tobytes()
            g.data[i] = payload
            self.forward(can.Message(timestamp=like.timestamp, arbitration_id=like.arbitration_id,
                                     is_extended_id=False, is_fd=True, bitrate_switch=like.bitrate_switch,
                                     data=_header(self.layout, g.seq, i, n) + payload))

    # -- checkpoints --------------------------------------------------------------------
    def state(self) -> dict:
        groups = {}
        for s, g in self._groups.items():
            if g is None:
                groups[str(s)] = None
            else:
                groups[str(s)] = {"seq": g.seq, "count": g.count, "done": g.done,
                                  "data": {str(i): b for i, b in g.data.items()},
                                  "parity": {str(j): b for j, b in g.parity.items()}}
        return {"groups": groups, "parity_in": self.parity_in, "rebuilt_frames": self.rebuilt_frames,
                "rebuilt_arrays": self.rebuilt_arrays, "unused_parity": self.unused_parity}

    def load_state(self, st: dict) -> None:
        for s, gd in st["groups"].items():
            if gd is None:
                self._groups[int(s)] = None
                continue
            g = _Group(int(gd["seq"]), int(gd["count"]))
            g.done = bool(gd["done"])
            g.data = {int(i): bytes(b) for i, b in gd["data"].items()}
            g.parity = {int(j): bytes(b) for j, b in gd["parity"].items()}
            self._groups[int(s)] = g
        for k in ("parity_in", "rebuilt_frames", "rebuilt_arrays", "unused_parity"):
            setattr(self, k, int(st[k]))
