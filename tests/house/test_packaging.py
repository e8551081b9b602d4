"""The wheel holds every module (issue 27 item 3): packages are found, not listed by hand, so a new
wing cannot be left out of a non-editable install; an editable install would hide the miss."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_wheel_holds_every_module_and_the_shipped_files(tmp_path):
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(REPO)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = tmp_path.glob("hierloc-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {"hierloc/" + p.relative_to(REPO / "runtime").as_posix() for p in (REPO / "runtime").rglob("*.py")}
    expected |= {"hierloc_export/" + p.relative_to(REPO / "export").as_posix() for p in (REPO / "export").rglob("*.py")}
    expected |= {"hierloc/profiles/" + p.relative_to(REPO / "profiles").as_posix() for p in (REPO / "profiles").rglob("*.yaml")}
    expected |= {"hierloc/models/" + p.name for p in (REPO / "models").glob("*.onnx")}
    missing = sorted(expected - names)
    assert not missing, f"the wheel lacks {len(missing)} files, e.g. {missing[:5]}"
    # and nothing of the tree's own layout leaks in under its folder names
    assert not any(n.startswith(("runtime/", "export/", "tests/")) for n in names)
