"""The map directory (hierloc.map.store and the schema's checks): the manifest's types before its
contents, array files inside the map, checksums at load, saves that refuse non-maps, leave no
ambiguous leftovers and lose nothing when they crash at any step."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from helpers import assert_same, rewrite_array, small_map, write_manifest

from hierloc.cli.main import main as hierloc_main
from hierloc.map import MANIFEST, Map, MapError, verify_map
from hierloc.map import store as map_store


# --- the manifest: shapes and types before contents; array files inside the map -------------
@pytest.mark.parametrize(
    "mutate, problem",
    [
        (lambda m: m.__setitem__("cameras", ["PINHOLE 64 48 1 1 1 1"]), r"cameras\[0\] must be an object"),
        (lambda m: m.__setitem__("metadata", [1, 2]), "'metadata' must be an object"),
        (lambda m: m["arrays"].__setitem__("points_xyz", "points_xyz.npy"), "arrays.points_xyz must be an object"),
        (lambda m: m.__setitem__("keyframes", {"a": 1}), "'keyframes' must be a JSON array"),
        (lambda m: m["counts"].__setitem__("points", "30"), "counts.points must be an integer"),
        (lambda m: m["arrays"]["points_xyz"].__setitem__("bytes", [1]), "arrays.points_xyz.bytes must be an integer"),
        (lambda m: m.__setitem__("global_descriptor", "x"), "'global_descriptor' must be an object or null"),
        (lambda m: m.__setitem__("metadata", {"x": json.loads("[" * 50 + "]" * 50)}), "nested deeper than 32"),
    ],
)
def test_manifest_of_wrong_json_types_refused(saved, mutate, problem):
    _, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    mutate(manifest)
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=rf"manifest\.json: malformed manifest: {problem}"):
        Map.load(path)


def test_manifest_nested_beyond_the_parser_refused(saved):
    _, path = saved
    text = (path / MANIFEST).read_text()
    (path / MANIFEST).write_text(text[:-2] + ', "deep": ' + "[" * 200000 + "]" * 200000 + "}")
    with pytest.raises(MapError, match=r"manifest\.json: not a hierloc manifest \(JSON nested too deeply\)"):
        Map.load(path)
    (path / MANIFEST).write_text('"a string"')
    with pytest.raises(MapError, match=r"not a hierloc-map manifest \(a JSON str"):
        Map.load(path)


@pytest.mark.parametrize("target", ["../outside.npy", "/etc/hostname", "sub/points_xyz.npy", "points_descriptor.npy"])
def test_array_files_must_be_plain_names_in_the_map(saved, target, capsys):
    _, path = saved
    (path.parent / "outside.npy").write_bytes(b"x" * 100)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["arrays"]["points_xyz"]["file"] = target
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"arrays\.points_xyz\.file must be 'points_xyz\.npy'") as caught:
        Map.load(path)
    assert "size" not in str(caught.value) and "missing" not in str(caught.value)  # reveals nothing
    assert hierloc_main(["map", "verify", str(path)]) == 2
    assert "OK" not in capsys.readouterr().out


# --- integrity: checksums at load, in map info --------------------------------------------------
def test_shifted_points_with_same_size_refused_at_load(saved, capsys):
    original, path = saved
    file = path / "points_xyz.npy"
    shifted = np.array(original.points_xyz)
    shifted[::3] += 0.5  # a third of the points 0.5 m off: same size, same dtype
    with open(file, "wb") as handle:
        np.save(handle, shifted, allow_pickle=False)
    with pytest.raises(MapError, match=r"points_xyz\.npy: checksum mismatch \(corrupted\)"):
        Map.load(path)
    assert hierloc_main(["map", "info", str(path)]) == 2
    assert "checksum mismatch" in capsys.readouterr().err


def test_manifest_edit_refused_and_map_info_reports_integrity(saved, capsys):
    _, path = saved
    assert hierloc_main(["map", "info", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["integrity"] == "sha256 checked"
    text = (path / MANIFEST).read_text()
    (path / MANIFEST).write_text(text.replace('"width": 640', '"width": 641', 1))  # valid JSON, other camera
    with pytest.raises(MapError, match=r"manifest\.json: checksum mismatch \(the manifest was changed"):
        Map.load(path)
    assert Map.load(path, verify=False).cameras[0].width == 641  # the unchecked path, for tools only


def test_map_saved_before_manifest_checksums_loads_with_a_warning(saved, caplog, capsys):
    original, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    del manifest["manifest_sha256"]
    (path / MANIFEST).write_text(json.dumps(manifest))
    with caplog.at_level("WARNING", logger="hierloc"):
        loaded = Map.load(path)
    assert "manifest not checked" in loaded.integrity and "manifest not checked" in caplog.text
    assert_same(original, loaded)
    assert hierloc_main(["map", "verify", str(path)]) == 2
    assert "no manifest_sha256 (saved by an older hierloc): re-save the map" in capsys.readouterr().err
    loaded.save(path)  # re-saving adds it
    assert verify_map(path).integrity == "sha256 checked"


def test_csr_directions_cross_checked(saved):
    original, path = saved
    keyframes = np.array(original.point_obs_keyframe)
    # Swap the keyframes of two observations of different points: every index stays in range
    # and every count per point stays the same, but the two directions now disagree.
    indptr = np.asarray(original.point_obs_indptr)
    a, b = int(indptr[0]), int(indptr[1])
    other = next(
        i
        for i in range(b, len(keyframes))
        if keyframes[i] != keyframes[a]
        and keyframes[a] not in keyframes[indptr[np.searchsorted(indptr, i, "right") - 1] : indptr[np.searchsorted(indptr, i, "right")]]
    )
    keyframes[a], keyframes[other] = keyframes[other], keyframes[a]
    rewrite_array(path, "point_obs_keyframe", keyframes)
    with pytest.raises(MapError, match=r"point_obs_keyframe\.npy: the point -> keyframe observations differ"):
        Map.load(path)
    rewrite_array(path, "point_obs_keyframe", np.asarray(original.point_obs_keyframe))
    xy = np.array(original.point_obs_xy)
    xy[5] += 3.0
    rewrite_array(path, "point_obs_xy", xy)
    with pytest.raises(MapError, match=r"point_obs_xy\.npy: keypoints differ"):
        Map.load(path)


# --- map saves: refuse non-maps, unambiguous leftovers, a crash at every step ------------------
def test_save_refuses_a_directory_that_is_not_a_map(tmp_path, capsys):
    precious = tmp_path / "photos"
    precious.mkdir()
    (precious / "holiday.jpg").write_bytes(b"irreplaceable")
    with pytest.raises(MapError, match=r"photos: exists and is not a hierloc map .*refusing to replace it"):
        small_map().save(precious)
    assert (precious / "holiday.jpg").read_bytes() == b"irreplaceable"
    file = tmp_path / "notes.txt"
    file.write_text("keep")
    with pytest.raises(MapError, match="exists and is not a directory"):
        small_map().save(file)
    assert file.read_text() == "keep"
    # the CLI refuses before building (here the COLMAP model does not even exist)
    code = hierloc_main(["map", "build", "--colmap", str(tmp_path / "none"), "--images", str(tmp_path), "--out", str(precious)])
    assert code == 2 and "not a hierloc map" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "photos"]
    empty = tmp_path / "empty"
    empty.mkdir()
    small_map().save(empty)  # an empty directory is fine
    verify_map(empty)


def _stamp(n: int) -> str:
    return f"{n:020d}-{os.getpid()}"


def test_newest_old_map_is_restored_and_leftovers_cleaned(tmp_path):
    older, newer = small_map(seed=1), small_map(seed=2)
    path = tmp_path / "map"
    # Two interrupted saves left two old maps; the stamps order them, not random names.
    older.save(tmp_path / "a")
    newer.save(tmp_path / "b")
    os.rename(tmp_path / "a", tmp_path / f".map.old-{_stamp(2000)}")
    os.rename(tmp_path / "b", tmp_path / f".map.old-{_stamp(3000)}")
    (tmp_path / f".map.tmp-{_stamp(2500)}").mkdir()
    assert_same(newer, Map.load(path))
    small_map(seed=3).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]  # leftovers removed
    assert_same(small_map(seed=3), Map.load(path))
    later = map_store.next_stamp(path)
    assert later > _stamp(3000) and later.endswith(f"-{os.getpid()}")


STEPS = ["np.save", "json.dump", "fsync temp", "rename old aside", "rename new in", "fsync parent", "remove old"]


@pytest.mark.parametrize("step", STEPS)
def test_crash_at_each_save_step_loses_nothing(saved, monkeypatch, step):
    original, path = saved
    new = small_map(seed=4, num_points=12)

    class Crash(BaseException):  # a kill: not an Exception the code could handle
        pass

    def crash(*_, **__):
        raise Crash(step)

    real_rename, real_fsync_dir, real_rmtree = os.rename, map_store.fsync_dir, shutil.rmtree
    calls = {"rename": 0, "fsync": 0}
    if step == "np.save":
        monkeypatch.setattr(map_store.np, "save", crash)
    elif step == "json.dump":
        monkeypatch.setattr(map_store.json, "dump", crash)
    elif step.startswith("rename"):

        def rename(src, dst):
            calls["rename"] += 1
            if calls["rename"] == (1 if step == "rename old aside" else 2):
                raise Crash(step)
            return real_rename(src, dst)

        monkeypatch.setattr(map_store.os, "rename", rename)
    elif step.startswith("fsync"):

        def fsync_dir(p):
            calls["fsync"] += 1
            if calls["fsync"] == (1 if step == "fsync temp" else 2):
                raise Crash(step)
            return real_fsync_dir(p)

        monkeypatch.setattr(map_store, "fsync_dir", fsync_dir)
    else:

        def rmtree(p, *a, **k):
            if ".old-" in str(p):
                raise Crash(step)
            return real_rmtree(p, *a, **k)

        monkeypatch.setattr(map_store.shutil, "rmtree", rmtree)
    with pytest.raises(Crash):
        new.save(path)
    monkeypatch.undo()
    loaded = Map.load(path)  # recovers a crash between the renames
    expected = new if step in ("fsync parent", "remove old") else original
    assert_same(expected, loaded)
    small_map(seed=5).save(path)  # the next save cleans up whatever the crash left
    assert sorted(p.name for p in path.parent.iterdir()) == ["map"]
    assert_same(small_map(seed=5), Map.load(path))
