"""``hierloc evaluate`` and its methods: localization methods compared on one map and query set.

Kept apart from the per-frame package (nothing on the robot's path imports it) and from the
benchmarks (``hierloc.bench``: timings), as hloc keeps its evaluation apart from its stages. The
methods (``methods.py``) are hierloc's settings and the paper's baselines (``direct_freak.py``,
``freak_index.py``, the hloc-style reference ``hloc.py``); ``report.py`` and ``plots.py`` write the
results.
"""
