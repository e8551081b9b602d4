"""``hierloc-bench retrieval``'s methods that reorder a network's ranking with the frame's own
local features and the map (``--map``): ``votes`` (:class:`hierloc.localize.votes.KeyframeVotes`,
``retrieval.fusion: votes``) and ``rerank`` (:class:`hierloc.localize.votes.GeometricRerank`,
``retrieval.rerank``), and the place / prior recall every map method reports."""

from __future__ import annotations

import time

import numpy as np

from ..log import get_logger
from ..profiler import percentiles

logger = get_logger("bench")


def _measures(spec: dict, rankings: list) -> dict:
    from ..eval.prior_recall import prior_recall

    measure = prior_recall(spec["map"], rankings, spec["truths"], at=(10, 50))
    return {"place_recall": measure["place_recall"], "prior_recall": measure["prior_recall"]}


def votes_entries(spec: dict, network_rankings: dict, weights, profile=None) -> dict:
    """The method 'votes' (the query's own RootSIFT voting through the map's vocabulary, no network)
    and each network method fused with it (``NAME+votes@W``), as ``retrieval.fusion: votes`` ranks."""
    from ..config import load_profile
    from ..features import make_extractor
    from ..images import read_image
    from ..localize.votes import KeyframeVotes, fuse_rankings

    profile = profile or load_profile("default")
    extractor = make_extractor(profile.features)
    votes = KeyframeVotes(spec["map"], profile.matching.ratio)
    voted, feature_ms, vote_ms = [], [], []
    for path in spec["queries"]:
        gray = read_image(path)
        start = time.perf_counter()
        descriptors = extractor(gray).descriptors
        middle = time.perf_counter()
        voted.append(votes.rank(descriptors, profile.retrieval.fusion_candidates))
        vote_ms.append((time.perf_counter() - middle) * 1e3)
        feature_ms.append((middle - start) * 1e3)
    entries = {
        "votes": {
            **_measures(spec, voted),
            "median_features_ms": round(float(np.median(feature_ms)), 2),
            "median_votes_ms": round(float(np.median(vote_ms)), 2),
            "p90_votes_ms": round(float(np.percentile(vote_ms, 90)), 2),
        }
    }
    for name, top in network_rankings.items():
        for weight in weights:
            fused, fuse_ms = [], []
            for q in range(len(voted)):
                start = time.perf_counter()
                fused.append(fuse_rankings(top[q], voted[q], weight, 50))
                fuse_ms.append((time.perf_counter() - start) * 1e3)
            entries[f"{name}+votes@{weight:g}"] = {**_measures(spec, fused), "median_fusion_ms": round(float(np.median(fuse_ms)), 3)}
    return entries


def rerank_entries(spec: dict, network_rankings: dict, modes, profile=None) -> dict:
    """Each network method's top 50 re-ranked geometrically (``NAME+rerank:MODE``), as
    ``retrieval.rerank: MODE`` reorders them in the localizer, with the re-rank's ms a frame;
    ``prior_frames``: the measures of the N prior frames the profile's localizer keeps of that
    ranking (its clusterer's selection, ``localizer.prior_candidates`` / ``prior_min_new_points``)."""
    from ..config import load_profile
    from ..eval.prior_recall import prior_recall
    from ..features import make_extractor
    from ..images import read_image
    from ..localize.clustering import make_clusterer
    from ..localize.priors import make_fusion

    if any(camera is None for camera in spec["cameras"]):
        logger.warning("skipping the geometric re-ranking: the dataset has no queries_with_intrinsics.txt for every query")
        return {}
    profile = profile or load_profile("default")
    extractor = make_extractor(profile.features, profile.retrieval)
    num = int(profile.retrieval.num_prior_frames)
    clusterer = make_clusterer(spec["map"], profile.localizer, max(num * 2, 32))
    rerankers = {
        mode: make_fusion(spec["map"], profile.replace(retrieval={"rerank": mode, "fusion": "none"}, localizer={"prior": "retrieval"}))
        for mode in modes
    }
    if any(r is None for r in rerankers.values()):
        logger.warning("skipping the geometric re-ranking: the map has no matching vocabulary (match_words)")
        return {}
    reranked = {(name, mode): [] for name in network_rankings for mode in modes}
    times = {key: [] for key in reranked}
    for q, (path, camera) in enumerate(zip(spec["queries"], spec["cameras"])):
        features = extractor(read_image(path), camera)
        for (name, mode), out in reranked.items():
            start = time.perf_counter()
            out.append(rerankers[mode].reorder(network_rankings[name][q], features, 50))
            times[(name, mode)].append((time.perf_counter() - start) * 1e3)
    entries = {}
    for (name, mode), out in reranked.items():
        spread = percentiles(times[(name, mode)], (50, 90), digits=2)
        kept = [clusterer.select_prior(ranking, num) for ranking in out]
        used = prior_recall(spec["map"], kept, spec["truths"], at=(num,))
        entries[f"{name}+rerank:{mode}"] = {
            **_measures(spec, out),
            "prior_frames": {"place_recall": used["place_recall"], "prior_recall": used["prior_recall"]},
            "median_rerank_ms": spread["p50"],
            "p90_rerank_ms": spread["p90"],
        }
    return entries
