"""One error type for bad user input: printed as one line, exit status 2."""
from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input from the user: a file, optionally a line, and what is wrong.

    The command-line layer prints ``str(error)`` as a single line on stderr and exits 2.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.message = " ".join(str(message).split())  # always one line
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.path is None:
            return self.message
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        return f"{where}: {self.message}"
