"""Real-time (HIL) mode: the communication step paced to the wall clock.

The same step as lockstep mode (docs/design.md, "One communication step"), with the bus a
real python-can bus instead of the modelled one and the controllers anywhere on it:

    plant process                                   controller process (one per robot)
    -------------                                   ----------------------------------
    wait until t_k = t0 + k dt (serving frames      NodePort.drain(): on SYNC(k) + own
      in bus.recv, then a 0.3 ms spin)              sensor frame the ControllerNode
    send SYNC(k), every robot's sensor frame   -->  computes and sends CMD(k); at its
    collect CMD(k) until t_k + dt - 0.2 ms     <--  period its weight segments (paced,
      (own ID only, step k or k+1; otherwise the    below); neighbours' segments are
      last command is held: deadline miss; 0 V      folded in as they arrive; sensor
      after [faults] command_timeout)               deadline and hold as in lockstep
    doStep every FMU, record, write bus.log

The plant side is a step loop (`cosim.hil.engine.Engine`) under the wall clock
(`cosim.hil.wallclock.WallClock`: pacing, slips, the deadline, GC in slack time); its plants,
bridge and sampler are assembled by `cosim.assembly.assemble_plant`, and its bridge and the
controllers' nodes are the compiled ones of lockstep (`cosim.step.bridge`, `cosim.step.node`).

Measured per run (metrics.json "realtime"): step start jitter (actual - scheduled)
p50/p90/p99/max in us, deadline misses per robot, stale commands (for an older step: late),
duplicates, commands more than a step ahead, IDs outside the scenario, safe stops,
overruns (a step's work ended after the next step's start), slips, the command latency
SYNC sent -> own command received per robot, the real-time factor, frames seen by kind,
and the modelled CAN FD load/latency of those frames (the compiled bus model, used
for statistics only: the frames seen in a step are enqueued and the step advanced).

Keeping the loops on time in Python (the levers of `cosim.hil.rtsetup`, `--rt KEY=VALUE`):
  * the bus between the processes of `run --realtime` is shared memory (`bus.shm`, a futex
    wake-up) rather than the python-can-remote relay's two websocket hops;
  * every process runs SCHED_FIFO (plant above controllers) with its memory locked, where the
    OS permits (one line where it does not);
  * each controller process warms its node up (numba kernel, weight coder) before its
    "ready" heartbeats (its HELLO goes out before the warm-up: the plant side sees it at once);
  * automatic garbage collection is off inside the loops (setup objects frozen, a
    young-generation collection in slack time at most every 0.5 s);
  * the controller's bus has acceptance filters for the node's IDs: kernel filters on
    SocketCAN, relay-side on python-can-remote, so other robots' traffic costs nothing;
  * weight segments wait in a priority-aware transmit queue (`PacedTx`): never before a
    command, once the node is idle after it, about as fast as the scenario's CAN FD bus
    would carry them and every exchange within one weight period;
  * waits end at their timeout: python-can-remote and SocketCAN buses wait in select();
    the plant's in-process bus is python-can's own VirtualBus; buses that cannot (the
    project's FastVirtualBus: CPython 3.11 SimpleQueue.get(timeout)) are polled.

Entry points (``cosim.cli``):

``run_plant_process(sc, bus_url, out_dir)``
    ``wmr-cosim plant``: FMUs + bus bridge only; waits for a frame (heartbeat) from every
    robot's controller first. Writes metrics.json, bus.log, trace.rrd, trace.npz and
    scenario.resolved.toml into ``out_dir`` (if given; the controllers' records stay with
    them: `wmr-cosim controller --records FILE`).
``run_controller_process(sc, robot, bus_url)``
    ``wmr-cosim controller``: one ControllerNode on a NodePort; its HELLO at once, heartbeats
    after its warm-up until the first SYNC, then runs until the plant side's END frame
    (`cosim.hil.endframe`: exit 0 at once), SIGTERM or ``idle_timeout`` s without a SYNC.
``run_realtime(sc, out_dir)``
    ``wmr-cosim run --realtime``: for ``virtual://`` scenarios a ``shm://`` bus hosted by this
    process (or, with ``--rt transport=relay``, a python-can-remote relay on 127.0.0.1 in a
    thread of this process, the plant on the relay's virtual channel), one controller OS
    process per robot (``python -m wmr_cosim.cosim.cli controller``) on it, the plant loop
    here. For ``remote://``, ``socketcan://`` and ``shm://`` URLs the same processes on that bus.

Injected faults (`[faults]` loss, delay, ...): the same manipulator as lockstep's, in front of
each process's bus, on that process's own transmissions (`cosim.faults.RealtimeFaults`: the
controllers' `controller_faults`, the plant side's `FaultWallClock`); only a babbler faster
than the wire is refused (`check_realtime_scenario`). The reactions (watchdog, sensor
wait/hold, neighbour timeout, parity, re-entry) are the same as in lockstep. The node is
built as every node is built (`cosim.step.nodeview.make_node`).

Records: each controller process records its own telemetry (`records.controller_record`,
`--records FILE`); `run_realtime` merges the records into the plant side's trace and writes
one recording, knowledge.npz/.json, final_state.npz and consensus_spread
(`merge_controller_records`, `learned_records`, `final_state`). A controller process that
dies during the steps is an ERROR event and a failure of the run (exit 1); before them,
`ControllerDied` (exit 3).

The controller side never looks at the interface type: it gets its bus from
``bus.open_bus(url, can_filters=...)`` and nothing else differs between a virtual bus,
python-can-remote and SocketCAN hardware.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus
from wmr_cosim.bus.url import parse_bus_url, start_remote_server

from wmr_cosim.errors import StorageError, UserError

from . import rtsetup
from .wallclock import BusLost, ControllersMissing
from .handshake import ScenarioMismatch
from ..records.controller_record import RecordError, load_record
from ..records.rundir import (
    SCRATCH,
    commit,
    run_files,
    run_lock,
    stage_dir,
    write_json_atomic,
)
from .rtsetup import RtOptions
from ..scenario import Scenario

from .common import ControllerDied, NoPlant, _exit_text, check_realtime_scenario, close_bus, plant_claim
from .controller import PacedTx, acceptance_filters, run_controller_process, warm_up
from .plant import (PlantLoop, run_plant_process, warm_up_plant, _incomplete, _run_plant)

__all__ = ["BusLost", "ControllerDied", "ControllersMissing", "NoPlant", "PacedTx", "PlantLoop", "ScenarioMismatch",
           "acceptance_filters", "close_bus", "run_controller_process", "run_plant_process", "run_realtime", "warm_up"]

COLLECT_S = 30.0  # s the controllers get after the run to write their counters and records (then SIGKILL)
END_GRACE_S = 3.0  # s the controllers get to end on the END frame by themselves before the SIGTERM (harmless if it comes)
SWITCH_INTERVAL_S = 5e-4  # GIL hand-over while the relay's threads share the plant's process (default 5 ms)


class _Controllers:
    """One `wmr-cosim controller` OS process per robot; never outlives its owner."""

    def __init__(self, sc: Scenario, scenario_file: Path, bus_url: str, workdir: Path, idle_timeout: float,
                 rt: RtOptions | None = None):
        self.sc = sc
        self.rt = rt or RtOptions()
        self.workdir = workdir
        self.procs: list[subprocess.Popen] = []
        self.stats_files = [workdir / f"controller{r + 1}.json" for r in range(sc.n_robots)]
        self.record_files = [workdir / f"controller{r + 1}.npz" for r in range(sc.n_robots)]
        self.err_files = [workdir / f"controller{r + 1}.stderr" for r in range(sc.n_robots)]
        self.loop: PlantLoop | None = None  # set once the run has started (`tolerate`)
        self.died: dict[int, str] = {}  # robot -> why, for processes that died during the run
        self.died_t: dict[int, float] = {}  # robot -> simulated time the death was noticed [s]
        self.cmds = [[sys.executable, "-m", "wmr_cosim.cosim.cli", "controller", "--scenario", str(scenario_file),
                      "--robot", str(r + 1), "--bus", bus_url, "--idle-timeout", f"{idle_timeout:g}",
                      "--stats", str(self.stats_files[r]), "--records", str(self.record_files[r])]
                     for r in range(sc.n_robots)]

    def start(self) -> None:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[rtsetup.ENV] = self.rt.env()  # the same levers in every controller process
        for r, (cmd, errf) in enumerate(zip(self.cmds, self.err_files)):
            with open(errf, "wb") as err:
                try:
                    self.procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                                       stderr=err, env=env))
                except OSError as exc:  # (the interpreter not executable for this user, no processes left, ...)
                    raise ControllerDied(f"controller process of {self.sc.robots[r].name} cannot start: "
                                         f"{cmd[0]}: {exc.strerror or exc}; nothing written") from None

    def _last_error(self, r: int) -> str:
        try:
            lines = [ln for ln in self.err_files[r].read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def tolerate(self, loop: PlantLoop) -> None:
        """From now on (every controller was present) a dying controller is an event, not an abort:
        the plant bridge's watchdog stops its robot and the other robots go on."""
        self.loop = loop

    def check(self) -> None:
        """Before the run: raise if a controller process has died. During it: record the death
        (an ERROR event at the current step, once per robot)."""
        for r, p in enumerate(self.procs):
            rc = p.poll()
            if rc is None or rc == 0 or r in self.died:
                continue
            why = self._last_error(r).removeprefix("wmr-cosim: error: ") or _exit_text(rc)
            name = self.sc.robots[r].name
            if self.loop is None:
                err = UserError if rc == 2 else ControllerDied  # 2: the child reported a user error
                raise err(f"controller process of {name} failed before the run: {why}; nothing written")
            self.died[r] = why
            b = self.loop.system.bridge
            self.died_t[r] = b.k * b.dt
            b.event(b.k * b.dt, f"{name}: controller process died ({why}); the watchdog stops the robot", "ERROR")

    def stop(self, timeout: float = 5.0, grace: float = 0.0) -> None:
        """`grace` seconds for the nodes to end by themselves (after the plant side's END), then SIGTERM
        (the node ends its loop and writes its counters), then SIGKILL what is left."""
        end_by = time.monotonic() + grace
        for p in self.procs:
            try:
                p.wait(max(0.0, end_by - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def failures(self) -> list[str]:
        """One line per controller process that died during the run (metrics.json "failures")."""
        return [f"{self.sc.robots[r].name}: controller process died at t = {self.died_t[r]:.3f} s ({why}); "
                "the watchdog stopped the robot, the others ran on" for r, why in sorted(self.died.items())]

    def records(self) -> dict:
        """The controllers' records (`records.controller_record`), after `collect`: {"records": {r: arrays},
        "missing": {name: why}}; a dead controller's record is missing (it writes it on its way out)."""
        recs, missing = {}, {}
        for r, f in enumerate(self.record_files):
            name = self.sc.robots[r].name
            try:
                recs[r] = load_record(f, self.sc, r)
            except RecordError as exc:
                missing[name] = f"controller process died ({self.died[r]})" if r in self.died else str(exc)
        return {"records": recs, "missing": missing}

    def collect(self) -> dict[int, dict]:
        self.stop(timeout=COLLECT_S, grace=END_GRACE_S)
        out = {}
        for r, f in enumerate(self.stats_files):
            try:
                out[r] = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
        return out


def run_realtime(sc: Scenario, out_dir: str | Path, *, progress: bool = False, start_timeout: float = 60.0,
                 rt: RtOptions | None = None) -> dict:
    """`wmr-cosim run --realtime`: controllers in their own OS processes, the plant loop here.

    virtual://NAME: shared-memory rings (`bus.shm`, hosted by this process; `rt.transport`
    "shm", the default) or a python-can-remote server on 127.0.0.1 (free port; "relay") carry
    the bus between the processes. remote://..., socketcan://... and shm://...: that bus (for
    real hardware start the controllers where they run with `wmr-cosim controller` and this
    machine's plant side with `wmr-cosim plant`). `rt`: the levers of `cosim.hil.rtsetup`.
    """
    out_dir = Path(out_dir)
    check_realtime_scenario(sc)
    parse_bus_url(sc.bus.url)
    with run_lock(out_dir):
        return _run_realtime(sc, out_dir, progress=progress, start_timeout=start_timeout, rt=rt or RtOptions())


def _quiet_relay_threads() -> None:
    """The relay thread that feeds a client whose connection broke (a controller process killed
    mid-run) ends with an OSError, which Python would print as a traceback into the run's stderr;
    the run reports that death itself (an ERROR event, one line). Other threads' exceptions print
    as before."""
    hook = threading.excepthook
    if getattr(hook, "wmr_quiet_relay", False):
        return

    def quiet(args):
        if (args.thread is not None and args.thread.name.endswith("(_send_to_client)")
                and issubclass(args.exc_type, OSError)):
            return
        hook(args)
    quiet.wmr_quiet_relay = True
    threading.excepthook = quiet


def _shm_host(sc: Scenario, name: str | None = None):
    """A shm:// bus hosted by this process for the run's controllers and plant (`bus.shm`).
    ShmNoRoom (no memory for the ring, no inode left in /dev/shm): StorageError, exit 3."""
    from wmr_cosim.bus.shm import ShmHost, ShmNoRoom, shm_available

    ok, why = shm_available()
    if not ok:
        raise UserError(f"--rt transport=shm: {why} (use --rt transport=relay)")
    if name is None:
        name = re.sub(r"[^A-Za-z0-9_.\-]", "_", sc.run.name[:40]) + f"-{uuid.uuid4().hex[:8]}"
    try:
        return ShmHost(name)
    except ShmNoRoom as exc:
        raise StorageError(f"bus.url shm://{name}: {exc}; nothing written") from None
    except can.CanError as exc:
        raise UserError(f"bus.url shm://{name}: {exc}") from None


def _shm_hosted(name: str) -> bool:
    """A live host has shm://NAME (a ring whose host died is not: the next host reclaims it)."""
    from wmr_cosim.bus.shm import hosted

    return hosted(name)


def _run_realtime(sc: Scenario, out_dir: Path, *, progress: bool, start_timeout: float, rt: RtOptions) -> dict:
    url = sc.bus.url
    scheme = parse_bus_url(url).scheme
    stage = stage_dir(out_dir)
    # the controllers' files: scratch of the stage (a SIGKILL leaves them where the next run into
    # DIR removes the stage, never in /tmp for ever; `commit` drops them)
    work = stage / SCRATCH
    work.mkdir()
    server = None
    host = None
    claim = None
    ctrls: _Controllers | None = None
    setup = before = None
    try:
        # the plant side's warm-up first, at normal priority (at SCHED_FIFO it would starve others)
        warm_up_plant(sc)
        # the levers before the relay's threads and the controllers start: with SCHED_RESET_ON_FORK
        # they start SCHED_OTHER (the controllers set themselves up after their warm-up)
        before = rtsetup.snapshot()
        setup = rtsetup.apply(rt, "plant", bus_url=url, quiet=not progress)
        release = rtsetup.releaser(before, setup)
        scenario_file = sc.dump_resolved(stage / "scenario.resolved.toml")
        plant_bus = None
        if scheme == "virtual" and rt.transport == "shm":
            host = _shm_host(sc)
            bus_url = host.url
        elif scheme == "shm" and not _shm_hosted(parse_bus_url(url).channel):
            host = _shm_host(sc, parse_bus_url(url).channel)  # nobody hosts shm://NAME: this run does
            bus_url = url
        elif scheme == "virtual":
            # the relay runs in this process; the plant sits on its virtual channel (no websocket hop):
            # 25-30 % less command latency than a relay process with the plant as one more client.
            # python-can's own VirtualBus (queue.Queue): its timed recv ends at its timeout (`selectable`)
            channel = f"wmr-rt-{uuid.uuid4().hex[:8]}"
            _quiet_relay_threads()
            server = start_remote_server(0, channel=channel, mode="thread")
            bus_url = server.url

            def plant_bus():
                return VirtualBus(channel=channel, fd=True, preserve_timestamps=True)
        else:
            bus_url = url
        claim = plant_claim(bus_url)  # one plant side per shm:// bus, before any controller starts
        # children: idle timeout long enough for every one of them to start; they are stopped with SIGTERM
        ctrls = _Controllers(sc, scenario_file, bus_url, work, idle_timeout=max(10.0, start_timeout), rt=rt)
        ctrls.start()
        swi = sys.getswitchinterval()
        if server is not None:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        lost: BusLost | None = None
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=ctrls.check,
                           collect=ctrls.collect, plant_bus=plant_bus, started=ctrls.tolerate, rt=rt, setup=setup,
                           records=ctrls.records, dead=lambda: set(ctrls.died), release=release, warmed=True)
        except BusLost as exc:  # a remote:// or socketcan:// bus that went away (the relay thread here cannot)
            if not exc.written:
                raise
            lost, m = exc, exc.metrics
        finally:
            sys.setswitchinterval(swi)
        m["realtime"]["controller_processes_died"] = {sc.robots[r].name: why for r, why in sorted(ctrls.died.items())}
        m["failures"] = list(m.get("failures", [])) + ctrls.failures()  # the run did not do what was asked: exit 1
        m["realtime"]["relay"] = (f"python-can-remote on {server.url} (thread of the plant process)"
                                  if server is not None else
                                  f"{host.url} (shared memory, hosted by the plant process)" if host is not None else None)
        _controller_setups(m, ctrls, progress)
        write_json_atomic(stage / "metrics.json", m)
        commit(stage, out_dir, run_files(sc))
        if lost is not None:
            raise _incomplete(lost, out_dir) from None
        return m
    except BaseException:
        if ctrls is not None:  # first: the controllers write their files into the stage until they end
            ctrls.stop(timeout=3.0)
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        if ctrls is not None:
            ctrls.stop(timeout=3.0)  # (a no-op for processes that have ended)
        if setup is not None:
            release()  # (done already after the last step) this process goes on: no FIFO, no locked memory
        if server is not None:
            server.stop()
        if claim is not None:
            claim.release()
        if host is not None:
            host.stop()
        shutil.rmtree(work, ignore_errors=True)


def _controller_setups(m: dict, ctrls: _Controllers, progress: bool) -> None:
    """The controllers' `rtsetup.apply` results into realtime.process_setup; what the OS refused them, one line."""
    rt = m["realtime"]
    ps = rt.setdefault("process_setup", {})
    notes = set()
    for name, cs in (rt.get("controllers") or {}).items():
        if "process_setup" in cs:
            ps[name] = cs["process_setup"]
            notes.update(cs["process_setup"].get("notes") or ())
    if notes and progress:
        print("wmr-cosim: controllers' real-time set-up: " + "; ".join(sorted(notes)), file=sys.stderr)

