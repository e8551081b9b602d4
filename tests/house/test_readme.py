"""The README is true to the tree (issue 27 item 2): every module of ``runtime/`` is named once in the
README's module table (top-level modules) or in its subpackage's Layout row, and nothing is named
that does not exist."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text()


def _modules(folder: Path) -> set[str]:
    return {p.stem for p in folder.glob("*.py") if p.stem != "__init__"}


def _subpackages() -> list[Path]:
    return sorted(p.parent for p in (REPO / "runtime").glob("*/__init__.py"))


def _named(text: str) -> list[str]:
    """Backticked plain names (``name``), the way the tables name modules."""
    return re.findall(r"`([a-z_][a-z0-9_]*)`", text)


def _row(path: str) -> str:
    rows = [line for line in README.splitlines() if line.startswith(f"| `{path}` |")]
    assert len(rows) == 1, f"README: {len(rows)} Layout rows for {path} (one expected)"
    return rows[0]


def _module_table() -> str:
    start = README.index("The modules of `runtime/` by role")
    end = README.index("\n\n", README.index("| role | modules |", start))
    return README[start:end]


def test_every_top_level_module_is_named_once_in_the_module_table():
    named = [n for n in _named(_module_table()) if n in _modules(REPO / "runtime")]
    missing = _modules(REPO / "runtime") - set(named)
    twice = {n for n in named if named.count(n) > 1}
    assert not missing and not twice, f"missing: {sorted(missing)}, named twice: {sorted(twice)}"


def test_every_subpackage_has_one_layout_row_naming_each_of_its_modules_once():
    for package in _subpackages():
        modules = _modules(package)
        named = [n for n in _named(_row(f"runtime/{package.name}/")) if n in modules]
        missing = modules - set(named)
        twice = {n for n in named if named.count(n) > 1}
        assert not missing and not twice, f"runtime/{package.name}/: missing {sorted(missing)}, named twice {sorted(twice)}"


def test_every_subpackage_in_the_layout_exists_and_the_readme_has_no_repeated_row():
    rows = [line.split("|")[1].strip() for line in README.splitlines() if line.startswith("| `runtime/")]
    assert len(rows) == len(set(rows)), f"repeated Layout rows: {sorted(r for r in rows if rows.count(r) > 1)}"
    for row in rows:
        assert (REPO / row.strip("`")).is_dir(), f"README names {row}, which is not a folder"
