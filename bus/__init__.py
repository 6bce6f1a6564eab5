"""CAN FD bus layer: catalog (wmr.dbc), codecs, NN-weight transport, bus URLs, timing/load model, logs.

Modules: :mod:`bus.catalog` (DBC codecs, reject counters), :mod:`bus.weights`
(weight segmentation / reassembly), :mod:`bus.url` (``open_bus``, loopback
python-can-remote server), :mod:`bus.timing` (frame lengths, per-step scheduler),
:mod:`bus.load` (analytic load table, consensus period limit), :mod:`bus.log`
(candump / asc / blf logs), :mod:`bus.config` (the scenario's ``[bus]`` table),
:mod:`bus.fec` (erasure-code parity for weight exchanges), :mod:`bus.frames`
(``can.Message`` <-> plain values).
The common names are re-exported here, imported on first use so that
``import bus.config`` stays light.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "BusConfig": "config",
    "Catalog": "catalog",
    "Frame": "catalog",
    "RejectCounter": "catalog",
    "EncodeRangeError": "catalog",
    "SENSOR_FIELDS": "catalog",
    "open_bus": "url",
    "parse_bus_url": "url",
    "BusURLError": "url",
    "BusUnavailableError": "url",
    "start_remote_server": "url",
    "frame_bits": "timing",
    "frame_time": "timing",
    "load_table": "load",
    "consensus_period_limit": "load",
    "open_logger": "log",
    "open_reader": "log",
    "log_channel": "log",
    "parity_count": "fec",
    "message_to_values": "frames",
    "message_from_values": "frames",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'bus' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value
