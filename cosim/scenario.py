"""Scenario files: TOML in, a validated, fully resolved, frozen `Scenario` out.

    scn = load_scenario("scenarios/paper-cooperative.toml")
    scn.dump_resolved(run_dir / "scenario.resolved.toml")   # every default filled in
    scn.sha256()                                             # stable hash of the resolved scenario
    short = scn.replace_run(duration=20.0)                   # CLI overrides, re-validated

Every problem with a scenario is reported as ONE line that names the field by its
dotted path, e.g. ``robots[2].x0: expected 3 numbers, got 2`` or
``bus.weight_periode: unknown field``, raised as `ScenarioError` (a `ValueError`);
the CLI prints it and exits with code 2. Nothing else escapes the loader: a file
that is not UTF-8, not TOML, or not a scenario always gives a `ScenarioError`.

The sections [controller], [controller.rbf], [bus] and [robots.plant] are checked
generically from the dataclasses they fill (`controller.params.ControllerParams`,
`RBFSpec`, `bus.config.BusConfig`, `plant_fmus.reference.PlantParams`): their
fields and type annotations define what is accepted, so a field added to one of
those dataclasses is accepted here without a change. Natural bounds of known
fields (gains > 0, periods > 0, ...) are in `_BOUNDS`. Two checks call other
modules (imported lazily): the initial state must lie inside the barrier bounds
(`controller.kinematics.initial_error_ratios`), and the NN-weight exchange period
must keep the consensus stable (`bus.load.consensus_period_limit`).

The optional [faults] section (`cosim.faults.FaultConfig`: injected faults and the
nodes' reaction timeouts) is checked the same way; a scenario without it, or with only
defaults in it, resolves and hashes exactly as before the section existed.

The optional [security] section (`bus.secoc.SecurityConfig`: command conflicts, the
voltage plausibility limit, authenticated frames and the key file's path) likewise
resolves and hashes as before when absent or all defaults; the key file is checked here
(exists, owner-only, a usable key) and its path resolved like run.knowledge.

The optional [plant] section (`PlantConfig`: which WMRPlant FMU every robot's plant runs,
``fmi = 2`` or ``3``) likewise resolves and hashes as before when absent or at its default (2).

The schema, with units and defaults, is documented in scenarios/README.md.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from wmr_cosim.errors import UserError
from wmr_cosim.timebase import period_steps, steps
from wmr_cosim.bus.config import BusConfig
from wmr_cosim.bus.secoc import MAC_MAX, MAC_MIN, KeyFileError, SecurityConfig, load_key
from wmr_cosim.controller.params import ControllerParams, RBFSpec
from wmr_cosim.controller.trajectory import KINDS as TRAJECTORY_CLASSES, PLACEMENT as TRAJECTORY_PLACEMENT, \
    make_trajectory as _make_trajectory, placement_fields as _placement_fields
from wmr_cosim.plant_fmus.reference import MAX_SUBSTEPS, PlantParams

from .faults import BABBLE_PAYLOADS, FOREIGN_KINDS, KINDS as FRAME_KINDS, Babble, FaultConfig, ForeignWeights, \
    Silence, parse_node

__all__ = [
    "ScenarioError", "RunConfig", "RobotConfig", "PlantConfig", "Scenario",
    "load_scenario", "parse_scenario", "PAPER_ROBOTS", "LEARNING_MODES", "FMI_VERSIONS",
]

MAX_ROBOTS = 32
MAX_DURATION = 1e6  # s
MAX_STEPS = 2_000_000_000  # duration / dt
LEARNING_MODES = ("cooperative", "decentralized", "static")
FMI_VERSIONS = (2, 3)  # [plant] fmi: WMRPlant.fmu (FMI 2.0), WMRPlant-fmi3.fmu (FMI 3.0)
TRAJECTORY_KINDS = tuple(TRAJECTORY_CLASSES)  # ellipse, circle, lemniscate, limacon (controller/trajectory.py)
MIN_TRAJECTORY_SPEED = 1e-3  # m/s: the heading atan2(y', x') of the reference needs it moving
# z1 offset of the default initial state from the trajectory (docs/errata.md: z1(0) = -0.2 for every robot)
DEFAULT_X3_OFFSET = 0.2

# Section 5: trajectories (a cos t, b sin t) and printed initial chained states (as read in docs/errata.md).
PAPER_ROBOTS = (
    {"name": "robot1", "trajectory": {"kind": "ellipse", "a": 0.8, "b": 1.0}, "x0": (math.pi / 2, 0.0, 1.0)},
    {"name": "robot2", "trajectory": {"kind": "ellipse", "a": 1.0, "b": 0.8}, "x0": (math.pi / 2, 0.0, 1.2)},
    {"name": "robot3", "trajectory": {"kind": "ellipse", "a": 1.2, "b": 1.0}, "x0": (math.pi / 2, 0.0, 1.4)},
)

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")  # run name: a directory name
_ROBOT_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]{0,31}$")  # robot name: an entity-path / CAN node name
_KEY_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_GENERIC_ABS_MAX = 1e12  # any number beyond this is treated as absurd

# Natural bounds of known fields: dotted path (without list indices) -> (lo, lo_inclusive, hi, hi_inclusive).
# Tuple-valued fields are checked element-wise. Unknown (newly added) fields get only the
# finiteness check and the generic magnitude limit.
_BOUNDS: dict[str, tuple[float | None, bool, float | None, bool]] = {
    "run.duration": (0.0, False, MAX_DURATION, True),
    "run.dt": (0.0, False, 1.0, True),
    "run.seed": (0, True, 2**63 - 1, True),
    "run.record_period": (0.0, False, MAX_DURATION, True),
    "controller.k1": (0.0, False, 1e6, True),
    "controller.k2": (0.0, False, 1e6, True),
    "controller.k3": (0.0, False, 1e6, True),
    "controller.l_e": (0.0, False, 1e3, True),
    "controller.k41": (0.0, True, 1e6, True),
    "controller.k42": (0.0, True, 1e6, True),
    "controller.Kv": (0.0, False, 1e6, True),
    "controller.k_s": (0.0, True, 1e6, True),
    "controller.eps_pinv": (0.0, False, 1.0, True),
    "controller.gamma_w": (0.0, False, 1e7, True),
    "controller.rho": (0.0, True, 1e6, True),
    "controller.gamma_beta": (0.0, True, 1e6, True),
    "controller.beta_box": (0.0, False, 1e3, True),
    "controller.nominal_r": (0.0, False, 10.0, True),
    "controller.nominal_R": (0.0, False, 10.0, True),
    "controller.varrho_tau": (0.0, True, 10.0, True),
    "controller.rbf.lo": (-1e6, True, 1e6, True),
    "controller.rbf.hi": (-1e6, True, 1e6, True),
    "controller.rbf.n": (1, True, 1000, True),
    "controller.rbf.width": (0.0, False, 1e6, True),
    "bus.nominal_bitrate": (1.0, True, 20e6, True),
    "bus.data_bitrate": (1.0, True, 20e6, True),
    "bus.weight_period": (0.0, False, MAX_DURATION, True),
    "robots.trajectory.a": (0.0, False, 1e4, True),
    "robots.trajectory.b": (0.0, False, 1e4, True),
    "robots.trajectory.phase": (-1e4, True, 1e4, True),
    "robots.trajectory.radius": (0.0, False, 1e4, True),
    "robots.trajectory.rotation": (-1e4, True, 1e4, True),
    "robots.trajectory.cx": (-1e4, True, 1e4, True),
    "robots.trajectory.cy": (-1e4, True, 1e4, True),
    "robots.trajectory.rate": (0.0, False, 100.0, True),
    "robots.x0": (-1e6, True, 1e6, True),
    "robots.xi0": (-1e6, True, 1e6, True),
    "graph.adjacency": (0.0, True, 1e6, True),
    # [faults]
    "faults.start": (0.0, True, MAX_DURATION, True),
    "faults.stop": (0.0, False, MAX_DURATION, True),
    "faults.silent.start": (0.0, True, MAX_DURATION, True),
    "faults.silent.stop": (0.0, False, MAX_DURATION, True),
    "faults.babble.id": (0, True, 0x7FF, True),
    "faults.babble.rate_hz": (0.0, False, 1e6, True),
    "faults.babble.start": (0.0, True, MAX_DURATION, True),
    "faults.babble.stop": (0.0, False, MAX_DURATION, True),
    "faults.babble.dlc": (0, True, 64, True),
    "faults.foreign_weights.robot": (1, True, 32, True),
    "faults.foreign_weights.period": (0.0, False, MAX_DURATION, True),
    "faults.foreign_weights.start": (0.0, True, MAX_DURATION, True),
    "faults.foreign_weights.stop": (0.0, False, MAX_DURATION, True),
    "faults.command_timeout": (0.0, True, 1e3, True),
    "faults.sensor_wait": (0.0, True, 1.0, True),
    "faults.sensor_hold_steps": (0, True, 1000, True),
    "faults.neighbour_timeout": (0.0, True, MAX_DURATION, True),
    "faults.weight_parity": (0.0, True, 1.0, True),
    # [security]
    "security.command_u_max": (0.0, False, 65.534, True),
    "security.mac_bytes": (MAC_MIN, True, MAC_MAX, True),
    **{f"faults.{sec}.{kind}": (0.0, True, 1.0, True) for sec in ("loss", "duplicate", "reorder", "bitflip")
       for kind in FRAME_KINDS},
    **{f"faults.{sec}.{kind}": (0, True, 1000, True) for sec in ("delay_steps", "delay_random_steps")
       for kind in FRAME_KINDS},
}
_MAX_RBF_SIZE = 1_000_000  # neurons per output channel
_MAX_STR = 4096


class ScenarioError(UserError, ValueError):
    """An invalid scenario; str(exc) is one line starting with the dotted field path."""

    def __init__(self, field_path: str, message: str):
        self.field = field_path
        self.message = message
        line = f"{field_path}: {message}" if field_path else message
        super().__init__(" ".join(line.split()))  # guaranteed one line


# ---------------------------------------------------------------------------
# data model


@dataclass(frozen=True)
class RunConfig:
    name: str = "paper-cooperative"
    duration: float = 500.0  # s
    dt: float = 0.002  # control = communication step, s
    seed: int = 0
    learning: str = "cooperative"  # cooperative | decentralized | static
    knowledge: str = ""  # absolute path of the learned-knowledge .npz (static), or ""
    knowledge_window: tuple[float, float] = (450.0, 500.0)  # s; W_bar = mean of W_hat over it
    record_period: float = 0.01  # s
    realtime: bool = False

    @property
    def n_steps(self) -> int:
        """Number of communication steps (`wmr_cosim.timebase.steps`: the duration covered in full)."""
        return steps(self.duration, self.dt)

    @property
    def dt_us(self) -> int:
        return int(round(self.dt * 1e6))

    @property
    def record_every(self) -> int:
        """Steps per trace sample (`wmr_cosim.timebase.period_steps`)."""
        return period_steps(self.record_period, self.dt)

    @property
    def rho_active(self) -> bool:
        return self.learning == "cooperative"


@dataclass(frozen=True)
class RobotConfig:
    name: str
    trajectory: dict  # {"kind": "ellipse", "a": ..., "b": ..., "phase": ...}; kinds: controller.trajectory.KINDS
    x0: tuple[float, float, float]  # chained state [x1, x2, x3] = [theta, x c + y s, x s - y c]
    xi0: tuple[float, float]  # chained velocity [xi1, xi2]
    plant: PlantParams = field(default_factory=PlantParams)

    def initial_pose(self) -> tuple[float, float, float, float, float]:
        """(x, y, theta, v, omega) of the robot from the chained x0, xi0.

        x = Omega(q) is an orthogonal map of (x, y) that is its own inverse:
        x = x2 cos th + x3 sin th, y = x2 sin th - x3 cos th, th = x1;
        eta = Lambda xi: v = x3 xi1 + xi2, omega = xi1.
        """
        x1, x2, x3 = self.x0
        xi1, xi2 = self.xi0
        c, s = math.cos(x1), math.sin(x1)
        return (x2 * c + x3 * s, x2 * s - x3 * c, x1, x3 * xi1 + xi2, xi1)

    def make_trajectory(self):
        """The controller's trajectory object (`controller.trajectory`)."""
        return _make_trajectory(self.trajectory)  # ValueError for an unknown kind: unreachable after validation


@dataclass(frozen=True)
class PlantConfig:
    """[plant]: the plant FMU of the whole run (every robot's instance is one of it)."""
    fmi: int = 2  # FMI version: 2 = WMRPlant.fmu (FMI 2.0), 3 = WMRPlant-fmi3.fmu (FMI 3.0); the same model.c

    def is_default(self) -> bool:
        return self == PlantConfig()


@dataclass(frozen=True, eq=False)
class Scenario:
    run: RunConfig
    graph: np.ndarray  # (L, L) float adjacency, read-only
    controller: ControllerParams
    bus: BusConfig
    robots: tuple[RobotConfig, ...]
    source: Path | None = None  # the file it came from (not part of equality or the hash)
    faults: FaultConfig = field(default_factory=FaultConfig)  # [faults]; all defaults = no faults
    security: SecurityConfig = field(default_factory=SecurityConfig)  # [security]; all defaults = none
    plant: PlantConfig = field(default_factory=PlantConfig)  # [plant]; the default = the FMI 2.0 FMU
    network_fmus: tuple = ()  # [[network_fmus]]: cosim.netfmu_config.NetworkFmuConfig, in order

    # -- derived ------------------------------------------------------------
    def input_files(self) -> list[tuple[str, str]]:
        """Files besides the scenario and knowledge that a run reads (a run directory must not hold them)."""
        files = [("security.key_file", self.security.key_file)] if self.security.key_file else []
        return files + [(f"network_fmus[{i}].fmu", n.fmu) for i, n in enumerate(self.network_fmus)]

    @property
    def n_robots(self) -> int:
        return len(self.robots)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.robots]

    def laplacian(self) -> np.ndarray:
        a = np.asarray(self.graph, dtype=float)
        return np.diag(a.sum(axis=1)) - a

    def laplacian_eigmax(self) -> float:
        return _laplacian_eigmax(np.asarray(self.graph, dtype=float))

    # -- resolved form --------------------------------------------------------
    def to_dict(self) -> dict:
        """The fully resolved scenario (every default filled in) as plain TOML-able data."""
        run = _plain(self.run)
        out = {
            "run": run,
            "graph": {"adjacency": [[float(v) for v in row] for row in np.asarray(self.graph)]},
            "controller": _plain(self.controller),
            "bus": _plain(self.bus),
            "robots": [
                {
                    "name": r.name,
                    "trajectory": dict(r.trajectory),
                    "x0": [float(v) for v in r.x0],
                    "xi0": [float(v) for v in r.xi0],
                    "plant": _plain(r.plant),
                }
                for r in self.robots
            ],
        }
        if not self.faults.is_default():  # only then: fault-free scenarios keep their resolved form and hash
            out["faults"] = _plain(self.faults)
        if not self.security.is_default():  # likewise: the key file's path only, never the key
            out["security"] = _plain(self.security)
        if not self.plant.is_default():  # likewise: fmi = 2 resolves and hashes as before [plant] existed
            out["plant"] = _plain(self.plant)
        if self.network_fmus:  # likewise: scenarios without Network FMUs resolve and hash as before
            out["network_fmus"] = [{"fmu": n.fmu, "terminal": n.terminal, "replaces": n.replaces, "name": n.name,
                                    "parameters": dict(n.parameters)} for n in self.network_fmus]
        return out

    def to_toml(self) -> str:
        import tomli_w

        head = "# wmr-cosim scenario, fully resolved (every default filled in)\n"
        if self.source is not None:
            head += f"# from: {self.source}\n"
        head += f"# sha256: {self.sha256()}\n\n"
        return head + tomli_w.dumps(self.to_dict())

    def dump_resolved(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(self.to_toml(), encoding="utf-8")
        return path

    def sha256(self) -> str:
        """Stable hash of the resolved scenario (independent of the source file's location)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scenario):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(self.sha256())

    # -- overrides ---------------------------------------------------------------
    def with_overrides(self, overrides: Mapping[str, Any]) -> "Scenario":
        """A new, re-validated scenario with dotted fields replaced.

        Keys are dotted paths as in error messages: ``run.duration``, ``bus.weight_period``,
        ``controller.rbf.width``, ``robots[1].x0``, ``robots[0].plant.m``. If ``run.duration``
        changes and the knowledge window was the default (the last 10 %), the window follows.
        """
        data = self.to_dict()
        window_was_default = tuple(self.run.knowledge_window) == _default_window(self.run.duration)
        for key, value in overrides.items():
            _set_dotted(data, key, value)
        if "run.duration" in overrides and "run.knowledge_window" not in overrides and window_was_default:
            data["run"].pop("knowledge_window", None)
        base = self.source.parent if self.source is not None else None
        return parse_scenario(data, base, source=self.source)

    def replace_run(self, **kwargs: Any) -> "Scenario":
        """`with_overrides` for [run] fields: ``scn.replace_run(duration=10.0, realtime=True)``."""
        return self.with_overrides({f"run.{k}": v for k, v in kwargs.items()})


# ---------------------------------------------------------------------------
# loading


def load_scenario(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read, validate and resolve a scenario file. Raises only `ScenarioError`.

    `overrides` (dotted paths, as `Scenario.with_overrides`) are set in the file's data
    before it is validated (the CLI's ``--key-file``: a scenario with ``security.auth``
    and no key file of its own is valid with it)."""
    path = Path(path)
    try:  # the resolved scenario names its source and resolves knowledge paths beside it, in UTF-8 text
        str(path.resolve()).encode("utf-8")
    except UnicodeEncodeError:
        raise ScenarioError("", f"scenario path {str(path)!r} is not valid UTF-8 (its resolved copy, "
                                "UTF-8 text, names it): rename it") from None
    if path.exists() and not path.is_file() and not path.is_dir():  # reading a FIFO would block for ever
        raise ScenarioError("", f"scenario path is not a regular file (a FIFO, socket or device): {path}")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError("", f"scenario file not found: {path}") from None
    except IsADirectoryError:
        raise ScenarioError("", f"scenario path is a directory: {path}") from None
    except OSError as exc:
        raise ScenarioError("", f"cannot read scenario file {path}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError("", f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("", f"{path}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError("", f"{path}: invalid TOML: nested too deeply") from None
    for key, value in (overrides or {}).items():
        _set_dotted(data, key, value)
    return parse_scenario(data, path.resolve().parent, source=path.resolve())


def parse_scenario(data: Mapping, base_dir: str | Path | None = None, *, source: Path | None = None) -> Scenario:
    """Validate and resolve a scenario given as a (TOML-like) dict.

    `base_dir` resolves a relative ``run.knowledge`` path (default: the current directory).
    Raises only `ScenarioError`.
    """
    try:
        return _parse(data, Path(base_dir) if base_dir is not None else Path.cwd(), source)
    except ScenarioError:
        raise
    except RecursionError:
        raise ScenarioError("", "scenario nested too deeply") from None


# ---------------------------------------------------------------------------
# the parser


def _parse(data: Mapping, base_dir: Path, source: Path | None) -> Scenario:
    top = _table(data, "")
    _no_unknown(top, ("run", "graph", "controller", "bus", "robots", "faults", "security", "plant", "network_fmus"), "")

    run = _parse_run(_table(top.get("run", {}), "run"), base_dir)
    controller = _build_dataclass(ControllerParams, top.get("controller", {}), "controller")
    controller = _check_controller(controller, top.get("controller", {}), run)
    bus = _build_dataclass(BusConfig, top.get("bus", {}), "bus")
    _check_bus(bus, run)
    robots = _parse_robots(top.get("robots", None))
    _check_substeps(robots, run)
    graph = _parse_graph(top.get("graph", {}), len(robots), run)

    _check_barriers(controller, robots)
    if run.learning == "cooperative" and len(robots) > 1:
        _check_consensus(controller.rho, graph, bus.weight_period)
        _check_weight_stream(controller, bus)

    faults = _parse_faults(top.get("faults", {}), run, robots, bus, controller)
    security = _parse_security(top.get("security", {}), base_dir)
    plant = _parse_plant(top.get("plant", {}))
    from .netfmu_config import parse_network_fmus

    netfmus = parse_network_fmus(top.get("network_fmus"), base_dir, [r.name for r in robots], bus.topology,
                                 ScenarioError, run.realtime)

    graph.setflags(write=False)
    return Scenario(run=run, graph=graph, controller=controller, bus=bus, robots=tuple(robots), source=source,
                    faults=faults, security=security, plant=plant, network_fmus=netfmus)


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


def _call_validate(obj: Any, path: str) -> None:
    """Run a dataclass's own `validate()` if it has one; map its ValueError to a field-named error."""
    validate = getattr(obj, "validate", None)
    if not callable(validate):
        return
    try:
        validate()
    except (ValueError, TypeError, ArithmeticError) as exc:
        raise _field_error_from(exc, path, [f.name for f in fields(obj)]) from None


def _field_error_from(exc: Exception, path: str, names: list[str]) -> ScenarioError:
    """Turn 'plant parameter m must be > 0, got -1' into 'robots[0].plant.m: must be > 0, got -1'.

    Messages that already name the field ('bus.url: ...', 'url: ...') keep their text.
    """
    msg = " ".join(str(exc).split()) or type(exc).__name__
    last = path.rsplit(".", 1)[-1]
    m = re.match(rf"^(?:{re.escape(path)}\.|{re.escape(last)}\.)?([A-Za-z_]\w*): (.*)$", msg)
    if m and m.group(1) in names:
        return ScenarioError(f"{path}.{m.group(1)}", m.group(2))
    m = re.match(r"^(?:[\w ]*?\b(?:parameter|field))?\s*([A-Za-z_]\w*)\s*[:=]?\s+(.*)$", msg)
    if m and m.group(1) in names:
        return ScenarioError(f"{path}.{m.group(1)}", m.group(2))
    for n in sorted(names, key=len, reverse=True):
        if re.search(rf"\b{re.escape(n)}\b", msg):
            return ScenarioError(f"{path}.{n}", msg)
    return ScenarioError(path, msg)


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


# ---------------------------------------------------------------------------
# generic conversion from the dataclasses' annotations


def _build_dataclass(cls: type, raw: Any, path: str) -> Any:
    tbl = _table(raw, path)
    hints = typing.get_type_hints(cls)
    flds = [f for f in fields(cls) if f.init]
    _no_unknown(tbl, [f.name for f in flds], path)
    vals = {}
    for f in flds:
        if f.name in tbl:
            vals[f.name] = _convert(tbl[f.name], hints[f.name], f"{path}.{f.name}")
    try:
        return cls(**vals)
    except (ValueError, TypeError, ArithmeticError) as exc:
        raise _field_error_from(exc, path, [f.name for f in flds]) from None


def _bounds_key(path: str) -> str:
    return re.sub(r"\[\d+\]", "", path)


def _convert(v: Any, tp: Any, path: str, *, bounds_key: str | None = None) -> Any:
    """Check a TOML value against a type annotation and return it converted (lists -> tuples)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    bkey = bounds_key or _bounds_key(path)

    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(v, inner[0], path, bounds_key=bounds_key)
        last: ScenarioError | None = None
        for a in inner:
            try:
                return _convert(v, a, path, bounds_key=bounds_key)
            except ScenarioError as exc:
                last = exc
        assert last is not None
        raise last
    if origin is typing.Literal:
        if not any(type(v) is type(a) and v == a for a in args):
            raise ScenarioError(path, f"expected one of {', '.join(_describe(a) for a in args)}, got {_describe(v)}")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise ScenarioError(path, f"expected true or false, got {_describe(v)}")
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(path, f"expected a number, got {_describe(v)}")
        try:
            x = float(v)
        except OverflowError:
            raise ScenarioError(path, f"number too large: {_describe(v)}") from None
        if not math.isfinite(x):
            raise ScenarioError(path, f"expected a finite number, got {_describe(v)}")
        _check_bounds(x, path, bkey)
        return x
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(path, f"expected an integer, got {_describe(v)}")
        if isinstance(v, float):
            if not (math.isfinite(v) and v == int(v)):
                raise ScenarioError(path, f"expected an integer, got {_describe(v)}")
            v = int(v)
        _check_bounds(v, path, bkey)
        return int(v)
    if tp is str:
        if not isinstance(v, str):
            raise ScenarioError(path, f"expected a string, got {_describe(v)}")
        if len(v) > _MAX_STR:
            raise ScenarioError(path, f"string longer than {_MAX_STR} characters")
        return v
    if origin in (tuple, list):
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            elem_types, fixed = [args[0]], None
        elif origin is list:
            elem_types, fixed = [args[0] if args else Any], None
        else:
            elem_types, fixed = list(args), len(args)
        what = _plural(elem_types[0]) if len(set(elem_types)) == 1 else "values"
        if not isinstance(v, list):
            want = f"{fixed} {what}" if fixed is not None else f"an array of {what}"
            raise ScenarioError(path, f"expected {want}, got {_describe(v)}")
        if fixed is not None and len(v) != fixed:
            raise ScenarioError(path, f"expected {fixed} {what}, got {len(v)}")
        if fixed is None and not v:
            raise ScenarioError(path, f"expected at least 1 of {what}, got 0")
        if fixed is None and len(v) > 10_000:
            raise ScenarioError(path, f"too many values ({len(v)})")
        out = [_convert(x, elem_types[k] if fixed is not None else elem_types[0], f"{path}[{k}]", bounds_key=bkey)
               for k, x in enumerate(v)]
        return tuple(out) if origin is tuple else out
    if isinstance(tp, type) and is_dataclass(tp):
        return _build_dataclass(tp, v, path)
    if tp is Any:
        return v
    # an annotation this loader does not know: accept only plain TOML scalars
    if isinstance(v, (dict, list)):
        raise ScenarioError(path, f"unsupported value {_describe(v)}")
    return v


def _plural(tp: Any) -> str:
    return {float: "numbers", int: "integers", bool: "booleans", str: "strings"}.get(tp, "values")


def _check_bounds(x: float | int, path: str, key: str) -> None:
    b = _BOUNDS.get(key)
    if b is None:
        if abs(x) > _GENERIC_ABS_MAX:
            raise ScenarioError(path, f"{_fmt(x)} is absurdly large (|value| > {_GENERIC_ABS_MAX:g})")
        return
    lo, lo_inc, hi, hi_inc = b
    if lo is not None and (x < lo or (x == lo and not lo_inc)):
        raise ScenarioError(path, f"must be {'>=' if lo_inc else '>'} {_fmt(lo)}, got {_fmt(x)}")
    if hi is not None and (x > hi or (x == hi and not hi_inc)):
        raise ScenarioError(path, f"must be {'<=' if hi_inc else '<'} {_fmt(hi)}, got {_fmt(x)}")


def _fmt(x: float | int) -> str:
    if isinstance(x, int) and not isinstance(x, bool):
        return str(x) if abs(x) < 10**15 else f"{float(x):.3g}"
    return f"{x:g}"


def _table(v: Any, path: str) -> dict:
    if not isinstance(v, Mapping):
        raise ScenarioError(path or "scenario", f"expected a table, got {_describe(v)}")
    for k in v:
        if not isinstance(k, str):
            raise ScenarioError(path or "scenario", f"keys must be strings, got {_describe(k)}")
    return dict(v)


def _no_unknown(tbl: Mapping, known, path: str) -> None:
    known = list(known)
    for k in tbl:
        if k not in known:
            close = difflib.get_close_matches(k, known, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ScenarioError(_join(path, k), f"unknown field{hint}")


def _join(path: str, key: str) -> str:
    k = key if _KEY_RE.match(key) else json.dumps(key)
    return f"{path}.{k}" if path else k


def _describe(v: Any) -> str:
    """A short, one-line, TOML-flavoured rendering of a value for error messages."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        s = v if len(v) <= 40 else v[:37] + "..."
        return json.dumps(s)
    if isinstance(v, int):
        return str(v) if abs(v) < 10**15 else f"an integer of {len(str(abs(v)))} digits"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return f"an array of {len(v)}"
    if isinstance(v, Mapping):
        return "a table"
    if v is None:
        return "nothing"
    return f"a {type(v).__name__}"


def _plain(obj: Any) -> Any:
    """Dataclass -> TOML-able dict (tuples become lists, nested dataclasses tables)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj) if f.init}
    if isinstance(obj, (tuple, list)):
        return [_plain(x) for x in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


_IDX_RE = re.compile(r"^([A-Za-z0-9_-]+)((?:\[\d+\])*)$")


def _set_dotted(data: dict, key: str, value: Any) -> None:
    node: Any = data
    parts = key.split(".")
    for n, part in enumerate(parts):
        m = _IDX_RE.match(part)
        if not m:
            raise ScenarioError(key, "not a field path")
        name, idx = m.group(1), [int(i) for i in re.findall(r"\d+", m.group(2))]
        last = n == len(parts) - 1 and not idx
        if not isinstance(node, dict):
            raise ScenarioError(key, "not a field path")
        if last:
            node[name] = _plain(value)
            return
        node = node.setdefault(name, {})
        for j, i in enumerate(idx):
            if not isinstance(node, list) or i >= len(node):
                raise ScenarioError(key, "index out of range")
            if n == len(parts) - 1 and j == len(idx) - 1:
                node[i] = _plain(value)
                return
            node = node[i]
