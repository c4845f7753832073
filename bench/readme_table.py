"""Printing a bench's Markdown table and, with ``--readme FILE``, writing it between that
file's ``<!-- NAME:start -->`` / ``<!-- NAME:end -->`` markers (the benches import this from
their own folder: ``python bench/x.py`` puts it on the path)."""

from __future__ import annotations

from pathlib import Path

from vizloc.route.evaluate import replace_between_markers


def emit(lines: list[str], readme: str | None, marker: str) -> str:
    """Print the table of ``lines`` and put it between ``readme``'s ``marker`` markers."""
    table = "\n".join(lines) + "\n"
    print(table)
    if readme:
        replace_between_markers(
            Path(readme), table, f"<!-- {marker}:start -->", f"<!-- {marker}:end -->"
        )
    return table
