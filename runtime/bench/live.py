"""``hierloc-bench live``: what the live view (``serve --output foxglove:PORT``) costs per frame.

The service's loop (:class:`hierloc.service.Service`, a jsonl output) localizes a dataset's query
frames three ways, in rounds (A B C A B C ...) so that all three see the same machine load:

* A: without the foxglove output;
* B: with it, no viewer connected (the goal: 0 % dearer than A);
* C: with it and a viewer in another process reading every topic (a websockets client speaking the
  Foxglove protocol; goal: <= 2 % of A's p50).

Reported: p50/p95 of ``Service.process`` per frame (localization, record, outputs) for each, the
differences to A, the time of the view's one call on the frame's path (``observe``), the worker's
time per published frame, and frames published / dropped. Needs the ``[live]`` extra and
``websockets`` (the ``[dev]`` extra) for the viewer.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The viewer process: subscribe to every channel the server advertises, then read everything.
VIEWER = r"""
import json, sys
from websockets.sync.client import connect
ws = connect(f"ws://127.0.0.1:{sys.argv[1]}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None).__enter__()
subscribed = 0
while True:
    try:
        data = ws.recv(timeout=60)
    except Exception:
        break
    if isinstance(data, str):
        message = json.loads(data)
        if message.get("op") == "advertise":
            subs = [{"id": subscribed + i + 1, "channelId": c["id"]} for i, c in enumerate(message["channels"])]
            subscribed += len(subs)
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
"""


def _p(values, q) -> float:
    return round(float(np.percentile(values, q)), 2) if len(values) else 0.0


class _Timed:
    """Wraps ``Service.process`` and the output's ``observe`` to time them."""

    def __init__(self, service, live=None):
        self.frame_ms, self.observe_ms = [], []
        process = service.process

        def timed_process(*args, **kwargs):
            start = time.perf_counter()
            record = process(*args, **kwargs)
            self.frame_ms.append((time.perf_counter() - start) * 1000)
            return record

        service.process = timed_process
        if live is not None:
            observe = live.observe

            def timed_observe(*args, **kwargs):
                start = time.perf_counter()
                observe(*args, **kwargs)
                self.observe_ms.append((time.perf_counter() - start) * 1000)

            live.observe = timed_observe


def _wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def cmd_live(args) -> int:
    from ..config import load_profile
    from ..eval.machine import machine_description
    from ..formats.queries import load_dataset_queries
    from ..live import foxglove_problem
    from ..map import Map
    from ..outputs import JsonlOutput, open_output
    from ..service import Service, warm_localizer
    from ..sources import ImageSequenceSource
    from ..systemd import Notifier

    problem = foxglove_problem()
    if problem:
        raise ValueError(problem)
    try:
        import websockets  # noqa: F401
    except ImportError:
        raise ValueError(
            'the viewer of hierloc-bench live needs websockets: pip install "hierloc[dev]" (or pip install websockets)'
        ) from None
    root = Path(args.dataset)
    queries = load_dataset_queries(root)
    camera = queries[0][1]
    paths = [root / "images" / name for name, c in queries if c == camera][: args.frames]
    profile = load_profile(args.profile)
    if args.prior:
        profile = profile.replace(localizer={"prior": args.prior})
    localizer = warm_localizer(Map.load(args.map), profile, camera)
    load_start = [round(v, 2) for v in os.getloadavg()]
    timings = {"A_no_output": [], "B_no_viewer": [], "C_viewer": []}
    observe = {"B_no_viewer": [], "C_viewer": []}
    published = dropped = 0
    publish_ms = []
    with tempfile.TemporaryDirectory() as work:
        for round_ in range(args.rounds):
            for case in timings:
                jsonl = JsonlOutput(Path(work) / f"{case}-{round_}.jsonl")
                live = open_output("foxglove:0") if case != "A_no_output" else None
                outputs = [jsonl] + ([live] if live else [])
                service = Service(localizer, camera, ImageSequenceSource(paths, 0.0), outputs, notify=Notifier(""), status_interval_s=3600)
                timed = _Timed(service, live)
                viewer = None
                if case == "C_viewer":
                    viewer = subprocess.Popen([sys.executable, "-c", VIEWER, str(live.view.port)], stdout=subprocess.DEVNULL)
                    if not _wait_for(lambda: live.view.viewers >= 7, 30):
                        viewer.kill()
                        raise RuntimeError("the viewer did not subscribe within 30 s")
                    publish = live.view.publish

                    def timed_publish(*a, publish=publish):
                        start = time.perf_counter()
                        publish(*a)
                        publish_ms.append((time.perf_counter() - start) * 1000)

                    live.view.publish = timed_publish
                service.run(max_frames=len(paths))
                if viewer is not None:
                    published += live.view.published
                    dropped += live.view.dropped
                    viewer.kill()
                    viewer.wait()
                timings[case] += timed.frame_ms[args.warmup if round_ == 0 else 0 :]
                if live is not None:
                    observe[case] += timed.observe_ms
    base = float(np.median(timings["A_no_output"]))
    report = {
        "benchmark": "live",
        "machine": machine_description(),
        "dataset": str(root),
        "map": str(args.map),
        "profile": profile.name,
        "frames_per_case": len(paths),
        "rounds": args.rounds,
        "frame_ms": {case: {"p50": _p(v, 50), "p95": _p(v, 95), "frames": len(v)} for case, v in timings.items()},
        "frame_p50_vs_A_percent": {
            case: round(100 * (float(np.median(v)) - base) / base, 2) for case, v in timings.items() if case != "A_no_output"
        },
        "observe_ms": {case: {"p50": _p(v, 50), "p95": _p(v, 95)} for case, v in observe.items()},
        "worker_publish_ms": {"p50": _p(publish_ms, 50), "p95": _p(publish_ms, 95)},
        "viewer_frames": {"published": published, "dropped": dropped},
        "load_average_start": load_start,
        "load_average_end": [round(v, 2) for v in os.getloadavg()],
    }
    print(json.dumps(report, indent=1))
    return 0


def add_parsers(verbs) -> None:
    p = verbs.add_parser("live", help="the live view's cost per frame: no output / no viewer / a viewer reading everything")
    p.add_argument("dataset", help="dataset folder (images/, queries_with_intrinsics.txt): its query frames are localized")
    p.add_argument("--map", required=True, help="a hierloc map of that dataset")
    p.add_argument("--profile", default="default")
    p.add_argument("--prior", default=None, choices=["retrieval", "all"])
    p.add_argument("--frames", type=int, default=30, help="query frames per case and round (default 30)")
    p.add_argument("--rounds", type=int, default=2, help="rounds of the three cases (default 2)")
    p.add_argument("--warmup", type=int, default=3, help="frames of the first round not counted")
    p.set_defaults(func=cmd_live)
