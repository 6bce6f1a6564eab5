"""The one root of user errors.

A `UserError` means the user's input is wrong (a scenario field, a knowledge file, a bus
URL, a command-line value, a directory without a usable checkpoint, a missing peer on
the bus). The CLI catches exactly this class: it prints one line naming the field or
frame on stderr and exits with code 2, with no traceback and nothing half-written.

Every package may import this leaf; it imports nothing of the project. The specific
errors (`ScenarioError`, `KnowledgeError`, `BusURLError`, `CheckpointError`, ...) derive
from it where they are defined, and also from `ValueError` where callers expect one.
"""
from __future__ import annotations

__all__ = ["UserError"]


class UserError(Exception):
    """A problem with the user's input: reported as one line, exit code 2."""
