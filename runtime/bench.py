"""``hierloc-bench``: timing and accuracy reports, one verb per report.

Speed is measured here, never in unit tests. Every report names the machine it ran on and
quotes medians (and ratios measured in the same run).
"""

from __future__ import annotations

import argparse
import platform
import sys

import psutil


def machine_description() -> dict:
    import cv2
    import numpy as np
    import onnxruntime

    return {
        "cpu": platform.processor() or platform.machine(),
        "logical_cores": psutil.cpu_count(logical=True),
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "onnxruntime": onnxruntime.__version__,
        "platform": platform.platform(),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hierloc-bench", description=__doc__)
    verbs = parser.add_subparsers(dest="verb", required=True)
    from . import bench_baselines, bench_localizer, bench_retrieval

    bench_retrieval.add_parsers(verbs)
    bench_localizer.add_parsers(verbs)
    bench_baselines.add_parsers(verbs)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"hierloc-bench: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
