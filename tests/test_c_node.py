"""The foreign C node of examples/c_node/ builds from the DBC (its run is in test_socketcan.py)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cantools
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples" / "c_node"))
from build import build, messages_for  # noqa: E402

sys.path.pop(0)


def test_the_c_node_builds_from_the_dbc_with_the_dbc_layouts(tmp_path):
    exe = build(2, tmp_path)
    p = subprocess.run([str(exe)], capture_output=True, text=True)
    assert p.returncode == 2 and "usage" in p.stderr  # it runs; without arguments: usage, exit 2
    full = cantools.database.load_file(str(ROOT / "bus" / "wmr.dbc"))
    sub = cantools.database.load_file(str(tmp_path / "wmr.dbc"))
    assert sorted(m.name for m in sub.messages) == sorted(messages_for(2)) == ["CMD_01", "HB_01", "HELLO_01", "SENS_01", "SYNC"]
    for m in sub.messages:
        ref = full.get_message_by_name(m.name)
        assert (m.frame_id, m.length, m.is_fd) == (ref.frame_id, ref.length, ref.is_fd)
        assert [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.byte_order) for s in m.signals] == \
            [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.byte_order) for s in ref.signals]
    header = (tmp_path / "wmr.h").read_text()
    assert f"#define WMR_CMD_01_FRAME_ID ({full.get_message_by_name('CMD_01').frame_id:#x}u)" in header


def test_a_robot_the_dbc_does_not_have_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no message"):
        build(40, tmp_path)
