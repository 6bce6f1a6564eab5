"""Writing one file whole or not at all, and the one-line error when storage fails.

Kept apart from `rundir` (which imports the recorder to write a run's recording) so that the
recorder can use it too without an import cycle; `rundir` re-exports every name.
"""
from __future__ import annotations

import errno
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from wmr_cosim.errors import StorageError

__all__ = ["STORAGE_ERRNOS", "storage_error", "replaced_atomically", "file_mode", "dir_mode"]


def _umask() -> int:
    """The process's umask, read without changing it where Linux says it (/proc), else set and reset."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def file_mode() -> int:
    """The mode a file created by open() gets here (0o666 less the umask): the mode our
    temporary files (created 0600 by mkstemp) are given before they are renamed into place."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """The same for a directory (0o777 less the umask; mkdtemp creates 0700)."""
    return 0o777 & ~_umask()

STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS, errno.EFBIG, errno.EXDEV})


def storage_error(exc: OSError, out_dir, *, checkpoint: bool = False, what: str = "the run") -> StorageError:
    """The one-line `StorageError` for an OSError met while writing the run of `out_dir` (or the
    single file `out_dir`: `what` "it")."""
    why = (os.strerror(exc.errno) if exc.errno else str(exc)).lower()
    if checkpoint:
        return StorageError(f"{out_dir}: {why} while writing the run; the previous results are untouched and the "
                            f"last checkpoint is kept (make room, then: wmr-cosim resume {out_dir})")
    return StorageError(f"{out_dir}: {why} while writing {what}; the previous results are untouched "
                        "and nothing partial is left")


@contextmanager
def replaced_atomically(path: str | Path, suffix: str | None = None) -> Iterator[str]:
    """A temporary file beside `path` for a writer that takes a path, not a file object (rerun,
    python-can): renamed onto `path` when the block succeeds, removed when it does not, so `path`
    is the old file or the new one, whole. `suffix` ends the temporary name (default ".tmp" and
    `path`'s suffix: writers choose the format by it). An OSError creating, writing or renaming
    it (a directory that takes no file, a full disk) is a `storage_error`: one line, exit 3."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=suffix or ".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        yield tmp
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except OSError as exc:
        raise storage_error(exc, path, what="it") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
