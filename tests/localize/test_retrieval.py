"""Retrieval at run time: model checks, provider fallback, global search, map descriptors."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import map_with_descriptors, tiny_map

from hierloc.config import RetrievalConfig, load_profile
from hierloc.localize.retrieval import (
    GlobalIndex,
    ModelInfo,
    RetrievalError,
    RetrievalPrior,
    add_global_descriptors,
    check_map_fits_model,
    fit_pca,
    resolve_model_path,
    select_providers,
)


class StubModel:
    """Stands in for GlobalDescriptorModel: returns a chosen descriptor."""

    def __init__(self, dim: int, space: str = "space-a"):
        self.info = ModelInfo(Path("stub.onnx"), "stub", "0" * 64, dim, space, "image", "descriptor", {})
        self.next = np.zeros(dim, np.float32)

    @property
    def dim(self) -> int:
        return self.info.dim

    def __call__(self, image):
        return self.next


# --- global search ----------------------------------------------------------------------------
def test_search_exact_top_n_on_known_case():
    database = np.eye(5, dtype=np.float32)
    database[3] = [0.8, 0.6, 0, 0, 0]
    index = GlobalIndex(database)
    query = np.array([1, 0, 0, 0, 0], np.float32)
    # scores: k0 1.0, k3 0.8, then k1 0.0 ties with k2 and k4: the lower index first
    np.testing.assert_array_equal(index.search(query, 3), [0, 3, 1])
    frames = index.search(query, 10)
    assert frames.dtype == np.int32 and frames.shape == (5,)
    np.testing.assert_array_equal(frames, [0, 3, 1, 2, 4])


def test_search_two_stage_matches_exact_when_coarse_dims_dominate():
    rng = np.random.default_rng(0)
    # variance decreasing with the dimension, as after PCA
    database = rng.standard_normal((3000, 32)).astype(np.float32) * np.geomspace(1, 0.01, 32).astype(np.float32)
    database /= np.linalg.norm(database, axis=1, keepdims=True)
    exact = GlobalIndex(database, RetrievalConfig())
    approximate = GlobalIndex(database, RetrievalConfig(exhaustive_max_keyframes=100, coarse_dim=8, shortlist=200))
    assert exact.exhaustive and not approximate.exhaustive
    hits = 0
    for query in database[:20] + 0.01 * rng.standard_normal((20, 32)).astype(np.float32):
        hits += len(np.intersect1d(exact.search(query, 10), approximate.search(query, 10)))
    assert hits >= 0.95 * 200


def test_search_empty_index():
    index = GlobalIndex(np.zeros((0, 8), np.float32))
    assert index.search(np.ones(8, np.float32), 10).shape == (0,)


# --- PCA --------------------------------------------------------------------------------------
def test_pca_dim_capped_by_keyframes_and_dim():
    rng = np.random.default_rng(1)
    mean, components = fit_pca(rng.standard_normal((5, 16)), 512)
    assert mean.shape == (16,) and components.shape == (16, 5)
    mean, components = fit_pca(rng.standard_normal((40, 16)), 8)
    assert components.shape == (16, 8)
    np.testing.assert_allclose(components.T @ components, np.eye(8), atol=1e-5)
    assert fit_pca(np.zeros((0, 16)), 512)[1].shape == (16, 0)


# --- RetrievalPrior with a stub network ---------------------------------------------------------
def test_prior_frames_returns_the_nearest_keyframes():
    rng = np.random.default_rng(2)
    descriptors = rng.standard_normal((12, 24)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    m = map_with_descriptors(descriptors, pca_dim=512)
    model = StubModel(24)
    prior = RetrievalPrior(m, load_profile("default"), model=model)
    for k in (0, 5, 11):
        model.next = descriptors[k] + 0.01 * rng.standard_normal(24).astype(np.float32)
        frames = prior.prior_frames(np.zeros((48, 64), np.uint8), 4)
        assert frames.dtype == np.int32 and frames.shape == (4,)
        assert frames[0] == k and len(set(frames.tolist())) == 4
        assert set(prior.last_timings) == {"network", "global_search"}
    assert prior.prior_frames(np.zeros((48, 64), np.uint8), 100).shape == (12,)


def test_prior_frames_on_an_empty_map():
    prior = RetrievalPrior(tiny_map(0), load_profile("default"), model=StubModel(8))
    frames = prior.prior_frames(np.zeros((48, 64), np.uint8), 10)
    assert frames.shape == (0,) and frames.dtype == np.int32


def test_refuses_a_map_without_descriptors():
    with pytest.raises(RetrievalError, match="keyframe_global_pca"):
        RetrievalPrior(tiny_map(3), load_profile("default"), model=StubModel(8))


def test_refuses_a_model_of_another_dimension_or_space():
    descriptors = np.eye(6, 16, dtype=np.float32)
    m = map_with_descriptors(descriptors, pca_dim=4)
    with pytest.raises(RetrievalError, match="dimension 16.*outputs 32"):
        check_map_fits_model(m, StubModel(32).info)
    with pytest.raises(RetrievalError, match="descriptor space"):
        check_map_fits_model(m, StubModel(16, space="space-b").info)
    check_map_fits_model(m, StubModel(16).info)  # the same space passes


# --- providers ----------------------------------------------------------------------------------
def test_provider_selection_falls_back_to_cpu_with_one_log_line(monkeypatch):
    import logging

    from hierloc.features import inference

    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("hierloc.inference")  # the provider policy shared with XFeat
    monkeypatch.setattr(inference, "_PROVIDER_MESSAGES_LOGGED", set())
    monkeypatch.setattr(logger, "level", logging.INFO)
    logger.addHandler(handler)
    try:
        config = RetrievalConfig(providers=["tensorrt", "cuda", "cpu"])
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no Python warning any more
            chosen = select_providers(config, available=["CPUExecutionProvider"])
            select_providers(config, available=["CPUExecutionProvider"])  # logged once per process
        assert chosen == ["CPUExecutionProvider"]
        assert len(records) == 1 and "no tensorrt, cuda provider" in records[0].getMessage()
        assert records[0].levelno == logging.INFO  # cpu was listed: the expected fallback
        records.clear()
        assert select_providers(RetrievalConfig(providers=["cuda"]), ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
        assert [r.levelno for r in records] == [logging.WARNING]  # a GPU was asked for, and only a GPU
    finally:
        logger.removeHandler(handler)


def test_provider_selection_keeps_order_and_tensorrt_options():
    config = RetrievalConfig(providers=["tensorrt", "cuda", "cpu"], tensorrt_fp16=True, tensorrt_workspace_mb=512)
    available = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        chosen = select_providers(config, available)
    assert [p if isinstance(p, str) else p[0] for p in chosen] == available
    options = chosen[0][1]
    assert options["trt_fp16_enable"] is True and options["trt_engine_cache_enable"] is True
    assert options["trt_max_workspace_size"] == 512 << 20


# --- ONNX models the runtime must refuse --------------------------------------------------------
def _write_model(path: Path, input_shape, output_dim: int, metadata: dict) -> Path:
    onnx = pytest.importorskip("onnx", reason="building test models needs the onnx package ([export] extra)")
    from onnx import TensorProto, helper

    weights = np.linspace(-1, 1, output_dim, dtype=np.float32).reshape(1, output_dim)
    graph = helper.make_graph(
        [
            helper.make_node("GlobalAveragePool", ["image"], ["pooled"]),
            helper.make_node("Flatten", ["pooled"], ["flat"]),
            helper.make_node("MatMul", ["flat", "w"], ["descriptor"]),
        ],
        "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, list(input_shape))],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, [1, output_dim])],
        [helper.make_tensor("w", TensorProto.FLOAT, weights.shape, weights.ravel())],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path


GOOD_METADATA = {
    "hierloc.format": "hierloc-global-descriptor-1",
    "hierloc.descriptor_dim": "4",
    "hierloc.name": "tiny",
    "hierloc.descriptor_space": "tiny-space",
}


@pytest.mark.parametrize(
    "input_shape, output_dim, metadata, message",
    [
        ((1, 1, "H", "W"), 4, GOOD_METADATA, r"input 'image' is .*expected a static float \[1, 1, H, W\]"),
        ((1, 1, 240, 320), 4, {**GOOD_METADATA, "hierloc.input": '{"shape": [1, 1, 480, 640]}'}, "hierloc-export resize"),
        ((1, 1, 480, 640), 4, {**GOOD_METADATA, "hierloc.descriptor_dim": "8"}, r"output 'descriptor' .*\[1, 8\]"),
        ((1, 1, 480, 640), 4, {k: v for k, v in GOOD_METADATA.items() if k != "hierloc.format"}, "not a hierloc retrieval model"),
    ],
)
def test_runtime_refuses_a_model_that_does_not_fit(tmp_path, input_shape, output_dim, metadata, message):
    from hierloc.localize.retrieval import GlobalDescriptorModel

    path = _write_model(tmp_path / "bad.onnx", input_shape, output_dim, metadata)
    with pytest.raises(RetrievalError, match=message) as error:
        GlobalDescriptorModel(RetrievalConfig(providers=["cpu"]), model=str(path))
    assert str(path) in str(error.value)


def test_tiny_model_end_to_end_and_map_mismatch(tmp_path):
    from hierloc.localize.retrieval import GlobalDescriptorModel

    path = _write_model(tmp_path / "tiny.onnx", (1, 1, 480, 640), 4, GOOD_METADATA)
    model = GlobalDescriptorModel(RetrievalConfig(providers=["cpu"], threads=1), model=str(path))
    out = model(np.full((30, 40), 100, np.uint8))
    # GlobalAveragePool of a constant 100 image times linspace(-1, 1, 4)
    np.testing.assert_allclose(out, 100 * np.linspace(-1, 1, 4), rtol=1e-5)
    other = _write_model(tmp_path / "other.onnx", (1, 1, 480, 640), 4, {**GOOD_METADATA, "hierloc.descriptor_space": "other"})
    images = []
    for i, level in enumerate((20, 120, 220)):
        images.append(tmp_path / f"k{i}.png")
        import cv2

        cv2.imwrite(str(images[-1]), np.full((48, 64), level, np.uint8))
    profile = load_profile("default").replace(retrieval={"model": str(path), "providers": ["cpu"]})
    built = add_global_descriptors(tiny_map(3), images, profile)
    assert built.keyframe_global_descriptors.shape == (3, 4)
    assert built.metadata["global_descriptor"]["descriptor_space"] == "tiny-space"
    assert built.metadata["global_descriptor"]["pca_dim"] == 3
    with pytest.raises(RetrievalError, match="descriptor space"):
        RetrievalPrior(built, profile.replace(retrieval={"model": str(other)}))


def test_input_size_comes_from_the_graph_and_a_map_of_another_size_is_refused(tmp_path):
    """issue 31: a resized graph (its own size in its dims and metadata) runs at that size, records it in
    the map, and a map built at another size (480x640 when the map records none) is refused."""
    from hierloc.localize.retrieval import GlobalDescriptorModel

    small_meta = {**GOOD_METADATA, "hierloc.input": '{"name": "image", "shape": [1, 1, 240, 320], "dtype": "float32"}'}
    small = _write_model(tmp_path / "small.onnx", (1, 1, 240, 320), 4, small_meta)
    model = GlobalDescriptorModel(RetrievalConfig(providers=["cpu"], threads=1), model=str(small))
    assert model.info.input_size == (240, 320) and model._input.shape == (1, 1, 240, 320)
    np.testing.assert_allclose(model(np.full((480, 640), 50, np.uint8)), 50 * np.linspace(-1, 1, 4), rtol=1e-5)
    import cv2

    images = []
    for i, level in enumerate((20, 120, 220)):
        images.append(tmp_path / f"k{i}.png")
        cv2.imwrite(str(images[-1]), np.full((48, 64), level, np.uint8))
    small_profile = load_profile("default").replace(retrieval={"model": str(small), "providers": ["cpu"]})
    built = add_global_descriptors(tiny_map(3), images, small_profile)
    assert built.metadata["global_descriptor"]["input_size"] == [240, 320]
    RetrievalPrior(built, small_profile)  # same size: accepted
    big = _write_model(tmp_path / "big.onnx", (1, 1, 480, 640), 4, GOOD_METADATA)  # same space string on purpose
    big_profile = small_profile.replace(retrieval={"model": str(big)})
    with pytest.raises(RetrievalError, match=r"computed at a 240x320 network input.*takes 480x640.*: default@240x320\)"):
        RetrievalPrior(built, big_profile)
    legacy = add_global_descriptors(tiny_map(3), images, big_profile)
    del legacy.metadata["global_descriptor"]["input_size"]  # a map from before: built at 480x640
    RetrievalPrior(legacy, big_profile)
    with pytest.raises(RetrievalError, match=r"computed at a 480x640 network input.*takes 240x320.*: default\)"):
        RetrievalPrior(legacy, small_profile)


def test_shipped_model_names_with_a_size(monkeypatch):
    from hierloc.localize import retrieval

    monkeypatch.setattr(retrieval, "gpu_provider_available", lambda config=None: False)
    with pytest.raises(FileNotFoundError, match=r"_999x999_static_int8.onnx: the retrieval model 'default-int8@999x999' is missing"):
        resolve_model_path("default-int8@999x999")
    with pytest.raises(FileNotFoundError, match=r"densevlad256_999x999.onnx: .*'default-fp32@999x999'"):
        resolve_model_path("default-fp32@999x999")
    with pytest.raises(FileNotFoundError, match="default@big"):  # not a size: a path
        resolve_model_path("default@big")


def test_shipped_small_input_graphs_and_their_profile():
    """issue 31: profile small-retrieval names the shipped 288x384 graphs; both run at that size, share one
    descriptor space (the default's + @288x384) and differ from the 480x640 student's."""
    from hierloc.localize.retrieval import GlobalDescriptorModel

    profile = load_profile("small-retrieval")
    assert profile.retrieval.model == "default@288x384"
    infos = {}
    for name in ("default-fp32@288x384", "default-int8@288x384", "default-int8"):
        model = GlobalDescriptorModel(RetrievalConfig(model=name, providers=["cpu"], threads=1))
        infos[name] = model.info
        image = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
        assert np.isclose(np.linalg.norm(model(image)), 1.0, atol=1e-4)
    assert infos["default-fp32@288x384"].input_size == infos["default-int8@288x384"].input_size == (288, 384)
    assert infos["default-int8"].input_size == (480, 640)
    space = infos["default-int8@288x384"].descriptor_space
    assert space == infos["default-fp32@288x384"].descriptor_space == infos["default-int8"].descriptor_space + "@288x384"


def test_missing_model_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.onnx"):
        resolve_model_path(str(tmp_path / "nothing.onnx"))


# --- the shipped student on real images -------------------------------------------------------
@pytest.mark.data
def test_default_student_retrieves_map_images_themselves(dataset):
    try:
        resolve_model_path("default")
    except FileNotFoundError as error:
        pytest.skip(str(error))
    root = dataset("templering")
    images = sorted((root / "images").glob("*.png"))[:6]
    profile = load_profile("default").replace(retrieval={"providers": ["cpu"]})
    built = add_global_descriptors(tiny_map(len(images)), images, profile)
    assert built.keyframe_global_pca.shape == (6, 6)
    assert json.dumps(built.metadata["global_descriptor"])  # JSON-able for the manifest
    prior = RetrievalPrior(built, profile)
    from hierloc.images import read_image

    for k in (0, 3):
        frames = prior.prior_frames(read_image(images[k]), 3)
        assert frames.shape == (3,) and frames[0] == k


# --- DenseVLAD (the torch-free teacher) -----------------------------------------------------------
def test_vlad_on_a_known_case():
    from hierloc.bench.densevlad import vlad

    centroids = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
    descriptors = np.array([[1.0, 0.0], [0.0, 1.0], [9.0, 0.0]], np.float32)
    out = vlad(descriptors, centroids)
    # word 0: residual (1, 1) -> intra-norm (0.707, 0.707); word 1: (-1, 0) -> (-1, 0);
    # signed sqrt, then L2
    expected = np.sign([0.7071, 0.7071, -1, 0]) * np.sqrt(np.abs([0.7071, 0.7071, -1, 0]))
    np.testing.assert_allclose(out, expected / np.linalg.norm(expected), atol=1e-4)


def test_densevlad_fit_save_load_round_trip(tmp_path):
    from hierloc.bench.densevlad import DenseVLAD, DenseVLADConfig, fit_densevlad

    rng = np.random.default_rng(0)
    import cv2

    images = [cv2.GaussianBlur(rng.integers(0, 255, (60, 80), dtype=np.uint8), (0, 0), 1.5) for _ in range(6)]
    config = DenseVLADConfig(width=96, height=64, step=8, sizes=[4.0, 6.0], clusters=4, dim=8)
    teacher, descriptors = fit_densevlad(images, config, descriptors_per_image=50)
    assert teacher.dim == 5 and descriptors.shape == (6, 5)  # dim capped at images - 1
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    loaded = DenseVLAD.load(teacher.save(tmp_path / "t.npz"))
    np.testing.assert_allclose(loaded(images[2]), descriptors[2], atol=1e-5)
    np.savez(tmp_path / "bad.npz", centroids=np.zeros((4, 128)))
    with pytest.raises(ValueError, match="bad.npz: not a DenseVLAD file"):
        DenseVLAD.load(tmp_path / "bad.npz")


def test_default_model_is_int8_on_cpu_and_fp32_where_a_gpu_provider_runs(monkeypatch):
    import onnxruntime

    from hierloc.localize.retrieval import DEFAULT_CPU_MODEL, DEFAULT_MODEL

    try:
        resolve_model_path("default-fp32")
        resolve_model_path("default-int8")
    except FileNotFoundError as error:
        pytest.skip(str(error))
    cpu = load_profile("default").retrieval
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: ["CPUExecutionProvider"])
    assert resolve_model_path("default", cpu).name == DEFAULT_CPU_MODEL
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert resolve_model_path("default", cpu).name == DEFAULT_MODEL
    cpu_only = load_profile("default").replace(retrieval={"providers": ["cpu"]}).retrieval
    assert resolve_model_path("default", cpu_only).name == DEFAULT_CPU_MODEL
    assert resolve_model_path("default-fp32", cpu_only).name == DEFAULT_MODEL


def test_search_equals_a_plain_ranking_and_ignores_blas_threads():
    """Both paths (exhaustive; coarse shortlist from the int8 codes, then full scores) rank as a
    float64 argsort of the same stages does, with one or two BLAS threads (the search does not use BLAS: issue 29)."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(4)
    database = rng.standard_normal((5000, 48)).astype(np.float32)
    database /= np.linalg.norm(database, axis=1, keepdims=True)
    database[7] = database[3]  # an exact tie: the lower index first
    config = RetrievalConfig(exhaustive_max_keyframes=1000, coarse_dim=16, shortlist=300)
    exhaustive, two_stage = GlobalIndex(database), GlobalIndex(database, config)
    assert exhaustive.exhaustive and not two_stage.exhaustive
    wide = database.astype(np.float64)
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            for query in np.vstack([database[3], database[:15] + 0.05 * rng.standard_normal((15, 48)).astype(np.float32)]):
                query = (query / np.linalg.norm(query)).astype(np.float32)
                scores = wide @ query
                expected = np.lexsort((np.arange(len(scores)), -scores))[:10]
                np.testing.assert_array_equal(exhaustive.search(query, 10), expected)
                # the shortlist: the int8 codes' product (hierloc.localize.coarse), not the float32 dims'
                coarse = two_stage.coarse.codes.astype(np.float64) @ (query[:16].astype(np.float64) * two_stage.coarse.scale)
                shortlist = np.argsort(-coarse, kind="stable")[:300]
                expected = shortlist[np.lexsort((shortlist, -scores[shortlist]))][:10]
                np.testing.assert_array_equal(two_stage.search(query, 10), expected)
    np.testing.assert_array_equal(exhaustive.search(database[3], 2), [3, 7])
