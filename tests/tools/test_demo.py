"""``hierloc demo`` end to end on a small synthetic scene, plus its cache and report helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hierloc.cli.main import main
from hierloc.tools import demo

# 12 map frames (30 degrees apart) and 6 queries: enough overlap, a few seconds to build.
SMALL = {"num_map_frames": 12, "num_query_frames": 6, "seed": 1}


def test_cache_dir_honours_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("HIERLOC_CACHE", str(tmp_path / "c"))
    assert demo.default_cache_dir() == tmp_path / "c" / "demo"
    monkeypatch.delenv("HIERLOC_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert demo.default_cache_dir() == tmp_path / "x" / "hierloc" / "demo"


@pytest.mark.slow
def test_demo_localizes_the_queries_and_caches(tmp_path, capsys, monkeypatch):
    report = demo.run_demo(tmp_path / "demo", "default", scene=SMALL)
    acc = report["localization"]
    # Exact ground truth and sub-pixel rendering: at least 5 of the 6 queries within 2 cm and
    # 1 degree (the full demo scene measures about 1.3 mm / 0.02 degree medians).
    errors = [(e["position_error_m"], e["rotation_error_deg"]) for e in _poses(tmp_path / "demo", "default")]
    within = sum(1 for t, r in errors if t is not None and t <= 0.02 and r <= 1.0)
    assert within >= 5, errors
    assert acc["queries"] == 6 and acc["localized"] >= 5
    assert report["map"]["median_reprojection_error_px"] < 0.5  # the renderer is geometrically exact
    assert report["map"]["points"] > 1000
    assert report["cached"] == {"scene": False, "map": False}
    assert "localized:" in capsys.readouterr().out

    # Second run: through the command line, scene and map come from the cache.
    monkeypatch.setattr(demo, "DEMO_SCENE", {**demo.DEMO_SCENE, **SMALL})
    # --cache is the cache root, as HIERLOC_CACHE is: the demo lives in its demo/.
    assert main(["demo", "--cache", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "demo" / "run-default" / "report.json").read_text())
    assert again["cached"] == {"scene": True, "map": True}
    assert again["map"]["points"] == report["map"]["points"]
    assert again["localization"]["localized"] == acc["localized"]

    # Asking for another scene in the same cache regenerates it instead of reusing stale files.
    other = demo.prepare_scene(tmp_path / "demo", {**demo.DEMO_SCENE, **SMALL, "seed": 2}, quiet=True)
    assert other[2] is True


def _poses(cache, profile):
    lines = (cache / f"run-{profile}" / "poses.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def test_prior_is_retrieval_when_it_can_run_else_all(monkeypatch):
    from hierloc.config import load_profile
    from hierloc.localize import retrieval
    from hierloc.tools.synthetic import synthetic_map

    small_map = synthetic_map(8, 300, seed=0)
    profile = load_profile("default")

    class StubRetrieval:
        def __init__(self, map, profile):
            self.last_timings = {}

        def prior_frames(self, image_gray, num):
            return np.arange(min(num, 8), dtype=np.int32)

    monkeypatch.setattr(retrieval, "RetrievalPrior", StubRetrieval)
    localizer, prior, why = demo.make_localizer(small_map, profile)
    assert (prior, why) == ("retrieval", "") and isinstance(localizer.prior_source, StubRetrieval)
    assert localizer.profile.localizer.prior == "retrieval"

    def unavailable(map, profile):
        raise FileNotFoundError("no retrieval model here")

    monkeypatch.setattr(retrieval, "RetrievalPrior", unavailable)
    localizer, prior, why = demo.make_localizer(small_map, profile)
    assert prior == "all" and "no retrieval model here" in why
    assert localizer.profile.localizer.prior == "all"
