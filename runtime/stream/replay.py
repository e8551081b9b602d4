"""Replay: localize recorded query images against a map, one JSON line per query, and a report.

``hierloc replay --map MAP --images DIR --queries LIST [--gt GT] [--prior retrieval|oracle|all]
--out poses.jsonl --report report.json [--resume]``

* queries: hloc's ``queries_with_intrinsics.txt`` (``name MODEL W H params...``), or every
  image of ``--images`` (sorted) with the one camera ``--camera "PINHOLE W H fx fy cx cy"``;
* ground truth: ``queries_gt.txt`` (``name qw qx qy qz tx ty tz``, camera_from_world as COLMAP);
* a kapture folder (``.../query`` with ``sensors/``) works for both: its records are the queries
  (``--images`` is then its ``sensors/records_data``) and its trajectories the ground truth;
* poses.jsonl: one line per query, written and flushed as soon as the query is done, so a crash
  loses nothing written; ``--resume`` skips the queries already there;
* report.json (written atomically): see :func:`hierloc.metrics.build_report`.

A line of poses.jsonl is the service's schema-1 record (:mod:`hierloc.localize.records`; README "Pose
records": ``frame`` is the query's index in the query list, ``world_from_camera``, ``covariance``,
``setting``, ``timings_ms``, the localizer's diagnosis, ...) plus ``truth`` (world_from_camera, null
without ground truth), ``position_error_m`` and ``rotation_error_deg``. ``--budget MS`` turns the
governor on with that frame budget; the report then has ``budget_ms``, ``over_budget_fraction``
and ``settings_over_time``.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..atomic import write_json_atomic
from ..config import Profile, load_profile
from ..geometry import Camera
from ..images import IMAGE_SUFFIXES, read_image
from ..localize.governor import budget_profile
from ..log import Progress
from ..threads import configure_threads
from .sequence import PoseLog, run_frame


def list_images(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursive), as sorted relative paths."""
    names = [str(p.relative_to(images_dir)) for p in images_dir.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(names)


def _kapture_records(path):
    from ..formats.kapture import read_kapture

    return read_kapture(path, require_poses=False)


def query_path(images_dir: Path, name: str) -> Path:
    """The query's file: a relative path inside ``images_dir`` (no ``..``, not absolute)."""
    from ..formats.inputs import inside_folder

    try:
        return inside_folder(images_dir, name, "--images")
    except ValueError:
        raise ValueError(f"query name {name!r}: not a relative path inside --images; refused") from None


def replay_profile(profile: Profile | str, prior: str | None, budget_ms: float | None, device: str | None = None) -> Profile:
    """A replay's profile (a name, a path or a Profile) with its command line's prior source and
    frame budget (``--prior``, ``--budget``, ``--device``): one rule for every replay's input."""
    from ..localize.priors import PRIOR_SOURCES

    if isinstance(profile, (str, os.PathLike)):
        profile = load_profile(profile)
    if prior is not None:
        if prior not in PRIOR_SOURCES:
            raise ValueError(f"unknown prior {prior!r}; use one of {PRIOR_SOURCES}")
        profile = profile.replace(localizer={"prior": prior})
    return budget_profile(profile, budget_ms, device)


def replay_inputs(images_dir: Path, queries, camera, gt) -> tuple[list, dict | None]:
    """``([(name, Camera)], {name: world_from_camera} or None)`` of a replay: a query list (hloc's,
    or a kapture folder), or every image of ``images_dir`` with one ``camera``; the ground truth
    likewise (a ``queries_gt.txt`` path, a kapture folder or a dict)."""
    from ..formats.queries import load_dataset_queries, load_queries_gt

    if isinstance(camera, str):
        try:
            camera = Camera.from_string(camera)
        except ValueError as error:
            raise ValueError(f"--camera: {error}") from None
    if queries is None:
        if camera is None:
            raise ValueError("give a query list (queries_with_intrinsics.txt) or one --camera for every image")
        queries = [(name, camera) for name in list_images(images_dir)]
        if not queries:
            raise ValueError(f"{images_dir}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    elif isinstance(queries, (str, os.PathLike)):
        if (Path(queries) / "sensors").is_dir():  # a kapture folder (e.g. virtual_gallery/query)
            queries = [(r.name, r.camera) for r in _kapture_records(queries)]
        else:
            queries = load_dataset_queries(queries)
    if isinstance(gt, (str, os.PathLike)):
        if (Path(gt) / "sensors").is_dir():
            gt = {r.name: r.world_from_camera for r in _kapture_records(gt)}
        else:
            gt = load_queries_gt(gt)
    if not queries:
        raise ValueError(f"{images_dir if camera is not None else 'the query list'}: no queries; nothing to localize")
    return queries, gt


def replay(
    map,
    images_dir,
    out_path,
    queries=None,
    camera: Camera | str | None = None,
    gt=None,
    prior: str | None = None,
    profile: Profile | str = "default",
    report_path=None,
    resume: bool = False,
    progress: bool = True,
    localizer=None,
    budget_ms: float | None = None,
    device: str | None = None,
    stream: bool = False,
) -> dict:
    """Localize every query, writing ``out_path`` (JSON lines) and ``report_path``; returns the report.

    ``map``: a :class:`hierloc.map.Map` or its path. ``queries``: a ``queries_with_intrinsics.txt``
    path or a list of ``(name, Camera)``; ``None`` with ``camera`` given: every image in
    ``images_dir`` with that camera. ``gt``: a ``queries_gt.txt`` path or ``{name:
    world_from_camera}``. ``prior``: ``retrieval``, ``oracle`` (needs ``gt``) or ``all``;
    ``None``: the profile's. ``localizer``: reuse an existing :class:`hierloc.localize.localizer.Localizer`
    (its map and profile win). The report is also returned when ``report_path`` is ``None``.
    ``stream``: the queries in the order given are one camera's stream, tracked
    (:class:`hierloc.stream.tracking.Tracker`; stamps: :func:`hierloc.stream.tracking.stream_stamp`); the report
    gains ``stream`` (:func:`hierloc.stream.summary.stream_summary`).
    """
    from ..localize.localizer import Localizer
    from ..localize.priors import oracle_prior_frames
    from ..map import Map
    from ..metrics import build_report

    images_dir = Path(images_dir)
    out_path = Path(out_path)
    queries_arg, gt_arg, profile_arg = queries, gt, profile
    if not images_dir.is_dir():
        raise ValueError(f"{images_dir}: image folder not found")
    profile = replay_profile(profile, prior, budget_ms, device)
    prior = profile.localizer.prior
    queries, gt = replay_inputs(images_dir, queries, camera, gt)
    if prior == "oracle" and gt is None:
        raise ValueError("the oracle prior needs ground truth (--gt queries_gt.txt)")
    read = [p for p in (queries_arg, gt_arg) if isinstance(p, (str, os.PathLike))]
    read += [
        (f"--{k}", Path(v))
        for k, v in (("profile", profile_arg), ("device", device))
        if isinstance(v, (str, os.PathLike)) and os.path.isfile(v)
    ]
    check_replay_outputs(out_path, report_path, map, images_dir, read)
    if localizer is None:
        if not isinstance(map, Map):
            map = Map.load(map)
        configure_threads(profile, stream=stream)
        localizer = Localizer(map, profile)  # refuses a prior that cannot run, with the reason
    map = localizer.map
    num_prior = int(localizer.profile.retrieval.num_prior_frames)
    if stream:
        from .tracking import Tracker, stream_stamp

        if not getattr(localizer, "tracks", False):
            localizer = Tracker(localizer)
        interval = float(localizer.profile.stream.frame_interval_s)

        def localize(image, camera, prior_frames=None, index=0, name=""):
            return localizer.localize(image, camera, prior_frames=prior_frames, stamp=stream_stamp(name, index, interval))
    else:

        def localize(image, camera, prior_frames=None, index=0, name=""):
            return localizer.localize(image, camera, prior_frames=prior_frames)

    with PoseLog(out_path, resume) as log:
        todo = [(index, name, cam) for index, (name, cam) in enumerate(queries) if name not in log]
        localized = sum(1 for r in log.records if r.get("success"))
        total = len(log.records) + len(todo)
        bar = Progress(len(todo), "replay", progress)
        max_pixels = localizer.profile.features.max_image_pixels
        for index, name, query_camera in todo:
            truth = gt.get(name) if gt is not None else None
            prior_frames = None
            if prior == "oracle":
                if truth is None:
                    raise ValueError(f"oracle prior: no ground truth for query {name!r}")
                prior_frames = oracle_prior_frames(map, truth, num_prior)
            record, result = run_frame(
                localizer,
                index,
                name,
                lambda image: localize(image, query_camera, prior_frames, index, name),
                lambda: read_image(query_path(images_dir, name), max_pixels),
                truth,
                with_errors=gt is not None,  # a run without ground truth has no accuracy keys
            )
            log.write(record)
            localized += bool(record["success"])
            last_ms = result.timings["total"] if result is not None else 0.0
            bar.update(note=f"{len(log.records)}/{total} done, {localized} localized, last {last_ms:.0f} ms")
        records = log.records
    report = build_report(records, with_ground_truth=gt is not None)
    governor = localizer.profile.governor
    report.update(budget_report(records, float(governor.frame_budget_ms) if governor.enabled else None))
    if stream:
        from .summary import stream_summary

        report["stream"] = stream_summary(records)
    if report_path is not None:
        write_json_atomic(Path(report_path), report)
    return report


def check_replay_outputs(out_path: Path, report_path, map, images_dir: Path | None, read: list, extra_outputs: list = ()) -> None:
    """Every output of a replay (folder or bag: ``--out``, ``--report``, ``extra_outputs`` such as
    ``--out-tum``, ``--out-bag``) against every input (``read``: paths or (what, path)) and each
    other, before anything is opened (:func:`hierloc.formats.inputs.check_outputs`, the one rule). The
    image folder may receive an output (its images are found by suffix); a bag folder may not."""
    from ..formats.inputs import check_outputs

    inputs = [("--images", images_dir)] if images_dir is not None else []
    inputs += [p if isinstance(p, tuple) else ("an input", Path(p)) for p in read]
    if isinstance(map, (str, os.PathLike)):
        inputs.append(("--map", Path(map)))
    outputs = [("--out", out_path)] + ([("--report", Path(report_path))] if report_path is not None else [])
    outputs += [(what, Path(path)) for what, path in extra_outputs if path is not None]
    check_outputs(outputs, inputs, open_folders=("--images",))


def budget_report(records: list[dict], budget_ms: float | None) -> dict:
    """``budget_ms``, ``over_budget_fraction`` and the settings over time (runs of frames)."""
    runs: list[dict] = []
    for index, record in enumerate(records):
        setting = record.get("setting") or {}
        if runs and runs[-1]["setting"] == setting:
            runs[-1]["frames"] += 1
        else:
            runs.append({"first_frame": index, "frames": 1, "setting": setting})
    totals = [float((r.get("timings_ms") or {}).get("total", 0.0)) for r in records]
    over = sum(t > budget_ms for t in totals) / len(totals) if budget_ms and totals else None
    return {"budget_ms": budget_ms, "over_budget_fraction": over, "settings_over_time": runs}
