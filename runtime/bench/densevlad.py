"""DenseVLAD (Torii et al., CVPR 2015): a retrieval descriptor that needs no learned network.

Dense RootSIFT at several scales on a fixed grid, hard-assigned VLAD over a k-means vocabulary,
signed square root + L2, then PCA whitening + L2. It is the built-in *teacher* of the retrieval
student (``hierloc-export distill --teacher densevlad:FILE.npz``) and a baseline in
``hierloc-bench retrieval``; numpy + OpenCV only, so the runtime and the bench can run it.

Everything learned (vocabulary, PCA) lives in one ``.npz`` loaded with ``allow_pickle=False``;
the grid settings are stored beside it as a JSON string, so a file always reproduces its own
descriptors.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_npz_atomic

FORMAT = "hierloc-densevlad-1"


@dataclass
class DenseVLADConfig:
    # The image is resized (stretched) to this size first, like the student's input, so that a
    # 64x32 thumbnail and a 1024x683 photo are sampled on the same grid.
    width: int = 320
    height: int = 240
    step: int = 4  # grid spacing in pixels
    sizes: list[float] = field(default_factory=lambda: [4.0, 6.0, 8.0, 10.0])  # SIFT bin widths (px)
    clusters: int = 64
    dim: int = 256  # after PCA whitening

    def validate(self) -> None:
        if self.width < 32 or self.height < 32 or self.step < 1 or not self.sizes or self.clusters < 2 or self.dim < 1:
            raise ValueError(f"invalid DenseVLAD settings: {self}")


def _grid_keypoints(config: DenseVLADConfig) -> list:
    keypoints = []
    # OpenCV's SIFT bin is 3 * size / 2 pixels wide; keep the 4x4-bin window inside the image.
    for bin_width in config.sizes:
        size = bin_width * 2.0 / 3.0
        margin = int(np.ceil(2 * bin_width))
        for y in range(margin, config.height - margin + 1, config.step):
            for x in range(margin, config.width - margin + 1, config.step):
                keypoints.append(cv2.KeyPoint(float(x), float(y), size, 0.0))
    return keypoints


def _to_working_gray(image: np.ndarray, config: DenseVLADConfig) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    interpolation = cv2.INTER_AREA if image.shape[1] > config.width else cv2.INTER_LINEAR
    return cv2.resize(image, (config.width, config.height), interpolation=interpolation)


class DenseRootSIFT:
    """Dense RootSIFT descriptors (float32 N x 128) on the configured grid."""

    def __init__(self, config: DenseVLADConfig):
        config.validate()
        self.config = config
        self.keypoints = _grid_keypoints(config)
        self.sift = cv2.SIFT_create()

    def __call__(self, image: np.ndarray) -> np.ndarray:
        gray = _to_working_gray(image, self.config)
        _, descriptors = self.sift.compute(gray, self.keypoints)
        if descriptors is None or len(descriptors) != len(self.keypoints):
            raise ValueError("OpenCV dropped dense SIFT keypoints; the grid must stay inside the image")
        descriptors = descriptors.astype(np.float32)
        descriptors /= descriptors.sum(axis=1, keepdims=True) + 1e-7
        return np.sqrt(descriptors)


def vlad(descriptors: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Hard-assignment VLAD, intra-normalised (Arandjelovic & Zisserman 2013), signed sqrt, L2."""
    k, d = centroids.shape
    distances = (centroids**2).sum(axis=1)[None, :] - 2.0 * descriptors @ centroids.T
    words = np.argmin(distances, axis=1)
    # sort by word and sum runs: np.add.at is ~10x slower for 16k rows
    order = np.argsort(words, kind="stable")
    counts_int = np.bincount(words, minlength=k)
    sums = np.zeros((k, d), np.float32)
    present = np.flatnonzero(counts_int)
    starts = np.concatenate([[0], np.cumsum(counts_int)[:-1]])[present]
    sums[present] = np.add.reduceat(descriptors[order], starts, axis=0)
    counts = counts_int.astype(np.float32)
    residuals = sums - counts[:, None] * centroids
    residuals /= np.linalg.norm(residuals, axis=1, keepdims=True) + 1e-12
    flat = residuals.reshape(-1)
    flat = np.sign(flat) * np.sqrt(np.abs(flat))
    return flat / (np.linalg.norm(flat) + 1e-12)


class DenseVLAD:
    """A fitted DenseVLAD: ``descriptor = teacher(image_gray)`` (float32 ``dim``, unit norm)."""

    def __init__(self, config: DenseVLADConfig, centroids: np.ndarray, pca_mean: np.ndarray, pca_projection: np.ndarray):
        self.config = config
        self.centroids = np.ascontiguousarray(centroids, np.float32)
        self.pca_mean = np.ascontiguousarray(pca_mean, np.float32)
        self.pca_projection = np.ascontiguousarray(pca_projection, np.float32)  # (K*128) x dim, whitening included
        self.dense = DenseRootSIFT(config)
        if self.centroids.shape != (config.clusters, 128):
            raise ValueError(f"centroids have shape {self.centroids.shape}, expected ({config.clusters}, 128)")
        if self.pca_projection.shape != (config.clusters * 128, config.dim) or self.pca_mean.shape != (config.clusters * 128,):
            raise ValueError("PCA arrays do not fit the vocabulary and dim")

    @property
    def dim(self) -> int:
        return self.config.dim

    def raw(self, image: np.ndarray) -> np.ndarray:
        return vlad(self.dense(image), self.centroids)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.whiten(self.raw(image)[None])[0]

    def whiten(self, raw: np.ndarray) -> np.ndarray:
        projected = (raw - self.pca_mean) @ self.pca_projection
        return (projected / (np.linalg.norm(projected, axis=1, keepdims=True) + 1e-12)).astype(np.float32)

    # --- persistence ------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        write_npz_atomic(
            path,
            format=np.array(FORMAT),
            config=np.array(json.dumps(asdict(self.config))),
            centroids=self.centroids,
            pca_mean=self.pca_mean,
            pca_projection=self.pca_projection,
        )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "DenseVLAD":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if "format" not in data or str(data["format"]) != FORMAT:
                    raise ValueError(f"{path}: not a DenseVLAD file (format {FORMAT!r} expected)")
                config = DenseVLADConfig(**json.loads(str(data["config"])))
                return cls(config, data["centroids"], data["pca_mean"], data["pca_projection"])
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: DenseVLAD file not found") from None
        except (OSError, KeyError, json.JSONDecodeError, TypeError) as error:
            raise ValueError(f"{path}: cannot read DenseVLAD file ({error})") from None


def fit_densevlad(
    images: list[np.ndarray],
    config: DenseVLADConfig | None = None,
    descriptors_per_image: int = 500,
    vocabulary_images: int = 200,
    seed: int = 0,
) -> tuple[DenseVLAD, np.ndarray]:
    """Learn the vocabulary (k-means of sampled RootSIFT) and the PCA whitening from ``images``.

    Returns the teacher and the whitened descriptors of ``images`` (computed on the way).
    """
    config = config or DenseVLADConfig()
    config.validate()
    if len(images) < 2:
        raise ValueError("DenseVLAD needs at least 2 training images")
    rng = np.random.default_rng(seed)
    dense = DenseRootSIFT(config)
    # The vocabulary comes from a sample of images, so that all dense descriptors (16k x 128
    # float32 an image) never have to be held at once.
    vocabulary_images = rng.choice(len(images), min(vocabulary_images, len(images)), replace=False)
    samples = []
    for i in np.sort(vocabulary_images):
        d = dense(images[i])
        samples.append(d[rng.choice(len(d), min(descriptors_per_image, len(d)), replace=False)])
    sample = np.concatenate(samples)
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, _, centroids = cv2.kmeans(sample, config.clusters, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    raw = np.stack([vlad(dense(image), centroids) for image in images])
    dim = min(config.dim, len(images) - 1)
    if dim != config.dim:
        config = DenseVLADConfig(**{**asdict(config), "dim": dim})
    mean = raw.mean(axis=0)
    # PCA by SVD of the centred data (N << K*128): components are the right singular vectors.
    _, singular, vt = np.linalg.svd(raw - mean, full_matrices=False)
    eigen = singular[:dim] ** 2 / max(len(raw) - 1, 1)
    projection = vt[:dim].T / np.sqrt(eigen + 1e-9 * eigen[0])[None, :]
    teacher = DenseVLAD(config, centroids, mean, projection)
    return teacher, teacher.whiten(raw)
