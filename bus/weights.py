"""NN-weight sharing over CAN FD: segmentation, checksums, reassembly, delta coding.

One robot's weight matrix W (N x 2 = 2160 x 2 float64) is far too big for one frame.
Each exchange turns it into a byte *stream*, cut into WSEG frames (ID 0x400 + robot,
64 bytes: 5-byte header ``seq:16 | index:12 | count:12`` + 59 stream bytes, layout
from the DBC)::

    stream = descriptor (12 B) + body, zero-padded to count * 59 bytes
    descriptor = <fmt:u8 cols:u8 rows:u16 base_seq:u16 n_entries:u16 crc32:u32>

    fmt 1  float32   body = N*cols float32                     (full array)
    fmt 2  float16   body = N*cols float16                     (full array / key-frame)
    fmt 3  delta     body = n x u16 flat index, n x f16 diff    (sparse, "pairs")
    fmt 4  delta     body = ceil(N*cols/8) B bitmap, n x f16    (sparse, "bitmap")

``crc32`` is zlib's CRC-32 over the first 8 descriptor bytes followed by the
*reconstructed* array as little-endian float64 (what the receiver will hold after this
exchange), and the padding must be zero, so a bit flip anywhere in the stream, a
segment from another array, and a delta applied to the wrong base are all detected.
``seq`` (16 bit, wraps) increments every exchange.

Encodings (``BusConfig.weight_encoding``):

* ``float32`` / ``float16``: the full array every exchange (294 / 147 frames for
  4320 values). float16 keeps 11 significant bits (relative error <= 2^-11); values
  beyond +-65504 are refused.
* ``delta``: sender and receivers keep a *mirror* (the last reconstructed array). Every
  ``keyframe_every``-th exchange (and the first, and after a forced key-frame)
  is a float16 key-frame; the others send ``diff = W - mirror`` (as float16) for the
  entries with ``|diff| > threshold + 2^-11 |W|`` (the absolute threshold plus float16's
  own rounding, so a key-frame's rounding is not re-sent), pairs or bitmap, whichever is
  shorter (a key-frame if that is shorter still). With ``max_frames > 0`` a delta never exceeds that many
  frames: the largest differences go first and the rest stays in ``W - mirror`` for the
  next exchanges (error feedback), so the worst-case bus load is bounded. The receiver
  applies a delta only to the mirror whose seq equals ``base_seq`` and checks the CRC, so
  a receiver that joined late or lost a frame rejects deltas ("no_base"/"checksum") until
  the next key-frame, and never holds a silently wrong array. Mirror error is at most
  ``threshold + 2^-11 |W|`` per entry (float16 accuracy plus the threshold) whenever a
  delta is not truncated.

Authenticated arrays (``secoc``, :mod:`bus.secoc`): the stream is prefixed with a
4-byte freshness value (the sender's exchange counter) and a truncated MAC over the WSEG
ID, seq, segment count, freshness and the rest of the padded stream. The receiver checks
the MAC before anything else ("bad_mac": a forged array, a spoofed neighbour, a frame
spliced in) and then that the freshness value is newer than the last accepted one from
that sender ("replay"). The prefix costs 4 + mac_bytes bytes per exchange.

The sender and receiver are compiled (`bus.compiled.weights`, `bus.compiled.weights_rx`).
Receiver: accepts only configured senders; keeps one
reassembly per sender; delivers only complete, CRC-verified, finite arrays, newer
than anything seen from that sender; everything else is counted in
``receiver.rejects`` (reasons in ``WEIGHT_REJECT_REASONS``; frame-level reasons count
frames, array-level ones count arrays). A frame that is not a weight frame at all is
ignored (not taken) and not counted. ``on_outcome(sender, seq, frames, outcome)``,
if set, hears every array decision ("accepted" or the array-level reason) for the trace's
weight-exchange events.

Decoded arrays are new float64 arrays of the configured shape, owned by the caller.
"""
from __future__ import annotations

import math
import struct
import zlib
from typing import NamedTuple

import numpy as np

from .catalog import Catalog
from .timing import frame_time

ENCODINGS = ("float32", "float16", "delta")
FMT_FLOAT32, FMT_FLOAT16, FMT_PAIRS, FMT_BITMAP = 1, 2, 3, 4
FMT_NAMES = {FMT_FLOAT32: "float32", FMT_FLOAT16: "float16", FMT_PAIRS: "delta-pairs", FMT_BITMAP: "delta-bitmap"}
_DESC = struct.Struct("<BBHHHI")
DESCRIPTOR_BYTES = _DESC.size  # 12
F16_MAX = 65504.0
WEIGHT_REJECT_REASONS = (
    # per frame
    "unexpected_sender", "wrong_length", "bad_header", "stale", "duplicate", "inconsistent",
    # per array
    "incomplete", "malformed", "shape", "no_base", "checksum", "nonfinite",
    # per array, authenticated streams (bus.secoc)
    "bad_mac", "replay",
)


class ExchangeStats(NamedTuple):
    seq: int
    fmt: str  # float32 | float16 | delta-pairs | delta-bitmap
    frames: int
    stream_bytes: int  # descriptor + body (before padding)
    entries: int  # values carried (N*cols for full arrays)
    bits: int  # worst-case stuffed bits on the wire
    truncated: bool  # a delta limited by max_frames

    def bus_time(self, nominal_bitrate: float, data_bitrate: float, brs: bool = True) -> float:
        """Worst-case bus time of this exchange [s]."""
        return self.frames * frame_time(64, nominal_bitrate, data_bitrate, True, brs)


class Delivered(NamedTuple):
    sender: int
    seq: int
    array: np.ndarray


F16_REL = 2.0**-11  # float16 round-to-nearest relative error bound


def _crc(head: bytes, a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a, dtype="<f8").tobytes(), zlib.crc32(head))


def float16_stream(h: np.ndarray) -> bytes:
    """The byte stream of a float16 key-frame exchange of the (rows, cols) array `h`: descriptor,
    CRC over descriptor + values, values; for any values, non-finite ones included (the fault
    manipulator injects such arrays to test that receivers refuse them)."""
    h = np.ascontiguousarray(h, dtype="<f2")
    rows, cols = h.shape
    head = _DESC.pack(FMT_FLOAT16, cols, rows, 0, 0, 0)[:8]
    return head + struct.pack("<I", _crc(head, h.astype(np.float64))) + h.tobytes()


def _frames_for(stream_bytes: int, per_frame: int = 59) -> int:
    return -(-stream_bytes // per_frame)


def body_bytes(fmt: int, n_values: int, n_entries: int = 0) -> int:
    if fmt == FMT_FLOAT32:
        return 4 * n_values
    if fmt == FMT_FLOAT16:
        return 2 * n_values
    if fmt == FMT_PAIRS:
        return 4 * n_entries
    if fmt == FMT_BITMAP:
        return (n_values + 7) // 8 + 2 * n_entries
    raise ValueError(f"unknown weight format {fmt}")


def full_frames(n_values: int, encoding: str, per_frame: int = 59, prefix: int = 0) -> int:
    """Frames of one full-array exchange (float32 / float16; delta key-frames are float16).
    `prefix`: bytes in front of the stream (freshness + MAC of authenticated arrays)."""
    fmt = FMT_FLOAT32 if encoding == "float32" else FMT_FLOAT16
    return _frames_for(prefix + DESCRIPTOR_BYTES + body_bytes(fmt, n_values), per_frame)


def delta_frames(n_values: int, n_entries: int, per_frame: int = 59, prefix: int = 0) -> int:
    """Frames of a delta carrying n_entries changed values (shorter of pairs and bitmap)."""
    pairs = body_bytes(FMT_PAIRS, n_values, n_entries) if n_values <= 65536 else math.inf
    return _frames_for(prefix + DESCRIPTOR_BYTES + min(pairs, body_bytes(FMT_BITMAP, n_values, n_entries)), per_frame)


def worst_case_frames(n_values: int, encoding: str, keyframe_every: int = 10, max_frames: int = 0,
                      per_frame: int = 59, prefix: int = 0) -> tuple[float, int]:
    """(worst-case mean frames per exchange, largest single exchange) for one sender."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown weight encoding {encoding!r}; expected one of {ENCODINGS}")
    if encoding != "delta":
        f = full_frames(n_values, encoding, per_frame, prefix)
        return float(f), f
    key = full_frames(n_values, "float16", per_frame, prefix)
    k = max(1, int(keyframe_every))
    d = min(key, max_frames) if max_frames > 0 else key
    return (key + (k - 1) * d) / k, key


def check_sender(robot: int, shape: tuple[int, int], encoding: str, *, threshold: float = 1e-3,
                 keyframe_every: int = 10, max_frames: int = 0, catalog=None, secoc=None) -> None:
    """The arguments a weight sender accepts (`bus.compiled.weights.make_sender`); ValueError
    naming the one that is not."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown weight encoding {encoding!r}; expected one of {ENCODINGS}")
    rows, cols = (int(shape[0]), int(shape[1]))
    if not (1 <= rows <= 0xFFFF and 1 <= cols <= 0xFF):
        raise ValueError(f"weight shape {shape} not supported (rows <= 65535, cols <= 255)")
    if not (threshold >= 0 and math.isfinite(threshold)):
        raise ValueError("threshold must be finite and >= 0")
    if keyframe_every < 1 or max_frames < 0:
        raise ValueError("keyframe_every must be >= 1 and max_frames >= 0")
    cat = catalog if catalog is not None else Catalog()
    cat.frame_id("weight", robot)  # validates robot
    wl = cat.weight_layout
    n_values = rows * cols
    prefix = secoc.weight_prefix_bytes if secoc is not None else 0
    if full_frames(n_values, "float32" if encoding == "float32" else "float16", wl.payload_bytes, prefix) > wl.max_count:
        raise ValueError(f"weight array of {n_values} values needs more than {wl.max_count} segments")
    if encoding == "delta" and max_frames and n_values > 65536:
        # no pairs format (16-bit indices): every delta carries the whole bitmap
        least = _frames_for(prefix + DESCRIPTOR_BYTES + body_bytes(FMT_BITMAP, n_values, 1), wl.payload_bytes)
        if max_frames < least:
            raise ValueError(f"max_frames = {max_frames} cannot hold a delta of {n_values} values "
                             f"(the bitmap alone needs {least} frames)")
