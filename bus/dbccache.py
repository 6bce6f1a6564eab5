"""The DBC's messages without parsing the DBC every time a process starts.

cantools parses ``bus/wmr.dbc`` (162 messages) in about 0.5 s: a good part of the start-up of
every process that builds a `bus.catalog.Catalog` (a run, each real-time controller, the plant
side). What the catalog and the compiled codecs need from it is the messages and their signals:
IDs, lengths, flags, senders, cycle times, and per signal its bit layout, conversion, range,
unit, comment, choices and receivers. `messages(path)` returns those as real cantools
``Message`` / ``Signal`` objects, rebuilt from a JSON description of them that the first parse
of that DBC wrote (about 0.04 s instead of 0.5 s). The description is keyed by the sha256 of the
DBC's bytes and the cantools version, so an edited DBC or another cantools is parsed again; a
cache that cannot be read or written is ignored (the DBC is then parsed, as without it). Nothing
else is derived here: the DBC stays the one source of frame layouts.

Where: ``$XDG_CACHE_HOME/wmr-cosim/dbc/`` (``~/.cache`` by default; ``WMR_DBC_CACHE`` names
another folder, ``WMR_DBC_CACHE=off`` turns it off). JSON, never pickle.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cantools
from cantools.database.can import Message, Signal
from cantools.database.conversion import BaseConversion

__all__ = ["messages", "describe", "rebuild", "cache_path"]

FORMAT = 1


def _cache_root() -> Path | None:
    env = os.environ.get("WMR_DBC_CACHE")
    if env == "off":
        return None
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "wmr-cosim" / "dbc"


def cache_path(dbc_bytes: bytes, strict: bool) -> Path | None:
    """The description's file for these DBC bytes (None: caching is off)."""
    root = _cache_root()
    if root is None:
        return None
    h = hashlib.sha256(dbc_bytes)
    h.update(f"\0cantools {cantools.__version__}\0format {FORMAT}\0strict {int(strict)}".encode())
    return root / f"{h.hexdigest()[:32]}.json"


def _comment(obj: Any) -> Any:
    c = getattr(obj, "comments", None)
    return None if c is None else {("" if k is None else str(k)): v for k, v in c.items()}


def _uncomment(c: Any) -> Any:
    return None if c is None else {(None if k == "" else k): v for k, v in c.items()}


def describe(msgs: list[Message]) -> list[dict]:
    """The JSON description of messages (what `rebuild` needs; plain numbers and strings)."""
    out = []
    for m in msgs:
        if m.contained_messages or m.is_multiplexed() or m.signal_groups:
            raise ValueError(f"{m.name}: container, multiplexed or grouped messages are not described")
        sigs = []
        for s in m.signals:
            conv = s.conversion
            sigs.append({
                "name": s.name, "start": s.start, "length": s.length, "byte_order": s.byte_order,
                "is_signed": s.is_signed, "raw_initial": s.raw_initial, "raw_invalid": s.raw_invalid,
                "scale": conv.scale, "offset": conv.offset, "is_float": conv.is_float,
                "choices": None if conv.choices is None else [[int(k), str(v)] for k, v in conv.choices.items()],
                "minimum": s.minimum, "maximum": s.maximum, "unit": s.unit, "comment": _comment(s),
                "receivers": list(s.receivers), "spn": s.spn,
            })
        out.append({
            "frame_id": m.frame_id, "name": m.name, "length": m.length, "signals": sigs,
            "header_byte_order": m.header_byte_order, "unused_bit_pattern": m.unused_bit_pattern,
            "comment": _comment(m), "senders": list(m.senders), "send_type": m.send_type,
            "cycle_time": m.cycle_time, "is_extended_frame": m.is_extended_frame, "is_fd": m.is_fd,
            "bus_name": m.bus_name, "protocol": m.protocol,
        })
    return out


def rebuild(desc: list[dict]) -> list[Message]:
    """cantools Messages from `describe`'s output, signals in the described order."""
    msgs = []
    for d in desc:
        sigs = []
        for s in d["signals"]:
            choices = None if s["choices"] is None else {int(k): v for k, v in s["choices"]}
            conv = BaseConversion.factory(scale=s["scale"], offset=s["offset"], choices=choices,
                                          is_float=s["is_float"])
            sigs.append(Signal(name=s["name"], start=s["start"], length=s["length"], byte_order=s["byte_order"],
                               is_signed=s["is_signed"], raw_initial=s["raw_initial"],
                               raw_invalid=s["raw_invalid"], conversion=conv, minimum=s["minimum"],
                               maximum=s["maximum"], unit=s["unit"], comment=_uncomment(s["comment"]),
                               receivers=s["receivers"], spn=s["spn"]))
        msgs.append(Message(frame_id=d["frame_id"], name=d["name"], length=d["length"], signals=sigs,
                            header_byte_order=d["header_byte_order"], unused_bit_pattern=d["unused_bit_pattern"],
                            comment=_uncomment(d["comment"]), senders=d["senders"], send_type=d["send_type"],
                            cycle_time=d["cycle_time"], is_extended_frame=d["is_extended_frame"],
                            is_fd=d["is_fd"], bus_name=d["bus_name"], protocol=d["protocol"],
                            strict=False, sort_signals=None))  # checked by the strict parse that wrote it
    return msgs


def _write(path: Path, desc: list[dict]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".dbc-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump({"format": FORMAT, "messages": desc}, fh)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass  # a read-only or full cache folder: the next process parses the DBC again


def messages(path: str | Path, *, strict: bool = True) -> list[Message]:
    """The messages of the DBC at `path`, as `cantools.database.load_file(path, strict=strict)`
    gives them, from the description cache when it holds this DBC."""
    data = Path(path).read_bytes()
    where = cache_path(data, strict)
    if where is not None:
        try:
            with open(where, encoding="utf-8") as fh:
                doc = json.load(fh)
            if doc.get("format") == FORMAT:
                return rebuild(doc["messages"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass  # missing, partly written by a killed process, or damaged: parse the DBC
    db = cantools.database.load_string(data.decode("utf-8"), database_format="dbc", strict=strict)
    msgs = list(db.messages)
    if where is not None:
        try:
            desc = describe(msgs)
        except ValueError:
            return msgs  # a DBC with features the description leaves out is always parsed
        _write(where, desc)
    return msgs
