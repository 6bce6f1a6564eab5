"""Bus settings of a scenario's [bus] section.

Defaults are sized for the paper's 3-robot scenario at dt = 2 ms on a 1 Mbit/s /
5 Mbit/s CAN FD bus: worst case 41.7 % load (see ``wmr-cosim bus-load`` and
:mod:`bus.load`): SYNC 2.4 %, commands 8.5 %, sensor frames 15.8 %, heartbeats 0.2 %,
NN weights 14.8 % (delta coding, exchange every 0.1 s = 30 % of the consensus
limit 2 / (rho * lambda_max) = 0.333 s for rho = 2 on the path graph). Full float16
arrays every 0.1 s would need 74.8 % on their own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from .log import check_log_name
from .topology import TOPOLOGIES
from .url import parse_bus_url

WEIGHT_ENCODINGS = ("float32", "float16", "delta")


@dataclass(frozen=True)
class BusConfig:
    url: str = "virtual://wmr"  # virtual://NAME | remote://127.0.0.1:PORT | socketcan://IFNAME
    nominal_bitrate: int = 1_000_000  # arbitration phase [bit/s]
    data_bitrate: int = 5_000_000  # CAN FD data phase with bit-rate switch [bit/s]
    weight_period: float = 0.1  # NN-weight exchange period [s]
    weight_encoding: str = "delta"  # float32 | float16 | delta
    log: str = "bus.log.gz"  # CAN log file name in the run directory, format by suffix ("" = no log)
    brs: bool = True  # CAN FD bit-rate switch (data phase at data_bitrate)
    weight_threshold: float = 1e-3  # delta: entries that changed less than this are not sent
    weight_keyframe_every: int = 10  # delta: a full float16 key-frame every N exchanges
    weight_max_frames: int = 16  # delta: at most this many frames per delta exchange (0 = no cap)
    heartbeat_period: float = 0.1  # controller-node heartbeat period [s] (0 = none)
    allow_overload: bool = False  # run even if the worst-case load or a step's frames exceed the bus (cosim.feasibility)
    topology: str = "shared"  # "shared": one bus for everything | "local": a bus per robot + a shared weight bus (bus.topology)

    def validate(self) -> None:
        """Raise ValueError("bus.<field>: ...") for values no bus could use."""
        try:
            parse_bus_url(self.url)
        except ValueError as exc:
            raise ValueError(f"bus.url: {exc}") from None
        for name in ("nominal_bitrate", "data_bitrate"):
            if getattr(self, name) <= 0:
                raise ValueError(f"bus.{name}: must be > 0")
        if self.data_bitrate < self.nominal_bitrate:
            raise ValueError("bus.data_bitrate: must be >= nominal_bitrate")
        if not (math.isfinite(self.weight_period) and self.weight_period > 0):
            raise ValueError("bus.weight_period: must be > 0")
        if self.weight_encoding not in WEIGHT_ENCODINGS:
            raise ValueError(f"bus.weight_encoding: must be one of {', '.join(WEIGHT_ENCODINGS)}")
        if not (math.isfinite(self.weight_threshold) and self.weight_threshold >= 0):
            raise ValueError("bus.weight_threshold: must be >= 0")
        if self.weight_keyframe_every < 1:
            raise ValueError("bus.weight_keyframe_every: must be >= 1")
        if self.weight_max_frames < 0:
            raise ValueError("bus.weight_max_frames: must be >= 0")
        if not (math.isfinite(self.heartbeat_period) and self.heartbeat_period >= 0):
            raise ValueError("bus.heartbeat_period: must be >= 0")
        if self.topology not in TOPOLOGIES:
            raise ValueError(f"bus.topology: must be one of {', '.join(TOPOLOGIES)}, got {self.topology!r}")
        if self.log:
            try:
                check_log_name(self.log)
            except ValueError as exc:
                raise ValueError(f"bus.log: {exc}") from None

    @classmethod
    def field_types(cls) -> dict[str, type]:
        """Field name -> str | int | float | bool (for generic [bus] table checks)."""
        names = {"str": str, "int": int, "float": float, "bool": bool}
        return {f.name: names[f.type] if isinstance(f.type, str) else f.type for f in fields(cls)}
