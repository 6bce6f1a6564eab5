"""Worst-case CAN / CAN FD frame timing and a per-step bus scheduler.

vcan and python-can's virtual bus deliver instantly; this module models the wire.

Frame length (worst-case bit stuffing, as Linux ``include/linux/can/length.h``)::

    stuff(L)  = L + floor((L - 1) / 4)
    classic:  stuff(H + 8n + 16) + 12          H = 19 (11-bit ID), 39 (29-bit ID)
    CAN FD:   stuff(H + 8n) + CRC + 12         H = 22 (11-bit ID), 41 (29-bit ID)
              CRC = 28 bits for n <= 16, 33 bits for n >= 20

(+12 = ACK slot, ACK delimiter, EOF and the 3-bit intermission.) n is rounded up to
the next valid CAN FD data length (0..8, 12, 16, 20, 24, 32, 48, 64): that is what
goes on the wire.

Bit-rate switch: with BRS, 34 bits of an 11-bit-ID FD frame run at the nominal rate
and the rest at the data rate. The 34 are the arbitration field up to the BRS bit
(SOF, 11 ID bits, RRS, IDE, FDF, res, BRS = 17 bits, plus floor(16/4) = 4 worst-case
stuff bits = 21) and the tail after the CRC delimiter sample point (CRC delimiter,
ACK slot, ACK delimiter, 7 EOF, 3 intermission = 13). This split reproduces every
entry of the usual CAN FD frame-time table exactly (docs/design.md, "The bus"): FD 1M/5M 8 B = 34 + 113/5 = 56.6 us,
64 B = 34 + 678/5 = 169.6 us; FD 1M/8M 64 B = 118.75 us, 8 B = 48.125 us;
FD 500k/2M 8 B = 124.5 us, 64 B = 407 us. For a 29-bit ID the arbitration part is
36 bits + 8 stuff bits, so 57 nominal bits. Without BRS (or classic CAN) every bit
runs at the nominal rate.

Scheduler (compiled: `bus.compiled.sched`): the co-simulation master enqueues the frames
sent during communication step k (with their send times), then advances it
once per step. Within the step's bus time
[k dt, (k+1) dt) the bus, whenever idle, starts the pending frame with the lowest ID
among those already enqueued (arbitration; equal IDs keep FIFO order); a frame on
the wire is never pre-empted. A frame that cannot start before the step ends stays
queued; one that starts but ends after the step boundary is delivered in the next
step. So an overloaded bus delays frames in the co-simulation as on the wire. Every
node is assumed to queue its frames by priority (no FIFO inversion inside a node).
Times are integer nanoseconds (bit times are whole ns for every usual bit rate).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
NOMINAL_BITS_BRS = 34  # 11-bit ID, see module docstring
NOMINAL_BITS_BRS_EXT = 57  # 29-bit ID


def fd_length(n_bytes: int) -> int:
    """Smallest valid CAN FD data length >= n_bytes."""
    for n in FD_LENGTHS:
        if n >= n_bytes:
            return n
    raise ValueError(f"CAN FD frames carry at most 64 bytes, not {n_bytes}")


def _stuff(bits: int) -> int:
    return bits + (bits - 1) // 4


def frame_bits(n_bytes: int, fd: bool = True, extended: bool = False) -> int:
    """Worst-case length of a data frame on the wire [bits], stuff bits included."""
    if fd:
        n = fd_length(n_bytes)
        h = 41 if extended else 22
        crc = 28 if n <= 16 else 33
        return _stuff(h + 8 * n) + crc + 12
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN frames carry 0..8 bytes, not {n_bytes}")
    h = 39 if extended else 19
    return _stuff(h + 8 * n_bytes + 16) + 12


def frame_bits_split(n_bytes: int, fd: bool = True, brs: bool = True, extended: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of a worst-case frame."""
    total = frame_bits(n_bytes, fd, extended)
    if not (fd and brs):
        return total, 0
    nom = NOMINAL_BITS_BRS_EXT if extended else NOMINAL_BITS_BRS
    return nom, total - nom


def frame_time(n_bytes: int, nominal_bitrate: float = 1_000_000, data_bitrate: float = 5_000_000,
               fd: bool = True, brs: bool = True, extended: bool = False) -> float:
    """Worst-case duration of a frame on the wire [s]."""
    nom, dat = frame_bits_split(n_bytes, fd, brs, extended)
    return nom / nominal_bitrate + (dat / data_bitrate if dat else 0.0)


def frame_time_ns(n_bytes: int, nominal_bitrate: int = 1_000_000, data_bitrate: int = 5_000_000,
                  fd: bool = True, brs: bool = True, extended: bool = False) -> int:
    """Worst-case frame duration in integer ns (rounded up; exact for usual bit rates)."""
    nom, dat = frame_bits_split(n_bytes, fd, brs, extended)
    num = nom * 10**9 * data_bitrate + dat * 10**9 * nominal_bitrate
    den = nominal_bitrate * data_bitrate
    return -(-num // den)


class Delivery(NamedTuple):
    item: Any  # whatever the caller enqueued (e.g. the can.Message)
    arbitration_id: int
    t_enqueue: int  # ns
    t_start: int  # ns, start of transmission
    t_done: int  # ns, end of frame = delivery time
    latency: int  # ns, t_done - t_enqueue


class KindStats(NamedTuple):
    frames: int
    bits: int
    busy_s: float
    frames_per_s: float
    load_pct: float
    mean_latency_us: float
    worst_latency_us: float
    worst_latency_steps: int


def kind_stats(n: int, bits: int, busy_ns: int, lat_sum_ns: int, lat_max_ns: int, lat_steps: int,
               elapsed_s: float) -> KindStats:
    """One kind's (or the total's) statistics from its integer accumulators."""
    return KindStats(
        frames=n, bits=bits, busy_s=busy_ns * 1e-9,
        frames_per_s=n / elapsed_s if elapsed_s else math.nan,
        load_pct=100.0 * busy_ns * 1e-9 / elapsed_s if elapsed_s else math.nan,
        mean_latency_us=lat_sum_ns / n / 1e3 if n else math.nan,
        worst_latency_us=lat_max_ns / 1e3, worst_latency_steps=lat_steps,
    )
