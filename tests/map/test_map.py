"""Map format v1: round trips, atomic saves, and loaders refusing every kind of bad file."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_same, rewrite_array, small_map, write_manifest

from hierloc.cli.main import main as hierloc_main
from hierloc.geometry import Camera
from hierloc.map import MANIFEST, LocalDescriptor, Map, MapError, upgrade_v1, verify_map
from hierloc.map import store as map_store


def test_round_trip_exact(saved):
    original, path = saved
    loaded = Map.load(path)
    assert_same(original, loaded)
    assert loaded.metadata["note"] == "test"
    assert isinstance(loaded.points_xyz, np.memmap)  # large arrays are memory-mapped
    assert_same(original, verify_map(path))
    assert_same(original, Map.load(path, mmap=False))


def test_csr_both_ways_agree(saved):
    _, path = saved
    m = Map.load(path)
    pairs_by_keyframe = {(k, int(p)) for k in range(m.num_keyframes) for p in m.keyframe_points(k)}
    pairs_by_point = {(int(k), p) for p in range(m.num_points) for k in m.point_keyframes(p)}
    assert pairs_by_keyframe == pairs_by_point
    assert len(pairs_by_keyframe) == m.num_observations


def test_empty_map_round_trip(tmp_path):
    empty = Map.from_observations(
        keyframe_names=["a.png", "b.png"],
        cameras=[Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))],
        keyframe_camera=np.zeros(2, dtype=np.int32),
        keyframe_world_from_camera=np.stack([np.eye(4), np.eye(4)]),
        points_xyz=np.zeros((0, 3)),
        points_descriptor=np.zeros((0, 128), dtype=np.uint8),
        obs_keyframe=np.zeros(0, dtype=np.int64),
        obs_point=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
        points_freak=np.zeros((0, 64), dtype=np.uint8),
    )
    empty.save(tmp_path / "empty")
    loaded = verify_map(tmp_path / "empty")
    assert (loaded.num_keyframes, loaded.num_points, loaded.num_observations) == (2, 0, 0)
    assert loaded.points_xyz.shape == (0, 3) and loaded.points_freak.shape == (0, 64)
    np.testing.assert_array_equal(loaded.keyframe_obs_indptr, [0, 0, 0])
    assert_same(empty, loaded)


def test_save_replaces_existing_map(saved):
    _, path = saved
    other = small_map(seed=1, num_points=12, freak=False)
    other.save(path)
    assert_same(other, Map.load(path, verify=True))
    assert sorted(p.name for p in path.parent.iterdir()) == ["map"]  # no temp or aside left


def test_crash_mid_save_keeps_old_map(saved, monkeypatch):
    original, path = saved
    real_save = np.save
    calls = {"n": 0}

    def failing_save(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError("disk full (simulated)")
        return real_save(*args, **kwargs)

    monkeypatch.setattr(map_store.np, "save", failing_save)
    with pytest.raises(OSError, match="simulated"):
        small_map(seed=2).save(path)
    monkeypatch.undo()
    assert calls["n"] == 4
    assert_same(original, Map.load(path, verify=True))
    assert sorted(p.name for p in path.parent.iterdir()) == ["map"]


def test_crash_between_renames_is_recovered(saved, monkeypatch):
    original, path = saved
    real_rename = os.rename
    calls = {"n": 0}

    def failing_rename(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:  # the old map is already aside, the new one not yet in place
            raise OSError("power cut (simulated)")
        return real_rename(src, dst)

    monkeypatch.setattr(map_store.os, "rename", failing_rename)
    with pytest.raises(OSError, match="simulated"):
        small_map(seed=3).save(path)
    monkeypatch.undo()
    assert not path.exists()
    assert_same(original, Map.load(path, verify=True))


def test_refuses_truncated_file(saved):
    _, path = saved
    file = path / "points_xyz.npy"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) - 40])
    with pytest.raises(MapError, match=r"points_xyz\.npy: size is \d+ bytes, manifest says \d+ \(truncated"):
        Map.load(path)


def test_refuses_corrupted_file_on_load(saved):
    _, path = saved
    file = path / "points_descriptor.npy"
    data = bytearray(file.read_bytes())
    data[-5] ^= 0xFF  # same size: only the checksum can tell
    file.write_bytes(bytes(data))
    Map.load(path, verify=False)  # the unchecked path (tools) sees sizes only
    with pytest.raises(MapError, match=r"points_descriptor\.npy: checksum mismatch \(corrupted\)"):
        Map.load(path)  # what replay and serve use
    with pytest.raises(MapError, match=r"points_descriptor\.npy: checksum mismatch \(corrupted\)"):
        verify_map(path)


def test_refuses_wrong_dtype(saved):
    original, path = saved
    rewrite_array(path, "points_descriptor", np.asarray(original.points_descriptor, dtype=np.float32))
    with pytest.raises(MapError, match=r"points_descriptor\.npy: dtype is float32, expected uint8"):
        Map.load(path)


def test_refuses_out_of_range_index(saved):
    original, path = saved
    bad = np.array(original.keyframe_obs_point)
    bad[3] = original.num_points
    rewrite_array(path, "keyframe_obs_point", bad)
    with pytest.raises(MapError, match=rf"keyframe_obs_point\.npy: index out of range.*valid 0\.\.{original.num_points - 1}"):
        Map.load(path)


def test_refuses_bad_camera_index(saved):
    _, path = saved
    rewrite_array(path, "keyframe_camera", np.array([0, 0, 5, 0], dtype=np.int32))
    with pytest.raises(MapError, match=r"keyframe_camera\.npy: camera index outside 0\.\.1"):
        Map.load(path)


def test_refuses_nan_coordinates(saved):
    original, path = saved
    bad = np.array(original.points_xyz)
    bad[7, 1] = np.nan
    rewrite_array(path, "points_xyz", bad)
    with pytest.raises(MapError, match=r"points_xyz\.npy: non-finite value \(NaN or inf\) at row 7"):
        Map.load(path)


def test_refuses_wrong_shape(saved):
    original, path = saved
    rewrite_array(path, "points_freak", np.asarray(original.points_freak)[:-1])
    with pytest.raises(MapError, match=r"points_freak\.npy: shape is \(29, 64\), expected \(30, 64\)"):
        Map.load(path)


def test_refuses_pickled_array(saved):
    _, path = saved
    file = path / "points_xyz.npy"
    objects = np.empty(3, dtype=object)
    with open(file, "wb") as handle:
        np.save(handle, objects, allow_pickle=True)
    rewrite_manifest_size = json.loads((path / MANIFEST).read_text())
    rewrite_manifest_size["arrays"]["points_xyz"]["bytes"] = file.stat().st_size
    rewrite_manifest_size["arrays"]["points_xyz"]["sha256"] = hashlib.sha256(file.read_bytes()).hexdigest()
    write_manifest(path, rewrite_manifest_size)
    with pytest.raises(MapError, match=r"points_xyz\.npy: not a readable \.npy array"):
        Map.load(path)


def test_refuses_missing_manifest(saved):
    _, path = saved
    (path / MANIFEST).unlink()
    with pytest.raises(MapError, match=r"manifest\.json: missing: not a hierloc map"):
        Map.load(path)


def test_refuses_missing_array_file(saved):
    _, path = saved
    (path / "point_obs_xy.npy").unlink()
    with pytest.raises(MapError, match=r"point_obs_xy\.npy: missing"):
        Map.load(path)


def test_refuses_bad_format_version(saved):
    _, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["format_version"] = 3
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(MapError, match=r"manifest\.json: format version 3, this hierloc reads versions 1, 2"):
        Map.load(path)


def test_refuses_manifest_that_is_not_json(saved):
    _, path = saved
    (path / MANIFEST).write_text("{not json")
    with pytest.raises(MapError, match=r"manifest\.json: not valid JSON"):
        Map.load(path)


def test_refuses_not_a_directory(tmp_path):
    with pytest.raises(MapError, match="no map directory here"):
        Map.load(tmp_path / "nothing")


def test_in_memory_validation_names_the_problem():
    m = small_map()
    with pytest.raises(MapError, match=r"points_freak\.npy: shape is \(3, 64\)"):
        m.with_arrays(points_freak=np.zeros((3, 64), dtype=np.uint8))
    with pytest.raises(MapError, match="unknown map array"):
        m.with_arrays(colours=np.zeros((30, 3)))


# --- per-observation descriptors and the descriptor kind (issue 8) --------------------------------
def observation_map(kind: str = "rootsift") -> Map:
    base = small_map(3, freak=False)
    rng = np.random.default_rng(5)
    descriptors = rng.integers(0, 256, (base.num_observations, 128), dtype=np.uint8)
    built = base.with_arrays(keyframe_obs_descriptor=descriptors)
    built.descriptor = LocalDescriptor(kind)
    return built


def test_observation_descriptors_round_trip(tmp_path):
    built = observation_map()
    path = built.save(tmp_path / "map")
    loaded = Map.load(path)
    np.testing.assert_array_equal(loaded.keyframe_obs_descriptor, built.keyframe_obs_descriptor)
    assert loaded.local_descriptor_kind == "rootsift" and "local_descriptor" not in loaded.metadata
    manifest = json.loads((path / MANIFEST).read_text())
    assert manifest["local_descriptor"]["kind"] == "rootsift" and manifest["local_descriptor"]["observations"] is True
    assert "local_descriptor" not in manifest["metadata"]


def test_from_observations_orders_observation_descriptors_by_keyframe():
    rng = np.random.default_rng(1)
    camera = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))
    descriptors = rng.integers(0, 256, (4, 128), dtype=np.uint8)
    built = Map.from_observations(
        ["a", "b"],
        [camera],
        np.zeros(2, np.int32),
        np.stack([np.eye(4)] * 2),
        rng.normal(size=(2, 3)),
        rng.integers(0, 256, (2, 128), dtype=np.uint8),
        obs_keyframe=np.array([1, 0, 1, 0]),
        obs_point=np.array([0, 0, 1, 1]),
        obs_xy=np.zeros((4, 2)),
        obs_descriptor=descriptors,
    )
    # keyframe-major: (kf 0, pt 0), (kf 0, pt 1), (kf 1, pt 0), (kf 1, pt 1) = inputs 1, 3, 0, 2
    np.testing.assert_array_equal(built.keyframe_obs_descriptor, descriptors[[1, 3, 0, 2]])


def as_version_1(path, local_descriptor="drop", build_features=None) -> dict:
    """Rewrite a saved map's manifest as hierloc wrote version 1: the local_descriptor record
    left out ("drop") or as given, optionally metadata.build.features."""
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["format_version"] = 1
    if local_descriptor == "drop":
        del manifest["local_descriptor"]
    else:
        manifest["local_descriptor"] = local_descriptor
    if build_features is not None:
        manifest["metadata"]["build"] = {"features": build_features}
    write_manifest(path, manifest)
    return manifest


def test_a_map_in_memory_without_a_kind_is_sift_and_says_so(saved, tmp_path):
    original, _ = saved
    plain = Map(original.keyframe_names, original.cameras, dict(original.arrays))
    path = plain.save(tmp_path / "plain")
    assert original.local_descriptor_kind == "rootsift" and Map.load(path).local_descriptor_kind == "sift"
    manifest = json.loads((path / MANIFEST).read_text())
    assert manifest["format_version"] == 2 and manifest["local_descriptor"]["kind"] == "sift"
    assert set(manifest["local_descriptor"]) == {
        "kind",
        "dim",
        "dtype",
        "selection",
        "observations",
        "descriptor_space",
        "settings",
        "scales",
    }


@pytest.mark.parametrize(
    "record, build_features, kind",
    [
        ("drop", None, "sift"),  # saved before issue 8: no record
        ({"kind": None, "dtype": "uint8", "dim": 128}, None, "sift"),  # an in-memory map without a kind
        ({"kind": None}, {"root_sift": True}, "rootsift"),  # the build recorded its features
        ({"kind": "sift", "selection": "medoid"}, None, "sift"),  # before issue 13: no descriptor_space, settings, scales
    ],
)
def test_version_1_maps_load_upgraded(saved, record, build_features, kind):
    original, path = saved
    as_version_1(path, record, build_features)
    loaded = Map.load(path)
    assert loaded.local_descriptor_kind == kind and loaded.descriptor.scales == () and loaded.descriptor.descriptor_space is None
    assert "format version 1, upgraded in memory" in loaded.integrity
    np.testing.assert_array_equal(loaded.points_xyz, original.points_xyz)
    # what `hierloc map upgrade` does: the same map, written as version 2
    assert hierloc_main(["map", "upgrade", str(path)]) == 0
    manifest = json.loads((path / MANIFEST).read_text())
    assert manifest["format_version"] == 2 and manifest["local_descriptor"]["kind"] == kind
    again = Map.load(path, strict=True)
    assert again.integrity == "sha256 checked" and again.local_descriptor_kind == kind


def test_upgrade_v1_does_not_change_its_input_and_keeps_a_wrong_dim_for_the_check():
    v1 = {"format_version": 1, "local_descriptor": {"kind": "xfeat", "dim": 128}, "arrays": {}}
    v2 = upgrade_v1(v1)
    assert v1["format_version"] == 1 and v1["local_descriptor"] == {"kind": "xfeat", "dim": 128}
    assert v2["format_version"] == 2 and v2["local_descriptor"]["dim"] == 128  # refused by the load's check
    with pytest.raises(MapError, match=r"local_descriptor dim 128 is not that of xfeat descriptors \(64\)"):
        LocalDescriptor.from_manifest(v2["local_descriptor"], Path("m/manifest.json"))


def test_version_2_refuses_a_record_without_a_kind_or_a_field(saved):
    _, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["local_descriptor"]["kind"] = None
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"manifest\.json: local_descriptor kind None is not one of"):
        Map.load(path)
    del manifest["local_descriptor"]["scales"]
    manifest["local_descriptor"]["kind"] = "sift"
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"local_descriptor lacks scales"):
        Map.load(path)


def test_refuses_observation_descriptors_of_wrong_shape_or_dtype(tmp_path):
    built = observation_map()
    path = built.save(tmp_path / "map")
    descriptors = np.asarray(built.keyframe_obs_descriptor)
    rewrite_array(path, "keyframe_obs_descriptor", descriptors[:-1])
    with pytest.raises(MapError, match=rf"keyframe_obs_descriptor\.npy: shape is \({built.num_observations - 1}, 128\)"):
        Map.load(path)
    rewrite_array(path, "keyframe_obs_descriptor", descriptors.astype(np.int16))
    with pytest.raises(MapError, match=r"keyframe_obs_descriptor\.npy: dtype is int16, expected uint8"):
        Map.load(path)


def test_refuses_unknown_descriptor_kind(tmp_path):
    path = observation_map().save(tmp_path / "map")
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["local_descriptor"]["kind"] = "surf"
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"manifest\.json: local_descriptor kind 'surf'"):
        Map.load(path)
