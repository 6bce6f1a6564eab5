"""The foreign C node of examples/c_node as an FMI-LS-BUS Network FMU, from the package.

    build_c_node_fmu(out_dir, robot, dbc=None, force=False, fmu_name=None) -> out_dir/WMRCNode<robot>.fmu
    (its parameters for a scenario: `cosim.hil.handshake.c_node_parameters`)

The builder is examples/c_node/build.py (`build_fmu`; its command line is
``python examples/c_node/build.py --fmu --robot K --out DIR``); this module loads it from the
source checkout the package runs from, so that the co-simulation and the tests need no path of
their own. An installed package without the checkout's examples/ folder gets a one-line
`CNodeUnavailable`; a robot the DBC has no messages for, `CNodeBuildError`. `C_NODE_VR` (value references), `C_NODE_TERMINAL` (the bus terminal's name)
and `C_NODE_IDENTIFIER` are the builder's.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

from wmr_cosim.errors import UserError

__all__ = ["CNodeUnavailable", "CNodeBuildError", "build_c_node_fmu", "c_node_builder", "C_NODE_TERMINAL", "C_NODE_IDENTIFIER",
           "C_NODE_VR"]

BUILD_PY = Path(__file__).resolve().parents[1] / "examples" / "c_node" / "build.py"
C_NODE_TERMINAL = "CanChannel"
C_NODE_IDENTIFIER = "WMRCNode"
_module: ModuleType | None = None


class CNodeUnavailable(UserError):
    """examples/c_node is not there (an installed package without the source checkout)."""


class CNodeBuildError(UserError):
    """The C node cannot be built as asked (one line)."""


def c_node_builder() -> ModuleType:
    """examples/c_node/build.py as a module (loaded once)."""
    global _module
    if _module is None:
        if not BUILD_PY.is_file():
            raise CNodeUnavailable(f"the C node's builder {BUILD_PY} is not there: build the FMU from a source "
                                   "checkout (python examples/c_node/build.py --fmu --robot K --out DIR)")
        spec = importlib.util.spec_from_file_location("wmr_cosim_c_node_build", BUILD_PY)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        _module = mod
    return _module


def build_c_node_fmu(out_dir: Path, robot: int, dbc: Path | None = None, force: bool = False,
                     fmu_name: str | None = None) -> Path:
    """``out_dir/WMRCNode<robot>.fmu``: the C node of `robot` (1-based) as an FMI 3.0 CS Network FMU
    (terminal ``CanChannel``, Tx_Clock a triggered output clock); rebuilt only when an input changes.
    Parameters: u_R, u_L [V], n_robots, dt [s], scenario_digest (UInt64), NominalBitRate,
    DataBitRate (0: no Configuration); outputs: Syncs, Sensors, Commands, Rejected, Heartbeats,
    LastStep, v, omega, Confirms, BusErrors, FormatErrors, ArbitrationLost, Robot."""
    b = c_node_builder()
    try:
        return b.build_fmu(Path(out_dir), int(robot), b.DBC if dbc is None else Path(dbc), force=force,
                           fmu_name=fmu_name)
    except SystemExit as exc:  # the script's one-line errors (a robot the DBC has no messages for, ...)
        raise CNodeBuildError(str(exc)) from None




def __getattr__(name: str):
    if name == "C_NODE_VR":
        return dict(c_node_builder().FMU_VR)
    raise AttributeError(name)
