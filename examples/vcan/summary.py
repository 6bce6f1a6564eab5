"""The SocketCAN demo's summary (examples/vcan/run.sh): the capture decoded through the DBC, and the run.

    python examples/vcan/summary.py DIR [--dbc bus/wmr.dbc]

DIR holds `candump.log` (`candump -L` of the interface), the plant side's run directory `run/`
and the controllers' counters `controllerK.json`. Prints the frames per message name, decoded
by cantools from the DBC (every frame's signals, so a frame that does not decode is counted
as such), then the run's metrics and how each controller ended. Exit code 0 if every frame
decoded, the capture holds the plant side's END and the run directory is complete; 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path

import cantools

ROOT = Path(__file__).resolve().parents[2]
# (time) interface ID#data, ID##Fdata (CAN FD, F the flags nibble) or ID#R; python-can's writer adds " R"/" T"
LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]+)#(#?)([0-9A-Fa-f]?)([0-9A-Fa-f]*|R\d*)(?:\s+[RT])?\s*$")


def read_candump(path: Path) -> list[tuple[float, int, bytes, bool]]:
    """(time, ID, data, extended) of every data frame of a `candump -L` file (remote frames are
    skipped; candump writes an extended ID with 8 hex digits, a standard one with 3)."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = LINE.match(line.strip())
        if m is None or m.group(6).startswith("R"):
            continue
        ts, fid, fd, flags, hexdata = float(m.group(1)), int(m.group(3), 16), m.group(4), m.group(5), m.group(6)
        data = bytes.fromhex(hexdata if fd else flags + hexdata)
        out.append((ts, fid, data, len(m.group(3)) == 8))
    return out


def decode_counts(frames, db) -> tuple[Counter, Counter, list]:
    """(frames per message name, frames that did not decode per reason, the decoded END frames)."""
    names, bad, ends = Counter(), Counter(), []
    for _, fid, data, extended in frames:
        try:
            msg = db.get_message_by_frame_id(fid)
        except KeyError:
            msg = None
        if msg is None or msg.is_extended_frame != extended:  # an extended ID is another ID than a standard one
            bad["unknown ID"] += 1
            continue
        try:
            fields = msg.decode(data, decode_choices=True)
        except Exception:  # noqa: BLE001 - cantools raises several types
            bad[f"{msg.name}: does not decode"] += 1
            continue
        names[msg.name] += 1
        if msg.name == "END":
            ends.append(fields)
    return names, bad, ends


def _grouped(names: Counter) -> list[str]:
    """One line per message kind (SYNC, CMD, SENS, ...), each robot's count after it."""
    kinds: dict[str, list[tuple[str, int]]] = {}
    for name, n in sorted(names.items()):
        kinds.setdefault(name.split("_")[0], []).append((name, n))
    return [f"  {kind:<6} {sum(n for _, n in rows):6d}" + (f"   ({', '.join(f'{nm} {n}' for nm, n in rows)})"
                                                           if len(rows) > 1 or rows[0][0] != kind else "")
            for kind, rows in kinds.items()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--dbc", type=Path, default=ROOT / "bus" / "wmr.dbc")
    a = ap.parse_args(argv)
    ok = True
    db = cantools.database.load_file(str(a.dbc))
    frames = read_candump(a.dir / "candump.log")
    names, bad, ends = decode_counts(frames, db)
    span = frames[-1][0] - frames[0][0] if frames else 0.0
    print(f"candump.log: {len(frames)} frames in {span:.1f} s, decoded through {a.dbc.name} by cantools:")
    print("\n".join(_grouped(names)) or "  (none)")
    for why, n in sorted(bad.items()):
        print(f"  not decoded: {why}: {n}")
        ok = False
    if ends:
        e = ends[-1]
        print(f"  END: the plant side ended the run after {e['steps']} steps ({e['reason']})")
    else:
        print("  no END frame: the plant side did not announce the end of its run")
        ok = False
    mpath = a.dir / "run" / "metrics.json"
    if mpath.is_file():
        m = json.loads(mpath.read_text())
        rt = m.get("realtime", {})
        print(f"run/metrics.json: {m.get('steps')} steps of {rt.get('dt_s')} s, complete {m.get('complete', True)}, "
              f"rtf {rt.get('rtf') or 0:.2f}, step jitter p99 {(rt.get('jitter_us') or {}).get('p99') or 0:.0f} us, "
              f"failures {len(m.get('failures') or [])}")
        for name, r in (m.get("robots") or {}).items():
            start = (rt.get("controller_start_s") or {}).get(name) or {}
            print(f"  {name}: pos_rms {1e3 * (r.get('pos_rms_m') or 0):.1f} mm, deadline misses "
                  f"{(rt.get('deadline_misses_by_robot') or {}).get(name)}, controller HELLO after "
                  f"{start.get('hello')} s, ready after {start.get('ready')} s (of the plant side's wait)")
        ok = ok and m.get("complete", True)
    else:
        print("run/metrics.json: missing (the plant side did not finish)")
        ok = False
    for f in sorted(a.dir.glob("controller*.json")):
        st = json.loads(f.read_text())
        end = st.get("end") or {}
        print(f"  {st.get('robot')}'s controller: {st.get('outcome')}"
              + (f" (END after {end.get('steps')} steps, {end.get('reason')})" if end else "")
              + f", {st.get('commands_sent')} commands, {st.get('weight_exchanges')} weight exchanges, "
                f"END frames refused {st.get('end_refused', 0)}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
