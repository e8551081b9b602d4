"""When the ``hierloc-bench`` options that only some runs read are read; given to any other run, they are refused.

The rule of :mod:`hierloc.options` for the ``hierloc`` verbs, here for the benchmarks: an option that is
accepted and ignored (``--num-prior`` with ``--prior all``, ``--save-map`` with ``--map``, a step's options
without that step) lets the user believe it took effect. :data:`RULES` states, per verb, when each such
option is read; :func:`refuse_ignored` refuses one given a value other than its default where it is not,
before any work, in one line naming it and why. ``tests/bench/test_bench_options.py`` checks that every
rule names an option of its verb and that each refusal happens.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from ..options import given_options, record_defaults

#: (the options, as argparse ``dest``; whether this run reads them; why not, where it does not)
Rule = tuple[tuple[str, ...], object, str]

__all__ = ["RULES", "record_defaults", "refuse_ignored"]


def _nordland(folder: str) -> bool:
    return (Path(folder) / "summer").is_dir() and (Path(folder) / "winter").is_dir()


def _retrieval(args) -> list[Rule]:
    from .retrieval import METHODS

    methods = set(args.methods)
    networks = methods & {"teacher", "student_fp32", "student_int8", "baseline", "map"}
    # no dataset given: nordland, herzjesu and templering, both kinds
    nordland = not args.datasets or any(_nordland(d) for d in args.datasets)
    colmap = not args.datasets or not all(_nordland(d) for d in args.datasets)
    unknown = ", ".join(sorted(methods - set(METHODS)))
    return [
        (("methods",), not unknown, f"unknown method {unknown} (the methods: {', '.join(METHODS)})"),
        (("methods",), args.map or not methods & {"map", "votes", "rerank"}, "the methods map, votes and rerank run only with --map"),
        (
            ("methods",),
            not methods & {"fused", "adaptive"} or ("thumbnail" in methods and networks),
            "the methods fused and adaptive fuse a network method with the thumbnail: give both",
        ),
        (("rerank_modes",), args.map and "rerank" in methods, "only with --map and the method rerank (the re-ranking needs the map)"),
        (("fusion_weights",), args.map and "votes" in methods, "only with --map and the method votes (the fused rankings need both)"),
        (
            ("thumbnail_weights",),
            {"fused", "thumbnail"} <= methods,
            "only with the methods fused and thumbnail (the fused rankings need both)",
        ),
        (
            ("adaptive_powers",),
            {"adaptive", "thumbnail"} <= methods,
            "only with the methods adaptive and thumbnail (the fused rankings need both)",
        ),
        (
            ("profile",),
            args.map and methods & {"votes", "rerank"},
            "only with --map and the method votes or rerank (the methods it configures)",
        ),
        (("student",), "student_fp32" in methods, "only with the method student_fp32"),
        (("student_int8",), "student_int8" in methods, "only with the method student_int8"),
        (
            ("input_sizes",),
            methods & {"student_fp32", "student_int8"},
            "only with the method student_fp32 or student_int8 (it resizes them)",
        ),
        (("teacher",), "teacher" in methods, "only with the method teacher"),
        (("baseline",), "baseline" in methods, "only with the method baseline"),
        (("nordland_step",), nordland, "only with a Nordland dataset (summer/, winter/)"),
        (("max_distance",), colmap, "only with a dataset of the COLMAP layout (a Nordland frame is correct within +-2 frames)"),
        (("map",), not nordland, "a Nordland dataset is scored by frame numbers against its summer frames, never a map"),
    ]


def _scale(args) -> list[Rule]:
    return [
        (
            ("direct_frames", "budget_ms"),
            args.direct_points,
            "only with --direct-points (direct matching, and its crossover of the budget)",
        ),
        (("direct_points", "budget_ms"), args.direct_frames > 0, "no direct matching is timed with --direct-frames 0"),
    ]


def _results(args) -> list[Rule]:
    from .results import GENERATED

    shared = [name for name in args.datasets if name not in GENERATED]
    return [(("data",), shared, f"only with a dataset of the shared data in --datasets ({', '.join(GENERATED)}: generated into the cache)")]


def _recording(args) -> list[Rule]:
    steps = set(args.steps.split(","))
    replaying = steps & {"replay", "reading"}
    return [
        (("map_kind",), "maps" in steps, "only with the step maps (the bag the map is built from)"),
        (("replay_kind", "prior"), replaying, "only with the step replay or reading (the query bag, the localizer)"),
        (("compressed", "profile"), replaying or "maps" in steps, "only with the step maps, replay or reading (memory writes its own bag)"),
        (("soak_messages",), "memory" in steps, "only with the step memory"),
    ]


#: verb -> its rules for these parsed arguments
RULES: dict[str, Callable[[argparse.Namespace], list[Rule]]] = {
    "retrieval": _retrieval,
    "localize": lambda args: [(("num_prior",), args.prior != "all", "does nothing with --prior all (every keyframe is the prior)")],
    "scale": _scale,
    "baselines": lambda args: [(("save_map",), not args.map, "only without --map (the map given is used; none is built to save)")],
    "results": _results,
    "concurrency": lambda args: [(("gt", "threshold"), False, "no pose is scored here (it times the features beside the network)")],
    "recording": _recording,
    "tracking": lambda args: [(("jump",), args.segment > 0, "only with a spliced run (--segment > 0)")],
    "view": lambda args: [(("keyframes", "points"), not args.map, "only without --map (they size the synthetic map)")],
    "grow": lambda args: [
        (
            ("min_inliers", "frame_interval", "no_map_images", "keyframe_rule", "adjust", "repeats"),
            not args.merge_sfm,
            "apply to map update, not to the merge (--merge-sfm)",
        )
    ],
}


def refuse_ignored(args: argparse.Namespace, verb: str) -> None:
    """ValueError naming the options given that ``verb`` does not read with these arguments (its :data:`RULES`)."""
    given = given_options(args)
    for dests, read, why in RULES[verb](args):
        flags = [given[dest] for dest in dests if dest in given]
        if flags and not read:
            raise ValueError(f"{verb}: {', '.join(flags)}: {why}; refused")
