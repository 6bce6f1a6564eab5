"""`wmr-cosim`: FMI co-simulation of cooperating wheeled mobile robots over CAN FD.

Commands:
  paper      run the paper's experiments (500 s each) and write DIR/report.md with figures
  run        run one scenario into a run directory (trace.rrd, metrics.json, bus.log.gz, ...)
  resume     continue a run started with --checkpoint-every after a crash or kill
  plant      real-time: only the plant FMUs and the bus bridge (controllers elsewhere)
  controller real-time: one robot's controller node on a bus
  bus-load   worst-case CAN bus load of a scenario (no simulation)
  sweep      many runs over axes of scenario fields, on Dask (results table + report)
  study      the paper's experiment design on a study's robots (studies/diverse-trajectories)
  compare    several run directories in one Rerun recording, the same quantities overlaid
  export-log convert a run's CAN log to another format (.mf4, .asc, .blf, .log, .log.gz)
  review     a CAN capture (candump .log/.log.gz, .asc, .blf, .mf4: can0, vcan0, a run's log) as a Rerun recording
  handshake  the scenario digest a real-time node announces (for a foreign ECU's HELLO frame)
  build-fmu  build and validate the WMRPlant FMUs (FMI 2.0 and 3.0; --can-bus N: the WMRCanBus
             LS-BUS Bus Simulation FMU; --can-example: it with two example Network FMUs)
  export-ssp the scenario's plants as an SSP 1.0 package (FMUs, parameter sets, connections)

Exit codes: 0 done; 1 bus-load over its limit, an invalid FMU (build-fmu), a run that
finished but a robot never received a valid command or (real time) lost its controller
process during the steps or ran more than half its steps on held commands (over the
python-can-remote relay, without injected faults: more than 5 %) (metrics.json "failures",
one FAILED line each), or a bug (a traceback); 2 a user error (bad scenario, knowledge file, bus URL, arguments, --out, a
directory without a usable checkpoint, a scenario the bus or the machine cannot carry), one
line on stderr, checked before simulating; 3 the output could not be written (disk full, I/O
error), one line, the previous results untouched; 130 interrupted (SIGINT), 143 terminated
(SIGTERM): the staging directory and the lock are removed, the previous results untouched (a
checkpoint is kept for resume). 3 is also a real-time process whose bus went away
(the relay stopped), or no room for a shm:// ring: one line; the plant side's run directory then holds the steps done,
marked incomplete (metrics.json "complete": false), and `run --realtime` whose controller
process died before the steps (one line, nothing written). Plant and controllers started on
different scenarios: one line, exit 2 on both sides.

Faults: `run --fault KEY=VALUE` (repeatable) sets a field of the scenario's [faults]
section (scenarios/README.md): KEY is the dotted path below [faults], VALUE a TOML value
(a bare word is a string), e.g.

    --fault loss.sensor=0.05 --fault loss.command=0.05 --fault bitflip.weight=0.01
    --fault weight_parity=0.5 --fault command_timeout=0.05
    --fault 'silent=[{node="controller:2", start=10.0, stop=11.0}]'
    --fault 'babble={id=0x100, rate_hz=2000, start=5.0, stop=6.0}'

Checkpoints: `run --checkpoint-every S` stages the run in DIR/checkpoint/ and saves the
whole co-simulation there every S simulated seconds (atomically: written to a temporary
file and renamed); `resume DIR` continues from the last checkpoint and gives the same
result, bit for bit, as an uninterrupted run (cosim/checkpoint.py).
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import signal
import sys

from wmr_cosim.errors import StorageError, UserError
from wmr_cosim.leanimport import import_can_lean

from .commands import (_cmd_build_fmu, _cmd_bus_load, _cmd_compare, _cmd_controller, _cmd_export_log,
                       _cmd_export_ssp, _cmd_handshake, _cmd_paper, _cmd_plant, _cmd_resume, _cmd_review,
                       _cmd_run, _cmd_study, _cmd_sweep)

# errno of an OSError that means "the output could not be written" (exit 3, not a traceback)
_STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})


class Terminated(BaseException):
    """SIGTERM: unwinds like KeyboardInterrupt, so every staging directory and lock is cleaned."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints usage + error otherwise)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def _fault(text: str) -> tuple[str, object]:
    """--fault KEY=VALUE: (KEY, VALUE as TOML, or the bare word as a string)."""
    import tomllib

    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. loss.sensor=0.05), got {text!r}")
    if not all(part and all(c.isalnum() or c in "_-[]" for c in part) for part in key.split(".")):
        raise argparse.ArgumentTypeError(f"{key!r} is not a field path below [faults] (e.g. loss.sensor)")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError):
        return key, value.strip()


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of worker processes, got {text!r}") from None
    if not 1 <= n <= 1024:
        raise argparse.ArgumentTypeError(f"must be between 1 and 1024, got {n}")
    return n


MAX_SECONDS = 1e6  # = scenario.MAX_DURATION (not imported: the parser stays light); tests check it


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds, got {text}")
    if not 0 < v <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"must be > 0 s and at most {MAX_SECONDS:g} s, got {text}")
    return v


def _experiment_options(p: argparse.ArgumentParser) -> None:
    """--fresh, --workers, --scheduler, --quiet of `paper` and `study`."""
    p.add_argument("--fresh", action="store_true",
                   help="re-run every experiment (default: reuse finished runs of the identical scenario in DIR)")
    p.add_argument("--workers", type=_workers, default=None,
                   help="runs in parallel on an embedded Dask cluster (default: one per core; 1: one after the other)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="an existing Dask scheduler instead")
    p.add_argument("--quiet", action="store_true", help="no progress output")


BUS_HELP = ("bus URL: virtual://NAME, remote://127.0.0.1:PORT (python-can-remote), socketcan://IF (vcan0, can0), "
            "shm://NAME (shared memory on this machine, hosted by `python -m wmr_cosim.bus.shm NAME`)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="wmr-cosim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("paper", help="run the paper's experiments and write DIR/report.md")
    p.add_argument("--out", default="results/paper", help="output directory (default: results/paper)")
    p.add_argument("--duration", type=_positive, default=None, help="seconds per experiment (default: 500)")
    _experiment_options(p)
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser("run", help="run one scenario into a run directory")
    p.add_argument("scenario", help="scenario TOML file (see scenarios/README.md)")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--duration", type=_positive, default=None, help="override run.duration [s]")
    p.add_argument("--realtime", action="store_true", help="pace the steps to the wall clock (HIL mode)")
    p.add_argument("--rt", action="append", default=[], metavar="KEY=VALUE",
                   help="real-time lever (repeatable): transport=shm|relay, sched=auto|fifo|other, priority=N, "
                        "pin=none|split, mlock=auto|on|off, gc=quiet|auto, spin_us=N, bus_spin_us=N, nodelay=on|off "
                        "(docs/realtime.md)")
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="KEY=VALUE",
                   help="set a [faults] field, e.g. loss.sensor=0.05 (repeatable; see scenarios/README.md)")
    p.add_argument("--checkpoint-every", type=_positive, default=None, metavar="SECONDS",
                   help="save the whole co-simulation in DIR/checkpoint/ every SECONDS of simulated time "
                        "(resume with: wmr-cosim resume DIR)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="authenticate command and weight frames with the key in FILE (hex, chmod 600; bus/secoc.py)")
    p.add_argument("--parallel-nodes", action="store_true",
                   help="run the controller steps on a second thread: the same results, sooner, but the thread "
                        "holds a second core (fault-free lockstep runs; docs/compiled-step.md)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("resume", help="continue a checkpointed run (run --checkpoint-every) in DIR")
    p.add_argument("dir", metavar="DIR", help="the run directory (its checkpoint is in DIR/checkpoint/)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_resume)

    p = sub.add_parser("plant", help="real-time plant side only: FMUs + bus bridge")
    p.add_argument("--scenario", required=True)
    p.add_argument("--bus", required=True, help=BUS_HELP)
    p.add_argument("--duration", type=_positive, default=None)
    p.add_argument("--out", default=None, help="run directory for metrics.json, trace.rrd and the CAN log (bus.log.gz)")
    p.add_argument("--wait", type=_positive, default=10.0,
                   help="seconds to wait for the controllers: their HELLO, then their 'ready' heartbeats (default: 10)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="authenticate command and weight frames with the key in FILE (hex, chmod 600; bus/secoc.py)")
    p.set_defaults(func=_cmd_plant)

    p = sub.add_parser("controller", help="real-time: one robot's controller node")
    p.add_argument("--scenario", required=True)
    p.add_argument("--robot", type=int, required=True,
                   help="robot number, 1-based as in the scenario (robot1 ...); the DBC counts from 0: "
                        "--robot 1 sends CMD_00 (0x020) and reads SENS_00 (0x080)")
    p.add_argument("--bus", required=True, help=BUS_HELP)
    p.add_argument("--idle-timeout", type=_positive, default=5.0,
                   help="exit after this many seconds without a SYNC frame (default 5); at once, exit 0, "
                        "on the plant side's END frame")
    p.add_argument("--stats", default=None, metavar="FILE", help="also write the node's counters to FILE as JSON")
    p.add_argument("--records", default=None, metavar="FILE",
                   help="also write the node's telemetry (z, f^, beta^, weights, events) to FILE (.npz)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="authenticate command and weight frames with the key in FILE (hex, chmod 600; bus/secoc.py)")
    p.set_defaults(func=_cmd_controller)

    p = sub.add_parser("bus-load", help="worst-case CAN bus load of a scenario (exit 1 if over 50 %%)")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="authenticate command and weight frames with the key in FILE (hex, chmod 600; bus/secoc.py)")
    p.set_defaults(func=_cmd_bus_load)

    p = sub.add_parser("sweep", help="many runs over axes of scenario fields (Dask), into DIR/results.*")
    p.add_argument("sweep", help="sweep file (TOML; see studies/README.md)")
    p.add_argument("--out", required=True, help="sweep directory (run directories in DIR/runs/)")
    p.add_argument("--workers", type=_workers, default=None,
                   help="worker processes of the embedded Dask cluster (default: one per core; 1: no Dask)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (instead of --workers)")
    p.add_argument("--skip-invalid", action="store_true",
                   help="record points that do not validate as rows with status 'invalid' and run the others")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("study", help="a study's learning, static and exchange runs, offline errors, report.md "
                                     "(a [transfer] file: the curve of transfer against orbit distance)")
    p.add_argument("study", help="study directory (with study.toml) or study file; see studies/README.md")
    p.add_argument("--out", required=True, help="output directory (one run directory per experiment)")
    p.add_argument("--duration", type=_positive, default=None,
                   help="seconds per run (default: study.toml's duration, else the scenarios')")
    p.add_argument("--exchanges", choices=("cyclic", "derangements"), default=None,
                   help="the exchange runs (default: the study file's, cyclic)")
    _experiment_options(p)
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("compare", help="several runs in one Rerun recording (each under its run name)")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories (trace.npz, metrics.json, ...)")
    p.add_argument("--out", required=True, metavar="FILE.rrd", help="the recording to write")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("review", help="a CAN capture of the robots' bus (can0, vcan0, a run's log) as a Rerun "
                                      "recording: decoded through the DBC, per robot, with the Bus tab")
    p.add_argument("capture", metavar="CAPTURE",
                   help="candump .log or .log.gz (candump -L can0), .asc, .blf or .mf4; or a run directory (its log)")
    p.add_argument("--out", required=True, metavar="FILE.rrd", help="the recording to write")
    p.add_argument("--scenario", default=None, metavar="S",
                   help="the scenario the robots ran: their names (else robot1.. for the DBC's robot 0..), the bus "
                        "bit rates for the load, the HELLO digest to expect")
    p.add_argument("--window", type=_positive, default=0.1, metavar="SECONDS",
                   help="window of the frame rates and the bus load (default 0.1 s)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="with --scenario: its key (authenticated commands and weight arrays, bus/secoc.py)")
    p.set_defaults(func=_cmd_review)

    p = sub.add_parser("export-log", help="convert a run's CAN log (e.g. candump .log -> .mf4 for asammdf/CANape)")
    p.add_argument("dir", metavar="RUN_DIR", help="the run directory")
    p.add_argument("--to", required=True, metavar="FORMAT", help="mf4, asc, blf, log or log.gz")
    p.add_argument("--out", default=None, metavar="FILE", help="output file (default: beside the run's log, RUN_DIR/bus.FORMAT; one file per bus log)")
    p.set_defaults(func=_cmd_export_log)

    p = sub.add_parser("handshake", help="the scenario digest, robot count and dt a node announces in its HELLO frame")
    p.add_argument("scenario", help="scenario TOML file")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--json", action="store_true",
                     help='machine-readable: {"scenario", "digest" (16 hex digits), "robots", "dt_s", "version"}')
    how.add_argument("--args", action="store_true",
                     help="the three values alone, DIGEST ROBOTS DT, as a foreign node's arguments (examples/c_node)")
    p.set_defaults(func=_cmd_handshake)

    p = sub.add_parser("export-ssp", help="the scenario's plants as an SSP 1.0 package (FMUs, parameter sets, connections)")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", required=True, metavar="FILE.ssp", help="the SSP to write (replaced atomically)")
    p.set_defaults(func=_cmd_export_ssp)

    p = sub.add_parser("build-fmu", help="build and validate DIR/WMRPlant.fmu (FMI 2.0) and DIR/WMRPlant-fmi3.fmu "
                       "(FMI 3.0), or the LS-BUS FMUs")
    p.add_argument("--out", default="build", help="output directory (default: build)")
    p.add_argument("--force", action="store_true", help="rebuild even if sources are unchanged")
    p.add_argument("--platforms", default=None, metavar="LIST",
                   help="binaries to build, comma-separated: this machine's platform (e.g. linux64) and win64 "
                        "(mingw-w64); default: this machine's")
    p.add_argument("--can-bus", type=int, metavar="N", help="build DIR/WMRCanBus.fmu, the FMI-LS-BUS CAN FD Bus "
                   "Simulation FMU with terminals Node1..NodeN, instead of the plant")
    p.add_argument("--can-bus-clock", choices=("countdown", "triggered"), default="countdown",
                   help="Tx clocks of the bus's terminals (triggered: for fmu-manipulation-toolbox containers; "
                   "file WMRCanBus-triggered.fmu)")
    p.add_argument("--can-example", action="store_true", help="the bus (triggered, 2 terminals), two example Network "
                   "FMUs and bus+nodes.json for `fmucontainer -container bus+nodes.json -fmi 3` (docs/lsbus.md)")
    p.set_defaults(func=_cmd_build_fmu)
    return ap


# commands whose SIGTERM unwinds like Ctrl-C (Terminated), so that their staging directories,
# locks and temporary files are removed (the controller process keeps the default: its parent,
# `run --realtime`, stops it)
_SIGTERM_UNWINDS = ("run", "resume", "paper", "study", "plant", "sweep", "compare", "export-log", "build-fmu",
                    "review", "export-ssp")


def _left_behind(command: str) -> str:
    if command in ("compare", "export-log", "build-fmu", "review", "export-ssp"):
        return "nothing partial is left, earlier files are untouched"
    return "unfinished run removed (a checkpoint stays for resume), earlier results are untouched"


def _on_sigterm(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one unwinding; a second SIGTERM does not cut the cleanup
    raise Terminated


def _one_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def entry() -> None:
    """The `wmr-cosim` command: `main`, then the exit with its code.

    Before the exit, every object is moved out of the garbage collector's reach (`gc.freeze`):
    the interpreter's shutdown otherwise runs full collections over numba's and Rerun's object
    graphs, 0.3 s of a 1.5 s short run (`python -X importtime` and perf, docs/benchmarks.md). The
    shutdown still runs atexit handlers and finalizers; only cycles are left for the OS to free."""
    code = main(exiting=True)
    import gc

    gc.freeze()
    sys.exit(code)


def main(argv: list[str] | None = None, *, exiting: bool = False) -> int:
    """Run one command; its exit code. `exiting` (the command line, `entry`): once the command is
    done, SIGINT and SIGTERM are ignored until the process exits, so that a signal in the last
    moments (the interpreter's shutdown takes 0.1-0.3 s) cannot turn a finished, committed run
    into exit 130/143, whose meaning is "the unfinished run was removed"."""
    import_can_lean()
    ap = build_parser()
    args = ap.parse_args(argv)
    old = None
    if args.command in _SIGTERM_UNWINDS and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        try:
            old = signal.signal(signal.SIGTERM, _on_sigterm)
        except ValueError:  # not the main thread
            old = None
    try:
        rc = int(args.func(args) or 0)
        if exiting:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)
            old = None
        return rc
    except UserError as exc:  # the one user-error root (wmr_cosim.errors): one line, exit 2
        print(f"wmr-cosim: error: {_one_line(exc)}", file=sys.stderr)
        return int(getattr(exc, "exit_code", 2))  # 3: the bus went away during a real-time run (BusLost)
    except StorageError as exc:  # the output could not be written: one line, exit 3
        print(f"wmr-cosim: error: {_one_line(exc)}", file=sys.stderr)
        return 3
    except OSError as exc:
        if exc.errno not in _STORAGE_ERRNOS:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"wmr-cosim: error: {where}{os.strerror(exc.errno).lower()} while writing the output; "
              "the previous results are untouched", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"wmr-cosim: interrupted: {_left_behind(args.command)}", file=sys.stderr)
        return 130
    except Terminated:
        print(f"wmr-cosim: terminated (SIGTERM): {_left_behind(args.command)}", file=sys.stderr)
        return 143
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    entry()
