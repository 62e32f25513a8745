"""The one error type the CLI turns into a single line on stderr and exit code 2."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input or usage: a file, the record in it and what is wrong, in one line."""

    def __init__(self, message: str, path: str | Path | None = None, record: str | None = None):
        self.path = None if path is None else str(path)
        self.record = record
        self.detail = message
        parts = [p for p in (self.path, record) if p]
        super().__init__(": ".join(parts + [message]))


def reason(error: BaseException) -> str:
    """The first line of an exception's message (its type's name when it has none), for one-line errors."""
    return (str(error) or type(error).__name__).splitlines()[0]
