"""Build the foreign C node for one robot: codecs from bus/wmr.dbc by `cantools generate_c_source`.

    python examples/c_node/build.py --robot K --out DIR [--dbc bus/wmr.dbc]   ->  DIR/wmr_node

K is 1-based, as in `wmr-cosim controller --robot K`. The generated C is not committed: it is made
from the DBC at every build, so a changed or extended DBC (new signals, new frames) is what the node
is compiled against. Only the messages this node uses (SYNC and the robot's CMD, SENS, HB and HELLO) are
kept (same layouts, same names; the subset is written to DIR/wmr.dbc), so the generated code is
~50 kB instead of ~2 MB and gcc takes well under a second, even in an emulated guest. The code is
made by the generator behind `cantools generate_c_source` (`cantools.database.can.c_source.generate`),
called in-process: the same output as

    python -m cantools generate_c_source DIR/wmr.dbc --database-name wmr -o DIR
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DBC = HERE.parents[1] / "bus" / "wmr.dbc"


def messages_for(robot: int) -> list[str]:
    i = f"{robot - 1:02d}"
    return ["SYNC", f"CMD_{i}", f"SENS_{i}", f"HB_{i}", f"HELLO_{i}"]


def build(robot: int, out: Path, dbc: Path = DBC, cc: str = "gcc") -> Path:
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

    header, source, _, _ = generate(db, "wmr", "wmr.h", "wmr.c", "wmr_fuzzer.c")
    (out / "wmr.h").write_text(header)
    (out / "wmr.c").write_text(source)
    exe = out / "wmr_node"
    cmd = [cc, "-O2", "-std=gnu11", "-Wall", "-Werror", "-Wno-unused-function", f"-DWMR_ROBOT={robot - 1:02d}",
           "-I", str(out), str(HERE / "wmr_node.c"), str(out / "wmr.c"), "-lm", "-o", str(exe)]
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
    a = ap.parse_args(argv)
    print(build(a.robot, a.out, a.dbc, a.cc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
