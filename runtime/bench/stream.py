"""``hierloc-bench soak``: the service's loop on a played camera, for thousands of frames.

Runs :class:`hierloc.serve.service.Service` in this process on real frames played at ``--rate-factor``
times the processing rate (measured first, in the same run, on ``--calibrate`` frames; 0 plays
each frame once the previous one was taken) and reports:

* memory: RSS after the warm-up frames and at the end (growth in MB);
* stability: p95 frame time of the first and the last 500 published frames (ratio);
* latency: p50/p95 of publish time - capture time, over the first ``--latency-frames`` published
  frames, against 2x the p50 frame time (the issue's goal: p95 < 2x p50 frame time at 2x rate);
* frames dropped, localized share, the machine and its load average before and after.

A partial report is written every 500 frames, so a run stopped early still says what it measured.
Buffers for the per-frame figures are preallocated: the benchmark itself does not grow RSS.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import psutil

from ..atomic import write_json_atomic
from ..machine import machine_description
from ..stream.outputs import VolatileOutput


class _Collector(VolatileOutput):
    """An output that keeps the numbers of each record in preallocated arrays."""

    def __init__(self, frames: int):
        self.capture = np.zeros(frames)
        self.publish = np.zeros(frames)
        self.total_ms = np.zeros(frames)
        self.success = np.zeros(frames, dtype=bool)
        self.dropped = np.zeros(frames, dtype=np.int64)
        self.rss = np.zeros(frames)
        self.count = 0
        self.sent = self.lost = 0
        self._process = psutil.Process()
        self.on_record = None

    def send(self, data: bytes) -> None:
        if self.count >= len(self.capture):
            return
        record = json.loads(data)
        i = self.count
        self.capture[i], self.publish[i] = record["capture_time"], record["publish_time"]
        self.total_ms[i] = record["timings_ms"].get("total", np.nan)
        self.success[i], self.dropped[i] = record["success"], record["dropped"]
        self.rss[i] = self._process.memory_info().rss
        self.count += 1
        if self.on_record is not None:
            self.on_record(self.count)

    def close(self) -> None:
        pass


def _p(values, q):
    values = np.asarray(values)
    values = values[np.isfinite(values)]
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def soak_report(c: _Collector, meta: dict, warmup: int, latency_frames: int) -> dict:
    n = c.count
    total, latency_ms = c.total_ms[:n], (c.publish[:n] - c.capture[:n]) * 1e3
    window = min(500, n // 2)
    report = dict(meta)
    report.update(
        {
            "frames_published": n,
            "frames_dropped": int(c.dropped[:n].sum()),
            "localized_share": round(float(c.success[:n].mean()), 4) if n else None,
            "frame_ms": {"p50": _p(total, 50), "p95": _p(total, 95)},
        }
    )
    if n > warmup:
        report["rss_mb"] = {
            "after_warmup": round(c.rss[warmup - 1] / 2**20, 1),
            "end": round(c.rss[n - 1] / 2**20, 1),
            "growth_after_warmup": round((c.rss[n - 1] - c.rss[warmup - 1]) / 2**20, 2),
            "max": round(c.rss[:n].max() / 2**20, 1),
            "warmup_frames": warmup,
            "every_250_frames": [round(v / 2**20, 1) for v in c.rss[:n:250]],
            # Medians of 100-frame windows: robust to one frame's transient (RSS also falls back).
            "median_first_100_after_warmup": round(float(np.median(c.rss[warmup : warmup + 100])) / 2**20, 1),
            "median_last_100": round(float(np.median(c.rss[max(warmup, n - 100) : n])) / 2**20, 1),
        }
    if window >= 50:
        first, last = _p(total[:window], 95), _p(total[n - window :], 95)
        report["p95_frame_ms_first_vs_last"] = {"window": window, "first": first, "last": last, "ratio": round(last / first, 3)}
    m = min(n, latency_frames)
    if m:
        p50_frame = _p(total[:m], 50)
        report["latency_ms"] = {
            "frames": m,
            "p50": _p(latency_ms[:m], 50),
            "p95": _p(latency_ms[:m], 95),
            "p50_frame_ms": p50_frame,
            "p95_over_p50_frame": round(_p(latency_ms[:m], 95) / p50_frame, 3),
            "goal_p95_under_2x_p50_frame": bool(_p(latency_ms[:m], 95) < 2 * p50_frame),
            # the input rate over the processing rate actually seen (the rate was set from a calibration)
            "input_over_processing_rate": round(meta["rate_hz"] * p50_frame / 1e3, 2) if meta["rate_hz"] else None,
        }
    report["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    return report


def cmd_soak(args) -> int:
    from ..config import load_profile
    from ..formats.queries import load_dataset_queries
    from ..map import Map
    from ..serve.service import Service, warm_localizer
    from ..serve.sources import ImageSequenceSource
    from ..serve.systemd import Notifier

    root = Path(args.dataset)
    queries = load_dataset_queries(root)
    camera = queries[0][1]
    paths = [root / "images" / name for name, c in queries if c == camera]
    profile = load_profile(args.profile)
    if args.prior:
        profile = profile.replace(localizer={"prior": args.prior})
    localizer = warm_localizer(Map.load(args.map), profile, camera)
    # Processing rate, measured now on this machine: the played rate follows it.
    from ..images import read_image

    times = []
    for path in (paths * 10)[: args.calibrate]:
        image = read_image(path)
        started = time.perf_counter()
        localizer.localize(image, camera)
        times.append(time.perf_counter() - started)
    localizer.profiler.reset()
    p50_s = float(np.median(times))
    rate = args.rate_factor / p50_s if args.rate_factor > 0 else 0.0
    collector = _Collector(args.frames)
    meta = {
        "benchmark": "soak",
        "machine": machine_description(),
        "dataset": str(root),
        "map": str(args.map),
        "profile": profile.name,
        "prior": profile.localizer.prior,
        "images": len(paths),
        "calibration_p50_ms": round(p50_s * 1e3, 1),
        "rate_factor": args.rate_factor,
        "rate_hz": round(rate, 3),
        "frames_requested": args.frames,
        "load_average_start": [round(v, 2) for v in os.getloadavg()],
    }
    out = Path(args.out) if args.out else None

    def checkpoint(count):
        if out is not None and count % 500 == 0:
            write_json_atomic(out, soak_report(collector, meta, args.warmup, args.latency_frames))

    collector.on_record = checkpoint
    source = ImageSequenceSource(paths, rate, loop=True)
    service = Service(localizer, camera, source=source, outputs=[collector], notify=Notifier(""), status_interval_s=3600)
    service.install_signal_handlers()  # Ctrl-C / SIGTERM: stop and report what ran
    service.run(max_frames=args.frames)
    report = soak_report(collector, meta, args.warmup, args.latency_frames)
    text = json.dumps(report, indent=1)
    if out is not None:
        write_json_atomic(out, report)
    print(text)
    return 0


def add_parsers(verbs) -> None:
    p = verbs.add_parser("soak", help="the service loop on a played camera: RSS growth, frame-time drift, latency")
    p.add_argument("dataset", help="dataset folder (images/, queries_with_intrinsics.txt): its query frames are played")
    p.add_argument("--map", required=True, help="a hierloc map of that dataset")
    p.add_argument("--profile", default="default")
    p.add_argument("--prior", default=None, choices=["retrieval", "all"])
    p.add_argument("--frames", type=int, default=5000, help="published frames to run for")
    p.add_argument(
        "--rate-factor", type=float, default=2.0, help="play at this multiple of the measured processing rate (0: each frame once taken)"
    )
    p.add_argument("--calibrate", type=int, default=20, help="frames timed first to set the rate")
    p.add_argument("--warmup", type=int, default=100, help="frames before the RSS baseline")
    p.add_argument("--latency-frames", type=int, default=1000, help="published frames the latency is taken over")
    p.add_argument("--out", default=None, help="write the JSON here too (and a partial one every 500 frames)")
    p.set_defaults(func=cmd_soak)
