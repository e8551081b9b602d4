"""The SfM build's images: every image file under a folder, or the names of a list, evenly thinned."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...formats.inputs import inside_folder, numbered_lines
from ...log import get_logger
from .options import MIN_IMAGES, SfmError

logger = get_logger("sfm")


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm")


# --- stage 1: images -------------------------------------------------------------------------------
def list_images(images_dir, image_list=None, max_images: int | None = None) -> list[str]:
    """The image names (relative, '/'-separated) to reconstruct, in name order."""
    root = Path(images_dir)
    if not root.is_dir():
        raise SfmError(f"--images {root}: not a directory")
    if image_list:
        path = Path(image_list)
        if not path.is_file():
            raise SfmError(f"--image-list {path}: file not found")
        names = []
        for number, line in numbered_lines(path, "image list", SfmError):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            # a name per line, or a TUM rgb.txt-style "stamp name" line (the --image-list of --trajectory)
            name = fields[1] if len(fields) == 2 and _is_number(fields[0]) else line
            try:
                inside_folder(root, name, f"--images {root}")
            except ValueError as error:
                raise SfmError(f"--image-list {path}:{number}: {error}") from None
            names.append(name)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise SfmError(f"--image-list {path}: {len(missing)} names are not files under {root} (first: {missing[0]!r})")
        names = sorted(dict.fromkeys(names))
    else:
        names = sorted(
            p.relative_to(root).as_posix()
            for p in root.rglob("*")
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not any(part.startswith(".") for part in p.relative_to(root).parts)
        )
    if max_images is not None:
        if max_images < MIN_IMAGES:
            raise SfmError(f"--max-images {max_images}: structure from motion needs at least {MIN_IMAGES} images")
        if len(names) > max_images:
            keep = np.unique(np.round(np.linspace(0, len(names) - 1, max_images)).astype(int))
            logger.info("--max-images %d: %d of %d images, evenly spaced in name order", max_images, len(keep), len(names))
            names = [names[i] for i in keep]
    if len(names) < MIN_IMAGES:
        raise SfmError(f"--images {root}: {len(names)} image(s); structure from motion needs at least {MIN_IMAGES}")
    return names


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
