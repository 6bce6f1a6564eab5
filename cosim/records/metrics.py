"""metrics.json of a run: per-robot tracking, approximation and effort figures, per-run bus figures.

Per robot (the "last 10 %" is the final tenth of the run's duration, from the trace):
    pos_rms_m            RMS distance to the reference point, last 10 %
    z_rms                RMS of z1, z2, z3_1, z3_2, last 10 %
    z_max_ratio          max over the whole run (every control step) of |z| / l_e
    constraint_violations  control steps at which an error had reached its barrier
    f_err_rms, f_rms     RMS of f - f^ and of f per channel, last 10 %
    w_norm               |W_hat[:, j]| per channel at the end
    u_cmd_peak_V         peak |voltage| commanded (what the plant bridge applied to the FMU inputs)
    u_applied_peak_V     peak |voltage| at the motors: the command clipped to the plant's u_max
    i_peak_A             peak |current| over the run
    commands_applied     steps for which a valid command for that step reached the plant
    commanded            false if no valid command ever reached the plant: a failed run
Per run: failures (one line per robot that never got a command; the CLI exits 1),
consensus_spread (max_ij |W_i - W_j| / mean_i |W_i| at the end), bus (load %,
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

import math
from typing import Any

import numpy as np


def _rms(a: np.ndarray, axis=0) -> np.ndarray:
    """RMS ignoring NaN (samples without telemetry); NaN, without a warning, where nothing is left."""
    a = np.asarray(a, dtype=float)
    ok = ~np.isnan(a)
    n = ok.sum(axis=axis)
    s = np.where(ok, a * a, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(n > 0, s / np.maximum(n, 1), np.nan))


def consensus_spread(Ws: list[np.ndarray]) -> float:
    if len(Ws) < 2:
        return 0.0
    mean_norm = float(np.mean([np.linalg.norm(W) for W in Ws]))
    worst = max(float(np.linalg.norm(Ws[i] - Ws[j])) for i in range(len(Ws)) for j in range(i + 1, len(Ws)))
    return worst / mean_norm if mean_norm > 0 else 0.0


def clean_json(x: Any) -> Any:
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): clean_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean_json(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def robot_metrics(trace, r: int, *, z_max: np.ndarray, violations: int, W: np.ndarray,
                  u_peak: float, i_peak: float, duration: float, u_applied_peak: float | None = None,
                  commands_applied: int | None = None) -> dict:
    """One robot's figures; `u_peak` is the commanded peak, `u_applied_peak` (default: the same)
    the peak after the plant's supply limit; `commands_applied` None: not known on this side."""
    tr = trace.truncated()
    t = tr.t
    sel = t >= t[-1] - 0.1 * duration if len(t) else slice(0, 0)
    dx = tr.x[r, sel] - tr.xd[r, sel]
    dy = tr.y[r, sel] - tr.yd[r, sel]
    d2 = dx * dx + dy * dy
    pos = float(np.sqrt(np.nanmean(d2))) if np.any(~np.isnan(d2)) else math.nan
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
        "u_cmd_peak_V": float(u_peak),
        "u_applied_peak_V": float(u_peak if u_applied_peak is None else u_applied_peak),
        "i_peak_A": float(i_peak),
        "commands_applied": None if commands_applied is None else int(commands_applied),
        "commanded": None if commands_applied is None else bool(commands_applied > 0),
    }


def bus_metrics(sched, bridge, rejected: dict, *, weight_exchanges: int, weight_arrays_accepted,
                frames: dict | None = None) -> dict:
    """The "bus" section: load and latency from the scheduler's statistics (the modelled bus, or
    in real time the frames seen, modelled), `frames` by kind (default: the scheduler's counts)."""
    stats = sched.stats()
    total = stats.get("total")
    return {
        "load_pct": total.load_pct if total is not None else 0.0,
        "frames": {k: s.frames for k, s in stats.items()} if frames is None else frames,
        "load_pct_by_kind": {k: s.load_pct for k, s in stats.items()},
        "worst_latency_us": {k: s.worst_latency_us for k, s in stats.items()},
        "worst_latency_steps": {k: s.worst_latency_steps for k, s in stats.items()},
        "weight_exchanges": int(weight_exchanges),
        "weight_arrays_accepted": weight_arrays_accepted,
        "rejected_frames": rejected,
        "rejected_total": int(sum(rejected.values())),
        "max_backlog_frames": int(sched.max_backlog),
        "deadline_misses": int(bridge.deadline_misses),
        "stale_commands": int(bridge.stale_commands),
    } | _per_bus(sched)


def _per_bus(sched) -> dict:
    """Several buses (bus.topology): each bus's own figures, and `load_pct` is the busiest bus's
    (the mean over the buses is `load_pct_mean`)."""
    per_bus = getattr(sched, "per_bus", None)
    if per_bus is None:
        return {}
    buses = per_bus()
    total = sched.stats().get("total")
    return {"buses": buses, "load_pct": max(b["load_pct"] for b in buses.values()),
            "load_pct_mean": total.load_pct if total is not None else 0.0}


def node_rejects(catalog_rejects: dict, nodes) -> dict:
    """Frames rejected by the plant side's catalog plus every node's."""
    rejected: dict[str, int] = dict(catalog_rejects)
    for n in nodes:
        for k, v in n.rejects().items():
            rejected[k] = rejected.get(k, 0) + v
    return rejected


def run_metrics(sc, *, steps: int, dt: float, robots: dict, consensus, bus: dict, wall_s: float,
                faults: dict | None = None, realtime: dict | None = None) -> dict:
    """metrics.json of a run, one layout for both clocks ("mode" and "realtime" only in real time)."""
    duration = steps * dt
    out = {
        "scenario": sc.run.name,
        "scenario_sha256": sc.sha256(),
        "learning": sc.run.learning,
        "freeze_beta": bool(sc.controller.freeze_beta),
    }
    if realtime is not None:
        out["mode"] = "realtime"
    out.update({
        "duration_s": duration,
        "dt_s": dt,
        "steps": steps,
        "robots": robots,
        "consensus_spread": consensus,
        "bus": bus,
    })
    out["failures"] = [f"{name}: never received a valid command" for name, rb in robots.items()
                       if rb.get("commanded") is False]
    if realtime is not None:
        out["realtime"] = realtime
    out["wall_s"] = wall_s
    out["rtf"] = (realtime or {}).get("rtf") if realtime is not None else (duration / wall_s if wall_s > 0 else None)
    if faults is not None:
        out["faults"] = faults
    return clean_json(out)
