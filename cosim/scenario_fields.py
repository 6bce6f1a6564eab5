"""The scenario's fields: limits, the one-line `ScenarioError`, the run, robot and plant sections
as dataclasses, and the typed conversion of TOML values that names the field of every error.

Part of `cosim.scenario` (its docstring gives the format); `scenario` re-exports the public names."""
from __future__ import annotations

import difflib
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Mapping

import numpy as np

from wmr_cosim.errors import UserError
from wmr_cosim.timebase import period_steps, steps
from wmr_cosim.bus.secoc import MAC_MAX, MAC_MIN
from wmr_cosim.controller.trajectory import KINDS as TRAJECTORY_CLASSES, make_trajectory as _make_trajectory
from wmr_cosim.plant_fmus.reference import PlantParams

from .faults import KINDS as FRAME_KINDS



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
