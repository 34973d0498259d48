"""User-facing errors.

Every problem a user can cause (a missing file, a corrupt map, an unknown layout) is raised as
:class:`IdnError` with a one-line message that names the file and the problem. The CLI prints
that line and exits non-zero; anything else is a bug and shows a traceback with ``--debug``.
"""

from __future__ import annotations

from pathlib import Path


class IdnError(Exception):
    """A problem with the user's input or options, worded for the user."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        text = f"{self.path}: {message}" if self.path is not None else message
        super().__init__(text)
