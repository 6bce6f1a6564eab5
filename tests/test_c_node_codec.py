"""The C node's encoders against the Python codecs, byte for byte (issue "CAN tooling").

examples/c_node/build.py generates the node's C codecs from the DBC (`cantools generate_c_source`
with rounding, made half-to-even) and compiles codec_check.c, which runs the node's frame builders
(wmr_frames.h) on values read from stdin. Every signal of the node's messages (CMD, HB, HELLO,
and SENS, SYNC with the same generated encoders) gets values spread over its range: both range
ends, values just outside (refused where the Python encoders raise), half-LSB ties (the C
library's round() would round them away from zero, Python's round() to even), NaN and
infinities, -2.5 m (truncation made it raw -249999) and random values; the bytes must be those
of bus.catalog.Catalog's encoders and of cantools' encode.

The frames the node reads (SYNC, its SENS) go through its readers (wmr_frames.h: wmr_read_sync,
wmr_read_sensor) on data built from raw values: every signal's raw range ends, the invalid raw
value just outside (-2^(n-1) of a signed signal), random raw values and random bytes, and wrong
lengths; each value must be Catalog.decode's double exactly (and cantools' decode), and the
frames the Catalog rejects must be the ones the node refuses.
"""
from __future__ import annotations

import math
import random
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from wmr_cosim.bus.catalog import SENSOR_FIELDS, Catalog, EncodeRangeError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples" / "c_node"))
from build import build  # noqa: E402

sys.path.pop(0)

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
ROBOT = 2  # 1-based, as build.py takes it: DBC index 1
K = ROBOT - 1
CAT = Catalog()


@pytest.fixture(scope="module")
def codec_check(tmp_path_factory):
    exe = build(ROBOT, tmp_path_factory.mktemp("c_node"), program="codec_check")

    def run(lines: list[str]) -> list[str]:
        out = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
        return out.stdout.splitlines()
    return run


def _ties(sig, rng: random.Random, n: int) -> list[float]:
    """Values v in the signal's range with (v - offset) / scale exactly k + 1/2 (round() ties)."""
    out = []
    lo, hi = sig.minimum, sig.maximum
    while len(out) < n:
        k = rng.randrange(int((lo - sig.offset) / sig.scale), int((hi - sig.offset) / sig.scale))
        x = k + 0.5
        v = x * sig.scale + sig.offset
        for _ in range(8):
            q = (v - sig.offset) / sig.scale
            if q == x:
                break
            v = math.nextafter(v, math.inf if q < x else -math.inf)
        if (v - sig.offset) / sig.scale == x and lo <= v <= hi:
            out.append(v)
    return out


def _spread(sig, rng: random.Random) -> list[float]:
    """Values over a scaled signal's range: ends, just outside, ties, non-finite, random."""
    lo, hi = sig.minimum, sig.maximum
    vals = [lo, hi, math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf), 0.0, -0.0,
            math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf), lo - sig.scale, hi + sig.scale,
            math.nan, math.inf, -math.inf]
    vals += _ties(sig, rng, 25)
    vals += [rng.uniform(lo, hi) for _ in range(40)]
    vals += [round(rng.uniform(lo, hi) / sig.scale) * sig.scale for _ in range(15)]  # on the grid (k * scale)
    return vals


def _expect(encode, msg, values: dict) -> str:
    """The Python encoders' bytes (hex), or "range" where they refuse; cantools agrees on the bytes."""
    try:
        data = bytes(encode().data)
    except EncodeRangeError:
        return "range"
    assert data == bytes(msg.encode(values, strict=True))
    return data.hex()


def _check(codec_check, cases):
    got = codec_check([line for line, _ in cases])
    assert len(got) == len(cases)
    bad = [(line, want, g) for (line, want), g in zip(cases, got) if g != want]
    assert not bad, f"{len(bad)} of {len(cases)} frames differ, e.g. {bad[:3]}"
    return got


def test_command_frames_are_the_python_codecs(codec_check):
    rng = random.Random(21)
    msg = CAT.message("command", K)
    cases = []
    for name in ("u_R", "u_L"):
        for v in _spread(msg.get_signal_by_name(name), rng):
            u = {"u_R": rng.uniform(-65.534, 65.534), "u_L": rng.uniform(-65.534, 65.534), name: v}
            step = rng.choice([0, 1, rng.randrange(2**32), 2**32 - 1])
            vals = {**u, "step": step}
            want = _expect(lambda: CAT.encode_command(K, step, u["u_R"], u["u_L"]), msg, vals)
            cases.append((f"cmd {u['u_R']!r} {u['u_L']!r} {step}", want))
    for step in (-1, 2**32):  # the step's range
        cases.append((f"cmd 0.0 0.0 {step}", "range"))
        with pytest.raises(EncodeRangeError):
            CAT.encode_command(K, step, 0.0, 0.0)
    got = _check(codec_check, cases)
    assert got.count("range") == 2 * 7 + 2  # 7 values outside each voltage's range, 2 steps: refused, as in Python


def test_sensor_frames_are_the_python_codecs(codec_check):
    rng = random.Random(22)
    msg = CAT.message("sensor", K)
    sigs = {s.name: s for s in msg.signals}
    cases = []
    for name in SENSOR_FIELDS:
        for v in _spread(sigs[name], rng):
            y = [rng.uniform(sigs[n].minimum, sigs[n].maximum) for n in SENSOR_FIELDS]
            y[SENSOR_FIELDS.index(name)] = v
            step = rng.randrange(2**32)
            want = _expect(lambda: CAT.encode_sensor(K, step, y), msg, {**dict(zip(SENSOR_FIELDS, y)), "step": step})
            cases.append(("sens " + " ".join(repr(x) for x in y) + f" {step}", want))
    y = [0.0, -2.5] + [0.0] * 7  # truncation made y raw -249999; the Python codecs send -250000
    cases.append(("sens " + " ".join(repr(x) for x in y) + " 3", bytes(CAT.encode_sensor(K, 3, y).data).hex()))
    assert int.from_bytes(bytes.fromhex(cases[-1][1])[4:8], "little", signed=True) == -250000
    _check(codec_check, cases)


def test_heartbeat_hello_and_sync_frames_are_the_python_codecs(codec_check):
    rng = random.Random(23)
    cases = []
    hb = CAT.message("heartbeat", K)
    for state in (0, 1, 2, 3, 4):
        for rejects in (0, 1, 65535, 65536, 10**6):
            step = rng.choice([0, rng.randrange(2**32), 2**32 - 1])
            want = _expect(lambda: CAT.encode_heartbeat(K, step, state, rejects), hb,
                           {"state": state, "rejects": min(rejects, 65535), "step": step})
            cases.append((f"hb {state} {rejects} {step}", want))
    hello = CAT.message("hello", K)
    for dt in _spread(hello.get_signal_by_name("dt"), rng) + [0.002, 0.001, 0.0005]:
        version, n = rng.choice([(1, 3), (0, 0), (255, 255), (256, 3), (1, 256)])
        digest = rng.choice([0, 2**63, 2**64 - 1, rng.randrange(2**64)])
        want = _expect(lambda: CAT.encode_hello(K, n, dt, digest, version=version), hello,
                       {"version": version, "n_robots": n, "dt": dt, "hash": digest})
        cases.append((f"hello {version} {n} {dt!r} {digest:x}", want))
    sync = CAT.message("sync")
    for step in (0, 1, 123456, 2**32 - 1, 2**32, -1):
        cases.append((f"sync {step}", _expect(lambda: CAT.encode_sync(step), sync, {"step": step})))
    got = _check(codec_check, cases)
    assert "range" in got and len(set(got)) > 20


def _raw_edges(sig) -> list[int]:
    """Raw values at and just outside a signal's raw range (the -2^(n-1) of a signed one marks invalid)."""
    n = sig.length
    if sig.is_signed:
        return [-(2 ** (n - 1)), -(2 ** (n - 1)) + 1, -1, 0, 1, 2 ** (n - 1) - 1]
    return [0, 1, 2**n - 1]


def _decode_cases(msg, rng: random.Random) -> list[bytes]:
    """Frame data for a message the node reads: raw edges per signal, random raws, random bytes, wrong lengths."""
    def random_raw(sig):
        n = sig.length
        return rng.randrange(-(2 ** (n - 1)) + 1, 2 ** (n - 1)) if sig.is_signed else rng.randrange(2**n)

    frames = []
    for sig in msg.signals:
        for r in _raw_edges(sig):
            raw = {s.name: random_raw(s) for s in msg.signals}
            raw[sig.name] = r
            frames.append(bytes(msg.encode(raw, scaling=False, strict=False)))
    frames += [bytes(msg.encode({s.name: random_raw(s) for s in msg.signals}, scaling=False, strict=False))
               for _ in range(60)]
    frames += [rng.randbytes(msg.length) for _ in range(40)]
    frames += [rng.randbytes(n) for n in (0, msg.length - 1, msg.length + 1, 2 * msg.length)]
    return frames


def _check_reader(codec_check, op: str, msg, names: list[str], frames: list[bytes]) -> int:
    """The node's decoded values (or its refusal) for every frame against Catalog.decode and cantools."""
    got = codec_check([f"{op} {d.hex()}" for d in frames])
    assert len(got) == len(frames)
    refused = 0
    for data, line in zip(frames, got):
        frame = CAT.decode(can.Message(arbitration_id=msg.frame_id, is_extended_id=False, is_fd=True, data=data))
        if frame is None:
            assert line == "range", (data.hex(), line)
            refused += 1
            continue
        values = [float(t) for t in line.split()]
        want = [frame.fields[n] for n in names]
        assert values == want and [math.copysign(1, v) for v in values] == [math.copysign(1, w) for w in want], \
            (data.hex(), values, want)
        ref = msg.decode(data, decode_choices=False)
        assert values == [ref[n] for n in names], data.hex()
    return refused


def test_the_frames_the_node_reads_decode_as_the_python_codecs(codec_check):
    rng = random.Random(24)
    sens = CAT.message("sensor", K)
    frames = _decode_cases(sens, rng)
    refused = _check_reader(codec_check, "dsens", sens, [*SENSOR_FIELDS, "step"], frames)
    # 9 signed signals x one invalid raw value, the 4 wrong lengths, and random bytes very rarely invalid
    assert 9 + 4 <= refused <= 9 + 4 + 2, refused
    sync = CAT.message("sync")
    frames = _decode_cases(sync, rng)
    assert _check_reader(codec_check, "dsync", sync, ["step"], frames) == 4  # wrong lengths only
