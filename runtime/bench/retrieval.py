"""``hierloc-bench retrieval``: Recall@1/5/10 and time per image of the retrieval methods.

Methods, all run in the same process on the same images:

* ``teacher``: DenseVLAD (:mod:`hierloc.bench.densevlad`, numpy + OpenCV), the student's teacher;
* ``student_fp32`` / ``student_int8``: MobileNetVLAD in onnxruntime (the default fp32 model and
  its static int8 variant, the CPU default);
* ``baseline``: the ImageNet MobileNetV2 encoder with global max pooling, in onnxruntime;
* ``thumbnail``: a patch-normalised 32x24 thumbnail (:mod:`hierloc.localize.thumbnail`, the trivial reference);
* ``fused``: each network method's cosine and the thumbnail's, summed with the thumbnail's weight
  ``w`` (``NAME+thumbnail@W``, as ``retrieval.thumbnail_weight`` retrieves) and, the alternative
  measured, their reciprocal rank fusion (``NAME+thumbnail:rrf@W``), for every ``--thumbnail-weights`` w;
* ``adaptive``: each network method and the thumbnail fused per query (``NAME+thumbnail:adaptive@P``, as
  ``retrieval.thumbnail_fusion: adaptive`` retrieves with ``thumbnail_adaptive_power`` P, for every
  ``--adaptive-powers`` P; :class:`hierloc.localize.thumbnail.AdaptiveIndex`),
  with its search's ms a query and the thumbnail's mean share;
* with ``--map``: ``votes`` (the frame's own RootSIFT votes, and each network fused with them) and
  ``rerank`` (each network's top 50 re-ranked by the geometry of the frame's matches, ``--rerank-modes``).

Datasets (``../shared/data``):

* ``nordland``: winter queries against the summer database (all 1788 frames); a retrieved frame
  is correct within +-2 frames. ``--nordland-step K`` keeps every K-th query. Every method is also
  reported on each half of the stretch (``first_half``, ``second_half``: queries of frames below and
  from the middle), so that a weight chosen on one half is judged on the other.
* ``herzjesu``, ``templering``: queries against the map images; a retrieved keyframe is correct
  when its camera centre is within the dataset's distance of the query's and its viewing
  direction within 90 degrees.

The time per image covers resizing and the network (or DenseVLAD); the global search is timed
apart, at 1,400 and 100,000 keyframes (random unit vectors with a PCA-like spectrum), exact and
two-stage (see :mod:`hierloc.localize.retrieval`).
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np

from ..log import get_logger
from ..profiler import percentiles
from .adaptive import adaptive_entries, adaptive_search_timing
from .options import refuse_ignored
from .reranked import _measures, rerank_entries, votes_entries  # noqa: F401 (the tests' names here too)

logger = get_logger("bench")

SCENE_DISTANCE = {"herzjesu": 3.0, "templering": 0.1}  # metres: "sees the query's scene"
MAX_ANGLE_DEG = 90.0
RECALL_AT = (1, 5, 10)
TEACHER_FILE = "densevlad_teacher.npz"
FUSION_WEIGHTS = [0.3, 0.5, 0.7]  # the votes' weights fused with each network by default (--fusion-weights)
METHODS = ("teacher", "student_fp32", "student_int8", "baseline", "thumbnail", "fused", "adaptive", "map", "votes", "rerank")
THUMBNAIL_WEIGHTS = [0.5, 0.6, 0.7, 0.8]  # the thumbnail's weights fused with each network by default (--thumbnail-weights)
RERANK_MODES = ("pose", "inliers")  # retrieval.rerank's modes measured by default (--rerank-modes)


def add_parsers(verbs) -> None:
    p = verbs.add_parser("retrieval", help="Recall@1/5/10 and ms per image: teacher, student fp32/int8, baselines")
    p.add_argument(
        "datasets",
        nargs="*",
        metavar="DATASET",
        help="dataset folders: Nordland (summer/ + winter/) or the COLMAP layout (map/, images/, queries_gt.txt) "
        "(default: nordland, herzjesu, templering of $HIERLOC_DATA or ../shared/data)",
    )
    p.add_argument(
        "--max-distance",
        type=float,
        default=None,
        help="metres within which a retrieved map image counts as correct (default: by scene, see SCENE_DISTANCE)",
    )
    p.add_argument("--student", default="default-fp32", help="fp32 student .onnx (default: the shipped one)")
    p.add_argument("--student-int8", default="default-int8", help="int8 student .onnx (default: the shipped static-int8 one)")
    p.add_argument(
        "--input-sizes",
        nargs="+",
        default=[],
        metavar="HxW",
        help="also the shipped students resized to these inputs (hierloc-export resize; issue 31), as methods "
        "student_fp32@HxW / student_int8@HxW in the same run; needs --student/--student-int8 as shipped names",
    )
    p.add_argument("--baseline", default="build/models/imagenet_mobilenetv2_maxpool.onnx")
    p.add_argument("--teacher", default=None, help="DenseVLAD .npz (default: models/ or build/models/densevlad_teacher.npz)")
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument(
        "--map",
        default=None,
        help="a hierloc map of the (one) COLMAP-layout dataset: its keyframes are the database, and every method's "
        "place and prior recall @10/@50 against the oracle are reported (issue 32); adds the method 'map' (the "
        "map's own retrieval graph) when the map has one",
    )
    p.add_argument(
        "--whitening",
        type=float,
        default=None,
        help="PCA whitening power fitted on each database, 0 (plain PCA) to 1 (default: the default profile's retrieval.whitening)",
    )
    p.add_argument(
        "--fusion-weights",
        type=float,
        nargs="+",
        default=list(FUSION_WEIGHTS),
        help="with --map: the votes' weights of each network method fused with the frame's own RootSIFT votes "
        "(hierloc.localize.votes, retrieval.fusion: votes), each reported as NAME+votes@W",
    )
    p.add_argument(
        "--thumbnail-weights",
        type=float,
        nargs="+",
        default=list(THUMBNAIL_WEIGHTS),
        help="with the methods fused and thumbnail: the thumbnail's weights w in (1 - w) cos_network + w cos_thumbnail "
        "(retrieval.thumbnail_weight) and in the rank fusion, each reported as NAME+thumbnail@W and NAME+thumbnail:rrf@W",
    )
    p.add_argument(
        "--adaptive-powers",
        type=float,
        nargs="+",
        default=None,
        help="with the methods adaptive and thumbnail: the powers P of the query-adaptive fusion "
        "(retrieval.thumbnail_adaptive_power), each reported as NAME+thumbnail:adaptive@P (default: the default profile's)",
    )
    p.add_argument(
        "--rerank-modes",
        nargs="+",
        choices=list(RERANK_MODES),
        default=list(RERANK_MODES),
        help="with --map and the method rerank: each network method's top 50 re-ranked by the geometry of the "
        "frame's RootSIFT matches to their points (hierloc.localize.votes.GeometricRerank, retrieval.rerank), each reported "
        "as NAME+rerank:MODE with its ms a frame (the query intrinsics: queries_with_intrinsics.txt)",
    )
    p.add_argument(
        "--profile",
        default="default",
        help="with --map: the profile whose local features, matching ratio, retrieval.rerank_* and localizer prior "
        "selection (prior_candidates, prior_min_new_points) the votes and rerank methods use (default: default)",
    )
    p.add_argument("--nordland-step", type=int, default=1, help="every K-th nordland query (database stays complete)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None, help="also write the JSON report here")
    p.set_defaults(func=cmd_retrieval)


# --- datasets ---------------------------------------------------------------------------------
def _data_root(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    if os.environ.get("HIERLOC_DATA"):
        return Path(os.environ["HIERLOC_DATA"])
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def nordland(folder: Path, step: int) -> dict:
    summer = sorted((folder / "summer").glob("*.png"))
    winter = sorted((folder / "winter").glob("*.png"))
    if not summer or [p.name for p in summer] != [p.name for p in winter]:
        raise FileNotFoundError(f"{folder}: summer/ and winter/ must hold the same frames")
    queries = list(range(0, len(winter), step))
    database_index = np.arange(len(summer))

    def correct(q: int, retrieved: np.ndarray) -> np.ndarray:
        return np.abs(database_index[retrieved] - queries[q]) <= 2

    middle = len(winter) // 2
    return {
        "database": summer,
        "queries": [winter[i] for i in queries],
        "correct": correct,
        "halves": {
            "first_half": [q for q, i in enumerate(queries) if i < middle],
            "second_half": [q for q, i in enumerate(queries) if i >= middle],
        },
        "protocol": f"winter vs summer, correct within +-2 frames; {len(queries)} of {len(winter)} queries "
        f"(every {step}), {len(summer)} database frames",
    }


def hierloc_map_and_queries(folder: Path, map_path: Path, distance_limit: float | None = None) -> dict:
    """The map's keyframes (images under ``folder/images``) as the database, the dataset's queries;
    R@k where the scene's distance is known, and the rankings' place and prior recall."""
    from ..formats.queries import load_dataset_queries, load_queries_gt
    from ..map import Map

    map = Map.load(map_path)
    truth = load_queries_gt(folder / "queries_gt.txt")
    names, poses = list(truth), list(truth.values())
    distance_limit = distance_limit if distance_limit is not None else SCENE_DISTANCE.get(folder.name)
    db_poses = np.asarray(map.keyframe_world_from_camera)

    def correct(q: int, retrieved: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(db_poses[retrieved, :3, 3] - poses[q][:3, 3], axis=1)
        return (distance <= distance_limit) & (db_poses[retrieved, :3, 2] @ poses[q][:3, 2] >= np.cos(np.radians(MAX_ANGLE_DEG)))

    intrinsics = folder / "queries_with_intrinsics.txt"
    cameras = dict(load_dataset_queries(intrinsics)) if intrinsics.is_file() else {}
    return {
        "database": [folder / "images" / n for n in map.keyframe_names],
        "queries": [folder / "images" / n for n in names],
        "cameras": [cameras.get(n) for n in names],  # None: no intrinsics (the geometric re-ranking needs them)
        "correct": correct if distance_limit is not None else None,
        "map": map,
        "truths": poses,
        "protocol": f"{len(names)} queries vs the {map.num_keyframes} keyframes of {map_path}; place and prior recall "
        "against the oracle (hierloc.eval.prior_recall)" + (f"; R@k within {distance_limit} m" if distance_limit else ""),
    }


def map_and_queries(folder: Path, distance_limit: float | None = None) -> dict:
    from ..formats.colmap import read_images_text
    from ..formats.queries import load_queries_gt

    if distance_limit is None:
        if folder.name not in SCENE_DISTANCE:
            raise ValueError(f"{folder}: no correctness distance known for this scene; pass --max-distance METRES")
        distance_limit = SCENE_DISTANCE[folder.name]
    images = sorted(read_images_text(folder / "map" / "images.txt").values(), key=lambda im: im.name)
    database = [folder / "images" / im.name for im in images]
    db_poses = np.stack([im.world_from_camera for im in images])
    truth = load_queries_gt(folder / "queries_gt.txt")
    names, poses = list(truth), list(truth.values())
    cos_limit = np.cos(np.radians(MAX_ANGLE_DEG))

    def correct(q: int, retrieved: np.ndarray) -> np.ndarray:
        pose = poses[q]
        distance = np.linalg.norm(db_poses[retrieved, :3, 3] - pose[:3, 3], axis=1)
        cos_angle = db_poses[retrieved, :3, 2] @ pose[:3, 2]
        return (distance <= distance_limit) & (cos_angle >= cos_limit)

    return {
        "database": database,
        "queries": [folder / "images" / n for n in names],
        "correct": correct,
        "protocol": f"{len(names)} queries vs {len(database)} map images; correct within {distance_limit} m and {MAX_ANGLE_DEG:.0f} deg",
    }


# --- methods ------------------------------------------------------------------------------------
class Thumbnail:
    """Patch-normalised 32x24 thumbnail, the trivial reference (the runtime's, :mod:`hierloc.localize.thumbnail`)."""

    name = "thumbnail"

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        from ..localize.thumbnail import thumbnail_descriptor

        return thumbnail_descriptor(gray)


def _onnx_method(path: str, threads: int):
    from ..config import RetrievalConfig
    from ..localize.retrieval import GlobalDescriptorModel

    model = GlobalDescriptorModel(RetrievalConfig(model=path, providers=["cpu"], threads=threads))

    def describe(gray):
        return model(gray).copy()

    file = Path(model.path)
    return describe, {
        "model": str(file),
        "name": model.info.name,
        "bytes": file.stat().st_size,
        "sha256": model.info.sha256,
        "dim": model.dim,
        "providers": model.providers,
    }


def _resized_students(args, wanted: set) -> dict:
    """``student_fp32@HxW`` / ``student_int8@HxW`` for every ``--input-sizes`` entry: the shipped graphs
    of that input (``default-fp32@HxW``, ``default-int8@HxW``; a missing one is an error)."""
    from ..localize.retrieval import resolve_model_path

    methods = {}
    for size in args.input_sizes:
        if not re.fullmatch(r"[1-9]\d*x[1-9]\d*", size):
            raise ValueError(f"--input-sizes {size!r}: expected HEIGHTxWIDTH, e.g. 288x384")
        for method, flag, model in (("student_fp32", "--student", args.student), ("student_int8", "--student-int8", args.student_int8)):
            if method not in wanted:
                continue
            if model not in ("default-fp32", "default-int8"):
                raise ValueError(f"--input-sizes takes the shipped students' resized graphs; {flag} is {model!r}")
            methods[f"{method}@{size}"] = _onnx_method(str(resolve_model_path(f"{model}@{size}")), args.threads)
    return methods


def _methods(args) -> dict:
    from importlib import resources

    from ..localize.retrieval import resolve_model_path

    models_dir = Path(str(resources.files("hierloc.models")))
    methods = {}
    wanted = set(args.methods)
    if "teacher" in wanted:
        from .densevlad import DenseVLAD

        candidates = [Path(args.teacher)] if args.teacher else [models_dir / TEACHER_FILE, Path("build/models") / TEACHER_FILE]
        path = next((c for c in candidates if c.is_file()), candidates[-1])
        if path.is_file():
            teacher = DenseVLAD.load(path)
            methods["teacher"] = (teacher, {"model": str(path), "kind": "DenseVLAD", "dim": teacher.dim, "config": teacher.config.__dict__})
        else:
            logger.warning(f"skipping teacher: {path} not found")
    student = None
    if "student_fp32" in wanted or "student_int8" in wanted:
        try:
            student = resolve_model_path(args.student)
        except FileNotFoundError as error:
            logger.warning(f"skipping the student: {error}")
    if student is not None and "student_fp32" in wanted:
        methods["student_fp32"] = _onnx_method(str(student), args.threads)
    if student is not None and "student_int8" in wanted:
        try:
            methods["student_int8"] = _onnx_method(str(resolve_model_path(args.student_int8)), args.threads)
        except FileNotFoundError as error:
            logger.warning(f"skipping student_int8: {error}")
    if student is not None:
        methods.update(_resized_students(args, wanted))
    if "baseline" in wanted:
        if Path(args.baseline).is_file():
            methods["baseline"] = _onnx_method(args.baseline, args.threads)
        else:
            logger.warning(f"skipping baseline: {args.baseline} not found (hierloc-export baseline)")
    if "thumbnail" in wanted:
        methods["thumbnail"] = (Thumbnail(), {"kind": "patch-normalised 32x24 thumbnail"})
    return methods


def _describe_all(describe, paths) -> tuple[np.ndarray, list[float]]:
    from ..images import read_image

    rows, times = [], []
    for path in paths:
        gray = read_image(path)
        start = time.perf_counter()
        rows.append(np.asarray(describe(gray), np.float32))
        times.append((time.perf_counter() - start) * 1e3)
    return np.stack(rows), times


def recall(database: np.ndarray, queries: np.ndarray, correct, pca_dim, halves: dict | None = None) -> dict:
    """Recall@k as the runtime retrieves: PCA fitted on the database (as ``map build`` does),
    inner product of the PCA'd, L2-normalised descriptors; k in RECALL_AT."""
    return recall_of_top(ranking(database, queries, pca_dim, max(RECALL_AT)), correct, halves)


def recall_of_top(top: np.ndarray, correct, halves: dict | None = None) -> dict:
    """Recall@k (k in RECALL_AT) of the rankings ``top`` (Q x >= 10), and of each of ``halves``' query subsets."""
    hits = np.stack([correct(q, top[q]) for q in range(len(top))])

    def of(rows):
        return {f"R@{k}": round(float(hits[rows, :k].any(axis=1).mean()), 4) if len(rows) else None for k in RECALL_AT}

    return {**of(np.arange(len(top))), **{name: of(np.asarray(rows, int)) for name, rows in (halves or {}).items()}}


def ranking(database: np.ndarray, queries: np.ndarray, pca, num: int) -> np.ndarray:
    """The top ``num`` database rows of every query, as the runtime retrieves (see :func:`recall`);
    ``pca``: a RetrievalConfig (pca_dim, whitening) or a pca_dim (plain PCA)."""

    database, queries = projected(database, queries, pca)
    return np.argsort(-(queries @ database.T), axis=1, kind="stable")[:, :num]


def projected(database: np.ndarray, queries: np.ndarray, pca) -> tuple[np.ndarray, np.ndarray]:
    """Both descriptor sets PCA'd (fitted on the database, as ``map build`` does) and L2-normalised."""
    from ..config import RetrievalConfig
    from ..localize.retrieval import fit_pca, project

    config = pca if isinstance(pca, RetrievalConfig) else RetrievalConfig(pca_dim=int(pca), whitening=0.0)
    mean, components = fit_pca(database, config.pca_dim, config.whitening, config.whitening_shrinkage)
    return project(database, mean, components), project(queries, mean, components)


def fused_entries(spec: dict, described: dict, weights, pca, rankings: dict) -> dict:
    """Each network method fused with the thumbnail: ``NAME+thumbnail@W``, the weighted sum of the two
    cosines as the runtime retrieves (:func:`hierloc.localize.thumbnail.fused_scores`), and
    ``NAME+thumbnail:rrf@W``, their reciprocal rank fusion; the summed rankings join ``rankings``
    (the re-ranking's input)."""
    from ..localize.thumbnail import fused_scores

    thumb_db, thumb_q = projected(*described["thumbnail"], pca)
    entries = {}
    for name, (database, queries) in described.items():
        if name == "thumbnail":
            continue
        net_db, net_q = projected(database, queries, pca)
        for weight in weights:
            summed = fused_scores(net_db, net_q, thumb_db, thumb_q, weight)
            ranked = reciprocal_rank_fusion(net_q @ net_db.T, thumb_q @ thumb_db.T, weight)
            for key, scores in ((f"{name}+thumbnail@{weight:g}", summed), (f"{name}+thumbnail:rrf@{weight:g}", ranked)):
                top = np.argsort(-scores, axis=1, kind="stable")[:, :50]
                entries[key] = {
                    **(recall_of_top(top, spec["correct"], spec.get("halves")) if spec["correct"] else {}),
                    **(_measures(spec, list(top)) if "map" in spec else {}),
                }
                if ":rrf" not in key:
                    rankings[key] = top
    return entries


def reciprocal_rank_fusion(scores_a: np.ndarray, scores_b: np.ndarray, weight: float, k: float = 60.0) -> np.ndarray:
    """Rank fusion, the alternative to the runtime's summed cosines, measured here only: (1 - w) / (k + rank_a) + w / (k + rank_b)
    over every database row (Q x K scores in, Q x K fused scores out; ranks from 1)."""
    scores_a, scores_b = np.atleast_2d(scores_a), np.atleast_2d(scores_b)

    def ranks(scores):
        order = np.argsort(-scores, axis=1, kind="stable")
        out = np.empty_like(order)
        np.put_along_axis(out, order, np.arange(1, scores.shape[1] + 1)[None, :].repeat(len(scores), 0), axis=1)
        return out

    return (1.0 - weight) / (k + ranks(scores_a)) + weight / (k + ranks(scores_b))


def _map_method(map) -> tuple:
    """The method 'map': the map's own retrieval graph (issue 32), descriptors as the runtime computes them."""
    from ..localize.retrieval import map_retrieval_model

    model = map_retrieval_model(map)

    def describe(gray):
        return model(gray).copy()

    return describe, {"model": f"{map.path} (its own retrieval graph)", "name": model.info.name, "dim": model.dim}


def search_timing(dim: int, config) -> dict:
    from ..localize.retrieval import GlobalIndex

    rng = np.random.default_rng(0)
    spectrum = np.geomspace(1.0, 0.05, dim).astype(np.float32)
    report = {}
    for count in (1_400, 100_000):
        database = rng.standard_normal((count, dim)).astype(np.float32) * spectrum
        database /= np.linalg.norm(database, axis=1, keepdims=True)
        queries = database[rng.choice(count, 50, replace=False)] + 0.05 * rng.standard_normal((50, dim)).astype(np.float32) * spectrum
        for mode, index in (
            ("exact", GlobalIndex(database, config.__class__(**{**config.__dict__, "exhaustive_max_keyframes": 10**9}))),
            ("two_stage", GlobalIndex(database, config.__class__(**{**config.__dict__, "exhaustive_max_keyframes": 0}))),
        ):
            times, results = [], []
            for query in queries:
                query = query / np.linalg.norm(query)
                start = time.perf_counter()
                results.append(index.search(query, 10))
                times.append((time.perf_counter() - start) * 1e3)
            report[f"{count}_{mode}_ms"] = round(float(np.median(times[5:])), 3)
            report.setdefault(f"_{count}_results", {})[mode] = results
        exact, approximate = report.pop(f"_{count}_results").values()
        overlap = np.mean([len(np.intersect1d(a, b)) / 10 for a, b in zip(exact, approximate)])
        report[f"{count}_two_stage_top10_overlap"] = round(float(overlap), 4)
    report["dim"] = dim
    report["two_stage"] = {
        "coarse_dim": config.coarse_dim,
        "shortlist": config.shortlist,
        "used_above_keyframes": config.exhaustive_max_keyframes,
    }
    return report


def _map_measures(spec: dict, database: np.ndarray, queries: np.ndarray, pca, rankings: dict | None = None, name="") -> dict:
    if "map" not in spec:
        return {}
    top = ranking(database, queries, pca, 50)
    if rankings is not None:
        rankings[name] = top
    return _measures(spec, list(top))


def _refuse_unused_flags(args) -> None:
    """A value out of its range is refused, and so is a flag whose methods or datasets are not run (it would change nothing)."""
    if not all(0.0 <= power <= 64.0 for power in args.adaptive_powers or []):
        raise ValueError(f"--adaptive-powers {args.adaptive_powers}: give powers from 0 to 64")
    if not all(0.0 <= w <= 1.0 for w in args.thumbnail_weights):
        raise ValueError(f"--thumbnail-weights {args.thumbnail_weights}: give weights from 0 to 1")
    if not all(0.0 <= w <= 1.0 for w in args.fusion_weights):
        raise ValueError(f"--fusion-weights {args.fusion_weights}: give weights from 0 to 1")
    if args.whitening is not None and not 0.0 <= args.whitening <= 1.0:
        raise ValueError(f"--whitening {args.whitening}: give a power from 0 to 1")
    refuse_ignored(args, "retrieval")  # hierloc.bench.options: what each method and dataset reads


def cmd_retrieval(args) -> int:
    from ..config import RetrievalConfig
    from ..machine import machine_description

    cv2.setNumThreads(args.threads)
    folders = [Path(d) for d in args.datasets] or [_data_root(None) / name for name in ("nordland", "herzjesu", "templering")]
    if args.map and len(folders) != 1:
        raise ValueError(f"--map {args.map}: give the one dataset the map was built from (got {len(folders)})")
    _refuse_unused_flags(args)
    methods = _methods(args)
    profile = None
    if args.map:
        from ..config import load_profile

        profile = load_profile(args.profile)
    pca = RetrievalConfig()
    if args.whitening is not None:
        pca = RetrievalConfig(whitening=args.whitening)
    if not methods:
        raise FileNotFoundError("no retrieval method available to benchmark")
    report = {
        "machine": machine_description(),
        "threads": args.threads,
        "pca": {"pca_dim": pca.pca_dim, "whitening": pca.whitening, "whitening_shrinkage": pca.whitening_shrinkage},
        "methods": {k: v[1] for k, v in methods.items()},
        "datasets": {},
        "time_per_image_ms": {},
    }
    all_times = {name: [] for name in methods}
    for folder in folders:
        dataset = folder.name
        if (folder / "summer").is_dir() and (folder / "winter").is_dir():
            spec = nordland(folder, args.nordland_step)
        elif (folder / "map").is_dir() and args.map:
            spec = hierloc_map_and_queries(folder, Path(args.map), args.max_distance)
            if "map" in args.methods and spec["map"].has("retrieval_graph_onnx"):
                methods = {**methods, "map": _map_method(spec["map"])}
                report["methods"]["map"] = methods["map"][1]
                all_times.setdefault("map", [])
        elif (folder / "map").is_dir():
            spec = map_and_queries(folder, args.max_distance)
        else:
            raise ValueError(f"{folder}: neither Nordland (summer/, winter/) nor the COLMAP layout (map/, images/)")
        entry = {"protocol": spec["protocol"]}
        network_rankings, described = {}, {}
        for name, (describe, _) in methods.items():
            started = time.perf_counter()
            database, t_db = _describe_all(describe, spec["database"])
            queries, t_q = _describe_all(describe, spec["queries"])
            all_times[name] += t_db + t_q
            described[name] = (database, queries)
            entry[name] = {
                **(recall(database, queries, spec["correct"], pca, spec.get("halves")) if spec["correct"] else {}),
                **_map_measures(spec, database, queries, pca, network_rankings, name),
                "median_ms_per_image": round(float(np.median(t_db + t_q)), 2),
                "wall_s": round(time.perf_counter() - started, 1),
            }
            logger.info(f"{dataset:10s} {name:13s} {json.dumps(entry[name])}")
        if "fused" in args.methods and "thumbnail" in described and len(described) > 1:
            for name, value in fused_entries(spec, described, args.thumbnail_weights, pca, network_rankings).items():
                entry[name] = value
                logger.info(f"{dataset:10s} {name:13s} {json.dumps(value)}")
        if "adaptive" in args.methods and "thumbnail" in described and len(described) > 1:
            sources = {name: projected(database, queries, pca) for name, (database, queries) in described.items()}
            of_top = (lambda top: recall_of_top(top, spec["correct"], spec.get("halves"))) if spec["correct"] else None
            powers = args.adaptive_powers or [RetrievalConfig().thumbnail_adaptive_power]
            for name, value in adaptive_entries(spec, sources, network_rankings, powers, of_top).items():
                entry[name] = value
                logger.info(f"{dataset:10s} {name:13s} {json.dumps(value)}")
        if "map" in spec and "votes" in args.methods:
            for name, value in votes_entries(spec, network_rankings, args.fusion_weights, profile).items():
                entry[name] = value
                logger.info(f"{dataset:10s} {name:13s} {json.dumps(value)}")
        if "map" in spec and "rerank" in args.methods:
            for name, value in rerank_entries(spec, network_rankings, args.rerank_modes, profile).items():
                entry[name] = value
                logger.info(f"{dataset:10s} {name:13s} {json.dumps(value)}")
        report["datasets"][dataset] = entry
    for name, times in all_times.items():
        spread = percentiles(times, (50, 90), digits=2)
        report["time_per_image_ms"][name] = {"median": spread["p50"], "p90": spread["p90"], "images": len(times)}
    teacher_ms = report["time_per_image_ms"].get("teacher", {}).get("median")
    if teacher_ms:
        report["teacher_over_method_speed_ratio"] = {
            name: round(teacher_ms / t["median"], 1) for name, t in report["time_per_image_ms"].items() if name != "teacher"
        }
    dims = [v[1].get("dim") for k, v in methods.items() if k.startswith("student")]
    config = RetrievalConfig()
    report["global_search"] = search_timing(min(int(dims[0]) if dims else 256, config.pca_dim), config)
    if "adaptive" in args.methods and "thumbnail" in report["methods"]:
        report["adaptive_search"] = adaptive_search_timing(config)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        from ..atomic import write_text_atomic

        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out, text)
    return 0
