"""The one error type every reader raises for bad input."""

from __future__ import annotations

import os


class InputFileError(ValueError):
    """Bad input file: names the file, the field (if any) and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str, field: str | None = None) -> None:
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {problem}")
