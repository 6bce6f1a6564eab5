"""Parsing and checking the scenario's sections: plant, security, faults, run, controller, bus,
robots and trajectories, graph, barriers and consensus; every error a `ScenarioError` naming its field.

Part of `cosim.scenario` (its docstring gives the format and the checks); called by its `_parse`."""
from __future__ import annotations

import math
import typing
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from wmr_cosim.bus.config import BusConfig
from wmr_cosim.bus.secoc import KeyFileError, SecurityConfig, load_key
from wmr_cosim.controller.params import ControllerParams, RBFSpec
from wmr_cosim.controller.trajectory import KINDS as TRAJECTORY_CLASSES, PLACEMENT as TRAJECTORY_PLACEMENT, \
    make_trajectory as _make_trajectory, placement_fields as _placement_fields
from wmr_cosim.plant_fmus.reference import MAX_SUBSTEPS, PlantParams

from .faults import BABBLE_PAYLOADS, FOREIGN_KINDS, Babble, FaultConfig, ForeignWeights, Silence, parse_node

from .scenario_fields import DEFAULT_X3_OFFSET, FMI_VERSIONS, LEARNING_MODES, MAX_ROBOTS, MAX_STEPS, MIN_TRAJECTORY_SPEED, PAPER_ROBOTS, PlantConfig, RobotConfig, RunConfig, ScenarioError, TRAJECTORY_KINDS, _MAX_RBF_SIZE, _NAME_RE, _ROBOT_NAME_RE, _build_dataclass, _call_validate, _convert, _describe, _no_unknown, _table

def _parse_plant(raw: Any) -> PlantConfig:
    """[plant]: only `fmi`; a robot's plant parameters are robots[i].plant (said when one is given here)."""
    tbl = _table(raw, "plant")
    for k in tbl:
        if k != "fmi" and k in {f.name for f in fields(PlantParams)}:
            raise ScenarioError(f"plant.{k}", f"unknown field ([plant] selects the FMU: fmi; a robot's plant "
                                f"parameters go in robots[i].plant.{k})")
    pc = _build_dataclass(PlantConfig, tbl, "plant")
    if pc.fmi not in FMI_VERSIONS:
        raise ScenarioError("plant.fmi", f"expected 2 (the FMI 2.0 plant FMU) or 3 (the FMI 3.0 one), got {pc.fmi}")
    return pc


def _check_substeps(robots: list[RobotConfig], run: RunConfig) -> None:
    """The FMU cuts each step into ceil(dt / h_max) RK4 substeps and refuses more than
    `MAX_SUBSTEPS` (plant_fmus/c/config.h) in its first doStep: refused here instead."""
    for k, rb in enumerate(robots):
        n = math.ceil(run.dt / rb.plant.h_max - 1e-9)
        if not n <= MAX_SUBSTEPS:
            raise ScenarioError(f"robots[{k}].plant.h_max", f"{rb.plant.h_max:g} s cuts each step of run.dt = "
                                f"{run.dt:g} s into {n:.3g} substeps, more than the FMU's limit of "
                                f"{MAX_SUBSTEPS:.0e}; raise h_max to at least {run.dt / MAX_SUBSTEPS:.3g} s")


def _parse_security(raw: Any, base_dir: Path) -> SecurityConfig:
    sc = _build_dataclass(SecurityConfig, raw, "security")
    if sc.conflict not in ("hold", "zero"):
        raise ScenarioError("security.conflict", f'unknown reaction {_describe(sc.conflict)} (expected "hold" or "zero")')
    key_file = sc.key_file
    if key_file:
        if "\x00" in key_file:
            raise ScenarioError("security.key_file", "path contains a NUL character")
        try:
            kp = Path(key_file).expanduser()
        except RuntimeError:  # "~nosuchuser/...": taken literally
            kp = Path(key_file)
        if not kp.is_absolute():
            kp = base_dir / kp
        key_file = str(kp.absolute())
    if sc.auth:
        if not key_file:
            raise ScenarioError("security.key_file", "required when security.auth = true (or give --key-file)")
        try:
            load_key(key_file)
        except KeyFileError as exc:
            raise ScenarioError("", str(exc)) from None
    return replace(sc, key_file=key_file)


_FAULT_LISTS = {"silent": (Silence, ("node", "start", "stop")), "babble": (Babble, ("id", "rate_hz")),
                "foreign_weights": (ForeignWeights, ("robot",))}
_MAX_FAULT_ITEMS = 64


def _parse_faults(raw: Any, run: RunConfig, robots: list[RobotConfig], bus: BusConfig,
                  controller: ControllerParams) -> FaultConfig:
    tbl = _table(raw, "faults")
    for key, (_, required) in _FAULT_LISTS.items():
        if key not in tbl:
            continue
        v = tbl[key]
        if isinstance(v, Mapping):  # one table for a one-element list: babble = { id = 0x100, ... }
            v = [v]
        if not isinstance(v, list):
            raise ScenarioError(f"faults.{key}", f"expected a table or an array of tables, got {_describe(v)}")
        if len(v) > _MAX_FAULT_ITEMS:
            raise ScenarioError(f"faults.{key}", f"at most {_MAX_FAULT_ITEMS} entries, got {len(v)}")
        for i, item in enumerate(v):
            t = _table(item, f"faults.{key}[{i}]")
            for req in required:
                if req not in t:
                    raise ScenarioError(f"faults.{key}[{i}].{req}", "required")
        if v:
            tbl[key] = v
        else:
            del tbl[key]
    fc = _build_dataclass(FaultConfig, tbl, "faults")
    if fc.stop <= fc.start:
        raise ScenarioError("faults.stop", f"must be > faults.start = {fc.start:g}, got {fc.stop:g}")
    names = [r.name for r in robots]
    for i, s in enumerate(fc.silent):
        p = f"faults.silent[{i}]"
        try:
            parse_node(s.node, names)
        except ValueError as exc:
            raise ScenarioError(f"{p}.node", str(exc)) from None
        if s.stop <= s.start:
            raise ScenarioError(f"{p}.stop", f"must be > {p}.start = {s.start:g}, got {s.stop:g}")
    from wmr_cosim.bus.timing import FD_LENGTHS
    for i, b in enumerate(fc.babble):
        p = f"faults.babble[{i}]"
        if b.dlc not in FD_LENGTHS:
            raise ScenarioError(f"{p}.dlc", f"{b.dlc} is not a CAN FD data length ({', '.join(map(str, FD_LENGTHS))})")
        if b.payload not in BABBLE_PAYLOADS:
            raise ScenarioError(f"{p}.payload", f"unknown payload {_describe(b.payload)} (expected one of: "
                                + ", ".join(BABBLE_PAYLOADS) + ")")
        if b.stop <= b.start:
            raise ScenarioError(f"{p}.stop", f"must be > {p}.start = {b.start:g}, got {b.stop:g}")
    for i, f in enumerate(fc.foreign_weights):
        p = f"faults.foreign_weights[{i}]"
        if f.kind not in FOREIGN_KINDS:
            raise ScenarioError(f"{p}.kind", f"unknown kind {_describe(f.kind)} (expected one of: "
                                + ", ".join(FOREIGN_KINDS) + ")")
        if f.kind == "stale" and not (run.learning == "cooperative" and f.robot <= len(robots)):
            raise ScenarioError(f"{p}.robot", "a stale replay needs a robot of this scenario that sends weights "
                                '(run.learning = "cooperative")')
        if f.stop <= f.start:
            raise ScenarioError(f"{p}.stop", f"must be > {p}.start = {f.start:g}, got {f.stop:g}")
    if fc.reentry not in ("retime", "wait"):
        raise ScenarioError("faults.reentry", f'unknown mode {_describe(fc.reentry)} (expected "retime" or "wait")')
    if fc.sensor_wait >= run.dt:
        raise ScenarioError("faults.sensor_wait", f"{fc.sensor_wait:g} s must be shorter than run.dt = {run.dt:g} s")
    if fc.weight_parity > 0:
        from wmr_cosim.bus.weights import full_frames
        n = full_frames(math.prod(controller.rbf.n) * 2,
                        "float32" if bus.weight_encoding == "float32" else "float16")
        if n >= 256:
            raise ScenarioError("faults.weight_parity", f"needs exchanges of at most 255 frames; a full "
                                f"{bus.weight_encoding} array is {n} (use float16 or delta)")
    return fc


def _parse_run(tbl: dict, base_dir: Path) -> RunConfig:
    hints = typing.get_type_hints(RunConfig)
    names = [f.name for f in fields(RunConfig)]
    _no_unknown(tbl, names, "run")
    vals: dict[str, Any] = {}
    for name in names:
        if name in tbl and name != "knowledge_window":
            vals[name] = _convert(tbl[name], hints[name], f"run.{name}")
    r = replace(RunConfig(), **vals)

    if not r.name:
        raise ScenarioError("run.name", "must not be empty")
    if not _NAME_RE.match(r.name):
        raise ScenarioError("run.name", f"{_describe(r.name)} is not a valid name "
                            "(letters, digits, '_', '-', '.', at most 64, not starting with '.', '_' or '-')")
    dt_us = r.dt * 1e6
    if abs(dt_us - round(dt_us)) > 1e-6 * max(1.0, dt_us):
        raise ScenarioError("run.dt", f"{r.dt:g} s is not a whole number of microseconds")
    if r.duration / r.dt > MAX_STEPS:
        raise ScenarioError("run.duration", f"{r.duration:g} s at dt = {r.dt:g} s is more than {MAX_STEPS:.0e} steps")
    if r.duration < r.dt:
        raise ScenarioError("run.duration", f"{r.duration:g} s is shorter than one step (run.dt = {r.dt:g} s)")
    k = r.record_period / r.dt
    if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6 * max(1.0, k):
        raise ScenarioError("run.record_period", f"{r.record_period:g} s is not a multiple of run.dt = {r.dt:g} s")
    if r.learning not in LEARNING_MODES:
        raise ScenarioError("run.learning", f"unknown mode {_describe(r.learning)} (expected one of: "
                            + ", ".join(LEARNING_MODES) + ")")

    if "knowledge_window" in tbl:
        w = _convert(tbl["knowledge_window"], tuple[float, float], "run.knowledge_window")
    else:
        w = _default_window(r.duration)
    if not (0.0 <= w[0] < w[1] <= r.duration):
        raise ScenarioError("run.knowledge_window", f"[{w[0]:g}, {w[1]:g}] must satisfy 0 <= t1 < t2 <= "
                            f"run.duration = {r.duration:g}")

    knowledge = r.knowledge
    if knowledge:
        if "\x00" in knowledge:
            raise ScenarioError("run.knowledge", "path contains a NUL character")
        p = Path(knowledge).expanduser()
        if not p.is_absolute():
            p = base_dir / p
        try:
            p = p.resolve()
            exists, regular = p.exists(), p.is_file()
        except (OSError, RuntimeError, ValueError):
            exists = regular = False
        if r.learning == "static" and not regular:
            raise ScenarioError("run.knowledge", f"{p} is not a regular file (a directory, device, FIFO or socket)"
                                if exists else f"file not found: {p}")
        knowledge = str(p)
    elif r.learning == "static":
        raise ScenarioError("run.knowledge", 'required when run.learning = "static" (path to a learned-knowledge .npz)')
    return replace(r, knowledge=knowledge, knowledge_window=(float(w[0]), float(w[1])))


def _default_window(duration: float) -> tuple[float, float]:
    return (0.9 * duration, float(duration))


def _check_controller(c: ControllerParams, given: Any, run: RunConfig) -> ControllerParams:
    lo, hi = c.beta_box
    if not lo < hi:
        raise ScenarioError("controller.beta_box", f"expected lo < hi, got [{lo:g}, {hi:g}]")
    if not lo <= 1.0 <= hi:
        raise ScenarioError("controller.beta_box", f"[{lo:g}, {hi:g}] must contain 1 (beta starts at the nominal value)")
    rbf = c.rbf
    dims = {len(rbf.lo), len(rbf.hi), len(rbf.n)}
    if len(dims) != 1:
        raise ScenarioError("controller.rbf", f"lo, hi and n must have the same length, got {len(rbf.lo)}, "
                            f"{len(rbf.hi)}, {len(rbf.n)}")
    if len(rbf.n) != len(RBFSpec().n):
        raise ScenarioError("controller.rbf.n", f"expected {len(RBFSpec().n)} numbers (one per NN input), got {len(rbf.n)}")
    for k, (a, b) in enumerate(zip(rbf.lo, rbf.hi)):
        if not a < b:
            raise ScenarioError(f"controller.rbf.hi[{k}]", f"must exceed controller.rbf.lo[{k}] = {a:g}, got {b:g}")
    if math.prod(rbf.n) > _MAX_RBF_SIZE:
        raise ScenarioError("controller.rbf.n", f"{math.prod(rbf.n)} centres is more than {_MAX_RBF_SIZE}")
    w2 = rbf.width * rbf.width
    if not (w2 > 0 and math.isfinite(1.0 / w2)):
        raise ScenarioError("controller.rbf.width", f"{rbf.width:g} is too small (1/width^2 must be a finite number)")
    given_rho = isinstance(given, Mapping) and "rho" in given
    if run.learning == "cooperative" and c.rho <= 0:
        raise ScenarioError("controller.rho", 'must be > 0 for run.learning = "cooperative" '
                            '(use run.learning = "decentralized" for rho = 0)')
    if run.learning == "decentralized":
        if given_rho and c.rho != 0:
            raise ScenarioError("controller.rho", f'must be 0 (or omitted) for run.learning = "decentralized", got {c.rho:g}')
        c = replace(c, rho=0.0)
    _call_validate(c, "controller")
    return c


def _check_weight_stream(c: ControllerParams, b: BusConfig) -> None:
    """Cooperative runs send each robot's (neurons, 2) weight array: the stream must carry that shape."""
    from wmr_cosim.bus.weights import check_sender

    try:
        check_sender(0, (c.rbf.size, 2), "float16" if b.weight_encoding == "delta" else b.weight_encoding)
    except ValueError as exc:
        raise ScenarioError("controller.rbf.n", f"{c.rbf.size} centres cannot be exchanged over the bus "
                                                f"({exc}); use fewer centres or run.learning = \"decentralized\"")


def _check_bus(b: BusConfig, run: RunConfig) -> None:
    """Checks that need the run; the URL, encodings, ... are BusConfig.validate()'s (called below)."""
    wp = getattr(b, "weight_period", None)
    if isinstance(wp, float):
        k = wp / run.dt
        if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6 * max(1.0, k):
            raise ScenarioError("bus.weight_period", f"{wp:g} s is not a multiple of run.dt = {run.dt:g} s")
    log = getattr(b, "log", None)
    if isinstance(log, str) and ("/" in log or "\\" in log or log in (".", "..")):
        raise ScenarioError("bus.log", f"{_describe(log)} must be a file name in the run directory, not a path")
    _call_validate(b, "bus")


def _parse_robots(raw: Any) -> list[RobotConfig]:
    if raw is None:
        raw = [{} for _ in PAPER_ROBOTS]  # omitted: the paper's three robots
    if not isinstance(raw, list):
        raise ScenarioError("robots", f"expected an array of tables ([[robots]]), got {_describe(raw)}")
    if not raw:
        raise ScenarioError("robots", "expected at least 1 robot, got 0")
    if len(raw) > MAX_ROBOTS:
        raise ScenarioError("robots", f"at most {MAX_ROBOTS} robots, got {len(raw)}")
    out: list[RobotConfig] = []
    seen: dict[str, int] = {}
    for k, item in enumerate(raw):
        p = f"robots[{k}]"
        tbl = _table(item, p)
        _no_unknown(tbl, ("name", "trajectory", "x0", "xi0", "plant"), p)
        paper = PAPER_ROBOTS[k] if k < len(PAPER_ROBOTS) else None

        name = _convert(tbl["name"], str, f"{p}.name") if "name" in tbl else f"robot{k + 1}"
        if not _ROBOT_NAME_RE.match(name):
            raise ScenarioError(f"{p}.name", f"{_describe(name)} is not a valid robot name (a letter or '_', then "
                                "letters, digits, '_' or '-', at most 32)")
        if name in seen:
            raise ScenarioError(f"{p}.name", f"duplicate name {_describe(name)} (also robots[{seen[name]}])")
        seen[name] = k

        if "trajectory" in tbl:
            traj = _parse_trajectory(tbl["trajectory"], f"{p}.trajectory")
        elif paper is not None:
            traj = dict(paper["trajectory"], phase=0.0)
        else:
            raise ScenarioError(f"{p}.trajectory", "required (the paper gives defaults for robots[0..2] only)")

        if "x0" in tbl:
            x0 = _convert(tbl["x0"], tuple[float, float, float], f"{p}.x0")
        elif paper is not None and "trajectory" not in tbl:
            x0 = tuple(float(v) for v in paper["x0"])
        else:  # same offset from the trajectory as the paper's robots (docs/errata.md: z1(0) = -0.2)
            x0 = _default_x0(traj)
        xi0 = _convert(tbl["xi0"], tuple[float, float], f"{p}.xi0") if "xi0" in tbl else (0.0, 0.0)

        plant_given = tbl.get("plant", {})
        plant = _build_dataclass(PlantParams, plant_given, f"{p}.plant")
        _call_validate(plant, f"{p}.plant")
        out.append(RobotConfig(name=name, trajectory=traj, x0=x0, xi0=xi0, plant=plant))
    return out


_TRAJ_SHAPE_HELP = {
    "ellipse": "semi-axis of the ellipse, m",
    "circle": "radius of the circle, m",
    "lemniscate": "half-width a / half-height b of the figure eight, m",
    "limacon": "limacon r = b + a cos s, m",
}


def _parse_trajectory(raw: Any, p: str) -> dict:
    """One trajectory table -> its resolved dict (controller.trajectory.make_trajectory reads it).

    Every kind: its shape fields (required), then phase (always written) and the placement fields
    rotation, cx, cy, direction, rate (controller.trajectory.PLACEMENT). For an ellipse a placement
    field is written only when it differs from its default, so every ellipse scenario written before
    these fields existed resolves and hashes exactly as before; the other kinds write all of them.
    """
    tbl = _table(raw, p)
    if "kind" not in tbl:
        raise ScenarioError(f"{p}.kind", "required (one of: " + ", ".join(TRAJECTORY_KINDS) + ")")
    kind = _convert(tbl["kind"], str, f"{p}.kind")
    if kind not in TRAJECTORY_KINDS:
        raise ScenarioError(f"{p}.kind", f"unknown kind {_describe(kind)} (expected one of: "
                            + ", ".join(TRAJECTORY_KINDS) + ")")
    shape = TRAJECTORY_CLASSES[kind][1]
    placement = _placement_fields(kind)
    _no_unknown(tbl, ("kind", *shape, *placement), p)
    out: dict[str, Any] = {"kind": kind}
    for key in shape:
        if key not in tbl:
            raise ScenarioError(f"{p}.{key}", f"required ({_TRAJ_SHAPE_HELP[kind]})")
        out[key] = _convert(tbl[key], float, f"{p}.{key}", bounds_key=f"robots.trajectory.{key}")
    for key in placement:
        default = TRAJECTORY_PLACEMENT[key]
        if key not in tbl:
            value = default
        elif key == "direction":
            value = _convert(tbl[key], str, f"{p}.{key}")
            if value not in ("ccw", "cw"):
                raise ScenarioError(f"{p}.{key}", f'expected "ccw" or "cw", got {_describe(value)}')
        else:
            value = _convert(tbl[key], float, f"{p}.{key}", bounds_key=f"robots.trajectory.{key}")
        if key == "phase" or kind != "ellipse" or value != default:
            out[key] = value
    if kind == "limacon" and out["a"] == out["b"]:
        raise ScenarioError(f"{p}.b", f"a = b = {out['b']:g} is a cardioid: the reference stops at its cusp "
                            "(heading undefined); choose b != a")
    try:
        vmin = _make_trajectory(out).min_speed()
    except (ValueError, ArithmeticError) as exc:
        raise ScenarioError(p, f"cannot evaluate the trajectory: {exc}") from None
    if not (vmin >= MIN_TRAJECTORY_SPEED):
        raise ScenarioError(p, f"the reference slows to {vmin:.3g} m/s; its heading atan2(y', x') needs at least "
                            f"{MIN_TRAJECTORY_SPEED:g} m/s everywhere")
    return out


def _default_x0(traj: dict) -> tuple[float, float, float]:
    """Chained desired state at t = 0 with x3 shifted by +0.2 (z1(0) = -0.2, as in the paper).

    For the paper's ellipse this is (atan2(b cos ph, -a sin ph), x cos th + y sin th,
    x sin th - y cos th + 0.2) with (x, y) = (a cos ph, b sin ph), as before other kinds existed.
    """
    from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3

    ref = _make_trajectory(traj).chained(0.0)
    return (float(ref[REF_X1]), float(ref[REF_X2]), float(ref[REF_X3]) + DEFAULT_X3_OFFSET)


def _parse_graph(raw: Any, n: int, run: RunConfig) -> np.ndarray:
    tbl = _table(raw, "graph")
    _no_unknown(tbl, ("adjacency",), "graph")
    p = "graph.adjacency"
    if "adjacency" not in tbl:
        a = np.zeros((n, n))
        for i in range(n - 1):  # default: the path graph 1 - 2 - ... - L of the paper's Fig. 2
            a[i, i + 1] = a[i + 1, i] = 1.0
    else:
        rows = tbl["adjacency"]
        if not isinstance(rows, list):
            raise ScenarioError(p, f"expected a {n}x{n} array of numbers (one row per robot), got {_describe(rows)}")
        if len(rows) != n:
            raise ScenarioError(p, f"expected {n} rows (one per robot), got {len(rows)}")
        a = np.zeros((n, n))
        for i, row in enumerate(rows):
            if not isinstance(row, list):
                raise ScenarioError(f"{p}[{i}]", f"expected a row of {n} numbers, got {_describe(row)}")
            if len(row) != n:
                raise ScenarioError(f"{p}[{i}]", f"expected {n} numbers (one per robot), got {len(row)}")
            for j, v in enumerate(row):
                a[i, j] = _convert(v, float, f"{p}[{i}][{j}]", bounds_key=p)
        for i in range(n):
            if a[i, i] != 0.0:
                raise ScenarioError(f"{p}[{i}][{i}]", f"diagonal must be 0, got {a[i, i]:g}")
        for i in range(n):
            for j in range(i + 1, n):
                if a[i, j] != a[j, i]:
                    raise ScenarioError(p, f"not symmetric: a[{i}][{j}] = {a[i, j]:g} but a[{j}][{i}] = {a[j, i]:g}")
    if run.learning == "cooperative" and n > 1:
        reach = _reachable(a)
        if len(reach) < n:
            cut = min(set(range(n)) - reach)
            raise ScenarioError(p, f'graph is not connected (robots[{cut}] cannot reach robots[0]); '
                                'run.learning = "cooperative" needs a connected graph')
    return a


def _reachable(a: np.ndarray) -> set[int]:
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.nonzero(a[i] > 0)[0]:
            if int(j) not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return seen


def _laplacian_eigmax(a: np.ndarray) -> float:
    lap = np.diag(a.sum(axis=1)) - a
    return float(np.linalg.eigvalsh(lap).max()) if len(a) else 0.0


_Z_LABELS = ("z1", "z2", "z3,1", "z3,2")
_LE_LABELS = ("l_e1", "l_e2", "l_e31", "l_e32")


def _check_barriers(c: ControllerParams, robots: list[RobotConfig]) -> None:
    from wmr_cosim.controller.kinematics import initial_error_ratios  # lazy: keeps this module light

    for k, r in enumerate(robots):
        try:
            ratios = np.asarray(initial_error_ratios(c, r.make_trajectory(), r.x0, r.xi0), dtype=float)
        except (ValueError, ArithmeticError, FloatingPointError) as exc:
            raise ScenarioError(f"robots[{k}].x0", f"cannot evaluate the initial errors: {exc}") from None
        for j, q in enumerate(ratios[:4]):
            if not (q < 1.0):  # also catches NaN
                fld = "x0" if j < 2 else "xi0"
                shown = f"{q:.3g}" if math.isfinite(q) else str(q)
                raise ScenarioError(f"robots[{k}].{fld}", f"initial state outside the barrier bounds "
                                    f"(|{_Z_LABELS[j]}|/{_LE_LABELS[j]} = {shown} with {fld} = "
                                    f"{_fmt_vec(r.x0 if j < 2 else r.xi0)}); {_start_hint(c, r, j)}")


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{float(x):.4g}" for x in v) + "]"


def _start_hint(c: ControllerParams, r: RobotConfig, j: int) -> str:
    """What initial state would start robot `r` on its trajectory: for z1, z2 (x0) the
    trajectory's chained state at t = 0; for z3 (xi0, the default is at rest) the velocity the
    kinematic law asks for there: xi1 = xi_v1 (independent of xi), then xi2 = xi_v2 at that xi1,
    which makes z3 = 0 exactly."""
    from wmr_cosim.controller.kinematics import kinematic_laws
    from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3

    try:
        ref = r.make_trajectory().chained(0.0)
        if j < 2:
            return f"the trajectory starts at x0 = {_fmt_vec((ref[REF_X1], ref[REF_X2], ref[REF_X3]))}"
        xv1 = float(kinematic_laws(c, ref, r.x0, r.xi0, (0.0, 0.0)).xi_v[0])
        xv2 = float(kinematic_laws(c, ref, r.x0, (xv1, 0.0), (0.0, 0.0)).xi_v[1])
    except (ValueError, ArithmeticError):
        return "set x0 and xi0 near the trajectory's start"
    return f"xi0 = {_fmt_vec((xv1, xv2))} starts on the kinematic law (z3 = 0)"


def _check_consensus(rho: float, graph: np.ndarray, period: float) -> None:
    from wmr_cosim.bus.load import consensus_period_limit  # lazy, like the barrier check

    eig = _laplacian_eigmax(graph)
    try:
        limit = float(consensus_period_limit(rho, eig))
    except (ValueError, ArithmeticError) as exc:
        raise ScenarioError("bus.weight_period", f"cannot check consensus stability: {exc}") from None
    if not (period < limit):
        raise ScenarioError("bus.weight_period", f"{period:g} s is unstable for rho={rho:g} and this graph "
                            f"(limit {limit:.3g} s)")
