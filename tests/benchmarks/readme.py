"""Write a benchmark's table between its markers in docs/performance.md."""

from __future__ import annotations

from pathlib import Path

PERFORMANCE = Path(__file__).resolve().parents[2] / "docs" / "performance.md"


def update_docs(name: str, table: str) -> None:
    """Replace what stands between ``<!-- bench:NAME:start -->`` and its end marker."""
    start, end = f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"
    text = PERFORMANCE.read_text()
    i, j = text.index(start) + len(start), text.index(end)
    PERFORMANCE.write_text(text[:i] + "\n" + table + "\n" + text[j:])


def publish(name: str, table: str, update: bool) -> None:
    """Print a benchmark's table and, when ``update``, write it into docs/performance.md."""
    print(table)
    if update:
        update_docs(name, table)
