"""`wmr-cosim compare RUN_DIR... --out FILE.rrd`: several runs in one Rerun recording.

Each run is read from its run directory (trace.npz, metrics.json, scenario.resolved.toml,
and the bus series and event logs of its trace.rrd) and logged under its own entity prefix,
its run name (`[run] name`; two runs of the same name get their directory names, and a
number if those collide too):

    /<run>/...                  the run's entities as in its trace.rrd (recorder module docstring)
    /<run>/bus/..., /<run>/events   copied from its trace.rrd (`bus_chunks`): latency, arbitration
                                delay, rates, backlog, weight arrays and exchange counts, the
                                exchange and deadline logs, the events (not there: not shown)
    /<run>/about/{scenario,metrics}   its resolved scenario and metrics as text documents
    /about/runs                 which run directory each prefix came from

The blueprint overlays the same quantity of every run in one view: xy paths, z errors
with each run's barriers, |z|/l_e, |f - f_hat|, weight norms, voltages, bus load, and in
the "Bus" tab each bus series. Runs of different robot counts or durations work: a series
one run lacks is simply absent, and the others are shown alone. Series names start with
the run name; run k's robot colours are tinted (run 1 as in its own recording, run 2
darker, run 3 lighter, ...).
"""
from __future__ import annotations

import json
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from wmr_cosim.errors import UserError

from .records.recorder import F_NAMES, Z_LABELS, Z_NAMES, RrdRecorder, _bus_tab, _part, about_texts, bus_layout
from .records.rundir import check_file_output, replaced_atomically
from .records.trace import Trace, TraceError

__all__ = ["CompareError", "RunData", "load_run", "compare_runs", "make_compare_blueprint", "SHADES", "bus_chunks"]

SHADES = (0.0, -0.45, 0.45, -0.7, 0.65, -0.25, 0.25)


class CompareError(UserError):
    """A run directory that cannot be compared, or a bad output path."""


@dataclass
class RunData:
    dir: Path
    name: str
    trace: Trace
    metrics: dict | None
    scenario_toml: str | None


def load_run(run_dir: str | Path) -> RunData:
    d = Path(run_dir)
    if not d.is_dir():
        raise CompareError(f"{d}: not a run directory")
    if not (d / "trace.npz").is_file():
        raise CompareError(f"{d}: no trace.npz (not a finished run directory)")
    try:
        tr = Trace.load_npz(d / "trace.npz")
    except TraceError as exc:
        raise CompareError(f"{d / 'trace.npz'}: {str(exc).splitlines()[0]}") from None
    if tr.n < 1:
        raise CompareError(f"{d / 'trace.npz'}: the trace is empty")
    metrics = None
    if (d / "metrics.json").is_file():
        try:
            metrics = json.loads((d / "metrics.json").read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise CompareError(f"{d / 'metrics.json'}: not JSON ({exc})") from None
    toml = None
    if (d / "scenario.resolved.toml").is_file():
        toml = (d / "scenario.resolved.toml").read_text(encoding="utf-8", errors="replace")
    name = str(tr.meta.get("scenario") or d.name)
    return RunData(d, name, tr, metrics, toml)


BUS_CONTENT = ["+ /bus/**", "- /bus/load", "+ /events"]  # /bus/load comes from trace.npz (`log_trace`)


def bus_chunks(run: RunData, prefix: str, label: str) -> list:
    """The bus series and event logs of the run's trace.rrd, moved under `prefix`; series names
    (static styling) start with `label`. Nothing without a trace.rrd (those views stay empty)."""
    from rerun.chunk import Chunk, RrdReader

    rrd = run.dir / "trace.rrd"
    if not rrd.is_file():
        return []
    try:
        with warnings.catch_warnings():  # (a cut file: a RerunWarning before the error; the error is the line)
            warnings.simplefilter("ignore")
            chunks = list(RrdReader(rrd).stream().filter(content=BUS_CONTENT).to_chunks())
    except Exception as exc:  # noqa: BLE001 - rerun raises several types for a damaged file
        raise CompareError(f"{rrd}: not a readable Rerun recording ({str(exc).splitlines()[0] if str(exc) else exc})") from None
    out = []
    for ch in chunks:
        path = prefix + ch.entity_path
        if not ch.is_static:
            out.append(ch.with_entity_path(path))
            continue
        rb = ch.to_record_batch()
        cols = {}
        for i, name in enumerate(rb.schema.names):
            if name.endswith(":names"):
                cols[name] = [[f"{label} {n}" for n in (v or [])] for v in rb.column(i).to_pylist()]
        if not cols:
            out.append(ch.with_entity_path(path))
            continue
        keep = [i for i, name in enumerate(rb.schema.names) if ":" in name]  # components, not the row ids
        schema = pa.schema([rb.schema.field(i) for i in keep], metadata=rb.schema.metadata)
        arrays = [pa.array(cols[rb.schema.names[i]], type=rb.schema.field(i).type) if rb.schema.names[i] in cols
                  else rb.column(i) for i in keep]
        relabelled = pa.RecordBatch.from_arrays(arrays, schema=schema)
        out.extend(c.with_entity_path(path) for c in Chunk.from_record_batch(relabelled, index=None))
    return out


_PROBE = """
import sys, warnings
warnings.simplefilter("ignore")
from rerun.chunk import RrdReader
for p in sys.argv[2:]:
    try:
        list(RrdReader(p).stream().filter(content=sys.argv[1].split(",")).to_chunks())
    except Exception:
        pass  # the parent reads it again and reports the error in one line
    print(p, flush=True)
"""
PROBE_TIMEOUT_S = 300.0


def probe_recordings(paths: Sequence[Path]) -> None:
    """Read each recording once in a child process before this process does.

    Rerun's reader (Rust) aborts the whole process on some damaged recordings (a panic in one
    of its threads: SIGABRT, no Python exception; one byte flipped in a trace.rrd suffices), so a
    recording from a run directory is first read where a crash costs nothing. CompareError
    (one line) names the recording the child died on, or one whose reading hangs."""
    paths = [str(p) for p in paths]
    if not paths:
        return
    import subprocess
    import sys

    try:
        res = subprocess.run([sys.executable, "-c", _PROBE, ",".join(BUS_CONTENT), *paths], capture_output=True,
                             text=True, timeout=PROBE_TIMEOUT_S, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        done = (exc.stdout or b"").decode(errors="replace").splitlines() if isinstance(exc.stdout, bytes) \
            else (exc.stdout or "").splitlines()
        bad = paths[min(len(done), len(paths) - 1)]
        raise CompareError(f"{bad}: not a readable Rerun recording (reading it took more than "
                           f"{PROBE_TIMEOUT_S:g} s)") from None
    if res.returncode == 0:
        return
    done = res.stdout.splitlines()
    bad = paths[min(len(done), len(paths) - 1)]
    how = _exit_text(res.returncode)
    raise CompareError(f"{bad}: a damaged Rerun recording (Rerun's reader crashed on it: {how})")


def _exit_text(rc: int) -> str:
    import signal

    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def unique_names(runs: Sequence[RunData]) -> list[str]:
    """Run names, made unique: a shared name becomes the directory name, then gets a number."""
    names = [r.name for r in runs]
    out: list[str] = []
    for r in runs:
        cand = r.dir.name if names.count(r.name) > 1 else r.name
        base, i = cand, 2
        while cand in out:
            cand, i = f"{base}-{i}", i + 1
        out.append(cand)
    return out


def make_compare_blueprint(runs: Sequence[tuple[str, Sequence[str]]], paths: Sequence[str] = ()) -> rrb.Blueprint:
    """runs: (prefix, robot names) per run; `paths`: the bus entities logged (the "Bus" tab shows
    what any run has). One view per quantity, every run in it."""
    P = [(prefix, [_part(s) for s in names]) for prefix, names in runs]

    def each(fmt: str) -> list[str]:
        return [f"+ {pre}/{fmt.format(r=r)}" for pre, rs in P for r in rs]

    map_view = rrb.Spatial2DView(name="xy paths [m], every run", origin="/",
                                 contents=[f"+ {pre}/map/**" for pre, _ in P])
    z_views = [rrb.TimeSeriesView(name=f"{Z_LABELS[j]} with barriers ±l_e, every run", origin="/",
                                  contents=each("{r}/z/" + zn) + [f"+ {pre}/barriers/{zn}" for pre, _ in P])
               for j, zn in enumerate(Z_NAMES)]
    ratio = rrb.TimeSeriesView(name="|z|/l_e (barrier at 1), every run", origin="/",
                               contents=each("{r}/z_ratio") + [f"+ {pre}/barriers/ratio" for pre, _ in P])
    tracking = rrb.Horizontal(rrb.Vertical(map_view, ratio, row_shares=[3, 1]), rrb.Grid(*z_views, grid_columns=2),
                              column_shares=[2, 3], name="Tracking")
    ferr = [rrb.TimeSeriesView(name=f"|f{j + 1} - f̂{j + 1}|, every run", origin="/", contents=each("{r}/f_err/" + fn))
            for j, fn in enumerate(F_NAMES)]
    learning = rrb.Horizontal(
        rrb.Vertical(*ferr),
        rrb.TimeSeriesView(name="weight norms ‖Ŵ1‖, ‖Ŵ2‖, every run", origin="/",
                           contents=[f"+ {pre}/weights/**" for pre, _ in P]),
        name="Learning")
    actuation = rrb.Grid(
        rrb.TimeSeriesView(name="voltages u_R, u_L [V], every run", origin="/", contents=each("{r}/u/**")),
        rrb.TimeSeriesView(name="currents i_R, i_L [A], every run", origin="/", contents=each("{r}/i/**")),
        rrb.TimeSeriesView(name="bus load [%], every run", origin="/", contents=[f"+ {pre}/bus/load" for pre, _ in P]),
        grid_columns=2, name="Actuation & bus")
    about = rrb.Tabs(rrb.TextDocumentView(name="runs", origin="/about/runs"),
                     *[rrb.TextDocumentView(name=f"{pre.lstrip('/')}: {what}", origin=f"{pre}/about/{what}")
                       for pre, _ in P for what in ("scenario", "metrics")], name="About")
    tabs = [tracking, learning, actuation]
    layouts = [bus_layout(paths, pre) for pre, _ in P]
    kinds = sorted({k for lay in layouts for k in lay["bus_kinds"]})
    if kinds:
        tabs.append(_bus_tab(kinds, with_exchanges=any(lay["with_exchanges"] for lay in layouts),
                             with_events=any(f"{pre}/events" in paths for pre, _ in P), prefixes=[pre for pre, _ in P],
                             logs=sorted({n for lay in layouts for n in lay["bus_logs"]}),
                             with_counts=any(lay["with_counts"] for lay in layouts), suffix=", every run"))
    return rrb.Blueprint(rrb.Tabs(*tabs, about, active_tab=0), collapse_panels=True)


def check_out(out: str | Path, run_dirs: Sequence[str | Path] = ()) -> Path:
    """`out` if the comparison of `run_dirs` may be written there, else one line (exit 2): a name not
    ending in .rrd, and `rundir.check_file_output`'s refusals: a directory, a path that cannot be
    written, a file in one of the runs compared or in any run directory (which holds only what its
    run wrote; `wmr-cosim paper` writes its comparisons beside its run directories)."""
    out = Path(out)
    if out.suffix.lower() != ".rrd":
        raise CompareError(f"--out {out}: the comparison is a Rerun recording and must end in .rrd")
    check_file_output(out, inputs=[("one of the runs compared", d) for d in run_dirs])
    return out


def compare_runs(run_dirs: Sequence[str | Path], out: str | Path, *, recording_id: str | None = None,
                 verdicts: dict | None = None, top_k: int = 0, probe: bool = True,
                 verdict_note: str | None = None) -> Path:
    """Write `out` (.rrd): every run of `run_dirs` under its own prefix (module docstring).

    `probe`: read the runs' recordings in a child process first (`probe_recordings`); `paper`
    leaves it out for the recordings its own runs just wrote.

    `out` is checked first (`check_out`), all inputs are read before anything is written; the
    file is written beside `out` and renamed over it, so a failure leaves no half-written
    recording (an OSError writing it: `rundir.storage_error`, exit 3)."""
    out = check_out(out, run_dirs)
    if not run_dirs:
        raise CompareError("compare: give at least one run directory")
    runs = [load_run(d) for d in run_dirs]
    if probe:
        probe_recordings([r.dir / "trace.rrd" for r in runs if (r.dir / "trace.rrd").is_file()])
    names = unique_names(runs)
    prefixes = ["/" + _part(n) for n in names]
    bus = [bus_chunks(r, p, n) for r, p, n in zip(runs, prefixes, names)]
    paths = {ch.entity_path for chs in bus for ch in chs}
    bp = make_compare_blueprint([(p, r.trace.names) for p, r in zip(prefixes, runs)], sorted(paths))
    with replaced_atomically(out) as tmp:
        rid = recording_id or uuid.uuid4().hex
        with RrdRecorder(tmp, bp, recording_id=rid) as rec:
            rec.rec.send_recording_name("compare: " + ", ".join(names))
            table = ["# Runs in this recording", "", "| prefix | run | directory |", "| --- | --- | --- |"]
            for k, (pre, name, run) in enumerate(zip(prefixes, names, runs)):
                rec.log_trace(run.trace, prefix=pre, label=name, shade=SHADES[k % len(SHADES)], top_k=top_k,
                              properties=False)
                rec.log_about(about_texts(run.scenario_toml, run.metrics), prefix=pre)
                rec.rec.send_chunks(bus[k])
                table.append(f"| `{pre}` | {run.name} | `{run.dir.name}` |")
            if verdicts:
                table += ["", *about_texts(verdicts=verdicts, verdict_note=verdict_note)["verdicts"][0].splitlines()]
            rec.rec.log("/about/runs", rr.TextDocument("\n".join(table) + "\n", media_type=rr.MediaType.MARKDOWN),
                        static=True)
    return out


def paper_pairs(runs: dict[str, Path]) -> dict[str, list[Path]]:
    """The comparisons `wmr-cosim paper` writes: file name -> run directories."""
    pairs = {"compare-cooperative-vs-decentralized.rrd": ["cooperative", "decentralized"]}
    for name in runs:
        if name.startswith("exchange-") and name.endswith("-cooperative"):
            stem = name[:-len("-cooperative")]
            if f"{stem}-decentralized" in runs:
                pairs[f"compare-{stem}.rrd"] = [name, f"{stem}-decentralized"]
    return {f: [runs[n] for n in names] for f, names in pairs.items() if all(n in runs for n in names)}


def write_paper_recordings(out: Path, runs: dict[str, Path], verdicts: dict, note: str | None = None) -> list[Path]:
    """After `paper`: the verdicts (PASS / MISS / N/A, `note` why N/A) into every run's trace.rrd,
    and the comparison recordings."""
    from .records.recorder import add_about

    for d in runs.values():
        if (d / "trace.rrd").is_file() and (d / "trace.npz").is_file():
            add_about(d / "trace.rrd", about_texts(verdicts=verdicts, verdict_note=note),
                      Trace.load_npz(d / "trace.npz").names)
    return [compare_runs(dirs, Path(out) / fname, verdicts=verdicts, probe=False, verdict_note=note)
            for fname, dirs in paper_pairs(runs).items()]
