"""Shared fixtures. Real data lives in ../shared/data (or $HIERLOC_DATA); tests that need it
skip with the reason when it is absent, and fail instead when HIERLOC_REQUIRE_DATA=1 (CI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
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
