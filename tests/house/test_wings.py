"""The wings of ``runtime/`` (issue 27 item 3): every module lives in a wing (or is the package's
face or its foundation), each wing imports only from itself and the wings below it, and no import
circle exists among the modules' top-level imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

RUNTIME = Path(__file__).resolve().parents[2] / "runtime"

# Bottom to top: a module may import its own wing and any wing before it in this list.
WINGS = ["foundation", "config", "features", "map", "formats", "localize", "stream", "serve", "build", "tools", "eval", "cli", "bench"]
FOUNDATION = {"atomic", "geometry", "images", "log", "machine", "metrics", "numba_setup", "options", "profiler", "safe_yaml", "threads"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(RUNTIME).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def wing_of(module: str) -> str:
    top = module.split(".")[0] if module else ""
    if top in FOUNDATION or top == "":
        return "foundation"
    return top


def imports_of(path: Path, top_level_only: bool = False) -> set[str]:
    """Every hierloc module ``path`` imports (lazy ones inside functions too, unless top_level_only)."""
    package = list(path.relative_to(RUNTIME).parent.parts)
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                module = package[: len(package) - (node.level - 1)] + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "hierloc":
                module = node.module.split(".")[1:]
            else:
                continue
            for alias in node.names:
                candidate = ".".join(module + [alias.name])
                found.add(candidate if _exists(candidate) else ".".join(module))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "hierloc":
                    found.add(".".join(alias.name.split(".")[1:]))
    return found


def _exists(module: str) -> bool:
    path = RUNTIME.joinpath(*module.split(".")) if module else RUNTIME
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def all_modules() -> list[Path]:
    return sorted(RUNTIME.rglob("*.py"))


def test_every_module_is_in_a_wing():
    top_level = {p.stem for p in RUNTIME.glob("*.py")} - {"__init__"}
    assert top_level == FOUNDATION, f"top-level modules outside the foundation: {sorted(top_level - FOUNDATION)}"
    packages = {p.name for p in RUNTIME.iterdir() if (p / "__init__.py").is_file()}
    assert packages == set(WINGS) - {"foundation"}, f"packages that are not wings: {sorted(packages - set(WINGS))}"


def test_wings_import_only_downward():
    upward = []
    for path in all_modules():
        me = module_name(path)
        rank = WINGS.index(wing_of(me))
        for target in imports_of(path):
            if WINGS.index(wing_of(target)) > rank:
                upward.append(f"{path.relative_to(RUNTIME)} imports hierloc.{target} ({wing_of(me)} -> {wing_of(target)})")
    assert not upward, "\n".join(upward)


def test_no_import_circle():
    graph = {module_name(p): {t for t in imports_of(p, top_level_only=True) if t != module_name(p)} for p in all_modules()}
    state: dict[str, int] = {}
    circles = []

    def visit(node, trail):
        state[node] = 1
        for nxt in graph.get(node, ()):
            # importing a package runs its __init__, which is fine to be on the trail of its own modules
            if nxt and node.startswith(nxt + "."):
                continue
            if state.get(nxt) == 1:
                circles.append(" -> ".join(trail[trail.index(nxt) :] + [nxt]) if nxt in trail else f"{node} -> {nxt}")
            elif state.get(nxt) is None and nxt in graph:
                visit(nxt, trail + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if state.get(node) is None:
            visit(node, [node])
    assert not circles, "\n".join(circles)


def test_the_check_sees_an_upward_import(tmp_path, monkeypatch):
    # The check itself must be able to fail: a foundation module importing a wing is reported.
    fake = tmp_path / "runtime"
    (fake / "localize").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "localize" / "__init__.py").write_text("")
    (fake / "localize" / "localizer.py").write_text("")
    (fake / "geometry.py").write_text("def f():\n    from .localize.localizer import Localizer\n")
    monkeypatch.setattr(__import__(__name__), "RUNTIME", fake)
    assert imports_of(fake / "geometry.py") == {"localize.localizer"}
    assert WINGS.index(wing_of("localize.localizer")) > WINGS.index(wing_of("geometry"))


def test_the_tests_mirror_the_wings_and_pytest_collects_every_folder():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    tests = Path(__file__).resolve().parents[1]
    folders = {p.name for p in tests.iterdir() if p.is_dir() and any(p.glob("test_*.py"))}
    assert folders <= set(WINGS) | {"house"}, f"test folders that are not wings: {sorted(folders - set(WINGS) - {'house'})}"
    assert not list(tests.glob("test_*.py")), "a test file outside the wings' folders"
    # pytest's default norecursedirs has "build": the build wing's tests would silently not run
    options = tomllib.loads((RUNTIME.parent / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    skipped = set(options.get("norecursedirs", ["build"]))
    assert not folders & skipped, f"pytest would skip {sorted(folders & skipped)}"
