"""Authoring tool for ``bus/wmr.dbc`` (the catalog itself is the DBC file).

The DBC has 163 messages (SYNC + 4 kinds x 32 robots + 33 HELLO + END), too many to write by hand,
so this script writes it from the compact table below. At run time nothing reads
this table: :mod:`bus.catalog` derives every layout from the DBC file, which stays
the single source of truth (a test checks that the committed file equals what this
script writes, so the two cannot drift)::

    python -m bus.gen_dbc bus/wmr.dbc
    python -m bus.gen_dbc --secoc bus/wmr_secoc.dbc   # authenticated frames (bus.secoc)

ID map (11-bit, lower ID wins arbitration; robot k = 0..31 is the k-th ``[[robots]]``):

    0x010         SYNC      master, step counter                 4 B
    0x011         END       master -> all, the run has ended      8 B
    0x020 + k     CMD_kk    robot k -> master, u_R, u_L, step     8 B
    0x080 + k     SENS_kk   master -> robot k, pose/vel/wheels   32 B
    0x400 + k     WSEG_kk   robot k -> all, NN-weight segment    64 B
    0x700 + k     HB_kk     robot k -> all, heartbeat             8 B
    0x740         HELLO     master -> all, start-up handshake    16 B
    0x741 + k     HELLO_kk  robot k -> all, start-up handshake   16 B

so SYNC and commands win over sensor frames, bulk weights come last and
heartbeats (CANopen-style 0x700 + node) after them. HELLO frames are sent only
before the first SYNC of a real-time run (cosim/hil/handshake.py), never during the steps.
END (real time only, cosim/hil/endframe.py) is sent once, by the plant side, when its run ends
(normally, on an error or when interrupted); every controller that takes it exits at once. Its ID
follows SYNC's: the master's control frames win over every robot's, and no existing pair of IDs
changes its order. The lockstep bus never carries it, and bus.catalog leaves it out of its kinds
(the compiled step's tables stay as they are).

Tool attributes: every message names its sender (``MASTER``, the plant side; ``Rkk``, robot k's
controller node) and, on its signals, its receivers (``RECEIVERS`` below: who decodes it in
bus/, cosim/); ``GenMsgCycleTime`` [ms] gives the period of the cyclic frames (SYNC, CMD, SENS
every communication step, written for the default dt = 2 ms: a scenario's ``run.dt`` governs;
HB every ``[bus] heartbeat_period``, default 0.1 s) and ``GenMsgSendType`` marks WSEG (sent per
weight exchange), HELLO (start-up only) and END (once, at the end) as ``Spontaneous``, with cycle time 0. None of this
changes a layout: IDs, lengths and signals are those of the tables below.

``--secoc`` writes the catalog of authenticated runs (``[security] auth = true``,
:mod:`bus.secoc`): the same IDs and layouts, except that CMD_kk is 16 bytes, the 8-byte
authentic PDU followed by the signal ``mac`` (bytes 8..15: the truncated MAC, zero-filled
beyond ``mac_bytes``), and SYNC (12 B), SENS_kk (48 B), HB_kk (16 B) and HELLO (32 B) are
longer, and END is 16 bytes (its 8-byte PDU, then the MAC field under the session's frame key,
as SYNC's): their PDU keeps its layout and the MAC (and, in HELLO, the session nonce) follow it
in bytes that carry no DBC signal (their layout is in the message comments; bus.secoc
fills and checks them). Weight frames keep their layout: the MAC of a weight array and its
freshness value travel at the start of the segmented stream (bus.weights).
"""
from __future__ import annotations

import sys
from decimal import Decimal
from pathlib import Path

N_ROBOTS = 32

ID_SYNC = 0x010
ID_CMD = 0x020
ID_SENS = 0x080
ID_WSEG = 0x400
ID_HB = 0x700
ID_END = 0x011

# name, start bit, length, signed, factor, unit, comment   (all little endian)
# signed signals use the symmetric range +-(2^(n-1)-1) * factor: the raw value
# -2^(n-1) is outside the range and marks an invalid frame.
_STEP = ("step", 32, False, "1", "", "communication step counter k (t = k * dt)")
LAYOUTS: dict[str, list[tuple]] = {
    "SYNC": [("step", 0, 32, False, "1", "", "communication step counter k of the master")],
    "CMD": [
        ("u_R", 0, 16, True, "0.002", "V", "right-wheel armature voltage, 2 mV resolution, +-65.534 V"),
        ("u_L", 16, 16, True, "0.002", "V", "left-wheel armature voltage, 2 mV resolution, +-65.534 V"),
        ("step", 32) + _STEP[1:],
    ],
    "SENS": [
        ("x", 0, 32, True, "0.00001", "m", "position x, 10 um resolution, +-21474 m"),
        ("y", 32, 32, True, "0.00001", "m", "position y, 10 um resolution, +-21474 m"),
        ("theta", 64, 32, True, "0.000001", "rad", "heading (continuous), 1 urad resolution, +-2147 rad"),
        ("v", 96, 32, True, "0.000001", "m/s", "forward velocity, 1 um/s resolution, +-2147 m/s"),
        ("omega", 128, 32, True, "0.000001", "rad/s", "yaw rate, 1 urad/s resolution, +-2147 rad/s"),
        ("omega_R", 160, 16, True, "0.005", "rad/s", "right wheel speed, 5 mrad/s resolution, +-163.835 rad/s"),
        ("omega_L", 176, 16, True, "0.005", "rad/s", "left wheel speed, 5 mrad/s resolution, +-163.835 rad/s"),
        ("i_R", 192, 16, True, "0.002", "A", "right armature current, 2 mA resolution, +-65.534 A"),
        ("i_L", 208, 16, True, "0.002", "A", "left armature current, 2 mA resolution, +-65.534 A"),
        ("step", 224) + _STEP[1:],
    ],
    "WSEG": [
        ("seq", 0, 16, False, "1", "", "weight-array sequence number (wraps)"),
        ("index", 16, 12, False, "1", "", "segment index 0..count-1"),
        ("count", 28, 12, False, "1", "", "number of segments of this array"),
    ]
    + [(f"D{j}", 40 + 64 * j, 64, False, "1", "", f"payload bytes {5 + 8 * j}..{12 + 8 * j}") for j in range(7)]
    + [("D7", 488, 24, False, "1", "", "payload bytes 61..63")],
    "HB": [
        ("state", 0, 8, False, "1", "", "node state: 0 boot, 1 ready, 2 running, 3 fault"),
        ("rejects", 16, 16, False, "1", "", "rejected frames so far (saturates at 65535)"),
        ("step", 32) + _STEP[1:],
    ],
}
# raw ranges narrower than the field width
RAW_RANGE = {("WSEG", "count"): (1, 4095), ("WSEG", "index"): (0, 4094), ("HB", "state"): (0, 3)}
LENGTHS = {"SYNC": 4, "CMD": 8, "SENS": 32, "WSEG": 64, "HB": 8}
BASES = {"CMD": ID_CMD, "SENS": ID_SENS, "WSEG": ID_WSEG, "HB": ID_HB}
HB_STATES = {0: "boot", 1: "ready", 2: "running", 3: "fault"}
COMMENTS = {
    "SYNC": "Step sync from the master: starts communication step k.",
    "CMD": "Voltage command of robot {k} for step k (controller -> master).",
    "SENS": "Sensor frame of robot {k} for step k (master -> controller).",
    "WSEG": "NN-weight segment of robot {k}: 5-byte header + 59 payload bytes (see bus.weights). Not cyclic "
            "(GenMsgSendType Spontaneous): the segments of an array are sent at each weight exchange.",
    "HB": "Heartbeat of robot {k}'s controller node.",
}

# HELLO: the start-up handshake of real-time mode (cosim/hil/handshake.py): every node announces the
# hash of the scenario it runs before the first SYNC; the master's HELLO at 0x740, robot k's at
# 0x741 + k (one ID per sender, as CAN requires). Sent only before the steps begin.
ID_HELLO = 0x740
LAYOUTS["HELLO"] = [
    ("version", 0, 8, False, "1", "", "handshake protocol version (1)"),
    ("n_robots", 8, 8, False, "1", "", "robots in the sender's scenario"),
    ("dt", 32, 32, False, "0.000001", "s", "the sender's communication step dt, 1 us resolution"),
    ("hash", 64, 64, False, "1", "", "first 8 bytes (little endian) of the sender's scenario hash"),
]
LENGTHS["HELLO"] = 16
COMMENTS["HELLO"] = ("Start-up handshake of {who}: the hash of the scenario it runs (real-time mode). Not cyclic "
                     "(GenMsgSendType Spontaneous): sent only before the first SYNC.")

# END: the plant side's announcement that the run is over (real time, cosim/hil/endframe.py). The
# digest's low 24 bits tie it to the scenario of the handshake (a frame of another run's plant
# side, or junk that happens to carry this ID, is not obeyed without authentication either).
END_REASONS = {0: "complete", 1: "error", 2: "interrupted"}
LAYOUTS["END"] = [
    ("steps", 0, 32, False, "1", "", "steps done: the run ended before step k = steps"),
    ("reason", 32, 8, False, "1", "", "why the run ended: 0 complete, 1 error, 2 interrupted"),
    ("digest", 40, 24, False, "1", "", "low 24 bits of the sender's scenario digest (the handshake's)"),
]
LENGTHS["END"] = 8
RAW_RANGE[("END", "reason")] = (0, 2)
COMMENTS["END"] = ("End of the run, from the master (real-time mode): every controller node that takes it exits at "
                   "once. Not cyclic (GenMsgSendType Spontaneous): sent once, when the run ends.")

# cycle times [ms] of the cyclic frames (GenMsgCycleTime): SYNC, CMD, SENS once per communication
# step at the default dt (cosim.scenario: run.dt = 0.002 s; a scenario's dt governs), HB every
# [bus] heartbeat_period (bus.config: 0.1 s); WSEG and HELLO are not cyclic (GenMsgSendType)
DEFAULT_DT_MS = 2
HEARTBEAT_PERIOD_MS = 100
CYCLE_MS = {"SYNC": DEFAULT_DT_MS, "CMD": DEFAULT_DT_MS, "SENS": DEFAULT_DT_MS, "HB": HEARTBEAT_PERIOD_MS}
SEND_TYPES = ("Cyclic", "Spontaneous")
SPONTANEOUS = {"WSEG", "HELLO", "END"}  # per weight exchange; the start-up handshake only; the end


# the secured command frame (bus.secoc): authentic PDU + MAC field
SECOC_MAC = ("mac", 64, 64, False, "1", "", "truncated MAC of the frame (first mac_bytes bytes), zero-filled; bus.secoc")
SECOC_LENGTHS = {"CMD": 16, "SYNC": 12, "SENS": 48, "HB": 16, "HELLO": 32, "END": 16}
SECOC_COMMENTS = {
    "CMD": "Authenticated voltage command of robot {k} for step k: 8-byte PDU + MAC (bus.secoc).",
    "SYNC": "Authenticated communication step of the master: 4-byte PDU, bytes 4..11 the truncated MAC "
            "(first mac_bytes bytes, zero-filled; bus.secoc).",
    "SENS": "Authenticated measurement of robot {k} (plant side): 32-byte PDU, bytes 32..39 the truncated MAC "
            "(first mac_bytes bytes, zero-filled), bytes 40..47 zero (bus.secoc).",
    "HB": "Authenticated heartbeat of robot {k}'s controller node: 8-byte PDU, bytes 8..15 the truncated MAC "
          "(bus.secoc).",
    "HELLO": "Authenticated start-up handshake of {who}: 16-byte PDU, bytes 16..23 the session nonce, bytes "
             "24..31 the truncated MAC under the long-term key (bus.secoc). Not cyclic (GenMsgSendType "
             "Spontaneous): sent only before the first SYNC.",
    "END": "Authenticated end of the run, from the master: 8-byte PDU, bytes 8..15 the truncated MAC under the "
           "session's frame key (first mac_bytes bytes, zero-filled; bus.secoc). Not cyclic (GenMsgSendType "
           "Spontaneous): sent once, when the run ends.",
}


def _tables(secured: bool) -> tuple[dict, dict, dict]:
    """(layouts, lengths, comments) of the plain or the secured catalog."""
    if not secured:
        return LAYOUTS, LENGTHS, COMMENTS
    layouts = dict(LAYOUTS, CMD=LAYOUTS["CMD"] + [SECOC_MAC])
    return layouts, dict(LENGTHS, **SECOC_LENGTHS), dict(COMMENTS, **SECOC_COMMENTS)


def _fmt(d: Decimal) -> str:
    s = format(d.normalize(), "f")
    return s


def _range(kind: str, name: str, length: int, signed: bool, factor: str) -> tuple[str, str]:
    f = Decimal(factor)
    if (kind, name) in RAW_RANGE:
        lo, hi = RAW_RANGE[(kind, name)]
    elif signed:
        hi = 2 ** (length - 1) - 1
        lo = -hi
    else:
        lo, hi = 0, 2**length - 1
    return _fmt(lo * f), _fmt(hi * f)


def _robots(but: int | None = None) -> str:
    return ",".join(f"R{j:02d}" for j in range(N_ROBOTS) if j != but)


def _messages():
    """(kind, ID, robot, sender, receivers) of every message. Receivers are the nodes that decode
    it: SYNC every controller; CMD_k the master; SENS_k robot k; WSEG_k the other robots (their
    consensus) and the master (it counts weight exchanges); HB_k the master (the node states);
    the master's HELLO every controller, robot k's HELLO the master, END every controller."""
    yield "SYNC", ID_SYNC, None, "MASTER", _robots()
    for kind in ("CMD", "SENS", "WSEG", "HB"):
        for k in range(N_ROBOTS):
            sender = "MASTER" if kind == "SENS" else f"R{k:02d}"
            receivers = {"CMD": "MASTER", "SENS": f"R{k:02d}", "WSEG": "MASTER," + _robots(but=k), "HB": "MASTER"}[kind]
            yield kind, BASES[kind] + k, k, sender, receivers
    yield "HELLO", ID_HELLO, None, "MASTER", _robots()
    for k in range(N_ROBOTS):
        yield "HELLO", ID_HELLO + 1 + k, k, f"R{k:02d}", "MASTER"
    yield "END", ID_END, None, "MASTER", _robots()


def dbc_text(secured: bool = False) -> str:
    layouts, lengths, msg_comments = _tables(secured)
    nodes = ["MASTER"] + [f"R{k:02d}" for k in range(N_ROBOTS)]
    out = [
        'VERSION "wmr-cosim 1"',
        "",
        "NS_ :",
        "    CM_",
        "    BA_DEF_",
        "    BA_",
        "    VAL_",
        "    BA_DEF_DEF_",
        "    SIG_VALTYPE_",
        "",
        "BS_:",
        "",
        "BU_: " + " ".join(nodes),
        "",
    ]
    comments, frame_ids, kinds = [], [], []
    for kind, fid, k, sender, receiver in _messages():
        name = kind if k is None else f"{kind}_{k:02d}"
        out.append(f"BO_ {fid} {name}: {lengths[kind]} {sender}")
        for sname, start, length, signed, factor, unit, cm in layouts[kind]:
            lo, hi = _range(kind, sname, length, signed, factor)
            sign = "-" if signed else "+"
            out.append(f' SG_ {sname} : {start}|{length}@1{sign} ({factor},0) [{lo}|{hi}] "{unit}" {receiver}')
            comments.append(f'CM_ SG_ {fid} {sname} "{cm}";')
        out.append("")
        who = "the master" if k is None else f"robot {k}'s controller node"
        comments.insert(len(comments) - len(layouts[kind]),
                        f'CM_ BO_ {fid} "{msg_comments[kind].format(k=k, who=who)}";')
        frame_ids.append(fid)
        kinds.append(kind)
    timing = (" Cycle times (GenMsgCycleTime, ms): SYNC, CMD and SENS every communication step dt, written for "
              f"the default dt = {DEFAULT_DT_MS} ms (a scenario's run.dt governs); HB every [bus] heartbeat_period "
              f"({HEARTBEAT_PERIOD_MS} ms by default); WSEG (per weight exchange), HELLO (start-up only) and END "
              "(once, at the end) are not cyclic (GenMsgSendType Spontaneous).")
    if secured:
        out.append('CM_ "wmr-cosim CAN FD catalog with authenticated frames (bus.secoc): 11-bit IDs, up to 32 '
                   f'robots. Generated by bus/gen_dbc.py --secoc.{timing}";')
    else:
        out.append(f'CM_ "wmr-cosim CAN FD catalog: 11-bit IDs, up to 32 robots. Generated by bus/gen_dbc.py.{timing}";')
    out.append('CM_ BU_ MASTER "The plant side: SYNC and sensor frames out, commands in (cosim/step/bridge).";')
    for k in range(N_ROBOTS):
        out.append(f'CM_ BU_ R{k:02d} "The controller node of robot {k} (the k-th [[robots]] entry).";')
    out.extend(comments)
    out.append(
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
        '"reserved","StandardCAN_FD","ExtendedCAN_FD";'
    )
    out.append('BA_DEF_ "BusType" STRING ;')
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;')
    out.append('BA_DEF_ BO_ "GenMsgSendType" ENUM ' + ",".join(f'"{t}"' for t in SEND_TYPES) + ";")
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    out.append('BA_DEF_DEF_ "BusType" "CAN FD";')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    out.append(f'BA_DEF_DEF_ "GenMsgSendType" "{SEND_TYPES[0]}";')
    out.append('BA_ "BusType" "CAN FD";')
    for fid in frame_ids:
        out.append(f'BA_ "VFrameFormat" BO_ {fid} 14;')
    for fid, kind in zip(frame_ids, kinds):
        if kind in CYCLE_MS:
            out.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {CYCLE_MS[kind]};')
        if kind in SPONTANEOUS:
            out.append(f'BA_ "GenMsgSendType" BO_ {fid} {SEND_TYPES.index("Spontaneous")};')
    states = " ".join(f'{v} "{n}"' for v, n in HB_STATES.items())
    for k in range(N_ROBOTS):
        out.append(f"VAL_ {ID_HB + k} state {states} ;")
    out.append(f"VAL_ {ID_END} reason " + " ".join(f'{v} "{n}"' for v, n in END_REASONS.items()) + " ;")
    out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    secured = "--secoc" in argv
    argv = [a for a in argv if a != "--secoc"]
    text = dbc_text(secured)
    if argv:
        Path(argv[0]).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
