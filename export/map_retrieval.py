"""A retrieval that learns its map (issue 32): ``hierloc-export train-retrieval MAP --images DIR --out NEWMAP``.

The map itself is the supervision, no labels: two keyframes that observe many of the same points
see the same place (positives), two that share none do not (negatives). The shipped student's
encoder runs once per keyframe image and per augmented copy of it (ONNX Runtime, the very graph the
robot runs, its encoder output exposed as a second output); only the head (NetVLAD and the
projection, the student's initial values) is trained, in torch, with a multi-positive contrastive
loss of augmented keyframes (a robot's queries: other viewpoints, roll, blur, exposure) against the
clean keyframes' descriptors (a memory bank, refreshed every few steps). The trained head goes back
into a copy of the same ONNX graph (same operators, same cost a frame), stored in the new map as
``retrieval_graph_onnx`` (checked at load like every array); the keyframe descriptors and their PCA
are recomputed with it. The map's queries are never seen: only its keyframe images are read.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import numpy_helper
from torch import nn

from hierloc.log import Progress, get_logger

from .onnx_export import read_retrieval_graph
from .student import NetVLAD

logger = get_logger("export")

HEAD_WEIGHTS = ("netvlad.assign.weight", "netvlad.assign.bias", "projection.weight", "projection.bias")
ENCODER_OUTPUT = "hierloc_encoder_features"


@dataclass
class TrainConfig:
    steps: int = 300
    batch_size: int = 32
    lr: float = 1e-4
    temperature: float = 0.05
    positive_share: float = 0.2  # a positive observes >= this share of its points in the anchor
    negative_share: float = 0.0  # a negative: at most this share (0: none at all)
    augmentations: int = 2  # augmented copies of each keyframe image (the encoder runs 1 + this many times)
    refresh_every: int = 10  # steps between recomputing the clean keyframes' descriptors
    seed: int = 0
    loss: str = "each"  # contrastive_loss's kind
    self_positive: bool = False  # the anchor's own clean image as a positive too (measured worse)

    def to_dict(self) -> dict:
        return asdict(self)


# --- supervision from covisibility -----------------------------------------------------------------
def shared_points(map) -> np.ndarray:
    """K x K int64: how many map points keyframes i and j both observe (diagonal: i's own points)."""
    count = map.num_keyframes
    shared = np.zeros((count, count), np.int64)
    indptr = np.asarray(map.point_obs_indptr)
    keyframes = np.asarray(map.point_obs_keyframe)
    lengths = np.diff(indptr)
    for length in np.unique(lengths):
        if length == 0:
            continue
        starts = indptr[:-1][lengths == length]
        tracks = keyframes[starts[:, None] + np.arange(length)[None, :]]  # points x length
        for a in range(length):
            for b in range(length):
                np.add.at(shared, (tracks[:, a], tracks[:, b]), 1)
    return shared


def covisibility_supervision(map, positive_share: float = 0.2, negative_share: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(positives, negatives)``, K x K bool. Keyframe j is a positive of anchor i when at least
    ``positive_share`` of j's points are observed by i too (as place recall asks of a prior frame:
    share 20 % of its points with the place); a negative when they share no point, or at most
    ``negative_share`` of j's points (a keyframe of the same room facing elsewhere). A keyframe is
    neither its own positive nor its own negative; pairs in between are left out of the loss."""
    shared = shared_points(map)
    own = np.diag(shared).astype(np.float64)
    positives = (shared >= positive_share * own[None, :]) & (shared > 0)
    negatives = (shared == 0) | (shared <= negative_share * own[None, :])
    np.fill_diagonal(positives, False)
    np.fill_diagonal(negatives, False)
    return positives, negatives


# --- augmentations: what a robot's query differs by -------------------------------------------------
def augment(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A network-sized uint8 image seen otherwise: shifted and zoomed (viewpoint), rolled, exposed and
    blurred differently; each drawn from ``rng``."""
    height, width = gray.shape
    scale = rng.uniform(0.7, 1.0)
    crop_w, crop_h = int(width * scale), int(height * scale)
    x0 = int(rng.integers(0, width - crop_w + 1))
    y0 = int(rng.integers(0, height - crop_h + 1))
    angle = rng.uniform(-15.0, 15.0)
    centre = (x0 + crop_w / 2.0, y0 + crop_h / 2.0)
    rotation = cv2.getRotationMatrix2D(centre, angle, 1.0 / scale)
    rotation[:, 2] += (width / 2.0 - centre[0], height / 2.0 - centre[1])
    out = cv2.warpAffine(gray, rotation, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gamma, gain = rng.uniform(0.6, 1.6), rng.uniform(0.6, 1.3)
    out = np.clip(255.0 * gain * (out / 255.0) ** gamma, 0, 255)
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.8, 2.5))
    return out.astype(np.uint8)


# --- the ONNX graph: its encoder output, its head ------------------------------------------------
def encoder_output_name(model: onnx.ModelProto) -> str:
    """The tensor NetVLAD reads: the input of the first ``/netvlad/`` node (fp32 or static int8 graph)."""
    for node in model.graph.node:
        if node.name.startswith("/netvlad/") or any(o.startswith("/netvlad/") for o in node.output):
            return node.input[0]
    raise ValueError("the retrieval graph has no /netvlad/ node: not a MobileNetVLAD export")


def head_initializers(model: onnx.ModelProto, clusters: int, dim: int) -> dict[str, np.ndarray]:
    """The head's weights in the graph: assignment, projection, and the centroids (the only
    1 x clusters x dim initializer)."""
    found = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    missing = [n for n in HEAD_WEIGHTS if n not in found]
    if missing:
        raise ValueError(f"the retrieval graph lacks {', '.join(missing)}: not a MobileNetVLAD export")
    centroids = [n for n, v in found.items() if v.shape == (1, clusters, dim)]
    if len(centroids) != 1:
        raise ValueError(f"the retrieval graph has {len(centroids)} candidate NetVLAD centroid tensors, expected 1")
    weights = {n: found[n] for n in HEAD_WEIGHTS}
    weights["centroids"] = found[centroids[0]]
    weights["_centroids_name"] = centroids[0]
    return weights


class Head(nn.Module):
    """NetVLAD + projection + L2, as in :class:`hierloc_export.student.MobileNetVLAD`."""

    def __init__(self, weights: dict):
        super().__init__()
        clusters, dim = weights["netvlad.assign.weight"].shape[:2]
        self.netvlad = NetVLAD(dim, clusters)
        self.projection = nn.Linear(dim * clusters, weights["projection.weight"].shape[0])
        with torch.no_grad():
            self.netvlad.assign.weight.copy_(torch.from_numpy(weights["netvlad.assign.weight"].copy()))
            self.netvlad.assign.bias.copy_(torch.from_numpy(weights["netvlad.assign.bias"].copy()))
            self.netvlad.centroids.copy_(torch.from_numpy(weights["centroids"].reshape(clusters, dim).copy()))
            self.projection.weight.copy_(torch.from_numpy(weights["projection.weight"].copy()))
            self.projection.bias.copy_(torch.from_numpy(weights["projection.bias"].copy()))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.projection(self.netvlad(features)), dim=1)


def graph_with_head(model: onnx.ModelProto, head: Head, centroids_name: str, metadata: dict) -> onnx.ModelProto:
    """A copy of ``model`` with ``head``'s weights in place of its own and ``metadata`` set."""
    trained = {
        "netvlad.assign.weight": head.netvlad.assign.weight,
        "netvlad.assign.bias": head.netvlad.assign.bias,
        "projection.weight": head.projection.weight,
        "projection.bias": head.projection.bias,
        centroids_name: head.netvlad.centroids[None],
    }
    out = onnx.ModelProto()
    out.CopyFrom(model)
    for initializer in out.graph.initializer:
        if initializer.name in trained:
            value = trained[initializer.name].detach().numpy().astype(np.float32).reshape(tuple(initializer.dims))
            initializer.CopyFrom(numpy_helper.from_array(value, initializer.name))
    own = {p.key: p for p in out.metadata_props}
    for key, value in metadata.items():
        if key in own:
            own[key].value = value
        else:
            out.metadata_props.add(key=key, value=value)
    return out


def encoder_session(model: onnx.ModelProto, threads: int):
    """An ONNX Runtime session of ``model`` with its encoder output exposed (``ENCODER_OUTPUT``)."""
    import onnxruntime as ort

    exposed = onnx.ModelProto()
    exposed.CopyFrom(model)
    name = encoder_output_name(exposed)
    exposed.graph.node.append(onnx.helper.make_node("Identity", [name], [ENCODER_OUTPUT]))
    exposed.graph.output.append(onnx.helper.make_tensor_value_info(ENCODER_OUTPUT, onnx.TensorProto.FLOAT, None))
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(exposed.SerializeToString(), options, providers=["CPUExecutionProvider"])


def to_network_input(gray: np.ndarray) -> np.ndarray:
    from .student import to_input

    return to_input(gray)[None, None]


def encode_keyframes(session, images: list[Path], config: TrainConfig, progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(features, descriptors)``: float16 K x (1 + augmentations) x C x H x W encoder features
    (view 0 the clean image) and the graph's own K x D descriptors of the clean images."""
    from hierloc.images import read_image, to_grayscale

    rng = np.random.default_rng(config.seed)
    input_name = session.get_inputs()[0].name
    height, width = session.get_inputs()[0].shape[2:]  # 480x640, or a resized graph's (hierloc-export resize)
    views = 1 + config.augmentations
    features = descriptors = None
    bar = Progress(len(images) * views, "train-retrieval: encoder", enabled=progress, logger=logger)
    for k, path in enumerate(images):
        gray = to_grayscale(read_image(path))
        clean = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA if gray.shape[1] > width else cv2.INTER_LINEAR)
        for v in range(views):
            image = clean if v == 0 else augment(clean, rng)
            descriptor, encoded = session.run(None, {input_name: image.astype(np.float32)[None, None]})
            if features is None:
                features = np.empty((len(images), views, *encoded.shape[1:]), np.float16)
                descriptors = np.empty((len(images), descriptor.shape[1]), np.float32)
            features[k, v] = encoded[0]
            if v == 0:
                descriptors[k] = descriptor[0]
            bar.update(1)
    return features, descriptors


# --- training ---------------------------------------------------------------------------------------
def _embed(head: Head, features: np.ndarray, batch: int = 64) -> torch.Tensor:
    with torch.no_grad():
        parts = [head(torch.from_numpy(features[i : i + batch].astype(np.float32))) for i in range(0, len(features), batch)]
    return torch.cat(parts)


def feature_crop(x: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """A random window of the feature maps (80-100 % of each side): a viewpoint shift at no cost."""
    height, width = x.shape[2:]
    h = int(rng.integers(int(0.8 * height), height + 1))
    w = int(rng.integers(int(0.8 * width), width + 1))
    y0, x0 = int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))
    return x[:, :, y0 : y0 + h, x0 : x0 + w]


def contrastive_loss(logits: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, kind: str = "each") -> torch.Tensor:
    """``each``: every positive must outrank the negatives, -log(e^p / (e^p + sum e^n)) averaged over
    the (anchor, positive) pairs (the hard positives count: another viewpoint of the place);
    ``any``: the multi-positive softmax, which the easiest positive (a neighbour in time) satisfies."""
    negatives = torch.logsumexp(logits.masked_fill(~negative, -1e9), dim=1, keepdim=True)
    if kind == "any":
        positives = torch.logsumexp(logits.masked_fill(~positive, -1e9), dim=1, keepdim=True)
        return F.softplus(negatives - positives).mean()
    pairs = F.softplus(negatives - logits)
    return (pairs * positive).sum() / positive.sum().clamp(min=1)


def train_head(head: Head, features: np.ndarray, positives: np.ndarray, negatives: np.ndarray, config: TrainConfig, progress: bool) -> dict:
    """Train ``head`` in place; returns the loss at the start and end and the anchors used."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed + 1)
    count, views = features.shape[:2]
    # An anchor needs a keyframe to pull and one to push away. Its own clean image is neither: a
    # query never has its own keyframe, and with it the loss falls to recognising the image itself.
    own = np.eye(count, dtype=bool) if config.self_positive else np.zeros((count, count), bool)
    anchors = np.flatnonzero(negatives.any(axis=1) & (positives | own).any(axis=1))
    if len(anchors) == 0:
        raise ValueError("no keyframe has both a covisible keyframe and one sharing no point: nothing to learn from covisibility")
    positive = torch.from_numpy(positives | own)
    negative = torch.from_numpy(negatives)
    optimiser = torch.optim.Adam(head.parameters(), lr=config.lr)
    clean = np.ascontiguousarray(features[:, 0])
    losses = []
    bank = None
    bar = Progress(config.steps, "train-retrieval: steps", enabled=progress, logger=logger)
    for step in range(config.steps):
        if step % config.refresh_every == 0:
            bank = _embed(head, clean)
        batch = rng.choice(anchors, size=min(config.batch_size, len(anchors)), replace=False)
        view = rng.integers(1, views, size=len(batch)) if views > 1 else np.zeros(len(batch), np.int64)
        x = feature_crop(torch.from_numpy(features[batch, view].astype(np.float32)), rng)
        logits = head(x) @ bank.T / config.temperature
        rows = torch.from_numpy(batch)
        loss = contrastive_loss(logits, positive[rows], negative[rows], config.loss)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
        bar.update(1, f"loss {losses[-1]:.3f}")
    head_count = min(20, len(losses))
    return {
        "loss_first": round(float(np.mean(losses[:head_count])), 4),
        "loss_last": round(float(np.mean(losses[-head_count:])), 4),
        "anchors": int(len(anchors)),
    }


# --- the verb ---------------------------------------------------------------------------------------
def train_map_retrieval(
    map_path,
    images_dir,
    out,
    base: str = "default",
    config: TrainConfig | None = None,
    threads: int = 2,
    progress: bool = True,
    retrieval_config=None,
) -> dict:
    """Train ``map_path``'s retrieval on its keyframes (images under ``images_dir``) and save the map
    with its own graph and recomputed descriptors to ``out`` (atomically; ``map_path`` untouched)."""
    from hierloc.config import RetrievalConfig
    from hierloc.formats.inputs import inside_folder
    from hierloc.localize.retrieval import GlobalDescriptorModel, resolve_model_path, with_global_descriptor_arrays
    from hierloc.map import Map
    from hierloc.map.store import check_can_save

    config = config or TrainConfig()
    retrieval_config = retrieval_config or RetrievalConfig()  # the keyframe descriptors' PCA and whitening
    map_path, out, images_dir = Path(map_path), Path(out), Path(images_dir)
    if out.resolve() == map_path.resolve():
        raise ValueError(f"--out {out}: the same folder as MAP; write the trained map elsewhere (MAP stays untouched)")
    if not images_dir.is_dir():
        raise ValueError(f"{images_dir}: image folder not found")
    check_can_save(out)
    if threads < 1:
        raise ValueError(f"--threads {threads}: at least 1")
    base_path = resolve_model_path(base, RetrievalConfig(providers=["cpu"]))
    model = read_retrieval_graph(base_path, "--base")  # before the map and any image: a wrong --base fails first
    try:
        encoder_output_name(model)
    except ValueError as error:
        raise ValueError(f"{base_path}: --base: {error}") from None
    torch.set_num_threads(threads)
    started = time.perf_counter()
    map = Map.load(map_path)
    if map.num_keyframes < 2:
        raise ValueError(f"{map_path}: {map.num_keyframes} keyframe(s); training needs at least two")
    images = [inside_folder(images_dir, name, "--images") for name in map.keyframe_names]
    absent = [p for p in images if not p.is_file()]
    if absent:
        raise ValueError(f"{absent[0]}: keyframe image not found ({len(absent)} of {len(images)} missing under {images_dir})")
    positives, negatives = covisibility_supervision(map, config.positive_share)
    features, base_descriptors = encode_keyframes(encoder_session(model, threads), images, config, progress)
    weights = head_initializers(model, *_clusters_dim(model, features))
    head = Head(weights)
    parity = float(np.min(np.sum(_embed(head, np.ascontiguousarray(features[:8, 0])).numpy() * base_descriptors[:8], axis=1)))
    if parity < 0.999:
        raise ValueError(f"{base_path}: the torch head does not reproduce the graph's descriptors (cosine {parity:.4f})")
    encoded_s = time.perf_counter() - started
    training = train_head(head, features, positives, negatives, config, progress)
    trained_s = time.perf_counter() - started - encoded_s
    digest = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in head.parameters())).hexdigest()[:16]
    record = {
        "base": base_path.name,
        "map": str(map_path),
        "keyframes": map.num_keyframes,
        "config": config.to_dict(),
        **training,
        "positive_pairs": int(positives.sum()),
        "negative_pairs": int(negatives.sum()),
    }
    metadata = {
        "hierloc.name": f"{base_path.stem}+map",
        "hierloc.descriptor_space": f"map-trained:{digest}",
        "hierloc.map_training": json.dumps(record),
    }
    graph = graph_with_head(model, head, weights["_centroids_name"], metadata).SerializeToString()
    runtime_model = GlobalDescriptorModel(
        RetrievalConfig(providers=["cpu"], threads=threads), model=f"{out}/retrieval_graph_onnx.npy", graph=graph
    )
    descriptors = np.stack([runtime_model(_read_gray(p)).copy() for p in images])
    trained = map.with_arrays(retrieval_graph_onnx=np.frombuffer(graph, np.uint8))
    trained = with_global_descriptor_arrays(trained, descriptors, runtime_model.info, retrieval_config)
    trained.metadata["global_descriptor"]["trained_on_map"] = record
    trained.save(out)
    # times after the graph: its bytes are the same for the same map, base and seed
    record["encoder_s"], record["training_s"] = round(encoded_s, 1), round(trained_s, 1)
    record["total_s"] = round(time.perf_counter() - started, 1)
    record["out"] = str(out)
    logger.info("train-retrieval: %s", json.dumps(record))
    return record


def _clusters_dim(model: onnx.ModelProto, features: np.ndarray) -> tuple[int, int]:
    found = {i.name: i for i in model.graph.initializer}
    if "netvlad.assign.weight" not in found:
        raise ValueError("the retrieval graph lacks netvlad.assign.weight: not a MobileNetVLAD export")
    clusters, dim = list(found["netvlad.assign.weight"].dims)[:2]
    if dim != features.shape[2]:
        raise ValueError(f"the encoder outputs {features.shape[2]} channels, NetVLAD expects {dim}")
    return int(clusters), int(dim)


def _read_gray(path: Path) -> np.ndarray:
    from hierloc.images import read_image, to_grayscale

    return to_grayscale(read_image(path))
