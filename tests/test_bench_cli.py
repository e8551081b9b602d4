"""hierloc-bench CLI smoke tests on the shared data."""

import json

import pytest

from hierloc.bench import main


@pytest.mark.slow
def test_localize_with_the_retrieval_prior_on_templering(dataset, tmp_path, capsys):
    """The bench builds its map with keyframe descriptors when the prior is retrieval (it used to
    build one without and end in a traceback)."""
    out = tmp_path / "report.json"
    status = main(["localize", str(dataset("templering")), "--prior", "retrieval", "--num-prior", "5", "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert "--no-retrieval" not in captured.err
    report = json.loads(out.read_text())
    assert json.loads(captured.out) == report
    assert report["prior"] == "retrieval" and report["runs"]
    for run in report["runs"]:
        assert run["num_prior_frames"] == 5 and run["frames"] == report["queries"] > 0
        assert run["localized"] > 0  # templering's queries are views of the mapped temple
        assert run["timing_ms"]["network"]["p50"] > 0  # the retrieval network did run
