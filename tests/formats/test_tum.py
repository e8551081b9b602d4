"""TUM trajectories (hierloc.formats.tum): round trip and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.formats.tum import read_tum, write_tum
from hierloc.geometry import pose_from_qt


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = []
    for i in range(5):
        q = rng.normal(size=4)
        poses.append((float(i) * 0.5, pose_from_qt(q / np.linalg.norm(q), rng.normal(size=3) * 10)))
    path = write_tum(tmp_path / "t.tum", poses, comment="two\nlines")
    text = path.read_text().splitlines()
    assert text[0].startswith("# timestamp tx ty tz qx qy qz qw") and text[1:3] == ["# two", "# lines"]
    back = read_tum(path)
    assert [t for t, _ in back] == [t for t, _ in poses]
    for (_, a), (_, b) in zip(poses, back):
        np.testing.assert_allclose(a, b, atol=1e-12)
    # the known case: identity rotation is qx qy qz qw = 0 0 0 1, translation first
    write_tum(tmp_path / "i.tum", [(7.0, pose_from_qt([1, 0, 0, 0], [1, 2, 3]))])
    assert read_tum(tmp_path / "i.tum")[0][0] == 7.0
    assert (tmp_path / "i.tum").read_text().splitlines()[1] == "7.0 1.0 2.0 3.0 0.0 0.0 0.0 1.0"
    write_tum(tmp_path / "e.tum", [])
    assert read_tum(tmp_path / "e.tum") == []


def test_tum_bad_input(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="bad.tum:1: expected"):
        read_tum(bad)
    bad.write_text("1 2 3 4 x 0 0 1\n")
    with pytest.raises(ValueError, match="not a number"):
        read_tum(bad)
    bad.write_text("1 2 3 4 0 0 0 0\n")
    with pytest.raises(ValueError, match="quaternion is zero"):
        read_tum(bad)
    with pytest.raises(ValueError, match="not found"):
        read_tum(tmp_path / "none.tum")
