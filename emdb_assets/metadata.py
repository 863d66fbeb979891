"""Materialisation metadata helpers shared by the asset modules."""

import dagster as dg


def markdown_table(header: list[str], rows: list[list]) -> dg.MetadataValue:
    """A Markdown table (floats to 4 significant digits) for the UI."""
    fmt = lambda x: f"{x:.4g}" if isinstance(x, float) else str(x)  # noqa: E731
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(x) for x in r) + " |" for r in rows]
    return dg.MetadataValue.md("\n".join(lines))
