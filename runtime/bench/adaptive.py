"""``hierloc-bench retrieval``'s method ``adaptive``: each network method and the thumbnail fused per query
(``retrieval.thumbnail_fusion: adaptive``, :class:`hierloc.localize.thumbnail.AdaptiveIndex`), ranked by the
runtime's own index, and that search's cost at 1,400 to 100,000 keyframes."""

from __future__ import annotations

import time

import numpy as np

from .reranked import _measures


def adaptive_entries(spec: dict, projected: dict, rankings: dict, powers, recall=None) -> dict:
    """Each network method fused with the thumbnail per query, ``NAME+thumbnail:adaptive@P`` for every
    ``retrieval.thumbnail_adaptive_power`` P of ``powers``, ranked by the
    runtime's own :class:`~hierloc.localize.thumbnail.AdaptiveIndex` (exact or two-stage as the default
    ``RetrievalConfig`` decides), with its ms a query and the thumbnail's share. ``projected``: each method's
    PCA'd (database, queries), the thumbnail's among them; ``recall(top)``: the dataset's R@k of a ranking,
    where it has them; the rankings join ``rankings`` (the re-ranking's input)."""
    from ..config import RetrievalConfig
    from ..localize.thumbnail import AdaptiveIndex

    thumb_db, thumb_q = projected["thumbnail"]
    entries = {}
    for name, (net_db, net_q) in projected.items():
        if name == "thumbnail":
            continue
        for power in powers:
            index = AdaptiveIndex(net_db, thumb_db, RetrievalConfig(thumbnail_adaptive_power=power))
            entries[f"{name}+thumbnail:adaptive@{power:g}"] = _ranked(
                spec, index, net_q, thumb_q, rankings, f"{name}+thumbnail:adaptive@{power:g}", recall
            )
    return entries


def _ranked(spec: dict, index, net_q, thumb_q, rankings: dict, key: str, recall) -> dict:
    top, times, shares = [], [], []
    for network_query, thumb_query in zip(net_q, thumb_q):
        start = time.perf_counter()
        top.append(index.search(network_query, thumb_query, 50))
        times.append((time.perf_counter() - start) * 1e3)
        shares.append(index.last_shares[1])
    top = np.stack(top)
    rankings[key] = top
    return {
        **(recall(top) if recall is not None else {}),
        **(_measures(spec, list(top)) if "map" in spec else {}),
        "median_search_ms": round(float(np.median(times)), 3),
        "thumbnail_share": {
            "mean": round(float(np.mean(shares)), 3),
            "p10": round(float(np.percentile(shares, 10)), 3),
            "p90": round(float(np.percentile(shares, 90)), 3),
        },
        "references": {"network": round(index.references[0], 3), "thumbnail": round(index.references[1], 3)},
    }


def adaptive_search_timing(config) -> dict:
    """ms a query of the adaptive search (two 512-dim sources, random unit rows with a PCA-like spectrum)
    at 1,400 and 10,000 keyframes (exact) and 100,000 (two-stage, as ``RetrievalConfig`` decides)."""
    from ..localize.thumbnail import AdaptiveIndex

    rng = np.random.default_rng(1)
    dim = config.pca_dim
    spectrum = np.geomspace(1.0, 0.05, dim).astype(np.float32)
    report = {}
    for count in (1_400, 10_000, 100_000):
        sources = []
        for _ in range(2):
            rows = rng.standard_normal((count, dim)).astype(np.float32) * spectrum
            sources.append(rows / np.linalg.norm(rows, axis=1, keepdims=True))
        start = time.perf_counter()
        index = AdaptiveIndex(*sources, config)  # the moments and the references, once a map
        report[f"{count}_setup_ms"] = round((time.perf_counter() - start) * 1e3, 1)
        times = []
        for q in rng.choice(count, 30, replace=False):
            start = time.perf_counter()
            index.search(sources[0][q], sources[1][q], 10)
            times.append((time.perf_counter() - start) * 1e3)
        report[f"{count}_{'exact' if index.exhaustive else 'two_stage'}_ms"] = round(float(np.median(times[5:])), 3)
    report["dim"] = dim
    return report
