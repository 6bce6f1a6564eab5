"""bus.dbccache: the DBC's messages rebuilt from their JSON description are the messages cantools
parses from the DBC (every attribute the project or a tool reads, and the same bytes on encode and
values on decode); the cache is keyed by the DBC's bytes and survives damage."""
from __future__ import annotations

import json
import random

import cantools
import pytest

from wmr_cosim.bus import dbccache
from wmr_cosim.bus.catalog import DBC_PATH, SECURED_DBC_PATH, Catalog

MSG_ATTRS = ("frame_id", "name", "length", "header_byte_order", "unused_bit_pattern", "comment", "comments",
             "senders", "receivers", "send_type", "cycle_time", "is_extended_frame", "is_fd", "bus_name",
             "protocol")
SIG_ATTRS = ("name", "start", "length", "byte_order", "is_signed", "raw_initial", "raw_invalid", "initial",
             "invalid", "minimum", "maximum", "unit", "comment", "comments", "receivers", "spn", "is_float",
             "scale", "offset", "choices", "is_multiplexer")


def _same(a, b, attrs, what):
    for n in attrs:
        assert getattr(a, n) == getattr(b, n), f"{what}.{n}: {getattr(a, n)!r} != {getattr(b, n)!r}"


def _values(msg, rng):
    vals = {}
    for s in msg.signals:
        lo = s.minimum if s.minimum is not None else -1.0
        hi = s.maximum if s.maximum is not None else 1.0
        v = rng.uniform(lo, hi)
        vals[s.name] = v if s.is_float or s.scale != 1 else int(round(v))
    return vals


@pytest.mark.parametrize("path", [DBC_PATH, SECURED_DBC_PATH], ids=["plain", "secoc"])
def test_rebuilt_messages_are_cantools_own(path, tmp_path, monkeypatch):
    monkeypatch.setenv("WMR_DBC_CACHE", str(tmp_path))
    ref = cantools.database.load_file(str(path), strict=True).messages
    first = dbccache.messages(path)                      # parses and writes the description
    assert len(list(tmp_path.glob("*.json"))) == 1
    again = dbccache.messages(path)                      # rebuilt from it
    rng = random.Random(7)
    for got in (first, again):
        assert [m.name for m in got] == [m.name for m in ref]
        for m, r in zip(got, ref):
            _same(m, r, MSG_ATTRS, m.name)
            assert [s.name for s in m.signals] == [s.name for s in r.signals]
            for s, t in zip(m.signals, r.signals):
                _same(s, t, SIG_ATTRS, f"{m.name}.{s.name}")
                assert type(s.conversion) is type(t.conversion)
            for _ in range(5):
                vals = _values(r, rng)
                data = r.encode(vals, strict=False)
                assert m.encode(vals, strict=False) == data
                assert m.decode(data, decode_choices=False) == r.decode(data, decode_choices=False)


def test_the_catalog_codes_as_before_with_and_without_the_cache(tmp_path, monkeypatch):
    """A catalog built from the description encodes and decodes as cantools' parse does."""
    monkeypatch.setenv("WMR_DBC_CACHE", str(tmp_path))
    cat = Catalog()
    ref = cantools.database.load_file(str(DBC_PATH), strict=True)
    msg = cat.encode_sensor(2, 41, [0.5, -2.5, 0.25, 0.3, -0.1, 4.0, -4.0, 0.2, -0.3])
    dec = ref.get_message_by_frame_id(msg.arbitration_id).decode(bytes(msg.data))
    assert dec["step"] == 41 and dec["y"] == pytest.approx(-2.5, abs=5e-6)
    assert cat.db.get_message_by_name("SENS_02").frame_id == msg.arbitration_id


def test_an_edited_dbc_is_parsed_again_and_a_damaged_cache_is_ignored(tmp_path, monkeypatch):
    monkeypatch.setenv("WMR_DBC_CACHE", str(tmp_path / "cache"))
    dbc = tmp_path / "x.dbc"
    text = DBC_PATH.read_text()
    dbc.write_text(text)
    dbccache.messages(dbc)
    (entry,) = (tmp_path / "cache").glob("*.json")
    entry.write_text(entry.read_text()[:1000])           # a write cut short
    assert [m.name for m in dbccache.messages(dbc)] == [m.name for m in cantools.database.load_file(str(dbc)).messages]
    json.loads(entry.read_text())                         # rewritten whole
    dbc.write_text(text.replace('BO_ 16 SYNC', 'BO_ 17 SYNC', 1))
    sync = [m for m in dbccache.messages(dbc) if m.name == "SYNC"][0]
    assert sync.frame_id == 17                            # the edit is seen: another key
    assert len(list((tmp_path / "cache").glob("*.json"))) == 2


def test_off_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("WMR_DBC_CACHE", "off")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert dbccache.messages(DBC_PATH)
    assert not any(tmp_path.rglob("*.json"))
