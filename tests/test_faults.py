"""Issue 10: bad input, faults and attacks end cleanly (exit status, the file and the problem
named), lose nothing, and never pass as success. One test (or more) per item of the issue."""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import struct
import time
import zlib

import cv2
import numpy as np
import pytest
from helpers import assert_same, drop_folder_service, rewrite_array, small_map, write_manifest

from hierloc import images as images_module
from hierloc import service as service_module
from hierloc import sources as sources_module
from hierloc.cli import main as hierloc_main
from hierloc.config import MAX_MESSAGE_CHARS, Profile, ProfileError, load_profile
from hierloc.features import SiftExtractor
from hierloc.geometry import Camera
from hierloc.images import image_size_from_header, read_image
from hierloc.map import MANIFEST, Map, MapError, verify_map
from hierloc.map import store as map_store
from hierloc.metrics import build_report
from hierloc.outputs import repair_torn_tail
from hierloc.replay import query_path
from hierloc.systemd import ServiceError

CAMERA = "PINHOLE 64 48 50 50 32 24"


def texture(seed=0, size=(48, 64)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, size, dtype=np.uint8), (3, 3), 0)


def write_png(path, image=None) -> None:
    ok, data = cv2.imencode(".png", texture() if image is None else image)
    assert ok
    with open(path, "wb") as handle:  # bytes paths too: never hand a path to OpenCV
        handle.write(data.tobytes())


# --- images: non-UTF-8 names, huge headers, sizes from headers ---------------------------------
def test_read_image_non_utf8_name_does_not_crash(tmp_path):
    path = os.path.join(os.fsencode(tmp_path), b"x\xff.png")
    write_png(path)
    name = os.fsdecode(path)  # what os.listdir gives: a str with a surrogate (cv2.imread segfaults)
    image = read_image(name)
    assert image.shape == (48, 64) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, texture())


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".pgm", ".ppm", ".tif", ".webp"])
def test_image_size_from_header_exact(ext):
    image = texture(size=(37, 53))
    if ext == ".ppm":
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    ok, data = cv2.imencode(ext, image)
    assert ok
    assert image_size_from_header(data.tobytes()) == (53, 37)
    if ext == ".webp":  # lossless too
        lossless = cv2.imencode(ext, image, [cv2.IMWRITE_WEBP_QUALITY, 101])[1].tobytes()
        assert lossless[12:16] == b"VP8L" and image_size_from_header(lossless) == (53, 37)
    assert image_size_from_header(b"") is None and image_size_from_header(b"GIF89a....") is None


def _png_claiming(width: int, height: int) -> bytes:
    _, data = cv2.imencode(".png", texture())
    data = bytearray(data.tobytes())
    ihdr = bytes(data[12:16]) + struct.pack(">II", width, height) + bytes(data[24:29])
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(ihdr))
    return bytes(data)


def test_huge_png_refused_from_its_header(tmp_path, monkeypatch):
    path = tmp_path / "bomb.png"
    path.write_bytes(_png_claiming(30000, 30000))

    def never(*_):
        raise AssertionError("decoded an image the header already refused")

    monkeypatch.setattr(images_module.cv2, "imdecode", never)
    with pytest.raises(ValueError, match=r"bomb\.png: image is 30000x30000 pixels, more than features\.max_image_pixels"):
        read_image(path)
    assert load_profile("default").features.max_image_pixels == 1 << 24
    with pytest.raises(ValueError, match="more than features.max_image_pixels"):
        read_image(tmp_path / "bomb.png", max_pixels=100)


@pytest.mark.parametrize(
    "content, problem",
    [(None, "file not found"), (b"", "empty file"), ("truncated", "truncated or not an image"), (b"hello", "not a PNG, JPEG")],
)
def test_read_image_names_file_and_problem(tmp_path, content, problem):
    path = tmp_path / "frame.png"
    if content == "truncated":
        content = cv2.imencode(".png", texture())[1].tobytes()[:60]  # the header survives, not the data
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"frame\.png: cannot read image \({problem}"):
        read_image(path)


# --- cameras: negative focal, aspect mismatch; recall on the full pose -------------------------
def test_negative_or_zero_focal_refused():
    for params in ((-500.0, 500.0, 320.0, 240.0), (500.0, 0.0, 320.0, 240.0)):
        with pytest.raises(ValueError, match="focal length must be > 0"):
            Camera("PINHOLE", 640, 480, params)
    with pytest.raises(ValueError, match="focal length must be > 0"):
        Camera.from_string("SIMPLE_RADIAL 640 480 -500 320 240 0.1")
    with pytest.raises(ValueError, match="camera size"):
        Camera("PINHOLE", 10**9, 480, (500.0, 500.0, 320.0, 240.0))


def test_negative_focal_in_manifest_refused(saved):
    _, path = saved
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["cameras"][0]["params"][0] = -500.0
    write_manifest(path, manifest)
    with pytest.raises(MapError, match=r"manifest\.json: bad camera.*focal length must be > 0"):
        Map.load(path)


def test_negative_focal_in_query_list_is_a_clear_error(saved, tmp_path, capsys):
    _, path = saved
    (tmp_path / "images").mkdir()
    write_png(tmp_path / "images" / "q.png")
    (tmp_path / "queries.txt").write_text("q.png PINHOLE 64 48 -50 50 32 24\n")
    code = hierloc_main(
        [
            "replay",
            "--map",
            str(path),
            "--images",
            str(tmp_path / "images"),
            "--prior",
            "all",
            "--queries",
            str(tmp_path / "queries.txt"),
            "--out",
            str(tmp_path / "p.jsonl"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "queries.txt:1" in err and "focal length must be > 0" in err


def test_camera_with_another_aspect_refused():
    extractor = SiftExtractor()
    camera = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    with pytest.raises(ValueError, match="frame is 480x480, the intrinsics are for 640x480: the aspect ratios differ"):
        extractor(texture(size=(480, 480)), camera)
    assert extractor(texture(size=(240, 320)), camera).camera.width == 320  # same aspect: scaled


def test_report_recall_on_position_and_rotation():
    records = [
        {"name": "good", "success": True, "position_error_m": 0.004, "rotation_error_deg": 0.3},
        {"name": "flipped", "success": True, "position_error_m": 0.004, "rotation_error_deg": 179.0},
        {"name": "lost", "success": False, "position_error_m": None, "rotation_error_deg": None},
    ]
    report = build_report(records, with_ground_truth=True)
    assert report["recall"]["0.01m"] == pytest.approx(2 / 3)  # the paper's: position only
    assert report["recall_pose"]["0.01m,1.0deg"] == pytest.approx(1 / 3)
    assert report["recall_pose"]["1.0m,10.0deg"] == pytest.approx(1 / 3)


# --- profiles: ranges, finite, base, cycles, aliases, foreign contents, message size ---------
def _profile(tmp_path, text: str, name: str = "p.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, key",
    [
        ("features:\n  max_keypoints: 1000000000000\n", "features.max_keypoints must be in"),
        ("profiler:\n  window: 10000000000000\n", "profiler.window must be in"),
        ("pose:\n  reprojection_error_px: .inf\n", "pose.reprojection_error_px: expected a finite number"),
        ("pose:\n  iterations: 100000000000000000000\n", "pose.iterations must be in"),
        ("matching:\n  epsilon: 1.0e+20\n", "matching.epsilon must be in"),
        ("matching:\n  max_place_points: -1\n", "matching.max_place_points must be in"),
        ("features:\n  resize_max: -5\n", "features.resize_max must be in"),
        ("governor:\n  frame_budget_ms: .nan\n", "governor.frame_budget_ms: expected a finite number"),
        ("features:\n  max_image_pixels: 0\n", "features.max_image_pixels must be in"),
    ],
)
def test_profile_numbers_out_of_range_refused(tmp_path, text, key):
    path = _profile(tmp_path, text)
    with pytest.raises(ProfileError, match=rf"p\.yaml: {key}"):
        load_profile(path)


def test_every_numeric_profile_field_has_a_range():
    import dataclasses

    for section in dataclasses.fields(Profile):
        cls = section.default_factory if section.default_factory is not dataclasses.MISSING else None
        if cls is None or not dataclasses.is_dataclass(cls):
            continue
        for f in dataclasses.fields(cls):
            value = getattr(cls(), f.name)
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            if numeric or "int" in str(f.type) or "float" in str(f.type):
                assert "range" in f.metadata, f"{section.name}.{f.name} has no range"
                low, high = f.metadata["range"]
                assert np.isfinite(low) and np.isfinite(high)


def test_profile_base_cycles_refused(tmp_path, capsys):
    own = _profile(tmp_path, "base: p.yaml\n")
    with pytest.raises(ProfileError, match=r"p\.yaml: base profiles form a cycle"):
        load_profile(own)
    _profile(tmp_path, "base: b.yaml\nmatching:\n  epsilon: 1.0\n", "a.yaml")
    _profile(tmp_path, "base: a.yaml\n", "b.yaml")
    with pytest.raises(ProfileError, match=r"form a cycle \(.*a\.yaml -> .*b\.yaml -> .*a\.yaml\)"):
        load_profile(tmp_path / "a.yaml")
    code = hierloc_main(
        ["replay", "--map", "m", "--images", str(tmp_path), "--camera", CAMERA, "--profile", str(own), "--out", str(tmp_path / "o.jsonl")]
    )
    assert code == 2 and "cycle" in capsys.readouterr().err
    chained = _profile(tmp_path, "base: fast\nmatching:\n  ratio: 0.7\n", "c.yaml")
    profile = load_profile(chained)  # a shipped base still works, and inherits
    assert profile.matching.ratio == 0.7 and profile.matching.epsilon == 9.0


def test_profile_base_must_be_shipped_or_yaml_and_never_dumps_it(tmp_path):
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$SECRETHASH:19000:0:99999:7:::\nSECRETUSER: 1\n")
    path = _profile(tmp_path, f"base: {secret}\n")
    with pytest.raises(ProfileError, match="name a shipped profile") as caught:
        load_profile(path)
    assert "SECRET" not in str(caught.value)
    with pytest.raises(ProfileError, match="name a shipped profile"):
        load_profile(str(secret))  # --profile itself: a shipped name or a .yaml file
    foreign = tmp_path / "foreign.yaml"
    foreign.write_text("password: " + "SECRETVALUE" * 100 + "\n")
    with pytest.raises(ProfileError, match=r"unknown key\(s\) 'password'") as caught:
        load_profile(_profile(tmp_path, "base: foreign.yaml\n", "q.yaml"))
    assert "SECRETVALUE" not in str(caught.value)
    foreign.write_text("features:\n  max_keypoints: " + "SECRETVALUE" * 1000 + "\n")
    with pytest.raises(ProfileError, match="max_keypoints: expected an integer, got a string of 11000 characters") as caught:
        load_profile(foreign)
    assert "SECRETVALUE" not in str(caught.value) and len(str(caught.value)) < 300


def test_yaml_alias_bomb_refused_fast_with_a_short_message(tmp_path):
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        lines.append(f"{chr(97 + i)}: &{chr(97 + i)} [{','.join(['*' + chr(96 + i)] * 9)}]")
    path = _profile(tmp_path, "\n".join(lines) + "\n")
    started = time.perf_counter()
    with pytest.raises(ProfileError, match=r"p\.yaml: line 1: YAML anchors and aliases") as caught:
        load_profile(path)
    assert time.perf_counter() - started < 5.0  # expanded, this would take tens of seconds
    assert len(str(caught.value)) <= MAX_MESSAGE_CHARS
    huge = _profile(tmp_path, "matching:\n  " + "\n  ".join(f"k{i}: {i}" for i in range(2000)) + "\n", "huge.yaml")
    with pytest.raises(ProfileError) as caught:
        load_profile(huge)
    assert len(str(caught.value)) <= MAX_MESSAGE_CHARS and "and 1995 more" in str(caught.value)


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


# --- replay: bad queries are recorded and the run goes on; names stay inside --images -------
def test_replay_records_bad_images_and_goes_on(saved, tmp_path, capsys):
    _, path = saved
    images = tmp_path / "images"
    images.mkdir()
    write_png(images / "a_good.png")
    (images / "b_empty.png").write_bytes(b"")
    (images / "c_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    write_png(os.path.join(os.fsencode(images), b"d_x\xff.png"))
    out, report = tmp_path / "poses.jsonl", tmp_path / "report.json"
    args = [
        "replay",
        "--map",
        str(path),
        "--images",
        str(images),
        "--camera",
        CAMERA,
        "--prior",
        "all",
        "--out",
        str(out),
        "--report",
        str(report),
    ]
    assert hierloc_main(args) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["name"][:2] for r in records] == ["a_", "b_", "c_", "d_"]
    reasons = {r["name"][:2]: r["reason"] for r in records}
    assert "b_empty.png: cannot read image (empty file)" in reasons["b_"]
    assert "c_corrupt.png: cannot read image" in reasons["c_"]
    assert not reasons["d_"].startswith("bad input")  # the non-UTF-8 name was read and localized
    assert records[3]["num_keypoints"] > 0
    assert json.loads(report.read_text())["queries"] == 4 and not records[1]["success"]
    (images / "b_empty.png").unlink()
    write_png(images / "e_new.png")
    assert hierloc_main([*args, "--resume"]) == 0  # resume goes past the bad ones too
    assert len(out.read_text().splitlines()) == 5


def test_replay_refuses_query_names_outside_images(saved, tmp_path):
    _, path = saved
    images = tmp_path / "images"
    images.mkdir()
    write_png(images / "q.png")
    write_png(tmp_path / "outside.png")
    (tmp_path / "queries.txt").write_text(
        f"q.png {CAMERA}\n../outside.png {CAMERA}\n{tmp_path / 'outside.png'} {CAMERA}\nmissing.png {CAMERA}\n"
    )
    out = tmp_path / "poses.jsonl"
    assert (
        hierloc_main(
            [
                "replay",
                "--map",
                str(path),
                "--images",
                str(images),
                "--prior",
                "all",
                "--queries",
                str(tmp_path / "queries.txt"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 4 and [r["success"] for r in records[1:]] == [False] * 3
    assert "not a relative path inside --images" in records[1]["reason"]
    assert "not a relative path inside --images" in records[2]["reason"]
    # never read: no localizer diagnosis (schema 1: present when the frame reached the localizer)
    assert "num_keypoints" not in records[1] and "num_keypoints" not in records[2]
    assert "missing.png: cannot read image (file not found)" in records[3]["reason"]
    with pytest.raises(ValueError, match="not a relative path inside --images"):
        query_path(images, "a\0b.png")
    assert query_path(images, "sub/q.png") == images / "sub" / "q.png"


# --- the service: durable, degrading, single instance, refusing a map that cannot work --------
class _Ok:
    success = True

    def to_dict(self):
        return {"success": True, "reason": ""}


class _Localizer:
    profile = load_profile("default")

    def __init__(self, on_frame=None):
        self.on_frame = on_frame
        self.calls = 0

    def localize(self, image, camera):
        self.calls += 1
        if self.on_frame:
            self.on_frame(self.calls)
        return _Ok()


def _service(tmp_path, localizer=None, **kwargs):
    watch = tmp_path / "in"
    watch.mkdir(exist_ok=True)
    return drop_folder_service(localizer or _Localizer(), None, watch, tmp_path / "poses.jsonl", **kwargs), watch


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_service_non_utf8_frame_is_processed(tmp_path):
    service, watch = _service(tmp_path)
    write_png(os.path.join(os.fsencode(watch), b"x\xff.png"))
    service.run(idle_exit_s=0.05)
    assert [r["success"] for r in _lines(tmp_path / "poses.jsonl")] == [True]
    assert os.listdir(os.fsencode(watch / "done")) == [b"x\xff.png"]


def test_service_repairs_a_torn_tail(tmp_path):
    out = tmp_path / "poses.jsonl"
    out.write_text('{"name": "old.png", "success": true}\n{"name": "torn.png", "succ')
    assert repair_torn_tail(out) == {"name": "old.png", "success": True}
    assert out.read_text() == '{"name": "old.png", "success": true}\n'
    out.write_text('{"name": "torn.png", "succ')  # no complete line at all
    service, watch = _service(tmp_path)
    write_png(watch / "torn.png")  # its record was torn: it was never retired, so it is redone
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(out)] == ["torn.png"]


def test_service_persists_before_retiring_and_waits_out_a_full_disk(tmp_path, monkeypatch):
    service, watch = _service(tmp_path)
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    real_fsync = os.fsync
    state = {"full": True}

    def fsync(fd):
        if state["full"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(service_module.os, "fsync", fsync)
    assert service.process(watch / "a.png") is None
    assert (watch / "a.png").exists()  # not retired: its result is not on disk
    assert (tmp_path / "poses.jsonl").read_bytes() == b""  # the failed append was cut back
    state["full"] = False
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]
    assert (watch / "done" / "a.png").exists() and service.io_errors == 1


def test_service_moves_across_filesystems_and_survives_vanished_frames(tmp_path, monkeypatch):
    real_replace = os.replace

    def replace(src, dst):
        if "done" in str(dst) and not os.path.basename(dst).startswith("."):
            if os.path.basename(src).endswith(".part"):
                return real_replace(src, dst)
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_replace(src, dst)

    monkeypatch.setattr(service_module.os, "replace", replace)
    watch = tmp_path / "in"

    def vanish(call):
        if call == 2:
            (watch / "b.png").unlink()  # the camera side deleted it while it was localized

    service, watch = _service(tmp_path, _Localizer(vanish), done=tmp_path / "elsewhere" / "done")
    for i, name in enumerate(["a.png", "b.png", "c.png"]):
        write_png(watch / name)
        os.utime(watch / name, ns=(i + 1, i + 1))
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png", "b.png", "c.png"]
    assert sorted(os.listdir(tmp_path / "elsewhere" / "done")) == ["a.png", "c.png"]
    assert read_image(tmp_path / "elsewhere" / "done" / "a.png").shape == (48, 64)
    assert sorted(p.name for p in watch.iterdir() if p.is_file() and not p.name.startswith(".")) == []


def test_service_full_done_disk_across_filesystems_leaves_no_partial_copy(tmp_path, monkeypatch):
    def replace(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    def copyfile(src, dst):
        with open(dst, "wb") as handle:
            handle.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(service_module.os, "replace", replace)
    monkeypatch.setattr(sources_module.shutil, "copyfile", copyfile)
    service, watch = _service(tmp_path, done=tmp_path / "other" / "done")
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]
    assert (watch / "a.png").exists()  # kept: neither moved nor lost
    assert os.listdir(tmp_path / "other" / "done") == []  # no ".a.png.part" left


def test_service_unmovable_frame_is_not_redone(tmp_path, monkeypatch):
    def replace(src, dst):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(service_module.os, "replace", replace)
    service, watch = _service(tmp_path)
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]  # once, not in a loop
    assert (watch / "a.png").exists() and service.io_errors == 1


def test_service_restart_between_write_and_retire_adds_no_duplicate(tmp_path):
    out = tmp_path / "poses.jsonl"
    out.write_text('{"name": "a.png", "success": true}\n')
    service, watch = _service(tmp_path)
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(out)] == ["a.png"] and (watch / "done" / "a.png").exists()


def test_second_service_instance_refuses_to_start(tmp_path):
    first, watch = _service(tmp_path)
    with pytest.raises(ServiceError, match="another hierloc serve is running"):
        drop_folder_service(_Localizer(), None, watch, tmp_path / "other.jsonl")
    with pytest.raises(ServiceError, match="another hierloc serve is running"):
        drop_folder_service(_Localizer(), None, tmp_path / "in2", tmp_path / "poses.jsonl")
    first.close()
    drop_folder_service(_Localizer(), None, watch, tmp_path / "poses.jsonl").close()  # free again


def test_serve_refuses_a_map_whose_retrieval_does_not_fit_before_ready(saved, tmp_path, monkeypatch, capsys):
    _, path = saved  # descriptors of dim 16 from no known model: the shipped student cannot use them
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    address = str(tmp_path / "notify.sock")
    receiver.bind(address)
    receiver.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    code = hierloc_main(
        [
            "serve",
            "--map",
            str(path),
            "--camera",
            CAMERA,
            "--watch",
            str(tmp_path / "in"),
            "--out",
            str(tmp_path / "poses.jsonl"),
            "--prior",
            "retrieval",
            "--max-frames",
            "1",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "prior 'retrieval' cannot run on this map" in err and "dimension 16" in err, err
    with pytest.raises(BlockingIOError):
        receiver.recv(100)  # no READY was sent
    receiver.close()
