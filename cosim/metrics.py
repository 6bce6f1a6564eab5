"""metrics.json of a run: per-robot tracking, approximation and effort figures, per-run bus figures.

Per robot (the "last 10 %" is the final tenth of the run's duration, from the trace):
    pos_rms_m            RMS distance to the reference point, last 10 %
    z_rms                RMS of z1, z2, z3_1, z3_2, last 10 %
    z_max_ratio          max over the whole run (every control step) of |z| / l_e
    constraint_violations  control steps at which an error had reached its barrier
    f_err_rms, f_rms     RMS of f - f^ and of f per channel, last 10 %
    w_norm               |W_hat[:, j]| per channel at the end
    u_peak_V, i_peak_A   peak |voltage| applied and |current| over the run
Per run: consensus_spread (max_ij |W_i - W_j| / mean_i |W_i| at the end), bus (load %,
frames by kind, weight exchanges, rejected frames, worst latency), wall_s, rtf, and
faults (`Cosimulation.fault_report`): injected faults by kind ("injected": lost,
corrupted, delayed, duplicated, reordered, silenced frames, babble frames, foreign
weight arrays), the plant bridge's reactions ("plant": deadline misses, safe stops,
zero-voltage steps, stale / duplicate / future / foreign commands), each controller's
("controllers": sensor holds and timeouts, neighbour drops and rejoins, weight arrays
accepted and rejected by reason, parity-rebuilt arrays), weight frames of non-neighbours,
and the events (time, level, text; the first 1000).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _rms(a: np.ndarray, axis=0) -> np.ndarray:
    return np.sqrt(np.nanmean(a * a, axis=axis))


def consensus_spread(Ws: list[np.ndarray]) -> float:
    if len(Ws) < 2:
        return 0.0
    mean_norm = float(np.mean([np.linalg.norm(W) for W in Ws]))
    worst = max(float(np.linalg.norm(Ws[i] - Ws[j])) for i in range(len(Ws)) for j in range(i + 1, len(Ws)))
    return worst / mean_norm if mean_norm > 0 else 0.0


def _clean(x: Any) -> Any:
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def robot_metrics(trace, r: int, *, z_max: np.ndarray, violations: int, W: np.ndarray,
                  u_peak: float, i_peak: float, duration: float) -> dict:
    tr = trace.truncated()
    t = tr.t
    sel = t >= t[-1] - 0.1 * duration if len(t) else slice(0, 0)
    dx = tr.x[r, sel] - tr.xd[r, sel]
    dy = tr.y[r, sel] - tr.yd[r, sel]
    pos = float(np.sqrt(np.nanmean(dx * dx + dy * dy))) if np.any(sel) else math.nan
    f = tr.f[r, sel]
    fe = f - tr.fhat[r, sel]
    return {
        "pos_rms_m": pos,
        "z_rms": _rms(tr.z[r, sel]),
        "z_max_ratio": z_max,
        "constraint_violations": int(violations),
        "f_err_rms": _rms(fe),
        "f_rms": _rms(f),
        "w_norm": np.sqrt((W * W).sum(axis=0)),
        "u_peak_V": float(u_peak),
        "i_peak_A": float(i_peak),
    }


def bus_metrics(sched, nodes, bridge_counters, master_rejects: dict) -> dict:
    stats = sched.stats()
    rejected: dict[str, int] = dict(master_rejects)
    for n in nodes:
        for k, v in n.rejects().items():
            rejected[k] = rejected.get(k, 0) + v
    return {
        "load_pct": stats["total"].load_pct,
        "frames": {k: s.frames for k, s in stats.items()},
        "load_pct_by_kind": {k: s.load_pct for k, s in stats.items()},
        "worst_latency_us": {k: s.worst_latency_us for k, s in stats.items()},
        "worst_latency_steps": {k: s.worst_latency_steps for k, s in stats.items()},
        "weight_exchanges": int(sum(n.counts["weight_exchanges"] for n in nodes)),
        "weight_arrays_accepted": int(sum(n.counts["weight_arrays_accepted"] for n in nodes)),
        "rejected_frames": rejected,
        "rejected_total": int(sum(rejected.values())),
        "max_backlog_frames": int(sched.max_backlog),
        "deadline_misses": int(bridge_counters.deadline_misses),
        "stale_commands": int(bridge_counters.stale_commands),
    }


def cosim_metrics(sim) -> dict:
    """Metrics of a finished (or interrupted) Cosimulation."""
    sc = sim.sc
    duration = sim.k * sim.dt
    robots = {}
    for r, node in enumerate(sim.nodes):
        robots[sc.robots[r].name] = robot_metrics(
            sim.trace, r, z_max=node.z_max, violations=node.counts["barrier_violations"], W=node.ctrl.W,
            u_peak=sim.u_peak[r], i_peak=sim.i_peak[r], duration=duration)
    out = {
        "scenario": sc.run.name,
        "scenario_sha256": sc.sha256(),
        "learning": sc.run.learning,
        "freeze_beta": bool(sc.controller.freeze_beta),
        "duration_s": duration,
        "dt_s": sim.dt,
        "steps": sim.k,
        "robots": robots,
        "consensus_spread": consensus_spread([n.ctrl.W for n in sim.nodes]),
        "bus": bus_metrics(sim.sched, sim.nodes, sim.counters, sim.cat.rejects.as_dict()),
        "wall_s": sim.wall_s,
        "rtf": duration / sim.wall_s if sim.wall_s > 0 else None,
    }
    report = getattr(sim, "fault_report", None)
    if report is not None:
        out["faults"] = report()
    return _clean(out)


def write_json_atomic(path: str | Path, data: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_clean(data), fh, indent=2, sort_keys=False)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
