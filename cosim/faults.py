"""Fault injection: a manipulator between the controller nodes, the plant bridge and the bus.

In libcosim's terms the master has observers (read-only: the trace, the Rerun recording,
metrics) and manipulators (may change what flows between the simulators). The fault
manipulator (compiled: `cosim.step.faults`; its Python view `cosim.step.faultview`) is the
co-simulation's one manipulator. It touches frames at two points of the lockstep
loop and never reaches into a node or the plant:

* **enqueue** (a node or the bridge hands a frame to the bus model): fixed or random
  extra delay in steps, duplication, reordering (a frame waits for the next frame of its
  ID and goes after it), silence (a node's frames never reach the bus), and frames of
  foreign nodes: a babbling node flooding one ID at a rate, and weight arrays injected on
  a robot's weight ID (valid arrays of a node that is no graph neighbour; stale replays,
  incomplete, corrupted and non-finite arrays on a real neighbour's ID);
* **delivery** (a frame's transmission ends): loss (the frame took its bus time but no
  receiver gets it; lost frames are not in bus.log) and bit flips in the payload (one
  random data bit of a COPY of the frame, so the sender's object is never changed).

Random decisions come from one numpy Generator seeded from ``run.seed`` (a separate
stream, so seeds do not correlate with anything else), drawn in simulation order: the
same scenario and seed give bit-identical runs, and the Generator's state is part of a
checkpoint. `FaultConfig` is the scenario's ``[faults]`` section (scenarios/README.md);
it also holds the parameters of the nodes' and the bridge's reactions (timeouts), which
are active in every run, faults injected or not.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

__all__ = ["FaultConfig", "KindRates", "KindSteps", "Silence", "Babble", "ForeignWeights",
           "KINDS", "FOREIGN_KINDS", "BABBLE_PAYLOADS", "ORIGIN_MASTER", "ORIGIN_INJECT", "origin_babble",
           "parse_node", "MAX_TIME", "process_faults", "merge_reports", "node_fault_counts"]

KINDS = ("sync", "command", "sensor", "weight", "heartbeat")
FOREIGN_KINDS = ("valid", "stale", "incomplete", "corrupted", "nonfinite")
REENTRY = ("retime", "wait")
BABBLE_PAYLOADS = ("random", "zeros", "ones")
MAX_TIME = 1e6  # s: "until the end of the run"
FAULT_STREAM = 0x6661756C74  # "fault": the fault Generator's stream, apart from any other use of run.seed

# origins of the frames in the bus model: r >= 0 controller node r; the plant bridge; foreign nodes
ORIGIN_MASTER = -1
ORIGIN_INJECT = -2  # injected weight arrays


def origin_babble(i: int) -> int:
    return -3 - i


# ---------------------------------------------------------------------------------------
# configuration ([faults] in a scenario)


@dataclass(frozen=True)
class KindRates:
    """A probability per frame kind, each in [0, 1]."""
    sync: float = 0.0
    command: float = 0.0
    sensor: float = 0.0
    weight: float = 0.0
    heartbeat: float = 0.0

    def values(self) -> tuple[float, ...]:
        return tuple(getattr(self, k) for k in KINDS)

    def any(self) -> bool:
        return any(v > 0 for v in self.values())


@dataclass(frozen=True)
class KindSteps:
    """A number of communication steps per frame kind, each in [0, 1000]."""
    sync: int = 0
    command: int = 0
    sensor: int = 0
    weight: int = 0
    heartbeat: int = 0

    def values(self) -> tuple[int, ...]:
        return tuple(getattr(self, k) for k in KINDS)

    def any(self) -> bool:
        return any(v > 0 for v in self.values())


@dataclass(frozen=True)
class Silence:
    """A node off the bus for [start, stop): it sends nothing and receives nothing."""
    node: str = ""  # "controller:N" or "plant:N", N = robot number (1-based) or robot name
    start: float = 0.0  # s
    stop: float = 0.0  # s


@dataclass(frozen=True)
class Babble:
    """A node flooding the bus with one ID: at most one frame queued, at most rate_hz frames per s."""
    id: int = 0x100  # 11-bit arbitration ID (0x100: below commands and sensors, above weights)
    rate_hz: float = 1000.0
    start: float = 0.0  # s
    stop: float = MAX_TIME  # s
    dlc: int = 64  # data bytes (a CAN FD length)
    payload: str = "random"  # random | zeros | ones


@dataclass(frozen=True)
class ForeignWeights:
    """Weight arrays injected on robot N's weight ID every `period` s in [start, stop)."""
    robot: int = 0  # robot number 1..32 whose WSEG ID the frames carry (need not be in the scenario)
    kind: str = "valid"  # valid | stale | incomplete | corrupted | nonfinite
    period: float = 1.0  # s
    start: float = 0.0  # s
    stop: float = MAX_TIME  # s


@dataclass(frozen=True)
class FaultConfig:
    # -- injected faults (the manipulator) ---------------------------------------------
    start: float = 0.0  # s: loss, delay, duplicate, reorder, bitflip act in [start, stop)
    stop: float = MAX_TIME  # s
    loss: KindRates = field(default_factory=KindRates)  # probability a frame is lost
    delay_steps: KindSteps = field(default_factory=KindSteps)  # fixed extra delay
    delay_random_steps: KindSteps = field(default_factory=KindSteps)  # extra delay uniform in 0..N
    duplicate: KindRates = field(default_factory=KindRates)  # probability a frame goes out twice
    reorder: KindRates = field(default_factory=KindRates)  # probability a frame goes after the next of its ID
    bitflip: KindRates = field(default_factory=KindRates)  # probability one payload bit of a frame flips
    silent: tuple[Silence, ...] = ()
    babble: tuple[Babble, ...] = ()
    foreign_weights: tuple[ForeignWeights, ...] = ()
    # -- reactions (active in every run) ---------------------------------------------------
    command_timeout: float = 0.02  # s: plant bridge applies 0 V without a valid command this long (0 = never)
    sensor_wait: float = 0.0  # s after SYNC a node waits for its sensor frame (0 = half a step)
    sensor_hold_steps: int = 5  # steps a node reuses its last measurement, then commands 0 V
    neighbour_timeout: float = 0.0  # s without a verified array before a neighbour is dropped (0 = auto)
    weight_parity: float = 0.0  # erasure-code parity frames per weight frame (0 = none), see bus.fec
    reentry: str = "retime"  # after a gap: "retime" (delay the reference to start inside the barriers) | "wait"

    @property
    def injects(self) -> bool:
        """True if any fault is injected (the manipulator is needed)."""
        return bool(self.loss.any() or self.delay_steps.any() or self.delay_random_steps.any()
                    or self.duplicate.any() or self.reorder.any() or self.bitflip.any()
                    or self.silent or self.babble or self.foreign_weights)

    def is_default(self) -> bool:
        return self == FaultConfig()


def parse_node(spec: str, names: list[str]) -> tuple[str, int]:
    """("controller" | "plant", robot index 0-based) of "controller:2" / "plant:robot2"; ValueError if bad."""
    side, sep, who = spec.partition(":")
    if not sep or side not in ("controller", "plant") or not who:
        raise ValueError(f'expected "controller:N" or "plant:N" (N = robot number or name), got {spec!r}')
    if who.isdigit():
        n = int(who)
        if not 1 <= n <= len(names):
            raise ValueError(f"robot number {n} is not in 1..{len(names)}")
        return side, n - 1
    if who not in names:
        raise ValueError(f"no robot named {who!r} (robots: {', '.join(names)})")
    return side, names.index(who)


# ---------------------------------------------------------------------------------------
# the manipulator


INJECTED = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced")


# ---------------------------------------------------------------------------------------
# real time: the same manipulator in front of a real bus


def process_faults(cfg: FaultConfig, side: str, r: int | None, names: list[str]) -> FaultConfig:
    """The part of `cfg` one real-time process applies (`RealtimeFaults`): robot r's controller
    process ("controller") its own silences; the plant process ("plant") the plant sides'
    silences and the foreign nodes (babbling, injected weight arrays), which on a real bus are
    one more node and here ride on the plant process. Loss, delay, duplication, reordering and
    bit flips act per frame kind on what each process sends: SYNC and sensor frames in the
    plant process, commands, weight segments and heartbeats in the controllers'."""
    keep = []
    for s in cfg.silent:
        sd, rs = parse_node(s.node, names)
        if sd == side and (side == "plant" or rs == r):
            keep.append(s)
    if side == "plant":
        return replace(cfg, silent=tuple(keep))
    return replace(cfg, silent=tuple(keep), babble=(), foreign_weights=())


def merge_reports(reports: list[dict]) -> dict:
    """`FaultInjector.report()`s of several processes as one (counts added key by key)."""
    out: dict = {}
    for rep in reports:
        for key, v in rep.items():
            if isinstance(v, dict):
                d = out.setdefault(key, {})
                for kk, n in v.items():
                    d[kk] = d.get(kk, 0) + n
            else:
                out[key] = out.get(key, 0) + v
    return out


def node_fault_counts(node, dt: float) -> dict:
    """One controller node's reactions, as the `faults.controllers` section of metrics.json has them."""
    keys = ("sensor_holds", "sensor_timeout_steps", "stale_sensor_frames", "implausible_sensor_frames",
            "barrier_violations", "filter_restarts", "neighbour_drops", "neighbour_rejoins",
            "weight_arrays_accepted", "weight_arrays_refused", "weight_encode_errors", "parity_frames_sent")
    d = {k: node.counts[k] for k in keys}
    d["weight_rejects"] = node.receiver.rejects.as_dict() if node.receiver is not None else {}
    d["reference_delay_s"] = node.ref_delay_steps * dt
    if node.fec is not None:
        d["parity_rebuilt_arrays"] = node.fec.rebuilt_arrays
        d["parity_rebuilt_frames"] = node.fec.rebuilt_frames
    return d
