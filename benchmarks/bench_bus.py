"""Bus-layer benchmark: codecs (cantools vs the DBC-compiled fast path), the virtual bus,
the scheduler, and the weight transport (frames/bits per exchange per encoding). The scheduler
and the weight transport timed here are the Python ones (`tests/oracles/timing.py`,
`tests/oracles/weights.py`); benchmarks/bench_sched.py and bench_weights.py time the compiled
ones against them.

    .venv/bin/python benchmarks/bench_bus.py [--quick]

Figures are best-of-5 wall-clock on whatever machine runs it.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
import uuid
from pathlib import Path

import numpy as np

# the Python scheduler and weight transport (replaced by bus/compiled) are the tests' oracles now
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from oracles.timing import BusScheduler  # noqa: E402
from oracles.weights import WeightReceiver, WeightSender  # noqa: E402

from wmr_cosim.bus.catalog import SENSOR_FIELDS, Catalog  # noqa: E402
from wmr_cosim.bus.config import BusConfig  # noqa: E402
from wmr_cosim.bus.timing import frame_time  # noqa: E402
from wmr_cosim.bus.url import open_bus  # noqa: E402


def best_us(fn, n: int, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def smooth(rng, shape=(2160, 2), scale=3.0):
    t = np.linspace(0.0, 1.0, shape[0])
    W = np.zeros(shape)
    for c in range(shape[1]):
        for k in range(1, 8):
            W[:, c] += rng.normal() / k * np.sin(2 * np.pi * k * t + rng.uniform(0, 6))
    return scale * W


def bench_codecs(n: int) -> None:
    cat = Catalog()
    vals = [0.812345, -0.43, 1.2345678, 0.93, -0.31, 16.2, 19.1, 2.5, -1.75]
    sens = cat.message("sensor", 1)
    d = {**dict(zip(SENSOR_FIELDS, vals)), "step": 123456}
    msg = cat.encode_sensor(1, 123456, vals)
    data = bytes(msg.data)
    cmd = cat.message("command", 1)
    cmsg = cat.encode_command(1, 123456, 10.25, -3.5)
    cdata = bytes(cmsg.data)
    print("codecs [us per frame]                 cantools   fast path")
    rows = [
        ("sensor encode (32 B, 10 signals)", lambda: sens.encode(d), lambda: cat.encode_sensor(1, 123456, vals)),
        ("sensor decode", lambda: sens.decode(data), lambda: cat.decode(msg)),
        ("command encode (8 B, 3 signals)", lambda: cmd.encode({"u_R": 10.25, "u_L": -3.5, "step": 123456}),
         lambda: cat.encode_command(1, 123456, 10.25, -3.5)),
        ("command decode", lambda: cmd.decode(cdata), lambda: cat.decode(cmsg)),
    ]
    for name, ref, fast in rows:
        print(f"  {name:<36} {best_us(ref, n // 10):8.2f}   {best_us(fast, n):8.2f}")
    print("  (fast path times include building / checking the can.Message)")


def bench_virtual(n: int) -> None:
    url = f"virtual://bench{uuid.uuid4().hex[:6]}"
    a, b, c = open_bus(url), open_bus(url), open_bus(url)
    cat = Catalog()
    m64 = cat.encode_segment(0, 1, 0, 1, bytes(59))
    m32 = cat.encode_sensor(0, 1, [0.0] * 9)

    def one(m, rx):
        a.send(m)
        for r in rx:
            r.recv(0)

    print("virtual bus [us per frame, send + recv]")
    for name, m in (("32 B sensor", m32), ("64 B weight", m64)):
        print(f"  {name}, 1 receiver   {best_us(lambda: one(m, (b,)), n):8.2f}")
    c2 = [b, c]
    print(f"  64 B weight, 2 receivers {best_us(lambda: one(m64, c2), n):6.2f}")
    for bus in (a, b, c):
        bus.shutdown()


def bench_scheduler(steps: int) -> None:
    cat = Catalog()
    s = BusScheduler(2_000_000, 1_000_000, 5_000_000, kinds=cat.kind_map())
    frames = [(0x010, 4)] + [(0x020 + k, 8) for k in range(3)] + [(0x080 + k, 32) for k in range(3)]
    t0 = time.perf_counter()
    for k in range(steps):
        t = s.now_ns
        for fid, nb in frames:
            s.enqueue(fid, nb, t)
        if k % 50 == 0:  # a 29-frame weight exchange per robot every 0.1 s
            for r in range(3):
                for _ in range(29):
                    s.enqueue(0x400 + r, 64, t)
        s.advance()
    per = (time.perf_counter() - t0) / steps * 1e6
    st = s.stats()
    print(f"scheduler: {per:.1f} us per 2 ms step ({st['total'].frames / steps:.2f} frames/step, "
          f"{st['total'].load_pct:.1f} % modelled load, weight worst latency "
          f"{st['weight'].worst_latency_us / 1e3:.1f} ms)")
    # the mix of tests/test_bus_timing.py (which asserts only < 2 ms per step): 6 frames per step
    kinds = {0x010: "sync", 0x020: "command", 0x021: "command", 0x080: "sensor", 0x400: "weight", 0x401: "weight"}
    best = float("inf")
    for _ in range(5):
        s = BusScheduler(2_000_000, 1_000_000, 5_000_000, kinds=kinds)
        t0 = time.perf_counter()
        for k in range(5000):
            t = s.now_ns
            for fid, nb in ((0x010, 4), (0x020, 8), (0x021, 8), (0x080, 32), (0x400, 64), (0x401, 64)):
                s.enqueue(fid, nb, t)
            s.advance()
        best = min(best, (time.perf_counter() - t0) / 5000 * 1e6)
    print(f"scheduler, test mix (6 frames per 2 ms step, 5000 steps): best of 5 {best:.1f} us per step")


def bench_weights() -> None:
    rng = np.random.default_rng(0)
    W = smooth(rng)
    cfg = BusConfig()
    t64 = frame_time(64, cfg.nominal_bitrate, cfg.data_bitrate)
    print(f"weight exchange, 2160 x 2 smooth array (|W| <= {np.abs(W).max():.1f}); bus time at 1M/5M")
    print(f"  {'encoding':<34} {'frames':>6} {'bits':>8} {'ms bus':>7} {'enc ms':>7} {'dec ms':>7}  max |error|")
    for enc in ("float32", "float16", "delta"):
        s = WeightSender(0, W.shape, enc, threshold=cfg.weight_threshold, keyframe_every=cfg.weight_keyframe_every,
                         max_frames=cfg.weight_max_frames)
        r = WeightReceiver((0,), W.shape)
        t0 = time.perf_counter()
        msgs = s.encode(W)
        t1 = time.perf_counter()
        r.feed_many(msgs)
        t2 = time.perf_counter()
        err = np.abs(r.poll()[0].array - W).max()
        label = enc if enc != "delta" else "delta (first = float16 key-frame)"
        print(f"  {label:<34} {s.last.frames:>6} {s.last.bits:>8} {s.last.frames * t64 * 1e3:>7.2f} "
              f"{(t1 - t0) * 1e3:>7.2f} {(t2 - t1) * 1e3:>7.2f}  {err:.2e}")
        if enc == "delta":
            for label, upd in (("delta, local update (60 entries)", "local"), ("delta, 5 % of entries changed", "5pct"),
                               ("delta, all entries changed (capped)", "all")):
                W2 = W.copy()
                if upd == "local":
                    W2[1000:1030] += 0.01
                elif upd == "5pct":
                    W2.ravel()[rng.choice(W.size, W.size // 20, replace=False)] += 0.01
                else:
                    W2 += 0.01 * smooth(rng, scale=1.0)
                t0 = time.perf_counter()
                msgs = s.encode(W2)
                t1 = time.perf_counter()
                r.feed_many(msgs)
                t2 = time.perf_counter()
                err = np.abs(r.poll()[0].array - W2).max()
                print(f"  {label:<34} {s.last.frames:>6} {s.last.bits:>8} {s.last.frames * t64 * 1e3:>7.2f} "
                      f"{(t1 - t0) * 1e3:>7.2f} {(t2 - t1) * 1e3:>7.2f}  {err:.2e}  ({s.last.fmt}, "
                      f"{s.last.entries} entries{', truncated' if s.last.truncated else ''})")
                W = W2


def bench_learning(seconds: float) -> None:
    """A learning-like weight trajectory (W' = gamma Phi(X(t)) z^T on the paper's lattice)."""
    lo = np.array((-1.5, -2.0, 0.0, -1.5, -1.0, 0.0))
    hi = np.array((1.5, 2.0, 2.0, 1.5, 1.0, 2.0))
    C = np.array(list(itertools.product(*[np.linspace(a, b, k) for a, b, k in zip(lo, hi, (4, 5, 3, 4, 3, 3))])))
    dt, gamma = 0.002, 300.0

    def X_of(t):
        vx, vy, ax, ay = -0.8 * np.sin(t), np.cos(t), -0.8 * np.cos(t), -np.sin(t)
        v = np.hypot(vx, vy)
        return np.array([(ay * vx - ax * vy) / v**2, v, 0.5 + 0.3 * np.sin(2 * t), 0.3 * np.cos(2 * t),
                         0.1 * np.cos(t), 1.0 + 0.1 * np.sin(t)])

    steps = int(seconds / dt)
    Phi = np.exp(-((C[None, :, :] - np.array([X_of(k * dt) for k in range(steps)])[:, None, :]) ** 2).sum(-1) / 1.96)
    print(f"learning-like trajectory ({seconds:g} s, gamma = 300, |z3| 0.2 -> 2 mm): what a neighbour holds")
    print(f"  {'scheme':<30} {'frames/exch':>11} {'frames/s':>9} {'held error mean':>16} {'max':>8}")
    cfg = BusConfig()
    for enc, period, cap in (("float16", 0.3, 0), ("float16", 0.1, 0), ("delta", 0.1, cfg.weight_max_frames),
                             ("delta", 0.1, 24)):
        s = WeightSender(0, (2160, 2), enc, threshold=cfg.weight_threshold, keyframe_every=10, max_frames=cap)
        W = np.zeros((2160, 2))
        every = int(round(period / dt))
        fr, err, mir = [], [], None
        for k in range(steps):
            t = k * dt
            z = (0.2 * np.exp(-t / 3) + 0.002) * np.array([np.sin(3 * t), np.cos(2 * t)])
            W += dt * gamma * np.outer(Phi[k], z)
            if mir is not None and t >= seconds / 2:
                err.append(np.abs(W - mir).max())
            if k % every == 0:
                s.encode(W)
                mir = s.mirror
                if t >= seconds / 2:
                    fr.append(s.last.frames)
        label = f"{enc} every {period:g} s" + (f", cap {cap}" if enc == "delta" else "")
        print(f"  {label:<30} {np.mean(fr):>11.1f} {np.mean(fr) / period:>9.0f} {np.mean(err):>16.4f} "
              f"{np.max(err):>8.4f}")
    print("  (second half of the run; errors are max |W - held copy| over all 4320 entries)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    n = 2000 if a.quick else 20000
    bench_codecs(n)
    print()
    bench_virtual(n // 4)
    print()
    bench_scheduler(5000 if a.quick else 50000)
    print()
    bench_weights()
    print()
    bench_learning(6.0 if a.quick else 30.0)


if __name__ == "__main__":
    main()
