"""A localization dataset folder (the layout of ``../shared/data``): map images with known poses,
queries with intrinsics, ground truth. One loader for the benchmarks, ``hierloc evaluate`` and the
tests: a COLMAP ``map/`` model + ``images/`` + hloc query lists, or kapture ``mapping/`` + ``query/``.
"""

from __future__ import annotations

from pathlib import Path


def load_dataset(root) -> tuple[list, list, dict]:
    """``(map_images, queries, gt)`` of a dataset folder.

    ``map_images``: ``[Keyframe]`` (:class:`hierloc.map.Keyframe`) for ``build.build_map``;
    ``queries``: ``[(name, image path, Camera)]``; ``gt``: ``{name: world_from_camera}``.
    """
    from ..map.keyframe import Keyframe
    from .colmap import read_model
    from .queries import load_dataset_queries, load_queries_gt

    root = Path(root)
    if (root / "mapping" / "sensors").is_dir():
        from .kapture import read_kapture

        map_images = read_kapture(root / "mapping")
        records = read_kapture(root / "query", require_poses=False) if (root / "query" / "sensors").is_dir() else []
        queries = [(r.name, r.path, r.camera) for r in records]
        gt = {r.name: r.world_from_camera for r in records}
        return map_images, queries, gt
    if not (root / "map").is_dir():
        raise ValueError(f"{root}: not a dataset folder (no map/ COLMAP model and no kapture mapping/)")
    model = read_model(root / "map")
    images_dir = root / "images"
    map_images = [
        Keyframe(image.name, images_dir / image.name, model.cameras[image.camera_id], image.world_from_camera)
        for _, image in sorted(model.images.items())
    ]
    queries = [(name, images_dir / name, camera) for name, camera in load_dataset_queries(root)]
    gt = load_queries_gt(root / "queries_gt.txt") if (root / "queries_gt.txt").is_file() else {}
    return map_images, queries, gt


def dataset_queries(root) -> tuple[list, Path, list, dict]:
    """``(map_images, images_dir, [(name, Camera)], gt)`` of the queries that have ground truth."""
    map_images, queries, gt = load_dataset(root)
    queries = [q for q in queries if q[0] in gt]
    if not queries:
        raise ValueError(f"{root}: no query with ground truth")
    name, path, _ = queries[0]
    images_dir = Path(str(path)[: -len(name)]) if str(path).endswith(name) else Path(path).parent
    return map_images, images_dir, [(n, c) for n, _, c in queries], gt
