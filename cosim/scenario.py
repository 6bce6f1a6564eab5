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

import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from wmr_cosim.bus.config import BusConfig
from wmr_cosim.bus.secoc import SecurityConfig
from wmr_cosim.controller.params import ControllerParams

from .faults import FaultConfig

# the parts: the fields and their conversion; the sections' parsers and checks
from .scenario_fields import (FMI_VERSIONS, LEARNING_MODES, MAX_DURATION, MAX_ROBOTS, MAX_STEPS, PAPER_ROBOTS,
                              PlantConfig, RobotConfig, RunConfig, ScenarioError, _build_dataclass,
                              _no_unknown, _plain, _set_dotted, _table)
from .scenario_checks import (_check_barriers, _check_bus, _check_consensus, _check_controller,
                              _check_substeps, _check_weight_stream, _default_window, _laplacian_eigmax,
                              _parse_faults, _parse_graph, _parse_plant, _parse_robots, _parse_run,
                              _parse_security)

__all__ = [
    "ScenarioError", "RunConfig", "RobotConfig", "PlantConfig", "Scenario",
    "load_scenario", "parse_scenario", "PAPER_ROBOTS", "LEARNING_MODES", "FMI_VERSIONS", "MAX_DURATION",
    "MAX_ROBOTS", "MAX_STEPS",
]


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
