"""Distillation: train MobileNetVLAD to reproduce a teacher's descriptors on unlabelled images.

The loss is the MSE between the student's and the teacher's L2-normalised descriptors (summed
over dimensions, i.e. ||s - t||^2 = 2 - 2 cos), as in Sarlin et al.: no labels, no triplets.

To fit a CPU budget of minutes, the encoder blocks before ``trainable_from`` keep their ImageNet
weights and are run once per image (and per augmented copy) with onnxruntime at the full
480x640 input; their outputs are cached in ``RUN/cache/``. Training then updates the remaining
encoder blocks, NetVLAD and the projection on the cached features. With ``trainable_from=0``
the whole network trains on augmented images decoded on the fly (slow on a CPU). ``input_size``
(480x640 by default) is the size the images are resized to for the trunk: a head distilled at a
smaller input (288x384) serves the graph that ``hierloc-export resize`` makes of the export;
``init_head`` starts NetVLAD and the projection from an exported graph's (fine-tuning the shipped head
there) instead of the initialisation below.

The default, ``trainable_from=18``, trains no encoder block: NetVLAD (centroids from k-means of
the encoder's features, as NetVLAD initialises) and the projection (started by ridge regression
onto the teacher's descriptors) learn on the cached 15x20x320 features.

A run directory holds ``config.json``, ``targets.npz`` (teacher descriptors + image names),
``teacher.npz`` (when DenseVLAD was fitted here), ``cache/``, ``checkpoint.pt`` (state_dicts,
saved atomically after every epoch, loaded with ``weights_only=True``), ``best.pt`` (lowest
held-out loss) and ``log.jsonl`` (one JSON line an epoch: train and held-out loss).
Running the same command again resumes after the last completed epoch.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from hierloc.atomic import write_atomic, write_json_atomic, write_npz_atomic
from hierloc.images import IMAGE_SUFFIXES, read_image

from .onnx_export import export_graph
from .student import INPUT_HEIGHT, INPUT_WIDTH, MobileNetVLAD, StudentConfig, load_imagenet_features, read_torch_file, to_input
from .teacher import teacher_targets


@dataclass
class DistillConfig:
    width: float = 1.0
    clusters: int = 32
    # encoder blocks >= this index are trained; 18: none (the encoder stays ImageNet's, NetVLAD and
    # the projection train on cached features: minutes on a CPU); 17: also the 320-channel block
    trainable_from: int = 18
    augmentations: int = 2  # augmented copies per image, besides the clean one
    # height, width of the trunk's input: the runtime graph's (hierloc-export resize), not the export's 480x640
    input_size: list[int] = field(default_factory=lambda: [INPUT_HEIGHT, INPUT_WIDTH])
    init_head: str = ""  # an exported graph whose NetVLAD and projection start the run ("": k-means and ridge)
    epochs: int = 30
    batch_size: int = 32
    lr: float = 1e-3  # NetVLAD and projection
    encoder_lr: float = 1e-4  # trainable encoder blocks
    weight_decay: float = 1e-4
    validation_fraction: float = 0.05
    seed: int = 0
    weights: str = ""  # ImageNet MobileNetV2 .pt; "" trains from random weights
    slice_weights: bool = False  # width < 1: start from the leading channels of the 1.0 weights
    teacher: str = "densevlad"
    images: list[str] = field(default_factory=list)
    images_per_folder: int = 0  # 0: all
    excluded_queries: list[str] = field(default_factory=list)


# --- data -----------------------------------------------------------------------------------
def query_names(dataset_dir: Path) -> set[str]:
    """Image names listed in DATASET/queries_with_intrinsics.txt (never trained on)."""
    listing = Path(dataset_dir) / "queries_with_intrinsics.txt"
    if not listing.is_file():
        raise FileNotFoundError(f"{listing}: no query list (needed to exclude the queries)")
    names = set()
    for line in listing.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            names.add(line.split()[0])
    return names


def collect_images(folders: list[str], excluded_datasets: list[str] = (), per_folder: int = 0) -> list[tuple[Path, str]]:
    """Image files under ``folders`` (recursive, sorted), minus the excluded datasets' queries.

    ``per_folder`` > 0 keeps at most that many of each folder, evenly spaced.
    """
    # by resolved path: query names are relative to DATASET/images/ (e.g. P8/0000.jpg), and a
    # bare file name would also drop same-named map images of other folders
    excluded: set[Path] = set()
    for dataset in excluded_datasets:
        excluded |= {(Path(dataset) / "images" / n).resolve() for n in query_names(Path(dataset))}
    images = []
    for folder in folders:
        root = Path(folder)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: image folder not found")
        found = [p for p in sorted(root.rglob("*")) if p.suffix.lower() in IMAGE_SUFFIXES and p.resolve() not in excluded]
        if per_folder and len(found) > per_folder:
            found = [found[i] for i in np.linspace(0, len(found) - 1, per_folder).round().astype(int)]
        images += [(path, f"{root.parent.name}/{root.name}/{path.relative_to(root).as_posix()}") for path in found]
    if not images:
        raise ValueError(f"no images found under {folders}")
    return images


def augment(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric and mild geometric change of a float image at the trunk's input size (targets stay clean)."""
    h, w = image.shape
    scale = rng.uniform(0.85, 1.0)
    ch, cw = int(h * scale * rng.uniform(0.95, 1.05)), int(w * scale)
    ch = min(ch, h)
    y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    out = cv2.resize(image[y : y + ch, x : x + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    out = np.clip(out * rng.uniform(0.7, 1.3) + rng.uniform(-30, 30), 0, 255)
    out = 255.0 * (out / 255.0) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.5))
    out = out + rng.normal(0.0, rng.uniform(0, 8), out.shape)
    return np.clip(out, 0, 255).astype(np.float32)


# --- the run directory ------------------------------------------------------------------------
def _atomic_torch_save(obj, path: Path) -> None:
    write_atomic(path, lambda handle: torch.save(obj, handle))


def build_student(config: DistillConfig, output_dim: int) -> MobileNetVLAD:
    return MobileNetVLAD(StudentConfig(width=config.width, clusters=config.clusters, output_dim=output_dim))


def load_run(run_dir: str | Path, checkpoint: str = "last") -> tuple[MobileNetVLAD, dict]:
    """The student of a run (eval mode) and the run's config.json (with the epoch exported).

    ``checkpoint``: ``best`` (lowest held-out loss, ``best.pt``; refused where the run has none,
    rather than exporting the last epoch in its place) or ``last``.
    """
    run_dir = Path(run_dir)
    if checkpoint not in ("best", "last"):
        raise ValueError(f"checkpoint must be best or last, got {checkpoint!r}")
    config_file, checkpoint_file = run_dir / "config.json", run_dir / "checkpoint.pt"
    for file in (config_file, checkpoint_file):
        if not file.is_file():
            raise FileNotFoundError(f"{file}: not found (is {run_dir} a distillation run?)")
    if checkpoint == "best":
        checkpoint_file = run_dir / "best.pt"
        if not checkpoint_file.is_file():
            raise FileNotFoundError(f"{checkpoint_file}: not found: --checkpoint best needs the run's best.pt (last: its last epoch)")
    info = json.loads(config_file.read_text())
    model = MobileNetVLAD(StudentConfig(**info["student"]))
    state = read_torch_file(checkpoint_file, "checkpoint")
    if "model" not in state or "epoch" not in state:
        raise ValueError(f"{checkpoint_file}: not a checkpoint of hierloc-export distill (no model or epoch)")
    model.load_state_dict(state["model"])
    info["exported_checkpoint"] = {
        "file": checkpoint_file.name,
        "epoch": int(state["epoch"]),
        "validation_loss": float(state.get("validation_loss", float("nan"))),
    }
    return model.eval(), info


# --- frozen trunk via onnxruntime -------------------------------------------------------------
class _Trunk(torch.nn.Module):
    def __init__(self, model: MobileNetVLAD, end: int):
        super().__init__()
        self.model, self.end = model, end

    def forward(self, image):
        return self.model.features[: self.end](self.model.normalise_input(image))


def _cache_trunk_features(model, config, images, cache_dir: Path, log) -> np.ndarray:
    """Trunk outputs (float16) of every image and augmented copy; reused when already cached."""
    import onnxruntime as ort

    copies = 1 + config.augmentations
    features_file = cache_dir / "trunk_features.npy"
    if features_file.is_file():
        cached = np.load(features_file, mmap_mode="r", allow_pickle=False)
        if cached.shape[0] == len(images) * copies:
            log(f"cache: reusing {features_file} {cached.shape}")
            return cached
    cache_dir.mkdir(parents=True, exist_ok=True)
    trunk_file = cache_dir / "trunk.onnx"
    height, width = config.input_size
    dummy = torch.zeros(1, 1, height, width)
    export_graph(_Trunk(model, config.trainable_from).eval(), (dummy,), trunk_file, ["image"], ["features"])
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(os.environ.get("HIERLOC_THREADS", "2"))
    session = ort.InferenceSession(str(trunk_file), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(config.seed)
    start = time.perf_counter()
    out = None
    for i, (path, _) in enumerate(images):
        clean = to_input(read_image(path), height, width)
        for copy in range(copies):
            image = clean if copy == 0 else augment(clean, rng)
            features = session.run(None, {"image": image[None, None]})[0][0]
            if out is None:
                out = np.lib.format.open_memmap(
                    cache_dir / ".trunk_features.partial.npy", "w+", np.float16, (len(images) * copies, *features.shape)
                )
            out[i * copies + copy] = features
        if (i + 1) % 200 == 0:
            log(f"cache: {i + 1}/{len(images)} images, {time.perf_counter() - start:.0f} s")
    out.flush()
    del out
    os.replace(cache_dir / ".trunk_features.partial.npy", features_file)
    return np.load(features_file, mmap_mode="r", allow_pickle=False)


# --- initialisation -----------------------------------------------------------------------------
HEAD_NAMES = ("netvlad.assign.weight", "netvlad.assign.bias", "projection.weight", "projection.bias")


def read_head(path: str | Path) -> dict[str, np.ndarray]:
    """NetVLAD (assignment, ``centroids``) and the projection of a retrieval graph (``hierloc-export onnx``, e.g.
    the shipped student), read once. The centroids are the graph's one constant of their shape (``centroids[None]``,
    folded by the export: 1 x the assignment's clusters x channels). Refused, naming the file, for a graph without
    such a head (the dynamic-int8 graph's quantized projection; the static-int8 graph keeps its head in float and
    reads as the fp32 one)."""
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load(str(path))
    except Exception as error:  # onnx's DecodeError names neither the file nor the flag
        raise ValueError(f"{path}: --init-head: not a readable ONNX graph ({type(error).__name__})") from None
    arrays = {i.name: numpy_helper.to_array(i) for i in graph.graph.initializer}
    for name in HEAD_NAMES:
        if name not in arrays:
            raise ValueError(f"{path}: --init-head: the graph has no {name} (a graph of hierloc-export onnx is needed)")
    shape = (1, *arrays["netvlad.assign.weight"].shape[:2])
    centroids = [a for name, a in arrays.items() if a.shape == shape and name not in HEAD_NAMES]
    if len(centroids) != 1:
        raise ValueError(f"{path}: --init-head: {len(centroids)} constants of the centroids' shape {list(shape)}, expected one")
    return {name: arrays[name] for name in HEAD_NAMES} | {"centroids": centroids[0][0]}


def load_head(path: str | Path, model: MobileNetVLAD, head: dict | None = None) -> str:
    """:func:`read_head`'s head (or ``head``, read already) copied into ``model``: a run that fine-tunes a trained
    head, at another ``--input-size``, instead of starting from k-means and ridge regression. Only the head is
    read: it fits the encoder it was trained on (the shipped one's is ImageNet's, frozen: the same ``--weights``).
    Returns what was loaded; refused, naming the file, for a head of another shape than the student's."""
    head = read_head(path) if head is None else head
    netvlad, projection = model.netvlad, model.projection
    parameters = dict(zip(HEAD_NAMES, (netvlad.assign.weight, netvlad.assign.bias, projection.weight, projection.bias)))
    parameters["centroids"] = netvlad.centroids
    for name, parameter in parameters.items():
        if tuple(head[name].shape) != tuple(parameter.shape):
            raise ValueError(f"{path}: --init-head: {name} is {list(head[name].shape)}, this student's {list(parameter.shape)}")
    with torch.no_grad():
        for name, parameter in parameters.items():
            parameter.copy_(torch.from_numpy(head[name].copy()))
    return f"NetVLAD ({netvlad.clusters} clusters) and projection ({projection.weight.shape[0]}-d) from {path}"


@torch.no_grad()
def _initialise_head(model, config, head_inputs, targets, log, validation_inputs=None, validation_targets=None) -> None:
    """NetVLAD centroids from k-means of encoder features; projection by ridge regression."""
    rng = np.random.default_rng(config.seed)
    head = model.features[config.trainable_from :]
    head.eval()
    local = []
    for start in range(0, len(head_inputs), 64):
        x = head(head_inputs[start : start + 64])
        local.append(F.normalize(x, dim=1).permute(0, 2, 3, 1).reshape(-1, x.shape[1]))
    local = torch.cat(local).numpy()
    sample = local[rng.choice(len(local), min(50_000, len(local)), replace=False)].astype(np.float32)
    cv2.setRNGSeed(config.seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    _, _, centroids = cv2.kmeans(sample, config.clusters, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    # an all-zero centroid (dead features of an untrained encoder) must not become NaN
    centroids /= np.maximum(np.linalg.norm(centroids, axis=1, keepdims=True), 1e-12)
    distances = np.sort(((sample[:, None, :] - centroids[None]) ** 2).sum(-1), axis=1)
    alpha = float(-math.log(0.01) / max(float(np.mean(distances[:, 1] - distances[:, 0])), 1e-3))
    model.netvlad.init_from_centroids(torch.from_numpy(centroids), alpha)

    def vlad_of(x):
        return torch.cat([model.netvlad(head(x[s : s + 64])) for s in range(0, len(x), 64)]).double()

    vlads, t = vlad_of(head_inputs), torch.from_numpy(targets).double()
    gram = vlads @ vlads.T
    scale = float(gram.diagonal().mean())
    # N < dim: an unregularised fit interpolates the training set, so the ridge is chosen on
    # the held-out images
    best = None
    for ridge in (1e-2, 1e-1, 1.0, 10.0, 100.0):
        weight = vlads.T @ torch.linalg.solve(gram + ridge * scale * torch.eye(len(gram), dtype=gram.dtype), t)
        if validation_inputs is None or len(validation_inputs) == 0:
            best = (0.0, ridge, weight)
            break
        predicted = F.normalize(vlad_of(validation_inputs) @ weight, dim=1)
        loss = float(((predicted - torch.from_numpy(validation_targets).double()) ** 2).sum(dim=1).mean())
        log(f"init: ridge {ridge:g}: validation loss {loss:.4f}")
        if best is None or loss < best[0]:
            best = (loss, ridge, weight)
    model.projection.weight.copy_(best[2].T.float())
    model.projection.bias.zero_()
    log(f"init: {config.clusters} centroids from k-means of {len(sample)} features, alpha {alpha:.1f}; projection by ridge regression")


# --- training -----------------------------------------------------------------------------------
def _teacher_targets_cached(config: DistillConfig, images, run_dir: Path, log):
    """The teacher's descriptor of every image, from ``targets.npz`` when a run computed them."""
    names = [relative for _, relative in images]
    targets_file = run_dir / "targets.npz"
    if targets_file.is_file():
        with np.load(targets_file, allow_pickle=False) as data:
            cached_names = [str(n) for n in data["names"]]
            targets = data["descriptors"].astype(np.float32)
            teacher_info = json.loads(str(data["teacher"]))
        if cached_names != names:
            raise ValueError(f"{targets_file}: computed for other images; use a new RUN directory")
        log(f"teacher: reusing {len(targets)} targets from {targets_file}")
        return targets, teacher_info
    start = time.perf_counter()
    targets, teacher_info = teacher_targets(config.teacher, images, run_dir, log, seed=config.seed)
    write_npz_atomic(targets_file, names=np.array(names), descriptors=targets, teacher=np.array(json.dumps(teacher_info)))
    log(f"teacher: {len(targets)} descriptors of dim {targets.shape[1]} in {time.perf_counter() - start:.0f} s")
    return targets, teacher_info


def _student(config: DistillConfig, dim: int, log):
    """The student, its encoder from ImageNet weights when ``config.weights`` names them."""
    model = build_student(config, dim)
    if config.weights:
        state = read_torch_file(config.weights)
        log(
            f"encoder: {load_imagenet_features(model, state, config.slice_weights)} ImageNet tensors from {config.weights}"
            + (" (sliced to width %g)" % config.width if config.slice_weights and config.width != 1.0 else "")
        )
    return model


def _optimiser(model, config: DistillConfig):
    encoder_params = [p for p in model.features.parameters() if p.requires_grad]
    return torch.optim.AdamW(
        [
            {"params": encoder_params, "lr": config.encoder_lr},
            {"params": list(model.netvlad.parameters()) + list(model.projection.parameters()), "lr": config.lr},
        ],
        weight_decay=config.weight_decay,
    )


def _recorder(log_file: Path, log):
    """``record(**entry)``: one line to ``log`` and one JSON line to ``log_file`` per call."""

    def record(**entry):
        log(" ".join(f"{k} {v:.5f}" if isinstance(v, float) else f"{k} {v}" for k, v in entry.items()))
        with open(log_file, "a") as handle:  # append-only: flushed and fsync'ed per line (see hierloc.atomic)
            handle.write(json.dumps(entry) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    return record


def _set_learning_rate(optimiser, config: DistillConfig, epoch: int) -> None:
    # closed-form cosine decay, so a resumed run (even with another --epochs) gets the right rate
    factor = 0.5 * (1.0 + math.cos(math.pi * epoch / max(config.epochs, 1)))
    for group, base in zip(optimiser.param_groups, (config.encoder_lr, config.lr)):
        group["lr"] = base * factor


def _train_epoch(optimiser, shuffled: np.ndarray, batch_size: int, batch) -> float:
    """One pass over ``shuffled`` samples in sorted chunks; ``batch(chunk)`` -> (student out,
    teacher targets). Returns the mean squared distance over the epoch."""
    total, count = 0.0, 0
    for begin in range(0, len(shuffled), batch_size):
        chunk = np.sort(shuffled[begin : begin + batch_size])
        out, target = batch(chunk)
        loss = ((out - target) ** 2).sum(dim=1).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        total += loss.item() * len(chunk)
        count += len(chunk)
    return total / max(count, 1)


#: what a run directory's cache, targets and checkpoint were made with: a resumed run must give the same
#: (the epochs, learning rates, batch size and augmentations may change: they are read again on every run)
FIXED_FOR_A_RUN = {
    "width": "--width",
    "clusters": "clusters",
    "trainable_from": "--trainable-from",
    "seed": "--seed",
    "weights": "--weights",
    "slice_weights": "--slice-weights",
    "teacher": "--teacher",
    "input_size": "--input-size",
    "init_head": "--init-head",
}


def _same_option(key: str, old, new) -> bool:
    if key in ("weights", "init_head"):
        return (old or "") == (new or "") or (bool(old) and bool(new) and Path(old).resolve() == Path(new).resolve())
    if key == "teacher":
        (old_kind, _, old_file), (new_kind, _, new_file) = str(old).partition(":"), str(new).partition(":")
        return old_kind == new_kind and _same_option("weights", old_file, new_file)
    return old == new


def check_resume(config: DistillConfig, run_dir: str | Path) -> None:
    """A ``run_dir`` that holds a run (its ``config.json``) is resumed only with the options it was started
    with (:data:`FIXED_FOR_A_RUN`): another one would be ignored (its targets or trunk features reused) or
    clash with the checkpoint."""
    config_file = Path(run_dir) / "config.json"
    if not config_file.is_file():
        return
    try:
        started = json.loads(config_file.read_text())["distill"]
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"{config_file}: not the config.json of hierloc-export distill; give a new --out") from None
    started = {"input_size": [INPUT_HEIGHT, INPUT_WIDTH], "init_head": "", **started}  # runs from before the options
    current = asdict(config)
    for key, flag in FIXED_FOR_A_RUN.items():
        if key in started and not _same_option(key, started[key], current[key]):
            raise ValueError(
                f"{run_dir}: the run was started with {flag} {started[key]!r}, this command gives {current[key]!r}; "
                "resume with the same, or give a new --out"
            )


def distill(config: DistillConfig, run_dir: str | Path, log=print) -> Path:
    run_dir = Path(run_dir)
    check_resume(config, run_dir)
    torch.manual_seed(config.seed)
    record = _recorder(run_dir / "log.jsonl", log)

    images = collect_images(config.images, config.excluded_queries, config.images_per_folder)
    run_dir.mkdir(parents=True, exist_ok=True)  # after the listing: no empty run directory for a folder of no images
    targets, teacher_info = _teacher_targets_cached(config, images, run_dir, log)
    model = _student(config, targets.shape[1], log)
    info = {
        "student": model.config.to_dict(),
        "distill": asdict(config),
        "teacher": teacher_info,
        "num_images": len(images),
    }
    write_json_atomic(run_dir / "config.json", info)

    copies = 1 + config.augmentations
    frozen = config.trainable_from > 0
    if frozen:
        start = time.perf_counter()
        cache = _cache_trunk_features(model, config, images, run_dir / "cache", log)
        log(f"cache: {cache.shape} float16 in {time.perf_counter() - start:.0f} s")
        for p in model.features[: config.trainable_from].parameters():
            p.requires_grad_(False)

    def inputs(sample_indices: np.ndarray, rng) -> torch.Tensor:
        if frozen:
            return torch.from_numpy(np.asarray(cache[np.sort(sample_indices)], np.float32))
        batch = []
        for s in sample_indices:
            clean = to_input(read_image(images[s // copies][0]), *config.input_size)
            batch.append(clean if s % copies == 0 else augment(clean, rng))
        return model.normalise_input(torch.from_numpy(np.stack(batch)[:, None]))

    def forward(x: torch.Tensor) -> torch.Tensor:
        return F.normalize(model.projection(model.netvlad(model.features[config.trainable_from :](x))), dim=1)

    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(images))
    num_validation = max(1, int(round(config.validation_fraction * len(images)))) if len(images) > 10 else 0
    validation_images, training_images = order[:num_validation], order[num_validation:]
    training_samples = (training_images[:, None] * copies + np.arange(copies)[None]).reshape(-1)
    validation_samples = validation_images * copies  # clean copies only

    optimiser = _optimiser(model, config)
    checkpoint_file = run_dir / "checkpoint.pt"
    first_epoch = 0
    if checkpoint_file.is_file():
        checkpoint = torch.load(checkpoint_file, map_location="cpu", weights_only=True)
        model.load_state_dict(checkpoint["model"])
        optimiser.load_state_dict(checkpoint["optimiser"])
        first_epoch = int(checkpoint["epoch"]) + 1
        log(f"resume: from epoch {first_epoch} ({checkpoint_file})")
    elif config.init_head:  # a trained head to fine-tune (at another --input-size), not k-means and ridge regression
        log(f"init: {load_head(config.init_head, model)}")
    else:
        # all training images when their trunk features are cached, a subset when decoded on the fly
        init_images = np.sort(training_images if frozen else rng.choice(training_images, min(256, len(training_images)), replace=False))
        _initialise_head(
            model,
            config,
            inputs(init_images * copies, rng),
            targets[init_images],
            log,
            inputs(np.sort(validation_samples), rng),
            targets[np.sort(validation_images)],
        )

    def evaluate(samples: np.ndarray) -> float:
        if len(samples) == 0:
            return float("nan")
        model.eval()
        with torch.no_grad():
            losses = []
            for start in range(0, len(samples), config.batch_size):
                chunk = np.sort(samples[start : start + config.batch_size])
                out = forward(inputs(chunk, rng))
                losses.append(((out - torch.from_numpy(targets[chunk // copies])) ** 2).sum(dim=1))
        return float(torch.cat(losses).mean())

    best_file = run_dir / "best.pt"
    best_loss = float("inf")
    if best_file.is_file():
        best_loss = float(torch.load(best_file, map_location="cpu", weights_only=True)["validation_loss"])

    def keep_if_best(epoch: int, validation_loss: float) -> None:
        # best.pt: lowest held-out MSE (distillation overfits a few hundred images quickly);
        # exported only on request, since on Nordland it tracked recall badly
        nonlocal best_loss
        if not np.isfinite(validation_loss) or validation_loss < best_loss:
            best_loss = validation_loss if np.isfinite(validation_loss) else best_loss
            _atomic_torch_save({"model": model.state_dict(), "epoch": epoch, "validation_loss": validation_loss}, best_file)

    if first_epoch == 0:
        validation_loss = evaluate(validation_samples)
        record(epoch=-1, train_loss=evaluate(training_images * copies), validation_loss=validation_loss, seconds=0.0)
        keep_if_best(-1, validation_loss)
    for epoch in range(first_epoch, config.epochs):
        start = time.perf_counter()
        _set_learning_rate(optimiser, config, epoch)
        model.train()
        model.features.eval()  # batch-norm statistics stay ImageNet's: batches are small and correlated
        epoch_rng = np.random.default_rng(config.seed + 1000 + epoch)

        def batch(chunk, rng=epoch_rng):
            return forward(inputs(chunk, rng)), torch.from_numpy(targets[chunk // copies])

        train_loss = _train_epoch(optimiser, epoch_rng.permutation(training_samples), config.batch_size, batch)
        validation_loss = evaluate(validation_samples)
        record(epoch=epoch, train_loss=train_loss, validation_loss=validation_loss, seconds=time.perf_counter() - start)
        keep_if_best(epoch, validation_loss)
        _atomic_torch_save({"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": epoch}, checkpoint_file)
    if not checkpoint_file.is_file():
        _atomic_torch_save({"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": -1}, checkpoint_file)
    return run_dir
