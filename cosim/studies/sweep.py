"""Sweeps: many runs of one base scenario over axes of its fields (`wmr-cosim sweep`).

A sweep file (TOML; the format is documented in studies/README.md):

    [sweep]
    name = "gamma"                        # letters, digits, _ - .
    base = "../scenarios/paper-cooperative.toml"   # relative to the sweep file
    mode = "grid"                         # grid | zip | random
    samples = 8                           # random: number of points
    seed = 0                              # random: the sampler's seed
    repeat = 1                            # runs per point; > 1: run.seed = base seed + repetition
    metrics = ["robots.*.pos_rms_m", "consensus_spread"]   # plotted in report.md (globs)

    [overrides]                           # set at every point (dotted scenario paths)
    "run.duration" = 20.0

    [axes]                                # dotted scenario paths
    "controller.gamma_w" = [150.0, 300.0, 600.0]            # grid/zip: a list of values
    "bus.weight_encoding" = ["float16", "delta"]
    # random: {uniform = [lo, hi]}, {log_uniform = [lo, hi]}, {integers = [lo, hi]}, {choice = [...]}

Every point is resolved and validated (scenario schema, then `cosim.feasibility`) before any
run starts; a bad one is one line naming the point and the field (exit 2), or, with
`skip_invalid`, a row with status "invalid" while the other points run. Each valid point is an
ordinary run directory DIR/runs/<sha256 of its resolved scenario, 16 hex>; a point whose run
directory already holds a finished run of the same resolved scenario is not run again, so a
killed or repeated sweep continues where it stopped. A point whose run fails is a row with
status "failed" and its one-line error; the sweep goes on.

DIR gets results.csv and results.parquet (one row per point and repetition: the axis values,
status, error, run directory, wall time, and the flattened metrics), sweep.json (the sweep as
resolved), and report.md with a plot of each chosen metric against each axis (DIR/plots/).
The tables are rewritten (atomically) as points finish.
"""
from __future__ import annotations

import fnmatch
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmr_cosim.errors import UserError

from .executor import Executor, RunJob
from ..records.rundir import atomic_write, check_results_dir, results_lock, write_json_atomic

__all__ = ["SweepError", "Sweep", "Point", "load_sweep", "resolve_points", "run_sweep", "flatten"]

MODES = ("grid", "zip", "random")
RANDOM_KINDS = ("uniform", "log_uniform", "integers", "choice")
MAX_POINTS = 100_000
DEFAULT_METRICS = ("robots.*.pos_rms_m", "consensus_spread", "bus.load_pct")
SWEEP_FILES = ("sweep.json", "results.csv", "results.parquet", "report.md")  # what a sweep writes into DIR
SWEEP_DIRS = ("runs", "plots")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_PATH_RE = re.compile(r"^[A-Za-z_]\w*(\[\d+\])?(\.[A-Za-z_]\w*(\[\d+\])?)*$")


class SweepError(UserError, ValueError):
    """A bad sweep file or point: one line naming the field."""


@dataclass(frozen=True)
class Sweep:
    name: str
    base: Path
    mode: str
    axes: dict[str, Any]
    samples: int = 0
    seed: int = 0
    repeat: int = 1
    metrics: tuple[str, ...] = DEFAULT_METRICS
    overrides: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def to_dict(self) -> dict:
        return {"name": self.name, "base": str(self.base), "mode": self.mode, "axes": self.axes,
                "samples": self.samples, "seed": self.seed, "repeat": self.repeat, "metrics": list(self.metrics),
                "overrides": self.overrides}


@dataclass
class Point:
    index: int
    rep: int
    values: dict[str, Any]  # axis path -> value
    scenario: Any = None  # the resolved Scenario, or None if invalid
    error: str | None = None

    @property
    def label(self) -> str:
        vals = ", ".join(f"{k}={_short(v)}" for k, v in self.values.items())
        return f"point {self.index}" + (f" rep {self.rep}" if self.rep else "") + (f" ({vals})" if vals else "")


def _short(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else json.dumps(v) if not isinstance(v, str) else v


# -- the sweep file --------------------------------------------------------------------------

def read_toml(path: Path, error: type[UserError] | None = None) -> dict:
    """A TOML file's data; a missing, unreadable or malformed file is one line (`error`, default SweepError)."""
    error = error or SweepError
    if path.exists() and not path.is_file() and not path.is_dir():  # reading a FIFO would block for ever
        raise error(f"{path}: not a regular file (a FIFO, socket or device)")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({type(exc).__name__})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not TOML ({' '.join(str(exc).split())})") from None


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    return parse_sweep(read_toml(path), path.resolve().parent, source=path)


def parse_sweep(data: dict, base_dir: Path, *, source: Path | None = None) -> Sweep:
    unknown = set(data) - {"sweep", "axes", "overrides"}
    if unknown:
        raise SweepError(f"{sorted(unknown)[0]}: unknown section (expected [sweep], [axes], [overrides])")
    sw = data.get("sweep")
    if not isinstance(sw, dict):
        raise SweepError("sweep: required table ([sweep] with name and base)")
    allowed = {"name", "base", "mode", "samples", "seed", "repeat", "metrics"}
    for k in sw:
        if k not in allowed:
            raise SweepError(f"sweep.{k}: unknown field")
    name = sw.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise SweepError(f"sweep.name: expected a name of letters, digits, _ - . (at most 64), got {name!r}")
    base = sw.get("base")
    if not isinstance(base, str) or not base:
        raise SweepError("sweep.base: required (the base scenario file, relative to the sweep file)")
    base_path = (base_dir / base).resolve() if not Path(base).is_absolute() else Path(base)
    if not base_path.is_file():
        raise SweepError(f"sweep.base: file not found: {base_path}")
    mode = sw.get("mode", "grid")
    if mode not in MODES:
        raise SweepError(f"sweep.mode: expected one of {', '.join(MODES)}, got {mode!r}")

    def integer(key: str, default: int, lo: int, hi: int) -> int:
        v = sw.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise SweepError(f"sweep.{key}: expected an integer in [{lo}, {hi}], got {v!r}")
        return v

    samples = integer("samples", 0, 0, MAX_POINTS)
    seed = integer("seed", 0, 0, 2**63 - 1)
    repeat = integer("repeat", 1, 1, 1000)
    if mode == "random" and samples < 1:
        raise SweepError("sweep.samples: required (>= 1) for mode = \"random\"")
    if mode != "random" and "samples" in sw:
        raise SweepError(f"sweep.samples: only for mode = \"random\" (mode is {mode!r})")
    metrics = sw.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not all(isinstance(m, str) and m for m in metrics):
        raise SweepError("sweep.metrics: expected a list of metric names or globs (e.g. \"robots.*.pos_rms_m\")")
    axes = data.get("axes", {})
    overrides = data.get("overrides", {})
    for sect, tbl in (("axes", axes), ("overrides", overrides)):
        if not isinstance(tbl, dict):
            raise SweepError(f"{sect}: expected a table")
        for k in tbl:
            if not _PATH_RE.match(k):
                raise SweepError(f"{sect}.{k}: not a dotted scenario field path (e.g. \"controller.gamma_w\")")
    if not axes:
        raise SweepError("axes: at least one axis is required")
    for k, v in axes.items():
        _check_axis(k, v, mode)
    if mode == "zip":
        lens = {k: len(v) for k, v in axes.items()}
        if len(set(lens.values())) > 1:
            raise SweepError(f"axes: mode = \"zip\" needs lists of one length, got {lens}")
    _check_duplicates(axes, mode)
    n = _count(mode, axes, samples) * repeat
    if n > MAX_POINTS:
        raise SweepError(f"axes: {n} runs is more than {MAX_POINTS}")
    return Sweep(name=name, base=base_path, mode=mode, axes=axes, samples=samples, seed=seed, repeat=repeat,
                 metrics=tuple(metrics), overrides=overrides, source=source)


def _check_axis(key: str, v: Any, mode: str) -> None:
    p = f"axes.{key}"
    if mode == "random":
        if isinstance(v, list):
            v = {"choice": v}
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in RANDOM_KINDS:
            raise SweepError(f"{p}: expected a list or one of {{{', '.join(k + ' = ...' for k in RANDOM_KINDS)}}}")
        kind, arg = next(iter(v.items()))
        if kind == "choice":
            if not isinstance(arg, list) or not arg:
                raise SweepError(f"{p}.choice: expected a non-empty list")
            return
        if not (isinstance(arg, list) and len(arg) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                                 and math.isfinite(a) for a in arg) and arg[0] < arg[1]):
            raise SweepError(f"{p}.{kind}: expected [lo, hi] with lo < hi, got {arg!r}")
        if kind == "log_uniform" and arg[0] <= 0:
            raise SweepError(f"{p}.log_uniform: needs lo > 0, got {arg[0]!r}")
        if kind == "integers" and not all(isinstance(a, int) for a in arg):
            raise SweepError(f"{p}.integers: expected two integers, got {arg!r}")
        return
    if not isinstance(v, list) or not v:
        raise SweepError(f"{p}: expected a non-empty list of values")


def _value_key(v: Any):
    """Equal scenario values, equal keys (150 and 150.0 are one value)."""
    if isinstance(v, bool):
        return ("bool", v)
    if isinstance(v, (int, float)):
        return ("num", float(v))
    return ("json", json.dumps(v, sort_keys=True, default=str))


def _check_duplicates(axes: dict, mode: str) -> None:
    """A value listed twice would be one run counted as two rows: refused, naming the axis and the value
    (grid: on one axis; zip: the same values at two positions)."""
    if mode == "grid":
        for k, vals in axes.items():
            seen: set = set()
            for v in vals:
                key = _value_key(v)
                if key in seen:
                    raise SweepError(f"axes.{k}: the value {_short(v)} is listed twice (one run, not two; remove one)")
                seen.add(key)
    elif mode == "zip":
        keys = list(axes)
        first: dict = {}
        for i, combo in enumerate(zip(*(axes[k] for k in keys))):
            key = tuple(_value_key(v) for v in combo)
            if key in first:
                vals = ", ".join(f"{k}={_short(v)}" for k, v in zip(keys, combo))
                raise SweepError(f"axes: positions {first[key]} and {i} of mode = \"zip\" are the same point ({vals}); "
                                 "remove one")
            first[key] = i


def _count(mode: str, axes: dict, samples: int) -> int:
    if mode == "random":
        return samples
    if mode == "zip":
        return len(next(iter(axes.values())))
    return math.prod(len(v) for v in axes.values())


def _values(sw: Sweep) -> list[dict[str, Any]]:
    keys = list(sw.axes)
    if sw.mode == "grid":
        return [dict(zip(keys, combo)) for combo in itertools.product(*(sw.axes[k] for k in keys))]
    if sw.mode == "zip":
        return [dict(zip(keys, combo)) for combo in zip(*(sw.axes[k] for k in keys))]
    rng = np.random.default_rng(sw.seed)
    out = []
    for _ in range(sw.samples):
        vals = {}
        for k in keys:
            spec = sw.axes[k] if isinstance(sw.axes[k], dict) else {"choice": sw.axes[k]}
            kind, arg = next(iter(spec.items()))
            if kind == "choice":
                vals[k] = arg[int(rng.integers(len(arg)))]
            elif kind == "uniform":
                vals[k] = float(rng.uniform(arg[0], arg[1]))
            elif kind == "log_uniform":
                vals[k] = float(math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
            else:
                vals[k] = int(rng.integers(arg[0], arg[1], endpoint=True))
        out.append(vals)
    return out


def resolve_points(sw: Sweep) -> list[Point]:
    """Every point (and repetition), resolved and checked; invalid ones carry their one-line error."""
    from ..feasibility import check_feasible
    from ..run import fit_window
    from ..scenario import ScenarioError, load_scenario

    try:
        base = load_scenario(sw.base)
    except ScenarioError as exc:
        raise SweepError(f"sweep.base: {sw.base}: {exc}") from None
    points = []
    for i, vals in enumerate(_values(sw)):
        for rep in range(sw.repeat):
            pt = Point(i, rep, vals)
            over = dict(sw.overrides)
            over.update(vals)
            if sw.repeat > 1:
                over["run.seed"] = int(over.get("run.seed", base.run.seed)) + rep
            try:
                sc = base.with_overrides(over)
                if "run.duration" in over and "run.knowledge_window" not in over:
                    d = sc.run.duration
                    sc = sc.with_overrides({"run.knowledge_window": [0.9 * d, d]})
                sc = fit_window(sc)
                check_feasible(sc)
                pt.scenario = sc
            except UserError as exc:
                pt.error = " ".join(str(exc).split())
            points.append(pt)
    return points


# -- results -----------------------------------------------------------------------------------

def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """Nested metrics -> {"robots.robot1.pos_rms_m": ..., "robots.robot1.z_rms[0]": ...}; numbers, bools,
    strings and None; lists of anything else (events) are left out."""
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(d, list):
        if all(v is None or isinstance(v, (int, float, bool)) for v in d):
            for i, v in enumerate(d):
                out[f"{prefix}[{i}]"] = v
    elif d is None or isinstance(d, (int, float, bool, str)):
        out[prefix] = d
    return out


def _table(rows: list[dict]):
    """A pyarrow table with one type per column (numbers float64, ints int64, bools, else strings)."""
    import pyarrow as pa

    cols: dict[str, list] = {}
    for row in rows:
        for k in row:
            cols.setdefault(k, [])
    arrays = {}
    for k in cols:
        vals = [row.get(k) for row in rows]
        kinds = {type(v) for v in vals if v is not None}
        if kinds <= {bool}:
            arrays[k] = pa.array(vals, type=pa.bool_())
        elif kinds <= {int}:
            arrays[k] = pa.array(vals, type=pa.int64())
        elif kinds <= {int, float}:
            arrays[k] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        else:
            arrays[k] = pa.array([None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in vals],
                                 type=pa.string())
    return pa.table(arrays)


def _write_tables(out: Path, rows: list[dict]) -> None:
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    table = _table(rows)
    atomic_write(out / "results.parquet", lambda fh: pq.write_table(table, fh))
    atomic_write(out / "results.csv", lambda fh: pacsv.write_csv(table, fh))


def _row(sw: Sweep, pt: Point, res: dict | None, run_dir: Path | None, out: Path) -> dict:
    row: dict[str, Any] = {"point": pt.index, "rep": pt.rep}
    for k, v in pt.values.items():
        row[f"axis.{k}"] = v
    if pt.scenario is None:
        row.update(status="invalid", error=pt.error, run_dir=None, wall_s=None)
        return row
    status = res["status"] if res is not None else "pending"
    row.update(status=status, error=res.get("error") if res else None,
               run_dir=str(run_dir.relative_to(out)) if run_dir is not None else None,
               wall_s=res.get("wall_s") if res else None)
    if res is not None and res.get("metrics"):
        for k, v in flatten(res["metrics"]).items():
            row[f"metrics.{k}"] = v
    return row


# -- the sweep --------------------------------------------------------------------------------

class _Progress:
    """The sweep's progress over its runs (`cosim.progress.Progress`: a bar on a terminal, a few
    plain lines otherwise); a failed run is always one line of its own."""

    def __init__(self, total: int, enabled: bool):
        from ..progress import Progress

        self.total, self.n = total, 0
        self.counts = {"ok": 0, "reused": 0, "failed": 0}
        self.bar = Progress("sweep", total, quiet=not enabled, unit="run", line_every=(0.0, 0.0))

    def done(self, label: str, res: dict) -> None:
        self.n += 1
        self.counts[res["status"]] = self.counts.get(res["status"], 0) + 1
        what = res["status"] if res["status"] != "failed" else f"FAILED: {res['error']}"
        if res.get("rerun"):
            what += f" (run again: {res['rerun']})"
        if res["status"] == "failed" or res.get("rerun"):
            self.bar.write(f"  {label}: {what}")
        self.bar.update(self.n, extra=f"{label}: {res['status']}")

    def close(self) -> None:
        self.bar.close()


def run_sweep(path: str | Path, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, skip_invalid: bool = False) -> dict:
    """Run the sweep file `path` into `out`; returns {"rows": [...], "counts": {...}}."""
    sw = load_sweep(path)
    points = resolve_points(sw)
    bad = [p for p in points if p.scenario is None]
    if bad and not skip_invalid:
        p = bad[0]
        more = f" (and {len(bad) - 1} more; --skip-invalid runs the others)" if len(bad) > 1 else ""
        raise SweepError(f"{p.label}: {p.error}{more}")
    # a new or empty --out, or an earlier sweep's: never a run directory or one holding the user's files
    check_results_dir(out, SWEEP_FILES, SWEEP_DIRS, "sweep")
    out = Path(out).resolve()
    with results_lock(out, "sweep"):
        return _run_sweep(sw, points, out, workers=workers, scheduler=scheduler, progress=progress)


def _run_sweep(sw: Sweep, points: list, out: Path, *, workers, scheduler, progress: bool) -> dict:
    """`run_sweep` once the points are resolved and `out` is checked and locked."""
    # the cluster first: a scheduler that cannot be reached (or a cluster that cannot start) is one line
    # before anything is written, so the results of an earlier sweep into `out` stay as they were
    with Executor(workers=workers, scheduler=scheduler) as ex:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "sweep.json", {"sweep": sw.to_dict(), "points": len(points)})
        run_dirs: dict[int, Path] = {}
        jobs: dict[str, RunJob] = {}
        by_dir: dict[str, list[int]] = {}
        for n, p in enumerate(points):
            if p.scenario is None:
                continue
            sha = p.scenario.sha256()
            d = out / "runs" / sha[:16]
            run_dirs[n] = d
            by_dir.setdefault(sha, []).append(n)
            if sha not in jobs:
                jobs[sha] = RunJob(p.scenario.to_toml(), str(d))
        results: dict[int, dict] = {}
        rows_of = lambda: [_row(sw, p, results.get(n), run_dirs.get(n), out) for n, p in enumerate(points)]  # noqa: E731
        _write_tables(out, rows_of())
        prog = _Progress(len(jobs), progress)
        reruns: list[str] = []
        try:
            for sha, res in ex.run_all(jobs):
                for n in by_dir[sha]:
                    results[n] = res
                prog.done(points[by_dir[sha][0]].label, res)
                if res.get("rerun"):
                    reruns.append(f"{run_dirs[by_dir[sha][0]].relative_to(out)}: {res['rerun']}")
                _write_tables(out, rows_of())
        finally:
            prog.close()
    rows = rows_of()
    _write_report(out, sw, rows, reruns)
    # one count per row, as report.md counts (points that resolve to one scenario share its run)
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "reused", "failed", "invalid")}
    return {"rows": rows, "counts": counts, "out": str(out)}


def _write_report(out: Path, sw: Sweep, rows: list[dict], reruns: list[str] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = sorted({k for r in rows for k in r if k.startswith("metrics.")})
    chosen = [c for c in cols if any(fnmatch.fnmatchcase(c[len("metrics."):], pat) for pat in sw.metrics)]
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    ok = [r for r in rows if r["status"] in ("ok", "reused")]
    lines = [f"# Sweep {sw.name}", "", f"Base scenario `{sw.base.name}`, mode {sw.mode}, {len(rows)} runs: "
             + ", ".join(f"{s} {sum(1 for r in rows if r['status'] == s)}" for s in ("ok", "reused", "failed", "invalid")
                         if any(r["status"] == s for r in rows)) + ".", "",
             "Tables: `results.csv`, `results.parquet` (one row per run: `axis.*`, status, `metrics.*`).", ""]
    failed = [r for r in rows if r["status"] in ("failed", "invalid")]
    if failed:
        lines += ["## Failed or invalid points", ""] + [f"- point {r['point']} rep {r['rep']}: {r['error']}"
                                                          for r in failed] + [""]
    if reruns:
        lines += ["## Run again", "", "These run directories held an earlier run that was not whole, so they were "
                  "run again:", ""] + [f"- {r}" for r in reruns] + [""]
    lines += ["## Metrics against each axis", ""]
    for axis in sw.axes:
        xs_all = [r.get(f"axis.{axis}") for r in ok]
        numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs_all)
        cats = sorted({json.dumps(x) for x in xs_all}) if not numeric else []
        for col in chosen:
            pts = [(r.get(f"axis.{axis}"), r.get(col)) for r in ok if isinstance(r.get(col), (int, float))]
            if not pts:
                continue
            fig, axp = plt.subplots(figsize=(5, 3.2))
            if numeric:
                axp.plot([p[0] for p in pts], [p[1] for p in pts], "o")
            else:
                axp.plot([cats.index(json.dumps(p[0])) for p in pts], [p[1] for p in pts], "o")
                axp.set_xticks(range(len(cats)), [c.strip('"') for c in cats])
            axp.set_xlabel(axis)
            axp.set_ylabel(col[len("metrics."):])
            axp.grid(True, alpha=0.3)
            fig.tight_layout()
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{col[len('metrics.'):]}--{axis}") + ".png"
            fig.savefig(plots / name, dpi=90)
            plt.close(fig)
            lines.append(f"![{col[len('metrics.'):]} vs {axis}](plots/{name})")
        lines.append("")
    text = ("\n".join(lines) + "\n").encode()
    atomic_write(out / "report.md", lambda fh: fh.write(text))
