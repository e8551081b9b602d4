"""The one frame step and pose log of replay, bag replay and evaluate (hierloc.stream.sequence)."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from hierloc.config import load_profile
from hierloc.stream import sequence
from hierloc.stream.sequence import PoseLog, read_done, run_frame

OWNER = SimpleNamespace(profile=load_profile("default"))


def _failed(index, name, **kwargs):
    record, result = run_frame(OWNER, index, name, lambda image: pytest.fail("not localized"), None, problem="bad input: x", **kwargs)
    assert result is None
    return record


def test_a_frame_that_cannot_be_read_gets_a_failed_record_naming_the_problem():
    def unreadable():
        raise ValueError("frame.png: not an image")

    record, result = run_frame(OWNER, 3, "frame.png", lambda image: pytest.fail("never called"), unreadable)
    assert result is None and record["success"] is False
    assert record["frame"] == 3 and record["name"] == "frame.png"
    assert "bad input: frame.png: not an image" in record["reason"]


def test_with_ground_truth_a_failed_frame_has_its_truth_and_no_errors():
    truth = np.eye(4)
    record = _failed(0, "a.png", truth=truth, with_errors=True, stamp=12.5)
    assert record["truth"] == truth.tolist()
    assert record["position_error_m"] is None and record["rotation_error_deg"] is None
    assert record["stamp"] == 12.5
    assert "truth" not in _failed(1, "b.png")  # without ground truth: no accuracy keys


def test_the_log_fsyncs_every_record_and_resumes_from_what_it_holds(tmp_path, monkeypatch):
    synced, real_fsync = [], os.fsync
    monkeypatch.setattr(sequence.os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    path = tmp_path / "run" / "poses.jsonl"
    with PoseLog(path) as log:
        log.write(_failed(0, "a.png"))
        log.write(_failed(1, "b.png"))
    assert len(synced) == 2  # one per record, not one at the end
    with open(path, "a") as handle:
        handle.write('{"torn')  # a crash mid-write
    with PoseLog(path, resume=True) as log:
        assert "a.png" in log and "b.png" in log and "c.png" not in log
        log.write(_failed(2, "c.png"))
        assert [r["name"] for r in log.records] == ["a.png", "b.png", "c.png"]
    assert [json.loads(line)["name"] for line in path.read_text().splitlines()] == ["a.png", "b.png", "c.png"]
    assert read_done(path) == PoseLog(path, resume=True).records


def test_a_log_started_afresh_drops_the_old_records_and_an_empty_log_resumes_to_nothing(tmp_path):
    path = tmp_path / "poses.jsonl"
    with PoseLog(path) as log:
        log.write(_failed(0, "a.png"))
    with PoseLog(path) as log:
        assert log.records == [] and "a.png" not in log
    assert path.read_text() == ""
    assert PoseLog(tmp_path / "none.jsonl", resume=True).records == []


def test_resuming_refuses_a_line_that_is_not_a_pose_record_naming_it(tmp_path):
    path = tmp_path / "poses.jsonl"
    path.write_text('{"name": "a.png"}\n')
    with pytest.raises(ValueError, match=r"poses.jsonl:1: not a hierloc pose record"):
        PoseLog(path, resume=True)
