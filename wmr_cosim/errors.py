"""The one root of user errors.

A `UserError` means the user's input is wrong (a scenario field, a knowledge file, a bus
URL, a command-line value, a directory without a usable checkpoint, a missing peer on
the bus). The CLI catches exactly this class: it prints one line naming the field or
frame on stderr and exits with code 2, with no traceback and nothing half-written.

Every package may import this leaf; it imports nothing of the project. The specific
errors (`ScenarioError`, `KnowledgeError`, `BusURLError`, `CheckpointError`, ...) derive
from it where they are defined, and also from `ValueError` where callers expect one.

A `StorageError` is not the user's input but the machine's: the run's output could not be
written (disk full, quota, I/O error, read-only file system). The CLI prints one line and
exits with code 3; the previous results in the run directory are untouched and no staging
directory is left behind.
"""
from __future__ import annotations

import zipfile
import zlib

__all__ = ["UserError", "StorageError", "ARCHIVE_ERRORS"]

# What reading a damaged or hostile .npz (a zip of .npy members, np.load) can raise besides
# FileNotFoundError: a cut or bit-flipped archive (BadZipFile, zlib.error, EOFError, ValueError,
# OSError), zip features Python does not implement (NotImplementedError: compressed patched
# data, a compression method), an encrypted member (RuntimeError), a member whose header names
# an impossible array (MemoryError, ValueError), a missing member (KeyError).
ARCHIVE_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError,
                  RuntimeError, MemoryError)


class UserError(Exception):
    """A problem with the user's input: reported as one line, exit code 2."""


class StorageError(Exception):
    """The run's files could not be written (disk full, I/O): one line, exit code 3."""
