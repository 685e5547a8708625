"""The README and docs/ stay true: their Python examples run as written (from the repository
root), every part key and command is documented, and every relative link resolves."""

from __future__ import annotations

import re

import pytest

from tests.conftest import ROOT

README = ROOT / "README.md"
DOCS = ROOT / "docs"

# A ```python block runs; a ```python-skip (or any other) block is only shown.
PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6} +(.+?) *#*$", re.M)
PACKAGES = r"(?:cam|robotprog|metrology|compensation|web)"
CODE_PATH = re.compile(rf"`({PACKAGES}(?:/[\w.-]+)+/?)`")
CODE_NAME = re.compile(rf"`({PACKAGES}(?:\.\w+)+)`")
FILE_SUFFIXES = {"json", "png", "csv", "md", "toml", "py", "ply", "txt"}


def _pages():
    return [README, *sorted(DOCS.rglob("*.md"))]


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.replace("`", "").strip().lower())
    return text.replace(" ", "-")


def _anchors(path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(FENCE.sub("", path.read_text())):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


@pytest.mark.slow
def test_readme_python_blocks_run(monkeypatch, capsys):
    blocks = [(p, code) for p in _pages() for code in PYTHON_BLOCK.findall(p.read_text())]
    assert any(p == README for p, _ in blocks)
    monkeypatch.chdir(ROOT)
    for path, code in blocks:
        exec(compile(code, str(path.relative_to(ROOT)), "exec"), {"__name__": "readme"})
    assert capsys.readouterr().out.count("\n") >= 2


def test_readme_documents_every_part_key_and_command():
    import click

    from cam.part import _SECTIONS
    from compensation.cli import main

    formats = (DOCS / "formats.md").read_text()
    for keys in _SECTIONS.values():
        for key in keys:
            assert f"`{key}`" in formats, key
    readme = README.read_text()
    names = main.list_commands(click.Context(main))
    assert names
    for name in names:
        assert (DOCS / "commands" / f"{name}.md").is_file(), name
        row = rf"^\| \[`robomill {re.escape(name)}`\]\(docs/commands/{re.escape(name)}\.md\) \|"
        assert re.search(row, readme, re.M), name
    pages = {p.stem for p in (DOCS / "commands").glob("*.md")}
    assert pages == set(names), pages ^ set(names)


def test_relative_links_resolve():
    broken = []
    for path in _pages():
        text = INLINE_CODE.sub("", FENCE.sub("", path.read_text()))
        for target in LINK.findall(text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            where = f"{path.relative_to(ROOT)}: {target}"
            if not dest.exists():
                broken.append(where)
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(where + " (no such heading)")
    assert not broken, broken


def _resolves(dotted: str) -> bool:
    """Whether ``pkg.module.name`` names a module or an attribute of one."""
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def test_named_code_exists():
    """Every source path (`cam/cutsim.py`) and dotted name (`compensation.batch.run_batch`)
    the README and docs/ name exists: moved code takes its mentions along."""
    missing = []
    for path in _pages():
        text = FENCE.sub("", path.read_text())
        for name in CODE_PATH.findall(text):
            if not (ROOT / name).exists():
                missing.append(f"{path.relative_to(ROOT)}: {name}")
        for name in CODE_NAME.findall(text):
            if name.rsplit(".", 1)[-1] not in FILE_SUFFIXES and not _resolves(name):
                missing.append(f"{path.relative_to(ROOT)}: {name}")
    assert not missing, missing
