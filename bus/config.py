"""Bus settings of a scenario's [bus] section."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BusConfig:
    url: str = "virtual://wmr"  # virtual://NAME | remote://127.0.0.1:PORT | socketcan://IFNAME
    nominal_bitrate: int = 1_000_000  # arbitration phase [bit/s]
    data_bitrate: int = 5_000_000  # CAN FD data phase with bit-rate switch [bit/s]
    weight_period: float = 0.1  # NN-weight exchange period [s]
    weight_encoding: str = "float16"  # float32 | float16 | delta
    log: str = "bus.log"  # candump log file name in the run directory ("" = no log)
