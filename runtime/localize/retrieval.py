"""Global-descriptor retrieval: the N prior keyframes of a query (the first stage of the paper).

The network (MobileNetVLAD, exported by ``hierloc-export``) runs in onnxruntime under the provider
policy shared with the local-feature network (:mod:`hierloc.features.inference`: TensorRT > CUDA > CPU,
one engine cache). Input and output live in buffers allocated once and bound with IOBinding.

A model is accepted only with hierloc's metadata (written by ``hierloc-export onnx``): input
float32 1x1xHxW (static; 480x640 as exported, smaller where ``hierloc-export resize`` made it: the
size is read from the graph, and its ``hierloc.input`` metadata must say the same), output float32
1xD, ``hierloc.descriptor_dim`` = D. A map records the descriptor space its keyframe descriptors
came from and the input size (``map.metadata["global_descriptor"]``, ``input_size``; a map without
one was built at 480x640, the only size before); a model of another space (another network or
training) or another input size is refused, since its descriptors cannot be compared with the map's.

A map may carry its own network (issue 32): ``retrieval_graph_onnx``, the student's graph with a
head trained on the map's covisibility (``hierloc-export train-retrieval``), from which its keyframe
descriptors were computed. :class:`RetrievalPrior` then runs that graph (:func:`map_retrieval_model`)
and the shipped student is the fallback for a map without one; ``descriptor_source`` says which.

A map may also store every keyframe's 32x24 thumbnail (``keyframe_thumbnail`` and its own PCA, issue
32, :mod:`hierloc.localize.thumbnail`): with ``retrieval.thumbnail_weight`` w > 0 the query's
similarity to a keyframe is (1 - w) x the network's cosine + w x the thumbnail's; with
``retrieval.thumbnail_fusion: adaptive`` each query weighs the two by its own scores
(:class:`~hierloc.localize.thumbnail.AdaptiveIndex`); a map without them falls back to the network
alone (``RetrievalPrior.similarity`` says which).

Global search: inner product of the PCA'd, L2-normalised query with every keyframe's,
top-N. Up to ``exhaustive_max_keyframes`` it is exact; above, the first ``coarse_dim`` PCA
dimensions (those of highest variance) shortlist ``shortlist`` keyframes that are re-ranked on
all dimensions, since a full pass over 100,000 x 256 float32 is memory-bound (~16 ms here).
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from ..atomic import sha256_file
from ..config import Profile, RetrievalConfig
from ..features.inference import PROVIDER_NAMES, SessionError, create_session, gpu_provider_available, select_providers  # noqa: F401 (re-exported)
from ..images import read_image, to_grayscale
from ..log import get_logger
from .coarse import CoarseCodes
from .thumbnail import THUMBNAIL_ARRAYS, THUMBNAIL_DIM, THUMBNAIL_KIND, AdaptiveIndex, fused_database, fused_query, thumbnail_descriptor

logger = get_logger("retrieval")

# "default" resolves to the fp32 graph where TensorRT or CUDA can run it (TensorRT builds its own
# fp16 engine from it) and to the static-int8 graph on CPU-only machines, where it is measured
# 1.5x faster (models/README.md). Both share one descriptor space, so maps built with either work.
DEFAULT_MODEL = "mobilenetvlad_w1_densevlad256.onnx"
DEFAULT_CPU_MODEL = "mobilenetvlad_w1_densevlad256_static_int8.onnx"
METADATA_FORMAT = "hierloc-global-descriptor-1"
MAP_GRAPH = "retrieval_graph_onnx"  # the map array holding its own retrieval graph
# The input size of every graph before resized ones existed: what a map without ``input_size`` was built at.
EXPORTED_INPUT_SIZE = (480, 640)
_SHIPPED_NAMES = ("default", "default-fp32", "default-int8")


class RetrievalError(ValueError):
    """A retrieval model or map does not fit (wrong shape, metadata or descriptor space)."""


def _shipped_name(model: str) -> tuple[str, str] | None:
    """``("default", "")`` for ``default``, ``("default-int8", "_288x384")`` for ``default-int8@288x384``."""
    name, _, size = model.partition("@")
    if name not in _SHIPPED_NAMES or (size and not re.fullmatch(r"[1-9]\d*x[1-9]\d*", size)):
        return None
    return name, f"_{size}" if size else ""


def resolve_model_path(model: str, config: RetrievalConfig | None = None) -> Path:
    """A model path. Shipped students in ``hierloc.models``: ``"default-fp32"``, ``"default-int8"``
    (static int8, for CPUs), and ``"default"``: fp32 when ``config`` names a GPU provider this
    onnxruntime has, else int8 (fp32 if the int8 file is absent). ``NAME@HxW`` (e.g.
    ``default@288x384``): the same choice among the graphs of input HxW (``hierloc-export resize``,
    models/README.md). Anything else is a path."""
    shipped_name = _shipped_name(model)
    if shipped_name is not None:
        name, suffix = shipped_name
        shipped = Path(str(resources.files("hierloc.models")))
        fp32 = shipped / DEFAULT_MODEL.replace(".onnx", f"{suffix}.onnx")
        cpu_only = name == "default-int8" or (name == "default" and not gpu_provider_available(config))
        path = shipped / DEFAULT_CPU_MODEL.replace("_static_int8.onnx", f"{suffix}_static_int8.onnx") if cpu_only else fp32
        if name == "default" and not path.is_file():
            path = fp32
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the retrieval model {model!r} is missing; build it with hierloc-export (models/README.md)")
        return path
    path = Path(model).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: retrieval model not found")
    return path


@dataclass
class ModelInfo:
    path: Path
    name: str
    sha256: str
    dim: int
    descriptor_space: str
    input_name: str
    output_name: str
    metadata: dict
    input_size: tuple[int, int] = EXPORTED_INPUT_SIZE  # (height, width) of the graph's input

    def map_metadata(self, pca_dim: int, whitening: float = 0.0, shrinkage: float = 0.0) -> dict:
        return {
            "model": self.name,
            "sha256": self.sha256,
            "descriptor_space": self.descriptor_space,
            "input_size": list(self.input_size),
            "dim": self.dim,
            "pca_dim": int(pca_dim),
            "whitening": float(whitening),
            "whitening_shrinkage": float(shrinkage),
            "preprocessing": self.metadata.get("hierloc.preprocessing", ""),
            "search": "inner product on PCA'd, L2-normalised descriptors",
        }


def check_model(session, path: Path, sha256: str | None = None) -> ModelInfo:
    """Refuse a model whose input, output or metadata is not hierloc's (error names the file);
    ``sha256``: of the graph's bytes, when they do not come from ``path`` as a file."""
    metadata = dict(session.get_modelmeta().custom_metadata_map)
    if metadata.get("hierloc.format") != METADATA_FORMAT:
        raise RetrievalError(
            f"{path}: not a hierloc retrieval model (metadata hierloc.format is "
            f"{metadata.get('hierloc.format')!r}, expected {METADATA_FORMAT!r}); export it with hierloc-export onnx"
        )
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or len(outputs) != 1:
        raise RetrievalError(f"{path}: expected one input and one output, got {len(inputs)} and {len(outputs)}")
    input_size = _input_size(inputs[0], metadata, path)
    try:
        dim = int(metadata["hierloc.descriptor_dim"])
    except (KeyError, ValueError):
        raise RetrievalError(f"{path}: metadata hierloc.descriptor_dim is missing or not an integer") from None
    if tuple(outputs[0].shape) != (1, dim) or outputs[0].type != "tensor(float)":
        raise RetrievalError(
            f"{path}: output {outputs[0].name!r} is {outputs[0].type} {outputs[0].shape}, "
            f"expected tensor(float) [1, {dim}] (hierloc.descriptor_dim)"
        )
    return ModelInfo(
        path=path,
        name=metadata.get("hierloc.name", path.stem),
        sha256=sha256 or sha256_file(path),
        dim=dim,
        descriptor_space=metadata.get("hierloc.descriptor_space", ""),
        input_name=inputs[0].name,
        output_name=outputs[0].name,
        metadata=metadata,
        input_size=input_size,
    )


def _input_size(graph_input, metadata: dict, path: Path) -> tuple[int, int]:
    """(height, width) of a static float 1x1xHxW input that its ``hierloc.input`` metadata (when the
    graph has it) states too: a graph whose dims were edited without ``hierloc-export resize`` would
    keep the 480x640 descriptor space under another size."""
    shape = list(graph_input.shape)
    static = len(shape) == 4 and all(isinstance(d, int) and d > 0 for d in shape)
    if not static or shape[:2] != [1, 1] or graph_input.type != "tensor(float)":
        raise RetrievalError(f"{path}: input {graph_input.name!r} is {graph_input.type} {shape}, expected a static float [1, 1, H, W]")
    try:
        stated = json.loads(metadata["hierloc.input"])["shape"] if "hierloc.input" in metadata else shape
    except (ValueError, KeyError, TypeError):
        raise RetrievalError(f"{path}: metadata hierloc.input is not JSON with a shape") from None
    if list(stated) != shape:
        raise RetrievalError(
            f"{path}: the graph's input is {shape} but its metadata hierloc.input says {stated}; "
            "change the size with hierloc-export resize (it gives the graph its own descriptor space)"
        )
    return int(shape[2]), int(shape[3])


class GlobalDescriptorModel:
    """The retrieval network in onnxruntime: ``model(image_gray) -> float32 D`` (a view).

    ``graph``: the model's bytes (a map's own graph), ``model`` then names where they come from.
    One call at a time (its buffers are its own): :class:`RetrievalPrior` serialises callers."""

    def __init__(self, config: RetrievalConfig | None = None, model: str | None = None, graph: bytes | None = None):
        import onnxruntime as ort

        self.config = config or RetrievalConfig()
        if graph is not None:
            self.path = Path(model or "<retrieval graph>")
        else:
            self.path = resolve_model_path(model or self.config.model, self.config)
        try:
            self.session = create_session(self.path, self.config, "retrieval", graph=graph)
        except SessionError as error:
            raise RetrievalError(str(error)) from None
        self.info = check_model(self.session, self.path, hashlib.sha256(graph).hexdigest() if graph is not None else None)
        self.providers = self.session.get_providers()
        height, width = self.info.input_size
        self._resized = np.empty((height, width), np.uint8)
        self._input = np.empty((1, 1, height, width), np.float32)
        self._output = np.empty((1, self.info.dim), np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input(self.info.input_name, self._input)
        self._binding.bind_ortvalue_output(self.info.output_name, ort.OrtValue.ortvalue_from_numpy(self._output))

    @property
    def dim(self) -> int:
        return self.info.dim

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The descriptor of a grayscale (or BGR) image; valid until the next call."""
        gray = to_grayscale(image)
        if gray.size == 0:
            raise ValueError("retrieval: empty image")
        height, width = self.info.input_size
        interpolation = cv2.INTER_AREA if gray.shape[1] > width else cv2.INTER_LINEAR
        cv2.resize(gray, (width, height), dst=self._resized, interpolation=interpolation)
        np.copyto(self._input[0, 0], self._resized)
        self.session.run_with_iobinding(self._binding)
        return self._output[0]


def map_retrieval_model(map, config: RetrievalConfig | None = None) -> GlobalDescriptorModel:
    """The map's own retrieval network (its ``retrieval_graph_onnx``), checked as any model and
    against the graph the map's descriptors record (``global_descriptor.sha256``)."""
    where = Path(getattr(map, "path", None) or "<map>") / f"{MAP_GRAPH}.npy"
    model = GlobalDescriptorModel(config, model=str(where), graph=np.asarray(map.arrays[MAP_GRAPH]).tobytes())
    recorded = (map.metadata.get("global_descriptor") or {}).get("sha256")
    if recorded and recorded != model.info.sha256:
        raise RetrievalError(
            f"{where}: graph sha256 {model.info.sha256[:16]}... is not the one the keyframe descriptors were "
            f"computed with ({recorded[:16]}...); retrain the map's retrieval (hierloc-export train-retrieval)"
        )
    return model


def retrieval_model_for(map, config: RetrievalConfig | None = None) -> tuple[GlobalDescriptorModel, str]:
    """``(model, source)``: the map's own graph where it has one (source ``map``), else the
    profile's model, the shipped student by default (source ``student``, the fallback)."""
    if map is not None and map.has(MAP_GRAPH):
        return map_retrieval_model(map, config), "map"
    return GlobalDescriptorModel(config), "student"


def fit_pca(descriptors: np.ndarray, pca_dim: int, whitening: float = 0.0, shrinkage: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D) and components (D x d, d = min(pca_dim, K, D)), highest variance first.

    ``whitening`` p > 0 divides component i by (var_i + shrinkage * var_max) ** (p / 2): fitted on
    the map's own keyframes, it spreads them apart in the directions they vary least, where the
    generic descriptor crowds one room's views together (issue 32: place recall@10 on tum_rpy_split
    0.60 -> 0.79 with p = 1, shrinkage 0.001). The projection costs the same; after it, every
    dimension has about the same variance (the two-stage search's coarse dims are still the
    leading ones)."""
    descriptors = np.asarray(descriptors, np.float64)
    k, d = descriptors.shape
    dim = min(int(pca_dim), k, d)
    mean = descriptors.mean(axis=0) if k else np.zeros(d)
    if dim == 0:
        return mean.astype(np.float32), np.zeros((d, 0), np.float32)
    _, singular, vt = np.linalg.svd(descriptors - mean, full_matrices=False)
    components = vt[:dim].T
    if whitening > 0:
        variance = singular[:dim] ** 2 / k
        floor = max(float(shrinkage) * float(variance.max()), 1e-12)
        components = components / (variance + floor) ** (whitening / 2.0)
    return mean.astype(np.float32), np.ascontiguousarray(components, dtype=np.float32)


def project(descriptors: np.ndarray, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    projected = (np.atleast_2d(descriptors) - mean) @ components
    norms = np.linalg.norm(projected, axis=1, keepdims=True)
    return (projected / np.maximum(norms, 1e-12)).astype(np.float32)


def add_global_descriptors(map, image_paths: list, profile: Profile, model: GlobalDescriptorModel | None = None):
    """The map with keyframe descriptors, their PCA and ``metadata["global_descriptor"]``.

    ``image_paths`` are the keyframe images in keyframe order (one per keyframe).
    """
    if len(image_paths) != map.num_keyframes:
        raise ValueError(f"add_global_descriptors: {len(image_paths)} images for {map.num_keyframes} keyframes")
    model = model or GlobalDescriptorModel(profile.retrieval)
    descriptors = np.empty((len(image_paths), model.dim), np.float32)
    thumbnails = np.empty((len(image_paths), THUMBNAIL_DIM), np.float32)
    for i, path in enumerate(image_paths):
        image = read_image(path)
        descriptors[i] = model(image)
        thumbnails[i] = thumbnail_descriptor(to_grayscale(image))
    return with_global_descriptor_arrays(map, descriptors, model.info, profile.retrieval, thumbnails)


def with_global_descriptor_arrays(map, descriptors: np.ndarray, info: ModelInfo, config: RetrievalConfig | int, thumbnails=None):
    """The map with keyframe ``descriptors`` (KxD, computed by ``info``'s model), their PCA (the
    profile's ``retrieval`` section: ``pca_dim``, ``whitening``; an int: that ``pca_dim`` with the
    default whitening) and ``metadata["global_descriptor"]`` (:func:`add_global_descriptors` once
    the descriptors exist); with ``thumbnails`` (K x 768, :func:`thumbnail_descriptor` of each
    keyframe image) also the thumbnail arrays (:func:`with_thumbnail_arrays`)."""
    if len(descriptors) != map.num_keyframes:
        raise ValueError(f"with_global_descriptor_arrays: {len(descriptors)} descriptors for {map.num_keyframes} keyframes")
    if not isinstance(config, RetrievalConfig):
        config = RetrievalConfig(pca_dim=int(config))
    result = map.with_arrays(keyframe_global_descriptors=descriptors, **_pca_arrays(descriptors, config))
    result.metadata["global_descriptor"] = {
        **info.map_metadata(result.pca_components.shape[1], config.whitening, config.whitening_shrinkage),
        **_pca_record(result, config),
    }
    return result if thumbnails is None else with_thumbnail_arrays(result, thumbnails, config)


def with_thumbnail_arrays(map, thumbnails: np.ndarray, config: RetrievalConfig):
    """The map with its keyframes' thumbnails (K x 768), their own PCA fitted on them under ``config``
    (``pca_dim``, ``whitening``, as the network's) and ``metadata["thumbnail_descriptor"]``."""
    thumbnails = np.asarray(thumbnails, np.float32)
    if thumbnails.shape != (map.num_keyframes, THUMBNAIL_DIM):
        raise ValueError(f"with_thumbnail_arrays: thumbnails of shape {thumbnails.shape}, expected ({map.num_keyframes}, {THUMBNAIL_DIM})")
    pca = _pca_arrays(thumbnails, config)
    result = map.with_arrays(
        keyframe_thumbnail=thumbnails,
        thumbnail_pca_mean=pca["pca_mean"],
        thumbnail_pca_components=pca["pca_components"],
        keyframe_thumbnail_pca=pca["keyframe_global_pca"],
    )
    result.metadata["thumbnail_descriptor"] = {
        "kind": THUMBNAIL_KIND,
        "dim": THUMBNAIL_DIM,
        "pca_dim": int(pca["pca_components"].shape[1]),
        "whitening": float(config.whitening),
        "whitening_shrinkage": float(config.whitening_shrinkage),
    }
    return result


def thumbnail_arrays_with(map, added: np.ndarray) -> dict:
    """The map's four thumbnail arrays with keyframes' thumbnails ``added`` (N x 768) appended, projected
    by the map's own thumbnail PCA (as new keyframes' global descriptors are: ``map update``, ``merge``)."""
    added = np.asarray(added, np.float32).reshape(-1, THUMBNAIL_DIM)
    mean, components = np.asarray(map.thumbnail_pca_mean), np.asarray(map.thumbnail_pca_components)
    return {
        "keyframe_thumbnail": np.concatenate([np.asarray(map.keyframe_thumbnail), added]),
        "thumbnail_pca_mean": mean,
        "thumbnail_pca_components": components,
        "keyframe_thumbnail_pca": np.concatenate([np.asarray(map.keyframe_thumbnail_pca), project(added, mean, components)]),
    }


def keyframe_thumbnails(image_paths) -> np.ndarray:
    """K x 768: the thumbnail descriptor of each image (:func:`hierloc.localize.thumbnail.thumbnail_descriptor`)."""
    out = np.empty((len(image_paths), THUMBNAIL_DIM), np.float32)
    for i, path in enumerate(image_paths):
        out[i] = thumbnail_descriptor(to_grayscale(read_image(path)))
    return out


def _pca_arrays(descriptors: np.ndarray, config: RetrievalConfig) -> dict:
    mean, components = fit_pca(descriptors, config.pca_dim, float(config.whitening), float(config.whitening_shrinkage))
    projected = project(descriptors, mean, components) if len(descriptors) else np.zeros((0, components.shape[1]), np.float32)
    return {"pca_mean": mean, "pca_components": components, "keyframe_global_pca": projected}


def _pca_record(map, config: RetrievalConfig) -> dict:
    return {
        "pca_dim": int(map.pca_components.shape[1]),
        "whitening": float(config.whitening),
        "whitening_shrinkage": float(config.whitening_shrinkage),
    }


def refit_global_pca(map, config: RetrievalConfig, thumbnails: np.ndarray | None = None):
    """The map with its keyframe descriptors' PCA fitted again under ``config`` (``pca_dim``,
    ``whitening``): from the raw descriptors it stores, no image and no network (a map built before
    whitening gains it this way). The descriptors' model record is kept. The thumbnails' PCA too,
    from ``thumbnails`` (K x 768, :func:`keyframe_thumbnails`: how a map built before them gains
    them) or else from the map's own ``keyframe_thumbnail``."""
    where = getattr(map, "path", None) or "<map>"
    if not map.has("keyframe_global_descriptors") or not map.metadata.get("global_descriptor"):
        raise RetrievalError(f"{where}: the map has no keyframe_global_descriptors to fit a PCA on; rebuild it with retrieval")
    descriptors = np.asarray(map.keyframe_global_descriptors, np.float32)
    result = map.with_arrays(**_pca_arrays(descriptors, config))
    result.metadata["global_descriptor"] = {**map.metadata["global_descriptor"], **_pca_record(result, config)}
    if thumbnails is None and map.has("keyframe_thumbnail"):
        thumbnails = map.keyframe_thumbnail
    return result if thumbnails is None else with_thumbnail_arrays(result, thumbnails, config)


def check_map_fits_model(map, info: ModelInfo) -> None:
    """Refuse a map whose descriptors did not come from this model's descriptor space."""
    where = getattr(map, "path", None) or "<map>"
    for name in ("keyframe_global_pca", "pca_mean", "pca_components"):
        if not map.has(name):
            raise RetrievalError(
                f"{where}: the map has no {name}; rebuild it with keyframe global descriptors "
                "(hierloc map build computes them with the profile's retrieval model)"
            )
    recorded = map.metadata.get("global_descriptor") or {}
    if int(map.pca_mean.shape[0]) != info.dim or int(recorded.get("dim", info.dim)) != info.dim:
        raise RetrievalError(
            f"{where}: the map's global descriptors have dimension {int(map.pca_mean.shape[0])}, the model {info.path} outputs {info.dim}"
        )
    size = tuple(recorded.get("input_size", EXPORTED_INPUT_SIZE))
    if size != tuple(info.input_size):
        shipped = "default" if size == EXPORTED_INPUT_SIZE else f"default@{size[0]}x{size[1]}"
        raise RetrievalError(
            f"{where}: the map's descriptors were computed at a {size[0]}x{size[1]} network input, the model "
            f"{info.path} takes {info.input_size[0]}x{info.input_size[1]}; set retrieval.model to the map's size "
            f"(the shipped student's: {shipped}) or rebuild the map's descriptors with this model"
        )
    space = recorded.get("descriptor_space", "")
    if space and info.descriptor_space and space != info.descriptor_space:
        raise RetrievalError(
            f"{where}: the map's descriptors come from model {recorded.get('model')!r} "
            f"(descriptor space {space}), not from {info.path} ({info.name}, {info.descriptor_space}); "
            "rebuild the map's descriptors with this model or set retrieval.model to the map's"
        )
    if not space and recorded.get("sha256") and recorded["sha256"] != info.sha256:
        raise RetrievalError(
            f"{where}: the map's descriptors come from a model with sha256 {recorded['sha256']}, not {info.path} ({info.sha256})"
        )


class GlobalIndex:
    """Top-N keyframes by inner product on PCA'd, L2-normalised descriptors."""

    def __init__(self, keyframe_pca: np.ndarray, config: RetrievalConfig | None = None):
        config = config or RetrievalConfig()
        self.database = np.ascontiguousarray(keyframe_pca, dtype=np.float32)
        count, dim = self.database.shape
        self.exhaustive = count <= config.exhaustive_max_keyframes or dim <= config.coarse_dim
        self.shortlist = int(config.shortlist)
        self.coarse = None if self.exhaustive else CoarseCodes(self.database[:, : config.coarse_dim])  # int8: a quarter of the reads
        if self.coarse is not None:
            self.coarse.warm_up()
        self._scores = np.empty(count, np.float32)
        self._negated = np.empty(count, np.float32)  # argpartition's key (the best scores smallest), no per-query copy

    def __len__(self) -> int:
        return len(self.database)

    def search(self, query: np.ndarray, num: int) -> np.ndarray:
        count = len(self.database)
        num = min(int(num), count)
        if num <= 0:
            return np.zeros(0, np.int32)
        # numpy's own loop (einsum), not BLAS: one thread whatever the process's BLAS threads. Two
        # OpenBLAS threads on a shared 2-core machine took 32 ms for the 100k x 64 product that one
        # thread does in 0.8 (issue 29; the serving profile's one thread is the matcher's choice).
        query = np.ascontiguousarray(query, dtype=np.float32)
        if self.exhaustive:
            candidates = None
            scores = np.einsum("ij,j->i", self.database, query, out=self._scores)
        else:
            coarse = self.coarse.scores(query, self._scores)
            keep = min(max(self.shortlist, num), count)
            candidates = np.argpartition(np.negative(coarse, out=self._negated), keep - 1)[:keep]
            scores = np.einsum("ij,j->i", self.database[candidates], query)
        if num < len(scores):
            top = np.argpartition(np.negative(scores, out=self._negated[: len(scores)]), num - 1)[:num]
        else:
            top = np.arange(len(scores))
        # best first; equal scores keep the lower keyframe index first
        keys = candidates[top] if candidates is not None else top
        order = np.lexsort((keys, -scores[top]))
        return keys[order].astype(np.int32)


class RetrievalPrior:
    """``prior_frames(image_gray, num)``: the ``num`` keyframes most similar to the image.

    ``last_timings``: milliseconds of the last call, ``network`` and ``global_search`` (with the thumbnail
    where it is fused). ``descriptor_source``: ``map`` (the map's own graph, issue 32) or ``student`` (the
    fallback); ``similarity``: that, with ``+thumbnail@W`` where the thumbnail is fused (weight W), or
    ``+thumbnail:adaptive`` (each query's weights, :class:`~hierloc.localize.thumbnail.AdaptiveIndex`).
    Thread-safe: calls from several threads (a background retrieval beside tracking) take turns.
    """

    def __init__(self, map, profile: Profile, model: GlobalDescriptorModel | None = None):
        self.map = map
        self.config = profile.retrieval
        if model is None:
            model, self.descriptor_source = retrieval_model_for(map, self.config)
        else:
            self.descriptor_source = "given"
        self.model = model
        self._alone: GlobalDescriptorModel | None = None  # alone(): made when the cascade first needs it
        self._lock = threading.Lock()
        self.fusion = self._thumbnail_fusion(map)  # none, fixed or adaptive
        self.thumbnail_weight = float(self.config.thumbnail_weight) if self.fusion == "fixed" else 0.0
        suffix = {"none": "", "fixed": f"+thumbnail@{self.thumbnail_weight:g}", "adaptive": "+thumbnail:adaptive"}
        self.similarity = self.descriptor_source + suffix[self.fusion]
        if map.num_keyframes == 0:
            self.index = GlobalIndex(np.zeros((0, 1), np.float32), self.config)
            self.mean = np.zeros(self.model.dim, np.float32)
            self.components = np.zeros((self.model.dim, 1), np.float32)
        else:
            check_map_fits_model(map, self.model.info)
            self.mean = np.ascontiguousarray(map.pca_mean, np.float32)
            self.components = np.ascontiguousarray(map.pca_components, np.float32)
            database = map.keyframe_global_pca
            if self.fusion != "none":
                self.thumb_mean = np.ascontiguousarray(map.thumbnail_pca_mean, np.float32)
                self.thumb_components = np.ascontiguousarray(map.thumbnail_pca_components, np.float32)
                self._thumb_projected = np.empty(self.thumb_components.shape[1], np.float32)
            if self.fusion == "fixed":
                database = fused_database(database, map.keyframe_thumbnail_pca, self.thumbnail_weight, self.config.coarse_dim)
            if self.fusion == "adaptive":  # the two similarities apart, weighed per query
                self.index = AdaptiveIndex(database, map.keyframe_thumbnail_pca, self.config)
            else:
                self.index = GlobalIndex(database, self.config)
        self._projected = np.empty(self.components.shape[1], np.float32)
        self._fused = np.empty(self.index.database.shape[1], np.float32) if self.fusion == "fixed" else None
        self.last_timings: dict[str, float] = {}

    def _thumbnail_fusion(self, map) -> str:
        """``adaptive`` (``retrieval.thumbnail_fusion``), ``fixed`` (a ``thumbnail_weight`` > 0) or ``none``: for an
        empty map, or one without the thumbnail arrays (the network alone, said once)."""
        if self.config.thumbnail_fusion == "adaptive":
            fusion, setting = "adaptive", "retrieval.thumbnail_fusion adaptive"
        else:
            fusion, setting = (
                ("fixed" if self.config.thumbnail_weight else "none"),
                f"retrieval.thumbnail_weight {self.config.thumbnail_weight:g}",
            )
        if fusion != "none" and map.num_keyframes and not all(map.has(name) for name in THUMBNAIL_ARRAYS):
            where = getattr(map, "path", None) or "<map>"
            logger.info(
                f"{where}: no keyframe thumbnails (a map built before them): retrieval by the network alone, not fused "
                f"with the thumbnail ({setting}); hierloc map refit-retrieval --images adds them"
            )
            return "none"
        return fusion if map.num_keyframes else "none"

    def _project(self, raw: np.ndarray) -> np.ndarray:
        return _project_into(raw, self.mean, self.components, self._projected)

    def alone(self) -> GlobalDescriptorModel:
        """The network as it runs with nothing beside it (``retrieval.cascade``'s second pass): the same graph
        in a session with every usable core, made once; a given model, or one with those threads already, is its own."""
        if self._alone is None:
            from ..threads import usable_cores

            cores = usable_cores()
            own = self.descriptor_source == "given" or int(self.config.threads) == cores
            self._alone = self.model if own else retrieval_model_for(self.map, replace(self.config, threads=cores))[0]
        return self._alone

    def release_alone(self) -> None:
        """Drops :meth:`alone`'s own session (the caller runs no first pass: nothing asks for it); made again if asked."""
        with self._lock:
            self._alone = None

    def prior_frames(self, image_gray: np.ndarray, num: int | None = None, alone: bool = False) -> np.ndarray:
        """``alone``: the network runs in :meth:`alone`'s session (nothing else runs beside it)."""
        num = int(self.config.num_prior_frames if num is None else num)
        with self._lock:  # the model's and the projection's buffers are shared
            start = time.perf_counter()
            raw = (self.alone() if alone else self.model)(image_gray)
            network = time.perf_counter()
            if len(self.index) == 0:
                frames = np.zeros(0, np.int32)
            elif self.fusion != "none":
                thumb = thumbnail_descriptor(to_grayscale(image_gray))
                thumb = _project_into(thumb, self.thumb_mean, self.thumb_components, self._thumb_projected)
                if self.fusion == "adaptive":
                    frames = self.index.search(self._project(raw), thumb, num)
                else:
                    query = fused_query(self._project(raw), thumb, self.config.coarse_dim, out=self._fused)
                    frames = self.index.search(query, num)
            else:
                frames = self.index.search(self._project(raw), num)
            end = time.perf_counter()
            self.last_timings = {"network": (network - start) * 1e3, "global_search": (end - network) * 1e3}
        return frames


def _project_into(raw: np.ndarray, mean: np.ndarray, components: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``raw``'s PCA projection, L2-normalised, into the preallocated ``out`` (a query's, every frame)."""
    np.dot(raw - mean, components, out=out)
    out /= max(float(np.linalg.norm(out)), 1e-12)
    return out
