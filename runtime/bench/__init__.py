"""``hierloc-bench``: benchmarks and baselines, kept apart from the per-frame package.

Nothing on the robot's per-frame path imports this package; it imports the stages, never the
other way round. The entry point is ``hierloc.bench:main``.
"""

from .cli import main

__all__ = ["main"]
