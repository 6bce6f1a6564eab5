"""The run directory: the one atomic write, staging, the directory swap, locks, and the files of a run.

DIR/
    trace.rrd                Rerun recording with its default blueprint
    metrics.json             see `records.metrics`
    bus.log                  candump log of every frame on the bus (or the `[bus] log` name)
    scenario.resolved.toml   the scenario with every default filled in
    trace.npz                the numpy trace (for reports and plots; no pickle)
    orbits.npz               NN inputs X and true f over the last 10 % (offline approximation checks)
    knowledge.npz + .json    learning runs: W_bar over the knowledge window
    final_state.npz          the state at the end: FMU outputs y (R, 9) and serialized FMU
                             states, weights W (R, N, 2), beta (R, 2), step k
    .wmr-run.json            the manifest, written last: run id, finish time, the files the run wrote
                             and their sizes
    checkpoint/              only while a checkpointed run is unfinished (`cosim.checkpoint`)

Where. `resolve_out(DIR)` is the directory the user sees: a symlinked DIR (or a symlinked
parent) is followed once, so the results land in the symlink's target, and everything else
(staging, lock, the old run set aside) lives beside that target, on its file system. A
mount point cannot be swapped and is refused.

Staging and the swap. A run writes into a hidden sibling `.NAME.partial-XXXXXXXX`
(`stage_dir`), never into DIR. `commit` fsyncs the staged files, writes the manifest last
(the stage is now complete), then swaps *directories*: `renameat2(RENAME_EXCHANGE)` where the
kernel and file system have it (one atomic step; the old run is then at the stage's name),
else `rename(DIR, .NAME.old-XXXXXXXX)` + `rename(stage, DIR)`. Only then is the old run
discarded (`discard_old`): the files a run wrote are deleted, anything else found in it (a
file the user put there during the run) is moved into the new DIR, or kept with a warning.

States a crash can leave, and what `recover` (run under the lock before the next run or
resume into DIR) does with them:

    DIR old, .partial-X incomplete (no manifest)     remove the stage          -> old run
    DIR old, .partial-X complete (crash before swap) remove the stage          -> old run
    DIR new, .partial-X = old run (after exchange)   discard it                -> new run
                                                     (commit renames it .old-X at once)
    DIR missing, .old-X and .partial-X complete      rename the stage to DIR   -> new run
    DIR missing, .old-X, no complete stage           rename .old-X back to DIR -> old run
    DIR new, .old-X (crash before the discard)       discard it                -> new run

so DIR always holds one whole run (the old or the new one) after `recover`. A stage is
removed only by a process holding DIR's lock (`run_lock`), i.e. when no live run owns it.

What is never done: delete a file the run did not write (`check_output` refuses a DIR holding
foreign files or the run's own inputs, before anything is simulated), follow a symlink
inside a run directory (lstat, O_NOFOLLOW; a symlink in DIR is refused).

Every file written on its own goes through `atomic_write`: a temporary file in the same
directory, flushed (and fsynced where asked), renamed over the target. Nothing here knows an
engine: the writers take the trace, arrays and dicts.
"""
from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import numpy as np
from wmr_cosim.controller import Knowledge, save_knowledge

from wmr_cosim.bus.log import SUFFIXES as LOG_FORMATS, LogError, convert_log, log_suffix, run_logs

from .atomic import STORAGE_ERRNOS, replaced_atomically, storage_error

# the parts (each re-exported here: `rundir` is the one name callers import from)
from .runfiles import (DirectoryLocked, MANIFEST, OutputError, RUN_FILES, SCRATCH, atomic_write,
                       run_files, run_inputs, write_json_atomic)
from .outcheck import (_export_of,  # noqa: F401 (re-exported)
                       check_dir_name, check_file_output, check_output, check_results_dir,
                       enclosing_run, estimate_bytes, incomplete_run, log_epoch_of, read_manifest, record_sizes,
                       resolve_out)
from .staging import commit, exchange, lock_dir, recover, results_lock, run_lock, stage_dir  # noqa: F401

__all__ = ["RUN_FILES", "MANIFEST", "SCRATCH", "run_files", "run_lock", "atomic_write", "write_json_atomic", "stage_dir",
           "commit", "lock_dir", "results_lock", "write_run_files", "DirectoryLocked", "OutputError", "resolve_out",
           "check_output", "check_results_dir", "enclosing_run", "incomplete_run", "record_sizes", "recover", "run_inputs",
           "check_dir_name", "check_file_output", "replaced_atomically", "read_manifest", "log_epoch_of", "estimate_bytes", "storage_error", "STORAGE_ERRNOS"]


def write_run_files(stage: Path, *, sc, trace, metrics: dict, recording_id: str, orbits: dict | None = None,
                    final: dict | None = None, knowledge: Knowledge | None = None,
                    extra_scalars: dict | None = None, events=None, helper=None) -> None:
    """Write the files of a finished run into `stage` (bus.log is already there if logged).

    `trace` is truncated to its samples here; `metrics` gets a "knowledge" entry if
    `knowledge` is given; metrics.json is written last. `helper`: a `rrdhelper.RrdHelper` that
    writes the recording (else, or if it cannot, this process does)."""
    trace = trace.truncated()
    if trace.n:
        trace.save_npz(stage / "trace.npz")
        resolved = stage / "scenario.resolved.toml"
        kw = dict(bounds=list(sc.controller.l_e), recording_id=recording_id, extra_scalars=extra_scalars or None,
                  events=list(events) if events else None, metrics=metrics,
                  scenario_toml=resolved.read_text(encoding="utf-8") if resolved.exists() else sc.to_toml())
        if helper is None or not helper.write(stage, **kw):
            from .recorder import write_recording  # rerun (0.4 s of imports) only where a recording is written

            write_recording(stage / "trace.rrd", trace, **kw)
    if orbits is not None:
        atomic_write(stage / "orbits.npz", lambda fh: np.savez_compressed(fh, **orbits))
    if final is not None:
        atomic_write(stage / "final_state.npz", lambda fh: np.savez(fh, **final))
    if not (stage / "scenario.resolved.toml").exists():
        sc.dump_resolved(stage / "scenario.resolved.toml")
    if knowledge is not None:
        save_knowledge(stage / "knowledge", knowledge)
        metrics["knowledge"] = {"file": "knowledge.npz", "window": list(knowledge.window),
                                "samples": knowledge.samples}
    write_json_atomic(stage / "metrics.json", metrics)


# -- exporting a run's CAN logs ------------------------------------------------------------

def export_log(run_dir: str | Path, fmt: str, out: str | Path | None = None) -> list[Path]:
    """Convert a run's CAN logs into format `fmt` (mf4, asc, blf, log, log.gz); returns the files.

    Each log is written beside itself with its stem (bus-local-1.log.gz -> bus-local-1.asc: an
    export goes with its run, `rundir._export_of`), or the one log of a single-bus run to `out`,
    which must not be a file of a run or lie in another run's directory (`rundir.check_file_output`).
    Every output is checked before anything is written and converted into a temporary file beside
    it; the files are renamed into place only when every log has converted."""
    suffix = "." + fmt.strip().lower().lstrip(".")
    if suffix not in LOG_FORMATS:
        raise LogError(f"--to {fmt}: unknown log format; use one of {', '.join(s[1:] for s in LOG_FORMATS)}")
    logs = run_logs(run_dir)
    epoch = log_epoch_of(logs[0][0])  # the run's time base: an MF4 starts at it, on simulated seconds
    if out is not None and len(logs) > 1:
        raise LogError(f"--out {out}: {run_dir} holds {len(logs)} CAN logs, one per bus ({logs[0][0].name} ... "
                       f"{logs[-1][0].name}); leave out --out to export each beside its log")
    jobs = []
    for src, channel in logs:
        dst = Path(out) if out is not None else src.with_name(src.name[:-len(log_suffix(src.name))] + suffix)
        if log_suffix(dst.name) != suffix:
            raise LogError(f"--out {dst}: the name must end in {suffix} (the format of --to)")
        if dst.resolve() == src.resolve():
            raise LogError(f"{src}: is already {suffix}")
        check_file_output(dst, exports_of=run_dir)
        jobs.append((src, channel, dst))
    with ExitStack() as stack:
        for src, channel, dst in jobs:
            tmp = stack.enter_context(replaced_atomically(dst, suffix=".tmp" + suffix))
            try:
                convert_log(src, tmp, channel, epoch=epoch)
            except OSError as exc:
                if exc.errno in STORAGE_ERRNOS:
                    raise  # writing the export: exit 3 (replaced_atomically)
                raise _unreadable(src, exc) from None
            except (ValueError, EOFError) as exc:
                raise _unreadable(src, exc) from None
    return [dst for _, _, dst in jobs]


def _unreadable(src: Path, exc: BaseException) -> LogError:
    why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return LogError(f"{src}: cannot be read as {log_suffix(src.name)} ({why})")
