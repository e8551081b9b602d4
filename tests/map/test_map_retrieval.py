"""Issue 32: the prior's measures (place / prior recall), covisibility supervision, place ranking,
and a map's own retrieval graph (stored, checked, used; the student as the fallback)."""

from __future__ import annotations

import numpy as np
import pytest

from hierloc.eval.prior_recall import prior_recall, query_hits
from hierloc.geometry import Camera, pose_matrix
from hierloc.map import Map


def line_map(observed) -> Map:
    """Keyframes 1 m apart along x, all facing +z; ``observed[k]``: the points keyframe k sees."""
    count = len(observed)
    num_points = max(max(points) for points in observed) + 1
    obs_keyframe = [k for k, points in enumerate(observed) for _ in points]
    obs_point = [p for points in observed for p in points]
    rng = np.random.default_rng(0)
    return Map.from_observations(
        keyframe_names=[f"kf{k}.png" for k in range(count)],
        cameras=[Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))],
        keyframe_camera=np.zeros(count, np.int32),
        keyframe_world_from_camera=np.stack([pose_matrix(np.eye(3), [float(k), 0.0, 0.0]) for k in range(count)]),
        points_xyz=rng.standard_normal((num_points, 3)) + [0, 0, 5],
        points_descriptor=rng.integers(0, 256, (num_points, 128), dtype=np.uint8),
        obs_keyframe=np.array(obs_keyframe),
        obs_point=np.array(obs_point),
        obs_xy=rng.uniform(0, 320, (len(obs_point), 2)),
    )


# keyframes 0-2 see points 0-9; keyframe 3 shares 2 of its 10 points with them (20 %), 4 shares 1 (10 %)
OBSERVED = [range(10), range(10), range(10), [8, 9, *range(10, 18)], [9, *range(10, 19)], range(20, 30)]


def test_place_and_prior_recall_on_a_known_case():
    map = line_map([list(p) for p in OBSERVED])
    truth = pose_matrix(np.eye(3), [0.1, 0.0, 0.0])  # the oracle ranks 0, 1, 2, 3, ...
    assert query_hits(map, [4, 3], truth, at=(1, 2)) == {1: (False, False), 2: (True, False)}
    rankings = [[4, 3], [5, 0], [1, 5]]
    measure = prior_recall(map, rankings, [truth] * 3, at=(1, 2))
    assert measure == {
        "queries": 3,
        "place_recall": {"1": 0.3333, "2": 1.0},
        "prior_recall": {"1": 0.0, "2": 0.6667},  # keyframe 1 is not the oracle's first
    }
    # the oracle moves with the truth: at x = 4.9 its nearest are 5, 4, 3 (points 8-29), which keyframe 0
    # meets at exactly 20 % (points 8, 9) and keyframe 5 is
    far = pose_matrix(np.eye(3), [4.9, 0.0, 0.0])
    assert query_hits(map, [0, 5], far, at=(1, 2)) == {1: (True, False), 2: (True, True)}


def test_prior_recall_without_queries():
    map = line_map([list(p) for p in OBSERVED])
    assert prior_recall(map, [], [], at=(10, 50)) == {
        "queries": 0,
        "place_recall": {"10": None, "50": None},
        "prior_recall": {"10": None, "50": None},
    }
    with pytest.raises(ValueError, match="2 rankings for 1"):
        prior_recall(map, [[0], [1]], [np.eye(4)])


# --- the map's own retrieval graph: stored, checked at load, used; the student as the fallback -------
def textured_map(tmp_path, observed=OBSERVED):
    """``line_map`` with a distinct texture per keyframe written under ``tmp_path/images``."""
    import cv2
    from helpers import texture

    map = line_map([list(p) for p in observed])
    images = tmp_path / "images"
    images.mkdir()
    for k, name in enumerate(map.keyframe_names):
        cv2.imwrite(str(images / name), cv2.resize(texture(seed=k), (640, 480), interpolation=cv2.INTER_NEAREST))
    return map, images


def with_own_graph(map, images, model_file: str):
    """``map`` carrying a shipped graph as its own (descriptors computed with it), as train-retrieval stores one."""
    from importlib import resources
    from pathlib import Path

    from hierloc.config import RetrievalConfig
    from hierloc.images import read_image
    from hierloc.localize.retrieval import GlobalDescriptorModel, with_global_descriptor_arrays

    graph = (Path(str(resources.files("hierloc.models"))) / model_file).read_bytes()
    model = GlobalDescriptorModel(RetrievalConfig(providers=["cpu"]), model="own graph", graph=graph)
    descriptors = np.stack([model(read_image(images / n)).copy() for n in map.keyframe_names])
    own = map.with_arrays(retrieval_graph_onnx=np.frombuffer(graph, np.uint8))
    return with_global_descriptor_arrays(own, descriptors, model.info, RetrievalConfig(providers=["cpu"]))


@pytest.fixture(scope="module")
def own_graph_map(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("own_graph")
    map, images = textured_map(tmp)
    path = with_own_graph(map, images, "mobilenetvlad_w1_densevlad256_static_int8.onnx").save(tmp / "map")
    return path, images


def test_a_map_with_its_own_graph_retrieves_with_it(own_graph_map):
    from hierloc.config import load_profile
    from hierloc.images import read_image
    from hierloc.localize.retrieval import RetrievalPrior

    path, images = own_graph_map
    map = Map.load(path)
    assert map.summary()["retrieval"].startswith("the map's own retrieval graph")
    prior = RetrievalPrior(map, load_profile("default").replace(retrieval={"providers": ["cpu"]}))
    assert prior.descriptor_source == "map"
    for k in (0, 3, 5):  # each keyframe's own image retrieves it first
        assert prior.prior_frames(read_image(images / map.keyframe_names[k]), 3)[0] == k


def test_a_map_without_its_own_graph_falls_back_to_the_student(tmp_path):
    from hierloc.config import load_profile
    from hierloc.localize.retrieval import RetrievalPrior, add_global_descriptors

    map, images = textured_map(tmp_path)
    profile = load_profile("default").replace(retrieval={"providers": ["cpu"]})
    plain = add_global_descriptors(map, [images / n for n in map.keyframe_names], profile)
    assert plain.summary()["retrieval"] == "the shipped student"
    assert RetrievalPrior(plain, profile).descriptor_source == "student"


def test_a_flipped_byte_in_the_stored_graph_is_refused(own_graph_map, tmp_path):
    import shutil

    from hierloc.map import MapError

    path, _ = own_graph_map
    copy = tmp_path / "map"
    shutil.copytree(path, copy)
    file = copy / "retrieval_graph_onnx.npy"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0x01
    file.write_bytes(bytes(data))
    with pytest.raises(MapError, match="retrieval_graph_onnx.npy: checksum mismatch"):
        Map.load(copy)


def test_descriptors_of_another_graph_are_refused(own_graph_map):
    from hierloc.config import load_profile
    from hierloc.localize.retrieval import RetrievalError, RetrievalPrior

    path, _ = own_graph_map
    map = Map.load(path)
    # the descriptors stay the int8 graph's; the stored graph becomes the fp32 one (a valid graph, not theirs)
    from importlib import resources
    from pathlib import Path

    other = (Path(str(resources.files("hierloc.models"))) / "mobilenetvlad_w1_densevlad256.onnx").read_bytes()
    swapped = map.with_arrays(retrieval_graph_onnx=np.frombuffer(other, np.uint8))
    with pytest.raises(RetrievalError, match="retrieval_graph_onnx.npy: graph sha256 .* is not the one"):
        RetrievalPrior(swapped, load_profile("default").replace(retrieval={"providers": ["cpu"]}))


def test_whitening_divides_each_component_by_its_spread():
    from hierloc.localize.retrieval import fit_pca, project

    rng = np.random.default_rng(0)
    data = rng.standard_normal((200, 6)) * [10.0, 5.0, 2.0, 1.0, 0.5, 0.1]
    mean, plain = fit_pca(data, 6)
    _, white = fit_pca(data, 6, whitening=1.0, shrinkage=0.0)
    spread = ((data - mean) @ white).std(axis=0)
    assert np.allclose(spread, 1.0, rtol=1e-3)  # every direction now varies alike
    assert np.allclose(plain / np.linalg.norm(plain, axis=0), white / np.linalg.norm(white, axis=0), atol=1e-5)
    _, shrunk = fit_pca(data, 6, whitening=1.0, shrinkage=1.0)  # + the largest variance: nearly plain again
    assert ((data - mean) @ shrunk).std(axis=0)[0] / ((data - mean) @ shrunk).std(axis=0)[-1] > 10
    assert project(data[:3], mean, white).shape == (3, 6)


def test_refit_retrieval_whitens_a_map_built_without(tmp_path, run_hierloc):
    from hierloc.localize.retrieval import project

    rng = np.random.default_rng(1)
    raw = rng.standard_normal((6, 16)).astype(np.float32) * np.linspace(3, 0.1, 16, dtype=np.float32)
    map = line_map([list(p) for p in OBSERVED])
    plain = map.with_arrays(keyframe_global_descriptors=raw)
    plain.metadata["global_descriptor"] = {"model": "m", "sha256": "s", "descriptor_space": "x", "dim": 16}
    path = plain.save(tmp_path / "map")
    assert run_hierloc("map", "refit-retrieval", str(path), "--out", str(tmp_path / "white"))[0] == 0
    white = Map.load(tmp_path / "white")
    record = white.metadata["global_descriptor"]
    assert record["whitening"] == 1.0 and record["model"] == "m" and record["pca_dim"] == 6
    assert np.allclose(white.keyframe_global_pca, project(raw, white.pca_mean, white.pca_components))
    spread = ((raw - white.pca_mean) @ white.pca_components).std(axis=0)[:5]  # the 6th: zero variance (6 points)
    assert np.allclose(spread, spread[0], rtol=0.01)
    assert run_hierloc("map", "refit-retrieval", str(path), "--out", str(tmp_path / "plain"), "--whitening", "0")[0] == 0
    assert run_hierloc("map", "refit-retrieval", str(path), "--whitening", "2")[0] != 0  # refused, one line
    spread = ((raw - Map.load(tmp_path / "plain").pca_mean) @ Map.load(tmp_path / "plain").pca_components).std(axis=0)
    assert spread[0] > 2 * spread[4]


def test_places_ranked_by_a_cheap_check_on_a_fake_similarity():
    from types import SimpleNamespace

    from hierloc.localize.clustering import Place
    from hierloc.localize.places import check_places

    class FakeMatcher:
        """A query that 'matches' exactly the points in ``seen`` (a fake similarity), recording the probes."""

        def __init__(self, seen):
            self.seen, self.probes = set(seen), []

        def match(self, descriptors, place, epsilon):
            self.probes.append(list(place.point_indices))
            hits = [p for p in place.point_indices if p in self.seen]
            return SimpleNamespace(query=np.arange(len(hits)))

    tracks = np.array([1, 5, 2, 4, 3, 1, 1, 9, 1, 1])  # point 7 is the most observed, then 1, 3, 4
    places = [
        Place(np.array([0], np.int32), np.array([0, 1, 2, 3, 4], np.int32)),
        Place(np.array([1], np.int32), np.array([5, 6, 7, 8], np.int32)),
    ]
    descriptors = np.zeros((3, 128), np.uint8)
    # the query sees point 7 (the second place's most observed): with 2 points checked, it comes first
    matcher = FakeMatcher({7})
    assert [p.prior_frames[0] for p in check_places(places, descriptors, matcher, tracks, 2, 0.0)] == [1, 0]
    assert matcher.probes == [[1, 3], [7, 5]]  # each place's 2 most observed points (ties: the place's order)
    # ties keep the retrieval's order; no check asked, one place or no keypoints: as given
    assert check_places(places, descriptors, FakeMatcher(set()), tracks, 2, 0.0) == places
    assert check_places(places, descriptors, FakeMatcher({7}), tracks, 0, 0.0) == places
    assert check_places(places[:1], descriptors, FakeMatcher({7}), tracks, 2, 0.0) == places[:1]
    assert check_places(places, descriptors[:0], FakeMatcher({7}), tracks, 2, 0.0) == places
