"""The compiled candump formatter (bus/compiled/candump.py) and the log writer thread (bus/logwriter.py).

Expectations: `bus.log.CandumpWriter` and python-can's `CanutilsLogWriter` (the bytes, the gzip
members at the same flush points), Python's ``'%f'`` formatting (the time stamps), python-can's
readers and asammdf (the frames read back), zlib (the gzip members counted).
"""
from __future__ import annotations

import zlib

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.bus.compiled.candump import candump_lines, channel_bytes, format_time, line_max
from wmr_cosim.bus.compiled.frames import (FL_BRS, FL_ERR, FL_ESI, FL_EXT, FL_FD, FL_RTR, FL_TX, flags_of,
                                           frames_append, from_messages, make_frames, to_messages)
from wmr_cosim.bus.log import GZIP_LEVEL, CandumpWriter, open_logger, open_reader
from wmr_cosim.bus.logwriter import LogWriter
from wmr_cosim.errors import StorageError

I64_MAX = 2**63 - 1


def random_frames(seed: int, n: int, *, kinds: str = "all") -> "Frames":  # noqa: F821
    """n frames: 11/29-bit IDs, every flag combination (kinds="data": data frames only), lengths
    0..64, times uniform, half-way microseconds, exact binary ties (j/128 s), zero, huge, and some
    before the first frame's."""
    rng = np.random.default_rng(seed)
    F = make_frames(n)
    for i in range(n):
        fl = int(rng.integers(0, 128))
        if kinds == "data":
            fl &= ~(FL_RTR | FL_ERR)
            if not fl & FL_FD:
                fl &= ~(FL_BRS | FL_ESI)
        fid = int(rng.integers(0, 1 << 29)) if fl & FL_EXT else int(rng.integers(0, 1 << 11))
        if kinds == "data":
            dlen = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64])) if fl & FL_FD \
                else int(rng.integers(0, 9))
        else:
            dlen = int(rng.integers(0, 65))
        which = int(rng.integers(0, 8))
        t = [int(rng.integers(0, 10**10)), int(rng.integers(0, 10**7)) * 1000 + 500,
             int(rng.integers(0, 1000)) * 7_812_500, 0, I64_MAX - int(rng.integers(0, 10**6)),
             int(rng.integers(0, 2**62)), 1_800_000_000 * 10**9 + int(rng.integers(0, 10**9)),
             int(rng.integers(0, 3)) * 500][which]
        if i == 0:
            t = 5 * 10**9 + 500  # first frame: later ones before it take its time stamp
        elif i == 1:
            t = I64_MAX  # the largest time stamp: 2**63 ns as a double
        frames_append(F, fid, fl, dlen, rng.integers(0, 256, 64).astype(np.uint8), -1, 0, t)
    return F


def reference_file(path, F, flush_at=(), level=None, channel="vcan0"):
    """CandumpWriter fed F's frames as messages, flush() after the frame counts in flush_at."""
    w = CandumpWriter(path, channel, compresslevel=level)
    for i, m in enumerate(to_messages(F)):
        w.on_message_received(m)
        if i + 1 in flush_at:
            w.flush()
    w.stop()
    return path.read_bytes()


def compiled_text(F, channel="vcan0", start=0, stop=None) -> bytes:
    stop = int(F.n[0]) if stop is None else stop
    chan = channel_bytes(channel)
    out = np.zeros((stop - start) * line_max(chan), np.uint8)
    pos, i = candump_lines(F, start, stop, chan, np.full(1, np.nan), out, 0)
    assert i == stop
    return out[:pos].tobytes()


def gzip_members(data: bytes) -> list[bytes]:
    out = []
    while data:
        d = zlib.decompressobj(16 + zlib.MAX_WBITS)
        out.append(d.decompress(data))
        assert d.eof
        data = d.unused_data
    return out


# -- the formatter ---------------------------------------------------------------------------------
def test_time_stamps_are_pythons_percent_f_of_the_double():
    rng = np.random.default_rng(11)
    ties = np.arange(1, 4001, 2) / 128.0  # exactly half-way between two 6-decimal values
    xs = np.concatenate([ties, np.arange(1, 2001, 2) / 2.0**21, rng.uniform(0, 1, 3000), rng.uniform(0, 1e10, 3000),
                         10.0 ** rng.uniform(-12, 10, 3000), -rng.uniform(0, 100, 500),
                         rng.integers(-2**63, I64_MAX, 3000).astype(np.float64) * 1e-9,
                         (rng.integers(0, 10**9, 3000) * 1000 + 500).astype(np.float64) * 1e-9,
                         [0.0, -0.0, 1e-9, 5e-7, 1.5e-6, 2.5e-6, I64_MAX * 1e-9, -I64_MAX * 1e-9, 5e-324]])
    out = np.zeros(40, np.uint8)
    bad = []
    for x in xs.tolist():
        n = format_time(x, out, 0)
        if out[:n].tobytes().decode() != f"{x:f}":
            bad.append((x, out[:n].tobytes().decode(), f"{x:f}"))
    assert bad == []
    # the ties really are ties, and both directions of rounding occur among them
    assert {f"{x:f}"[-1] for x in ties[:8]} >= {"2", "8"} and all((x * 1e6) % 1 == 0.5 for x in ties[:50])


def test_lines_are_those_of_candumpwriter_and_python_can(tmp_path):
    F = random_frames(1, 3000)
    ours = compiled_text(F)
    assert ours == reference_file(tmp_path / "ref.log", F)
    pc = can.CanutilsLogWriter(str(tmp_path / "pc.log"), channel="vcan0")
    for m in to_messages(F):
        pc.on_message_received(m)
    pc.stop()
    assert ours == (tmp_path / "pc.log").read_bytes()
    text = ours.decode()
    # the test frames do cover what they claim
    assert " T\n" in text and " R\n" in text and "##3" in text and "#R" in text and "20000080#" in text
    first = f"({5_000_000_500 * 1e-9:f}) "  # frames stamped before the first take its time stamp
    assert text.startswith(first) and text.count(first) > 100 and "\n(9223372036.854776) " in text
    assert "(0.000000)" not in text
    # a channel given as a number is python-can's "can<N>"
    w = CandumpWriter(tmp_path / "n.log", 1)
    for m in to_messages(F, 0, 5):
        w.on_message_received(m)
    w.stop()
    assert compiled_text(F, 1, 0, 5) == (tmp_path / "n.log").read_bytes() and b" can1 " in compiled_text(F, 1, 0, 5)


@settings(max_examples=examples(40))
@given(st.lists(st.tuples(st.integers(0, 127), st.integers(0, (1 << 29) - 1), st.binary(max_size=64),
                          st.integers(-2**63, I64_MAX)), min_size=1, max_size=20))
def test_random_frames_format_as_candumpwriter(tmp_path_factory, frames):
    F = make_frames(len(frames))
    for fl, fid, data, t in frames:
        fid = fid if fl & FL_EXT else fid & 0x7FF
        frames_append(F, fid, fl, len(data), np.frombuffer(data.ljust(64, b"\0"), np.uint8), -1, 0, t)
    path = tmp_path_factory.mktemp("h") / "ref.log"
    assert compiled_text(F) == reference_file(path, F)


def test_the_formatter_stops_where_out_is_full_and_resumes():
    F = random_frames(2, 50)
    chan = channel_bytes("vcan0")
    whole = compiled_text(F)
    out = np.zeros(3 * line_max(chan) + 10, np.uint8)
    first = np.full(1, np.nan)
    parts, i = [], 0
    while i < 50:
        pos, j = candump_lines(F, i, 50, chan, first, out, 0)
        assert j - i >= min(3, 50 - i) and (j == 50 or len(out) - pos < line_max(chan))  # full up to a longest line
        parts.append(out[:pos].tobytes())
        i = j
    assert b"".join(parts) == whole


def test_fl_tx_maps_to_is_rx():
    m = can.Message(arbitration_id=0x12, is_rx=False, data=b"\x01")
    assert flags_of(m) & FL_TX and not flags_of(can.Message(arbitration_id=0x12, data=b"\x01")) & FL_TX
    F = from_messages([m, can.Message(arbitration_id=0x13)])
    a, b = to_messages(F)
    assert a.is_rx is False and b.is_rx is True


# -- the writer thread: candump text ----------------------------------------------------------
@pytest.mark.parametrize("suffix,level", [(".log", None), (".log.gz", GZIP_LEVEL)])
def test_writer_files_are_candumpwriters_bytes_with_the_same_flush_points(tmp_path, suffix, level):
    F = random_frames(3, 9500)
    cuts = [0, 100, 1000, 1001, 5000, 5100, 9500]  # submissions [cuts[i], cuts[i+1])
    flush_after = {1000, 5100}  # flush() after these submissions
    ref = reference_file(tmp_path / f"ref{suffix}", F, flush_at=flush_after, level=level)
    path = tmp_path / f"new{suffix}"
    w = LogWriter(path)
    sizes = {}
    for a, b in zip(cuts, cuts[1:]):
        w.submit(F, a, b)
        if b in flush_after:
            w.flush()
            sizes[b] = path.stat().st_size  # on disk when flush() returns
    w.stop()
    data = path.read_bytes()
    assert data == ref
    assert w.frames == 9500 and w.last_timestamp == 5_000_000_500 * 1e-9
    if level is not None:
        members = gzip_members(data)
        # 4096 frames a member counted from the last flush: 1000 | 4096, 4 | 4096, 304
        assert [m.count(b"\n") for m in members] == [1000, 4096, 4, 4096, 304]
        assert b"".join(members) == compiled_text(F)
        part = gzip_members(data[:sizes[5100]])
        assert sum(m.count(b"\n") for m in part) == 5100
    else:
        assert data[:sizes[1000]].count(b"\n") == 1000 and data[:sizes[5100]].count(b"\n") == 5100


@pytest.mark.parametrize("suffix", [".log", ".log.gz"])
def test_python_cans_reader_gives_the_frames_back(tmp_path, suffix):
    F = random_frames(4, 600)
    with LogWriter(tmp_path / f"bus{suffix}") as w:
        w.submit(F)
    back = list(can.LogReader(str(tmp_path / f"bus{suffix}")))
    first = int(F.t[0]) * 1e-9
    assert len(back) == 600
    for m, b in zip(to_messages(F), back):
        assert b.timestamp == float(f"{max(m.timestamp, first):f}")
        assert b.is_error_frame == m.is_error_frame
        if m.is_error_frame:
            continue
        assert b.channel == "vcan0"
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_rx) == \
               (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_rx)
        if not m.is_remote_frame:
            assert (b.is_fd, bytes(b.data)) == (m.is_fd, bytes(m.data))
            if m.is_fd:
                assert (b.bitrate_switch, b.error_state_indicator) == (m.bitrate_switch, m.error_state_indicator)


def test_submit_copies_and_the_first_time_stamp_carries_over_a_resume(tmp_path):
    F = random_frames(5, 300)
    ref = reference_file(tmp_path / "ref.log.gz", F, flush_at={120}, level=GZIP_LEVEL)
    path = tmp_path / "bus.log.gz"
    w = LogWriter(path)
    G = make_frames(300)
    G.n[0] = 120
    for name in G._fields[1:]:
        getattr(G, name)[:] = getattr(F, name)
    w.submit(G)
    G.data[:] = 0xEE  # the step reuses its buffer at once
    G.t[:] = 0
    w.flush()
    first = w.last_timestamp
    w.stop()
    # a resumed run: a new writer appends, with the first time stamp of the log so far
    w = LogWriter(path, append=True)
    w.last_timestamp = first
    w.submit(F, 120, 300)
    w.stop()
    assert path.read_bytes() == ref


# -- the writer thread: binary formats ------------------------------------------------------
@pytest.mark.parametrize("suffix", [".asc", ".blf", ".mf4"])
def test_binary_formats_read_back_the_frames(tmp_path, suffix):
    F = random_frames(6, 700, kinds="data")
    for i in range(700):  # time stamps that these formats keep in order (they are not candump's rule)
        F.t[i] = 1_000_000 * i + 500 * (i % 3)
    w = LogWriter(tmp_path / f"bus{suffix}", "vcan0")
    w.submit(F, 0, 300)
    w.flush()
    w.submit(F, 300, 700)
    w.stop()
    direct = open_logger(tmp_path / f"direct{suffix}", "vcan0")
    for m in to_messages(F):
        direct.on_message_received(m)
    direct.stop()
    back = list(open_reader(tmp_path / f"bus{suffix}"))
    back_direct = list(open_reader(tmp_path / f"direct{suffix}"))
    assert len(back) == 700 and len(back_direct) == 700
    for m, b, d in zip(to_messages(F), back, back_direct):
        got = (b.arbitration_id, b.is_extended_id, b.is_fd, bytes(b.data), b.is_rx)
        assert got == (m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data), m.is_rx)
        assert got == (d.arbitration_id, d.is_extended_id, d.is_fd, bytes(d.data), d.is_rx)
        assert b.bitrate_switch == d.bitrate_switch and b.error_state_indicator == d.error_state_indicator
        if m.is_fd:
            assert b.bitrate_switch == m.bitrate_switch
        assert b.timestamp == pytest.approx(m.timestamp, abs=1e-5) and b.timestamp == d.timestamp
    if suffix == ".mf4":
        from asammdf import MDF

        with MDF(str(tmp_path / f"bus{suffix}")) as mdf:
            ids = mdf.get("CAN_DataFrame.ID").samples
            lens = mdf.get("CAN_DataFrame.DataLength").samples
            raw = mdf.get("CAN_DataFrame.DataBytes").samples
        assert ids.tolist() == F.fid[:700].tolist() and lens.tolist() == F.dlen[:700].tolist()
        assert all(bytes(raw[i][:lens[i]]) == F.data[i, :lens[i]].tobytes() for i in range(700))


# -- storage errors -----------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".log", ".log.gz"])
def test_a_full_disk_is_a_storage_error_in_the_callers_thread(tmp_path, suffix):
    if not __import__("os").path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    path = tmp_path / f"bus{suffix}"
    path.symlink_to("/dev/full")
    F = random_frames(7, 5000)
    w = LogWriter(path)
    w.submit(F, 0, 10)
    with pytest.raises(StorageError) as exc:
        w.flush()
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and "No space left on device" in msg
    with pytest.raises(StorageError):  # and at every later call
        w.submit(F, 10, 20)
    w.stop()  # already reported: stop closes without raising again, and returns
    # not flushed by hand: the 4096th frame's write fails in the thread, stop() reports it
    w = LogWriter(path)
    w.submit(F)
    with pytest.raises(StorageError, match="No space left on device"):
        try:
            for _ in range(200):
                w.submit(F, 0, 1)
        finally:
            w.stop()


def test_an_unopenable_path_is_a_storage_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(StorageError, match="could not write the CAN log"):
        LogWriter(tmp_path / "file" / "bus.log")
    with pytest.raises(ValueError, match="unsupported CAN log suffix"):
        LogWriter(tmp_path / "bus.txt")
