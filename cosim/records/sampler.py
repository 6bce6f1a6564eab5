"""Sampling a run into its trace: one observer for both clocks.

The engine calls `sample(k, y, u)` every step (a sample is taken every `record_every`
steps), `track_voltages(u)` before and `track_currents(y)` after the plants' doStep.
What a sample holds:

* pose of every robot (FMU outputs), its reference point (`trajectories[r]`, delayed by
  the node's re-entry delay when a node says so), voltages applied, currents;
* with in-process controller nodes: z, |z|/l_e, f^, beta^, the NN input X (kept for the
  offline approximation check, `X`), the true f (evaluation oracle, from the plant's
  parameters; never seen by a controller), the weight norms, and every `snap_every`
  steps a snapshot of all weights; without nodes (the real-time plant side: telemetry
  stays in the controller processes) those series stay NaN. At a step whose laws raised
  `BarrierViolation` (the node commands 0 V) z and |z|/l_e are that step's errors, so a
  crossing shows (ratio >= 1; NaN for the errors past the one at its barrier, which the laws
  did not reach), while f^, X and so the true f are those of the last step the laws completed
  (beta^ and the weights a violation leaves unchanged);
* the bus load of the window since the last sample (`sched.busy_ns`);
* with injected faults: the cumulative fault counters (`fault_totals()`), for the
  recording's /extra/<name> series;
* with the modelled bus (`sched`, lockstep): per record window and frame kind (ID range),
  the frame rate, the latency (queued -> end of transmission) p50 / p90 / max, the
  arbitration delay (queued -> start of transmission) p90 / max, the backlog (frames
  queued at the sample), and every NN-weight array as an exchange (sender, frames, time
  on the bus, from its first segment queued to its last delivered); `BusSeries`, fed by
  the scheduler's `observer` hook. The recording shows them in its "Bus" tab;
* events as text logs (`TextLog`, built when the run ends): every NN-weight exchange with
  what each receiver made of it (`exchange_log`, from the nodes' `weight_sent` /
  `weight_recv` logs) and its cumulative counts, and the plant bridge's deadline misses as
  episodes (`DeadlineLog`, fed by the bridge's `on_miss` hook: misses of one robot at most
  `DEADLINE_MERGE_S` apart form one row, a row spans at most `DEADLINE_SPAN_S`, so a long
  outage is one row a second, and at most `DEADLINE_MAX_ROWS` rows are kept).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from wmr_cosim.controller.oracle import true_f_scalar
from wmr_cosim.controller.telemetry import (
    TEL_BETA,
    TEL_DXV1,
    TEL_DXV2,
    TEL_FHAT,
    TEL_RATIO,
    TEL_X,
    TEL_X4,
    TEL_X5,
    TEL_XI1,
    TEL_XI2,
    TEL_XV1,
    TEL_XV2,
    TEL_Z,
)
from wmr_cosim.plant_fmus import OUTPUT_NAMES
from wmr_cosim.timebase import period_steps

from .trace import Trace

__all__ = ["Sampler", "FAULT_SERIES", "BusSeries", "TextLog", "DeadlineLog", "exchange_log"]

_X, _Y, _TH, _V, _W, _WR, _WL, _IR, _IL = range(9)
assert OUTPUT_NAMES == ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")

FAULT_SERIES = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced", "babble", "injected",
                "deadline_misses", "zero_voltage_steps", "sensor_holds", "sensor_timeout_steps",
                "weight_rejects", "neighbour_drops")


DEADLINE_MERGE_S = 0.05  # misses of one robot at most this far apart: one deadline row
DEADLINE_SPAN_S = 1.0  # a row covers at most this much simulated time (a long outage: a row a second)
DEADLINE_MAX_ROWS = 10_000  # rows kept; later episodes are counted in the last row's text


class TextLog(NamedTuple):
    """Text events for the recording (a Rerun TextLog entity): times [s], texts, levels."""
    t: np.ndarray
    texts: list
    levels: list


@functools.cache
def _n_bus_kinds() -> int:
    """Frame kinds of the bus statistics (the catalog's kinds and "other", as `BusScheduler`)."""
    from wmr_cosim.bus.catalog import Catalog

    return len(set(Catalog().kind_map().values())) + 1


class BusSeries:
    """Bus statistics per record window, from every delivery the scheduler reports.

    The scheduler's observer is `self.frames.append` (one tuple a frame, no Python call);
    `close_window` goes through the window's frames once per sample and sorts each kind's
    few latencies."""

    STATS = ("frames_per_s", "lat_p50_ns", "lat_p90_ns", "lat_max_ns", "arb_p90_ns", "arb_max_ns")

    def __init__(self, kind_names, n_rec: int, robot_names):
        self.kinds = list(kind_names)
        K = len(self.kinds)
        self.weight_kind = self.kinds.index("weight") if "weight" in self.kinds else -1
        self.names = list(robot_names)
        # float32: frames/s, and ns (whole numbers, exact below 16.7 ms); `series` gives us in float64
        self.stats = np.full((n_rec, K, len(self.STATS)), np.nan, dtype=np.float32)
        self.backlog = np.full(n_rec, np.nan, dtype=np.float32)
        self.frames: list[tuple] = []  # (kind index, id, t_enqueue, t_start, t_done, item) since the last drain
        self.on_frame = self.frames.append
        self.lat: list[list[int]] = [[] for _ in range(K)]
        self.arb: list[list[int]] = [[] for _ in range(K)]
        self.w_first: dict[int, int] = {}  # sender -> queued time of the current array's first segment [ns]
        self.exchanges: list[list[int]] = []  # [sender, seq, frames, t_first_queued, t_last_done] (ns)

    def _drain(self) -> None:
        lat, arb, wk = self.lat, self.arb, self.weight_kind
        for i, fid, t, start, done, item in self.frames:
            lat[i].append(done - t)
            arb[i].append(start - t)
            if i == wk:
                self._weight_frame(fid, t, done, item)
        self.frames.clear()

    def _weight_frame(self, fid: int, t: int, done: int, item) -> None:
        msg = item[1] if isinstance(item, tuple) and len(item) == 2 else item  # lockstep: (origin, msg)
        data = getattr(msg, "data", None)
        if data is None or len(data) < 5:
            return
        h = int.from_bytes(bytes(data[:5]), "little")  # seq:16 | index:12 | count:12 (bus.weights)
        index, count = (h >> 16) & 0xFFF, (h >> 28) & 0xFFF
        sender = fid & 0x1F
        if index == 0 or sender not in self.w_first:
            self.w_first[sender] = t
        if index == count - 1:
            self.exchanges.append([sender, h & 0xFFFF, count, self.w_first.pop(sender), done])

    def close_window(self, j: int, window_s: float, backlog: int) -> None:
        self._drain()
        row = self.stats[j]
        for i, (lat, arb) in enumerate(zip(self.lat, self.arb)):
            n = len(lat)
            if not n:
                row[i, 0] = 0.0
                continue
            lat.sort()
            arb.sort()
            p90 = min(n - 1, -(-9 * n // 10) - 1)  # nearest rank
            row[i] = (n / window_s, lat[(n - 1) // 2], lat[p90], lat[-1], arb[p90], arb[-1])  # ns
            lat.clear()
            arb.clear()
        self.backlog[j] = backlog

    def series(self, t: np.ndarray, n: int) -> dict[str, tuple]:
        """Recording series: "bus/<quantity>/<kind>" -> (t, values, series names) (see recorder)."""
        out: dict[str, tuple] = {}
        st = self.stats[:n].astype(np.float64)
        st[:, :, 1:] *= 1e-3  # ns -> us
        for i, kind in enumerate(self.kinds):
            if not np.nansum(st[:, i, 0]):
                continue  # no frame of this kind in the run
            out[f"bus/rate/{kind}"] = (t, st[:, i, 0], f"{kind} frames/s")
            out[f"bus/latency/{kind}"] = (t, st[:, i, 1:4], [f"{kind} latency p50 [us]", f"{kind} latency p90 [us]",
                                                               f"{kind} latency max [us]"])
            out[f"bus/arbitration/{kind}"] = (t, st[:, i, 4:6], [f"{kind} arbitration delay p90 [us]",
                                                                 f"{kind} arbitration delay max [us]"])
        out["bus/backlog"] = (t, self.backlog[:n].astype(np.float64), "frames queued at the sample")
        if self.exchanges:
            ex = np.asarray(self.exchanges, dtype=np.int64)
            for sender in sorted(set(ex[:, 0].tolist())):
                e = ex[ex[:, 0] == sender]
                name = self.names[sender] if sender < len(self.names) else f"node {sender}"
                out[f"bus/weight_exchange/{name}"] = (
                    e[:, 4] * 1e-9, np.stack([e[:, 2], (e[:, 4] - e[:, 3]) * 1e-6], axis=1).astype(float),
                    [f"{name} weight array: frames", f"{name} weight array: queued -> delivered [ms]"])
        return out

    def state(self, n: int) -> dict:
        self._drain()
        return {"stats": self.stats[:n].copy(), "backlog": self.backlog[:n].copy(), "lat": [list(v) for v in self.lat],
                "arb": [list(v) for v in self.arb], "w_first": [[k, v] for k, v in self.w_first.items()],
                "exchanges": [list(e) for e in self.exchanges]}

    def load_state(self, st: dict, n: int) -> None:
        self.stats[:n] = st["stats"]
        self.backlog[:n] = st["backlog"]
        self.frames.clear()
        self.lat = [[int(x) for x in v] for v in st["lat"]]
        self.arb = [[int(x) for x in v] for v in st["arb"]]
        self.w_first = {int(k): int(v) for k, v in st["w_first"]}
        self.exchanges = [[int(x) for x in e] for e in st["exchanges"]]


class DeadlineLog:
    """The plant bridge's deadline misses as episodes (`on_miss(r, k, safe)`, the bridge's hook):
    [robot, first step, last step, misses, first step at 0 V (safe stop) or -1]."""

    def __init__(self, names, dt: float):
        self.names = list(names)
        self.dt = dt
        self.merge = max(1, period_steps(DEADLINE_MERGE_S, dt))
        self.span = max(1, period_steps(DEADLINE_SPAN_S, dt))
        self.open: dict[int, list[int]] = {}
        self.rows: list[list[int]] = []
        self.dropped = [0, 0, 0]  # episodes, misses not kept (beyond DEADLINE_MAX_ROWS), their last step

    def on_miss(self, r: int, k: int, safe: bool) -> None:
        ep = self.open.get(r)
        if ep is not None and (k - ep[2] > self.merge or k - ep[1] >= self.span):
            self._close(r)
            ep = None
        if ep is None:
            self.open[r] = [r, k, k, 1, k if safe else -1]
            return
        ep[2] = k
        ep[3] += 1
        if safe and ep[4] < 0:
            ep[4] = k

    def _close(self, r: int) -> None:
        ep = self.open.pop(r)
        if len(self.rows) < DEADLINE_MAX_ROWS:
            self.rows.append(ep)
        else:
            self.dropped[0] += 1
            self.dropped[1] += ep[3]
            self.dropped[2] = max(self.dropped[2], ep[2])

    def episodes(self) -> list[list[int]]:
        """Every episode so far (the open ones included), by first step."""
        return sorted(self.rows + [list(ep) for ep in self.open.values()], key=lambda e: (e[1], e[0]))

    def text_log(self) -> TextLog:
        dt, rows = self.dt, self.episodes()
        texts, levels = [], []
        for r, k0, k1, n, ks in rows:
            name = self.names[r] if r < len(self.names) else f"robot {r + 1}"
            what = "1 deadline miss" if n == 1 else f"{n} deadline misses"
            span = f"step {k0} ({k0 * dt:.3f} s)" if k0 == k1 else f"steps {k0}-{k1} ({k0 * dt:.3f}-{k1 * dt:.3f} s)"
            if ks < 0:
                how = "last command held"
            elif ks == k0:
                how = "0 V (safe stop) throughout"
            else:
                how = f"last command held, then 0 V (safe stop) from step {ks}"
            texts.append(f"{name}: {what} in {span}: {how}")
            levels.append("WARN" if ks < 0 else "ERROR")
        if self.dropped[0]:
            texts.append(f"{self.dropped[0]} later deadline-miss episodes ({self.dropped[1]} misses) not listed "
                         f"(more than {DEADLINE_MAX_ROWS} rows)")
            levels.append("WARN")
        t = [e[1] * dt for e in rows] + ([self.dropped[2] * dt] if self.dropped[0] else [])
        return TextLog(np.asarray(t, dtype=float), texts, levels)

    def state(self) -> dict:
        return {"open": [list(ep) for ep in self.open.values()], "rows": [list(e) for e in self.rows],
                "dropped": list(self.dropped)}

    def load_state(self, st: dict) -> None:
        self.open = {int(ep[0]): [int(v) for v in ep] for ep in st["open"]}
        self.rows = [[int(v) for v in e] for e in st["rows"]]
        self.dropped = [int(v) for v in st["dropped"]]


def _format_label(fmt, encoding: str) -> str:
    if fmt in ("float16", "float32"):
        return f"key-frame ({fmt})" if encoding == "delta" else f"full array ({fmt})"
    return f"delta ({fmt.split('-', 1)[-1]})" if fmt.startswith("delta") else str(fmt)


def exchange_log(nodes, names, dt: float, t: np.ndarray) -> tuple[TextLog, tuple]:
    """Every weight exchange as a text row, and cumulative counts at the sample times `t`.

    A row is one array: the sender's exchange (at its step: key-frame or delta, frames, parity
    frames) with each receiver's decision ("accepted", "refused" by the controller, or the
    receiver's reject reason), or, for an array no node sent (injected, foreign, a replay
    of another seq), what the receivers made of it, at the step they decided. Receivers that
    decided nothing (frames lost, the run ended first) are listed as such."""
    names = list(names)

    def nm(r: int) -> str:
        return names[r] if 0 <= r < len(names) else f"robot {r + 1}"

    listeners = {r: [i for i, n in enumerate(nodes) if n.receiver is not None and r in n.receiver.senders]
                 for r in range(len(nodes))}
    ev = []
    for r, n in enumerate(nodes):
        ev.extend((e[0], 0, r, e) for e in n.weight_sent)
        ev.extend((e[0], 1, r, e) for e in n.weight_recv)
    ev.sort(key=lambda x: (x[0], x[1], x[2]))
    rows: list[dict] = []
    by_key: dict[tuple[int, int], dict] = {}
    sent_t = ([], [])  # key-frame / full, delta: steps
    dec_t = ([], [])  # accepted, not accepted: steps
    for k, what, r, e in ev:
        if what == 0:
            _, seq, fmt, frames, parity, trunc = e
            row = {"k": k, "sender": r, "seq": seq, "fmt": fmt, "frames": frames, "parity": parity, "trunc": trunc,
                   "out": {}, "enc": nodes[r].sender.encoding if nodes[r].sender is not None else ""}
            sent_t[0 if fmt in ("float16", "float32") else 1].append(k)
            by_key[(r, seq)] = row
            rows.append(row)
            continue
        _, sender, seq, frames, outcome = e
        row = by_key.get((sender, seq))
        if row is None or r in row["out"]:
            row = {"k": k, "sender": sender, "seq": seq, "fmt": None, "frames": frames, "out": {}}
            by_key[(sender, seq)] = row
            rows.append(row)
        row["out"][r] = outcome
        dec_t[0 if outcome == "accepted" else 1].append(k)
    rows.sort(key=lambda x: x["k"])
    texts, levels, times = [], [], []
    for row in rows:
        s = row["sender"]
        if row["fmt"] is not None:
            head = f"{nm(s)} sends seq {row['seq']}: {_format_label(row['fmt'], row['enc'])}, {row['frames']} frames"
            if row["parity"]:
                head += f" ({row['parity']} parity)"
            if row["trunc"]:
                head += " (capped at weight_max_frames)"
            who = listeners.get(s, [])
        else:
            head = f"{nm(s)}'s ID, seq {row['seq']}, {row['frames']} frames, not sent by {nm(s)} (injected or foreign)"
            who = []
        who = who + [r for r in row["out"] if r not in who]
        parts = []
        for r in who:
            o = row["out"].get(r)
            parts.append(f"{nm(r)} {o}" if o in ("accepted", "refused") else
                         f"{nm(r)} no complete array" if o is None else f"{nm(r)} rejected ({o})")
        ok = bool(who) and all(row["out"].get(r) == "accepted" for r in who)
        texts.append(head + (": " + ", ".join(parts) if parts else ": no receiver"))
        levels.append("INFO" if ok or (not who and row["fmt"] is not None) else "WARN")
        times.append(row["k"] * dt)
    cum = np.stack([np.searchsorted(np.sort(np.asarray(x, dtype=float) * dt), t + 0.5 * dt, side="left")
                    for x in (*sent_t, *dec_t)], axis=1).astype(float)
    counts = (t, cum, ["key-frames (full arrays) sent", "deltas sent", "arrays accepted (all receivers)",
                       "arrays not accepted (all receivers)"])
    return TextLog(np.asarray(times, dtype=float), texts, levels), counts


class Sampler:
    def __init__(self, sc, *, trajectories, nodes=(), sched=None, fault_totals=None, n_weights: int = 0,
                 mode: str | None = None, bridge=None):
        run = sc.run
        self.dt = run.dt
        self.R = R = sc.n_robots
        self.trajs = list(trajectories)
        self.nodes = list(nodes)
        self._column_norms = None
        if self.nodes:  # (numba's code: loaded only where nodes run in this process)
            from wmr_cosim.controller.fast import column_norms
            self._column_norms = column_norms
        self.sched = sched
        self.plant_params = [rb.plant for rb in sc.robots]
        self.record_every = run.record_every
        n_rec, self.snap_every, n_snap = self._sizes(sc, bool(self.nodes))
        if not self.nodes:
            n_weights = 0
        meta = {"scenario": run.name, "sha256": sc.sha256()}
        if mode is not None:
            meta["mode"] = mode
        self.trace = Trace.allocate(sc.names, n_rec, n_weights, n_snap, l_e=sc.controller.l_e, meta=meta)
        self.X = np.full((R, n_rec, 6), np.nan)  # NN inputs at the samples (offline approximation)
        self.fault_totals = fault_totals
        self.fault_rec = np.zeros((n_rec, len(FAULT_SERIES))) if fault_totals is not None else None
        self.u_peak = np.zeros(R)  # commanded
        self.u_applied_peak = np.zeros(R)  # after each plant's supply limit u_max (0 = none)
        self.u_limit = np.array([rb.plant.u_max if rb.plant.u_max > 0 else np.inf for rb in sc.robots])
        self.i_peak = np.zeros(R)
        self.busy_prev = 0.0
        self.bus = None
        if sched is not None and hasattr(sched, "observer"):
            self.bus = BusSeries(sched.kind_names, n_rec, sc.names)
            sched.observer = self.bus.on_frame
        self.deadlines = None
        if bridge is not None:
            self.deadlines = DeadlineLog(sc.names, self.dt)
            bridge.on_miss = self.deadlines.on_miss

    @staticmethod
    def _sizes(sc, with_nodes: bool) -> tuple[int, int, int]:
        """(trace samples, steps per W snapshot (0: none), W snapshots) of a run of `sc`."""
        run = sc.run
        n_steps = run.n_steps
        n_rec = n_steps // run.record_every + 1
        if not with_nodes:
            return n_rec, 0, 0
        snap_every = period_steps(max(1.0, run.duration / 500.0), run.dt)
        return n_rec, snap_every, n_steps // snap_every + 1

    @classmethod
    def memory_bytes(cls, sc, *, with_nodes: bool = True) -> int:
        """Bytes the sampler of a run of `sc` preallocates (its trace included): what
        `cosim.feasibility` checks before a run starts."""
        R = sc.n_robots
        n_rec, _, n_snap = cls._sizes(sc, with_nodes)
        n_weights = math.prod(sc.controller.rbf.n) if with_nodes else 0
        faults = getattr(sc, "faults", None)
        fault_cols = len(FAULT_SERIES) if (with_nodes and faults is not None and faults.injects) else 0
        bus_cols = _n_bus_kinds() * len(BusSeries.STATS) + 1  # BusSeries (float32): its statistics, the backlog
        return (8 * (n_rec * (Trace.floats_per_sample(R) + R * 6 + fault_cols) + n_snap)
                + 4 * (n_rec * bus_cols + R * n_snap * n_weights * 2))

    # -- per step ------------------------------------------------------------------------
    def sample(self, k: int, y: np.ndarray, u: np.ndarray) -> None:
        if k % self.record_every == 0:
            self._record(k, y, u)
        if self.snap_every and k % self.snap_every == 0:
            self.trace.add_snapshot(k * self.dt, np.stack([n.ctrl.W for n in self.nodes]))

    def track_voltages(self, u: np.ndarray) -> None:
        a = np.abs(u).max(axis=1)
        np.maximum(self.u_peak, a, out=self.u_peak)
        np.maximum(self.u_applied_peak, np.minimum(a, self.u_limit), out=self.u_applied_peak)

    def track_currents(self, y: np.ndarray) -> None:
        np.maximum(self.i_peak, np.abs(y[:, _IR:_IL + 1]).max(axis=1), out=self.i_peak)

    def _record(self, k: int, y: np.ndarray, u: np.ndarray) -> None:
        tr = self.trace
        j = tr.n
        if j >= tr.capacity:
            return
        dt = self.dt
        t = k * dt
        tr.t[j] = t
        tr.x[:, j] = y[:, _X]
        tr.y[:, j] = y[:, _Y]
        tr.theta[:, j] = y[:, _TH]
        if self.nodes:
            column_norms = self._column_norms
            for r, node in enumerate(self.nodes):
                c = node.ctrl
                delay = node.ref_delay_steps
                tr.xd[r, j], tr.yd[r, j] = c.traj.position((k - delay) * dt if delay else t)
                if node.done_step == k and node.ctrl_step == k:
                    tel = c.tel
                    tr.z[r, j] = tel[TEL_Z]
                    tr.z_ratio[r, j] = tel[TEL_RATIO]
                    tr.fhat[r, j] = tel[TEL_FHAT]
                    self.X[r, j] = tel[TEL_X]
                    tr.beta[r, j] = tel[TEL_BETA]
                    tr.f[r, j] = true_f_scalar(self.plant_params[r], tel[TEL_X5], tel[TEL_X4], tel[TEL_XI1],
                                               tel[TEL_XI2], tel[TEL_XV1], tel[TEL_XV2], tel[TEL_DXV1],
                                               tel[TEL_DXV2], y[r, _V], y[r, _W])
                tr.w_norm[r, j] = column_norms(c.W)
        else:
            for r, traj in enumerate(self.trajs):
                tr.xd[r, j], tr.yd[r, j] = traj.position(t)
        tr.u[:, j] = u
        tr.i[:, j] = y[:, _IR:_IL + 1]
        if self.sched is not None:
            busy = self.sched.busy_ns * 1e-9
            window = self.record_every * dt if j else dt
            tr.bus_load[j] = 100.0 * (busy - self.busy_prev) / window
            self.busy_prev = busy
            if self.bus is not None:
                self.bus.close_window(j, window, self.sched.pending())
        if self.fault_rec is not None:
            self.fault_rec[j] = self.fault_totals()
        tr.n = j + 1

    # -- results ---------------------------------------------------------------------------
    def fault_series(self) -> dict[str, tuple]:
        """The recording's extra series: the cumulative fault counters at the samples
        (/extra/<name>) and the bus series ("bus/..." names -> /bus/..., the "Bus" tab)."""
        n = self.trace.n
        t = self.trace.t[:n]
        out = {} if self.fault_rec is None else {name: (t, self.fault_rec[:n, i]) for i, name in enumerate(FAULT_SERIES)}
        if self.bus is not None:
            out.update(self.bus.series(t, n))
        if any(nd.weight_sent or nd.weight_recv for nd in self.nodes):
            out["bus/exchange_log"], out["bus/exchange_counts"] = exchange_log(self.nodes, self.trace.names, self.dt, t)
        if self.deadlines is not None and (self.deadlines.rows or self.deadlines.open):
            out["bus/deadline_log"] = self.deadlines.text_log()
        return out

    def orbits(self, duration: float) -> dict:
        """NN inputs X and true f over the last 10 % of the run (offline approximation checks)."""
        tr = self.trace.truncated()
        n = tr.n
        tail = tr.t >= tr.t[-1] - 0.1 * duration if n else np.zeros(0, bool)
        return {"X": self.X[:, :n][:, tail], "f": tr.f[:, tail]}

    def state(self) -> dict:
        tr = self.trace
        n = tr.n
        d = {"n": n, "n_snap": tr.n_snap, **tr.arrays()}
        return {"trace": d, "X": self.X[:, :n].copy(),
                "fault_rec": None if self.fault_rec is None else self.fault_rec[:n].copy(),
                "u_peak": self.u_peak.copy(), "u_applied_peak": self.u_applied_peak.copy(), "i_peak": self.i_peak.copy(), "busy_prev": self.busy_prev,
                "bus": None if self.bus is None else self.bus.state(n),
                "deadlines": None if self.deadlines is None else self.deadlines.state()}

    def load_state(self, st: dict) -> None:
        d = st["trace"]
        n = int(d["n"])
        self.trace.put(d, n, int(d["n_snap"]))
        self.X[:, :n] = st["X"]
        if (st["fault_rec"] is None) != (self.fault_rec is None):
            raise ValueError("checkpoint and scenario disagree about injected faults")
        if self.fault_rec is not None:
            self.fault_rec[:n] = st["fault_rec"]
        self.u_peak[:] = st["u_peak"]
        self.u_applied_peak[:] = st["u_applied_peak"]
        self.i_peak[:] = st["i_peak"]
        self.busy_prev = float(st["busy_prev"])
        if self.bus is not None and st.get("bus") is not None:
            self.bus.load_state(st["bus"], n)
        if self.deadlines is not None and st.get("deadlines") is not None:
            self.deadlines.load_state(st["deadlines"])
