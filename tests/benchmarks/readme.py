"""Write a benchmark's table between its markers in the README."""

from __future__ import annotations

from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def update_readme(name: str, table: str) -> None:
    """Replace what stands between ``<!-- bench:NAME:start -->`` and its end marker."""
    start, end = f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"
    text = README.read_text()
    i, j = text.index(start) + len(start), text.index(end)
    README.write_text(text[:i] + "\n" + table + "\n" + text[j:])


def publish(name: str, table: str, update: bool) -> None:
    """Print a benchmark's table and, when ``update``, write it into the README."""
    print(table)
    if update:
        update_readme(name, table)
