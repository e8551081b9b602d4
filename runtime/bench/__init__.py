"""``hierloc-bench``: benchmarks and baselines, kept apart from the per-frame package.

Nothing on the robot's per-frame path imports this package; it imports the stages, never the
other way round. The entry point is ``hierloc.bench:main``. The verbs are imported by
:func:`main`, not here: ``hierloc evaluate`` imports ``hierloc.eval.evaluate`` alone.
"""


def main(argv: list[str] | None = None) -> int:
    from .cli import main as run

    return run(argv)


__all__ = ["main"]
