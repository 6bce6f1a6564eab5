"""Write a `Trace` as a Rerun recording (.rrd) with a default blueprint.

    from wmr_cosim.cosim.records.recorder import write_rrd
    write_rrd(trace, run_dir / "run.rrd", recording_id=scenario_hash[:16])

Everything is logged in columns from the numpy buffers (`send_columns`, one call per
entity; ~10-100 ns per scalar), styling once as static data, the layout as a
blueprint saved into the same file. A line series longer than `MAX_SERIES_ROWS` samples
(20 000: 200 s at the default 10 ms record period) is drawn from its min/max envelope
(`envelope.envelope_rows`: in each of 10 000 buckets the samples holding each column's extremes,
real samples only), so the file stays bounded for long runs and many robots; every sample is in
trace.npz. Points (weight exchanges) and text logs are never decimated. Nothing opens a socket or starts a viewer.
Open the file with the Rerun viewer of the same version (0.41).

Timeline: ``sim_time``, a duration (simulated seconds).

Entity paths (``<r>`` is a robot name, e.g. ``robot1``):

    /map/<r>/desired            LineStrips2D, static: desired path (xd, yd) [m], thin, pale robot colour
    /map/<r>/actual             LineStrips2D, static: actual path (x, y) [m], robot colour
    /map/<r>/position           Points2D over sim_time: current position (at most 10 000 rows)
    /map/<r>/target             Points2D over sim_time: current desired position (idem)
                                (/map carries Transform3D(scale=[1, -1, 1]) so that +y points up
                                in the 2D view, whose native y axis points down)
    /<r>/pose/theta             Scalars [rad] (x, y and the desired xd, yd are in /map)
    /<r>/z/{z1,z2,z31,z32}      Scalars: tracking errors z1, z2, z3_1, z3_2
    /<r>/z_ratio                Scalars, 4 series: |z| / l_e (>= 1 would be outside the barrier)
    /barriers/{z1,z2,z31,z32}   Scalars, 2 series: +l_e and -l_e, at the first and last sample
    /barriers/ratio             Scalars: the line |z|/l_e = 1
    /<r>/f/{f1,f2}              Scalars: true f (evaluation oracle)
    /<r>/fhat/{f1,f2}           Scalars: NN output W_hat^T Phi
    /<r>/f_err/{f1,f2}          Scalars: |f - f_hat| (approximation error)
    /weights/<r>/{w_norm1,w_norm2}  Scalars: |W_hat[:, j]|
    /weights_top/<r>/{w1,w2}    Scalars, k series: the k individual weights of channel j with the
                                largest final |value| (from the ~1 s snapshots), names "W1[index]"
    /<r>/u/{u_R,u_L}            Scalars [V]
    /<r>/i/{i_R,i_L}            Scalars [A]
    /<r>/beta/{beta1,beta2}     Scalars: beta_hat
    /bus/load                   Scalars [%]
    /bus/latency/<kind>         Scalars, 3 series: latency queued -> end of frame, p50/p90/max per window [us]
    /bus/arbitration/<kind>     Scalars, 2 series: arbitration delay queued -> start, p90/max [us]
    /bus/rate/<kind>            Scalars: frames per second of the kind (its ID range) in the window
    /bus/backlog                Scalars: frames queued at the sample
    /bus/weight_exchange/<r>    Scalars as points, 2 series: frames and ms queued -> delivered of each
                                NN-weight array <r> sent (at its last frame's delivery)
    /bus/exchange_log           TextLog: one row per NN-weight array (sender, seq, key-frame or delta,
                                frames; each receiver: accepted / refused / rejected (reason) / no
                                complete array), at the sender's step (`records.sampler.exchange_log`)
    /bus/exchange_counts        Scalars, 4 series, cumulative: key-frames sent, deltas sent, arrays
                                accepted and not accepted (summed over the receivers)
    /bus/deadline_log           TextLog: the plant bridge's deadline misses per robot as episodes (steps,
                                misses, safe stop from; `records.sampler.DeadlineLog`)
    /extra/<name>               Scalars: caller-supplied series (fault counters, ...), see `extra_scalars`
    /events                     TextLog: caller-supplied events, see `events`
    /about/scenario             TextDocument, static: the resolved scenario TOML (scenario.resolved.toml)
    /about/metrics              TextDocument, static: metrics.json as JSON text
    /about/verdicts             TextDocument, static (markdown): the paper's verdicts, where `paper` made them

Recording properties: the recording name is the trace's ``meta["scenario"]`` (if any) and
every ``trace.meta`` entry is a property (``wmr_cosim``: scenario, sha256, ...).

Blueprint tabs: "Tracking" (xy map + one z view per error component with all robots and
the +-l_e barriers), "Learning" (f vs f_hat per robot and channel, weight norms of all
robots in one view, top individual weights), "Actuation & bus" (voltages, currents,
beta_hat, bus load), "Bus" (latencies per kind, arbitration delays, rates, load and backlog,
weight arrays and their counts; below, the text logs of weight exchanges, deadline misses and
events) when the bus series are given, "Faults & events" when extras or events are given, and "About" (scenario,
metrics, verdicts) when any of them is given: the .rrd alone says what run it is.
"""
from __future__ import annotations

import errno
import os
import shutil
import uuid
from contextlib import ExitStack
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from wmr_cosim.leanimport import without_pandas

from .envelope import envelope_rows
from .trace import Trace, TraceError

__all__ = ["write_rrd", "write_recording", "RrdRecorder", "robot_colors", "Z_NAMES", "TIMELINE", "about_texts", "add_about", "bus_layout"]

TIMELINE = "sim_time"
Z_NAMES = ("z1", "z2", "z31", "z32")
Z_LABELS = ("z1", "z2", "z3,1", "z3,2")
F_NAMES = ("f1", "f2")
U_NAMES = ("u_R", "u_L")
I_NAMES = ("i_R", "i_L")
BETA_NAMES = ("beta1", "beta2")
POSE_NAMES = ("theta",)  # x, y, xd, yd are in /map
BARRIER_COLOR = (220, 50, 50)
MAX_MAP_POINTS = 100_000  # per line strip; longer paths are strided
MAX_MARKER_ROWS = 10_000  # moving position markers: enough for scrubbing, small in the file
MAX_SERIES_ROWS = 20_000  # line series: longer ones are drawn from their min/max envelope

# matplotlib's tab10, so plots and recording agree on colours
_TAB10 = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
          (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def robot_colors(n: int) -> list[tuple[int, int, int]]:
    """One RGB colour per robot (tab10, repeating; robot 4 skips red, which marks barriers)."""
    pal = [c for k, c in enumerate(_TAB10) if k != 3]
    return [pal[k % len(pal)] for k in range(n)]


def _tint(c: Sequence[int], f: float) -> tuple[int, int, int]:
    """Mix a colour with white (f > 0) or black (f < 0)."""
    if f >= 0:
        return tuple(int(round(v + (255 - v) * f)) for v in c)  # type: ignore[return-value]
    return tuple(int(round(v * (1 + f))) for v in c)  # type: ignore[return-value]


def _time_column(t: np.ndarray) -> rr.TimeColumn:
    """sim_time from float seconds, rounded to the nanosecond (Rerun itself would truncate)."""
    ns = np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=ns.astype("timedelta64[ns]"))


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


class RrdRecorder:
    """One recording stream saved to a file; log columns, then `close()`.

    `write_rrd` is the usual entry point; this class is the hook for callers that
    log more (fault counters, events) into the same file. The blueprint must be
    known when the file is opened (Rerun writes it first).
    """

    def __init__(self, path: str | Path, blueprint: rrb.Blueprint | None, *,
                 application_id: str = "wmr-cosim", recording_id: str | None = None,
                 max_rows: int = MAX_SERIES_ROWS):
        self.path = Path(path)
        self.max_rows = int(max_rows)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # pyarrow imports pandas for every list Rerun converts (the blueprint, names, texts): the
        # whole cost of a run's blueprint; not while this recording is written (wmr_cosim.leanimport)
        self._lean = ExitStack()
        self._lean.enter_context(without_pandas())
        rid = recording_id if recording_id is not None else uuid.uuid4().hex
        self.rec = rr.RecordingStream(application_id, recording_id=rid, send_properties=False)
        # into memory, written to the file by Python at close(): a full disk is then an OSError
        # (ENOSPC, one line and exit 3 in the CLI), where rerun's own file sink could block the
        # final flush for ever once its writer thread had died
        self._stream = self.rec.binary_stream()
        self._closed = False
        if blueprint is not None:
            try:
                self.rec.send_blueprint(blueprint, make_active=False, make_default=True)
            except BaseException:
                self._lean.close()
                raise

    # -- generic hooks -------------------------------------------------------------
    def log_scalar_columns(self, entity: str, t: np.ndarray, values: np.ndarray, *,
                           names: Sequence[str] | str | None = None,
                           colors: Sequence[Sequence[int]] | Sequence[int] | None = None,
                           widths: Sequence[float] | float | None = None, points: bool = False) -> None:
        """Send a (T,) or (T, k) array as one Scalars entity over sim_time; styling as static
        (`points`: markers instead of lines, for events such as weight exchanges). Lines of
        more than `max_rows` samples: their min/max envelope (module docstring)."""
        t = np.ascontiguousarray(t, dtype=np.float64)
        v = np.ascontiguousarray(values, dtype=np.float64)
        if v.shape[0] != t.shape[0]:
            raise ValueError(f"{entity}: {v.shape[0]} values for {t.shape[0]} times")
        if not points and t.shape[0] > self.max_rows:
            idx = envelope_rows(v, self.max_rows)
            t, v = t[idx], v[idx]
        if points:
            self.rec.log(entity, rr.SeriesPoints(colors=colors, names=names, marker_sizes=widths), static=True)
        elif names is not None or colors is not None or widths is not None:
            self.rec.log(entity, rr.SeriesLines(colors=colors, widths=widths, names=names), static=True)
        if t.shape[0] == 0:
            return
        self.rec.send_columns(entity, indexes=[_time_column(t)],
                              columns=rr.Scalars.columns(scalars=v))

    def log_events(self, entity: str, t: Sequence[float], texts: Sequence[str],
                   levels: Sequence[str] | None = None) -> None:
        """Send text events (TextLog) over sim_time."""
        if len(t) == 0:
            return
        t = np.ascontiguousarray(t, dtype=np.float64)
        cols = rr.TextLog.columns(text=list(texts), level=list(levels) if levels is not None else None)
        self.rec.send_columns(entity, indexes=[_time_column(t)], columns=cols)

    def log_about(self, about: Mapping[str, tuple[str, str]], prefix: str = "") -> None:
        """Static text documents {name: (text, media type)} -> <prefix>/about/<name>."""
        for name, (text, media) in about.items():
            self.rec.log(f"{prefix}/about/{_part(name)}", rr.TextDocument(text, media_type=media), static=True)

    # -- the trace -------------------------------------------------------------------
    def log_trace(self, trace: Trace, *, bounds: Sequence[float] | None = None, top_k: int = 8,
                  prefix: str = "", label: str = "", shade: float = 0.0, properties: bool = True) -> None:
        """Log the trace's entities (module docstring) under `prefix` (e.g. "/cooperative": a
        comparison recording holds several runs). `label` starts every series name, `shade`
        tints the robot colours (see `_tint`); `properties`: also set the recording name and
        properties from the trace's meta (one run per recording)."""
        P = prefix.rstrip("/")
        lab = f"{label} " if label else ""
        tr = trace.truncated()
        n = tr.n
        t = np.ascontiguousarray(tr.t, dtype=np.float64)
        names = [_part(s) for s in tr.names]
        colors = [_tint(c, shade) if shade else c for c in robot_colors(len(names))]
        l_e = np.asarray(bounds if bounds is not None else tr.l_e, dtype=float).reshape(4)
        rec = self.rec
        col = self.log_scalar_columns
        if properties:
            if tr.meta.get("scenario"):
                rec.send_recording_name(str(tr.meta["scenario"]))
            meta = {k: str(v) for k, v in sorted(tr.meta.items())}
            if meta:
                rec.send_property("wmr_cosim", rr.AnyValues(**meta))

        # map (static paths, moving points)
        rec.log(f"{P}/map", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        step = max(1, int(np.ceil(n / MAX_MAP_POINTS)))
        for r, (nm, c) in enumerate(zip(names, colors)):
            actual = np.stack([tr.x[r, ::step], tr.y[r, ::step]], axis=1)
            desired = np.stack([tr.xd[r, ::step], tr.yd[r, ::step]], axis=1)
            rec.log(f"{P}/map/{nm}/desired", rr.LineStrips2D([desired], colors=[_tint(c, 0.55)], radii=[0.004],
                                                          labels=[f"{lab}{tr.names[r]} desired"], show_labels=False),
                    static=True)
            rec.log(f"{P}/map/{nm}/actual", rr.LineStrips2D([actual], colors=[c], radii=[0.008],
                                                         labels=[f"{lab}{tr.names[r]} actual"], show_labels=False),
                    static=True)
            rec.log(f"{P}/map/{nm}/position", rr.Points2D.from_fields(colors=[c], radii=[0.04],
                                                                     labels=[f"{lab}{tr.names[r]}"], show_labels=True),
                    static=True)
            rec.log(f"{P}/map/{nm}/target", rr.Points2D.from_fields(colors=[_tint(c, 0.55)], radii=[0.025]),
                    static=True)
            if n:
                ms = max(1, int(np.ceil(n / MAX_MARKER_ROWS)))
                tc = [_time_column(t[::ms])]
                pos = np.stack([tr.x[r, ::ms], tr.y[r, ::ms]], axis=1)
                tgt = np.stack([tr.xd[r, ::ms], tr.yd[r, ::ms]], axis=1)
                rec.send_columns(f"{P}/map/{nm}/position", indexes=tc, columns=rr.Points2D.columns(positions=pos))
                rec.send_columns(f"{P}/map/{nm}/target", indexes=tc, columns=rr.Points2D.columns(positions=tgt))

        # barriers: +-l_e lines spanning the run, and |z|/l_e = 1
        if n:
            span = np.array([t[0], t[-1]])
            for j, zn in enumerate(Z_NAMES):
                col(f"{P}/barriers/{zn}", span, np.array([[l_e[j], -l_e[j]]] * 2),
                    names=[f"{lab}+l_e ({Z_LABELS[j]})", f"{lab}-l_e ({Z_LABELS[j]})"], colors=[BARRIER_COLOR] * 2,
                    widths=[1.5, 1.5])
            col(f"{P}/barriers/ratio", span, np.ones(2), names=f"{lab}|z|/l_e = 1", colors=BARRIER_COLOR, widths=1.5)

        for r, (nm, c) in enumerate(zip(names, colors)):
            rn = f"{lab}{tr.names[r]}"
            for j, pn in enumerate(POSE_NAMES):
                col(f"{P}/{nm}/pose/{pn}", t, getattr(tr, pn)[r], names=f"{rn} {pn}", colors=c)
            for j, zn in enumerate(Z_NAMES):
                col(f"{P}/{nm}/z/{zn}", t, tr.z[r, :, j], names=f"{rn} {Z_LABELS[j]}", colors=c, widths=1.5)
            col(f"{P}/{nm}/z_ratio", t, tr.z_ratio[r], names=[f"{rn} |{s}|/l_e" for s in Z_LABELS],
                colors=[_tint(c, f) for f in (-0.35, 0.0, 0.35, 0.6)])
            for j, fn in enumerate(F_NAMES):
                col(f"{P}/{nm}/f/{fn}", t, tr.f[r, :, j], names=f"{rn} f{j + 1} (true)", colors=(190, 190, 190),
                    widths=3.0)
                col(f"{P}/{nm}/fhat/{fn}", t, tr.fhat[r, :, j], names=f"{rn} f̂{j + 1} (NN)", colors=c, widths=1.2)
                col(f"{P}/{nm}/f_err/{fn}", t, np.abs(tr.f[r, :, j] - tr.fhat[r, :, j]), names=f"{rn} |f{j + 1} - f̂{j + 1}|",
                    colors=c if j == 0 else _tint(c, 0.45))
                col(f"{P}/weights/{nm}/w_norm{j + 1}", t, tr.w_norm[r, :, j], names=f"{rn} ‖Ŵ{j + 1}‖",
                    colors=c if j == 0 else _tint(c, 0.45), widths=2.0 if j == 0 else 1.2)
            for j, un in enumerate(U_NAMES):
                col(f"{P}/{nm}/u/{un}", t, tr.u[r, :, j], names=f"{rn} {un} [V]",
                    colors=c if j == 0 else _tint(c, 0.45))
            for j, iname in enumerate(I_NAMES):
                col(f"{P}/{nm}/i/{iname}", t, tr.i[r, :, j], names=f"{rn} {iname} [A]",
                    colors=c if j == 0 else _tint(c, 0.45))
            for j, bn in enumerate(BETA_NAMES):
                col(f"{P}/{nm}/beta/{bn}", t, tr.beta[r, :, j], names=f"{rn} β̂{j + 1}",
                    colors=c if j == 0 else _tint(c, 0.45))
            # individual weights from the snapshots
            m = tr.n_snap
            if m and tr.n_weights and top_k > 0:
                k = min(top_k, tr.n_weights)
                ts = np.ascontiguousarray(tr.w_snap_t, dtype=np.float64)
                for j in range(2):
                    w = tr.w_snap[r, :, :, j]
                    idx = np.sort(np.argsort(-np.abs(w[-1]), kind="stable")[:k])
                    shades = np.linspace(-0.4, 0.5, k)
                    col(f"{P}/weights_top/{nm}/w{j + 1}", ts, w[:, idx].astype(np.float64),
                        names=[f"{rn} Ŵ{j + 1}[{i}]" for i in idx], colors=[_tint(c, float(s)) for s in shades])

        col(f"{P}/bus/load", t, tr.bus_load, names=f"{lab}bus load [%]", colors=(200, 200, 60), widths=1.5)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.rec.flush()
                data = self._stream.read(flush=True) or b""
                self.rec.disconnect()
            finally:
                self._lean.close()
            with open(self.path, "wb") as fh:
                fh.write(data)

    def __enter__(self) -> "RrdRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def about_texts(scenario_toml: str | None = None, metrics: Mapping | None = None,
                verdicts: Mapping[str, bool | str] | None = None,
                verdict_note: str | None = None) -> dict[str, tuple[str, str]]:
    """The /about documents: {name: (text, media type)} for those given. A verdict is True / False
    (PASS / MISS) or its label ("N/A": `verdict_note` says why)."""
    import json

    out: dict[str, tuple[str, str]] = {}
    if scenario_toml is not None:
        out["scenario"] = (str(scenario_toml), rr.MediaType.TEXT)
    if metrics is not None:
        from .metrics import clean_json

        out["metrics"] = (json.dumps(clean_json(dict(metrics)), indent=2) + "\n", rr.MediaType.TEXT)
    if verdicts is not None:
        lines = ["# Verdicts of `wmr-cosim paper`", ""]
        if verdict_note:
            lines += [verdict_note[:1].upper() + verdict_note[1:] + ".", ""]
        lines += [f"- **{ok if isinstance(ok, str) else 'PASS' if ok else 'MISS'}**: {k}" for k, ok in verdicts.items()]
        out["verdicts"] = ("\n".join(lines) + "\n", rr.MediaType.MARKDOWN)
    return out


def _about_tab(names: Sequence[str], prefix: str = "", name: str = "About"):
    views = [rrb.TextDocumentView(name=n, origin=f"{prefix}/about/{n}") for n in names]
    return rrb.Horizontal(*views, name=name)


BUS_LOGS = {  # text logs of the Bus tab: /bus/<name> -> view title
    "exchange_log": "weight exchanges: one row per array (sender, key-frame or delta, frames; each receiver's decision)",
    "deadline_log": "deadline misses and safe stops (per robot, episodes: steps, misses, 0 V from)",
}


def _bus_tab(kinds: Sequence[str], *, with_exchanges: bool, with_events: bool, prefixes: Sequence[str] = ("",),
             logs: Sequence[str] = (), with_counts: bool = False, suffix: str = ""):
    """The "Bus" tab; `prefixes`: one per run (a comparison overlays every run in each view)."""
    def each(*rel: str) -> list[str]:
        return [f"+ {p}/bus/{x}" for p in prefixes for x in rel]

    lat = [rrb.TimeSeriesView(name=f"{k}: latency queued → end of frame [µs] (p50, p90, max per window){suffix}",
                              origin="/", contents=each(f"latency/{_part(k)}")) for k in kinds]
    right = [rrb.TimeSeriesView(name=f"arbitration delay queued → start [µs] (p90, max){suffix}", origin="/",
                                contents=each("arbitration/**")),
             rrb.TimeSeriesView(name=f"frames per second per kind (ID range){suffix}", origin="/", contents=each("rate/**")),
             rrb.TimeSeriesView(name=f"load [%] and backlog [frames queued]{suffix}", origin="/",
                                contents=each("load", "backlog"))]
    if with_exchanges:
        right.append(rrb.TimeSeriesView(name=f"weight arrays: frames, ms queued → delivered (one point each){suffix}",
                                        origin="/", contents=each("weight_exchange/**")))
    if with_counts:
        right.append(rrb.TimeSeriesView(name=f"weight arrays: sent and accepted / not accepted, cumulative{suffix}",
                                        origin="/", contents=each("exchange_counts")))
    top = rrb.Horizontal(rrb.Grid(*lat, grid_columns=2), rrb.Vertical(*right), column_shares=[3, 2])
    texts = [rrb.TextLogView(name=BUS_LOGS[n] + suffix, origin="/", contents=each(n)) for n in BUS_LOGS if n in logs]
    if with_events:
        texts.append(rrb.TextLogView(name=f"events (safe stops, sensor deadlines, node events){suffix}", origin="/",
                                     contents=[f"+ {p}/events" for p in prefixes]))
    if not texts:
        return rrb.Vertical(top, name="Bus")
    return rrb.Vertical(top, rrb.Horizontal(*texts), row_shares=[3, 2], name="Bus")


def make_blueprint(names: Sequence[str], *, with_extras: bool = False, with_events: bool = False,
                   per_robot_f: bool | None = None, about: Sequence[str] = (),
                   bus_kinds: Sequence[str] = (), with_exchanges: bool = False, bus_logs: Sequence[str] = (),
                   with_counts: bool = False) -> rrb.Blueprint:
    """The default layout (see the module docstring)."""
    parts = [_part(s) for s in names]
    if per_robot_f is None:
        per_robot_f = len(parts) <= 4

    map_view = rrb.Spatial2DView(name="xy paths [m] (desired: pale, actual: solid)", origin="/",
                                 contents=["+ /map/**"])
    z_views = [rrb.TimeSeriesView(name=f"{Z_LABELS[j]} with barriers ±l_e", origin="/",
                                  contents=[f"+ /{p}/z/{zn}" for p in parts] + [f"+ /barriers/{zn}"])
               for j, zn in enumerate(Z_NAMES)]
    ratio_view = rrb.TimeSeriesView(name="|z|/l_e (barrier at 1)", origin="/",
                                    contents=[f"+ /{p}/z_ratio" for p in parts] + ["+ /barriers/ratio"])
    tracking = rrb.Horizontal(
        rrb.Vertical(map_view, ratio_view, row_shares=[3, 1]),
        rrb.Grid(*z_views, grid_columns=2),
        column_shares=[2, 3], name="Tracking")

    if per_robot_f:
        f_views = [rrb.TimeSeriesView(name=f"{names[r]}: f{j + 1} (grey) vs f̂{j + 1}", origin="/",
                                      contents=[f"+ /{p}/f/f{j + 1}", f"+ /{p}/fhat/f{j + 1}"])
                   for r, p in enumerate(parts) for j in range(2)]
        f_block = rrb.Grid(*f_views, grid_columns=2)
    else:
        f_views = [rrb.TimeSeriesView(name=f"f{j + 1} (grey) vs f̂{j + 1}, all robots", origin="/",
                                      contents=[c for p in parts for c in (f"+ /{p}/f/f{j + 1}", f"+ /{p}/fhat/f{j + 1}")])
                   for j in range(2)]
        f_block = rrb.Vertical(*f_views)
    learning = rrb.Horizontal(
        f_block,
        rrb.Vertical(
            rrb.TimeSeriesView(name="|f - f̂| (all robots)", origin="/", contents=[f"+ /{p}/f_err/**" for p in parts]),
            rrb.TimeSeriesView(name="weight norms ‖Ŵ1‖, ‖Ŵ2‖ (all robots)", origin="/weights"),
            rrb.TimeSeriesView(name="largest individual weights", origin="/weights_top"),
        ),
        column_shares=[3, 2], name="Learning")

    actuation = rrb.Grid(
        rrb.TimeSeriesView(name="voltages u_R, u_L [V]", origin="/", contents=[f"+ /{p}/u/**" for p in parts]),
        rrb.TimeSeriesView(name="currents i_R, i_L [A]", origin="/", contents=[f"+ /{p}/i/**" for p in parts]),
        rrb.TimeSeriesView(name="β̂", origin="/", contents=[f"+ /{p}/beta/**" for p in parts]),
        rrb.TimeSeriesView(name="bus load [%]", origin="/", contents=["+ /bus/load"]),
        grid_columns=2, name="Actuation & bus")

    tabs = [tracking, learning, actuation]
    if bus_kinds:
        tabs.append(_bus_tab(bus_kinds, with_exchanges=with_exchanges, with_events=with_events, logs=bus_logs,
                             with_counts=with_counts))
    if with_extras or with_events:
        extra: list = []
        if with_extras:
            extra.append(rrb.TimeSeriesView(name="extra series", origin="/extra"))
        if with_events:
            extra.append(rrb.TextLogView(name="events", origin="/events"))
        tabs.append(rrb.Vertical(*extra, name="Faults & events"))
    if about:
        tabs.append(_about_tab(about))
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=0), collapse_panels=True)


def write_recording(path: Path, trace: Trace, **kw) -> None:
    """`write_rrd(trace, path, **kw)`, a full disk raised as the OSError it is (the run's
    storage-error message depends on it)."""
    try:
        write_rrd(trace, path, **kw)
    except RuntimeError as exc:  # rerun's file-writer thread dies on a full disk ("shut down prematurely")
        from .runfiles import FULL_DISK_BYTES  # (not at the top: it imports python-can, which the helper needs not)

        if shutil.disk_usage(Path(path).parent).free < FULL_DISK_BYTES:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from exc
        raise


def write_rrd(trace: Trace, path: str | Path, *, bounds: Sequence[float] | None = None,
              application_id: str = "wmr-cosim", recording_id: str | None = None,
              extra_scalars: Mapping[str, tuple] | None = None,
              events: Iterable[tuple] | None = None, top_k: int = 8, scenario_toml: str | None = None,
              metrics: Mapping | None = None, verdicts: Mapping[str, bool] | None = None,
              max_rows: int = MAX_SERIES_ROWS) -> Path:
    """Write `trace` (valid part) to `path` with the default blueprint. Returns the path.

    bounds:         l_e (4 numbers) for the barrier lines; default the trace's own `l_e`.
    extra_scalars:  {"name": (t, values) or (t, values, series_names)} -> /extra/<name>; names
                    "bus/<quantity>/<kind>" (`Sampler.fault_series`) -> /bus/<quantity>/<kind>
                    and the "Bus" tab, where a `records.sampler.TextLog` (t, texts, levels) is
                    a text log (`BUS_LOGS`: /bus/exchange_log, /bus/deadline_log)
    events:         iterable of (t, text) or (t, text, level) -> /events
    scenario_toml, metrics, verdicts: the run's resolved scenario text, metrics dict and the
                    paper's verdicts -> /about/{scenario,metrics,verdicts} (text documents)
    max_rows:       line series longer than this are drawn from their min/max envelope
    """
    if trace.n < 1:
        raise TraceError("the trace is empty (no samples recorded): nothing to write to a recording")
    extras = dict(extra_scalars or {})
    bus = {k[4:]: extras.pop(k) for k in list(extras) if k.startswith("bus/")}
    ev = list(events or [])
    about = about_texts(scenario_toml, metrics, verdicts)
    kinds = [k.split("/", 1)[1] for k in bus if k.startswith("latency/")]
    bp = make_blueprint(trace.names, with_extras=bool(extras), with_events=bool(ev), about=tuple(about),
                        bus_kinds=kinds, with_exchanges=any(k.startswith("weight_exchange/") for k in bus),
                        bus_logs=[k for k in bus if _is_text_log(bus[k])], with_counts="exchange_counts" in bus)
    with RrdRecorder(path, bp, application_id=application_id, recording_id=recording_id,
                     max_rows=max_rows) as rec:
        rec.log_trace(trace, bounds=bounds, top_k=top_k)
        rec.log_about(about)
        for name, spec in extras.items():
            t, v = spec[0], spec[1]
            series = spec[2] if len(spec) > 2 else name
            rec.log_scalar_columns(f"/extra/{_part(name)}", np.asarray(t), np.asarray(v), names=series)
        for name, spec in bus.items():
            if _is_text_log(spec):
                rec.log_events(f"/bus/{_part(name)}", spec.t, spec.texts, spec.levels)
                continue
            series = spec[2] if len(spec) > 2 else name
            rec.log_scalar_columns("/bus/" + "/".join(_part(p) for p in name.split("/")), np.asarray(spec[0]),
                                   np.asarray(spec[1]), names=series, points=name.startswith("weight_exchange/"),
                                   widths=4.0 if name.startswith("weight_exchange/") else None)
        if ev:
            ev.sort(key=lambda e: e[0])
            rec.log_events("/events", [e[0] for e in ev], [str(e[1]) for e in ev],
                           [str(e[2]) if len(e) > 2 else "INFO" for e in ev])
    return Path(path)


def bus_layout(paths: Iterable[str], prefix: str = "") -> dict:
    """What the "Bus" tab shows (`make_blueprint`'s bus keywords) for a recording's entity paths
    (those under `prefix`: one run of a comparison)."""
    root = f"{prefix}/bus/"
    rel = {p[len(root):] for p in paths if p.startswith(root)}
    return {"bus_kinds": sorted({r.split("/")[1] for r in rel if r.startswith("latency/")}),
            "with_exchanges": any(r.startswith("weight_exchange/") for r in rel),
            "bus_logs": [n for n in BUS_LOGS if n in rel], "with_counts": "exchange_counts" in rel}


def _is_text_log(spec) -> bool:
    return hasattr(spec, "texts")  # records.sampler.TextLog (not imported: the sampler pulls in the controller)


def add_about(path: str | Path, about: Mapping[str, tuple[str, str]], names: Sequence[str]) -> Path:
    """Add /about documents (`about_texts`) to an existing recording written by `write_rrd`
    (the paper's verdicts, known only after every run): the file is rewritten with the same
    recording id, every chunk it had, the new documents and its blueprint with them in the
    "About" tab; written beside `path` and renamed over it. `names`: the trace's robot names."""
    from rerun.chunk import RrdReader

    from .atomic import replaced_atomically

    path = Path(path)
    reader = RrdReader(path)
    recs = reader.recordings()
    if len(recs) != 1:
        raise TraceError(f"{path}: expected one recording, found {len(recs)}")
    chunks = list(reader.stream().collect().stream().to_chunks())
    paths = {ch.entity_path for ch in chunks}
    have = [n for n in ("scenario", "metrics", "verdicts") if f"/about/{n}" in paths or n in about]
    bp = make_blueprint(names, with_extras=any(p.startswith("/extra/") for p in paths),
                        with_events="/events" in paths, about=tuple(have), **bus_layout(paths))
    with replaced_atomically(path) as tmp:
        rec = RrdRecorder(tmp, bp, application_id=recs[0].application_id, recording_id=recs[0].recording_id)
        replaced = {f"/about/{_part(n)}" for n in about}
        rec.rec.send_chunks([ch for ch in chunks if ch.entity_path not in replaced])
        rec.log_about(about)
        rec.close()
    return path
