"""Errors that reach users: each names the file (and line) or the parameter that is wrong."""

from __future__ import annotations

from pathlib import Path


class VizlocError(Exception):
    """Base class of every error vizloc reports to a user (CLI exit code 2, HTTP 4xx)."""


class InputError(VizlocError):
    """A bad input file: the message names the file and, where it applies, the line.

    ``str(err)`` reads ``path:line: message`` (or ``path: message`` without a line).
    """

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = str(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str, str, int | None]]:
        # what a process pool needs to send the error back from a worker as itself
        return type(self), (self.path, self.reason, self.line)


class ConfigError(VizlocError, ValueError):
    """A wrong parameter: the message names the field and the accepted range."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (self.field, self.reason)
