"""`wmr-cosim review CAPTURE --out FILE.rrd`: a capture of the robots' CAN bus as a Rerun recording.

CAPTURE is a candump ``.log`` / ``.log.gz``, ``.asc``, ``.blf`` or ``.mf4`` file (`bus.capture`):
``candump -L can0`` on the real robots, ``candump -L vcan0`` beside a SocketCAN run, a logger's
MF4, or a run's own ``bus.log.gz`` (a run directory names its log). Every frame is decoded through
the DBC (`bus.catalog.Catalog`, `bus/wmr.dbc`); robots are told apart by their IDs (CMD 0x020 + k,
SENS 0x080 + k, WSEG 0x400 + k, HB 0x700 + k, HELLO 0x741 + k): robot k of the DBC (0-based) is
``robot<k+1>``, or the scenario's k-th robot's name with ``--scenario S`` (whose `[bus]` bit rates
then also give the load, and whose `[security]` the command layout).

Timelines: ``sim_time``, the frame's time stamp less the whole second of the capture's first frame
(a run's log, stamped in simulated seconds after its epoch, `bus.logtime`, keeps its simulated
times: the epoch its run recorded is taken off exactly, and a log copied out of its run starts in
the epoch's whole second; a capture stamped in Unix time starts within its first second); ``step``, the step counter the frame carries (SENS, CMD, HB: where the
sensor frame of step k and its command meet); ``capture_time``, the absolute time stamp, for
captures stamped in wall-clock time (after 2001).

Entities (the paths of a run's trace.rrd where the quantity is the same, `records.recorder`, so
its blueprint shows them too; ``<r>`` is the robot's name):

    /map/<r>/actual             LineStrips2D, static: the path (x, y) of the robot's sensor frames [m]
    /map/<r>/position           Points2D over time (at most 10 000 rows)
    /<r>/pose/{x,y,theta}       Scalars: SENS x, y [m], theta [rad]
    /<r>/velocity/{v,omega}     Scalars: SENS v [m/s], omega [rad/s]
    /<r>/wheels/{omega_R,omega_L}  Scalars: SENS wheel speeds [rad/s]
    /<r>/i/{i_R,i_L}            Scalars: SENS currents [A]
    /<r>/u/{u_R,u_L}            Scalars: CMD, the commanded voltages [V] (a run's trace: the applied ones)
    /<r>/heartbeat/{state,rejects}  Scalars: HB state (0 boot, 1 ready, 2 running, 3 fault), rejected frames
    /bus/rate/<kind>            Scalars: frames per second of the kind in each window (--window, 0.1 s),
                                "unknown" for IDs the DBC does not have
    /bus/load                   Scalars: bus load [%] per window, from worst-case frame lengths (bus.timing)
    /bus/weight_exchange/<r>    Scalars as points, 2 series: frames, and ms from first to last frame, of each
                                NN-weight array (at its last frame)
    /bus/exchange_log           TextLog: one row per weight array: sender, seq, format, frames, and whether it
                                reassembles and verifies (the nodes' compiled receiver, `bus.compiled.weights_rx`: CRC, delta base)
    /bus/exchange_counts        Scalars, 4 series, cumulative: key-frames, deltas, arrays verified, not verified
    /bus/unknown_log            TextLog: every frame the DBC does not know or rejects (the first 10 000)
    /events                     TextLog: HELLO announcements (digest, robots, dt; checked against --scenario's),
                                heartbeat state changes
    /about/capture              TextDocument (markdown): frames per kind and robot, unknown IDs, rejects
    /about/scenario             TextDocument: the scenario given with --scenario

Series longer than `records.recorder.MAX_SERIES_ROWS` are drawn from their min/max envelope, as in a run.
Decoded values are the DBC's scaled integers: within half a resolution step of what was sent
(x, y 5 um; theta 0.5 urad; u 1 mV; i 1 mA; docs/design.md's frame table).
"""
from __future__ import annotations

import math
import uuid
from array import array
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from wmr_cosim.bus.capture import read_capture
from wmr_cosim.bus.catalog import HB_STATES, REALTIME_ONLY, SENSOR_FIELDS, Catalog
from wmr_cosim.bus.timing import frame_time
from wmr_cosim.errors import UserError

from .records.envelope import envelope_rows
from .records.recorder import (MAX_MAP_POINTS, MAX_MARKER_ROWS, MAX_SERIES_ROWS, TIMELINE, RrdRecorder, _part,
                               _tint, robot_colors)
from .records.rundir import check_file_output, log_epoch_of, replaced_atomically

__all__ = ["ReviewError", "review_capture", "summary_line", "STEP_TIMELINE", "CAPTURE_TIMELINE", "MAX_LISTED"]

STEP_TIMELINE = "step"
CAPTURE_TIMELINE = "capture_time"
MAX_LISTED = 10_000  # rows of /bus/unknown_log; the rest is counted
MAX_WINDOWS = 1_000_000  # rate and load windows of one capture
EPOCH_2001 = 978_307_200.0  # time stamps from here on are wall-clock (Unix) time
SENS_GROUPS = (("pose", ("x", "y", "theta")), ("velocity", ("v", "omega")), ("wheels", ("omega_R", "omega_L")),
               ("i", ("i_R", "i_L")))
UNITS = {"x": "m", "y": "m", "theta": "rad", "v": "m/s", "omega": "rad/s", "omega_R": "rad/s", "omega_L": "rad/s",
         "i_R": "A", "i_L": "A", "u_R": "V", "u_L": "V"}
STATE_NAMES = {v: k for k, v in HB_STATES.items()}


class ReviewError(UserError):
    """A capture that cannot be reviewed, or a bad --out (one line, exit 2)."""


class _Robot:
    """One robot's decoded frames, in flat arrays (a 500 s capture has 2.2 million frames)."""

    __slots__ = ("sens_t", "sens_step", "sens", "cmd_t", "cmd_step", "cmd", "hb_t", "hb_step", "hb", "wseg_t",
                 "wseg_data")

    def __init__(self) -> None:
        self.sens_t, self.sens_step, self.sens = array("d"), array("q"), array("d")  # sens: SENSOR_FIELDS per frame
        self.cmd_t, self.cmd_step, self.cmd = array("d"), array("q"), array("d")  # cmd: u_R, u_L per frame
        self.hb_t, self.hb_step, self.hb = array("d"), array("q"), array("d")  # hb: state, rejects per frame
        self.wseg_t, self.wseg_data = array("d"), []  # weight segments in capture order, for the weight receiver

    def table(self, name: str, width: int) -> np.ndarray:
        return np.frombuffer(getattr(self, name), dtype=np.float64).reshape(-1, width)


def _capture_path(capture: str | Path) -> Path:
    p = Path(capture)
    if p.is_dir():  # a run directory: its one CAN log
        from wmr_cosim.bus.log import LogError, run_logs

        try:
            logs = run_logs(p)
        except LogError as exc:
            raise ReviewError(str(exc)) from None
        if len(logs) != 1:
            raise ReviewError(f"{p}: {len(logs)} CAN logs (one per bus: {', '.join(q.name for q, _ in logs)}); "
                              "review one of them")
        return logs[0][0]
    return p


def _check_out(out: str | Path, capture: Path) -> Path:
    out = Path(out)
    if out.suffix.lower() != ".rrd":
        raise ReviewError(f"--out {out}: the review is a Rerun recording and must end in .rrd")
    check_file_output(out, inputs=[("the capture", capture)])
    return out


def review_capture(capture: str | Path, out: str | Path, *, scenario=None, window: float = 0.1,
                   recording_id: str | None = None) -> dict:
    """Write the recording of `capture` to `out` (module docstring); returns the summary (`summary_line`).

    `scenario`: a `Scenario` (robot names, bit rates, command layout, the HELLO digest to expect) or
    None. Nothing is written unless the whole capture was read and holds a robot's frame; the file is
    written beside `out` and renamed over it."""
    path = _capture_path(capture)
    out = _check_out(out, path)
    if not (isinstance(window, (int, float)) and math.isfinite(window) and window > 0):
        raise ReviewError(f"--window: must be a positive number of seconds, got {window!r}")
    cap = read_capture(path, log_epoch_of(path))  # CaptureError: one line
    secured = bool(scenario is not None and scenario.security.auth)
    cat = Catalog.for_bus(scenario.bus, secured=secured) if scenario is not None else Catalog()
    d = _decode(cap, cat)
    if not d["robots"]:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(d["kinds"].items())) or "none"
        raise ReviewError(f"{path}: no frame of a robot in {d['frames']} frames (frames by kind: {kinds}); the robots "
                          "send CMD 0x020+k, SENS 0x080+k, WSEG 0x400+k, HB 0x700+k (bus/wmr.dbc)")
    span = float(d["t"].max() - d["t"].min())
    if span / window > MAX_WINDOWS:
        raise ReviewError(f"--window {window:g}: {span / window:.3g} windows for a capture of {span:.3f} s; "
                          f"at most {MAX_WINDOWS:,} (use a longer --window)")
    names = _names(d["robots"], scenario)
    summary = _summary(path, d, names, cap)
    with replaced_atomically(out) as tmp:
        _write(tmp, d, names, summary, scenario, cat, window, recording_id or uuid.uuid4().hex)
    summary["out"] = str(out)
    return summary


# -- reading and decoding ----------------------------------------------------------------------

def _decode(cap, cat: Catalog) -> dict:
    robots: dict[int, _Robot] = {}
    kinds: Counter = Counter()
    unknown: dict[tuple[int, bool], list] = {}  # (id, extended) -> [count, first t, last t]
    rejected: Counter = Counter()  # reason -> frames
    listed: list[tuple[float, str, str]] = []  # (t, text, level)
    hello: list[tuple[float, int | None, dict]] = []
    t_all, key_all, kind_all = array("d"), array("q"), array("b")
    codes: dict[str, int] = {}
    rej = cat.rejects.counts
    end_id = next((m.frame_id for m in cat.db.messages if m.name in REALTIME_ONLY), None)  # END (real time)
    seen_rej = dict(rej)  # the reject counts after the last rejected frame: which reason a new one added
    decode, kind_of = cat.decode, cat.kind_of
    for msg in cap.frames():
        t = float(msg.timestamp)
        data = bytes(msg.data) if msg.data is not None else b""
        fr = None
        if msg.is_error_frame:
            kind = "error"
            rejected["error_frame"] += 1
        elif msg.arbitration_id == end_id and not msg.is_extended_id:
            kind = "end"  # the plant side's end of a real-time run: in the DBC, no kind of the catalog
        else:
            fr = decode(msg)
            if fr is not None:
                kind, k = fr.kind, fr.robot
            else:
                known = None if msg.is_extended_id else kind_of(msg.arbitration_id)
                kind, k = ("unknown", None) if known is None else known
                reason = next((x for x in rej if rej[x] != seen_rej.get(x, 0)), "malformed")
                seen_rej[reason] = rej.get(reason, 0)
                if known is None:
                    u = unknown.get((msg.arbitration_id, bool(msg.is_extended_id)))
                    if u is None:
                        unknown[(msg.arbitration_id, bool(msg.is_extended_id))] = [1, t, t]
                    else:
                        u[0] += 1
                        u[2] = t
                else:
                    rejected[reason] += 1
                if len(listed) < MAX_LISTED:
                    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
                    what = "not in the DBC" if known is None else f"rejected ({reason})"
                    listed.append((t, f"{ident}#{'#' if msg.is_fd else ''}{data.hex().upper()}: {what}", "WARN"))
            if k is not None:  # a robot's ID, decoded or not
                r = robots.get(k)
                if r is None:
                    r = robots[k] = _Robot()
        kinds[kind] += 1
        t_all.append(t)
        key_all.append(min(len(data), 64) * 8 + 4 * bool(msg.is_fd) + 2 * bool(msg.bitrate_switch)
                       + bool(msg.is_extended_id))
        code = codes.get(kind)
        if code is None:
            code = codes[kind] = len(codes)
        kind_all.append(code)
        if fr is None:
            continue
        f = fr.fields
        if kind == "sensor":
            r.sens_t.append(t)
            r.sens_step.append(f["step"])
            r.sens.extend([f[n] for n in SENSOR_FIELDS])
        elif kind == "command":
            r.cmd_t.append(t)
            r.cmd_step.append(f["step"])
            r.cmd.extend((f["u_R"], f["u_L"]))
        elif kind == "heartbeat":
            r.hb_t.append(t)
            r.hb_step.append(f["step"])
            r.hb.extend((f["state"], f["rejects"]))
        elif kind == "weight":
            r.wseg_t.append(t)
            r.wseg_data.append(data)
        elif kind == "hello":
            hello.append((t, fr.robot, f))
    return {"robots": robots, "kinds": kinds, "unknown": unknown, "rejected": rejected, "listed": listed,
            "hello": hello, "t": np.frombuffer(t_all, dtype=np.float64), "key": np.frombuffer(key_all, dtype=np.int64),
            "kind": np.frombuffer(kind_all, dtype=np.int8), "kind_names": sorted(codes, key=codes.get),
            "frames": len(t_all)}


def frame_times(keys: np.ndarray, nominal_bitrate: float, data_bitrate: float) -> np.ndarray:
    """Worst-case time on the wire [s] of each frame (`bus.timing.frame_time`), from its key
    8 * data length + 4 FD + 2 BRS + extended ID; a classic frame longer than 8 bytes (no such
    frame exists) counts as the longest classic frame."""
    table = np.empty(65 * 8)
    for key in range(65 * 8):
        n, fd, brs, ext = key // 8, bool(key & 4), bool(key & 2), bool(key & 1)
        table[key] = frame_time(n if fd or n <= 8 else 8, nominal_bitrate, data_bitrate, fd=fd, brs=brs, extended=ext)
    return table[keys]


def _names(robots: dict, scenario) -> dict[int, str]:
    have = list(scenario.names) if scenario is not None else []
    return {k: (have[k] if k < len(have) else f"robot{k + 1}") for k in sorted(robots)}


def _summary(path: Path, d: dict, names: dict, cap) -> dict:
    t = d["t"]
    return {"capture": str(path), "frames": d["frames"], "t_first": float(t.min()), "t_last": float(t.max()),
            "robots": [names[k] for k in sorted(names)], "kinds": dict(sorted(d["kinds"].items())),
            "unknown_frames": sum(u[0] for u in d["unknown"].values()),
            "unknown_ids": {(f"{i:08X}" if ext else f"0x{i:03X}"): u[0] for (i, ext), u in sorted(d["unknown"].items())},
            "rejected": dict(sorted(d["rejected"].items())), "bad_lines": cap.bad_lines,
            "bad_examples": list(cap.bad_examples)}


def summary_line(s: dict) -> str:
    """One line: where it went, frames and span, robots, frames per kind, what the DBC does not know."""
    kinds = ", ".join(f"{k} {n}" for k, n in s["kinds"].items() if k not in ("unknown", "error"))
    ids = s["unknown_ids"]
    shown = ", ".join(f"{i} x{n}" for i, n in sorted(ids.items(), key=lambda kv: -kv[1])[:5])
    more = f", +{len(ids) - 5} IDs" if len(ids) > 5 else ""
    unknown = f"{s['unknown_frames']} frames not in the DBC" + (f" ({shown}{more})" if ids else "")
    rej = s["rejected"]
    rejected = f", {sum(rej.values())} rejected ({', '.join(f'{k} {n}' for k, n in rej.items())})" if rej else ""
    bad = f", {s['bad_lines']} unreadable lines" if s["bad_lines"] else ""
    return (f"{s['out']}: {s['frames']} frames over {s['t_last'] - s['t_first']:.3f} s from {Path(s['capture']).name}; "
            f"robots {', '.join(s['robots'])}; {kinds}; {unknown}{rejected}{bad}")


# -- the recording -------------------------------------------------------------------------------

def _indexes(t: np.ndarray, t0: float, wall: bool, steps: np.ndarray | None = None) -> list:
    ns = np.round((t - t0) * 1e9).astype(np.int64)
    idx = [rr.TimeColumn(TIMELINE, duration=ns.astype("timedelta64[ns]"))]
    if steps is not None:
        idx.append(rr.TimeColumn(STEP_TIMELINE, sequence=np.asarray(steps, dtype=np.int64)))
    if wall:
        idx.append(rr.TimeColumn(CAPTURE_TIMELINE, timestamp=np.round(t * 1e9).astype(np.int64).astype("datetime64[ns]")))
    return idx


class _Out:
    """Sends columns with the capture's timelines."""

    def __init__(self, rec: RrdRecorder, t0: float, wall: bool) -> None:
        self.rec, self.t0, self.wall = rec, t0, wall

    def series(self, entity: str, t, values, name, color, steps=None, points: bool = False, width=None) -> None:
        t = np.asarray(t, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        if not t.size:
            return
        style = (rr.SeriesPoints(names=name, colors=color, marker_sizes=width) if points
                 else rr.SeriesLines(names=name, colors=color, widths=width))
        self.rec.rec.log(entity, style, static=True)
        keep = envelope_rows(v, MAX_SERIES_ROWS) if not points else np.arange(t.size)
        st = None if steps is None else np.asarray(steps)[keep]
        self.rec.rec.send_columns(entity, indexes=_indexes(t[keep], self.t0, self.wall, st),
                                  columns=rr.Scalars.columns(scalars=v[keep]))

    def text(self, entity: str, rows: Sequence[tuple[float, str, str]]) -> None:
        if not rows:
            return
        rows = sorted(rows, key=lambda r: r[0])
        t = np.array([r[0] for r in rows], dtype=np.float64)
        self.rec.rec.send_columns(entity, indexes=_indexes(t, self.t0, self.wall),
                                  columns=rr.TextLog.columns(text=[r[1] for r in rows], level=[r[2] for r in rows]))


def _write(path, d: dict, names: dict[int, str], summary: dict, scenario, cat: Catalog, window: float,
           rid: str) -> None:
    t_first = float(d["t"].min())
    t0 = math.floor(t_first)
    wall = t_first >= EPOCH_2001
    colors = robot_colors(max(names) + 1)
    parts = {k: _part(n) for k, n in names.items()}
    secoc = None
    if scenario is not None and scenario.security.auth:  # the key file's MACs verify the arrays
        from wmr_cosim.bus.secoc import SecOC

        secoc = SecOC.from_config(scenario.security)
    exchanges, counts, weight_points = _weights(d["robots"], names, cat, secoc)
    events = _events(d, names, scenario)
    bp = review_blueprint([parts[k] for k in sorted(parts)], with_weights=bool(weight_points),
                          with_events=bool(events), with_scenario=scenario is not None)
    with RrdRecorder(path, bp, recording_id=rid) as rec:
        rec.rec.send_recording_name(f"review: {Path(summary['capture']).name}")
        o = _Out(rec, t0, wall)
        rec.rec.log("/map", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        for k, r in sorted(d["robots"].items()):
            p, nm, c = parts[k], names[k], colors[k]
            if r.sens_t:
                t, st, v = np.frombuffer(r.sens_t), np.frombuffer(r.sens_step, np.int64), r.table("sens", len(SENSOR_FIELDS))
                xy = v[:, :2][::max(1, int(np.ceil(len(t) / MAX_MAP_POINTS)))]
                rec.rec.log(f"/map/{p}/actual", rr.LineStrips2D([xy], colors=[c], radii=[0.008], labels=[nm],
                                                                show_labels=False), static=True)
                rec.rec.log(f"/map/{p}/position", rr.Points2D.from_fields(colors=[c], radii=[0.04], labels=[nm],
                                                                          show_labels=True), static=True)
                ms = max(1, int(np.ceil(len(t) / MAX_MARKER_ROWS)))
                rec.rec.send_columns(f"/map/{p}/position", indexes=_indexes(t[::ms], t0, wall, st[::ms]),
                                     columns=rr.Points2D.columns(positions=v[::ms, :2]))
                for group, fields in SENS_GROUPS:
                    for j, fn in enumerate(fields):
                        o.series(f"/{p}/{group}/{fn}", t, v[:, SENSOR_FIELDS.index(fn)], f"{nm} {fn} [{UNITS[fn]}]",
                                 c if j == 0 else _tint(c, 0.45), st)
            if r.cmd_t:
                v = r.table("cmd", 2)
                for j, fn in enumerate(("u_R", "u_L")):
                    o.series(f"/{p}/u/{fn}", r.cmd_t, v[:, j], f"{nm} {fn} commanded [V]",
                             c if j == 0 else _tint(c, 0.45), r.cmd_step)
            if r.hb_t:
                v = r.table("hb", 2)
                o.series(f"/{p}/heartbeat/state", r.hb_t, v[:, 0], f"{nm} state (0 boot 1 ready 2 running 3 fault)",
                         c, r.hb_step, points=True, width=3.0)
                o.series(f"/{p}/heartbeat/rejects", r.hb_t, v[:, 1], f"{nm} rejected frames", _tint(c, 0.45),
                         r.hb_step)
        _bus_series(o, d, window, scenario, colors)
        for k, (t, v) in weight_points.items():
            o.series(f"/bus/weight_exchange/{parts[k]}", t, v,
                     [f"{names[k]} weight array: frames", f"{names[k]} weight array: first -> last frame [ms]"],
                     [colors[k], _tint(colors[k], 0.45)], points=True, width=4.0)
        o.text("/bus/exchange_log", exchanges)
        if len(counts[0]):
            o.series("/bus/exchange_counts", counts[0], counts[1],
                     ["key-frames", "deltas", "arrays verified", "arrays not verified"],
                     [(90, 160, 220), (140, 200, 250), (60, 170, 90), (220, 80, 60)])
        o.text("/bus/unknown_log", d["listed"])
        o.text("/events", events)
        about = {"capture": (_about(summary, d, window, scenario), rr.MediaType.MARKDOWN)}
        if scenario is not None:
            about["scenario"] = (scenario.to_toml(), rr.MediaType.TEXT)
        rec.log_about(about)


def _bus_series(o: _Out, d: dict, window: float, scenario, colors) -> None:
    t, kinds = d["t"], d["kind"]
    nominal, data = ((scenario.bus.nominal_bitrate, scenario.bus.data_bitrate) if scenario is not None
                     else (1_000_000, 5_000_000))
    ft = frame_times(d["key"], nominal, data)
    start = math.floor(float(t.min()) / window) * window
    nwin = int(math.floor((float(t.max()) - start) / window)) + 1
    w = np.clip(((t - start) / window).astype(np.int64), 0, nwin - 1)
    mid = start + (np.arange(nwin) + 1.0) * window  # a window's figure at its end, as a run's record windows
    for code, kind in sorted(enumerate(d["kind_names"]), key=lambda x: x[1]):
        n = np.bincount(w[kinds == code], minlength=nwin)
        o.series(f"/bus/rate/{_part(kind)}", mid, n / window, f"{kind} frames/s", None)
    load = np.bincount(w, weights=ft, minlength=nwin) / window * 100.0
    o.series("/bus/load", mid, load, f"bus load [%] (worst-case frame lengths at {nominal / 1e6:g} / "
             f"{data / 1e6:g} Mbit/s)", (200, 200, 60))


def _weights(robots: dict, names: dict, cat: Catalog, secoc=None):
    """Each sender's weight arrays through a receiver of that sender (the nodes' compiled one): rows for the exchange
    log, cumulative counts, and (frames, ms first -> last frame) per array. `secoc`: authenticated
    arrays (a scenario with [security] auth, its key file): MAC and freshness checked first."""
    from wmr_cosim.bus.compiled.weights import make_weight_mac
    from wmr_cosim.bus.compiled.weights_rx import make_outcomes, make_receiver, outcome_rows, receiver_feed
    from wmr_cosim.bus.weights import DESCRIPTOR_BYTES, FMT_NAMES

    K = make_weight_mac(secoc)

    rows, points, decisions = [], {}, []
    P = secoc.weight_prefix_bytes if secoc is not None else 0  # the descriptor follows the MAC prefix
    for k, r in sorted(robots.items()):
        if not r.wseg_data:
            continue
        shape, fmt_of, first_t = None, {}, {}
        for t, data in zip(r.wseg_t, r.wseg_data):
            h = cat.decode_segment_header(data)
            if h is None:
                continue
            first_t.setdefault(h["seq"], t)
            pl = h["payload"]
            if h["index"] == 0 and len(pl) >= P + DESCRIPTOR_BYTES:
                fmt, cols, rows_ = pl[P], pl[P + 1], int.from_bytes(pl[P + 2:P + 4], "little")
                fmt_of.setdefault(h["seq"], fmt)
                if shape is None and fmt in FMT_NAMES and cols and rows_:
                    shape = (rows_, cols)
        rcfg, R = make_receiver([k], shape or (1, 1), catalog=cat, secoc=secoc)
        O = make_outcomes(4)
        pts = []
        for t, data in zip(r.wseg_t, r.wseg_data):
            buf = np.zeros(64, np.uint8)
            n_b = min(len(data), 64)
            buf[:n_b] = np.frombuffer(bytes(data[:n_b]), np.uint8)
            O.n[:] = 0
            receiver_feed(R, rcfg, 0, buf, np.int64(n_b), O, K)
            for _sender, seq, n, outcome in outcome_rows(O):
                fmt = FMT_NAMES.get(fmt_of.get(seq), "format unknown")
                kind = "key-frame" if fmt in ("float16", "float32") else "delta" if fmt.startswith("delta") else fmt
                ms = (t - first_t.get(seq, t)) * 1e3
                verdict = "verified (complete, CRC-32 ok)" if outcome == "accepted" else f"not verified: {outcome}"
                if outcome == "incomplete":
                    ms = float("nan")
                rows.append((t, f"{names[k]} seq {seq}: {fmt} ({kind}), {n} frames"
                                + (f", {ms:.1f} ms first -> last frame" if ms == ms else "") + f": {verdict}",
                             "INFO" if outcome == "accepted" else "WARN"))
                decisions.append((t, kind, outcome == "accepted"))
                if outcome != "incomplete":
                    pts.append((t, n, ms))
        if pts:
            a = np.asarray(pts, dtype=np.float64)
            points[k] = (a[:, 0], a[:, 1:])
    decisions.sort(key=lambda x: x[0])
    if not decisions:
        return rows, (np.zeros(0), np.zeros((0, 4))), points
    t = np.array([x[0] for x in decisions])
    c = np.stack([np.cumsum([x[1] == "key-frame" for x in decisions]), np.cumsum([x[1] == "delta" for x in decisions]),
                  np.cumsum([x[2] for x in decisions]), np.cumsum([not x[2] for x in decisions])], axis=1)
    return rows, (t, c.astype(np.float64)), points


def _events(d: dict, names: dict, scenario) -> list[tuple[float, str, str]]:
    out = []
    expect = None
    if scenario is not None:
        from .hil.handshake import handshake_digest

        expect = handshake_digest(scenario)
    for t, robot, f in d["hello"]:
        who = "plant side (master)" if robot is None else names.get(robot, f"robot{robot + 1}")
        text = (f"HELLO from {who}: scenario digest {int(f['hash']):016x}, {int(f['n_robots'])} robots, "
                f"dt {f['dt'] * 1e3:g} ms, handshake version {int(f['version'])}")
        level = "INFO"
        if expect is not None:
            ok = int(f["hash"]) == expect
            text += " (the scenario's)" if ok else f" (NOT the scenario's {expect:016x})"
            level = "INFO" if ok else "ERROR"
        out.append((t, text, level))
    for k, r in d["robots"].items():
        last = None
        for t, state in zip(r.hb_t, r.hb[::2]):
            if state != last:
                out.append((t, f"{names[k]} heartbeat: {STATE_NAMES.get(int(state), int(state))}",
                            "WARN" if state == HB_STATES["fault"] else "INFO"))
                last = state
    return out


def _about(s: dict, d: dict, window: float, scenario) -> str:
    L = [f"# Review of `{Path(s['capture']).name}`", "",
         f"{s['frames']} frames, {s['t_first']:.6f} s to {s['t_last']:.6f} s; robots: {', '.join(s['robots'])}"
         + ("" if scenario is not None else " (robot k of the DBC is robot<k+1>; --scenario names them)") + ".", "",
         "| kind | frames |", "| --- | --- |"]
    L += [f"| {k} | {n} |" for k, n in s["kinds"].items()]
    L += ["", "| robot | sensor | command | weight | heartbeat |", "| --- | --- | --- | --- | --- |"]
    names = dict(zip(sorted(d["robots"]), s["robots"]))
    for k, r in sorted(d["robots"].items()):
        L.append(f"| {names[k]} | {len(r.sens_t)} | {len(r.cmd_t)} | {len(r.wseg_t)} | {len(r.hb_t)} |")
    L += ["", f"## Frames the DBC does not know: {s['unknown_frames']}", ""]
    if d["unknown"]:
        L += ["| ID | frames | first [s] | last [s] |", "| --- | --- | --- | --- |"]
        for (i, ext), (n, t1, t2) in sorted(d["unknown"].items()):
            L.append(f"| {f'{i:08X}' if ext else f'0x{i:03X}'} | {n} | {t1:.6f} | {t2:.6f} |")
    L += ["", f"## Frames rejected by the DBC: {sum(s['rejected'].values())}", ""]
    L += [f"- {k}: {n}" for k, n in s["rejected"].items()]
    if s["bad_lines"]:
        L += ["", f"## Unreadable lines: {s['bad_lines']}", ""] + [f"- line {n}: `{x}`" for n, x in s["bad_examples"]]
    L += ["", f"Rates and load per {window:g} s window; every listed frame is in `/bus/unknown_log` "
          f"(the first {MAX_LISTED})."]
    return "\n".join(L) + "\n"


def review_blueprint(parts: Sequence[str], *, with_weights: bool, with_events: bool, with_scenario: bool = False):
    """Tabs "Robots" (the map and each decoded quantity, every robot in one view), "Bus" (rates, load,
    weight arrays, the text logs), "About"."""
    def each(rel: str) -> list[str]:
        return [f"+ /{p}/{rel}" for p in parts]

    robots = rrb.Horizontal(
        rrb.Spatial2DView(name="xy paths from the sensor frames [m]", origin="/", contents=["+ /map/**"]),
        rrb.Grid(rrb.TimeSeriesView(name="x, y [m]", origin="/", contents=each("pose/x") + each("pose/y")),
                 rrb.TimeSeriesView(name="θ [rad]", origin="/", contents=each("pose/theta")),
                 rrb.TimeSeriesView(name="v [m/s], ω [rad/s]", origin="/", contents=each("velocity/**")),
                 rrb.TimeSeriesView(name="commanded voltages u_R, u_L [V]", origin="/", contents=each("u/**")),
                 rrb.TimeSeriesView(name="currents i_R, i_L [A]", origin="/", contents=each("i/**")),
                 rrb.TimeSeriesView(name="wheel speeds ω_R, ω_L [rad/s]", origin="/", contents=each("wheels/**")),
                 grid_columns=2),
        column_shares=[2, 3], name="Robots")
    right = [rrb.TimeSeriesView(name="frames per second per kind", origin="/", contents=["+ /bus/rate/**"]),
             rrb.TimeSeriesView(name="bus load [%] (worst-case frame lengths)", origin="/", contents=["+ /bus/load"]),
             rrb.TimeSeriesView(name="heartbeats: state, rejected frames", origin="/", contents=each("heartbeat/**"))]
    if with_weights:
        right += [rrb.TimeSeriesView(name="weight arrays: frames, ms first → last frame (one point each)", origin="/",
                                     contents=["+ /bus/weight_exchange/**"]),
                  rrb.TimeSeriesView(name="weight arrays, cumulative", origin="/", contents=["+ /bus/exchange_counts"])]
    texts = [rrb.TextLogView(name="weight arrays: one row each (reassembled and verified here)", origin="/",
                             contents=["+ /bus/exchange_log"]),
             rrb.TextLogView(name="frames the DBC does not know or rejects", origin="/", contents=["+ /bus/unknown_log"])]
    if with_events:
        texts.append(rrb.TextLogView(name="HELLO announcements, heartbeat states", origin="/", contents=["+ /events"]))
    bus = rrb.Vertical(rrb.Grid(*right, grid_columns=2), rrb.Horizontal(*texts), row_shares=[3, 2], name="Bus")
    docs = ["capture"] + (["scenario"] if with_scenario else [])
    about = rrb.Horizontal(*[rrb.TextDocumentView(name=n, origin=f"/about/{n}") for n in docs], name="About")
    return rrb.Blueprint(rrb.Tabs(robots, bus, about, active_tab=0), collapse_panels=True)
