"""Every import inside hierloc and hierloc_export resolves, the lazy ones in function bodies too: a
module that moved (``hierloc.bench.evaluate`` -> ``hierloc.eval``) broke ``hierloc-bench tracking``
and ``sfm`` on every input while every test passed (issue 27)."""

import ast
import importlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = {"runtime": "hierloc", "export": "hierloc_export"}


def _imports(root: Path, packages: dict[str, str]):
    """(file:line, module, names) of every ``from X import names`` of ``packages`` (folder -> name)."""
    for folder, top in packages.items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = [top, *path.relative_to(root / folder).with_suffix("").parts]
            package = parts[:-1]
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                if node.level:
                    base = package[: len(package) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                elif node.module and node.module.split(".")[0] in packages.values():
                    module = node.module
                else:
                    continue
                yield f"{path.relative_to(root)}:{node.lineno}", module, [a.name for a in node.names]


def _broken(root: Path, packages: dict[str, str]) -> list[str]:
    broken = []
    for where, module, names in _imports(root, packages):
        try:
            imported = importlib.import_module(module)
        except ImportError as error:
            broken.append(f"{where}: {module}: {error}")
            continue
        for name in names:
            if name != "*" and not hasattr(imported, name):
                try:
                    importlib.import_module(f"{module}.{name}")
                except ImportError:
                    broken.append(f"{where}: {module} has no {name}")
    return broken


def test_every_import_of_our_packages_resolves():
    packages = dict(PACKAGES)
    try:
        importlib.import_module("torch")
    except ImportError:
        del packages["export"]  # the export tooling needs its extra
    broken = _broken(REPO, packages)
    assert not broken, "\n".join(broken)


def test_the_check_finds_a_lazy_import_of_a_moved_module(tmp_path, monkeypatch):
    package = tmp_path / "movedpkg"
    (package / "bench").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "bench" / "__init__.py").write_text("")
    (package / "bench" / "tracking.py").write_text("def run():\n    from .evaluate import default_thresholds\n    from .. import bench\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    broken = _broken(tmp_path, {"movedpkg": "movedpkg"})
    assert len(broken) == 1 and broken[0].startswith("movedpkg/bench/tracking.py:2: movedpkg.bench.evaluate")
