"""Statistics of the compiled bus model (bus/compiled/sched.py) as the Python models report them.

`stats_dict` gives the `KindStats` of the one-wire scheduler's statistics (scheduler mode, or one wire's) or of
`BusNetwork.stats()` (network mode), computed from `S.stats` (`bus.timing.kind_stats`); `per_bus_dict` is the per-wire table.
"""
from __future__ import annotations

import math
from typing import Sequence

from ..timing import KindStats, kind_stats
from .sched import C_K, CF_NETWORK, CF_NWIRES, CF_STEP, W_MAX_BACKLOG, Sched

__all__ = ["stats_dict", "per_bus_dict"]


def _wire_stats(S: Sched, kind_names: Sequence[str], w: int) -> dict[str, KindStats]:
    """The statistics of wire w (`bus.timing.kind_stats`)."""
    elapsed = int(S.ctr[C_K]) * int(S.cfg[CF_STEP]) * 1e-9
    res: dict[str, KindStats] = {}
    tot = [0, 0, 0, 0, 0, 0]
    for i, name in enumerate(kind_names):
        f, b, busy, ls, lm, lst = (int(v) for v in S.stats[w, i])
        if f == 0:
            continue
        res[name] = kind_stats(f, b, busy, ls, lm, lst, elapsed)
        tot = [tot[0] + f, tot[1] + b, tot[2] + busy, tot[3] + ls, max(tot[4], lm), max(tot[5], lst)]
    res["total"] = kind_stats(*tot, elapsed)
    return res


def stats_dict(S: Sched, kind_names: Sequence[str], wire: int | None = None) -> dict[str, KindStats]:
    """The KindStats of `BusScheduler.stats()` (scheduler mode, or one wire's with `wire`) or of
    `BusNetwork.stats()` (network mode)."""
    if wire is not None or not S.cfg[CF_NETWORK]:
        return _wire_stats(S, kind_names, 0 if wire is None else wire)
    per = [_wire_stats(S, kind_names, w) for w in range(int(S.cfg[CF_NWIRES]))]
    out: dict[str, KindStats] = {}
    n_w = len(per)
    elapsed = int(S.ctr[C_K]) * int(S.cfg[CF_STEP]) * 1e-9
    for name in list(kind_names) + ["total"]:
        rows = [p[name] for p in per if name in p]
        if not rows:
            continue
        frames = sum(r.frames for r in rows)
        busy = sum(r.busy_s for r in rows)
        out[name] = KindStats(
            frames=frames, bits=sum(r.bits for r in rows), busy_s=busy,
            frames_per_s=frames / elapsed if elapsed else math.nan,
            load_pct=100.0 * busy / elapsed / n_w if elapsed else math.nan,
            mean_latency_us=(sum(r.mean_latency_us * r.frames for r in rows) / frames) if frames else math.nan,
            worst_latency_us=max(r.worst_latency_us for r in rows),
            worst_latency_steps=max(r.worst_latency_steps for r in rows))
    return out


def per_bus_dict(S: Sched, names: Sequence[str], kind_names: Sequence[str]) -> dict[str, dict]:
    """`BusNetwork.per_bus()`: each wire's load, frames, worst latencies and backlog."""
    out = {}
    for w, name in enumerate(names):
        st = _wire_stats(S, kind_names, w)
        tot = st["total"]
        out[name] = {"load_pct": tot.load_pct, "frames": {k: s.frames for k, s in st.items()},
                     "worst_latency_us": {k: s.worst_latency_us for k, s in st.items()},
                     "max_backlog_frames": int(S.wires[w, W_MAX_BACKLOG])}
    return out
