"""tools/vcan-guest on this side of the guest: its user errors, and the module load order it
derives from modules.dep (the guest itself runs in CI: `.ci/run`, and tests/test_socketcan.py)."""
from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "vcan-guest"


def _tool():
    loader = importlib.machinery.SourceFileLoader("vcan_guest", str(TOOL))
    spec = importlib.util.spec_from_loader("vcan_guest", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _run(args, env=None):
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, timeout=60,
                          env=env, cwd=ROOT)


def test_without_qemu_it_says_what_to_install_in_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PATH"}
    env["PATH"] = str(tmp_path)  # nothing there: no qemu-system-x86_64
    env["WMR_VCAN_CACHE"] = str(tmp_path / "cache")
    p = _run(["--mode", "guest", "--", "true"], env=env)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "qemu-system-x86_64 not found" in lines[0]
    assert "apt-get install -y qemu-system-x86" in lines[0]
    assert not (tmp_path / "cache").exists()  # nothing fetched or half-built


def test_without_a_command_it_is_a_one_line_error():
    p = _run(["--mode", "guest"])
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "no COMMAND" in p.stderr


def test_modules_load_after_their_dependencies(tmp_path):
    vg = _tool()
    (tmp_path / "modules.dep").write_text(
        "kernel/net/can/can-raw.ko: kernel/net/can/can.ko\n"
        "kernel/net/can/can.ko:\n"
        "kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko\n"
        "kernel/drivers/net/can/dev/can-dev.ko:\n"
        "kernel/fs/9p/9p.ko: kernel/fs/netfs/netfs.ko kernel/net/9p/9pnet.ko\n"
        "kernel/net/9p/9pnet.ko:\nkernel/fs/netfs/netfs.ko:\nkernel/other.ko:\n")
    (tmp_path / "modules.builtin").write_text("kernel/drivers/virtio/virtio_pci.ko\n")
    order = vg.module_order(tmp_path, ["9p", "virtio_pci", "can_raw", "vcan"])
    names = [Path(m).name for m in order]
    assert sorted(names) == sorted(["9p.ko", "netfs.ko", "9pnet.ko", "can-raw.ko", "can.ko", "vcan.ko", "can-dev.ko"])
    for mod, deps in (("9p.ko", ("netfs.ko", "9pnet.ko")), ("can-raw.ko", ("can.ko",)), ("vcan.ko", ("can-dev.ko",))):
        assert all(names.index(d) < names.index(mod) for d in deps)
    with pytest.raises(vg.Fail, match="nope"):
        vg.module_order(tmp_path, ["nope"])


def test_the_guests_numba_cache_is_built_here_first_only_when_its_stamp_is_missing(tmp_path, monkeypatch, capsys):
    """`prepare_numba_cache`: the guest's NUMBA_CPU_NAME (generic) and NUMBA_CACHE_DIR ($WMR_VCAN_CACHE/
    numba/<the compiled sources' hash>, wmr_cosim.jitcache's), and tools/warm-cache --realtime-only
    run here with them when the cache has no stamp of that warm-up; nothing when it has one."""
    from wmr_cosim.jitcache import source_hash

    tool = _tool()
    monkeypatch.setenv("WMR_VCAN_CACHE", str(tmp_path / "cache"))
    calls = []

    def fake_run(cmd, env=None, **kw):
        calls.append((cmd, {k: env[k] for k in ("NUMBA_CPU_NAME", "NUMBA_CACHE_DIR")}))
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(tool.subprocess, "run", fake_run)
    env = {"PATH": os.environ.get("PATH", "")}
    tool.prepare_numba_cache(env)
    want_dir = str(tmp_path / "cache" / "numba" / source_hash())
    assert env["NUMBA_CPU_NAME"] == "generic" and env["NUMBA_CACHE_DIR"] == want_dir
    assert calls == [([str(ROOT / ".venv" / "bin" / "python"), str(ROOT / "tools" / "warm-cache"), "--realtime-only"],
                      {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": want_dir})]
    err = capsys.readouterr().err
    assert "numba's cache for the guest (generic CPU) is missing" in err and "--no-warm-cache" in err
    # the stamp tools/warm-cache leaves: nothing to do
    Path(want_dir).mkdir(parents=True)
    (Path(want_dir) / "warm-realtime-generic").write_text("1 s\n")
    calls.clear()
    env = {"NUMBA_CPU_NAME": "generic"}
    tool.prepare_numba_cache(env)
    assert calls == [] and capsys.readouterr().err == "" and env["NUMBA_CACHE_DIR"] == want_dir

