"""How good a prior is, against the oracle's keyframes (issue 32): place recall and prior recall.

The oracle (:func:`hierloc.localize.priors.oracle_prior_frames`) ranks the keyframes facing within 60
degrees of the true pose by camera-centre distance. For N prior frames of a query:

* **place recall @N**: the share of queries whose N prior frames include one that shares at least
  ``PLACE_SHARE`` (20 %) of its map points with the oracle's ``PLACE_ORACLE_FRAMES`` (3) nearest
  keyframes: the prior found the place, and the place search around it can localize;
* **prior recall @N**: the share whose N prior frames include one of the oracle's N (stricter).

A query without any keyframe facing it still has an oracle (the others, ranked by angle), so
every query counts. No queries: the recalls are None (nothing was measured).
"""

from __future__ import annotations

import numpy as np

from ..localize.priors import oracle_prior_frames

PLACE_SHARE = 0.2
PLACE_ORACLE_FRAMES = 3
DEFAULT_AT = (10, 50)


def place_points(map, keyframes) -> np.ndarray:
    """The sorted, unique map points the keyframes observe."""
    parts = [np.asarray(map.keyframe_points(int(k))) for k in keyframes]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int32)


def shares_place(map, frame: int, place: np.ndarray, share: float = PLACE_SHARE) -> bool:
    """Whether ``frame`` observes ``place``'s points for at least ``share`` of its own points."""
    points = np.asarray(map.keyframe_points(int(frame)))
    if len(points) == 0:
        return False
    return np.isin(points, place, assume_unique=False).sum() >= share * len(points)


def query_hits(map, ranking, truth: np.ndarray, at=DEFAULT_AT) -> dict:
    """``{N: (place_hit, prior_hit)}`` for one query: its ``ranking`` (keyframes, best first; the
    first N are its N prior frames) against the oracle of ``truth`` (world_from_camera)."""
    ranking = np.asarray(ranking, dtype=np.int64).reshape(-1)
    oracle = oracle_prior_frames(map, np.asarray(truth, np.float64), max(max(at), PLACE_ORACLE_FRAMES))
    place = place_points(map, oracle[:PLACE_ORACLE_FRAMES])
    hits = {}
    for n in at:
        top = ranking[:n]
        place_hit = any(shares_place(map, f, place) for f in top)
        prior_hit = bool(np.isin(top, oracle[:n]).any())
        hits[int(n)] = (bool(place_hit), prior_hit)
    return hits


def prior_recall(map, rankings, truths, at=DEFAULT_AT) -> dict:
    """Both measures over queries: ``rankings`` and ``truths`` are parallel lists (one ranking and
    one world_from_camera a query). Returns ``{"queries": Q, "place_recall": {"N": r},
    "prior_recall": {"N": r}}`` (keys as strings, for JSON; r None without queries)."""
    rankings, truths = list(rankings), list(truths)
    if len(rankings) != len(truths):
        raise ValueError(f"prior_recall: {len(rankings)} rankings for {len(truths)} ground-truth poses")
    at = tuple(int(n) for n in at)
    place = dict.fromkeys(at, 0)
    prior = dict.fromkeys(at, 0)
    for ranking, truth in zip(rankings, truths):
        for n, (place_hit, prior_hit) in query_hits(map, ranking, truth, at).items():
            place[n] += place_hit
            prior[n] += prior_hit
    count = len(rankings)

    def share(hits: dict) -> dict:
        return {str(n): (round(hits[n] / count, 4) if count else None) for n in at}

    return {"queries": count, "place_recall": share(place), "prior_recall": share(prior)}


def format_prior_recall(measure: dict) -> str:
    """``place 0.64 / prior 0.36 @10; place 0.9 / prior 0.7 @50`` (one line for logs and reports)."""
    parts = []
    for n in measure.get("place_recall", {}):
        place, prior = measure["place_recall"][n], measure["prior_recall"][n]
        if place is None:
            parts.append(f"@{n}: no queries")
        else:
            parts.append(f"place {place:.2f} / prior {prior:.2f} @{n}")
    return "; ".join(parts)


def method_prior_recall(map, profile, methods, records, queries, gt, images_dir, progress=None) -> dict:
    """Per method of ``hierloc evaluate``: the measures of the prior frames it used (its records'
    ``prior_frames``, at the profile's N) and of its source's own ranking at N and at 50 (the
    retrieval network's top 50, or the oracle's). ``methods``: id -> prior (``retrieval``,
    ``oracle``, ``all``); ``all`` ranks nothing (every keyframe is its prior)."""
    from ..formats.inputs import inside_folder
    from ..images import read_image
    from ..localize.priors import make_prior_source

    num = int(profile.retrieval.num_prior_frames)
    at = tuple(sorted({num, 50}))
    truths = [gt[name] for name, _ in queries]
    rankings: dict[str, list] = {}
    source_names: dict[str, str] = {}
    if "retrieval" in methods.values():
        source = make_prior_source("retrieval", map, profile)
        source_names["retrieval"] = getattr(source, "similarity", getattr(source, "descriptor_source", "student"))
        rankings["retrieval"] = []
        for name, _ in queries:
            image = read_image(inside_folder(images_dir, name, "--images"), profile.features.max_image_pixels)
            rankings["retrieval"].append(np.asarray(source.prior_frames(image, max(at))).copy())
            if progress is not None:
                progress.update(1, f"prior ranking {name}")
    if "oracle" in methods.values():
        source_names["oracle"] = "oracle"
        rankings["oracle"] = [oracle_prior_frames(map, truth, max(at)) for truth in truths]
    result = {}
    for method_id, prior in methods.items():
        if prior == "all":  # every keyframe, no prior frames: a place recall of 0 would read as a failed prior
            result[method_id] = {"source": "all keyframes (no prior)"}
            continue
        used = [records[method_id][name].get("prior_frames") or [] for name, _ in queries]
        entry = {"source": source_names.get(prior, prior), "used": prior_recall(map, used, truths, at=(num,))}
        if prior in rankings:
            entry["ranking"] = prior_recall(map, rankings[prior], truths, at=at)
        result[method_id] = entry
    return result
