"""``hierloc-bench synthetic``: write the synthetic long sequence as a dataset folder.

``hierloc-bench synthetic [OUT] [--keyframes N] [--spacing M] [--queries Q] [--width W --height H]
[--seed S] [--rebuild]``

The shared datasets stop at 358 keyframes; the hierarchy's cost and benefit show on larger maps,
where the 10 retrieved frames of a densely recorded sequence are near-duplicates of each other.
:func:`hierloc.tools.synthetic.generate_long_sequence` renders one (a robot driving laps of a ring
corridor, ~2 laps of 1,000 frames 7.5 cm apart, and a second pass for queries) in the layout of
``../shared/data``, so ``hierloc-bench baselines OUT``, ``hierloc evaluate`` and ``compare`` take it
as they take a real set. Without OUT it goes to the cache (``$HIERLOC_CACHE/synthetic/<name>``),
where ``hierloc-bench results --datasets synthetic_long`` and ``compare synthetic_long`` find it.
A folder made with the same parameters is kept, not rendered again. Prints a JSON summary.

Measured on the shared 2-core machine (load 7-11): one view renders in ~0.5 s at 640x480 and
~0.13 s at 320x240; the whole 320x240 sequence (1,150 views) took 253 s to generate, and its
map (1,000 keyframes, 23k points) 713 s to build with ``hierloc-bench baselines``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

NAME = "synthetic_long"  # what results and compare call it


def add_parsers(verbs) -> None:
    from ..tools.synthetic import LONG_SEQUENCE

    p = verbs.add_parser("synthetic", help="write the synthetic long sequence (a robot's dense recording) as a dataset folder")
    p.add_argument("out", nargs="?", default=None, help="dataset folder to write (default: in the cache, see the module doc)")
    p.add_argument("--keyframes", type=int, default=LONG_SEQUENCE["num_keyframes"], help="map frames (default: %(default)s)")
    p.add_argument("--spacing", type=float, default=LONG_SEQUENCE["spacing"], help="metres between map frames (default: %(default)s)")
    p.add_argument("--queries", type=int, default=LONG_SEQUENCE["num_queries"], help="query frames (default: %(default)s)")
    p.add_argument(
        "--width", type=int, default=LONG_SEQUENCE["width"], help="image size (default: %(default)s x 480; 320 x 240 renders ~4x faster)"
    )
    p.add_argument("--height", type=int, default=LONG_SEQUENCE["height"])
    p.add_argument("--seed", type=int, default=LONG_SEQUENCE["seed"])
    p.add_argument("--rebuild", action="store_true", help="render again even if OUT holds the same sequence")
    p.set_defaults(func=cmd_synthetic)


def parameters_of(args) -> dict:
    return {
        "num_keyframes": args.keyframes,
        "spacing": args.spacing,
        "num_queries": args.queries,
        "width": args.width,
        "height": args.height,
        "seed": args.seed,
    }


def cache_dir(parameters: dict) -> Path:
    """Where the cache keeps a long sequence: one folder per parameter set, so that sizes coexist."""
    base = os.environ.get("HIERLOC_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "hierloc")
    p = parameters
    name = f"long-{p['num_keyframes']}kf-{p['spacing']:g}m-{p['num_queries']}q-{p['width']}x{p['height']}-seed{p['seed']}"
    return Path(base).expanduser() / "synthetic" / name


def long_sequence(out=None, rebuild: bool = False, **parameters) -> tuple[Path, float, bool]:
    """The long sequence's folder (``out``, or its cache folder), generated if missing or made with
    other parameters -> (path, seconds spent generating, whether generated now)."""
    from ..tools.synthetic import LONG_SEQUENCE, ensure_long_sequence

    wanted = {**LONG_SEQUENCE, **parameters}
    return ensure_long_sequence(Path(out) if out else cache_dir(wanted), rebuild=rebuild, **wanted)


def cmd_synthetic(args) -> int:
    parameters = parameters_of(args)
    path, seconds, generated = long_sequence(args.out, args.rebuild, **parameters)
    frames = parameters["num_keyframes"] + parameters["num_queries"]
    summary = {
        "dataset": str(path),
        "parameters": parameters,
        "generated": generated,
        "generation_s": round(seconds, 1),
        # rendering, PNG encoding and writing, per view (0 when the folder was kept)
        "per_view_ms": round(1000 * seconds / frames, 1) if generated else None,
    }
    print(json.dumps(summary, indent=1))
    return 0
