"""Keeping two heavy optional imports out of the processes that do not need them.

Both are imports that a library we use makes on its own, for a feature we do not use on that path:

* ``import can`` imports ``can.io.mf4``, which imports asammdf (and with it pandas) if it is
  installed: about half of a short run's start-up, for a format only ``[bus] log = "*.mf4"``
  and ``export-log --to mf4`` use. `import_can_lean` hides asammdf while python-can loads;
  `bus.log.mf4_module` loads it (and python-can's MF4 classes with it) when an MF4 file is
  written or read.
* ``pyarrow.array(a_list)`` imports pandas (pyarrow's pandas shim checks whether the list is a
  pandas object), and Rerun builds its blueprint and every text component that way: 0.5-1 s of
  every run's recording, all of it that import (the blueprint itself takes 0.06 s).
  `without_pandas` makes ``import pandas`` fail in the calling thread only, while a recording is
  written, so pyarrow goes on as if pandas were not installed. Other threads import it as usual;
  a process that has already imported pandas keeps using it (nothing to save then).

And one import that a run needs only at its end: `prefetch` imports a module in a background
thread, so that Rerun's import (0.4-0.9 s) runs while the compiled step, which releases the GIL,
steps the co-simulation. The module is imported as usual where it is used; if the thread is
still at it there, that import waits for it (Python's per-module import lock).
"""
from __future__ import annotations

import sys
import threading
from contextlib import contextmanager
from typing import Iterator

__all__ = ["import_can_lean", "without_pandas", "prefetch"]


def import_can_lean() -> None:
    """Import python-can without asammdf (and its pandas), unless either is already imported."""
    if "can" in sys.modules or "asammdf" in sys.modules:
        return
    sys.modules["asammdf"] = None  # type: ignore[assignment] - makes `import asammdf` fail fast
    try:
        import can  # noqa: F401
    finally:
        if "asammdf" in sys.modules and sys.modules["asammdf"] is None:
            del sys.modules["asammdf"]


class _HidePandas:
    """A meta-path finder that refuses pandas to the threads inside `without_pandas`."""

    def __init__(self) -> None:
        self.depth: dict[int, int] = {}

    def find_spec(self, name, path=None, target=None):
        if (name == "pandas" or name.startswith("pandas.")) and self.depth.get(threading.get_ident()):
            raise ModuleNotFoundError(f"No module named {name!r} (hidden while a recording is written)", name=name)
        return None


_finder = _HidePandas()
_lock = threading.Lock()


@contextmanager
def without_pandas() -> Iterator[None]:
    """Within the block, ``import pandas`` fails in this thread (unless pandas is already loaded)."""
    if "pandas" in sys.modules:
        yield
        return
    me = threading.get_ident()
    with _lock:
        if _finder not in sys.meta_path:
            sys.meta_path.insert(0, _finder)
        _finder.depth[me] = _finder.depth.get(me, 0) + 1
    try:
        yield
    finally:
        with _lock:
            left = _finder.depth.get(me, 1) - 1
            if left:
                _finder.depth[me] = left
            else:
                _finder.depth.pop(me, None)


def prefetch(name: str, package: str | None = None) -> threading.Thread | None:
    """Import module `name` (relative to `package` if it starts with a dot) in a daemon thread,
    with pandas hidden as in `without_pandas`; None if it is imported already. An import error
    is left to the caller's own import of the module, which raises it in the usual place."""
    import importlib.util

    try:
        full = importlib.util.resolve_name(name, package) if name.startswith(".") else name
    except ImportError:
        return None
    if full in sys.modules:
        return None

    def _run() -> None:
        try:
            with without_pandas():
                importlib.import_module(full)
        except BaseException:  # noqa: BLE001 - the caller's own import raises it where it is used
            pass

    t = threading.Thread(target=_run, name=f"prefetch {full}", daemon=True)
    t.start()
    return t
