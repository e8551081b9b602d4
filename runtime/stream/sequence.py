"""A recorded sequence's frames through a localizer, as ``hierloc replay`` (an image folder),
``replay --bag`` and ``hierloc evaluate`` run them (issue 27 item 5): one frame step and one pose log.

* :func:`run_frame`: one frame to its schema-1 record. A frame whose image cannot be read or whose
  intrinsics do not fit gets a failed record naming the problem (``bad input: ...``), never a
  traceback that ends the run; with ground truth the record gains its errors.
* :class:`PoseLog`: the ``poses.jsonl`` a run writes, one record a line, each flushed and fsync'ed
  as it is made (a crash or a kill loses at most the frame in flight), resumed from the records it
  already holds (a torn last line cut off, every kept line checked: :func:`read_done`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

from ..localize.records import frame_record, with_truth
from .outputs import repair_torn_tail


def read_done(out_path: Path, truth: bool = False, required: tuple[str, ...] = ()) -> list[dict]:
    """The records already in a poses.jsonl; a torn last line (a crash mid-write) is cut off.
    Each must be a pose record (:func:`hierloc.formats.inputs.record_problem`; ``truth``: with its errors
    when localized; ``required``: numeric keys it must have) and each name appear once: anything else is refused, naming the line."""
    from ..formats.inputs import UniqueKeys, numbered_lines, record_problem

    if not out_path.exists():
        return []
    repair_torn_tail(out_path)  # the service's repairer: cut, fsync'ed, logged
    records = []
    names = UniqueKeys("query name")
    for number, line in numbered_lines(out_path, "pose record file"):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"{out_path}:{number}: not a JSON line ({error}); remove it or run without --resume") from None
        problem = record_problem(record, truth, required)
        if problem:
            raise ValueError(f"{out_path}:{number}: not a hierloc pose record ({problem}); remove it or run without --resume")
        names.add(record["name"], f"{out_path}:{number}")
        records.append(record)
    return records


class PoseLog:
    """``with PoseLog(path, resume) as log: log.write(record)``; ``log.records``: the resumed ones and
    those written since, in order; ``name in log``: a frame already done."""

    def __init__(self, path, resume: bool = False, truth: bool = False, required: tuple[str, ...] = ()):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.records: list[dict] = read_done(self.path, truth, required) if resume else []
        self._names = {r["name"] for r in self.records}
        self._handle = open(self.path, "a" if resume else "w")

    def __contains__(self, name: str) -> bool:
        return name in self._names

    def write(self, record: dict) -> None:
        self._handle.write(json.dumps(record) + "\n")
        self._handle.flush()
        os.fsync(self._handle.fileno())
        self.records.append(record)
        self._names.add(record["name"])

    def close(self) -> None:
        self._handle.close()

    def __enter__(self) -> PoseLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_frame(
    owner,
    index: int,
    name: str,
    localize: Callable,
    load: Callable | None = None,
    truth=None,
    with_errors: bool = False,
    stamp: float | None = None,
    problem: str = "",
) -> tuple[dict, object]:
    """One frame: ``load()`` its image (None: ``problem`` says why there is none), ``localize(image)``
    it, and make its record (``owner``: what the record names as profile and setting, the localizer
    or a stand-in). Returns ``(record, result)``; ``result`` is None for a bad frame.
    ``with_errors``: the run has ground truth, so the record gets ``truth`` and its errors."""
    started = time.time()
    result = None
    if load is None:
        record = frame_record(owner, index, name, started, reason=problem, stamp=stamp)
    else:
        try:
            result = localize(load())
        except ValueError as error:  # a missing, empty, corrupt or oversized image; wrong intrinsics
            record = frame_record(owner, index, name, started, reason=f"bad input: {error}", stamp=stamp)
            result = None
        else:
            record = frame_record(owner, index, name, started, result, stamp=stamp)
    if with_errors:
        with_truth(record, truth)
    return record, result
