"""The commands of `wmr-cosim` (`cosim.cli` parses the command line and calls one of these with its
arguments): each returns the exit code; a user error is a `UserError` (one line, exit 2, printed by
`cli.main`)."""
from __future__ import annotations

import argparse
import sys
from contextlib import nullcontext
from pathlib import Path

from wmr_cosim.errors import UserError


def _load(path: str, duration: float | None = None, realtime: bool = False, faults: list | None = None,
          key_file: str | None = None):
    from .feasibility import check_feasible
    from .parts import fit_window
    from .scenario import load_scenario

    sc = load_scenario(path, _keys(key_file))
    over = {f"faults.{key}": value for key, value in (faults or [])}
    if duration is not None:
        over["run.duration"] = float(duration)
    if realtime:
        over["run.realtime"] = True
    if over:
        if duration is not None and sc.run.knowledge_window[1] > duration:
            over["run.knowledge_window"] = [0.9 * float(duration), float(duration)]
        sc = sc.with_overrides(over)
    sc = fit_window(sc)
    check_feasible(sc)
    return sc


def _keys(key_file: str | None) -> dict | None:
    """--key-file: authenticated frames with this key (bus/secoc.py); only its path enters the scenario."""
    return {"security.auth": True, "security.key_file": str(Path(key_file).absolute())} if key_file else None


def _cmd_build_fmu(args: argparse.Namespace) -> int:
    if args.can_bus is not None or args.can_example:
        return _cmd_build_lsbus(args)
    import time

    from wmr_cosim.plant_fmus.build import build_all, describe_build, validate

    t0 = time.monotonic()
    # one line (BuildOutputError, PlatformError) for a file as --out or a platform that cannot be built here
    paths = build_all(Path(args.out), force=args.force, platforms=args.platforms)
    rc = 0
    for path in paths:
        problems = validate(path)
        for p in problems:
            print(f"validation: {path.name}: {p}", file=sys.stderr)
        if problems:
            rc = 1
            continue
        print(f"{path}  (valid {describe_build(path)})")
    print(f"built in {time.monotonic() - t0:.1f} s")
    return rc


def _cmd_build_lsbus(args: argparse.Namespace) -> int:
    from wmr_cosim.lsbus_fmus.build import build_bus, validate, write_example

    if args.can_example:
        paths = write_example(Path(args.out), force=args.force)
    else:
        paths = [build_bus(Path(args.out), args.can_bus, args.can_bus_clock, force=args.force)]
    bad = 0
    for path in paths:
        problems = validate(path) if path.suffix == ".fmu" else []
        for p in problems:
            print(f"validation: {path.name}: {p}", file=sys.stderr)
        bad += bool(problems)
        print(f"{path}" + ("  (valid FMI 3.0 co-simulation FMU, FMI-LS-BUS CAN)" if path.suffix == ".fmu" and not
                           problems else ""))
    return 1 if bad else 0


def _cmd_bus_load(args: argparse.Namespace) -> int:
    import json

    from .feasibility import bus_load_tables, step_cycles
    from .scenario import load_scenario

    sc = load_scenario(args.scenario, _keys(args.key_file))
    tables, cycles = bus_load_tables(sc), step_cycles(sc)
    ok = all(t.fits for t in tables) and all(c.fits for c in cycles)

    def cycle_dict(c) -> dict:
        return {"bus": c.bus or "bus", "dt_ns": c.dt_ns, "commands_done_ns": c.commands_done_ns,
                "sensor_wait_ns": c.sensor_wait_ns, "sensors_done_ns": c.sensors_done_ns, "fits": c.fits}

    if args.json:
        d = max(tables, key=lambda t: t.total_pct).to_dict()  # the busiest bus at the top level, as before
        d["scenario"] = str(args.scenario)
        d["step_cycle"] = cycle_dict(max(cycles, key=lambda c: (not c.fits, c.commands_done_ns)))
        d["buses"] = [dict(t.to_dict(), step_cycle=next((cycle_dict(c) for c in cycles if c.bus == t.bus), None))
                      for t in tables]
        d["fits_all"] = ok
        print(json.dumps(d, indent=2))
        return 0 if ok else 1
    for group in _same_tables(tables):
        t = group[0]
        if len(group) > 1:  # identical buses (every robot's local bus): one table, every name
            t = t._replace(bus=f"{group[0].bus} ... {group[-1].bus} ({len(group)} buses, each)")
        print(t.format())
        for c in cycles:
            if c.bus == group[0].bus:
                print(f"{c.format()}: {'fits' if c.fits else 'DOES NOT FIT'}")
        print()
    if len(tables) > 1:
        worst = max(tables, key=lambda t: t.total_pct)
        print(f"{len(tables)} buses; busiest: {worst.bus} at {worst.total_pct:.1f} %: "
              f"{'every bus fits' if ok else 'NOT every bus fits'}")
    return 0 if ok else 1


def _same_tables(tables: list) -> list[list]:
    """Consecutive tables with the same rows (the local buses of identical robots) grouped."""
    groups: list[list] = []
    for t in tables:
        if groups and groups[-1][0].rows == t.rows:
            groups[-1].append(t)
        else:
            groups.append([t])
    return groups


def _volts(r: dict) -> str:
    cmd, app = r["u_cmd_peak_V"], r["u_applied_peak_V"]
    if r.get("commanded") is False:
        return "NEVER COMMANDED"
    return f"u_peak {cmd:.1f} V" if app == cmd else f"u_peak commanded {cmd:.1f} V, applied {app:.3g} V"


def _summary(m: dict) -> str:
    def num(v, fmt: str) -> str:  # real-time plant side: controller-only figures may be unknown (None)
        return format(v, fmt) if isinstance(v, (int, float)) else "n/a"

    rows = []
    for name, r in m["robots"].items():
        pos = r["pos_rms_m"]
        zr = [v for v in (r.get("z_max_ratio") or []) if v is not None]
        rows.append(f"  {name}: pos_rms {pos * 1e3:.3f} mm, max |z|/l_e {num(max(zr) if zr else None, '.3f')}, "
                    f"violations {num(r['constraint_violations'], 'd')}, {_volts(r)}"
                    if pos is not None else f"  {name}: no samples")
    rtf = m.get("rtf")
    # real time: wall_s is the whole run, start-up included, and rtf the step loop's (metrics.json)
    rt_mode = m.get("realtime") is not None
    rows.append(f"  consensus_spread {num(m['consensus_spread'], '.4f')}, bus load {m['bus']['load_pct']:.1f} %, "
                f"wall {m['wall_s']:.1f} s" + (" (start-up included)" if rt_mode else "")
                + (f", rtf {rtf:.1f}" + (" (step loop)" if rt_mode else "") if rtf else ""))
    for line in m.get("failures", []):
        rows.append(f"  FAILED: {line}")
    rt = m.get("realtime")
    if rt:
        j = rt["jitter_us"]
        rows.append(f"  realtime: deadline misses {rt['deadline_misses']} ({100 * rt['deadline_miss_fraction']:.2f} %), "
                    f"jitter p50/p99/max {num(j['p50'], '.0f')}/{num(j['p99'], '.0f')}/{num(j['max'], '.0f')} us, "
                    f"overruns {rt['overruns']}")
    return "\n".join(rows)


def _cmd_run(args: argparse.Namespace) -> int:
    from .records import rrdhelper

    # the recording's writer imports Rerun on another core while the scenario loads and the run
    # goes on (records.rrdhelper); a run that ends without a recording kills it
    with (None if args.realtime else rrdhelper.start()) or nullcontext() as helper:
        return _run(args, helper)


def _run(args: argparse.Namespace, helper) -> int:
    from .records.rundir import check_output, run_inputs

    sc = _load(args.scenario, args.duration, args.realtime, args.fault, args.key_file)
    check_output(Path(args.out), sc=sc, inputs=run_inputs(sc))  # before anything is simulated
    if sc.run.realtime:
        if helper is not None:
            helper.close()  # (no CPU to spare beside real time; its processes write their own recording)
        if args.checkpoint_every is not None:
            raise UserError("--checkpoint-every: not available in real-time mode")
        if args.parallel_nodes:
            raise UserError("--parallel-nodes: for lockstep runs (in real time every node is a process of its own)")
        from .hil.realtime import run_realtime
        from .hil.rtsetup import parse_rt_options
        m = run_realtime(sc, Path(args.out), progress=not args.quiet, rt=parse_rt_options(args.rt))
    elif args.rt:
        raise UserError("--rt: real-time levers need --realtime")
    else:
        knowledge = None
        if sc.run.learning == "static":  # a bad knowledge file is one line before numba is imported
            from wmr_cosim.controller.knowledge import load_knowledge
            knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
        from .run import run_scenario

        from .step.system import serial_reason

        why = serial_reason(sc) if args.parallel_nodes else None
        if why and not args.quiet:
            print(f"--parallel-nodes: this run's nodes answer on one thread: {why}", file=sys.stderr)
        m = run_scenario(sc, Path(args.out), progress=not args.quiet, checkpoint_every=args.checkpoint_every,
                         knowledge=knowledge, helper=helper, parallel_nodes=args.parallel_nodes)
    print(f"{args.out}: {sc.run.name}, {sc.run.duration:g} s")
    print(_summary(m))
    return 1 if m.get("failures") else 0


def _cmd_resume(args: argparse.Namespace) -> int:
    from .run import resume_run

    sc, m = resume_run(Path(args.dir), progress=not args.quiet)
    print(f"{args.dir}: {sc.run.name}, {sc.run.duration:g} s (resumed)")
    print(_summary(m))
    return 1 if m.get("failures") else 0


def _cmd_paper(args: argparse.Namespace) -> int:
    from .studies.experiments import run_paper
    from .records.rundir import check_dir_name

    check_dir_name(args.out)
    m = run_paper(Path(args.out), args.duration, progress=not args.quiet, fresh=args.fresh,
                  log=(lambda *a, **k: None) if args.quiet else print, workers=args.workers, scheduler=args.scheduler)
    print(f"{args.out}/report.md written ({m['wall_s']:.0f} s)")
    scope = m["verdict_scope"]
    if not scope["applies"]:  # below the paper's 500 s: its thresholds judge nothing (not a failure)
        print(f"  verdicts {scope['reason']}")
    for k, status in m["verdict_status"].items():
        print(f"  {status}: {k}")
    return 0  # a MISS is reported, not an exit code (as before): the paper's claims are findings


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .studies.sweep import run_sweep

    res = run_sweep(args.sweep, Path(args.out), workers=args.workers, scheduler=args.scheduler,
                    progress=not args.quiet, skip_invalid=args.skip_invalid)
    c = res["counts"]
    print(f"{args.out}: {len(res['rows'])} runs: ok {c.get('ok', 0)}, reused {c.get('reused', 0)}, "
          f"failed {c.get('failed', 0)}, invalid {c.get('invalid', 0)} (results.csv, results.parquet, report.md)")
    return 1 if c.get("failed", 0) or c.get("invalid", 0) else 0


def _cmd_study(args: argparse.Namespace) -> int:
    from .records.rundir import check_dir_name
    from .studies.study import run_study

    check_dir_name(args.out)
    from .studies.transfer import is_transfer, run_transfer

    if is_transfer(args.study):  # a [transfer] table: the curve of orbit distance (studies/README.md)
        if args.duration is not None or args.exchanges is not None:
            raise UserError("--duration and --exchanges do not apply to a transfer study (its file sets "
                            "learning_duration and static_duration)")
        t = run_transfer(args.study, Path(args.out), progress=not args.quiet, fresh=args.fresh,
                         log=(lambda *a, **k: None) if args.quiet else print, workers=args.workers,
                         scheduler=args.scheduler)
        print(f"{args.out}/report.md written ({t['wall_s']:.0f} s): {t['answer']}")
        return 0
    m = run_study(args.study, Path(args.out), args.duration, progress=not args.quiet, fresh=args.fresh,
                  log=(lambda *a, **k: None) if args.quiet else print, workers=args.workers,
                  scheduler=args.scheduler, exchanges=args.exchanges)
    print(f"{args.out}/report.md written ({m['wall_s']:.0f} s): {m['answer']}")
    for k, ok in m["verdicts"].items():
        print(f"  {'PASS' if ok else 'MISS'}: {k}")
    return 0


def _cmd_export_ssp(args: argparse.Namespace) -> int:
    from .scenario import load_scenario
    from .ssp import NOT_IN_SSP, export_ssp

    sc = load_scenario(args.scenario)
    path = export_ssp(sc, Path(args.out))
    names = ", ".join(rb.name for rb in sc.robots)
    print(f"{path}  (SSP 1.0: {len(sc.robots)} WMRPlant FMI 2.0 components ({names}) with their parameter sets, "
          f"{len(sc.robots) * 11} system connectors (u_R, u_L in; x ... i_L out), default experiment 0 to "
          f"{sc.run.duration:g} s, communication step {sc.run.dt:g} s)")
    print(NOT_IN_SSP)
    return 0


def _cmd_handshake(args: argparse.Namespace) -> int:
    from .hil.handshake import handshake_digest
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)
    digest = f"{handshake_digest(sc):016x}"
    if args.json:
        import json

        from .hil.handshake import VERSION

        print(json.dumps({"scenario": str(args.scenario), "digest": digest, "robots": sc.n_robots,
                          "dt_s": sc.run.dt, "version": VERSION}))
    elif args.args:  # a foreign node's command-line arguments (examples/c_node: $(wmr-cosim handshake --args S))
        print(f"{digest} {sc.n_robots} {sc.run.dt:g}")
    else:
        print(f"scenario digest {digest}  robots {sc.n_robots}  dt {sc.run.dt:g} s")
    return 0


def _cmd_plant(args: argparse.Namespace) -> int:
    from .hil.realtime import run_plant_process

    sc = _load(args.scenario, args.duration, True, key_file=args.key_file)
    if args.out:
        from .records.rundir import check_output, run_inputs

        check_output(Path(args.out), sc=sc, inputs=run_inputs(sc))
    m = run_plant_process(sc, args.bus, Path(args.out) if args.out else None, progress=not args.quiet,
                          start_timeout=args.wait)
    print(_summary(m))
    return 1 if m.get("failures") else 0


def _cmd_controller(args: argparse.Namespace) -> int:
    # a controller node writes no CAN log: keep python-can from importing asammdf (and pandas) for
    # its MF4 writer at `import can`, 0.45 s of the node's start-up here and ~10x that in the
    # emulated SocketCAN guest (tools/vcan-guest)
    sys.modules.setdefault("asammdf", None)
    from .hil.realtime import run_controller_process

    sc = _load(args.scenario, None, True, key_file=args.key_file)
    if not (1 <= args.robot <= sc.n_robots):
        raise UserError(f"--robot: {args.robot} is not a robot of this scenario (1..{sc.n_robots})")
    from .records.rundir import check_file_output

    for opt, path in (("--stats", args.stats), ("--records", args.records)):
        if path is not None:  # checked before the node starts, not found unwritable at its end
            check_file_output(path, what=opt)
    stats = run_controller_process(sc, args.robot - 1, args.bus, idle_timeout=args.idle_timeout,
                                   stats_path=args.stats, records_path=args.records)
    print(" ".join(f"{k}={v}" for k, v in stats.items()))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .compare import compare_runs

    out = compare_runs(args.runs, args.out)
    print(f"{out}: {len(args.runs)} runs (open with: rerun {out})")
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from .review import review_capture, summary_line

    sc = None
    if args.scenario is not None:
        from .scenario import load_scenario

        sc = load_scenario(args.scenario, _keys(args.key_file))
    print(summary_line(review_capture(args.capture, args.out, scenario=sc, window=args.window)))
    return 0


def _cmd_export_log(args: argparse.Namespace) -> int:
    from wmr_cosim.cosim.records.rundir import export_log

    for out in export_log(Path(args.dir), args.to, args.out):  # one file per bus log
        print(out)
    return 0
