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
    (root / "cosim" / "cli.py").write_text("# not compiled\n")  # not a compiled file: the same cache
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


def _project_file(root: Path, dotted: str) -> Path | None:
    parts = dotted.split(".")
    if parts and parts[0] == "wmr_cosim":
        parts = parts[1:]
    for base in (root, root / "wmr_cosim"):
        p = base.joinpath(*parts) if parts else base
        if p.with_suffix(".py").is_file():
            return p.with_suffix(".py")
        if (p / "__init__.py").is_file() and parts:
            return p / "__init__.py"
    return None


def _imported(root: Path, f: Path) -> set[Path]:
    import ast

    out = set()
    for n in ast.walk(ast.parse(f.read_text())):
        names = []
        if isinstance(n, ast.ImportFrom):
            if n.level:
                base = list(f.relative_to(root).parent.parts)[:len(f.relative_to(root).parent.parts) - (n.level - 1)]
                mod = ".".join(base + ([n.module] if n.module else []))
            else:
                mod = n.module or ""
            names = [f"{mod}.{a.name}" for a in n.names] + [mod]
        elif isinstance(n, ast.Import):
            names = [a.name for a in n.names]
        for cand in names:
            p = _project_file(root, cand)
            if p is not None and p.name != "__init__.py":
                out.add(p)
    return out


def test_the_hash_covers_every_module_the_compiled_code_imports():
    """A constant that a compiled function reads from another project module is baked into its
    machine code: that module must be in the hash too, else an edit to it would run stale code."""
    import re

    root = jitcache._root()
    skip = ("tests", "benchmarks", "tools", "build", "examples")
    compiled = [f for f in root.rglob("*.py") if not f.relative_to(root).parts[0].startswith((".",) + skip)
                and re.search(r"@njit|\bnjit\(", f.read_text())]
    assert any(f.name == "chunk.py" for f in compiled)
    seen, todo = set(), list(compiled)
    while todo:
        f = todo.pop()
        if f not in seen:
            seen.add(f)
            todo += _imported(root, f) - seen
    hashed = {p.resolve() for pat in jitcache.COMPILED for p in root.glob(pat)}
    missing = sorted(str(f.relative_to(root)) for f in seen if f.resolve() not in hashed)
    assert not missing, f"compiled code imports modules outside jitcache.COMPILED: {missing}"


_LEAN_MODULE = '''
import numpy as np
from numba import njit

@njit(cache=True)
def squares(n):
    out = np.empty(n)  # allocates: the NRT's symbols must be there
    for i in range(n):
        out[i] = i * i
    return out
'''

_LEAN_CHECK = '''
import sys
import numpy as np
import wmr_cosim  # noqa: F401 - installs the lean load
import lean_mod
REGISTRY = "numba.typed.dictimpl"  # a module that only numba's registry refresh imports
assert lean_mod.squares(5).tolist() == [0.0, 1.0, 4.0, 9.0, 16.0]
print("hits", sum(lean_mod.squares.stats.cache_hits.values()), "refreshed", REGISTRY in sys.modules)
from numba import njit
g = njit(lambda x: x.sum())  # a miss: compiled, with the registries it needs (arraymath's sum)
print("compiled", g(np.array([3.0, 1.0, 2.0])), "refreshed", REGISTRY in sys.modules)
'''


def test_a_cache_hit_skips_numbas_registry_refresh_and_a_miss_still_compiles(tmp_path):
    """`lean_cache_loads`: machine code loaded from the cache runs (and allocates) without the
    registries, which are not imported; a later compilation in the same process loads them."""
    import subprocess
    import sys

    (tmp_path / "lean_mod.py").write_text(_LEAN_MODULE)
    (tmp_path / "check.py").write_text(_LEAN_CHECK)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(tmp_path))
    runs = [subprocess.run([sys.executable, str(tmp_path / "check.py")], env=env, capture_output=True, text=True,
                           timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    first, second = (r.stdout.split() for r in runs)
    assert first[:4] == ["hits", "0", "refreshed", "True"]  # compiled into the cache: registries loaded
    assert second[:4] == ["hits", "1", "refreshed", "False"]  # from the cache, without them
    assert second[4:] == ["compiled", "6.0", "refreshed", "True"]
