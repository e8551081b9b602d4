"""``hierloc-bench live``: what the live view (``serve --output foxglove:PORT``) costs per frame.

Three services (:class:`hierloc.serve.service.Service`, each with a jsonl output, one localizer) process
each of a dataset's query frames in turn, the order rotating per frame, so that all three see the
same frames under the same machine load:

* A: without the foxglove output;
* B: with it, no viewer connected (the goal: 0 % dearer than A);
* C: with it and a viewer in another process reading every topic (a websockets client speaking the
  Foxglove protocol; goal: <= 2 % of A's p50).

Reported: p50/p95 of ``Service.process`` per frame (localization, record, outputs) for each, the
differences to A (machine noise included: the whole frame), the time of the view's one call on the frame's path (``observe``), the worker's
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


def _services(localizer, camera, paths, work: Path):
    """The three cases' services (one localizer), the foxglove outputs, and the viewer process."""
    from ..serve.service import Service
    from ..serve.sources import ImageSequenceSource
    from ..serve.systemd import Notifier
    from ..stream.outputs import JsonlOutput, open_output

    services, lives = {}, {}
    for case in CASES:
        outputs = [JsonlOutput(work / f"{case}.jsonl")]
        if case != "A_no_output":
            lives[case] = open_output("foxglove:0")
            outputs.append(lives[case])
        services[case] = Service(localizer, camera, ImageSequenceSource(paths, 0.0), outputs, notify=Notifier(""), status_interval_s=3600)
    viewer = subprocess.Popen([sys.executable, "-c", VIEWER, str(lives["C_viewer"].view.port)], stdout=subprocess.DEVNULL)
    if not _wait_for(lambda: lives["C_viewer"].view.viewers >= 7, 30):
        viewer.kill()
        raise RuntimeError("the viewer did not subscribe within 30 s")
    return services, lives, viewer


CASES = ("A_no_output", "B_no_viewer", "C_viewer")


def cmd_live(args) -> int:
    from ..config import load_profile
    from ..formats.queries import load_dataset_queries
    from ..images import read_image
    from ..machine import machine_description
    from ..map import Map
    from ..serve.service import warm_localizer
    from ..serve.sources import Frame
    from ..stream.live import foxglove_problem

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
    paths = [root / "images" / name for name, c in queries if c == camera]
    profile = load_profile(args.profile)
    if args.prior:
        profile = profile.replace(localizer={"prior": args.prior})
    localizer = warm_localizer(Map.load(args.map), profile, camera)  # frame by frame: the three cases see the same frames
    load_start = [round(v, 2) for v in os.getloadavg()]
    frame_ms = {case: [] for case in CASES}
    with tempfile.TemporaryDirectory() as work:
        services, lives, viewer = _services(localizer, camera, paths, Path(work))
        timed = {case: _Timed(services[case], lives.get(case)) for case in CASES}
        publish_ms = []
        publish = lives["C_viewer"].view.publish

        def timed_publish(*a):
            start = time.perf_counter()
            publish(*a)
            publish_ms.append((time.perf_counter() - start) * 1000)

        lives["C_viewer"].view.publish = timed_publish
        try:
            for index in range(args.warmup + args.frames):
                path = paths[index % len(paths)]
                image = read_image(path)
                order = CASES[index % 3 :] + CASES[: index % 3]  # each case first, second and third in turn
                for case in order:
                    services[case].process(Frame(index, path.name, time.time(), image))
                    if index < args.warmup:
                        timed[case].frame_ms.pop()
                    else:
                        frame_ms[case].append(timed[case].frame_ms[-1])
                time.sleep(0.002)  # the worker's turn, as between a camera's frames
        finally:
            viewer.kill()
            viewer.wait()
            for service in services.values():
                service.close()
    base = float(np.median(frame_ms["A_no_output"]))
    view = lives["C_viewer"].view
    report = {
        "benchmark": "live",
        "machine": machine_description(),
        "dataset": str(root),
        "map": str(args.map),
        "profile": profile.name,
        "frames": args.frames,
        "frame_ms": {case: {"p50": _p(v, 50), "p95": _p(v, 95)} for case, v in frame_ms.items()},
        "frame_p50_vs_A_percent": {c: round(100 * (float(np.median(frame_ms[c])) - base) / base, 2) for c in CASES[1:]},
        "observe_ms": {case: {"p50": _p(timed[case].observe_ms, 50), "p95": _p(timed[case].observe_ms, 95)} for case in CASES[1:]},
        "observe_share_of_A_p50_percent": {c: round(100 * float(np.median(timed[c].observe_ms)) / base, 4) for c in CASES[1:]},
        "worker_publish_ms": {"p50": _p(publish_ms, 50), "p95": _p(publish_ms, 95)},
        "viewer_frames": {"published": view.published, "dropped": view.dropped},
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
    p.add_argument("--frames", type=int, default=40, help="frames timed, each through all three cases (default 40; the queries repeat)")
    p.add_argument("--warmup", type=int, default=3, help="frames run first, not counted")
    p.set_defaults(func=cmd_live)
