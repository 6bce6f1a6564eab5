"""Where numba keeps the project's compiled code: a per-user cache named after the sources.

numba's on-disk cache (``cache=True``) checks a function against its own source file only: a
cached caller keeps the machine code of the functions it calls in other files even after
those files change (an update that touches only the callee would run the old code). So the
project's compiled code is cached in a directory named after a hash of every file that
holds compiled code (`COMPILED`): any change to any of them starts a fresh cache, and the
old one is never read again.

The directory is ``$XDG_CACHE_HOME/wmr-cosim/numba/<hash>`` (``~/.cache`` by default), so a
read-only installation works; if it cannot be created, a private directory in the temporary
directory. ``NUMBA_CACHE_DIR`` set by the user wins (the SocketCAN guest shares a cache
compiled for a generic CPU that way). `configure()` runs when `wmr_cosim` is imported, before
any compiled module is, and imports nothing heavy (numba itself only if it is already loaded).

`configure()` also makes a cache hit lean (`lean_cache_loads`). numba's ``Cache.load_overload``
refreshes the target context before it reads the cache: it imports and installs every one of
numba's implementation registries (``numba.np.arraymath`` with its BLAS check, which imports
``scipy.linalg``, the unicode and typed-container implementations, ...), 0.3-0.5 s of a warm
run's start-up. Machine code loaded from the cache needs none of them, only the NRT's symbols
(``rtsys.initialize``); a miss is compiled by numba's compiler, which refreshes the context itself
(``CompilerBase.__init__``). So the load keeps numba's own steps minus the refresh. If numba's
``Cache`` lacks the two methods this relies on (another numba version), it is left as it is.
"""
from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["configure", "cache_dir", "lean_cache_loads", "COMPILED"]

# every file with compiled (numba) code and every project module those import (their constants
# are baked into the machine code), relative to the folder that holds the subpackages;
# tests/test_jitcache.py checks that this covers the import closure of the compiled modules
COMPILED = ("bus/compiled/*.py", "cosim/step/*.py", "plant_fmus/compiled.py",
            *(f"bus/{m}.py" for m in ("catalog", "dbccache", "fec", "frames", "lsbus", "secoc", "timing", "weights")),
            *(f"controller/{m}.py" for m in ("fast", "telemetry", "trajectory")),
            "errors.py", "timebase.py", "wmr_cosim/errors.py", "wmr_cosim/timebase.py")


def _root() -> Path:
    """The folder of the subpackages: the repository (editable install) or site-packages/wmr_cosim."""
    here = Path(__file__).resolve().parent
    for cand in (here, here.parent):
        if (cand / "bus" / "compiled").is_dir():
            return cand
    return here


def source_hash(root: Path | None = None) -> str:
    root = _root() if root is None else root
    h = hashlib.sha256()
    for pattern in COMPILED:
        for f in sorted(root.glob(pattern)):
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            try:
                h.update(f.read_bytes())
            except OSError:
                pass
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    d = Path(base) / "wmr-cosim" / "numba" / source_hash()
    try:
        d.mkdir(parents=True, exist_ok=True)
        if os.access(d, os.W_OK | os.X_OK):
            return d
    except OSError:
        pass
    private = Path(tempfile.gettempdir()) / f"wmr-cosim-numba-{os.getuid()}"
    private.mkdir(exist_ok=True, mode=0o700)
    st = private.lstat()
    if st.st_uid != os.getuid() or (st.st_mode & 0o077) or not private.is_dir() or private.is_symlink():
        raise OSError(f"{private} is not a private directory of this user")  # (somebody else made it)
    d = private / source_hash()
    d.mkdir(exist_ok=True, mode=0o700)
    return d


def configure() -> None:
    lean_cache_loads()
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    try:
        d = str(cache_dir())
    except OSError:
        return  # (numba then caches beside the sources, or says itself that it cannot)
    os.environ["NUMBA_CACHE_DIR"] = d
    numba = sys.modules.get("numba")
    if numba is not None:  # imported already (a user's script): its config was read at import
        numba.config.CACHE_DIR = d


# -- a cache hit without numba's registry refresh (see the module's docstring) --------------------

def _load_overload_lean(self, sig, target_context):
    from numba.core.runtime import rtsys

    rtsys.initialize(target_context)  # what cached machine code links against (NRT_Free, ...)
    with self._guard_against_spurious_io_errors():
        return self._load_overload(sig, target_context)
    return None  # (numba's own: None when the `with` block swallows an I/O error)


def _patch(caching) -> bool:
    cache = getattr(caching, "Cache", None)
    if cache is None or not all(hasattr(cache, a) for a in ("_load_overload", "_guard_against_spurious_io_errors")):
        return False
    cache.load_overload = _load_overload_lean
    return True


class _PatchOnImport:
    """A meta-path finder that patches ``numba.core.caching`` right after it is executed."""

    name = "numba.core.caching"

    def find_spec(self, name, path=None, target=None):
        if name != self.name:
            return None
        sys.meta_path.remove(self)
        from importlib.util import find_spec

        spec = find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        execute = spec.loader.exec_module

        def exec_module(module):
            execute(module)
            _patch(module)

        spec.loader.exec_module = exec_module
        return spec


def lean_cache_loads() -> bool:
    """Load cached machine code without numba's registry refresh, now or when numba loads its
    cache module; False if numba's cache module is loaded and does not have what this needs."""
    caching = sys.modules.get("numba.core.caching")
    if caching is not None:
        return _patch(caching)
    if not any(isinstance(f, _PatchOnImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _PatchOnImport())
    return True
