"""What the docs and the command-line help say about the bus, checked against the code they describe.

Each test reads a user-facing text (docs/design.md's frame table, bus/catalog.py's ID map, the
`plant` / `controller` help, the help of every command) and compares it with an independent source:
the DBC as cantools loads it, `bus.url.SCHEMES`, the catalog's IDs. They fail when one side changes
without the other (issue 26: a 129-message table without HELLO when the DBC had 162 messages,
`plant --help` without shm://, `bus.log` for a file named bus.log.gz).
"""
from __future__ import annotations

import re
from pathlib import Path

import cantools
import pytest

from wmr_cosim.bus.catalog import DBC_PATH, Catalog
from wmr_cosim.bus.url import SCHEMES
from wmr_cosim.cosim.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DB = cantools.database.load_file(str(DBC_PATH))
DBC_FRAMES = {(m.frame_id, m.name, m.length) for m in DB.messages}
ROBOTS = 1 + max(int(m.name.rsplit("_", 1)[1]) for m in DB.messages if re.search(r"_\d+$", m.name))


def _expand(id_text: str, name: str, nbytes: int) -> set[tuple[int, str, int]]:
    """`0x020 + k`, `CMD_kk` -> one frame per robot k (two-digit kk, as the DBC names them)."""
    base, plus, _ = id_text.partition("+")
    base_id = int(base.strip(), 16)
    if not plus:
        return {(base_id, name, nbytes)}
    assert name.endswith("_kk"), name
    return {(base_id + k, f"{name[:-2]}{k:02d}", nbytes) for k in range(ROBOTS)}


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    nxt = text.find("\n### ", start + len(heading))
    return text[start:nxt if nxt > 0 else len(text)]


def test_design_frame_table_and_message_count_are_the_dbc():
    sec = _section((ROOT / "docs" / "design.md").read_text(encoding="utf-8"), "### Frames, IDs and priorities")
    rows = re.findall(r"^\| (0x[0-9A-Fa-f]+(?: \+ k)?) \| `(\w+)` \| [^|]+ \| (\d+) \|", sec, flags=re.M)
    assert rows, "no frame table found"
    documented: set = set()
    for id_text, name, nbytes in rows:
        documented |= _expand(id_text, name, int(nbytes))
    assert documented == DBC_FRAMES, (sorted(documented - DBC_FRAMES)[:5], sorted(DBC_FRAMES - documented)[:5])
    count = re.search(r"the DBC has (\d+) messages", sec)
    assert count and int(count.group(1)) == len(DB.messages) == 163
    robots = re.search(r"for up to (\d+) robots", sec)
    assert robots and int(robots.group(1)) == ROBOTS == Catalog().n_robots


def test_catalog_docstring_id_map_is_the_dbc():
    import wmr_cosim.bus.catalog as catalog

    block = catalog.__doc__.split("ID map", 1)[1].split("Signals are", 1)[0]
    entries: list[str] = []
    for line in block.splitlines():  # a row may go on on the next line (SENS_kk)
        if re.match(r"\s+0x", line):
            entries.append(line)
        elif entries and line.strip():
            entries[-1] += " " + line.strip()
    documented: set = set()
    for e in entries:
        m = re.match(r"\s+(0x[0-9A-F]+(?: \+ k)?)\s+(\w+)\s.*\s(\d+) B$", e)
        assert m, e
        documented |= _expand(m.group(1), m.group(2), int(m.group(3)))
    assert documented == DBC_FRAMES


def _help(*command: str) -> str:
    ap = build_parser()
    sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    return (sub.choices[command[0]] if command else ap).format_help()


@pytest.mark.parametrize("command", ["plant", "controller"])
def test_bus_help_names_every_url_scheme(command):
    text = " ".join(_help(command).split())
    for scheme in SCHEMES:
        assert f"{scheme}://" in text, (command, scheme)


def test_controller_robot_help_states_the_dbc_index():
    """`--robot N` is 1-based, the DBC 0-based: the help's example is the catalog's IDs of robot k = 0."""
    text = " ".join(_help("controller").split())
    cat = Catalog()
    cmd, sens = cat.message("command", 0), cat.message("sensor", 0)
    assert f"--robot 1 sends {cmd.name} (0x{cmd.frame_id:03x}) and reads {sens.name} (0x{sens.frame_id:03x})" in text
    assert "1-based" in text and "from 0" in text
    readme = (ROOT / "scenarios" / "README.md").read_text(encoding="utf-8")
    assert f"robot 1 commands on `{cmd.name}`, ID 0x{cmd.frame_id:03X}" in readme


def test_no_help_text_names_a_bus_log_that_runs_do_not_write():
    """Runs write the `[bus] log` default, bus.log.gz (scenarios/README.md); no help says `bus.log`."""
    from wmr_cosim.bus.config import BusConfig

    assert BusConfig().log == "bus.log.gz"
    ap = build_parser()
    sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, parser in [("", ap), *sub.choices.items()]:
        assert not re.search(r"\bbus\.log\b(?!\.gz)", parser.format_help()), name
