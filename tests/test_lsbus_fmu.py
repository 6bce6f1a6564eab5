"""WMRCanBus, the FMI-LS-BUS Bus Simulation FMU (lsbus_fmus/), driven by fmpy.

Independent expectations: `bus.timing.BusScheduler` (the same frames give the same arbitration,
start and delivery times), `bus.timing.frame_time_ns` per frame kind, the Python codec
`bus.lsbus` (the C header's bytes and problem rules), the FMI-LS-BUS rules written in the tests
(who gets Confirm, Arbitration Lost, Bus Error with which flags), binomial bounds for random
error injection, and fmpy's validation of the FMUs.
"""
from __future__ import annotations

import random
import subprocess

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from conftest import examples
from test_lsbus_codec import BAD, SPEC

from wmr_cosim.bus import lsbus as L
from wmr_cosim.bus.timing import frame_time_ns
from oracles.timing import BusScheduler
from wmr_cosim.lsbus_fmus.build import DEFAULT_BUILD_DIR, SOURCE_DIR, NodeFrame, build_bus, build_node, validate
from wmr_cosim.lsbus_fmus.master import BusHarness, LsBusError, LsBusSystem, records

NOM, DAT = 1_000_000, 5_000_000


@pytest.fixture(scope="module")
def fmus():
    d = DEFAULT_BUILD_DIR  # rebuilt only when a source changes (sha256 of the inputs)
    return {"countdown": build_bus(d, 4, "countdown"), "triggered": build_bus(d, 4, "triggered"), "dir": d}


def _run(path, inputs, stop=20_000_000, params=None, rx_first=False):
    h = BusHarness(path, params, rx_first)
    try:
        out = h.run(inputs, stop)
        counters = {n: h.get(n) for n in ("FramesDelivered", "BusErrors", "ArbitrationLosses", "FormatErrorsSent",
                                           "ConfigurationConflicts", "FramesDropped", "Undelivered", "LateEvents",
                                           "IgnoredOperations", "BusNominalBitRate")}
        return out, counters, h.log
    finally:
        h.close()


def _ops(out):
    """[(t, terminal, op)] of the bus's Tx_Data values."""
    res = []
    for t, k, raw in out:
        d = L.decode(raw)
        assert not d.problems, d.problems
        res.extend((t, k, op) for op in d.ops)
    return res


def test_the_fmus_validate(fmus):
    for p in (fmus["countdown"], fmus["triggered"],
              build_node(fmus["dir"], "n", [NodeFrame(1000, 5, b"x")], [(1, NOM)], countdown=True),
              build_node(fmus["dir"], "m", [NodeFrame(1000, 5, b"x")], [(1, NOM)], reply=(1, 2))):
        assert validate(p) == [], p


# --- the C codec header --------------------------------------------------------------------

_C_PROG = r"""
#include <stdio.h>
#include <stdlib.h>
#include "lsbus_can.h"
static void hex(const uint8_t *b, long n) { for (long i = 0; i < n; i++) printf("%02X", b[i]); printf("\n"); }
int main(int argc, char **argv) {
    static uint8_t o[4096], d[12] = {0,1,2,3,4,5,6,7,8,9,10,11}, x[3] = {0xAA,0xBB,0xCC}, w[8] = {0x42,0,0,0,8,0,0,0};
    static uint8_t e[4] = {0xDE, 0xAD, 0xBE, 0xEF};
    if (argc > 1) {  /* read: one line "off len code problem" per operation of each input line (hex) */
        FILE *f = fopen(argv[1], "r"); static char line[1 << 17]; static uint8_t buf[1 << 16];
        while (fgets(line, sizeof line, f)) {
            size_t n = 0, pos = 0; LsOp op;
            for (char *p = line; p[0] && p[1] && p[0] != '\n'; p += 2) { unsigned v; sscanf(p, "%2x", &v); buf[n++] = v; }
            while (ls_next(buf, n, &pos, &op)) printf("%zu %zu %u %d;", op.off, op.len, op.code, op.problem);
            printf("\n");
        }
        return 0;
    }
    hex(o, ls_put_transmit(o, 4096, 0, 0x123, 0, 0, 0, 0, 0, e, 4));
    hex(o, ls_put_transmit(o, 4096, 0, 0x18FF00AA, 1, 0, 1, 0, 0, e, 0));
    hex(o, ls_put_transmit(o, 4096, 0, 0x1ABCDEF0, 1, 1, 0, 1, 0, d, 12));
    hex(o, ls_put_transmit(o, 4096, 0, 0x7FF, 0, 1, 0, 0, 1, d, 0));
    hex(o, ls_put_xl(o, 4096, 0, 0x7FF, 0, 1, 3, 0x2A, 0x11223344, x, 3));
    hex(o, ls_put_confirm(o, 4096, 0, 0x20));
    hex(o, ls_put_arbitration_lost(o, 4096, 0, 0x1FFFFFFF));
    hex(o, ls_put_bus_error(o, 4096, 0, 0x80, 4, 2, 1));
    hex(o, ls_put_configuration(o, 4096, 0, 1, 500000));
    hex(o, ls_put_configuration(o, 4096, 0, 2, 2000000));
    hex(o, ls_put_configuration(o, 4096, 0, 3, 10000000));
    hex(o, ls_put_configuration(o, 4096, 0, 4, 2));
    hex(o, ls_put_status(o, 4096, 0, 2));
    hex(o, ls_put_wakeup(o, 4096, 0));
    hex(o, ls_put_format_error(o, 4096, 0, w, 8));
    printf("%ld %ld\n", ls_put_confirm(o, 11, 0, 1), ls_put_wakeup(o, 20, 13));  /* no room: -1 -1 */
    return 0;
}
"""


def test_the_c_header_writes_the_standards_bytes_and_reads_like_the_python_codec(tmp_path):
    src = tmp_path / "prog.c"
    src.write_text(_C_PROG)
    exe = tmp_path / "prog"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Werror", "-I", str(SOURCE_DIR), str(src), "-o", str(exe)],
                   check=True, capture_output=True)
    lines = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    assert lines[:len(SPEC)] == [s.replace(" ", "") for _, s in SPEC]
    assert lines[len(SPEC)] == "-1 -1"
    # reading: the same operations, lengths and problem reasons as bus.lsbus.decode
    rng = random.Random(25)
    good = [L.encode_op(op) for op, _ in SPEC]
    bufs = [b"".join(good)] + [bytes.fromhex(b.replace(" ", "")) + good[5] for b, _ in BAD]
    for _ in range(300):
        raw = bytearray(b"".join(rng.sample(good, rng.randrange(1, 5))))
        for _ in range(rng.randrange(0, 4)):
            i = rng.randrange(len(raw))
            raw[i] = rng.randrange(256)
        bufs.append(bytes(raw[:rng.randrange(len(raw) + 1)]))
    inp = tmp_path / "in.txt"
    inp.write_text("\n".join(b.hex() for b in bufs) + "\n")
    got = subprocess.run([str(exe), str(inp)], check=True, capture_output=True, text=True).stdout.split("\n")
    problems = 0
    for raw, line in zip(bufs, got):
        d = L.decode(raw)
        want = sorted([(o, len(L.encode_op(op)), L.encode_op(op)[0], 0) for o, op in zip(d.offsets, d.ops)] +
                      [(p.offset, len(p.data), raw[p.offset] if p.reason not in ("truncated",) else 0, p.code)
                       for p in d.problems])
        have = [tuple(int(v) for v in item.split()) for item in line.split(";") if item]
        # op codes are u32; compare the low byte for problems with an unreadable code
        assert [(o, n, c & 0xFF if pr else c, pr) for o, n, c, pr in have] == want, raw.hex()
        problems += len(d.problems)
    assert problems > 100  # the mutated buffers did exercise the problem rules


# --- timing and arbitration: the same as bus.timing.BusScheduler ----------------------------

def _expected(frames, step_ns=100_000):
    """BusScheduler's deliveries for [(t, terminal, id, n)], enqueued in (t, terminal) order."""
    s = BusScheduler(step_ns, NOM, DAT, brs=True, fd=True, kinds={})
    seen = []
    s.observer = seen.append
    for i, (t, k, fid, n) in enumerate(frames):
        s.enqueue(fid, n, t, item=i)
    while s.pending():
        s.advance()
    return [(item, fid, start, done) for _, fid, _, start, done, item in seen]


_frame = st.tuples(st.integers(0, 2_000) .map(lambda u: u * 1000 + 0), st.integers(0, 3), st.integers(0, 0x7FF),
                   st.sampled_from(L.FD_LENGTHS))


@pytest.mark.parametrize("kind", ["countdown", "triggered"])
@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                           HealthCheck.function_scoped_fixture])
@given(frames=st.lists(_frame, min_size=1, max_size=25), rx_first=st.booleans(), jitter=st.integers(0, 999))
def test_deliveries_are_those_of_the_bus_scheduler(fmus, kind, frames, rx_first, jitter):
    frames = sorted((t + jitter * (k == 2), k, fid, n) for t, k, fid, n in frames)
    inputs = [(t, k, L.encode_op(L.CanFdTransmit(fid, False, True, False, bytes([i % 256]) * n)))
              for i, (t, k, fid, n) in enumerate(frames)]
    out, c, log = _run(fmus[kind], inputs, rx_first=rx_first)
    exp = _expected(frames)
    got = [(r["start_ns"], r["t_ns"], r["id"], r["from"], r["queued_ns"]) for r in records(log, kind="frame")]
    assert got == [(start, done, fid, f"Node{frames[i][1] + 1}", frames[i][0]) for i, fid, start, done in exp]
    # every other terminal gets the frame, the sender a Confirm, at the delivery time; nothing else
    want = []
    for i, fid, start, done in exp:
        t, k, _, n = frames[i]
        for j in range(4):
            op = L.Confirm(fid) if j == k else L.CanFdTransmit(fid, False, True, False, bytes([i % 256]) * n)
            want.append((done, j, op))
    assert sorted(_ops(out), key=repr) == sorted(want, key=repr)
    assert c["FramesDelivered"] == len(frames) and c["Undelivered"] == c["LateEvents"] == 0


CASES = [  # (operation, fd, brs, extended, bytes on the wire for the timing)
    (L.CanTransmit(0x123, False, False, bytes(8)), False, False, False, 8),
    (L.CanTransmit(0x123, False, False, b""), False, False, False, 0),
    (L.CanTransmit(0x1234567, True, False, bytes(5)), False, False, True, 5),
    (L.CanTransmit(0x123, False, True, bytes(4)), False, False, False, 0),  # remote: no data field
    (L.CanFdTransmit(0x123, False, False, False, bytes(64)), True, False, False, 64),
    (L.CanFdTransmit(0x123, False, True, False, bytes(20)), True, True, False, 20),
    (L.CanFdTransmit(0x1ABCDE, True, True, True, bytes(12)), True, True, True, 12),
    (L.CanFdTransmit(0x1ABCDE, True, False, False, bytes(48)), True, False, True, 48),
]


@pytest.mark.parametrize("op,fd,brs,ext,n", CASES, ids=[f"{type(c[0]).__name__}-{i}" for i, c in enumerate(CASES)])
def test_every_frame_kind_takes_frame_time_ns(fmus, op, fd, brs, ext, n):
    nominal, data = 500_000, 2_000_000
    out, c, log = _run(fmus["countdown"], [(7000, 1, L.encode_op(op))],
                       params={"NominalBitRate": nominal, "DataBitRate": data})
    (rec,) = records(log, kind="frame")
    assert rec["start_ns"] == 7000
    assert rec["t_ns"] - 7000 == frame_time_ns(n, nominal, data, fd, brs, ext)
    assert [(t, k, o) for t, k, o in _ops(out) if k == 1] == [(rec["t_ns"], 1, L.Confirm(op.id))]
    assert (rec["t_ns"], 0, op) in _ops(out)


# --- the other operations ------------------------------------------------------------------

def _fd(fid, n=8, b=0):
    return L.encode_op(L.CanFdTransmit(fid, False, True, False, bytes([b]) * n))


def test_discard_and_notify_loses_the_frame_and_says_so_at_the_end_of_the_winner(fmus):
    cfg = L.encode_op(L.Configuration(L.CFG_ARBITRATION_LOST_BEHAVIOR, L.DISCARD_AND_NOTIFY))
    t_win = 1000 + frame_time_ns(8, NOM, DAT)
    for kind in ("countdown", "triggered"):
        out, c, _ = _run(fmus[kind], [(0, 1, cfg), (1000, 0, _fd(0x10)), (1000, 1, _fd(0x20)), (1000, 2, _fd(0x30))])
        ops = _ops(out)
        assert (t_win, 1, L.ArbitrationLost(0x20)) in ops
        assert not any(isinstance(o, L.CanFdTransmit) and o.id == 0x20 for _, _, o in ops)
        # a buffering node's frame (0x30) follows the winner at once
        assert (t_win + frame_time_ns(8, NOM, DAT), 2, L.Confirm(0x30)) in ops
        assert c["ArbitrationLosses"] == 1 and c["FramesDelivered"] == 2


@pytest.mark.parametrize("code,primary", [(L.ERR_CRC, 1), (L.ERR_ACK, 0), (L.ERR_BIT, 0), (L.ERR_FORM, 1)])
def test_an_injected_error_reaches_every_node_and_the_frame_is_retransmitted(fmus, code, primary):
    out, c, _ = _run(fmus["countdown"], [(1000, 0, _fd(0x55)), (1000, 1, _fd(0x66))],
                     params={"ErrorFrame": 0, "BusErrorCode": code})
    ft, bit = frame_time_ns(8, NOM, DAT), 1000
    t_err = 1000 + ft + 7 * bit  # frame time plus error flag and delimiter in place of EOF
    errs = sorted((k, o) for t, k, o in _ops(out) if isinstance(o, L.BusError))
    assert {t for t, _, o in _ops(out) if isinstance(o, L.BusError)} == {t_err}
    assert errs == [(k, L.BusError(0x55, code, 1 if k == primary else 2, k == 0)) for k in range(4)]
    # 0x55 is buffered (default) and wins again over 0x66, then 0x66
    assert (t_err + ft, 0, L.Confirm(0x55)) in _ops(out)
    assert (t_err + 2 * ft, 1, L.Confirm(0x66)) in _ops(out)
    assert c["BusErrors"] == 1 and c["FramesDelivered"] == 2


def test_random_errors_are_seeded_and_binomial(fmus):
    inputs = [(k * 200_000, k % 4, _fd(0x100 + k % 7)) for k in range(200)]
    params = {"BusErrorProbability": 0.3, "Seed": 7}
    a, ca, _ = _run(fmus["countdown"], inputs, 100_000_000, params)
    b, cb, _ = _run(fmus["countdown"], inputs, 100_000_000, params)
    other, co, _ = _run(fmus["countdown"], inputs, 100_000_000, {"BusErrorProbability": 0.3, "Seed": 8})
    assert a == b and ca == cb and a != other
    # every frame is delivered in the end; attempts = frames + errors, errors ~ Binomial-ish at p = 0.3
    attempts = ca["FramesDelivered"] + ca["BusErrors"]
    assert ca["FramesDelivered"] == 200
    p_hat = ca["BusErrors"] / attempts
    assert abs(p_hat - 0.3) < 4 * (0.3 * 0.7 / attempts) ** 0.5, (ca["BusErrors"], attempts)


def test_status_passive_loses_ties_and_bus_off_neither_sends_nor_receives(fmus):
    passive = L.encode_op(L.Status(L.STATUS_ERROR_PASSIVE))
    off = L.encode_op(L.Status(L.STATUS_BUS_OFF))
    ft = frame_time_ns(8, NOM, DAT)
    out, c, _ = _run(fmus["countdown"], [(0, 0, passive), (0, 3, off), (1000, 0, _fd(0x10)), (1000, 1, _fd(0x20)),
                                         (1000, 3, _fd(0x01))])
    ops = _ops(out)
    assert (1000 + ft, 1, L.Confirm(0x20)) in ops and (1000 + 2 * ft, 0, L.Confirm(0x10)) in ops
    assert not [o for t, k, o in ops if k == 3] and c["FramesDropped"] == 1
    # every other node bus-off: no Confirm
    out, c, _ = _run(fmus["countdown"], [(0, k, off) for k in (1, 2, 3)] + [(1000, 0, _fd(0x10))])
    assert _ops(out) == [] and c["FramesDelivered"] == 1


def test_configuration_sets_the_rates_once_and_counts_conflicts(fmus):
    cfg = lambda kind, v: L.encode_op(L.Configuration(kind, v))  # noqa: E731
    inputs = [(0, 0, cfg(1, 500_000) + cfg(2, 2_000_000)), (0, 1, cfg(1, 250_000)), (1000, 2, _fd(0x10, 16))]
    out, c, log = _run(fmus["countdown"], inputs)
    (rec,) = records(log, kind="frame")
    assert rec["t_ns"] - 1000 == frame_time_ns(16, 500_000, 2_000_000)
    assert c["ConfigurationConflicts"] == 1 and c["BusNominalBitRate"] == 500_000
    assert any("250000 bit/s, but the bus runs at 500000" in m for _, s, _, m in log if s == 1)
    out, c, log = _run(fmus["countdown"], inputs, params={"AcceptConfiguration": False})
    (rec,) = records(log, kind="frame")
    assert rec["t_ns"] - 1000 == frame_time_ns(16, NOM, DAT) and c["ConfigurationConflicts"] == 3


def test_malformed_operations_xl_and_foreign_notifications_are_answered_not_raised(fmus):
    bad = bytes.fromhex("10000000 14000000 23010000 02 00 0400 DEADBEEF".replace(" ", ""))
    xl = L.encode_op(L.CanXlTransmit(0x10, data=b"\x01\x02"))
    wrap = bytes.fromhex("99000000 08000000")
    out, c, _ = _run(fmus["triggered"], [(5000, 2, bad + xl + L.encode_op(L.Confirm(3)) + wrap + b"\x01\x02"),
                                         (9000, 1, L.encode_op(L.Wakeup()))])
    ops = _ops(out)
    assert [(t, k, o) for t, k, o in ops if k == 2 and t == 6000] == [
        (6000, 2, L.FormatError(bad)), (6000, 2, L.FormatError(xl)), (6000, 2, L.FormatError(wrap)),
        (6000, 2, L.FormatError(b"\x01\x02"))]
    assert sorted((t, k) for t, k, o in ops if isinstance(o, L.Wakeup)) == [(10000, 0), (10000, 2), (10000, 3)]
    assert c["FormatErrorsSent"] == 4 and c["IgnoredOperations"] == 1 and c["FramesDelivered"] == 0


def test_bad_parameters_are_one_line_errors(fmus):
    for params, words in (({"NominalBitRate": 0}, "NominalBitRate"), ({"BusErrorProbability": 1.5}, "within 0 .. 1"),
                          ({"BusErrorCode": 9}, "BusErrorCode")):
        h = BusHarness(fmus["countdown"], params)
        try:
            h.bus.fmu.enterInitializationMode()
            with pytest.raises(Exception):
                h.bus.fmu.exitInitializationMode()
            assert any(words in m for _, s, _, m in h.log if s == 3), h.log
        finally:
            h.bus.fmu.freeInstance()
            __import__("shutil").rmtree(h.bus.unzipdir, ignore_errors=True)


# --- example Network FMUs on the bus, through the Python importer ---------------------------

@pytest.mark.parametrize("kind", ["countdown", "triggered"])
def test_example_nodes_receive_every_frame_at_its_delivery_time(fmus, kind):
    d = fmus["dir"]
    a = build_node(d, "a", [NodeFrame(1000, 0x100, bytes(8)), NodeFrame(50_000, 0x101, b"\x07" * 8)], [(1, NOM)],
                   countdown=True)
    b = build_node(d, "b", [NodeFrame(100_000, 0x80, bytes(range(64)))], [(1, NOM), (2, DAT)])
    c = build_node(d, "c", [NodeFrame(100_000, 0x7F0, b"\x01", fd=False)], [], reply=(0x80, 0x81))
    # sent: 0x100 at 1000, 0x101 at 50000 (exact: countdown Tx), 0x80 and 0x7F0 at the 100 us step,
    # 0x81 answering 0x80 at its delivery; the classic frame 0x7F0 without BRS
    runs = []
    for reverse in (False, True):
        s = LsBusSystem([("bus", fmus[kind]), ("a", a), ("b", b), ("c", c)],
                        [("a", "CanChannel", "bus", "Node1"), ("b", "CanChannel", "bus", "Node2"),
                         ("c", "CanChannel", "bus", "Node3")], 100_000, reverse=reverse)
        try:
            s.run(1_000_000)
            runs.append(sorted((r["fmu"], r["t_ns"], r.get("op"), r["id"]) for r in records(s.log)
                               if r["what"] == "rx"))
            frames = [(r["id"], r["start_ns"], r["t_ns"]) for r in records(s.log, "bus", "frame")]
            assert s.get("a", "Confirms") == 2 and s.get("b", "RxFrames") == 4
        finally:
            s.close()
    assert runs[0] == runs[1]  # the order the importer passes the links in changes nothing
    ft = lambda n, fd=True: frame_time_ns(n, NOM, DAT, fd, fd)  # noqa: E731
    t1 = 1000 + ft(8)  # 0x101 waits for it, then 0x80 (beats 0x7F0) waits for 0x101
    t2 = t1 + ft(8)
    t80 = t2 + ft(64)
    assert frames == [(0x100, 1000, t1), (0x101, t1, t2), (0x80, t2, t80), (0x81, t80, t80 + ft(64)),
                      (0x7F0, t80 + ft(64), t80 + ft(64) + ft(1, False))]
    want = []
    for (fid, _, done), sender in zip(frames, "aabcc"):
        for n in "abc":
            want.append((n, done, "confirm" if n == sender else "frame", fid))
    assert runs[0] == sorted(want)


def test_a_terminal_that_does_not_fit_is_a_one_line_error(fmus):
    with pytest.raises(LsBusError, match="has no Bus Terminal CanBus"):
        LsBusSystem([("bus", fmus["countdown"])], [("bus", "CanBus", "bus", "Node1")], 100_000)


def test_cli_builds_the_bus_and_the_example(tmp_path, capsys):
    from wmr_cosim.cosim.cli import main

    assert main(["build-fmu", "--can-bus", "5", "--out", str(tmp_path)]) == 0
    assert "valid FMI 3.0" in capsys.readouterr().out
    from fmpy import read_model_description

    md = read_model_description(str(tmp_path / "WMRCanBus.fmu"))
    assert {v.name for v in md.modelVariables if v.name.endswith(".Tx_Clock")} == {f"Node{k}.Tx_Clock" for k in
                                                                                    range(1, 6)}
    assert main(["build-fmu", "--can-example", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "WMRCanBus-triggered.fmu" in out and "node2.fmu" in out and (tmp_path / "bus+nodes.json").is_file()
    assert main(["build-fmu", "--can-bus", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["wmr-cosim: error: --can-bus: the bus has 1 .. 64 terminals, not 0"]


@pytest.mark.skipif(__import__("shutil").which("cmake") is None, reason="cmake not installed")
def test_the_bus_is_a_source_code_fmu_fmpys_builder_compiles(fmus, tmp_path):
    import shutil

    from fmpy import extract
    from fmpy.build import build_platform_binary

    u = tmp_path / "u"
    extract(str(fmus["countdown"]), str(u))
    shutil.rmtree(u / "binaries")
    build_platform_binary(str(u.resolve()))  # from sources/buildDescription.xml
    assert [p.name for p in (u / "binaries").rglob("*.so")] == ["WMRCanBus.so"]
