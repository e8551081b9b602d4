"""hierloc.atomic: a write replaces the file whole or leaves it as it was."""

import json
import os
import stat

import numpy as np
import pytest

from hierloc.atomic import write_atomic, write_json_atomic, write_npy_atomic, write_npz_atomic


def test_npy_and_npz_round_trip(tmp_path):
    array = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_npy_atomic(tmp_path / "a.npy", array)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy", allow_pickle=False), array)
    write_npz_atomic(tmp_path / "b.npz", x=array, names=np.array(["p", "q"]))
    with np.load(tmp_path / "b.npz", allow_pickle=False) as data:
        np.testing.assert_array_equal(data["x"], array)
        assert list(data["names"]) == ["p", "q"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npz"]  # no temp file left, no suffix added


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "report.json"
    write_json_atomic(target, {"old": 1})

    def fail(handle):
        handle.write(b"half a rep")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, fail)
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_written_file_is_readable_by_others(tmp_path):
    write_npy_atomic(tmp_path / "sub" / "a.npy", np.zeros(0))  # parent created; empty array
    mode = stat.S_IMODE(os.stat(tmp_path / "sub" / "a.npy").st_mode)
    assert mode == 0o644
    assert np.load(tmp_path / "sub" / "a.npy").shape == (0,)
