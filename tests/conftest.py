"""Shared fixtures (helpers that are not fixtures live in helpers.py; tests import nothing from each other).

Real data lives in ../shared/data (or $HIERLOC_DATA); tests that need it
skip with the reason when it is absent, and fail instead when HIERLOC_REQUIRE_DATA=1 (CI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers import REPO, build_synthetic_map, small_map

DATA = Path(os.environ.get("HIERLOC_DATA", REPO.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if path.exists():
        return path
    reason = f"real data not found at {path} (set HIERLOC_DATA or lay ../shared/data beside the repo)"
    if os.environ.get("HIERLOC_REQUIRE_DATA") == "1":
        pytest.fail(f"HIERLOC_REQUIRE_DATA=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return _require(DATA)


@pytest.fixture(scope="session")
def dataset():
    """dataset("templering") -> Path to that folder of the shared data, or skip/fail."""

    def get(name: str) -> Path:
        return _require(DATA / name)

    return get


@pytest.fixture(scope="session")
def templering_map(dataset, tmp_path_factory) -> Path:
    """templering's whole map, built once per session by ``hierloc map build`` (default profile,
    no retrieval descriptors), at ``<session tmp>/templering/map``. Shared: a test that changes a
    map copies this one first."""
    from hierloc.cli.main import main as hierloc_main

    root = dataset("templering")
    out = tmp_path_factory.mktemp("templering") / "map"
    args = ["-q", "map", "build", "--colmap", str(root / "map"), "--images", str(root / "images"), "--out", str(out), "--no-retrieval"]
    assert hierloc_main(args) == 0
    return out


# Tests that use these fixtures need ../shared/data: they get the ``data`` marker at collection,
# so that ``-m "not data"`` deselects them (a marker added inside a fixture comes too late).
DATA_FIXTURES = {"data_dir", "dataset"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if DATA_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.data)


@pytest.fixture(scope="session", name="build_synthetic_map")
def build_synthetic_map_fixture():
    """:func:`build_synthetic_map`, for tests and module fixtures."""
    return build_synthetic_map


@pytest.fixture
def run_hierloc(capsys):
    """``run_hierloc("replay", "--map", path, ...)`` -> (status, stdout, stderr) of the ``hierloc``
    command line run in-process; arguments are str()'d (paths may be given as they are)."""
    from hierloc.cli.main import main

    def run(*argv):
        capsys.readouterr()  # what came before is not this command's
        status = main([str(a) for a in argv])
        captured = capsys.readouterr()
        return status, captured.out, captured.err

    return run


# --- small synthetic maps (test_map, test_map_store, test_fuzz, test_xfeat_map) ----------------------
@pytest.fixture
def saved(tmp_path):
    original = small_map()
    path = tmp_path / "map"
    original.save(path)
    return original, path
