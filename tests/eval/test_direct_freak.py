"""Direct+FREAK baseline (hierloc.eval.direct_freak) and the ``hierloc-bench baselines`` pieces."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from hierloc.bench.baselines import (
    OBJECT_THRESHOLDS_M,
    add_parsers,
    baselines_report,
)
from hierloc.build.builder import build_map
from hierloc.config import load_profile
from hierloc.eval.direct_freak import DirectFreakLocalizer, hamming_two_nearest
from hierloc.eval.evaluate import default_thresholds
from hierloc.formats.dataset import load_dataset
from hierloc.geometry import pose_error
from hierloc.images import read_image
from hierloc.map import Map

# Map: the 7 templering map views templeR0002..0014; queries: the 6 odd views between them.
# Measured (2026-12-13): all 6 localized by Direct+FREAK, position errors 0.3-1.7 mm.
MAP_VIEWS = range(2, 15)
QUERY_VIEWS = range(1, 12)


def _view(name: str) -> int:
    return int(name[len("templeR") : len("templeR") + 4])


@pytest.fixture(scope="module")
def templering(dataset):
    map_images, queries, gt = load_dataset(dataset("templering"))
    subset = [image for image in map_images if _view(image[0]) in MAP_VIEWS]
    built, _ = build_map(subset, load_profile("default").replace(build={"freak": True}), progress=False, retrieval=False)
    queries = [q for q in queries if _view(q[0]) in QUERY_VIEWS]
    images = {name: read_image(path) for name, path, _ in queries}
    return built, queries, images, gt


@pytest.fixture(scope="module")
def localizer(templering):
    return DirectFreakLocalizer(templering[0], load_profile("default"))


# --- the Hamming kernel --------------------------------------------------------------------------
def test_hamming_known_case():
    queries = np.zeros((2, 64), dtype=np.uint8)
    queries[1, :] = 0xFF
    points = np.zeros((3, 64), dtype=np.uint8)
    points[0, 0] = 0b0000_0111  # 3 bits from query 0
    points[1, 10] = 0b0000_0001  # 1 bit
    points[2, :] = 0xFF
    points[2, 63] = 0b0001_1111  # 3 bits cleared: 509 bits from query 0, 3 from query 1
    index, best, second = hamming_two_nearest(queries, points)
    np.testing.assert_array_equal(index, [1, 2])
    np.testing.assert_array_equal(best, [1, 3])
    np.testing.assert_array_equal(second, [3, 509])  # query 1 to point 0: 512 - 3


def test_hamming_matches_opencv():
    rng = np.random.default_rng(0)
    queries = rng.integers(0, 256, (50, 64), dtype=np.uint8)
    points = rng.integers(0, 256, (300, 64), dtype=np.uint8)
    index, best, second = hamming_two_nearest(queries, points)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(queries, points, k=2)
    np.testing.assert_array_equal(best, [m[0].distance for m in knn])
    np.testing.assert_array_equal(second, [m[1].distance for m in knn])
    np.testing.assert_array_equal(
        np.take_along_axis(np.unpackbits(queries[:, None] ^ points[None], axis=2).sum(2), index[:, None], 1)[:, 0], best
    )


def test_hamming_shapes_and_empty():
    points = np.zeros((4, 64), dtype=np.uint8)
    index, best, second = hamming_two_nearest(np.zeros((0, 64), np.uint8), points)
    assert index.shape == best.shape == second.shape == (0,) and index.dtype == np.int64
    index, best, second = hamming_two_nearest(np.zeros((3, 64), np.uint8), points[:1])
    np.testing.assert_array_equal(index, [0, 0, 0])
    assert (second == 1 << 30).all()  # no second neighbour
    with pytest.raises(ValueError, match="same width"):
        hamming_two_nearest(np.zeros((3, 32), np.uint8), points)


# --- the localizer -------------------------------------------------------------------------------
def test_localizes_templering_queries(templering, localizer):
    _, queries, images, gt = templering
    errors = []
    for name, _, camera in queries:
        result = localizer.localize(images[name], camera)
        assert result.num_keypoints > 0 and result.places_tried == 1
        if result.success:
            assert result.world_from_camera.shape == (4, 4) and result.camera_from_world.shape == (4, 4)
            np.testing.assert_allclose(result.world_from_camera @ result.camera_from_world, np.eye(4), atol=1e-9)
            assert result.num_inliers >= 12 and result.num_matches >= result.num_inliers
            errors.append(pose_error(result.world_from_camera, gt[name])[0])
        assert {"features", "matching", "pnp", "total"} <= set(result.timings)
        json.dumps(result.to_dict())
    errors = np.array(errors)
    assert len(queries) == 6
    # Measured 6/6 within 2 mm; floor 4 within 5 mm.
    assert (errors <= 0.005).sum() >= 4, errors


def test_map_without_freak_is_refused(templering):
    built = templering[0]
    arrays = {k: v for k, v in built.arrays.items() if k != "points_freak"}
    without = Map(built.keyframe_names, built.cameras, arrays, built.units, dict(built.metadata), descriptor=built.descriptor)
    with pytest.raises(ValueError, match="points_freak"):
        DirectFreakLocalizer(without, load_profile("default"))


def test_empty_image_is_not_localized(templering, localizer):
    camera = templering[1][0][2]
    result = localizer.localize(np.zeros((camera.height, camera.width), np.uint8), camera)
    assert not result.success and result.world_from_camera is None
    assert result.num_keypoints == 0 and result.num_matches == 0
    assert "keypoints" in result.reason
    with pytest.raises(ValueError, match="camera"):
        localizer.localize(np.zeros((10, 10), np.uint8), None)


# --- hierloc-bench baselines ---------------------------------------------------------------------
def test_bench_is_a_front_of_evaluate(templering, dataset, tmp_path):
    built = templering[0]
    assert default_thresholds(built) == OBJECT_THRESHOLDS_M  # a ~10 cm object
    built.save(tmp_path / "map")
    report = baselines_report(
        dataset("templering"), str(tmp_path / "map"), methods=["perfect_sift"], progress=False, work=tmp_path / "work"
    )
    row = report["methods"]["perfect_sift"]
    assert set(row["recall"]) == {"0.002m", "0.005m", "0.01m"} and row["queries"] == 24
    assert report["map"]["source"] == str(tmp_path / "map") and report["dataset"].endswith("templering")
    assert (tmp_path / "work" / "perfect_sift" / "poses.jsonl").is_file()


def test_kapture_dataset_and_parser(dataset):
    map_images, queries, gt = load_dataset(dataset("virtual_gallery"))
    assert len(map_images) == 12 and len(queries) == 4 and set(gt) == {q[0] for q in queries}
    assert all(T.shape == (4, 4) for _, _, _, T in map_images)
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="verb"))
    args = parser.parse_args(["baselines", "x", "--thresholds", "0.1", "0.2"])
    assert args.methods == ["all"] and args.thresholds == [0.1, 0.2] and args.map is None
    with pytest.raises(ValueError, match="not a dataset folder"):
        load_dataset(dataset("nordland"))
