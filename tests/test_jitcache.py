"""Where numba's cache goes (`wmr_cosim.jitcache`): a per-user directory named after a hash of
every compiled source, a private temporary one where that cannot be written, the user's
NUMBA_CACHE_DIR above both."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from wmr_cosim import jitcache

ROOT = Path(jitcache.__file__).resolve().parent


def _tree(tmp_path: Path) -> Path:
    """A copy of the compiled sources (what source_hash reads), to change one of them."""
    root = tmp_path / "tree"
    src = jitcache._root()
    for pattern in jitcache.COMPILED:
        for f in src.glob(pattern):
            d = root / f.relative_to(src)
            d.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, d)
    return root


def test_the_hash_covers_every_compiled_file_and_only_those(tmp_path):
    root = _tree(tmp_path)
    files = sorted(p for pat in jitcache.COMPILED for p in root.glob(pat))
    assert len(files) >= 10 and any(p.name == "node.py" for p in files)
    h0 = jitcache.source_hash(root)
    assert h0 == jitcache.source_hash(jitcache._root())  # the copy hashes as the installed sources
    for f in (files[0], files[-1], root / "controller" / "fast.py"):
        before = f.read_bytes()
        f.write_bytes(before + b"\n# changed\n")
        assert jitcache.source_hash(root) != h0, f  # a change to any compiled file: a fresh cache
        f.write_bytes(before)
    assert jitcache.source_hash(root) == h0
    (root / "bus" / "catalog.py").write_text("# not compiled\n")  # not a compiled file: the same cache
    assert jitcache.source_hash(root) == h0


def test_the_cache_is_per_user_and_private_where_the_home_is_read_only(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    d = jitcache.cache_dir()
    assert d == tmp_path / "xdg" / "wmr-cosim" / "numba" / jitcache.source_hash() and d.is_dir()
    monkeypatch.setattr(jitcache.os, "access", lambda p, mode: False)  # a home that cannot be written
    monkeypatch.setattr(jitcache.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    d = jitcache.cache_dir()
    assert d == tmp_path / "tmp" / f"wmr-cosim-numba-{os.getuid()}" / jitcache.source_hash() and d.is_dir()
    assert (d.parent.stat().st_mode & 0o777) == 0o700
    os.chmod(d.parent, 0o755)  # one another user could read (or made): refused, not used
    with pytest.raises(OSError, match="not a private directory"):
        jitcache.cache_dir()


def test_numba_cache_dir_set_by_the_user_wins(tmp_path, monkeypatch):
    import numba

    monkeypatch.setenv("NUMBA_CACHE_DIR", "/chosen")
    monkeypatch.setattr(numba.config, "CACHE_DIR", "/chosen")
    jitcache.configure()
    assert os.environ["NUMBA_CACHE_DIR"] == "/chosen" and numba.config.CACHE_DIR == "/chosen"
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    jitcache.configure()  # numba is loaded: its config follows at once
    assert numba.config.CACHE_DIR == os.environ["NUMBA_CACHE_DIR"] == str(jitcache.cache_dir())
