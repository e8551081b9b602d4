"""Structure from motion (issue 21): ``hierloc map build --images DIR --sfm`` on herzjesu's map
images without their poses, aligned afterwards to the known ones; the error cases.

One SfM map is built per session (herzjesu's first 10 map images: 10 neighbouring views of
templering's ring split into two models, so the facade it is; 12-21 s here), and one known-pose
map of the same images to compare the queries with."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from hierloc.build.sfm import SfmError, SfmOptions, align_similarity, list_images, read_positions, select_pairs, umeyama

try:
    import pycolmap  # noqa: F401

    HAVE_PYCOLMAP = True
except ImportError:
    HAVE_PYCOLMAP = False

needs_pycolmap = pytest.mark.skipif(not HAVE_PYCOLMAP, reason="pycolmap (the [sfm] extra, x86_64 only) is not installed")

CAMERA = "PINHOLE 1024 683 919.826667 921.836562 507.063333 335.93395"  # herzjesu's, as its map/cameras.txt
MAP_IMAGES = [f"P25/{n:04d}.jpg" for n in range(10)]
QUERIES = ["P8/0000.jpg", "P8/0002.jpg", "P8/0004.jpg", "P8/0006.jpg"]
BROKEN = "P25/0010.jpg"


@pytest.fixture(scope="session")
def sfm_images(dataset, tmp_path_factory) -> Path:
    """A folder of links to 10 herzjesu map images, and one corrupt file (skipped and listed)."""
    root = dataset("herzjesu")
    folder = tmp_path_factory.mktemp("sfm_images")
    (folder / "P25").mkdir()
    for name in MAP_IMAGES:
        (folder / name).symlink_to((root / "images" / name).resolve())
    (folder / BROKEN).write_bytes(b"\xff\xd8\xff\xe0" + b"not an image" * 10)
    return folder


@pytest.fixture(scope="session")
def sfm_build(dataset, sfm_images, tmp_path_factory):
    """The SfM map of :func:`sfm_images`, aligned to herzjesu's known poses; saved."""
    if not HAVE_PYCOLMAP:
        pytest.skip("pycolmap (the [sfm] extra, x86_64 only) is not installed")
    from hierloc.build.sfm import build_sfm_maps
    from hierloc.config import load_profile
    from hierloc.geometry import Camera

    out = tmp_path_factory.mktemp("sfm_map") / "herzjesu"
    options = SfmOptions(camera=Camera.from_string(CAMERA), align=str(dataset("herzjesu") / "map"), progress=False)
    (model,) = build_sfm_maps(sfm_images, load_profile("default"), options, out=out)
    model.map.save(out)
    return out, model


@pytest.fixture(scope="session")
def known_map(dataset):
    """The known-pose map of the same 10 images (hierloc.build.builder)."""
    from hierloc.build.builder import build_map
    from hierloc.config import load_profile
    from hierloc.formats.colmap import read_model
    from hierloc.map import Keyframe

    root = dataset("herzjesu")
    model = read_model(root / "map")
    images = [Keyframe(i.name, root / "images" / i.name, model.cameras[i.camera_id], i.world_from_camera) for i in model.images.values()]
    # no keyframe descriptors and no FREAK: the queries are matched against every keyframe (prior "all")
    config = replace(load_profile("default").build, freak=False)
    built, _ = build_map([kf for kf in images if kf.name in MAP_IMAGES], progress=False, retrieval=False, config=config)
    return built


def _known_centres(dataset) -> dict:
    return read_positions(dataset("herzjesu") / "map", [])


# --- the SfM map ---------------------------------------------------------------------------------
@needs_pycolmap
@pytest.mark.slow
def test_sfm_registers_the_images_and_lists_the_unreadable_one(sfm_build):
    from hierloc.map import Map

    out, model = sfm_build
    report = Map.load(out).metadata["sfm"]
    assert report["images"] == 11 and report["readable"] == 10
    assert [u["name"] for u in report["unreadable"]] == [BROKEN]
    assert report["registered"] == 10 and report["unregistered"] == [], report
    assert report["sfm_points"] > 500 and report["sfm_mean_track_length"] > 2.5
    assert 0 < report["sfm_mean_reprojection_error_px"] < 1.0
    assert set(report["stage_s"]) >= {"features_s", "matching_s", "verification_s", "mapping_s"}
    assert model.map.num_keyframes == 10 and model.map.num_points > 500


@needs_pycolmap
@pytest.mark.slow
def test_aligned_keyframe_centres_agree_with_the_known_poses(sfm_build, dataset):
    from hierloc.map import Map

    out, _ = sfm_build
    built = Map.load(out)
    assert built.units == "metres"
    alignment = built.metadata["sfm"]["alignment"]
    assert alignment["matched"] == 10 and alignment["inliers"] >= 9
    assert np.asarray(alignment["target_from_sfm"]).shape == (4, 4) and alignment["scale"] > 0
    known = _known_centres(dataset)
    errors = [np.linalg.norm(built.keyframe_world_from_camera[k, :3, 3] - known[n]) for k, n in enumerate(built.keyframe_names)]
    # measured here: 6.0 mm median, 11 mm at most (the cameras stand ~10 m from the facade)
    assert np.median(errors) < 0.02, errors
    assert abs(np.median(errors) - alignment["residual_median"]) < 1e-6 + 0.5 * alignment["residual_median"]


@needs_pycolmap
@pytest.mark.slow
def test_queries_localize_against_the_sfm_map_as_against_the_known_pose_map(sfm_build, known_map, dataset):
    from hierloc.config import load_profile
    from hierloc.formats.queries import load_dataset_queries, load_queries_gt
    from hierloc.geometry import pose_error
    from hierloc.images import read_image
    from hierloc.localize.localizer import Localizer
    from hierloc.map import Map

    root = dataset("herzjesu")
    cameras = dict(load_dataset_queries(root))
    truth = load_queries_gt(root / "queries_gt.txt")
    profile = load_profile("default").replace(localizer={"prior": "all"})  # 10 keyframes: every one
    errors = {}
    for label, built in (("sfm", Map.load(sfm_build[0])), ("known", known_map)):
        localizer = Localizer(built, profile)
        errors[label] = []
        for name in QUERIES:
            result = localizer.localize(read_image(root / "images" / name), cameras[name])
            errors[label].append(pose_error(result.world_from_camera, truth[name])[0] if result.success else np.inf)
    sfm, known = np.array(errors["sfm"]), np.array(errors["known"])
    assert np.isfinite(sfm).all(), errors
    # herzjesu's tightest threshold (docs/RESULTS.md: 5 / 10 / 25 cm); measured: all within 1 cm
    assert (sfm <= 0.05).sum() >= (known <= 0.05).sum(), errors
    assert np.median(sfm) < 0.03, errors


@needs_pycolmap
@pytest.mark.slow
def test_resume_without_align_reuses_the_database_and_says_units_are_arbitrary(sfm_build, sfm_images, run_hierloc, tmp_path):
    from hierloc.build.sfm import default_work_dir
    from hierloc.map import Map

    out, _ = sfm_build
    work = default_work_dir(out)
    target = tmp_path / "unaligned"
    args = ["map", "build", "--sfm", "--images", sfm_images, "--camera", CAMERA, "--out", target, "--work", work, "--resume"]
    status, stdout, _ = run_hierloc(*args, "--no-retrieval")
    assert status == 0, stdout
    assert "registered: 10/11" in stdout and f"unreadable (skipped): {BROKEN}" in stdout
    assert "units: arbitrary" in stdout
    built = Map.load(target)
    assert built.units == "arbitrary" and "alignment" not in built.metadata["sfm"]
    stages = built.metadata["sfm"]["stage_s"]
    # resumed: features from WORK/features, matches from the database, models from WORK/sparse
    assert stages["verification_s"] < 1.0 and stages["mapping_s"] < 1.0, stages
    status, stdout, err = run_hierloc("map", "info", target)
    info = json.loads(stdout)
    assert status == 0 and info["units"] == "arbitrary"
    assert info["sfm"]["registered"] == 10 and info["sfm"]["unreadable"] == [BROKEN] and info["sfm"]["unregistered"] == []
    assert "distances are unscaled" in err


@needs_pycolmap
def test_resume_refuses_a_work_folder_of_other_images(sfm_build, dataset, tmp_path, run_hierloc):
    from hierloc.build.sfm import default_work_dir

    out, _ = sfm_build
    args = ["map", "build", "--sfm", "--images", dataset("herzjesu") / "images", "--max-images", "5", "--out", tmp_path / "m"]
    status, _, err = run_hierloc(*args, "--work", default_work_dir(out), "--resume")
    assert status == 2
    assert "--resume" in err and "other images" in err


@needs_pycolmap
@pytest.mark.slow
def test_several_models_the_largest_first_and_all_models_writes_each(dataset, tmp_path, run_hierloc):
    """8 views of templering's ring (every other one from templeR0006 to templeR0020) fall into two
    models here (a weak link between templeR0012 and templeR0014)."""
    from hierloc.map import Map

    folder = tmp_path / "ring"
    folder.mkdir()
    names = [f"templeR{n:04d}.png" for n in range(6, 21, 2)]
    for name in names:
        (folder / name).symlink_to((dataset("templering") / "images" / name).resolve())
    templering = "PINHOLE 640 480 1520.4 1525.9 302.82 247.37"
    out = tmp_path / "ring_map"
    args = ["map", "build", "--sfm", "--images", folder, "--camera", templering, "--out", out, "--no-retrieval", "--all-models"]
    status, stdout, err = run_hierloc(*args)
    assert status == 0, err
    first = Map.load(out).metadata["sfm"]
    assert first["models"] >= 2, first
    assert "(not this map)" in stdout and "the mapper made" in err
    written = [Map.load(out if k == 0 else tmp_path / f"ring_map-{k}").metadata["sfm"] for k in range(first["models"])]
    sizes = [report["registered"] for report in written]
    assert sizes == sorted(sizes, reverse=True) and sum(sizes) <= len(names)
    # each map names the other models' images (COLMAP's models may share a few images)
    for report in written:
        assert len(report["other_models"]) == first["models"] - 1
        assert all(other["images"] for other in report["other_models"])
        assert len(report["unregistered"]) == len(names) - report["registered"]
    status, stdout, err = run_hierloc("map", "info", out)
    assert status == 0 and json.loads(stdout)["sfm"]["unregistered"] == first["unregistered"]
    assert "did not register" in err and first["unregistered"][0] in err


# --- error cases ---------------------------------------------------------------------------------
def test_too_few_images_is_refused(dataset, tmp_path, run_hierloc):
    folder = tmp_path / "two"
    folder.mkdir()
    for name in MAP_IMAGES[:2]:
        (folder / Path(name).name).symlink_to((dataset("herzjesu") / "images" / name).resolve())
    with pytest.raises(SfmError, match="2 image.*at least 3"):
        list_images(folder)
    status, _, err = run_hierloc("map", "build", "--sfm", "--images", folder, "--out", tmp_path / "m")
    assert status == 2 and ("at least 3" in err if HAVE_PYCOLMAP else "[sfm]" in err)
    assert not (tmp_path / "m").exists()


def test_max_images_takes_evenly_spaced_images(tmp_path):
    for n in range(10):
        (tmp_path / f"{n:02d}.png").write_bytes(b"")
    assert list_images(tmp_path, max_images=4) == ["00.png", "03.png", "06.png", "09.png"]
    assert len(list_images(tmp_path)) == 10
    with pytest.raises(SfmError, match="--max-images 2"):
        list_images(tmp_path, max_images=2)


@needs_pycolmap
def test_unreadable_images_below_the_minimum_are_named(tmp_path):
    from hierloc.build.sfm import build_sfm_maps

    for n in range(3):
        (tmp_path / f"broken{n}.jpg").write_bytes(b"\xff\xd8 truncated")
    with pytest.raises(SfmError, match=r"0 readable image\(s\) of 3.*broken0.jpg"):
        build_sfm_maps(tmp_path, options=SfmOptions(work_dir=str(tmp_path / "work"), progress=False))


@needs_pycolmap
def test_images_without_overlap_register_nothing(tmp_path):
    """Noise images: features and chance matches, no verified geometry, no model."""
    from hierloc.build.sfm import build_sfm_maps

    rng = np.random.default_rng(0)
    folder = tmp_path / "noise"
    folder.mkdir()
    for n in range(4):
        image = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(folder / f"{n}.png"), image)
    with pytest.raises(SfmError, match="nothing registered.*do the images overlap"):
        build_sfm_maps(folder, options=SfmOptions(work_dir=str(tmp_path / "work"), retrieval=False, progress=False))


def test_without_pycolmap_the_message_names_the_extra(monkeypatch, tmp_path, run_hierloc):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now raises ImportError
    for n in range(3):
        (tmp_path / f"{n}.png").write_bytes(b"")
    status, _, err = run_hierloc("map", "build", "--sfm", "--images", tmp_path, "--out", tmp_path / "m")
    assert status == 2
    assert "[sfm]" in err and "pip install" in err


def test_conflicting_camera_options_are_refused(tmp_path, run_hierloc):
    status, _, err = run_hierloc(
        "map", "build", "--sfm", "--images", tmp_path, "--camera", CAMERA, "--single-camera", "--out", tmp_path / "m"
    )
    assert status == 2 and "--single-camera" in err
    status, _, err = run_hierloc("map", "build", "--images", tmp_path, "--out", tmp_path / "m")
    assert status == 2 and "--sfm" in err


# --- pairs and alignment (no pycolmap needed) ------------------------------------------------------
def test_pairs_exhaustive_below_the_limit_retrieval_and_sequential_above():
    options = SfmOptions(exhaustive_max=5, retrieval_pairs=2, sequential=0)
    assert len(select_pairs(5, options)) == 10
    # descriptors along an arc: each image's two nearest are its neighbours (the ends: the next two)
    descriptors = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 1.5, 8)])
    chain = [[i, i + 1] for i in range(7)]
    assert select_pairs(8, options, descriptors).tolist() == sorted(chain + [[0, 2], [5, 7]])
    options.sequential = 3
    assert [3, 6] in select_pairs(8, options, descriptors).tolist()


def test_alignment_recovers_a_similarity_despite_outliers():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(30, 3))
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    target = 3.0 * source @ R.T + np.array([10.0, -2.0, 5.0]) + rng.normal(scale=0.01, size=(30, 3))
    target[:5] += rng.normal(scale=5.0, size=(5, 3))  # wrong positions (GPS outliers)
    fit = align_similarity(source, target, max_error=0.1)
    assert abs(fit["scale"] - 3.0) < 0.01 and np.allclose(fit["rotation"], R, atol=0.01)
    assert fit["inliers"][5:].all() and not fit["inliers"][:5].any()
    assert np.median(fit["residuals"][fit["inliers"]]) < 0.03
    # plain Umeyama on every point is pulled off by the outliers
    s, _, _ = umeyama(source, target)
    assert abs(s - 3.0) > abs(fit["scale"] - 3.0)
    with pytest.raises(SfmError, match="at least 3"):
        align_similarity(source[:2], target[:2])


def test_alignment_with_no_sample_inside_the_threshold_keeps_every_point():
    """Noise far over ``max_error``: no 3-point fit holds even its own points (the first sample's count
    was 0, and the adaptive stop divided by log(1) = 0: OverflowError, tum_rpy_split's merge); all
    points are kept, and the residuals say how far off they are."""
    rng = np.random.default_rng(2)
    source = rng.normal(size=(12, 3))
    target = 2.0 * source + rng.normal(scale=0.5, size=(12, 3))
    fit = align_similarity(source, target, max_error=1e-6)
    assert fit["inliers"].all() and fit["residuals"].shape == (12,) and np.median(fit["residuals"]) > 0.1


def test_positions_from_csv_tum_and_colmap(tmp_path, dataset):
    csv = tmp_path / "gps.csv"
    csv.write_text("name,x,y,z\na.png,1,2,3\nb.png, 4, 5, 6\n")
    assert read_positions(csv, [])["b.png"].tolist() == [4, 5, 6]
    tum = tmp_path / "trajectory.tum"
    tum.write_text("1.00 0 0 0 0 0 0 1\n1.10 1 0 0 0 0 0 1\n1.20 2 0 0 0 0 0 1\n")
    positions = read_positions(tum, ["1.101.png", "1.5.png", "x.png"])
    assert list(positions) == ["1.101.png"] and positions["1.101.png"].tolist() == [1, 0, 0]
    bad = tmp_path / "bad.csv"
    bad.write_text("a.png 1 2 3\nb.png 1 2\n")
    with pytest.raises(SfmError, match="bad.csv:2"):
        read_positions(bad, [])
    assert len(read_positions(dataset("templering") / "map", [])) == 23


@pytest.mark.slow
def test_a_bag_without_poses_becomes_an_sfm_map(dataset, tmp_path, run_hierloc):
    """``map build --bag B --image-topic T --sfm`` (item 5): the bag's images, one every
    ``--sfm-every`` seconds, with the bag's camera held fixed; 8 herzjesu views 0.5 s apart."""
    if not HAVE_PYCOLMAP:
        pytest.skip("pycolmap (the [sfm] extra, x86_64 only) is not installed")
    pytest.importorskip("rosbags")
    from helpers import BagWriter

    from hierloc.geometry import Camera
    from hierloc.images import read_image
    from hierloc.map import Map

    camera, root = Camera.from_string(CAMERA), dataset("herzjesu")
    K = camera.K.copy()
    K[:2, 2] -= 0.5  # ROS: the top-left pixel's centre at 0
    writer = BagWriter(tmp_path / "walk.bag", "ros1")
    for i, name in enumerate(MAP_IMAGES[:8]):
        stamp = 10**11 + i * 5 * 10**8
        writer.camera_info("/cam/camera_info", stamp, camera.width, camera.height, K)
        writer.image("/cam/image_raw", stamp, read_image(root / "images" / name), "mono8")
    writer.close()
    out = tmp_path / "walk"
    status, stdout, err = run_hierloc(
        "map", "build", "--bag", str(tmp_path / "walk.bag"), "--image-topic", "/cam/image_raw", "--sfm", "--out", str(out)
    )
    assert status == 0, err
    built = Map.load(out)
    assert built.metadata["sfm"]["registered"] >= 7 and built.metadata["sfm"]["images"] == 8
    assert built.metadata["source"]["bag"].endswith("walk.bag") and built.units == "arbitrary"
    assert built.metadata["sfm"]["camera"] == "known (fixed)"
