"""A stream's report from its records (issue 19): the shares of tracked frames, of frames where the
network ran, of relocalizations with the network off the critical path, of consistent poses, and the
wrong-but-consistent poses where the records carry the truth. Read by ``replay``, ``evaluate``, the
recording import and the benchmarks, never by the per-frame path (:mod:`hierloc.stream.tracking`)."""

from __future__ import annotations

#: a consistent pose farther than this from the truth is a wrong-but-consistent pose (issue 19)
WRONG_POSE_M = 0.5


def stream_summary(records, wrong_m: float = WRONG_POSE_M) -> dict:
    """A stream's share of tracked frames (the network skipped), of frames where the network ran, of
    relocalizations with the network off the critical path (``background``),
    of consistent poses, the unconfirmed poses published, and (records with the truth) the
    consistent poses more than ``wrong_m`` off, from its schema-1 records."""
    records = list(records)
    count = len(records)

    def share(test) -> float | None:
        return round(sum(1 for r in records if test(r)) / count, 4) if count else None

    return {
        "frames": count,
        "tracking_share": share(lambda r: r.get("prior_used") == "tracking"),
        "network_share": share(lambda r: float((r.get("timings_ms") or {}).get("network", 0.0)) > 0.0),
        "background_share": share(lambda r: r.get("prior_used") == "background"),
        "consistent_share": share(lambda r: r.get("consistent") is True),
        "unconfirmed_poses": sum(1 for r in records if r.get("success") and r.get("consistent") is False),
        "wrong_consistent_poses": sum(1 for r in records if r.get("consistent") is True and (r.get("position_error_m") or 0.0) > wrong_m),
    }
