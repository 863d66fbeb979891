"""Command-line help from docstrings: the reStructuredText markup that the API docs render is
dropped, so ``--help`` reads as plain text."""

from __future__ import annotations

import re

_ROLE = re.compile(r":[a-z]+:`(~?)([^`]+)`")


def plain(doc: str | None) -> str:
    """``doc`` without reST markup: ````x```` becomes x, :func:`a.b` becomes a.b and
    :func:`~a.b` becomes b (Sphinx's short form)."""
    text = _ROLE.sub(lambda m: m.group(2).rpartition(".")[2] if m.group(1) else m.group(2), doc or "")
    return text.replace("``", "")
