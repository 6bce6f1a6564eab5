"""Weight transport: the compiled sender/receiver (`bus.compiled.weights`, `bus.compiled.fec`)
against the Python classes they replaced (`tests/oracles/weights.py`, `tests/oracles/fec.py`),
in one run.

    .venv/bin/python benchmarks/bench_weights.py [--quick]

Per exchange of a 2160 x 2 array: encode (float16 key-frame, float32, delta of a local update,
delta capped at 16 frames), feed of the whole array (every frame of the exchange into a receiver
that accepts it), parity (25 %) and a rebuild of 10 % lost frames; plain and with SecOC (8-byte
MAC). "compiled" is called once per exchange (encode) or runs the frame loop in compiled code
(feed); "per frame" calls the compiled feed once per frame from Python. Best of 5, wall clock,
µs; the first call of each compiled function (compilation, or loading numba's cache) is not
timed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

# the Python classes (replaced by bus/compiled) are the tests' oracles now
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from oracles.fec import ErasureDecoder, parity_frames  # noqa: E402
from oracles.weights import WeightReceiver, WeightSender  # noqa: E402

from wmr_cosim.bus.catalog import Catalog  # noqa: E402
from wmr_cosim.bus.compiled.fec import FT_PARITY, fec_parity, fec_take, make_fec, parity_count  # noqa: E402
from wmr_cosim.bus.compiled.frames import frames_clear, make_frames, to_messages  # noqa: E402
from wmr_cosim.bus.compiled.weights import (  # noqa: E402
    make_outcomes, make_receiver, make_sender, make_weight_mac, receiver_feed, receiver_feed_frames, sender_encode,
)
from wmr_cosim.bus.secoc import SecOC  # noqa: E402

SHAPE = (2160, 2)
CAT = Catalog()
BENCH_KEY = bytes(range(32))  # a fixed benchmark key


def best_us(fn, n: int, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


@njit(cache=True, nogil=True)
def _feed_fec(D, R, cfg, F, a, b, O, K):
    for i in range(a, b):
        if F.dlen[i] == 0:
            continue  # lost
        k = fec_take(D, cfg, 0, F.data[i], np.int64(F.dlen[i]))
        if k != FT_PARITY:
            receiver_feed(R, cfg, 0, F.data[i], np.int64(F.dlen[i]), O, K)
        for j in range(D.nout[0]):
            receiver_feed(R, cfg, 0, D.out[j], cfg.length, O, K)


def _arrays(rng, kind: str, n: int) -> list[np.ndarray]:
    """n arrays, each one exchange after the other: key-frames (new arrays) or small local updates."""
    W = rng.normal(size=SHAPE)
    out = []
    for k in range(n):
        if kind == "local":
            W = W.copy()
            i = (37 * k) % (SHAPE[0] - 40)
            W[i:i + 30] += 0.01  # 60 entries: a 5-frame delta (pairs)
        elif kind == "broad":
            W = W + 0.01 * rng.normal(size=SHAPE)  # everything changes: capped at max_frames
        else:
            W = rng.normal(size=SHAPE)
        out.append(W)
    return out


def bench_encode(n: int, sec) -> None:
    rng = np.random.default_rng(1)
    K = make_weight_mac(sec)
    cases = [("float16 key-frame", "float16", {}, "new"), ("float32", "float32", {}, "new"),
             ("delta, 60 entries", "delta", {"keyframe_every": 10**9}, "local"),
             ("delta capped at 16 frames", "delta", {"keyframe_every": 10**9, "max_frames": 16}, "broad")]
    print(f"encode [us per exchange] {'SecOC' if sec else 'plain':>5}      Python   compiled   ratio   frames")
    for label, enc, kw, kind in cases:
        Ws = _arrays(rng, kind, n + 1)
        py = WeightSender(1, SHAPE, enc, catalog=CAT, secoc=sec, **kw)
        cfg, S = make_sender(1, SHAPE, enc, catalog=CAT, secoc=sec, **kw)
        F = make_frames(400)
        py.encode(Ws[0])
        sender_encode(S, cfg, Ws[0], F, 0, K)  # compile / load, and the first (key-frame) exchange
        it = iter(range(10**9))

        def p():
            py.encode(Ws[1 + next(it) % n])

        it2 = iter(range(10**9))

        def c():
            F.n[0] = 0
            sender_encode(S, cfg, Ws[1 + next(it2) % n], F, 0, K)

        tp, tc = best_us(p, n), best_us(c, n)
        print(f"  {label:<36} {tp:9.1f} {tc:10.1f} {tp / tc:7.1f}x {int(S.v[8]):7d}")


def _exchanges(enc: str, kind: str, n: int, sec, **kw):
    """The frames of n exchanges (compiled sender; identical to Python's) as messages and a Frames buffer."""
    rng = np.random.default_rng(2)
    cfg, S = make_sender(1, SHAPE, enc, catalog=CAT, secoc=sec, **kw)
    K = make_weight_mac(sec)
    F = make_frames(400 * (n + 1))
    bounds = [0]
    for W in _arrays(rng, kind, n + 1):
        sender_encode(S, cfg, W, F, 0, K)
        bounds.append(int(F.n[0]))
    return F, bounds


def bench_feed(n: int, sec) -> None:
    mode = "SecOC" if sec else "plain"
    print(f"feed of a whole array [us per array] {mode:>5}  Python   compiled  per frame   ratio")
    K = make_weight_mac(sec)
    for label, enc, kind, kw in (("float16 key-frame (147 frames)", "float16", "new", {}),
                                 ("float32 (294 frames)", "float32", "new", {}),
                                 ("delta, 60 entries (5 frames)", "delta", "local", {"keyframe_every": 10**9})):
        F, bounds = _exchanges(enc, kind, 3 * n, sec, **kw)
        msgs = to_messages(F)
        groups = [msgs[a:b] for a, b in zip(bounds, bounds[1:])]
        py = WeightReceiver((1,), SHAPE, catalog=CAT, secoc=sec)
        cfg, R = make_receiver((1,), SHAPE, catalog=CAT, secoc=sec)
        O = make_outcomes(4)
        py.feed_many(groups[0])
        receiver_feed_frames(R, cfg, F, bounds[0], bounds[1], O, K)
        receiver_feed(R, cfg, 0, F.data[0], 64, O, K)  # (a duplicate: loads the per-frame entry)
        ip, ic, ipf = iter(range(1, 10**9)), iter(range(1, 10**9)), iter(range(1, 10**9))

        def p():
            py.feed_many(groups[next(ip)])

        def c():
            k = next(ic)
            O.n[0] = 0
            receiver_feed_frames(R, cfg, F, bounds[k], bounds[k + 1], O, K)

        def pf():
            k = next(ipf)
            O.n[0] = 0
            for i in range(bounds[k], bounds[k + 1]):
                receiver_feed(R, cfg, 0, F.data[i], 64, O, K)

        tp = best_us(p, n, repeat=1)
        tc = best_us(c, n, repeat=1)
        cfg, R = make_receiver((1,), SHAPE, catalog=CAT, secoc=sec)  # a fresh one for the per-frame run
        receiver_feed_frames(R, cfg, F, bounds[0], bounds[1], O, K)
        tpf = best_us(pf, n, repeat=1)
        assert py.arrays_in == R.counts[1] == n + 1, (py.arrays_in, R.counts[1])
        print(f"  {label:<36} {tp:9.1f} {tc:10.1f} {tpf:10.1f} {tp / tc:7.1f}x")


def bench_parity(n: int) -> None:
    print("parity 25 % of a float16 key-frame (147 + 37 frames) [us]      Python   compiled   ratio")
    F, bounds = _exchanges("float16", "new", n, None)
    msgs = to_messages(F)
    data = msgs[bounds[0]:bounds[1]]
    cfg, _ = make_sender(1, SHAPE, "float16", catalog=CAT)
    p = parity_count(147, 0.25)
    G = make_frames(147 + p)
    G.n[0] = 147
    G.data[:147] = F.data[:147]
    G.fid[:147] = F.fid[:147]
    fec_parity(G, 0, 147, p, cfg)

    def c():
        G.n[0] = 147
        fec_parity(G, 0, 147, p, cfg)

    tp = best_us(lambda: parity_frames(data, 0.25, CAT.weight_layout), max(1, n // 4))
    tc = best_us(c, n)
    print(f"  {'parity frames':<57} {tp:9.1f} {tc:10.1f} {tp / tc:7.1f}x")
    # decode with 10 % of the data frames lost (15 rebuilt per array), parity after the data
    rng = np.random.default_rng(3)
    ex = []
    G = make_frames((147 + p) * (n + 1))
    for k in range(n + 1):
        a, b = bounds[k], bounds[k + 1]
        part = make_frames(147 + p)
        part.data[:147] = F.data[a:b]
        part.fid[:147] = F.fid[a:b]
        part.dlen[:147] = 64
        part.n[0] = 147
        fec_parity(part, 0, 147, p, cfg)
        lost = rng.choice(147, 15, replace=False)
        part.dlen[lost] = 0
        i0 = int(G.n[0])
        G.data[i0:i0 + 147 + p] = part.data
        G.dlen[i0:i0 + 147 + p] = part.dlen
        G.fid[i0:i0 + 147 + p] = part.fid
        G.n[0] = i0 + 147 + p
        ex.append((i0, i0 + 147 + p, [m for m, d in zip(to_messages(part), part.dlen) if d]))
    py = WeightReceiver((1,), SHAPE, catalog=CAT)
    dec = ErasureDecoder(CAT, (1,), py.feed)
    rcfg, R = make_receiver((1,), SHAPE, catalog=CAT)
    D = make_fec(rcfg)
    O = make_outcomes(4)
    K = make_weight_mac(None)
    for m in ex[0][2]:
        dec.feed(1, m)
    _feed_fec(D, R, rcfg, G, ex[0][0], ex[0][1], O, K)
    ip, ic = iter(range(1, 10**9)), iter(range(1, 10**9))

    def pd():
        for m in ex[next(ip)][2]:
            dec.feed(1, m)

    def cd():
        a, b, _ = ex[next(ic)]
        O.n[0] = 0
        _feed_fec(D, R, rcfg, G, a, b, O, K)

    tp = best_us(pd, n, repeat=1)
    tc = best_us(cd, n, repeat=1)
    assert py.arrays_in == R.counts[1] == n + 1 and dec.rebuilt_frames == D.counts[1] == 15 * (n + 1)
    print(f"  {'feed of an array with 15 of 147 frames lost (rebuilt)':<57} {tp:9.1f} {tc:10.1f} {tp / tc:7.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    a = ap.parse_args()
    n = 8 if a.quick else 40
    sec = SecOC(BENCH_KEY, 8)
    for s in (None, sec):
        bench_encode(n, s)
    for s in (None, sec):
        bench_feed(n, s)
    bench_parity(n)
    frames_clear(make_frames(1))


if __name__ == "__main__":
    main()
