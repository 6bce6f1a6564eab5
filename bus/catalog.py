"""The CAN FD catalog (``bus/wmr.dbc``) and its codecs.

The DBC file is the single source of truth: every layout below is derived from it
when it is loaded; nothing about bit positions or scalings is written here twice.

ID map (11-bit IDs, lower ID wins arbitration; robot ``k`` is 0-based, 0..31)::

    0x010       SYNC      master -> all     step                                    4 B
    0x011       END       master -> all     steps, reason, digest (real time only)   8 B
    0x020 + k   CMD_kk    robot k -> master u_R, u_L, step                           8 B
    0x080 + k   SENS_kk   master -> robot k x, y, theta, v, omega, omega_R, omega_L,
                                            i_R, i_L, step                          32 B
    0x400 + k   WSEG_kk   robot k -> all    NN-weight segment (see bus.weights)     64 B
    0x700 + k   HB_kk     robot k -> all    state, rejects, step                     8 B
    0x740       HELLO     master -> all     version, n_robots, dt, hash (start-up)  16 B
    0x741 + k   HELLO_kk  robot k -> all    version, n_robots, dt, hash (start-up)  16 B

Signals are little-endian scaled integers (resolution / range, half an LSB is the
worst quantisation error): x, y 10 um / +-21 km (int32); theta 1 urad / +-2147 rad
(int32, continuous heading, about 340 turns); v, omega 1 um/s, 1 urad/s / +-2147
(int32); omega_R, omega_L 5 mrad/s / +-163.8 rad/s (int16); i_R, i_L 2 mA / +-65.5 A
(int16); u_R, u_L 2 mV / +-65.5 V (int16); step uint32 (8.6e6 s at 2 ms). The most
negative raw value of each signed signal lies outside the declared range and so
marks an invalid frame. Quantisation is far below the controller's mm-level
tracking: 5 um in position, 0.5 urad in heading, and the backward difference of a
velocity over a 2 ms period sees at most 2.5e-4 m/s^2 of quantisation noise.

END (the real-time plant side's end of the run, `cosim.hil.endframe`) is in the DBC but not a
kind of this catalog (`REALTIME_ONLY`): the lockstep bus never carries it, so the catalog's kinds
and the compiled step's tables built from them stay as they are; `decode` counts it as
``unknown_id`` and `cosim.hil.endframe` codes it with cantools.

API::

    cat = Catalog()                      # bus/wmr.dbc (or Catalog(path)); own reject counter
    cat = Catalog(secured=True)          # bus/wmr_secoc.dbc: 16-byte CMD frames with a MAC field
    msg = cat.encode_sync(step)
    msg = cat.encode_command(robot, step, u_R, u_L)
    msg = cat.encode_sensor(robot, step, values)   # mapping or sequence in SENSOR_FIELDS order
    msg = cat.encode_heartbeat(robot, step, state, rejects=0)
    msg = cat.encode_hello(robot, n_robots, dt, digest)  # robot None: the master (real-time start-up)
    frame = cat.decode(msg)              # Frame(kind, robot, fields) or None (rejected, counted)
    cat.rejects.as_dict()                # {"unknown_id": 3, "wrong_length": 1, ...}

Encoding raises :class:`EncodeRangeError` (a ``ValueError``) for values out of the
DBC range or not finite. Decoding never raises: a frame that does not fit the
catalog returns ``None`` and is counted in ``cat.rejects`` under one of
``REJECT_REASONS``. Decoded fields are plain numbers (choices are not turned into
strings); weight frames decode to ``{"seq", "index", "count", "payload"}`` with the
59 payload bytes.

Fast path: at load time each message's signals are compiled into one precompiled
``struct.Struct`` (byte-aligned layouts) or shift/mask integer code (any other
little-endian layout) with the DBC's scale, offset and range baked in; a test proves
the bytes and values identical to ``cantools`` on random values. Layouts that fit
neither (big-endian signals, unaligned floats) fall back to cantools itself.
"""
from __future__ import annotations

import math
import struct
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import can
import cantools
from . import dbccache
from .frames import fd_message

DBC_PATH = Path(__file__).with_name("wmr.dbc")
SECURED_DBC_PATH = Path(__file__).with_name("wmr_secoc.dbc")  # authenticated commands (bus.secoc)

KINDS = ("sync", "command", "sensor", "weight", "heartbeat", "hello")
REALTIME_ONLY = ("END",)  # DBC messages that are no kind of the catalog (module docstring)
_PREFIX = {"SYNC": "sync", "CMD": "command", "SENS": "sensor", "WSEG": "weight", "HB": "heartbeat", "HELLO": "hello"}
SENSOR_FIELDS = ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")
COMMAND_FIELDS = ("u_R", "u_L")
HB_STATES = {"boot": 0, "ready": 1, "running": 2, "fault": 3}
REJECT_REASONS = (
    "unknown_id",  # 11-bit ID not in the catalog
    "extended_id",  # 29-bit ID (the catalog has none)
    "remote_frame",
    "error_frame",
    "not_fd",  # classic CAN frame where the catalog says CAN FD
    "wrong_length",  # data length differs from the DBC message length
    "out_of_range",  # a raw value outside the DBC [min|max]
    "non_finite",  # a float signal that is NaN or infinite
    "malformed",  # anything else (not a can.Message, ...)
)


class EncodeRangeError(ValueError):
    """A value given to an encoder is not finite or outside the DBC range."""


class RejectCounter:
    """Counts rejected frames (or arrays) per reason; cheap, reportable in metrics."""

    __slots__ = ("counts",)

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, reason: str, n: int = 1) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + n

    def __getitem__(self, reason: str) -> int:
        return self.counts.get(reason, 0)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

    def clear(self) -> None:
        self.counts.clear()

    def __repr__(self) -> str:
        return f"RejectCounter({self.as_dict()})"


class Frame(NamedTuple):
    kind: str  # one of KINDS
    robot: int | None  # 0-based robot index (None for SYNC and the master's HELLO)
    fields: dict[str, Any]


class _Bad:
    """Sentinel returned by compiled decoders: the reason a frame is rejected."""

    __slots__ = ("reason",)

    def __init__(self, reason: str) -> None:
        self.reason = reason


_OOR = _Bad("out_of_range")
_NONFINITE = _Bad("non_finite")


def _raw_bounds(sig) -> tuple[int, int]:
    """Raw integer range a decoder accepts: exactly the raw values the encoder produces
    from physical values in [minimum, maximum] (the conversion is monotonic)."""
    n = sig.length
    full_lo, full_hi = (-(2 ** (n - 1)), 2 ** (n - 1) - 1) if sig.is_signed else (0, 2**n - 1)
    conv = sig.conversion.numeric_scaled_to_raw
    lo = full_lo if sig.minimum is None else max(full_lo, int(conv(sig.minimum)))
    hi = full_hi if sig.maximum is None else min(full_hi, int(conv(sig.maximum)))
    return lo, hi


def _to_raw_expr(sig, var: str) -> str:
    conv = sig.conversion
    cls = type(conv).__name__
    if conv.is_float:
        return f"(({var} - {conv.offset!r}) / {conv.scale!r})" if cls != "IdentityConversion" else var
    if cls == "IdentityConversion":
        return f"round({var})"
    if cls == "LinearConversion":
        return f"round(({var} - {conv.offset!r}) / {conv.scale!r})"
    return f"_conv_{sig.name}({var})"  # LinearIntegerConversion / named: use cantools' own conversion


def _to_phys_expr(sig, var: str) -> str:
    conv = sig.conversion
    if type(conv).__name__ == "IdentityConversion" and not conv.choices:
        return var
    return f"{var} * {conv.scale!r} + {conv.offset!r}"


class _Codec(NamedTuple):
    encode: Callable[..., bytes]  # positional args in `args` order
    decode: Callable[[Any], Any]  # data -> dict | _Bad
    args: tuple[str, ...]
    fast: str  # "struct" | "bits" | "cantools"


def _compile(msg, args: Sequence[str]) -> _Codec:
    """Build encode/decode functions for one cantools message (see module docstring)."""
    sigs = sorted(msg.signals, key=lambda s: s.start)
    env: dict[str, Any] = {"_OOR": _OOR, "_NONFINITE": _NONFINITE, "_isfinite": math.isfinite,
                           "EncodeRangeError": EncodeRangeError,
                           "inf": math.inf}  # repr(math.inf) in the range check of a range-less signal
    for s in sigs:
        if type(s.conversion).__name__ not in ("IdentityConversion", "LinearConversion") or s.conversion.choices:
            env[f"_conv_{s.name}"] = s.conversion.numeric_scaled_to_raw
    little = all(s.byte_order == "little_endian" for s in sigs) and not msg.is_multiplexed()
    aligned = little and all(
        s.start % 8 == 0 and (s.length in (8, 16, 32, 64) if not s.is_float else s.length in (32, 64)) for s in sigs
    )
    unaligned_float = any(s.is_float and (s.start % 8 or s.length not in (32, 64)) for s in sigs)
    if not little or unaligned_float:
        return _cantools_codec(msg, args)

    # --- encoder: range checks, raw conversion, packing
    lines = [f"def _enc({', '.join(args)}):"]
    for s in sigs:
        lo = s.minimum if s.minimum is not None else -math.inf
        hi = s.maximum if s.maximum is not None else math.inf
        lines.append(f"    if not ({lo!r} <= {s.name} <= {hi!r}):")
        lines.append(f"        raise EncodeRangeError('{msg.name}.{s.name} = %r outside [{lo!r}, {hi!r}]' % ({s.name},))")
    raws = [_to_raw_expr(s, s.name) for s in sigs]
    # --- decoder
    dl = ["def _dec(data):"]
    checks = []
    for i, s in enumerate(sigs):
        if s.is_float:
            checks.append(f"    if not _isfinite(r{i}): return _NONFINITE")
            lo = s.minimum if s.minimum is not None else None
            hi = s.maximum if s.maximum is not None else None
            if lo is not None or hi is not None:
                phys = _to_phys_expr(s, f"r{i}")
                cond = " and ".join(
                    c for c in (f"{lo!r} <= {phys}" if lo is not None else "", f"{phys} <= {hi!r}" if hi is not None else "") if c
                )
                checks.append(f"    if not ({cond}): return _OOR")
        else:
            lo, hi = _raw_bounds(s)
            full_lo, full_hi = (-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1) if s.is_signed else (0, 2**s.length - 1)
            if lo > full_lo or hi < full_hi:
                checks.append(f"    if not ({lo} <= r{i} <= {hi}): return _OOR")
    result = "{" + ", ".join(f"{s.name!r}: {_to_phys_expr(s, f'r{i}')}" for i, s in enumerate(sigs)) + "}"

    if aligned:
        fmt, pos = "<", 0
        for s in sigs:
            byte = s.start // 8
            if byte > pos:
                fmt += "x" * (byte - pos)
            if s.is_float:
                fmt += "f" if s.length == 32 else "d"
            else:
                code = {8: "b", 16: "h", 32: "i", 64: "q"}[s.length]
                fmt += code if s.is_signed else code.upper()
            pos = byte + s.length // 8
        fmt += "x" * (msg.length - pos)
        st = struct.Struct(fmt)
        assert st.size == msg.length, (msg.name, fmt)
        env["_pack"], env["_unpack"] = st.pack, st.unpack
        lines.append(f"    return _pack({', '.join(raws)})")
        names = ", ".join(f"r{i}" for i in range(len(sigs)))
        dl.append(f"    {names}{',' if len(sigs) == 1 else ''} = _unpack(data)")
        kind = "struct"
    else:
        terms = []
        for i, (s, raw) in enumerate(zip(sigs, raws)):
            mask = (1 << s.length) - 1
            terms.append(f"(({raw}) & {mask}) << {s.start}" if s.start else f"(({raw}) & {mask})")
            lines.append(f"    v{i} = {terms[-1]}")
        lines.append(f"    return ({' | '.join(f'v{i}' for i in range(len(sigs)))}).to_bytes({msg.length}, 'little')")
        dl.append("    v = int.from_bytes(data, 'little')")
        for i, s in enumerate(sigs):
            mask = (1 << s.length) - 1
            dl.append(f"    r{i} = (v >> {s.start}) & {mask}" if s.start else f"    r{i} = v & {mask}")
            if s.is_signed:
                dl.append(f"    if r{i} >> {s.length - 1}: r{i} -= {1 << s.length}")
        kind = "bits"
    dl.extend(checks)
    dl.append(f"    return {result}")
    code = "\n".join(lines) + "\n\n" + "\n".join(dl) + "\n"
    exec(compile(code, f"<wmr.dbc:{msg.name}>", "exec"), env)  # noqa: S102 - code generated from the DBC
    return _Codec(env["_enc"], env["_dec"], tuple(args), kind)


def _cantools_codec(msg, args: Sequence[str]) -> _Codec:
    names = tuple(args)
    sigs = {s.name: s for s in msg.signals}
    bounds = {n: _raw_bounds(s) for n, s in sigs.items() if not s.is_float}

    def _enc(*values):
        vals = dict(zip(names, values))
        for n, v in vals.items():
            s = sigs[n]
            lo = s.minimum if s.minimum is not None else -math.inf
            hi = s.maximum if s.maximum is not None else math.inf
            if not (lo <= v <= hi):
                raise EncodeRangeError(f"{msg.name}.{n} = {v!r} outside [{lo!r}, {hi!r}]")
        return bytes(msg.encode(vals, strict=True))

    def _dec(data):
        try:
            raw = msg.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:  # noqa: BLE001 - cantools raises several types
            return _OOR
        for n, r in raw.items():
            s = sigs[n]
            if s.is_float:
                if not math.isfinite(r):
                    return _NONFINITE
                phys = s.conversion.raw_to_scaled(r, False)  # range-checked like the compiled codecs
                if (s.minimum is not None and phys < s.minimum) or (s.maximum is not None and phys > s.maximum):
                    return _OOR
            else:
                lo, hi = bounds[n]
                if not (lo <= r <= hi):
                    return _OOR
        return {n: sigs[n].conversion.raw_to_scaled(r, False) for n, r in raw.items()}

    return _Codec(_enc, _dec, names, "cantools")


class _Layout(NamedTuple):
    name: str
    frame_id: int
    kind: str
    robot: int | None
    length: int
    codec: _Codec
    message: Any  # cantools Message


class WeightLayout(NamedTuple):
    """The WSEG header fields (shift, mask) and the payload byte range, from the DBC."""

    seq: tuple[int, int]
    index: tuple[int, int]
    count: tuple[int, int]
    header_bytes: int
    payload_bytes: int
    length: int
    max_count: int


def _weight_layout(msg) -> WeightLayout:
    sig = {s.name: s for s in msg.signals}
    hdr = {}
    for n in ("seq", "index", "count"):
        s = sig[n]
        if s.byte_order != "little_endian" or s.is_signed or s.is_float:
            raise ValueError(f"{msg.name}.{n}: weight header signals must be unsigned little-endian integers")
        hdr[n] = (s.start, (1 << s.length) - 1)
    header_bits = max(sig[n].start + sig[n].length for n in hdr)
    if header_bits % 8:
        raise ValueError(f"{msg.name}: weight header must end on a byte boundary")
    hb = header_bits // 8
    data = sorted((s for s in msg.signals if s.name not in hdr), key=lambda s: s.start)
    pos = header_bits
    for s in data:
        if s.start != pos or s.byte_order != "little_endian" or s.is_float or s.length % 8:
            raise ValueError(f"{msg.name}: payload signals must tile the frame after the header")
        pos += s.length
    if pos != 8 * msg.length:
        raise ValueError(f"{msg.name}: payload signals must reach the end of the frame")
    max_count = min(_raw_bounds(sig["count"])[1], _raw_bounds(sig["index"])[1] + 1)
    return WeightLayout(hdr["seq"], hdr["index"], hdr["count"], hb, msg.length - hb, msg.length, max_count)


@lru_cache(maxsize=8)
def _database(path: str):
    """The whole cantools Database of a DBC (attribute definitions, nodes): parsed when asked for."""
    return cantools.database.load_file(path, strict=True)


@lru_cache(maxsize=8)
def _load(path: str):
    msgs = dbccache.messages(path, strict=True)
    layouts: dict[int, _Layout] = {}
    by_kind: dict[str, dict[int | None, _Layout]] = {k: {} for k in KINDS}
    wlayout = None
    for m in msgs:
        prefix, _, num = m.name.partition("_")
        kind = _PREFIX.get(prefix)
        if kind is None or m.is_extended_frame:
            continue
        robot = int(num) if num else None
        if kind == "weight":
            wl = _weight_layout(m)
            if wlayout is None:
                wlayout = wl
            elif wl != wlayout:
                raise ValueError(f"{m.name}: all WSEG messages must share one layout")
            codec = None
        else:
            names = [s.name for s in m.signals]
            args = [n for n in names if n != "step"] + (["step"] if "step" in names else [])
            codec = _compile(m, args)
        lay = _Layout(m.name, m.frame_id, kind, robot, m.length, codec, m)
        layouts[m.frame_id] = lay
        by_kind[kind][robot] = lay
    return layouts, by_kind, wlayout


class Catalog:
    """The message catalog and codecs of one node (each node gets its own reject counter)."""

    def __init__(self, path: str | Path | None = None, *, brs: bool = True, secured: bool = False) -> None:
        self.path = Path(path) if path is not None else (SECURED_DBC_PATH if secured else DBC_PATH)
        self._by_id, by_kind, self.weight_layout = _load(str(self.path.resolve()))
        self.brs = bool(brs)
        self.rejects = RejectCounter()
        self._sync = by_kind["sync"].get(None)
        n = 1 + max((r for k in ("command", "sensor", "weight", "heartbeat") for r in by_kind[k] if r is not None), default=-1)
        self.n_robots = n
        self._cmd = [by_kind["command"].get(k) for k in range(n)]
        self._sens = [by_kind["sensor"].get(k) for k in range(n)]
        self._hb = [by_kind["heartbeat"].get(k) for k in range(n)]
        self._wseg = [by_kind["weight"].get(k) for k in range(n)]
        self._hello = [by_kind["hello"].get(k) for k in range(n)]
        self._hello_master = by_kind["hello"].get(None)
        self._kind_of = {fid: (lay.kind, lay.robot) for fid, lay in self._by_id.items()}
        # secured command frames (bus.secoc): the encoder leaves the MAC field zero for SecOC to fill
        self.secured = any(lay is not None and "mac" in lay.codec.args for lay in self._cmd)

    @classmethod
    def for_bus(cls, cfg, secured: bool = False) -> "Catalog":
        """The catalog for a scenario's [bus] settings (`bus.config.BusConfig`): every frame
        it encodes carries the bit-rate switch flag `cfg.brs`. The one way the co-simulation
        builds catalogs, so that no frame kind disagrees about BRS. `secured`: the catalog of
        authenticated runs (`[security] auth`)."""
        return cls(brs=cfg.brs, secured=secured)

    # ---------------------------------------------------------------- look-ups
    def frame_id(self, kind: str, robot: int | None = None) -> int:
        return self._layout(kind, robot).frame_id

    def length(self, kind: str) -> int:
        """DBC data length of a frame kind [bytes]."""
        for lay in self._by_id.values():
            if lay.kind == kind:
                return lay.length
        raise KeyError(kind)

    def kind_of(self, frame_id: int) -> tuple[str, int | None] | None:
        """(kind, robot) of an 11-bit ID, or None if the ID is not in the catalog."""
        return self._kind_of.get(frame_id)

    def kind_map(self) -> dict[int, str]:
        return {fid: kind for fid, (kind, _) in self._kind_of.items()}

    @property
    def db(self):
        """The DBC as a cantools Database (parsed on first use; the catalog itself is built from
        the same DBC's messages through `bus.dbccache`)."""
        return _database(str(self.path.resolve()))

    def message(self, kind: str, robot: int | None = None):
        """The cantools Message of a frame (for the reference codec and tests)."""
        return self._layout(kind, robot).message

    def codec_kind(self, kind: str, robot: int | None = None) -> str:
        lay = self._layout(kind, robot)
        return "segment" if lay.codec is None else lay.codec.fast

    def _layout(self, kind: str, robot: int | None) -> _Layout:
        if kind == "sync":
            lay = self._sync
        elif kind == "hello" and robot is None:
            lay = self._hello_master
        else:
            table = {"command": self._cmd, "sensor": self._sens, "heartbeat": self._hb, "weight": self._wseg,
                     "hello": self._hello}[kind]
            if not isinstance(robot, int) or not 0 <= robot < len(table):
                raise ValueError(f"robot index {robot!r} outside 0..{len(table) - 1}")
            lay = table[robot]
        if lay is None:
            raise ValueError(f"no {kind} frame for robot {robot} in {self.path.name}")
        return lay

    def _msg(self, lay: _Layout, data: bytes, timestamp: float) -> can.Message:
        return fd_message(lay.frame_id, data, self.brs, timestamp)

    # ---------------------------------------------------------------- encoders
    def encode_sync(self, step: int, timestamp: float = 0.0) -> can.Message:
        lay = self._sync
        return self._msg(lay, lay.codec.encode(step), timestamp)

    def encode_command(self, robot: int, step: int, u_R: float, u_L: float, timestamp: float = 0.0) -> can.Message:
        lay = self._layout("command", robot)
        if self.secured:
            return self._msg(lay, lay.codec.encode(u_R, u_L, 0, step), timestamp)
        return self._msg(lay, lay.codec.encode(u_R, u_L, step), timestamp)

    def encode_sensor(self, robot: int, step: int, values: Mapping[str, float] | Sequence[float],
                      timestamp: float = 0.0) -> can.Message:
        lay = self._layout("sensor", robot)
        tolist = getattr(values, "tolist", None)  # numpy rows: Python floats pack 3x faster
        if tolist is not None:
            values = tolist()
        elif isinstance(values, Mapping):
            values = [values[n] for n in lay.codec.args[:-1]]
        if len(values) != len(lay.codec.args) - 1:
            raise ValueError(f"sensor frame needs {len(lay.codec.args) - 1} values {lay.codec.args[:-1]}, got {len(values)}")
        return self._msg(lay, lay.codec.encode(*values, step), timestamp)

    def encode_heartbeat(self, robot: int, step: int, state: int | str, rejects: int = 0,
                         timestamp: float = 0.0) -> can.Message:
        lay = self._layout("heartbeat", robot)
        if isinstance(state, str):
            state = HB_STATES[state]
        return self._msg(lay, lay.codec.encode(state, min(int(rejects), 65535), step), timestamp)

    def encode_hello(self, robot: int | None, n_robots: int, dt: float, digest: int, version: int = 1,
                     timestamp: float = 0.0) -> can.Message:
        """The start-up HELLO of robot `robot`'s controller (None: the master): the sender's
        scenario hash `digest` (64-bit unsigned), its robot count and dt (cosim/hil/handshake.py)."""
        lay = self._layout("hello", robot)
        return self._msg(lay, lay.codec.encode(version, n_robots, dt, digest), timestamp)

    def encode(self, kind: str, robot: int | None, fields: Mapping[str, Any], timestamp: float = 0.0) -> can.Message:
        """Generic encoder: all DBC signals of the frame by name (not for weight frames)."""
        lay = self._layout(kind, robot)
        if lay.codec is None:
            raise ValueError("weight frames are built by bus.weights.WeightSender")
        return self._msg(lay, lay.codec.encode(*(fields[n] for n in lay.codec.args)), timestamp)

    def encode_segment(self, robot: int, seq: int, index: int, count: int, payload: bytes,
                       timestamp: float = 0.0) -> can.Message:
        """One WSEG frame: header fields + exactly ``weight_layout.payload_bytes`` bytes."""
        lay = self._layout("weight", robot)
        return self._msg(lay, self.segment_bytes(seq, index, count, payload), timestamp)

    def segment_bytes(self, seq: int, index: int, count: int, payload: bytes) -> bytes:
        wl = self.weight_layout
        if not (0 <= index < count <= wl.max_count) or not 0 <= seq <= wl.seq[1]:
            raise EncodeRangeError(f"weight segment seq={seq} index={index} count={count} out of range")
        if len(payload) != wl.payload_bytes:
            raise ValueError(f"weight segment payload must be {wl.payload_bytes} bytes, got {len(payload)}")
        h = (seq << wl.seq[0]) | (index << wl.index[0]) | (count << wl.count[0])
        return h.to_bytes(wl.header_bytes, "little") + payload

    # ---------------------------------------------------------------- decoder
    def decode(self, msg: can.Message) -> Frame | None:
        """Frame(kind, robot, fields), or None if the frame does not fit the catalog (counted)."""
        try:
            if msg.is_extended_id:
                return self._reject("extended_id")
            if msg.is_remote_frame:
                return self._reject("remote_frame")
            if msg.is_error_frame:
                return self._reject("error_frame")
            lay = self._by_id.get(msg.arbitration_id)
            if lay is None:
                return self._reject("unknown_id")
            if not msg.is_fd:
                return self._reject("not_fd")
            data = msg.data
            if len(data) != lay.length:
                return self._reject("wrong_length")
            if lay.codec is None:
                fields = self.decode_segment_header(data)
                if fields is None:
                    return self._reject("out_of_range")
            else:
                fields = lay.codec.decode(data)
                if type(fields) is _Bad:
                    return self._reject(fields.reason)
            return Frame(lay.kind, lay.robot, fields)
        except Exception:  # noqa: BLE001 - a receive loop must never raise
            return self._reject("malformed")

    def decode_segment_header(self, data) -> dict | None:
        """{"seq", "index", "count", "payload"} of a WSEG frame's data, None if out of range."""
        wl = self.weight_layout
        h = int.from_bytes(data[: wl.header_bytes], "little")
        seq = (h >> wl.seq[0]) & wl.seq[1]
        index = (h >> wl.index[0]) & wl.index[1]
        count = (h >> wl.count[0]) & wl.count[1]
        if not (1 <= count <= wl.max_count and index < wl.max_count):
            return None
        return {"seq": seq, "index": index, "count": count, "payload": bytes(data[wl.header_bytes:])}

    def _reject(self, reason: str) -> None:
        c = self.rejects.counts
        c[reason] = c.get(reason, 0) + 1
        return None
