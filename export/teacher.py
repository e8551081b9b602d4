"""Pluggable teachers: where the student's target descriptors come from.

``--teacher`` takes one of

* ``densevlad`` -- fit the built-in DenseVLAD (:mod:`hierloc.bench.densevlad`: dense RootSIFT, VLAD,
  PCA whitening; no download) on the training images and save it as ``RUN/teacher.npz``;
* ``densevlad:FILE.npz`` -- a DenseVLAD fitted before (``hierloc-export teacher`` writes one);
* ``npz:FILE.npz`` -- descriptors computed by any other model (e.g. NetVLAD): arrays ``names``
  (str, N) and ``descriptors`` (float32 N x D, one row per image). A name matches an image by its
  path relative to one of the ``--images`` folders, or else by its file name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hierloc.bench.densevlad import DenseVLAD, DenseVLADConfig, fit_densevlad
from hierloc.images import read_image


def load_descriptor_file(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if "names" not in data or "descriptors" not in data:
                raise ValueError(f"{path}: a teacher descriptor file needs arrays 'names' and 'descriptors'")
            names = [str(n) for n in data["names"]]
            descriptors = np.asarray(data["descriptors"], np.float32)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: teacher descriptor file not found") from None
    if descriptors.ndim != 2 or len(descriptors) != len(names):
        raise ValueError(f"{path}: descriptors must be N x D with one row per name, got {descriptors.shape} for {len(names)} names")
    if not np.isfinite(descriptors).all():
        raise ValueError(f"{path}: descriptors contain NaN or inf")
    norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
    if (norms == 0).any():
        raise ValueError(f"{path}: a descriptor is all zeros")
    return dict(zip(names, descriptors / norms))


TEACHER_KINDS = ("densevlad", "npz")


def check_teacher(spec: str) -> None:
    """``--teacher`` refused before any work: an unknown kind, ``npz`` without a file, a file that is
    missing or not one of its kind (the same loaders as :func:`teacher_targets`)."""
    kind, _, argument = spec.partition(":")
    if kind not in TEACHER_KINDS:
        raise ValueError(f"--teacher {spec!r}: unknown teacher; use densevlad, densevlad:FILE.npz or npz:FILE.npz")
    if kind == "npz" and not argument:
        raise ValueError("--teacher npz:FILE.npz needs a file")
    if not argument:
        return
    if not Path(argument).is_file():
        raise FileNotFoundError(f"{argument}: --teacher {kind} file not found")
    try:
        DenseVLAD.load(argument) if kind == "densevlad" else load_descriptor_file(argument)
    except Exception as error:  # numpy's errors of a file that is no .npz name neither the file nor the flag
        message = str(error)
        if not message.startswith(argument):
            message = f"{argument}: --teacher {kind}: not a readable .npz file ({type(error).__name__})"
        raise ValueError(message) from None


def teacher_targets(
    spec: str,
    images: list[tuple[Path, str]],
    run_dir: Path,
    log=print,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Target descriptors (float32 N x D, L2-normalised) for ``images`` [(path, relative name)];
    ``seed``: the DenseVLAD fit's sampling and k-means (``densevlad``, fitted here)."""
    kind, _, argument = spec.partition(":")
    if kind == "npz":
        if not argument:
            raise ValueError("--teacher npz:FILE.npz needs a file")
        table = load_descriptor_file(argument)
        rows = []
        for path, relative in images:
            key = relative if relative in table else path.name
            if key not in table:
                raise ValueError(f"{argument}: no descriptor for image {relative!r} (nor {path.name!r})")
            rows.append(table[key])
        return np.stack(rows).astype(np.float32), {"kind": "npz", "file": str(argument)}
    if kind == "densevlad":
        gray = [read_image(path) for path, _ in images]
        if argument:
            teacher = DenseVLAD.load(argument)
            log(f"teacher: DenseVLAD from {argument}, computing {len(gray)} descriptors")
            targets = np.stack([teacher(g) for g in gray])
            source = str(argument)
        else:
            log(f"teacher: fitting DenseVLAD on {len(gray)} images (seed {seed})")
            teacher, targets = fit_densevlad(gray, DenseVLADConfig(), seed=seed)
            source = str(teacher.save(run_dir / "teacher.npz"))
        return targets.astype(np.float32), {"kind": "densevlad", "file": source, "config": teacher.config.__dict__}
    raise ValueError(f"unknown teacher {spec!r}; use densevlad, densevlad:FILE.npz or npz:FILE.npz")
