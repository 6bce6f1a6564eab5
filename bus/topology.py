"""Bus topologies: which frames travel on which CAN bus.

``[bus] topology`` in a scenario:

* ``"shared"`` (the default, the paper's runs): one bus carries everything: SYNC, every robot's
  commands and sensor frames, NN weights and heartbeats.
* ``"local"``: the realistic wiring, where each robot's motor controller sits on the robot's own
  CAN. Robot k has a local bus ``local-k`` with the master's SYNC, its command and its sensor
  frame; one ``shared`` bus carries the NN weights and heartbeats between the controllers (the
  consensus traffic, the only frames that go from robot to robot). Every bus has the ``[bus]``
  bit rates, its own timing model (arbitration among its own frames only), load table,
  statistics and log.

The frame IDs stay those of the catalog (one DBC): a frame's bus is fixed by its kind and
robot (:func:`segment_index`), so a frame never appears on two buses.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TOPOLOGIES", "LOCAL_KINDS", "SHARED_KINDS", "Segment", "segments", "segment_index", "log_name",
           "log_names"]

TOPOLOGIES = ("shared", "local")
LOCAL_KINDS = ("sync", "command", "sensor")  # the step's own frames: master <-> one robot
SHARED_KINDS = ("weight", "heartbeat")  # robot <-> robot


@dataclass(frozen=True)
class Segment:
    """One bus of a topology: its name, the frame kinds it carries and whose (0-based robots)."""
    name: str
    kinds: tuple[str, ...]
    robots: tuple[int, ...]

    @property
    def carries_steps(self) -> bool:
        """True if SYNC goes out on this bus (it has a step cycle)."""
        return "sync" in self.kinds


def segments(n_robots: int, topology: str = "shared") -> list[Segment]:
    """The buses of `topology` for `n_robots` robots, in a fixed order (the shared bus first)."""
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology: must be one of {', '.join(TOPOLOGIES)}, got {topology!r}")
    everyone = tuple(range(n_robots))
    if topology == "shared":
        return [Segment("bus", LOCAL_KINDS + SHARED_KINDS, everyone)]
    return ([Segment("shared", SHARED_KINDS, everyone)]
            + [Segment(f"local-{k + 1}", LOCAL_KINDS, (k,)) for k in range(n_robots)])


def segment_index(segs: list[Segment], kind: str, robot: int | None) -> int:
    """Index in `segs` of the bus that carries a frame of `kind` from or to `robot` (0-based;
    None for SYNC, which goes out on every bus that carries steps: the first one is returned)."""
    if len(segs) == 1:
        return 0
    for i, s in enumerate(segs):
        if kind in s.kinds and (robot is None or robot in s.robots):
            return i
    raise ValueError(f"no bus carries {kind} frames of robot {robot}")


def log_name(base: str, seg: Segment, n_segments: int) -> str:
    """The log file of `seg`: `base` itself for a single bus, else `bus-local-3.log` style names
    (the segment's name before the first suffix of `base`: bus.log.gz -> bus-local-3.log.gz)."""
    if n_segments == 1 or not base:
        return base
    stem, dot, suffix = base.partition(".")
    return f"{stem}-{seg.name}{dot}{suffix}"


def log_names(base: str, n_robots: int, topology: str = "shared") -> list[str]:
    """Every bus's log file name in the run directory, in `segments` order ([] without a log)."""
    if not base:
        return []
    segs = segments(n_robots, topology)
    return [log_name(base, s, len(segs)) for s in segs]
