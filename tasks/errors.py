"""The project's user-facing error types.

They live in the lowest layer (``tasks``) so that every layer can raise them; the CLI prints
the message on one line, without a traceback, and exits with status 2 for a ``BenchError`` and
1 for an ``EnvironmentProblem``.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class BenchError(Exception):
    """A mistake the user can fix: bad input, missing data or a missing system dependency."""


class EnvironmentProblem(BenchError):
    """The machine lacks something (a driver, the network, disk space); the message says what
    is missing and how to fix it. A ``BenchError``, so code catching those catches it too."""


def unknown_choice(kind: str, got: str, valid: Iterable[str]) -> BenchError:
    """Build the standard "unknown X" error, with a close match when there is one."""
    valid = sorted(valid)
    close = difflib.get_close_matches(got, valid, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else "."
    return BenchError(f"unknown {kind} {got!r}{hint} Valid: {', '.join(valid)}")
