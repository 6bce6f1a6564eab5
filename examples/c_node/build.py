"""Build the foreign C node for one robot: codecs from bus/wmr.dbc by `cantools generate_c_source`.

    python examples/c_node/build.py --robot K --out DIR [--dbc bus/wmr.dbc]   ->  DIR/wmr_node
    python examples/c_node/build.py --robot K --out DIR --program codec_check ->  DIR/codec_check

K is 1-based, as in `wmr-cosim controller --robot K`. The generated C is not committed: it is made
from the DBC at every build, so a changed or extended DBC (new signals, new frames) is what the node
is compiled against. Only the messages this node uses (SYNC and the robot's CMD, SENS, HB and HELLO) are
kept (same layouts, same names; the subset is written to DIR/wmr.dbc), so the generated code is
~50 kB instead of ~2 MB and gcc takes well under a second, even in an emulated guest. The code is
made by the generator behind `cantools generate_c_source` (`cantools.database.can.c_source.generate`),
called in-process: the output of

    python -m cantools generate_c_source DIR/wmr.dbc --database-name wmr --use-round -o DIR

with one change: its encoders' `round(` becomes `rint(`. Without --use-round the generated
encoders truncate ((int32_t)(value / 1e-05): y = -2.5 m is raw -249999, the Python codecs send
-250000), and C's round() rounds halves away from zero where Python's round() (the Python
codecs, cantools' encode) rounds them to even; rint() in the default rounding mode does that.
The node's frames (wmr_frames.h) also check each value's DBC range first, as the Python encoders
do. `codec_check` (codec_check.c) runs those encoders on values from stdin: tests/test_c_node_codec.py
holds its bytes to the Python codecs'.
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DBC = HERE.parents[1] / "bus" / "wmr.dbc"


def messages_for(robot: int) -> list[str]:
    i = f"{robot - 1:02d}"
    return ["SYNC", f"CMD_{i}", f"SENS_{i}", f"HB_{i}", f"HELLO_{i}"]


PROGRAMS = {"wmr_node": "wmr_node.c", "codec_check": "codec_check.c"}


def rounding_encoders(source: str, n_integer_signals: int) -> str:
    """The generated C with its encoders rounding half to even (rint) instead of C's round()."""
    out, n = re.subn(r"\bround\(", "rint(", source)
    if n != n_integer_signals:  # one encoder per integer signal: anything else is not what we patch
        raise SystemExit(f"build.py: expected {n_integer_signals} round( in the generated encoders, found {n}")
    return out


def build(robot: int, out: Path, dbc: Path = DBC, cc: str = "gcc", program: str = "wmr_node") -> Path:
    import cantools

    out.mkdir(parents=True, exist_ok=True)
    db = cantools.database.load_file(str(dbc), strict=True)
    keep = set(messages_for(robot))
    missing = keep - {m.name for m in db.messages}
    if missing:
        raise SystemExit(f"build.py: {dbc} has no message {', '.join(sorted(missing))} for robot {robot}")
    db.messages[:] = [m for m in db.messages if m.name in keep]
    sub = out / "wmr.dbc"
    cantools.database.dump_file(db, str(sub))
    from cantools.database.can.c_source import generate

    header, source, _, _ = generate(db, "wmr", "wmr.h", "wmr.c", "wmr_fuzzer.c", use_round=True)
    (out / "wmr.h").write_text(header)
    (out / "wmr.c").write_text(rounding_encoders(source, sum(not s.is_float for m in db.messages for s in m.signals)))
    exe = out / program
    cmd = [cc, "-O2", "-std=gnu11", "-Wall", "-Werror", "-Wno-unused-function", f"-DWMR_ROBOT={robot - 1:02d}",
           "-I", str(out), "-I", str(HERE), str(HERE / PROGRAMS[program]), str(out / "wmr.c"), "-lm", "-o", str(exe)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"build.py: {' '.join(cmd)}\n{p.stderr}")
    return exe


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", type=int, required=True, help="robot number, 1-based")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dbc", type=Path, default=DBC)
    ap.add_argument("--cc", default=shutil.which("gcc") or "gcc")
    ap.add_argument("--program", choices=sorted(PROGRAMS), default="wmr_node")
    a = ap.parse_args(argv)
    print(build(a.robot, a.out, a.dbc, a.cc, a.program))
    return 0


if __name__ == "__main__":
    sys.exit(main())
