"""The one error type every reader raises for bad input, the field check most readers share, and
the commands' one-line report of it."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import numpy as np


class InputFileError(ValueError):
    """Bad input file: names the file, the field (if any) and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str, field: str | None = None) -> None:
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {problem}")


def checked_array(path: str | os.PathLike, data: Mapping[str, object], key: str,
                  shape: tuple[int | None, ...]) -> np.ndarray:
    """``data[key]`` of the file ``path`` as float64, checked: present, numeric, of ``shape`` (None:
    any length) and finite; else :class:`InputFileError` naming the file and the field."""
    if key not in data:
        raise InputFileError(path, "missing", field=key)
    try:
        x = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputFileError(path, "not a numeric array", field=key) from None
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        raise InputFileError(path, f"shape {x.shape}, expected {tuple('T' if s is None else s for s in shape)}",
                             field=key)
    if not np.isfinite(x).all():
        raise InputFileError(path, "contains NaN or inf", field=key)
    return x


@contextmanager
def one_line_errors(prog: str, *errors: type[Exception]) -> Iterator[None]:
    """Inside, an :class:`InputFileError` (or one of ``errors``) ends the command ``prog`` with one
    line on standard error, ``{prog}: error: {the error}``, and exit code 2, never a traceback."""
    try:
        yield
    except (InputFileError, *errors) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
